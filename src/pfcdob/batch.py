"""Batch engine: many closed loops (PFC or PFC+DOB on the virtual finger) at once.

One source of truth: every scenario runs the very kernels the single-loop
objects use, :func:`pfcdob._kernels.pfcdob1_core` (what :class:`pfcdob.PFCDOB`
calls, here compiled inline into the loop) and :func:`pfcdob._finger_kernel.finger_block_step` (what
:class:`pfcdob.BalloonFinger` calls, on a block of one finger), inside one
compiled (numba, cached) loop. Scenarios are stepped together in blocks of
:data:`BLOCK`: per sample, the controller kernel runs for each scenario of the
block, then the finger kernel for the whole block, structure-of-arrays (its
loops over the block's fingers vectorise); blocks run in parallel over the
machine's cores (``numba.prange``). Given the same controllers, fingers and
seeds, :func:`run_batch` reproduces :func:`pfcdob.simulate` sample for sample
(tests check agreement to 1e-12). numba's on-disk cache of this module does
not notice changes to the kernels it inlines: after editing ``_kernels.py`` or
``_finger_kernel.py``, delete the cache (``find src -name '*.nb[ic]' -delete``).

Per sample k, exactly as :func:`pfcdob.simulate`: read y(k), compute u(k)
with the controller, apply it until k+1 (the finger returns y(k+1)). The
noise of scenario i is ``Generator(PCG64(seed_i)).standard_normal``, one
sample for the measurement at reset and one per step, as in the single finger.

Metrics are computed on the fly (no traces kept unless ``record=True``), with
the definitions of :mod:`pfcdob.metrics`:

- step metrics over the *step window* ``[k0, k_end)`` (``k0`` the largest jump of
  the reference in the window, or 0 for a constant reference, a step from 0):
  settling time (5 % and 2 % bands: the time after the last sample outside
  the band, ``nan`` if the last sample of the window is outside), overshoot
  (running maximum), rise time 10-90 %, steady-state error over the last 10 %
  of the samples up to ``k_end``, IAE and ISE;
- tracking metrics over ``[track_start, duration)``: max and RMS of ``r - y``;
- prediction RMS error: ``yp^`` made d samples earlier vs y;
- the *judging window*: the last :data:`JUDGE_WINDOW` s of the step window
  (the last half when the step window is shorter than twice that), so the
  verdicts below do not depend on the run's duration;
- **unstable**: a non-finite value, or ``max |r - y|`` over the judging
  window larger than the step size (the loop runs away to a limit
  or swings wider than the step; the finger's output is bounded, so
  instability shows as saturation or a large limit cycle, not as overflow);
- **oscillating**: not unstable, and in the judging window the error
  alternates at least :data:`OSCILLATION_CROSSINGS` times between
  ``> +5 %`` and ``< -5 %`` of the step size (a sustained oscillation wider
  than the settling band; sensor noise alone cannot do this).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
from numba.core import cgutils, types
from numba.extending import intrinsic

from pfcdob import _finger_kernel as fk
from pfcdob import _kernels as kernels
from pfcdob import _validate
from pfcdob._qfilter import BUTTERWORTH_DAMPING, q_discrete_coefficients
from pfcdob.loop import reference_signal
from pfcdob.pfc import default_coincidence_points

__all__ = [
    "JUDGE_WINDOW",
    "METRICS",
    "OSCILLATION_CROSSINGS",
    "BatchResult",
    "FingerSpec",
    "compile_engine",
    "controller_vectors",
    "design_vectors",
    "draw_noise",
    "run_batch",
    "run_vectors",
]

#: Columns of :attr:`BatchResult.metrics`, in order.
METRICS = (
    "settling_time", "settling_time_2pct", "overshoot_pct", "rise_time",
    "steady_state_error", "iae", "ise", "max_error", "rms_error",
    "prediction_rms_error", "final_max_error", "crossings", "unstable", "oscillating",
)
(M_SETTLE, M_SETTLE2, M_OVER, M_RISE, M_SSE, M_IAE, M_ISE, M_TMAX, M_TRMS, M_PRED, M_FMAX,
 M_CROSS, M_UNSTABLE, M_OSC) = range(len(METRICS))
N_METRICS = len(METRICS)

#: Band alternations in the judging window that make a run "oscillating".
OSCILLATION_CROSSINGS = 4
#: Length in s of the judging window of the unstable and oscillating verdicts.
JUDGE_WINDOW = 2.0

# window vector layout
(W_K0, W_K1, W_KT0, W_KT1, W_RF, W_RB, W_TS, W_KTAIL, W_KQ) = range(9)
W_LEN = 9


#: Scenarios per block: the finger kernel runs structure-of-arrays over a block (its
#: inner loops over the block's fingers vectorise); blocks run in parallel.
BLOCK = 64


@intrinsic
def _row(typingctx, arr, i):
    """Row ``i`` of a C-contiguous 2-D array as a 1-D view that is not reference counted.

    (A plain ``arr[i]`` view costs two atomic reference-count updates per use, and
    the controller kernel's own slices of it as many again: a third of its cost.)
    The view must not outlive ``arr``; here it lives for one kernel call.
    """
    rty = types.Array(arr.dtype, 1, "C")

    def codegen(context, builder, signature, args):
        a = context.make_array(signature.args[0])(context, builder, value=args[0])
        out = context.make_array(rty)(context, builder)
        shape = cgutils.unpack_tuple(builder, a.shape)
        strides = cgutils.unpack_tuple(builder, a.strides)
        ptr = builder.gep(a.data, [builder.mul(args[1], shape[1])])
        context.populate_array(out, data=ptr, shape=cgutils.pack_array(builder, [shape[1]]),
                               strides=cgutils.pack_array(builder, [strides[1]]),
                               itemsize=a.itemsize, meminfo=None)
        return out._getvalue()

    return rty(arr, types.intp), codegen


#: :func:`pfcdob._kernels.pfcdob1_core` itself (the very Python function PFCDOB's kernels
#: run, not a copy), compiled once more to be inlined into the engine's loop: as a call,
#: its argument and slice handling costs about twice its arithmetic.
_pfcdob1_inline = numba.njit(cache=True, inline="always")(kernels.pfcdob1_core.py_func)


@numba.njit(cache=True)
def _settling(last_outside, k0, k1, ts):
    """Settling time from the last sample outside the band (as ``metrics.settling_time``):
    0 if never outside, nan if still outside at the end of the step window."""
    if last_outside < 0:
        return 0.0
    if last_outside == k1 - 1:
        return np.nan
    return (last_outside + 1) * ts - k0 * ts


@numba.njit(cache=True)
def _block(a, b, CS, CP, FP, UI, Z, ref, H, win, out, YR, UR, DR, PR, record):
    """Closed loops ``a..b-1`` stepped together; metrics into ``out``, traces if ``record``."""
    m = b - a
    n = ref.shape[0] - H  # the last H samples are only previewed (H = 0: held setpoint)
    k0 = int(win[W_K0])
    k1 = int(win[W_K1])
    kt0 = int(win[W_KT0])
    kt1 = int(win[W_KT1])
    kq = int(win[W_KQ])
    ktail = int(win[W_KTAIL])
    rf = win[W_RF]
    rb = win[W_RB]
    ts = win[W_TS]
    size = rf - rb
    asize = abs(size)
    sign = 1.0 if size >= 0.0 else -1.0
    b5 = 0.05 * asize
    b2 = 0.02 * asize
    # the block's fingers, structure-of-arrays
    P = np.ascontiguousarray(FP[a:b].T)
    ndmax = 0
    for i in range(m):
        ndmax = max(ndmax, int(FP[a + i, fk.F_ND]))
    nring = 1  # fk.ring_rows(ndmax, n_sub): the block's fingers share one n_sub
    while nring < ndmax + int(FP[a, fk.F_NSUB]):
        nring *= 2
    S = np.zeros((fk.X_HEAD + nring, m))
    # per-scenario accumulators
    dd = np.zeros(m, dtype=np.int64)
    for i in range(m):
        dd[i] = int(CP[a + i, kernels.C_HEAD + kernels.P_D])
    ring = np.zeros((int(np.max(dd)) + 1, m))
    pos = np.zeros(m, dtype=np.int64)
    last5 = np.full(m, -1, dtype=np.int64)
    last2 = np.full(m, -1, dtype=np.int64)
    i10 = np.full(m, -1, dtype=np.int64)
    i90 = np.full(m, -1, dtype=np.int64)
    cross = np.zeros(m, dtype=np.int64)
    side = np.zeros(m, dtype=np.int64)
    bad = np.zeros(m, dtype=np.bool_)
    peak = np.full(m, -np.inf)
    acc = np.zeros((7, m))  # tail_sum, iae, ise, tmax, tsq, psq, fmax
    for i in range(m):
        S[fk.X_U, i] = UI[a + i]
        S[fk.X_Z, i] = Z[a + i, 0]
    fk.finger_block_reset(S, P)
    # controllers scheduled over a model map: their rows carry the schedule after the
    # parameters (kernels.schedule_block); -1: a plain controller
    width = CP.shape[1]
    soff = np.full(m, -1, dtype=np.int64)
    skind = np.zeros(m, dtype=np.int64)
    for i in range(m):
        base = kernels.base_length(CP[a + i])
        if base < width and CP[a + i, base] == kernels.SCHED_MARK:
            soff[i] = base
            skind[i] = int(CP[a + i, base + 1])
    for k in range(n):
        r = ref[k]
        pv = ref[k:k + H]  # the previewed setpoints, once per sample (empty: held)
        in_step = k >= k0 and k < k1
        in_quarter = in_step and k >= kq
        in_tail = k >= ktail and k < k1
        in_track = k >= kt0 and k < kt1
        for i in range(m):
            if bad[i]:
                S[fk.X_U, i] = 0.0
                continue
            j = a + i
            y = S[fk.X_Y, i]
            if soff[i] >= 0:
                kernels.schedule_row(_row(CP, j), soff[i], y if skind[i] else r)
            u, dh, pred = _pfcdob1_inline(_row(CS, j), _row(CP, j), r, y, pv)
            if not (np.isfinite(u) and np.isfinite(y)):
                bad[i] = True
                S[fk.X_U, i] = 0.0
                continue
            d = dd[i]
            p = pos[i]
            ring[p, i] = pred
            p = p + 1 if p < d else 0
            pos[i] = p
            if record:
                YR[j, k] = y
                UR[j, k] = u
                DR[j, k] = dh
                if k + d < n:
                    PR[j, k + d] = pred
            if k >= d:
                ep = ring[p, i] - y
                acc[5, i] += ep * ep
            e = r - y
            if in_step:
                dev = y - rf
                adev = abs(dev)
                if adev > b5:
                    last5[i] = k
                if adev > b2:
                    last2[i] = k
                sd = sign * dev
                if sd > peak[i]:
                    peak[i] = sd
                if asize > 0.0 and i90[i] < 0:
                    frac = sign * (y - rb) / asize
                    if i10[i] < 0 and frac >= 0.1:
                        i10[i] = k
                    if i90[i] < 0 and frac >= 0.9:
                        i90[i] = k
                acc[1, i] += abs(e)
                acc[2, i] += e * e
                if in_quarter:
                    ae = abs(e)
                    if ae > acc[6, i]:
                        acc[6, i] = ae
                    if e > b5:
                        if side[i] < 0:
                            cross[i] += 1
                        side[i] = 1
                    elif e < -b5:
                        if side[i] > 0:
                            cross[i] += 1
                        side[i] = -1
            if in_tail:
                acc[0, i] += y
            if in_track:
                ae = abs(e)
                if ae > acc[3, i]:
                    acc[3, i] = ae
                acc[4, i] += e * e
            S[fk.X_U, i] = u
            S[fk.X_Z, i] = Z[j, k + 1]
        fk.finger_block_step(S, P)
    nan = np.nan
    for i in range(m):
        o = out[a + i]
        if bad[i]:
            for j in range(o.shape[0]):
                o[j] = nan
            o[M_UNSTABLE] = 1.0
            o[M_OSC] = 0.0
            continue
        if asize > 0.0 and k1 > k0:
            o[M_SETTLE] = _settling(last5[i], k0, k1, ts)
            o[M_SETTLE2] = _settling(last2[i], k0, k1, ts)
            o[M_OVER] = 100.0 * (peak[i] if peak[i] > 0.0 else 0.0) / asize
            o[M_RISE] = ((i90[i] * ts - i10[i] * ts) if (i10[i] >= 0 and i90[i] >= 0)
                         else nan)
            o[M_SSE] = rf - acc[0, i] / (k1 - ktail)
            o[M_IAE] = acc[1, i] * ts
            o[M_ISE] = acc[2, i] * ts
            o[M_FMAX] = acc[6, i]
            o[M_CROSS] = cross[i]
            unstable = acc[6, i] > asize
            o[M_UNSTABLE] = 1.0 if unstable else 0.0
            o[M_OSC] = 1.0 if (not unstable and cross[i] >= OSCILLATION_CROSSINGS) else 0.0
        else:
            for j in (M_SETTLE, M_SETTLE2, M_OVER, M_RISE, M_SSE, M_IAE, M_ISE, M_FMAX,
                      M_CROSS):
                o[j] = nan
            o[M_UNSTABLE] = 0.0
            o[M_OSC] = 0.0
        if kt1 > kt0:
            o[M_TMAX] = acc[3, i]
            o[M_TRMS] = math.sqrt(acc[4, i] / (kt1 - kt0))
        else:
            o[M_TMAX] = nan
            o[M_TRMS] = nan
        o[M_PRED] = math.sqrt(acc[5, i] / (n - dd[i])) if n > dd[i] else nan


@numba.njit(cache=True, parallel=True)
def _run_parallel(CS, CP, FP, UI, Z, ref, H, win, out, YR, UR, DR, PR, record, starts):
    for q in numba.prange(starts.shape[0] - 1):
        _block(starts[q], starts[q + 1], CS, CP, FP, UI, Z, ref, H, win, out, YR, UR, DR, PR,
               record)


@numba.njit(cache=True)
def _run_serial(CS, CP, FP, UI, Z, ref, H, win, out, YR, UR, DR, PR, record, starts):
    for q in range(starts.shape[0] - 1):
        _block(starts[q], starts[q + 1], CS, CP, FP, UI, Z, ref, H, win, out, YR, UR, DR, PR,
               record)


def _block_starts(FP: np.ndarray, block: int) -> np.ndarray:
    """Block boundaries: runs of at most ``block`` scenarios with the same ``n_sub``."""
    N = FP.shape[0]
    starts = [0]
    for i in range(1, N):
        if i - starts[-1] >= block or FP[i, fk.F_NSUB] != FP[i - 1, fk.F_NSUB]:
            starts.append(i)
    starts.append(N)
    return np.array(starts if N else [0], dtype=np.int64)


# ---------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class FingerSpec:
    """A virtual finger for the batch: parameter vector, noise seed, initial input.

    Build with :meth:`from_finger` (a :class:`pfcdob.BalloonFinger`) or
    :meth:`from_params` (a :class:`pfcdob.FingerParams`).

    Parameters
    ----------
    params : numpy.ndarray
        The finger kernel's parameter vector (``_finger_kernel.finger_params``
        of a ``FingerParams``: physical parameters in s, MPa, N, with ``ts``).
    seed : int
        Seed of the sensor noise, ``Generator(PCG64(seed))`` as in the single finger.
    u_init : float
        Input in MPa at which the finger starts in equilibrium.
    """

    params: np.ndarray = field(repr=False)
    seed: int = 0
    u_init: float = 0.0

    @classmethod
    def from_finger(cls, finger: Any) -> FingerSpec:
        """The spec of a :class:`pfcdob.BalloonFinger`: its parameters, seed and ``u_init``."""
        _, kp = finger.kernel_vectors
        return cls(kp.copy(), int(finger.seed), float(finger.u_init))

    @classmethod
    def from_params(cls, params: Any, seed: int = 0, u_init: float = 0.0) -> FingerSpec:
        """The spec of a finger with :class:`pfcdob.FingerParams` ``params`` (see the class)."""
        return cls(fk.finger_params(params), int(seed), float(u_init))


def controller_vectors(controller: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(state, params)`` of a compiled :class:`pfcdob.PFCDOB` at rest (copies).

    Parameters
    ----------
    controller : PFCDOB
        A controller running the compiled first-order kernel (first-order
        model, ``error_degree`` 0; with or without the DOB).

    Returns
    -------
    state, params : numpy.ndarray
        The kernel's state vector zeroed (the controller at rest) and its
        parameter vector (gains, limits, delay), as :func:`run_vectors` takes them.

    Raises
    ------
    ValueError
        If the controller is not a compiled first-order PFCDOB (the batch
        engine runs :func:`pfcdob._kernels.pfcdob1_core`, as its ``step`` does).
    """
    vectors = getattr(controller, "kernel_vectors", None)
    if vectors is None:
        raise ValueError(f"controller must be a pfcdob.PFCDOB, got {controller!r}")
    return vectors()


def _model_columns(models: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K, T, L)`` columns of a sequence of FOPDT or an (N, 3) array, validated."""
    if isinstance(models, np.ndarray) and models.ndim == 2:
        arr = np.asarray(models, dtype=float)
    else:
        try:
            arr = np.array([(m.gain, m.time_constant, m.delay) for m in models], dtype=float)
        except AttributeError:
            raise ValueError("models must be a sequence of pfcdob.FOPDT or an (N, 3) array of "
                             "(gain, time_constant, delay)") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0:
        raise ValueError(f"models must have shape (N, 3) with N >= 1, got {arr.shape}")
    K, T, L = arr[:, 0], arr[:, 1], arr[:, 2]
    if not np.all(np.isfinite(arr)):
        raise ValueError("models must be finite")
    if np.any(K == 0.0) or np.any(T <= 0.0) or np.any(L < 0.0):
        raise ValueError("models must have gain != 0, time_constant > 0 and delay >= 0")
    return K, T, L


def _column(name: str, v: Any, n: int) -> np.ndarray:
    a = np.broadcast_to(np.asarray(v, dtype=float), (n,))
    if np.any(np.isnan(a)):
        raise ValueError(f"{name} must not be NaN")
    return a


def design_vectors(
    models: Any,
    ts: float,
    tclrt: float | Sequence[float],
    cutoff_hz: float | Sequence[float] | None,
    u_min: float | Sequence[float] | None = None,
    u_max: float | Sequence[float] | None = None,
    rate_limit: float | None = None,
    damping: float = BUTTERWORTH_DAMPING,
) -> tuple[np.ndarray, np.ndarray]:
    """Stacked kernel vectors of N first-order PFC (+ DOB) designs, in one NumPy pass.

    The closed form of what :class:`pfcdob.PFCDOB` designs for an FOPDT with one
    basis function, the paper's coincidence points and ``error_degree`` 0
    (docs/algorithms.md §3, §4.2): with ``a = exp(-ts/T)``, ``b = K (1 - a)``,
    ``d = round(L/ts)``, the basis responses are ``Y_j = b (1 - a^h_j)/(1 - a)``,
    ``nu = Y / (Y . Y)`` (the pseudo-inverse of a column), ``k0 = nu . (1 -
    alpha^h)``, ``vx = nu . (alpha^h - a^h)``; the observer's filter is the ZOH
    ``Q_d`` over ``b``. Row ``i`` equals ``PFCDOB(models[i], ts, tclrt[i],
    cutoff_hz=cutoff_hz[i], u_min=..., u_max=...).kernel_vectors()`` to rounding
    (tests: 1e-12), zero-padded on the right as :func:`stack_rows` pads.

    Parameters
    ----------
    models : sequence of FOPDT or numpy.ndarray
        N first-order models, or an (N, 3) array of ``(gain, time_constant, delay)``
        (gain in output per input unit, times in s).
    ts : float
        Sample time in s.
    tclrt : float or sequence of float
        T_CLRT in s (> ts), one for all or one per model.
    cutoff_hz : float, sequence of float or None
        Q cutoff in Hz (below ``1/(2 ts)``), one for all or one per model;
        ``None``: no observer (plain PFC).
    u_min, u_max : float or sequence of float, optional
        Plant-input limits, one for all or one per model (None: unbounded).
    rate_limit : float, optional
        Input rate limit in units/s (None: none).
    damping : float
        Damping ratio of the Q filter.

    Returns
    -------
    CS, CP : numpy.ndarray
        States (zero: at rest) and parameters, shape (N, width), the rows of
        :func:`controller_vectors` as :func:`run_vectors` takes them.

    Raises
    ------
    ValueError
        For a bad model, ``tclrt <= ts``, a cutoff not in ``(0, 1/(2 ts))`` or
        ``u_min > u_max`` (naming the argument).
    """
    K, T, L = _model_columns(models)
    n = K.size
    if not (math.isfinite(ts) and ts > 0):
        raise ValueError(f"ts must be > 0, got {ts!r}")
    tcl = _column("tclrt", tclrt, n)
    if not np.all(np.isfinite(tcl) & (tcl > ts)):
        raise ValueError(f"tclrt must be > ts ({ts!r} s)")
    lo = _column("u_min", -math.inf if u_min is None else u_min, n)
    hi = _column("u_max", math.inf if u_max is None else u_max, n)
    if np.any(lo > hi):
        raise ValueError("u_min must be <= u_max")
    du = _validate.rate(rate_limit) * ts
    ratio = L / ts
    d = np.rint(ratio)  # round half to even, as Python's round in models.delay_samples
    if np.any(np.abs(ratio - d) > 1e-6):
        import warnings

        warnings.warn("some delays are not whole numbers of samples: rounded to the nearest",
                      stacklevel=2)
    x = -ts / T
    a = np.exp(x)
    b = -K * np.expm1(x)  # K (1 - a) without cancellation
    pfc_rows = np.empty(n, dtype=object)
    for tc in np.unique(tcl):
        sel = tcl == tc
        h = np.asarray(default_coincidence_points(float(tc), ts), dtype=float)
        nh = h.size
        alpha_h = math.exp(-3.0 * ts / float(tc)) ** h
        ah = a[sel, None] ** h[None, :]
        Y = (b[sel, None] * (1.0 - ah)) / (1.0 - a[sel, None])
        nu = Y / np.sum(Y * Y, axis=1, keepdims=True)
        P = np.zeros((int(sel.sum()), kernels.P_HEAD + 2 * nh))
        P[:, kernels.P_K0] = nu @ (1.0 - alpha_h)
        P[:, kernels.P_VX] = np.sum(nu * (alpha_h[None, :] - ah), axis=1)
        P[:, kernels.P_A] = a[sel]
        P[:, kernels.P_B] = b[sel]
        P[:, kernels.P_C] = 1.0
        P[:, kernels.P_UMIN] = lo[sel]
        P[:, kernels.P_UMAX] = hi[sel]
        P[:, kernels.P_DU] = du
        P[:, kernels.P_D] = d[sel]
        P[:, kernels.P_CG0] = -(nu @ alpha_h)
        P[:, kernels.P_NH] = nh
        P[:, kernels.P_HEAD:kernels.P_HEAD + nh] = nu
        P[:, kernels.P_HEAD + nh:] = d[sel, None] + h[None, :]
        for i, row in zip(np.flatnonzero(sel), P, strict=True):
            pfc_rows[i] = row
    Q = _dob_columns(cutoff_hz, a, b, d, ts, damping)
    npp = np.array([len(r) for r in pfc_rows])
    nps = kernels.S_HEAD + d + 1
    width_p = kernels.C_HEAD + int(npp.max()) + Q.shape[1]
    CP = np.zeros((n, width_p))
    CP[:, kernels.C_USE_DOB] = 0.0 if cutoff_hz is None else 1.0
    CP[:, kernels.C_NPP] = npp
    CP[:, kernels.C_NPS] = nps
    for i, row in enumerate(pfc_rows):
        j = kernels.C_HEAD + len(row)
        CP[i, kernels.C_HEAD:j] = row
        CP[i, j:j + Q.shape[1]] = Q[i]
    lag = Q[:, kernels.Q_LAG]
    CS = np.zeros((n, int(np.max(nps + kernels.R_HEAD + lag + 1))))
    return CS, CP


def _dob_columns(cutoff_hz: Any, a: np.ndarray, b: np.ndarray, d: np.ndarray, ts: float,
                 damping: float) -> np.ndarray:
    """The first-order observer's kernel parameters (``Q_*`` layout), one row per model."""
    n = a.size
    Q = np.zeros((n, kernels.Q_LAG + 1))
    if cutoff_hz is None:
        return Q  # laid out as pfcdob1_layout does without an observer: zeros, lag 0
    fc = _column("cutoff_hz", cutoff_hz, n)
    if not np.all((fc > 0) & (fc < 0.5 / ts)):
        raise ValueError(f"cutoff_hz must be in (0, {0.5 / ts:g}) Hz (below Nyquist)")
    for c in np.unique(fc):
        sel = fc == c
        qnum, qden = q_discrete_coefficients(float(c), float(damping), float(ts))
        # filter Qn/(Qd N) with N = b (DisturbanceObserver: fden = conv(qden, [b]))
        fden0 = qden[0] * b[sel]
        Q[sel, kernels.Q_G0] = qnum[0] / fden0
        Q[sel, kernels.Q_G1] = qnum[1] / fden0
        Q[sel, kernels.Q_C1] = qden[1] * b[sel] / fden0
        Q[sel, kernels.Q_C2] = qden[2] * b[sel] / fden0
    # residual s(k) = y(k) - a y(k-1) - b u(k-d-1): D = (1, -a), N = (b,), u lag d
    Q[:, kernels.Q_A1] = -a
    Q[:, kernels.Q_N0] = b
    Q[:, kernels.Q_LAG] = d
    return Q


def stack_rows(rows: Sequence[np.ndarray]) -> np.ndarray:
    """Stack 1-D vectors of different lengths into one 2-D array, zero-padded on the right."""
    width = max(len(r) for r in rows)
    out = np.zeros((len(rows), width))
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def draw_noise(seeds: Sequence[int], n: int, active: Sequence[bool] | None = None,
               threads: int | None = None) -> np.ndarray:
    """Standard-normal noise ``Z[i, :n]`` from ``Generator(PCG64(seeds[i]))``.

    Parameters
    ----------
    seeds : sequence of int
        One seed per scenario.
    n : int
        Draws per scenario (the engine needs ``n_steps + 1``: one at reset, one
        per step).
    active : sequence of bool, optional
        Rows with ``active[i]`` false (a finger without noise) stay zero; default
        all active.
    threads : int, optional
        Threads that fill the rows (numpy releases the GIL while filling); default
        numba's thread count. Below 64 active rows one thread is used.

    Returns
    -------
    numpy.ndarray
        ``Z``, shape (len(seeds), n); the same numbers whatever ``threads``.
    """
    Z = np.zeros((len(seeds), n))
    idx = [i for i in range(len(seeds)) if active is None or active[i]]

    def fill(ids: list[int]) -> None:
        for i in ids:
            np.random.Generator(np.random.PCG64(int(seeds[i]))).standard_normal(n, out=Z[i])

    threads = threads or numba.config.NUMBA_NUM_THREADS
    if threads <= 1 or len(idx) < 64:
        fill(idx)
    else:
        parts = [idx[j::threads] for j in range(threads)]
        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(fill, parts))
    return Z


def metric_windows(r: np.ndarray, ts: float, step_end: float | None,
                   track_start: float, track_end: float | None) -> np.ndarray:
    """The metric windows (in samples) of the reference ``r`` at ``ts`` s, for :func:`run_vectors`.

    The step window is ``[k0, round(step_end/ts))`` with ``k0`` after the
    largest jump of ``r`` in it; the tracking window ``[track_start, track_end)``
    in s (None: to the end).
    """
    n = r.size
    k1 = n if step_end is None else min(n, int(round(step_end / ts)))
    if k1 < 1:
        raise ValueError(f"step_end must be > 0 s, got {step_end!r}")
    rs = r[:k1]
    dr = np.abs(np.diff(rs))
    k0 = int(np.argmax(dr)) + 1 if np.any(dr > 0) else 0
    rf = float(rs[-1])
    rb = float(rs[k0 - 1]) if k0 > 0 else 0.0
    ntail = max(1, int(round(0.1 * k1)))
    kt0 = int(math.ceil(track_start / ts - 1e-9))
    kt1 = n if track_end is None else min(n, int(round(track_end / ts)))
    kq = k1 - max(1, min((k1 - k0) // 2, int(round(JUDGE_WINDOW / ts))))
    w = np.zeros(W_LEN)
    w[:] = [k0, k1, kt0, kt1, rf, rb, ts, k1 - ntail, kq]
    return w


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------
@dataclass
class BatchResult:
    """Metrics of N closed loops (and, with ``record=True``, their traces).

    Parameters
    ----------
    metrics : numpy.ndarray
        Shape (N, len(METRICS)); column names in :data:`METRICS` (seconds,
        percent, N, N s as in :mod:`pfcdob.metrics`; ``unstable`` and
        ``oscillating`` are 0/1).
    n_steps : int
        Samples per scenario.
    ts : float
        Sample time in s.
    sim_time, noise_time : float
        Wall time in s of the compiled simulation and of drawing the noise.
    y, u, d_hat, prediction : numpy.ndarray or None
        Traces (N, n_steps) if recorded; ``prediction[i, k]`` is yp^ made at k - d.
    """

    metrics: np.ndarray
    n_steps: int
    ts: float
    sim_time: float
    noise_time: float
    y: np.ndarray | None = None
    u: np.ndarray | None = None
    d_hat: np.ndarray | None = None
    prediction: np.ndarray | None = None

    @property
    def n_scenarios(self) -> int:
        """Number of closed loops N."""
        return int(self.metrics.shape[0])

    def column(self, name: str) -> np.ndarray:
        """One metric for all scenarios.

        Parameters
        ----------
        name : str
            A column name of :data:`METRICS`, e.g. ``"settling_time"``.

        Returns
        -------
        numpy.ndarray
            Shape (N,), a view of :attr:`metrics`.

        Raises
        ------
        ValueError
            If ``name`` is not in :data:`METRICS`.
        """
        if name not in METRICS:
            raise ValueError(f"unknown metric {name!r}; choose from {', '.join(METRICS)}")
        return self.metrics[:, METRICS.index(name)]

    @property
    def scenario_steps_per_second(self) -> float:
        """Closed-loop samples simulated per second of wall time (simulation only)."""
        return self.n_scenarios * self.n_steps / self.sim_time if self.sim_time > 0 else math.inf

    def as_dicts(self) -> list[dict[str, float]]:
        """One ``{metric: value}`` dict per scenario."""
        return [dict(zip(METRICS, map(float, row), strict=True)) for row in self.metrics]


# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
def run_vectors(CS: np.ndarray, CP: np.ndarray, FP: np.ndarray, UI: np.ndarray,
                Z: np.ndarray, ref: np.ndarray, win: np.ndarray, *, record: bool = False,
                parallel: bool = True, block: int = BLOCK, preview_horizon: int = 0
                ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
    """The compiled engine on prepared arrays (the layer :func:`run_batch` and sweeps use).

    Parameters
    ----------
    CS : numpy.ndarray
        Controller states, shape (N, *), one row per scenario (rows of
        :func:`controller_vectors`, zero-padded); modified in place when C-contiguous.
    CP : numpy.ndarray
        Controller parameter vectors, shape (N, *).
    FP : numpy.ndarray
        Finger parameter vectors, shape (N, F_LEN) (:attr:`FingerSpec.params`).
    UI : numpy.ndarray
        Initial inputs in MPa, shape (N,).
    Z : numpy.ndarray
        Standard-normal noise, shape (N, n+1) (:func:`draw_noise`): column 0 at
        reset, column k+1 at step k.
    ref : numpy.ndarray
        Reference in N, shared by all scenarios: shape (n,), or (n + H,) with a
        preview horizon H (the last H samples are only previewed).
    win : numpy.ndarray
        Metric windows in samples (step window, tracking window, step size,
        ``ts``), as ``metric_windows`` builds them.
    record : bool
        Also return the traces.
    parallel : bool
        Run blocks in parallel over the cores (``numba.prange``).
    block : int
        Scenarios stepped together at most (structure-of-arrays); a block also
        ends where the finger's ``n_sub`` changes.
    preview_horizon : int
        H: the controller sees ``ref[k:k+H]`` as the future setpoint (0: held).

    Returns
    -------
    metrics : numpy.ndarray
        Shape (N, len(METRICS)), columns :data:`METRICS`.
    traces : tuple of numpy.ndarray or None
        With ``record``, ``(y, u, d_hat, prediction)`` each (N, n); else None.

    Raises
    ------
    ValueError
        If ``Z`` is not of shape (N, n+1).
    """
    N = CS.shape[0]
    H = int(preview_horizon)
    n = ref.shape[0] - H
    if H < 0 or n < 1:
        raise ValueError(f"preview_horizon must be in [0, len(ref)), got {preview_horizon!r}")
    if Z.shape != (N, n + 1):
        raise ValueError(f"noise must have shape ({N}, {n + 1}), got {Z.shape}")
    out = np.zeros((N, N_METRICS))
    if record:
        YR, UR, DR = np.zeros((N, n)), np.zeros((N, n)), np.zeros((N, n))
        PR = np.full((N, n), np.nan)
    else:
        YR = UR = DR = PR = np.zeros((1, 1))
    fn = _run_parallel if parallel else _run_serial
    fn(np.ascontiguousarray(CS), np.ascontiguousarray(CP), np.ascontiguousarray(FP),
       np.ascontiguousarray(UI, dtype=float), np.ascontiguousarray(Z),
       np.ascontiguousarray(ref, dtype=float), H, win, out, YR, UR, DR, PR, record,
       _block_starts(FP, block))
    return out, ((YR, UR, DR, PR) if record else None)


def _set_limits(CP: np.ndarray, u_limits: Sequence[tuple[float, float]]) -> None:
    """Each row's input limits, in its own parameters and in every row of its schedule."""
    lim = np.asarray(u_limits, dtype=float)
    if lim.shape != (CP.shape[0], 2) or not np.all(lim[:, 0] <= lim[:, 1]) \
            or np.any(np.isnan(lim)):
        raise ValueError(f"u_limits must be one (u_min, u_max) pair per scenario with "
                         f"u_min <= u_max, got shape {lim.shape}")
    cols = (kernels.C_HEAD + kernels.P_UMIN, kernels.C_HEAD + kernels.P_UMAX)
    for i in range(CP.shape[0]):
        row = CP[i]
        row[cols[0]], row[cols[1]] = lim[i]
        base = int(kernels.base_length(row))
        if base < row.size and row[base] == kernels.SCHED_MARK:  # the table's rows too
            ng = int(row[base + 2])  # grid points: the table's rows, each ``base`` long
            start = base + 3 + ng
            table = row[start:start + ng * base].reshape(ng, base)
            table[:, cols[0]], table[:, cols[1]] = lim[i]


def run_batch(
    controllers: Sequence[Any],
    fingers: Sequence[Any],
    reference: Any,
    duration: float,
    *,
    ts: float | None = None,
    step_end: float | None = None,
    track_start: float = 0.0,
    track_end: float | None = None,
    record: bool = False,
    parallel: bool = True,
    chunk: int = 2048,
    progress: Callable[[int, int], None] | None = None,
    preview: bool = False,
    u_limits: Sequence[tuple[float, float]] | None = None,
) -> BatchResult:
    """Simulate N closed loops, controller ``i`` against finger ``i``.

    Parameters
    ----------
    controllers : sequence of PFCDOB
        Compiled (first-order) controllers, one per scenario; PFC alone is
        ``PFCDOB(..., dob=False)``. They are reset; their own state is not used
        or changed by the run.
    fingers : sequence of BalloonFinger or FingerSpec
        The plants (per-scenario parameters and noise seeds), or one finger
        for all scenarios.
    reference : float, array, callable, Step or Sinusoid
        Shared setpoint, sampled at ``k ts`` (see :func:`pfcdob.loop.reference_signal`).
    duration : float
        Length in s; ``round(duration / ts)`` samples.
    ts : float, optional
        Sample time in s; default the controllers' (all must agree with the fingers').
    step_end : float, optional
        End of the step window in s (default: the whole run).
    track_start, track_end : float
        Tracking-error window in s (default: the whole run).
    record : bool
        Keep full traces (memory N x n x 4 floats).
    parallel : bool
        Spread scenarios over the cores (``numba.prange``).
    chunk : int
        Scenarios per call of the engine (bounds the noise memory).
    progress : callable, optional
        ``progress(done, total)`` after each chunk.
    preview : bool
        The controllers see the future setpoint (a known reference), as
        ``simulate(..., preview=True)``.
    u_limits : sequence of (float, float), optional
        Scenario ``i``'s input limits ``(u_min, u_max)``, in place of its controller's
        own: the limits enter the kernel only as its clip (a design does not depend on
        them), so one designed controller, repeated, runs against N fingers of N
        regulator ranges exactly as N designs would (tests/test_batch.py), without
        designing N times.

    Returns
    -------
    BatchResult

    Raises
    ------
    ValueError
        For no scenarios, mismatched lengths or sample times, or a bad duration.
    """
    N = len(controllers)
    if N < 1:
        raise ValueError("need at least one scenario (controllers is empty)")
    if isinstance(fingers, FingerSpec) or hasattr(fingers, "kernel_vectors"):
        fingers = [fingers] * N
    if len(fingers) != N:
        raise ValueError(f"got {N} controllers but {len(fingers)} fingers")
    specs = [f if isinstance(f, FingerSpec) else FingerSpec.from_finger(f) for f in fingers]
    cts = float(getattr(controllers[0], "ts", ts if ts is not None else 0.002))
    ts = cts if ts is None else float(ts)
    for f in fingers:
        fts = getattr(f, "ts", None)
        if fts is not None and abs(fts - ts) > 1e-12:
            raise ValueError(f"finger ts ({fts!r}) differs from controller ts ({ts!r})")
    for c in controllers:
        if abs(float(getattr(c, "ts", ts)) - ts) > 1e-12:
            raise ValueError(f"controller ts ({c.ts!r}) differs from ts ({ts!r})")
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    n = int(round(duration / ts))
    if n < 2:
        raise ValueError(f"duration ({duration!r} s) must cover at least two samples")
    H = max(int(c.preview_horizon) for c in controllers) if preview else 0
    r_ext = reference_signal(reference, n + H, ts)
    r = r_ext[:n]
    win = metric_windows(r, ts, step_end, track_start, track_end)
    once: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # a controller repeated: once
    vecs = []
    for c in controllers:
        if id(c) not in once:
            once[id(c)] = controller_vectors(c)
        vecs.append(once[id(c)])
    CS_all = stack_rows([v[0] for v in vecs])
    CP_all = stack_rows([v[1] for v in vecs])
    if u_limits is not None:
        _set_limits(CP_all, u_limits)
    FP_all = np.stack([s.params for s in specs])
    UI_all = np.array([s.u_init for s in specs])
    seeds = [s.seed for s in specs]
    metrics = np.zeros((N, N_METRICS))
    traces: list[list[np.ndarray]] = [[], [], [], []]
    sim_time = noise_time = 0.0
    chunk = max(1, int(chunk))
    for a in range(0, N, chunk):
        b = min(N, a + chunk)
        t0 = time.perf_counter()
        Z = draw_noise(seeds[a:b], n + 1, FP_all[a:b, fk.F_NOISE] > 0.0)
        t1 = time.perf_counter()
        out, tr = run_vectors(CS_all[a:b].copy(), CP_all[a:b], FP_all[a:b], UI_all[a:b], Z,
                              r_ext, win, record=record, parallel=parallel, preview_horizon=H)
        t2 = time.perf_counter()
        noise_time += t1 - t0
        sim_time += t2 - t1
        metrics[a:b] = out
        if tr is not None:
            for lst, arr in zip(traces, tr, strict=True):
                lst.append(arr)
        if progress is not None:
            progress(b, N)
    res = BatchResult(metrics=metrics, n_steps=n, ts=ts, sim_time=sim_time,
                      noise_time=noise_time)
    if record:
        res.y, res.u, res.d_hat, res.prediction = (np.concatenate(t) for t in traces)
    return res


def compile_engine(parallel: tuple[bool, ...] = (True, False)) -> float:
    """Compile (or load from the cache) every engine kernel; returns the seconds taken.

    Parameters
    ----------
    parallel : tuple of bool
        The engine's forms to compile: over the cores (``True``), on one (``False``).
    """
    from pfcdob.finger import FingerParams
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB

    t0 = time.perf_counter()
    ctl = PFCDOB(FOPDT(30.0, 0.15, 0.02), 0.002, 0.1, u_min=-0.4, u_max=0.2)
    S, P = controller_vectors(ctl)
    kernels.base_length(P)  # called from Python too (_set_limits), not only by the engine
    FP = fk.finger_params(FingerParams())[None, :]
    ref = np.ones(4)
    win = metric_windows(ref, 0.002, None, 0.0, None)
    for par in parallel:
        for rec in (True, False):
            run_vectors(S[None, :].copy(), P[None, :], FP, np.zeros(1), np.zeros((1, 5)), ref,
                        win, record=rec, parallel=par)
    return time.perf_counter() - t0
