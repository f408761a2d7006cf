"""Predictive Functional Control with dead time (Satoh's formulation).

The controller runs an independent (parallel) discrete model of the plant,
fed with the input actually applied, predicts the plant output ``d`` samples
ahead with a Smith-type correction, and chooses the input so that the
predicted output meets an exponential reference trajectory at a few
coincidence points. All of it reduces to a linear law whose gains are
computed once in the constructor (docs/algorithms.md §3); :meth:`PFC.step` is a few
multiply-adds.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pfcdob import _kernels as kernels
from pfcdob import _validate
from pfcdob._validate import check_preview, check_sample
from pfcdob.models import DiscreteModel, check_positive, discretize

__all__ = ["MAX_HORIZON_SAMPLES", "PFC", "PFCGains", "default_coincidence_points"]

#: the longest prediction horizon (the largest coincidence point) PFC designs for: the
#: design holds a few arrays of this length (a longer T_CLRT/ts would need gigabytes)
MAX_HORIZON_SAMPLES = 1_000_000

_NO_PREVIEW = kernels.NO_PREVIEW
_pfc1_step = kernels.pfc1_step


def clip_input(u: float, u_min: float, u_max: float, u_last: float, du: float) -> float:
    """Clip ``u`` to ``[u_min, u_max]`` and to ``u_last +- du`` (the rate limit per sample).

    The pure-Python twin of :func:`pfcdob._kernels.clip_input` for the general path.
    """
    lo = u_min if u_min > u_last - du else u_last - du
    hi = u_max if u_max < u_last + du else u_last + du
    return lo if u < lo else (hi if u > hi else u)


def default_coincidence_points(tclrt: float, ts: float) -> list[int]:
    """The paper's eq. (3): ``h = (T_CLRT/(3 Ts), T_CLRT/(2 Ts), T_CLRT/Ts)``.

    Each value is rounded down (floor, as published PFC designers do), made at
    least 1, and duplicates are dropped.

    Parameters
    ----------
    tclrt : float
        Desired closed-loop response time T_CLRT in s.
    ts : float
        Sample time in s.

    Examples
    --------
    >>> default_coincidence_points(0.1, 0.002)
    [16, 25, 50]
    """
    ratio = check_positive("tclrt", tclrt) / check_positive("ts", ts)
    pts = sorted({max(1, int(math.floor(ratio / div + 1e-9))) for div in (3.0, 2.0, 1.0)})
    return pts


def check_horizon(ts: float, tclrt: float) -> tuple[float, float]:
    """``(ts, tclrt)`` as floats, each finite and positive, T_CLRT longer than one sample;
    else a one-line ValueError naming the value.

    Parameters
    ----------
    ts : float
        Sample time [s].
    tclrt : float
        Closed-loop response time T_CLRT [s].
    """
    ts = check_positive("ts", ts)
    tclrt = check_positive("tclrt", tclrt)
    if tclrt <= ts:
        raise ValueError(f"tclrt ({tclrt!r} s) must be > ts ({ts!r} s)")
    return ts, tclrt


@dataclass(frozen=True)
class PFCGains:
    """The offline gains of the PFC law (see :class:`PFC`).

    For ``error_degree=0`` and a constant setpoint the law is
    ``u(k) = k0 (c - y(k)) + vx . x(k) + vxd . x(k-d)`` with ``vxd = k0 C``.
    In general ``u(k) = nu . c(k+d+h) + setpoint_now_gain c(k+d) + vx . x(k) +
    error_gains . e(k-w)``, ``nu`` being the first row of ``pinv(Y_B)``
    (``Y_B = basis_responses``), and the prediction is
    ``yp^(k+d) = C x(k) + prediction_error_gains . e(k-w)``.

    Parameters
    ----------
    k0 : float
        Gain on ``c - y(k)`` (constant setpoint, error degree 0).
    vx, vxd : numpy.ndarray
        Gains on the model state x(k) and on x(k-d) (``vxd = k0 C``).
    nu : numpy.ndarray
        First row of ``pinv(Y_B)``: the gains on the setpoints c(k+d+h_j).
    coincidence : tuple of int
        Coincidence points h_j in samples.
    alpha : float
        ``exp(-3 ts / T_CLRT)``.
    n_basis : int
        Number of basis functions.
    delay : int
        Dead time d in samples.
    error_gains, prediction_error_gains : numpy.ndarray
        Gains on the past model errors e(k-w) in the law and in the prediction.
    setpoint_now_gain : float
        Gain on c(k+d), ``-(nu . alpha^h)``.
    basis_responses : numpy.ndarray
        ``Y_B[j, m]``, the zero-state basis responses at the coincidence points.
    """

    k0: float
    vx: np.ndarray
    vxd: np.ndarray
    nu: np.ndarray
    coincidence: tuple[int, ...]
    alpha: float
    n_basis: int
    delay: int
    error_gains: np.ndarray
    prediction_error_gains: np.ndarray
    setpoint_now_gain: float
    basis_responses: np.ndarray


class PFC:
    """Predictive Functional Control of a stable SISO plant with dead time.

    Parameters
    ----------
    model : FOPDT, control.TransferFunction or control.StateSpace
        The plant model. Continuous models are discretised by ZOH at ``ts``;
        discrete ones must have ``dt == ts``. Must be asymptotically stable.
    ts : float
        Sample time in s (default 0.002).
    tclrt : float
        Desired closed-loop 95 % response time ``T_CLRT`` in s, > ts. Sets
        ``alpha = exp(-3 ts / tclrt)``.
    delay : float, optional
        Dead time in s; defaults to the FOPDT's delay, or 0 for LTI objects.
        Rounded to ``d`` whole samples.
    n_basis : int
        Number of polynomial basis functions ``i^m``, m = 0..n_basis-1 (1:
        step, 2: step+ramp, ...). At most the number of coincidence points.
    coincidence : sequence of int, optional
        Coincidence points in samples (each >= 1). Default: the paper's eq. (3)
        via :func:`default_coincidence_points`.
    error_degree : int
        Degree of the polynomial extrapolation of the model error (0: held
        constant).
    error_window : int, optional
        Number of past errors fitted when ``error_degree >= 1``
        (default ``max(10, 2 (error_degree + 1))``).
    u_min, u_max : float, optional
        Input limits (plant input units). The model is fed the clipped input.
    rate_limit : float, optional
        Maximum input rate in units/s.

    Notes
    -----
    Timing: at sample k the caller passes the setpoint and the measurement
    y(k); :meth:`step` returns u(k), which is applied until k+1. The model has
    no feedthrough. ``prediction`` is ``yp^(k+d) = y(k) + yM(k) - yM(k-d)``
    (with ``error_degree >= 1`` the extrapolated error at k+d replaces the
    current one).

    With a previewed setpoint (``step(..., preview=seq)``) ``seq[i]`` is the
    setpoint at k+i; the law uses ``seq[d]`` and ``seq[d+h_j]`` (held at the
    last value if the sequence is shorter). :attr:`preview_horizon` is the
    length that suffices.

    Raises
    ------
    ValueError
        For bad parameters (naming the argument), an unstable or marginally
        stable model (PFC with a parallel model assumes stability; an
        integrating plant needs a decomposition pfcdob does not offer), and,
        from :meth:`step`, a non-finite setpoint or measurement (the state is
        left unchanged).

    Examples
    --------
    >>> import pfcdob
    >>> pfc = pfcdob.PFC(pfcdob.FOPDT(30.0, 0.15, 0.02), ts=0.002, tclrt=0.1)
    >>> pfc.gains.coincidence
    (16, 25, 50)
    >>> u = pfc.step(1.0, 0.0)
    >>> round(u, 6) == round(pfc.gains.k0 * 1.0, 6)
    True
    """

    def __init__(
        self,
        model: Any,
        ts: float = 0.002,
        tclrt: float = 0.1,
        *,
        delay: float | None = None,
        n_basis: int = 1,
        coincidence: Sequence[int] | None = None,
        error_degree: int = 0,
        error_window: int | None = None,
        u_min: float | None = None,
        u_max: float | None = None,
        rate_limit: float | None = None,
    ) -> None:
        ts, tclrt = check_horizon(ts, tclrt)
        if isinstance(n_basis, bool) or int(n_basis) != n_basis or n_basis < 1:
            raise ValueError(f"n_basis must be an integer >= 1, got {n_basis!r}")
        n_basis = int(n_basis)
        if isinstance(error_degree, bool) or int(error_degree) != error_degree or error_degree < 0:
            raise ValueError(f"error_degree must be an integer >= 0, got {error_degree!r}")
        error_degree = int(error_degree)
        self.u_min, self.u_max = _validate.limits(u_min, u_max)
        self.rate_limit = _validate.rate(rate_limit)

        if isinstance(model, DiscreteModel) and delay is not None:
            raise ValueError("delay must not be given with a DiscreteModel (it has its own)")
        dm = model if isinstance(model, DiscreteModel) else discretize(model, ts, delay)
        if abs(dm.ts - ts) > 1e-12:
            raise ValueError(f"discrete model has ts={dm.ts!r} but ts={ts!r}")
        rho = float(np.max(np.abs(dm.poles())))
        if not rho < 1.0 - 1e-9:
            raise ValueError(
                "model must be asymptotically stable (all discrete poles inside the unit "
                f"circle); spectral radius is {rho:.12g}. PFC runs an independent parallel "
                "model, which requires a stable plant: unstable or integrating models are "
                "not supported"
            )

        if coincidence is None:
            if tclrt / ts > MAX_HORIZON_SAMPLES:  # before any int(): tclrt may be 1e308
                raise ValueError(
                    f"the prediction horizon is {tclrt / ts:.3g} samples (tclrt / ts = "
                    f"{tclrt:g} s / {ts:g} s), above the limit of {MAX_HORIZON_SAMPLES:,}: "
                    "use a smaller tclrt or a larger ts")
            h = default_coincidence_points(tclrt, ts)
        else:
            try:
                h = [int(v) for v in coincidence]
            except (TypeError, ValueError):
                raise ValueError(
                    f"coincidence must be a sequence of integers, got {coincidence!r}"
                ) from None
            if any(int(v) != v for v in coincidence):
                raise ValueError(f"coincidence points must be integers, got {coincidence!r}")
            if not h:
                raise ValueError("coincidence must contain at least one point")
            if min(h) < 1:
                raise ValueError(f"coincidence points must be >= 1, got {list(coincidence)!r}")
            if len(set(h)) != len(h):
                raise ValueError(f"coincidence points must be distinct, got {list(coincidence)!r}")
        if max(h) > MAX_HORIZON_SAMPLES:
            raise ValueError(
                f"the prediction horizon is {max(h):,} samples (tclrt / ts = "
                f"{tclrt:g} s / {ts:g} s, or the largest coincidence point), above the limit "
                f"of {MAX_HORIZON_SAMPLES:,}: use a smaller tclrt or a larger ts"
            )
        if n_basis > len(h):
            raise ValueError(
                f"n_basis ({n_basis}) must not exceed the number of coincidence points "
                f"({len(h)}: {h})"
            )
        if error_degree == 0:
            window = 1
        else:
            window = max(10, 2 * (error_degree + 1)) if error_window is None else int(error_window)
            if window < error_degree + 1:
                raise ValueError(
                    f"error_window ({window}) must be >= error_degree + 1 ({error_degree + 1})"
                )
        if error_degree == 0 and error_window not in (None, 1):
            raise ValueError("error_window applies only with error_degree >= 1")

        self.ts = ts
        self.tclrt = tclrt
        self.model = dm
        self.delay_samples = dm.delay
        self.n_basis = n_basis
        self.error_degree = error_degree
        self.error_window = window
        self.gains = _design(dm, tclrt, h, n_basis, error_degree, window)
        self.preview_horizon = dm.delay + max(h) + 1
        self._du = self.rate_limit * ts
        impl = _CompiledPFC if (dm.order == 1 and error_degree == 0) else _PythonPFC
        self._impl: _CompiledPFC | _PythonPFC = impl(self)
        self.reset()

    # -- per-step protocol ---------------------------------------------------------------

    def reset(self, u0: float = 0.0, y0: float | None = None) -> None:
        """Return to rest, or start at a steady operating point (bumpless start).

        Parameters
        ----------
        u0 : float
            The input the plant has been held at (MPa); within the limits.
        y0 : float, optional
            The measurement there (N); default the model's steady output
            ``K u0``. The model is set at rest with input ``u0`` for ever, its
            histories filled and the last input ``u0``, so that
            ``step(y0, y0)`` returns ``u0``: holding the operating point moves
            nothing. ``reset()`` is the rest at zero.

        Raises
        ------
        TypeError, ValueError
            For a non-real or non-finite value, or ``u0`` beyond the limits.
        """
        u0, y0 = _validate.operating_point(u0, y0, self.gain, self.u_min, self.u_max)
        self._impl.reset()
        if u0 != 0.0 or y0 != 0.0:
            self._impl.set_steady(u0, u0, y0)
        self.prediction = y0
        self.u = u0
        self.d_hat = 0.0  # no observer: the Controller protocol's estimate is always 0
        self._y = y0

    @property
    def gain(self) -> float:
        """The steady-state gain of the (discrete) internal model, K."""
        return steady_gain(self.model)

    def compute(
        self, setpoint: float, y: float, preview: Sequence[float] | None = None
    ) -> float:
        """The unconstrained PFC input for this sample; does not advance the model.

        Follow with :meth:`update` (the input the model should see). Used by
        compositions such as :class:`pfcdob.PFCDOB`; most callers use
        :meth:`step`.

        Parameters
        ----------
        setpoint : float
            The setpoint c(k) (N).
        y : float
            The measurement y(k) (N).
        preview : sequence of float, optional
            Future setpoints, ``preview[i]`` at k+i (held at its last value
            beyond its end); ``None`` holds the setpoint constant.
        """
        setpoint, y = check_sample(setpoint, y)
        if preview is not None:
            preview = check_preview(preview)
        u, self.prediction = self._impl.compute(setpoint, y, preview)
        self._y = y
        return u

    def update(self, u_model: float) -> None:
        """Advance the internal model by one sample with input ``u_model``.

        Parameters
        ----------
        u_model : float
            The input the model sees over this sample (MPa).
        """
        self._impl.update(u_model)

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None = None) -> float:
        """One control sample: measurement ``y(k)`` in, applied input ``u(k)`` out.

        The input is clipped to ``[u_min, u_max]`` and the rate limit, and the
        clipped value is fed to the internal model (no windup).

        Parameters
        ----------
        setpoint : float
            The setpoint c(k) (N).
        y : float
            The measurement y(k) (N).
        preview : sequence of float, optional
            Future setpoints, ``preview[i]`` at k+i (held at its last value
            beyond its end); ``None`` holds the setpoint constant.

        Returns
        -------
        float
            The applied input u(k).

        Raises
        ------
        TypeError, ValueError
            For a setpoint or measurement that is not a finite number (the
            state is left unchanged).
        """
        setpoint, y = check_sample(setpoint, y)
        if preview is not None:
            preview = check_preview(preview)
        u, self.prediction = self._impl.step(setpoint, y, preview)
        self._y = y
        self.u = u
        return u

    def kernel_params(self) -> np.ndarray | None:
        """The parameter vector of the compiled kernel (a copy), or ``None`` if not compiled.

        First-order models with ``error_degree=0`` run :mod:`pfcdob._kernels`;
        :class:`pfcdob.PFCDOB` and the batch engine build their own state on it.
        """
        return self._impl.params.copy() if isinstance(self._impl, _CompiledPFC) else None

    def to_lti(self, preview: bool = False) -> Any:
        """The linear part as a discrete python-control ``StateSpace`` at Ts (limits ignored).

        Parameters
        ----------
        preview : bool, default False
            False: inputs ``(r, y)``, the setpoint held. True: inputs
            ``(r(k + H - 1), y)`` with H = :attr:`preview_horizon`, the same
            as ``step(r(k), y, preview=r[k:k+H])``.

        Returns
        -------
        control.StateSpace
            One output, ``u``. See :func:`pfcdob.analysis.to_lti`.
        """
        from pfcdob.analysis import pfc_lti

        return pfc_lti(self, preview)

    def __copy__(self) -> PFC:
        # a copy is an independent controller: same design, its own state
        return copy.deepcopy(self)

    # -- introspection ------------------------------------------------------------------

    @property
    def compiled(self) -> bool:
        """Whether :meth:`step` runs the compiled first-order kernel."""
        return isinstance(self._impl, _CompiledPFC)

    @property
    def state(self) -> np.ndarray:
        """The internal model state x(k) (a copy)."""
        return self._impl.state()

    @property
    def model_error(self) -> float:
        """e(k) = y(k) - yM(k-d) of the last step: the measurement minus the aligned model."""
        return self._impl.error()

    @property
    def model_output(self) -> float:
        """yM(k-d) of the last step: the parallel model's own output aligned with y(k).

        Without a DOB it settles at the model's gain times the input, so it
        differs from the measurement when the plant's gain differs (the
        paper's Fig. 8 "predicted output").
        """
        return self._y - self._impl.error()

    def __repr__(self) -> str:
        return (
            f"PFC(order={self.model.order}, ts={self.ts!r}, tclrt={self.tclrt!r}, "
            f"delay={self.delay_samples} samples, n_basis={self.n_basis}, "
            f"coincidence={list(self.gains.coincidence)}, error_degree={self.error_degree}, "
            f"u_min={self.u_min!r}, u_max={self.u_max!r})"
        )



class _CompiledPFC:
    """PFC on the compiled first-order kernel (:func:`pfcdob._kernels.pfc1_step`)."""

    def __init__(self, pfc: PFC) -> None:
        g = pfc.gains
        dm = pfc.model
        d = pfc.delay_samples
        self.params = kernels.pfc1_params(
            float(g.k0), float(g.vx[0]), float(dm.A[0, 0]), float(dm.B[0]), float(dm.C[0]),
            pfc.u_min, pfc.u_max, pfc._du, d, float(g.setpoint_now_gain),
            np.asarray(g.nu, dtype=float), np.array([d + h for h in g.coincidence], dtype=float),
        )
        self.s = kernels.pfc1_state(d)

    def reset(self) -> None:
        self.s[:] = 0.0

    def set_steady(self, u_model: float, u_last: float, y0: float) -> None:
        kernels.pfc1_set_steady(self.s, self.params, u_model, u_last, y0)

    def compute(self, setpoint: float, y: float, preview: Sequence[float] | None
                ) -> tuple[float, float]:
        pv = _NO_PREVIEW if preview is None else preview
        return kernels.pfc1_compute(self.s, self.params, setpoint, y, pv)

    def update(self, u_model: float) -> None:
        kernels.pfc1_update(self.s, self.params, u_model)

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None
             ) -> tuple[float, float]:
        pv = _NO_PREVIEW if preview is None else preview
        return _pfc1_step(self.s, self.params, setpoint, y, pv)

    def state(self) -> np.ndarray:
        return np.array([self.s[kernels.S_X]])

    def error(self) -> float:
        return float(self.s[kernels.S_E])


class _PythonPFC:
    """PFC of any order and error degree, in plain Python on scalars (no numpy per step)."""

    def __init__(self, pfc: PFC) -> None:
        g = pfc.gains
        dm = pfc.model
        self.d = pfc.delay_samples
        self.u_min, self.u_max, self.du = pfc.u_min, pfc.u_max, pfc._du
        self.A = [list(map(float, row)) for row in dm.A]
        self.B = list(map(float, dm.B))
        self.C = list(map(float, dm.C))
        self.vx = list(map(float, g.vx))
        self.k0 = float(g.k0)
        self.eg = list(map(float, g.error_gains))
        self.cg = list(map(float, g.nu))  # gains on the previewed setpoints c(k+d+h_j)
        self.cg0 = float(g.setpoint_now_gain)
        self.cidx = [self.d + h for h in g.coincidence]
        # extrapolated error at k+d (for the prediction) when error_degree >= 1
        self.pe = list(map(float, g.prediction_error_gains))
        self.order = dm.order
        self.window = pfc.error_window

    def reset(self) -> None:
        n = self.order
        self.x = [0.0] * n
        self.x_next = [0.0] * n
        self.ym_buf = [0.0] * (self.d + 1)
        self.ym_idx = 0
        self.e_buf = [0.0] * self.window
        self.e_idx = 0
        self.e_now = 0.0
        self.u_last = 0.0

    def set_steady(self, u_model: float, u_last: float, y0: float) -> None:
        x = steady_state(self.A, self.B, u_model)
        ym = sum(c * v for c, v in zip(self.C, x, strict=True))
        self.x = list(x)
        self.x_next = list(x)
        self.ym_buf = [ym] * (self.d + 1)
        self.e_now = y0 - ym
        self.e_buf = [self.e_now] * self.window
        self.u_last = u_last

    def _setpoint_term(self, setpoint: float, preview: Sequence[float] | None) -> float:
        if preview is None or len(preview) == 0:
            return self.k0 * setpoint
        last = len(preview) - 1
        d = self.d
        acc = self.cg0 * preview[d if d < last else last]
        for gj, idx in zip(self.cg, self.cidx, strict=True):
            acc += gj * preview[idx if idx < last else last]
        return acc

    def compute(self, setpoint: float, y: float, preview: Sequence[float] | None
                ) -> tuple[float, float]:
        x = self.x
        ym = 0.0
        acc = 0.0
        for ci, vi, xi in zip(self.C, self.vx, x, strict=True):
            ym += ci * xi
            acc += vi * xi
        ymd = self.ym_buf[(self.ym_idx + 1) % len(self.ym_buf)]
        e = y - ymd
        self.e_now = e
        # error history, newest first: e(k), e(k-1), ...
        eb = self.e_buf
        W = len(eb)
        i0 = self.e_idx
        acc += self.eg[0] * e
        pe = self.pe[0] * e
        for w in range(1, W):
            ew = eb[(i0 - w + 1) % W]
            acc += self.eg[w] * ew
            pe += self.pe[w] * ew
        return acc + self._setpoint_term(setpoint, preview), ym + pe

    def update(self, u_model: float) -> None:
        x = self.x
        new = self.x_next
        for i, row in enumerate(self.A):
            s = self.B[i] * u_model
            for aij, xj in zip(row, x, strict=True):
                s += aij * xj
            new[i] = s
        ym = 0.0
        for i, v in enumerate(new):
            x[i] = v
            ym += self.C[i] * v
        buf = self.ym_buf
        idx = (self.ym_idx + 1) % len(buf)
        buf[idx] = ym
        self.ym_idx = idx
        eb = self.e_buf
        j = (self.e_idx + 1) % len(eb)
        eb[j] = self.e_now
        self.e_idx = j

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None
             ) -> tuple[float, float]:
        u, pred = self.compute(setpoint, y, preview)
        u = clip_input(u, self.u_min, self.u_max, self.u_last, self.du)
        self.update(u)
        self.u_last = u
        return u, pred

    def state(self) -> np.ndarray:
        return np.array(self.x)

    def error(self) -> float:
        return self.e_now


def steady_state(A: Any, B: Any, u: float) -> list[float]:
    """The state at rest of ``x+ = A x + B u`` under a constant ``u``: ``(I - A)^-1 B u``.

    Raises
    ------
    ValueError
        If the model has a pole at z = 1 (an integrator: no rest with u != 0).
    """
    A = np.asarray(A, dtype=float)
    M = np.eye(A.shape[0]) - A
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, float(np.max(np.abs(A)))) ** A.shape[0]:
        raise ValueError("the model has a pole at z = 1 (an integrator): it has no steady "
                         "operating point to reset to")
    return [float(v) for v in np.linalg.solve(M, np.asarray(B, dtype=float) * u)]


def steady_gain(dm: DiscreteModel) -> float:
    """The steady-state gain ``C (I - A)^-1 B`` of a discrete model (nan for an integrator)."""
    try:
        x = steady_state(dm.A, dm.B, 1.0)
    except ValueError:
        return math.nan
    return float(np.dot(np.asarray(dm.C, dtype=float), x))


def _error_extrapolation(d: int, horizons: Sequence[int], degree: int, window: int) -> np.ndarray:
    """Matrix L with ê(k+d+h_j) = sum_w L[j, w] e(k-w), by least-squares polynomial fit."""
    if degree == 0:
        return np.ones((len(horizons), 1))
    scale = float(window)
    tau_fit = -np.arange(window, dtype=float) / scale
    V = np.vander(tau_fit, degree + 1, increasing=True)
    tau_eval = (d + np.asarray(horizons, dtype=float)) / scale
    E = np.vander(tau_eval, degree + 1, increasing=True)
    return E @ np.linalg.pinv(V)


def basis_responses(dm: DiscreteModel, h: Sequence[int], n_basis: int) -> np.ndarray:
    """Y_B[j, m] = sum_{q=0}^{h_j-1} C A^{h_j-1-q} B (q/h_max)^m, the zero-state basis responses."""
    hmax = max(h)
    scale = float(hmax) if n_basis >= 2 else 1.0
    # impulse response g[i] = C A^i B, i = 0..hmax-1: C B a^i for a first-order model,
    # otherwise the model's response to a unit impulse (scipy's lfilter on its transfer
    # function, imported here: scipy.signal loads scipy.stats), shifted by one sample
    if dm.order == 1:
        g = float(dm.C[0] * dm.B[0]) * float(dm.A[0, 0]) ** np.arange(hmax, dtype=float)
    else:
        from scipy import signal

        num, den = dm.tf_coefficients()
        b = np.concatenate([np.zeros(len(den) - len(num)), num])
        impulse = np.zeros(hmax + 1)
        impulse[0] = 1.0
        g = signal.lfilter(b, den, impulse)[1:]
    W = np.vander(np.arange(hmax, dtype=float) / scale, n_basis, increasing=True)
    YB = np.empty((len(h), n_basis))
    for j, hj in enumerate(h):
        YB[j] = g[hj - 1::-1] @ W[:hj]
    return YB


def _design(
    dm: DiscreteModel, tclrt: float, h: Sequence[int], n_basis: int, degree: int, window: int
) -> PFCGains:
    ts = dm.ts
    alpha = math.exp(-3.0 * ts / tclrt)
    h = list(h)
    YB = basis_responses(dm, h, n_basis)
    if np.linalg.matrix_rank(YB) < n_basis:
        raise ValueError(
            "the basis responses at the coincidence points are linearly dependent; choose "
            "other coincidence points or fewer basis functions"
        )
    nu = np.linalg.pinv(YB)[0]
    ah = alpha ** np.asarray(h, dtype=float)
    k0 = float(nu @ (1.0 - ah))
    n = dm.order
    vx = np.zeros(n)
    for j, hj in enumerate(h):
        vx += nu[j] * (ah[j] * dm.C - dm.C @ np.linalg.matrix_power(dm.A, hj))
    L = _error_extrapolation(dm.delay, h, degree, window)
    L0 = _error_extrapolation(dm.delay, [0], degree, window)[0]
    # u = sum_j nu_j [c(k+d+h_j) - a^h_j c(k+d) + a^h_j (yM(k) + ê(k+d)) - C A^h_j x - ê(k+d+h_j)]
    error_gains = (nu * ah).sum() * L0 - nu @ L
    return PFCGains(
        k0=k0,
        vx=vx,
        vxd=k0 * dm.C,
        nu=nu,
        coincidence=tuple(h),
        alpha=alpha,
        n_basis=n_basis,
        delay=dm.delay,
        error_gains=np.asarray(error_gains, dtype=float),
        prediction_error_gains=np.asarray(L0, dtype=float),
        setpoint_now_gain=float(-(nu @ ah)),
        basis_responses=YB,
    )
