"""Loop analysis: the controllers as LTI objects, and the margins of the closed loop.

:func:`to_lti` gives the linear part of :class:`pfcdob.PFC`,
:class:`pfcdob.DisturbanceObserver` or :class:`pfcdob.PFCDOB` (limits ignored,
setpoint held) as a discrete python-control ``StateSpace`` at Ts, built from the
very numbers ``step()`` uses; the controllers' ``to_lti()`` methods call it.

- PFC (inputs ``r, y``, output ``u``): the parallel model ``x+ = A x + B u``, a
  delay line of its output ``C x`` over d samples, the model error
  ``e = y - C x(k-d)`` (and its history when ``error_degree > 0``), and the law
  ``u = vx . x + sum_w eg_w e(k-w) + k0 r``.
- DisturbanceObserver (inputs ``u_prev, y``, output ``d^``): the residual
  ``s = D(z^-1) y - N(z^-1) z^-(d+r-1) u_prev`` filtered by ``Qn / (Qd N)``.
- PFCDOB: ``u = u_pfc - d^``, the PFC's model fed ``u_pfc``, the observer fed
  ``u(k-1)``: ``u = (1 + F_u z^-1)^-1 (P_r r + (P_y - F_y) y)``.

:func:`loop` closes the loop around an LTI plant model (an FOPDT, with its dead
time, or any python-control object) and returns :class:`LoopAnalysis`. See
docs/analysis.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = ["LoopAnalysis", "MeasuredLoop", "loop", "loop_measured", "to_lti"]


@dataclass(frozen=True, eq=False)
class _SS:
    """A discrete state space as plain arrays (``A``, ``B``, ``C``, ``D``, ``dt``): what the
    loop's stability and responses need, without python-control."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float

    @property
    def nstates(self) -> int:
        return int(self.A.shape[0])

    def lti(self) -> Any:
        """The same system as a python-control ``StateSpace``."""
        import control

        return control.ss(self.A, self.B, self.C, self.D, self.dt)


def _as_lti(sys: Any) -> Any:
    """A python-control object for ``sys`` (an :class:`_SS`, or one already)."""
    return sys.lti() if isinstance(sys, _SS) else sys


def _pfc_ss(pfc: Any, k0: float | None = None) -> Any:
    """The PFC's law as a StateSpace with inputs (r, y) and output u (its model input).

    ``k0`` replaces the gain on the setpoint (1.0: the input is the setpoint term itself).
    """
    return _pfc_matrices(pfc, k0).lti()


def _pfc_matrices(pfc: Any, k0: float | None = None) -> _SS:
    """:func:`_pfc_ss` as plain arrays."""
    dm, g = pfc.model, pfc.gains
    A, B, C = (np.atleast_2d(np.asarray(dm.A, dtype=float)),
               np.asarray(dm.B, dtype=float).reshape(-1),
               np.asarray(dm.C, dtype=float).reshape(-1))
    n, d = A.shape[0], int(dm.delay)
    vx = np.asarray(g.vx, dtype=float).reshape(-1)
    eg = np.asarray(g.error_gains, dtype=float).reshape(-1)
    k0 = float(g.k0) if k0 is None else float(k0)
    W = eg.size
    # states: x (n), w_1..w_d (w_j(k) = C x(k-j)), h_1..h_{W-1} (h_j(k) = e(k-j))
    N = n + d + (W - 1)
    iw = n  # w_1 at iw, w_d at iw + d - 1
    ih = n + d
    # e(k) = y - C x(k-d): as a row on the state (and +1 on y)
    e_state = np.zeros(N)
    if d == 0:
        e_state[:n] = -C
    else:
        e_state[iw + d - 1] = -1.0
    # u = vx . x + eg_0 e(k) + sum_{w>=1} eg_w h_w + k0 r
    u_state = np.zeros(N)
    u_state[:n] = vx
    u_state += eg[0] * e_state
    for w in range(1, W):
        u_state[ih + w - 1] += eg[w]
    u_in = np.array([k0, eg[0]])  # on (r, y)
    Am = np.zeros((N, N))
    Bm = np.zeros((N, 2))
    Am[:n, :n] = A
    Am[:n, :] += np.outer(B, u_state)  # x+ = A x + B u
    Bm[:n, :] = np.outer(B, u_in)
    if d > 0:
        Am[iw, :n] = C  # w_1+ = C x
        for j in range(1, d):
            Am[iw + j, iw + j - 1] = 1.0
    if W > 1:
        Am[ih, :] = e_state  # h_1+ = e(k)
        Bm[ih, 1] = 1.0
        for j in range(1, W - 1):
            Am[ih + j, ih + j - 1] = 1.0
    return _SS(Am, Bm, u_state.reshape(1, -1), u_in.reshape(1, -1), float(pfc.ts))


def _dob_polys(dob: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, b_u, b_y)``: the observer ``d^ = (b_u u_prev + b_y y) / a`` as coefficients of
    ``z^-i`` (``a[0] = 1``): the residual ``s = D y - N z^-(lag) u_prev`` filtered by
    ``fnum / fden`` (``u(k-1-lag-i)`` from ``u_prev = u(k-1)``: ``z^-(lag+i)``)."""
    fnum = np.asarray(dob._fnum, dtype=float)
    a = np.concatenate([[1.0], np.asarray(dob._fden, dtype=float)])
    nu = np.concatenate([np.zeros(int(dob._u_lag)), np.asarray(dob._N, dtype=float)])
    return a, -np.convolve(fnum, nu), np.convolve(fnum, np.asarray(dob._D, dtype=float))


def _dob_matrices(dob: Any) -> _SS:
    """The observer's row ``d^ = F_u u_prev + F_y y`` as one realization (inputs
    ``(u_prev, y)``): both share the denominator ``fden``, as the observer filters one
    residual; the observable canonical form in ``z^-1`` (scipy.signal.lfilter's
    transposed direct form)."""
    a, bu, by = _dob_polys(dob)
    m = max(a.size, bu.size, by.size)
    a, bu, by = (np.concatenate([v, np.zeros(m - v.size)]) for v in (a, bu, by))
    b = np.stack([bu, by], axis=1)  # (m, 2): z^-i coefficients of each input
    n = m - 1
    A = np.zeros((n, n))
    C = np.zeros((1, n))
    if n:
        A[:, 0] = -a[1:]
        A[:-1, 1:] = np.eye(n - 1)
        C[0, 0] = 1.0
    B = b[1:] - np.outer(a[1:], b[0])
    return _SS(A, B, C, b[:1].copy(), float(dob.ts))


def _controller_matrices(ctl: Any) -> _SS:
    """The controller ``u = K (r, y)`` of a PFC or PFCDOB (setpoint held) as plain arrays,
    realized as it computes: the PFC's law fed ``(r, y)``, the observer fed ``(u(k-1), y)``
    with ``u(k-1)`` one more state, and ``u = u_pfc - d^``. The same transfer as
    :func:`to_lti` (tested), with the controller's own states."""
    pfc = getattr(ctl, "pfc", ctl)
    P = _pfc_matrices(pfc)
    dob = getattr(ctl, "dob", None)
    if dob is None:
        return P
    F = _dob_matrices(dob)
    n_p, n_d = P.nstates, F.nstates
    N = n_p + n_d + 1
    iq = N - 1  # q(k) = u(k-1)
    # u = Cp xp - Cd xd - Du q + (Dp_r) r + (Dp_y - Dy) y
    C = np.zeros((1, N))
    C[0, :n_p] = P.C[0]
    C[0, n_p:iq] = -F.C[0]
    C[0, iq] = -F.D[0, 0]
    D = np.array([[P.D[0, 0], P.D[0, 1] - F.D[0, 1]]])
    A = np.zeros((N, N))
    B = np.zeros((N, 2))
    A[:n_p, :n_p] = P.A
    B[:n_p] = P.B
    A[n_p:iq, n_p:iq] = F.A
    A[n_p:iq, iq] = F.B[:, 0]
    B[n_p:iq, 1] = F.B[:, 1]
    A[iq] = C[0]  # q+ = u
    B[iq] = D[0]
    return _SS(A, B, C, D, float(ctl.ts))


def _zpoly_tf(num_zinv: Any, den_zinv: Any, ts: float) -> Any:
    """``num(z^-1) / den(z^-1)`` as a python-control TransferFunction in z."""
    import control

    num = np.asarray(num_zinv, dtype=float)
    den = np.asarray(den_zinv, dtype=float)
    m = max(num.size, den.size)
    num = np.concatenate([num, np.zeros(m - num.size)])
    den = np.concatenate([den, np.zeros(m - den.size)])
    return control.tf(num, den, ts)  # both padded to the same degree: z^(m-1) cancels


def _dob_tf(dob: Any) -> tuple[Any, Any]:
    """The observer as two transfer functions: d^ = F_u u_prev + F_y y."""
    a, bu, by = _dob_polys(dob)
    return _zpoly_tf(bu, a, dob.ts), _zpoly_tf(by, a, dob.ts)


def _row(a: Any, b: Any, ts: float) -> Any:
    """The 1 x 2 StateSpace ``[a, b]`` of two SISO systems (no MIMO conversion needed)."""
    import control
    from scipy.linalg import block_diag

    sa, sb = control.ss(a), control.ss(b)
    A = block_diag(sa.A, sb.A) if sa.nstates + sb.nstates else np.zeros((0, 0))
    B = block_diag(sa.B, sb.B) if sa.nstates + sb.nstates else np.zeros((0, 2))
    C = np.hstack([sa.C, sb.C])
    D = np.hstack([sa.D, sb.D])
    return control.ss(A, B.reshape(A.shape[0], 2), C.reshape(1, -1), D.reshape(1, 2), ts)


def _preview_fir(pfc: Any) -> np.ndarray:
    """The setpoint term as taps on the previewed setpoints: ``sum_i c[i] r(k+i)``."""
    g, d = pfc.gains, int(pfc.delay_samples)
    c = np.zeros(int(pfc.preview_horizon))
    c[d] += float(g.setpoint_now_gain)
    for gj, hj in zip(g.nu, g.coincidence, strict=True):
        c[d + int(hj)] += float(gj)
    return c


def _with_preview(P: Any, pfc: Any) -> Any:
    """``P`` (inputs: setpoint term, y) fed by the FIR of the previewed setpoints.

    The input is ``r(k + H - 1)`` (H the preview horizon); a delay line of H - 1
    samples holds the nearer setpoints, ``r(k+i) = r_in(k - (H - 1 - i))``.
    """
    import control

    c = _preview_fir(pfc)
    fir = _zpoly_tf(c[::-1], [1.0], pfc.ts)  # tap on z^-(H-1-i) is c[i]
    feed = control.append(control.ss(fir), control.ss([], [], [], [[1.0]], pfc.ts))
    return control.ss(P * feed)


def _named(sys: Any, inputs: list[str], output: str) -> Any:
    """``sys`` with its signals named (python-control's default is ``u[0]``, ``y[0]``)."""
    import control

    return control.ss(sys.A, sys.B, sys.C, sys.D, sys.dt, inputs=inputs, outputs=[output])


def _controller_names(ctl: Any, preview: bool) -> list[str]:
    return [f"r[k+{int(ctl.preview_horizon) - 1}]" if preview else "r", "y"]


def pfc_lti(pfc: Any, preview: bool = False) -> Any:
    """:meth:`pfcdob.PFC.to_lti`: the PFC's law, inputs ``(r, y)``, output ``u``.

    With ``preview`` the first input is the furthest previewed setpoint
    ``r(k + H - 1)`` (see :func:`to_lti`).
    """
    sys = _pfc_ss(pfc) if not preview else _with_preview(_pfc_ss(pfc, k0=1.0), pfc)
    return _named(sys, _controller_names(pfc, preview), "u")


def dob_lti(dob: Any) -> Any:
    """:meth:`pfcdob.DisturbanceObserver.to_lti`: inputs ``(u_prev, y)``, output ``d^``."""
    F_u, F_y = _dob_tf(dob)
    return _named(_row(F_u, F_y, dob.ts), ["u_prev", "y"], "d_hat")


def pfcdob_lti(ctl: Any, preview: bool = False) -> Any:
    """:meth:`pfcdob.PFCDOB.to_lti`: ``u = (1 + F_u z^-1)^-1 (P_r r + (P_y - F_y) y)``.

    With ``preview`` the first input is the furthest previewed setpoint
    ``r(k + H - 1)`` (see :func:`to_lti`).
    """
    import control

    P = pfc_lti(ctl.pfc, preview)
    if ctl.dob is None:
        return P
    ts = ctl.ts
    F_u, F_y = _dob_tf(ctl.dob)
    zinv = control.tf([1.0], [1.0, 0.0], ts)
    one = control.tf([1.0], [1.0], ts)
    inner = control.feedback(one, F_u * zinv)  # 1 / (1 + F_u z^-1): u(k-1) into d^
    pre = P - _row(control.tf([0.0], [1.0], ts), F_y, ts)
    return _named(control.ss(inner) * pre, _controller_names(ctl, preview), "u")


def to_lti(controller: Any, preview: bool = False) -> Any:
    """The controller's linear part as a discrete python-control ``StateSpace`` at Ts.

    Parameters
    ----------
    controller : PFC, DisturbanceObserver or PFCDOB
        A designed controller (its limits, rate limit and clipping are ignored:
        the result is what ``step()`` computes while no limit is active).
    preview : bool, default False
        False: the setpoint is held (``step(r, y)``). True: the previewed
        setpoint (``step(r(k), y, preview=r[k:k+H])``, H =
        ``controller.preview_horizon``); the first input is then the furthest
        previewed setpoint ``r(k + H - 1)`` and a delay line inside holds the
        nearer ones, so the system stays causal. Not for the observer.

    Returns
    -------
    control.StateSpace
        PFC and PFCDOB: inputs ``(r, y)`` (with ``preview``: ``(r(k+H-1), y)``),
        output ``u``. DisturbanceObserver: inputs ``(u_prev, y)``, output ``d^``.
        Zero initial state is ``reset()`` (with ``preview``: and the setpoints
        previewed before the first sample are zero). The preview changes only
        the setpoint path: the loop, and so its margins, are the same.

    Raises
    ------
    TypeError
        For an object without a ``to_lti()`` method, or ``preview`` on an
        object without a previewed setpoint.
    """
    method = getattr(controller, "to_lti", None)
    if not callable(method):
        raise TypeError(f"to_lti takes a pfcdob PFC, DisturbanceObserver or PFCDOB, got "
                        f"{type(controller).__name__}")
    if not preview:
        return method()
    if not hasattr(controller, "preview_horizon"):
        raise TypeError(f"{type(controller).__name__} has no previewed setpoint")
    return method(preview=True)


# -- frequency responses by factors ---------------------------------------------------------
#
# The loop is a product of small known pieces; each is evaluated on the whole grid at once
# (vectorised polynomials, a batched solve of the model's few states), never a solve of the
# controller's tens of states per frequency. ``to_lti`` stays the reference: the tests
# compare these responses with it to 1e-9.


def _zinv_poly(coeffs: Any, zinv: np.ndarray) -> np.ndarray:
    """``sum_i c_i z^-i`` on the grid (Horner in ``z^-1``)."""
    c = np.asarray(coeffs, dtype=float).reshape(-1)
    return np.polyval(c[::-1], zinv) if c.size else np.zeros_like(zinv)


def _ss_response(A: Any, B: Any, C: Any, D: Any, z: np.ndarray) -> np.ndarray:
    """``C (zI - A)^-1 B + D`` of a one-input, one-output system on the grid (one batched
    solve over the frequencies; the model's states are few)."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    n = A.shape[0] if A.size else 0
    D = float(np.asarray(D, dtype=float).reshape(-1)[0]) if np.size(D) else 0.0
    if n == 0:
        return np.full(z.shape, D, dtype=complex)
    B = np.asarray(B, dtype=float).reshape(n)
    C = np.asarray(C, dtype=float).reshape(n)
    if n == 1:
        return C[0] * B[0] / (z - A[0, 0]) + D
    M = z[:, None, None] * np.eye(n) - A[None, :, :]
    X = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (z.size, n))[:, :, None])
    return X[:, :, 0] @ C + D


def _pfc_response(pfc: Any, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P_r, P_y)`` of the PFC law: ``u = P_r r + P_y y`` with its model fed ``u``.

    ``u = vx . x + E(z) e + k0 r``, ``x = (zI - A)^-1 B u``, ``e = y - z^-d C x``,
    ``E(z) = sum_w eg_w z^-w``: ``u (1 - vx.G + E z^-d C.G) = E y + k0 r``.
    """
    dm, g = pfc.model, pfc.gains
    A = np.atleast_2d(np.asarray(dm.A, dtype=float))
    B = np.asarray(dm.B, dtype=float).reshape(-1)
    C = np.asarray(dm.C, dtype=float).reshape(-1)
    vx = np.asarray(g.vx, dtype=float).reshape(-1)
    zinv = 1.0 / z
    vg = _ss_response(A, B, vx, 0.0, z)  # vx . (zI - A)^-1 B
    m = _ss_response(A, B, C, 0.0, z)  # the model C (zI - A)^-1 B
    E = _zinv_poly(g.error_gains, zinv)
    den = 1.0 - vg + E * zinv ** int(dm.delay) * m
    return float(g.k0) / den, E / den


def _dob_response(dob: Any, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(F_u, F_y)`` of the observer, ``d^ = F_u u_prev + F_y y`` (see :func:`_dob_tf`)."""
    zinv = 1.0 / z
    a, bu, by = _dob_polys(dob)
    den = _zinv_poly(a, zinv)
    return _zinv_poly(bu, zinv) / den, _zinv_poly(by, zinv) / den


def controller_response(controller: Any, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(K_r, K_y)`` of a PFC or PFC+DOB on the points ``z`` (limits ignored, setpoint held):
    ``u = K_r r + K_y y``; equal to ``to_lti(controller)`` there."""
    pfc = getattr(controller, "pfc", controller)
    P_r, P_y = _pfc_response(pfc, z)
    dob = getattr(controller, "dob", None)
    if dob is None:
        return P_r, P_y
    F_u, F_y = _dob_response(dob, z)
    inner = 1.0 + F_u / z  # u(k-1) into d^
    return P_r / inner, (P_y - F_y) / inner


def _lti_response(sys: Any, z: np.ndarray) -> np.ndarray:
    """A one-input, one-output python-control object's response on ``z``, vectorised."""
    import control

    if isinstance(sys, control.TransferFunction):
        num, den = np.asarray(sys.num[0][0], float), np.asarray(sys.den[0][0], float)
        return np.polyval(num, z) / np.polyval(den, z)
    s = control.ss(sys)
    return _ss_response(s.A, s.B, s.C, s.D, z)


def _plant_response(plant_model: Any, P: Any, ts: float, z: np.ndarray) -> np.ndarray:
    """The discrete plant's response: an FOPDT's few states times ``z^-d``, or ``P``'s."""
    from pfcdob.models import FOPDT, discretize

    if isinstance(plant_model, FOPDT):
        dm = discretize(plant_model.rounded(ts), ts)
        return _ss_response(dm.A, dm.B, dm.C, 0.0, z) * z ** (-int(dm.delay))
    return _lti_response(P, z)


@dataclass(frozen=True)
class LoopAnalysis:
    """The closed loop of a controller and an LTI plant model (see :func:`loop`).

    Parameters
    ----------
    stable : bool
        Every closed-loop pole inside the unit circle.
    gain_margin_db : float or None
        Gain margin of L in dB (None: infinite).
    phase_margin_deg : float or None
        Phase margin of L in degrees (None: no gain crossover).
    crossover_hz : float or None
        The gain crossover frequency.
    delay_margin_ms : float or None
        Extra dead time the loop tolerates: the smallest over the gain crossovers of
        the phase lag that brings L there to -180 deg, over their frequency (ms).
    disk_margin : float
        The balanced disk margin ``alpha = 2 / max |S - T|``: simultaneous gain
        and phase variations within that disk keep the loop stable.
    ms, mt : float
        Peaks of the sensitivity ``S = 1/(1+L)`` and of ``T = L/(1+L)``.
    bandwidth_hz : float or None
        Where the setpoint-to-output response first falls 3 dB below its
        value at low frequency.
    L, S, T : control.TransferFunction or StateSpace
        The loop transfer at the plant input (the same as at the output for a
        SISO loop), the sensitivity and the complementary sensitivity.
    closed : control.StateSpace
        The closed loop from the setpoint r to the plant output y.
    inner : control.StateSpace or None
        The observer's inner loop, broken at the plant input with the PFC's
        feedback left out: ``F_u z^-1 + F_y P`` (see :func:`to_lti`). With the
        observer built on the nominal model Pn it equals ``Q_d Delta``,
        ``Delta = P / Pn - 1``: its peak below 1 is the observer's small-gain
        condition. None without an observer.
    q_delta_peak : float or None
        The peak of ``|inner|`` on the grid (None without an observer).
    """

    stable: bool
    gain_margin_db: float | None
    phase_margin_deg: float | None
    crossover_hz: float | None
    delay_margin_ms: float | None
    disk_margin: float
    ms: float
    mt: float
    bandwidth_hz: float | None
    q_delta_peak: float | None = None
    _K: Any = field(default=None, repr=False, compare=False)
    _P: Any = field(default=None, repr=False, compare=False)
    _controller: Any = field(default=None, repr=False, compare=False)
    _plant_model: Any = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """The numbers (JSON-ready; None where a margin does not exist)."""
        return {k: (None if v is None else (bool(v) if k == "stable" else float(v)))
                for k, v in asdict(self).items() if not k.startswith("_")}

    @property
    def ts(self) -> float:
        """The loop's sample time in s."""
        return float(self._K.dt)

    def response(self, freqs_hz: Any) -> dict[str, np.ndarray]:
        """``L`` and the inner loop (None without an observer) at ``freqs_hz``, evaluated
        by factors (fast; equal to the LTI objects' responses)."""
        f = np.asarray(freqs_hz, dtype=float).reshape(-1)
        z = np.exp(2j * np.pi * f * float(self._K.dt))
        return _responses(self._controller, self._K, self._plant_model, self._P, z)

    # the python-control objects, built when asked for (the numbers above need none)
    @functools.cached_property
    def L(self) -> Any:
        """The loop transfer at the plant input, ``-K_y P`` (a StateSpace)."""
        import control

        return control.ss(-_as_lti(self._K)[0, 1]) * control.ss(_as_lti(self._P))

    @functools.cached_property
    def S(self) -> Any:
        """The sensitivity ``1 / (1 + L)``."""
        import control

        # a state-space unit gain: with a transfer function, feedback converts the loop's
        # ~100 states to polynomials and loses every digit
        one = control.ss([], [], [], [[1.0]], self._K.dt)
        return control.feedback(one, self.L)

    @functools.cached_property
    def T(self) -> Any:
        """The complementary sensitivity ``L / (1 + L)``."""
        import control

        return control.feedback(self.L, control.ss([], [], [], [[1.0]], self._K.dt))

    @functools.cached_property
    def closed(self) -> Any:
        """The closed loop from the setpoint r to the plant output y (a StateSpace)."""
        import control

        Acl, Bcl, Ccl = _closed_loop(self._K, self._P)
        return control.ss(Acl, Bcl, Ccl, 0.0, self._K.dt)

    @functools.cached_property
    def inner(self) -> Any:
        """The observer's inner loop ``F_u z^-1 + F_y P`` (None without an observer)."""
        return _inner(self._controller, _as_lti(self._P))


def _plant_matrices(plant_model: Any, ts: float) -> Any:
    """The discrete plant at ``ts``: an FOPDT as plain arrays (its ZOH states fed through a
    delay line of its dead time in whole samples), else :func:`_plant_lti`'s object."""
    from pfcdob.models import FOPDT, discretize

    if not isinstance(plant_model, FOPDT):
        return _plant_lti(plant_model, ts)
    dm = discretize(plant_model.rounded(ts), ts)
    Ax = np.atleast_2d(np.asarray(dm.A, dtype=float))
    Bx = np.asarray(dm.B, dtype=float).reshape(-1)
    Cx = np.asarray(dm.C, dtype=float).reshape(-1)
    n, d = Ax.shape[0], int(dm.delay)
    # states: the delay line w_1..w_d (w_1+ = u, w_j+ = w_{j-1}), then x+ = A x + B w_d
    A = np.zeros((d + n, d + n))
    B = np.zeros((d + n, 1))
    C = np.zeros((1, d + n))
    A[d:, d:] = Ax
    C[0, d:] = Cx
    if d:
        B[0, 0] = 1.0
        A[1:d, :d - 1] = np.eye(d - 1)
        A[d:, d - 1] = Bx
    else:
        B[d:, 0] = Bx
    return _SS(A, B, C, np.zeros((1, 1)), float(ts))


def _plant_lti(plant_model: Any, ts: float) -> Any:
    """A discrete LTI plant at ``ts``: an FOPDT (ZOH, with its dead time) or a control object."""
    import control

    from pfcdob.models import FOPDT, discretize

    if isinstance(plant_model, FOPDT):
        dm = discretize(plant_model.rounded(ts), ts)  # the dead time in whole samples
        P = dm.to_ss()
        if dm.delay:
            P = P * control.tf([1.0], [1.0] + [0.0] * dm.delay, ts)
        return P
    if isinstance(plant_model, control.LTI):
        if plant_model.isctime():
            return control.c2d(plant_model, ts, "zoh")
        if abs(plant_model.dt - ts) > 1e-12:
            raise ValueError(f"plant model's dt ({plant_model.dt!r}) differs from the "
                             f"controller's ts ({ts!r})")
        return plant_model
    raise TypeError(f"plant_model must be a pfcdob.FOPDT or a python-control LTI object, "
                    f"got {type(plant_model).__name__}")


def loop(controller: Any, plant_model: Any, *, n_freq: int = 4000) -> LoopAnalysis:
    """Close the loop of ``controller`` around ``plant_model``; margins, peaks, stability.

    The controller is ``u = K_r r + K_y y`` (:func:`to_lti`); the loop transfer
    at the plant input is ``L = -K_y P`` (the same at the output: one input,
    one output). The margins are read, as python-control's ``stability_margins``
    defines them (the smallest over all crossings), from the frequency response
    of L on a grid of ``n_freq`` frequencies up to Nyquist, as are the peaks;
    stability is by the closed-loop poles.

    Parameters
    ----------
    controller : PFC, PFCDOB or control.StateSpace
        The designed controller, or any discrete controller with inputs
        ``(r, y)`` and output ``u``, one realization for both inputs (a PI
        ``C (r - y)`` with one integrator state, not two copies of C: an
        unshared copy is a mode the loop cannot reach, and counts as such).
    plant_model : FOPDT or control.LTI
        The plant: an FOPDT (discretised with its dead time rounded to whole
        samples), a continuous
        python-control object (ZOH at Ts) or a discrete one at Ts.
    n_freq : int
        Frequencies of the grid for the peaks and the bandwidth.

    Returns
    -------
    LoopAnalysis

    Raises
    ------
    ValueError
        For a scheduled controller (linear only at an operating point: analyse
        ``ctl.at(force)``), ``n_freq`` below 10, an LTI controller that is not discrete
        with inputs ``(r, y)`` and output ``u``, or a plant model at another sample time.
    TypeError
        For a controller or plant model of another kind.
    """
    import sys

    from pfcdob.models import is_control_lti

    ctrl = sys.modules.get("control")  # loaded: any LTI object (a user's subclass too)
    if is_control_lti(controller) or (ctrl is not None and isinstance(controller, ctrl.LTI)):
        import control

        K = control.ss(controller)
        if K.ninputs != 2 or K.noutputs != 1 or not K.isdtime(strict=True):
            raise ValueError("a controller given as an LTI object must be discrete, with "
                             "inputs (r, y) and output u")
        ts = float(K.dt)
        controller = None
    else:
        if not callable(getattr(controller, "to_lti", None)) or not hasattr(controller, "ts"):
            raise TypeError(f"controller must be a pfcdob PFC or PFCDOB or a python-control "
                            f"StateSpace, got {type(controller).__name__}")
        if getattr(controller, "model_map", None) is not None:
            raise ValueError("a scheduled controller is linear only at an operating point: "
                             "use loop(ctl.at(force), ...)")
        ts = float(controller.ts)
        K = _controller_matrices(controller)
    n_freq = int(n_freq)
    if n_freq < 10:
        raise ValueError(f"n_freq must be an integer >= 10, got {n_freq}")
    P = _plant_matrices(plant_model, ts)
    if not isinstance(P, _SS):
        import control

        P = control.ss(P)
    Acl, _, _ = _closed_loop(K, P)
    stable = bool(np.all(np.abs(np.linalg.eigvals(Acl)) < 1.0 - 1e-9)) if Acl.size else True
    w = np.pi / ts * np.geomspace(1e-6, 1.0, n_freq)[:-1]
    fr = _responses(controller, K, plant_model, P, np.exp(1j * w * ts))
    Lw = fr["L"]
    step = max(1, n_freq // 400)  # the setpoint response on a coarser grid
    wr = w[::step]
    Ryw = fr["ry"][::step]
    below = np.flatnonzero(np.abs(Ryw) < abs(Ryw[0]) / math.sqrt(2.0))
    return LoopAnalysis(
        stable=stable, **_grid_numbers(w, Lw),
        bandwidth_hz=None if not below.size else float(wr[below[0]] / (2 * math.pi)),
        q_delta_peak=None if fr["inner"] is None else float(np.max(np.abs(fr["inner"]))),
        _K=K, _P=P, _controller=controller, _plant_model=plant_model)


def _responses(controller: Any, K: Any, plant_model: Any, P: Any,
               z: np.ndarray) -> dict[str, Any]:
    """``L``, the setpoint-to-output response ``ry`` and the inner loop on ``z``, by factors
    (a controller given as an LTI object: its own few-state response)."""
    ts = float(K.dt)
    if controller is None:
        Kr = _ss_response(K.A, K.B[:, 0], K.C, K.D[0, 0], z)
        Ky = _ss_response(K.A, K.B[:, 1], K.C, K.D[0, 1], z)
    else:
        Kr, Ky = controller_response(controller, z)
    Pz = _plant_response(plant_model, P, ts, z)
    L = -Ky * Pz
    return {"L": L, "ry": Pz * Kr / (1.0 + L), "inner": _inner_response(controller, z, Pz)}


def _inner_response(controller: Any, z: np.ndarray, Pz: np.ndarray) -> np.ndarray | None:
    """The observer's inner loop ``F_u z^-1 + F_y P`` on ``z`` (None without an observer)."""
    dob = getattr(controller, "dob", None)
    if dob is None:
        return None
    F_u, F_y = _dob_response(dob, z)
    return F_u / z + F_y * Pz


def _inner(controller: Any, P: Any) -> Any:
    """The observer's inner loop ``F_u z^-1 + F_y P`` (None without an observer)."""
    import control

    dob = getattr(controller, "dob", None)
    if dob is None:
        return None
    F_u, F_y = _dob_tf(dob)
    zinv = control.tf([1.0], [1.0, 0.0], dob.ts)
    return control.ss(F_u * zinv) + control.ss(F_y) * control.ss(P)


def _grid_numbers(w: np.ndarray, Lw: np.ndarray) -> dict[str, float | None]:
    """Margins (``_margins``), the disk margin and the peaks of S and T from L on a grid."""
    gm, pm, wp, dm = _margins(w, Lw)
    Sw, Tw = 1.0 / (1.0 + Lw), Lw / (1.0 + Lw)
    return {"gain_margin_db": None if gm is None else 20.0 * math.log10(gm),
            "phase_margin_deg": pm,
            "crossover_hz": None if wp is None else wp / (2 * math.pi),
            "delay_margin_ms": None if dm is None else 1e3 * dm,
            "disk_margin": float(2.0 / np.max(np.abs(Sw - Tw))),
            "ms": float(np.max(np.abs(Sw))), "mt": float(np.max(np.abs(Tw)))}


def _closed_loop(K: Any, P: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C)`` of the loop ``u = K (r, y)``, ``y = P u`` from r to y (one realization
    of K: its states are shared by the r and y paths, as in the controller)."""
    Ak, Bk, Ck, Dk = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (K.A, K.B, K.C, K.D))
    Ap, Bp, Cp, Dp = (np.atleast_2d(np.asarray(m, dtype=float)) for m in (P.A, P.B, P.C, P.D))
    if np.any(Dp != 0.0):
        raise ValueError("the plant model must be strictly proper (no direct feedthrough)")
    nk, npl = Ak.shape[0] if K.nstates else 0, Ap.shape[0]
    Br, By = Bk[:, :1], Bk[:, 1:2]
    Dr, Dy = Dk[0, 0], Dk[0, 1]
    A = np.zeros((nk + npl, nk + npl))
    if nk:
        A[:nk, :nk] = Ak
        A[:nk, nk:] = By @ Cp
        A[nk:, :nk] = Bp @ Ck
    A[nk:, nk:] = Ap + Dy * (Bp @ Cp)
    B = np.vstack([Br, Bp * Dr]) if nk else Bp * Dr
    C = np.hstack([np.zeros((1, nk)), Cp])
    return A, B, C


def _margins(w: np.ndarray, Lw: np.ndarray) -> tuple[float | None, float | None,
                                                    float | None, float | None]:
    """``(gain margin, phase margin in deg, its crossover in rad/s, delay margin in s)``.

    From L on a grid: the smallest margins over all crossings (as
    ``control.stability_margins``), found on the frequency response itself: robust for
    long dead times, whose transfer-function polynomials root finding cannot handle,
    and for PFC's loop, whose internal model forms an integrator at z = 1 that
    ``stability_margins`` reads as a phase crossing at w = 0. The delay margin is the
    smallest over all gain crossovers of the phase lag that brings L there to -180 deg,
    ``((phase_i + 180) mod 360) / w_i`` (an extra dead time turns the phase at every
    crossover; a fast crossover with a fair phase margin can be the one that fails
    first).
    """
    mag = np.abs(Lw)
    ph = np.unwrap(np.angle(Lw))
    gm, pm, wp, dm = None, None, None, None
    for i in np.flatnonzero(np.diff(np.sign(mag - 1.0)) != 0):  # gain crossovers
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        wc = w[i] + f * (w[i + 1] - w[i])
        phase = math.degrees(ph[i] + f * (ph[i + 1] - ph[i]))
        margin = (phase + 180.0) % 360.0
        margin = margin - 360.0 if margin > 180.0 else margin
        if pm is None or abs(margin) < abs(pm):
            pm, wp = margin, wc
        d = math.radians((phase + 180.0) % 360.0) / wc  # the lag that reaches -180 deg
        dm = d if dm is None else min(dm, d)
    k = np.round((ph + np.pi) / (2 * np.pi))  # phase crossings of -180 deg (mod 360)
    shifted = ph + np.pi - 2 * np.pi * k
    for i in np.flatnonzero(np.diff(np.sign(shifted)) != 0):
        if abs(shifted[i] - shifted[i + 1]) > np.pi:  # a wrap, not a crossing
            continue
        f = shifted[i] / (shifted[i] - shifted[i + 1])
        m = mag[i] + f * (mag[i + 1] - mag[i])
        if m > 0 and (gm is None or abs(math.log(1.0 / m)) < abs(math.log(gm))):
            gm = 1.0 / m
    return gm, pm, wp, dm


@dataclass(frozen=True)
class MeasuredLoop:
    """The loop of a controller and a plant's *measured* frequency response.

    The numbers of :class:`LoopAnalysis` that a frequency response gives, read on
    the measured grid only: a crossover outside the measured band is not seen
    (its margin is None), and the peaks are those at the measured frequencies
    (a lower bound of the true ones). Stability cannot be judged from a
    response measured over a band, so ``stable`` is None: judge it on a model
    (:func:`loop`).

    Parameters
    ----------
    gain_margin_db, phase_margin_deg, crossover_hz, delay_margin_ms : float or None
        As in :class:`LoopAnalysis`, within the measured band.
    disk_margin, ms, mt : float
        On the measured frequencies.
    q_delta_peak : float or None
        The peak of the observer's inner loop ``F_u z^-1 + F_y P`` (= Q_d Delta)
        on the measured plant (None without an observer).
    freqs_hz : numpy.ndarray
        The measured frequencies, increasing.
    L, inner : numpy.ndarray
        The loop transfer and the inner loop there (complex; ``inner`` None
        without an observer).
    """

    gain_margin_db: float | None
    phase_margin_deg: float | None
    crossover_hz: float | None
    delay_margin_ms: float | None
    disk_margin: float
    ms: float
    mt: float
    q_delta_peak: float | None
    freqs_hz: Any
    L: Any
    inner: Any = None
    stable: None = None
    bandwidth_hz: None = None

    def to_dict(self) -> dict[str, Any]:
        """The numbers, as :meth:`LoopAnalysis.to_dict` (``stable`` and ``bandwidth_hz``
        null: a measured band does not tell them)."""
        keys = ("stable", "gain_margin_db", "phase_margin_deg", "crossover_hz",
                "delay_margin_ms", "disk_margin", "ms", "mt", "bandwidth_hz", "q_delta_peak")
        return {k: (None if getattr(self, k) is None else float(getattr(self, k)))
                for k in keys}


def loop_measured(controller: Any, freqs_hz: Any, response: Any) -> MeasuredLoop:
    """Close the loop of ``controller`` around a measured frequency response.

    Parameters
    ----------
    controller : PFC or PFCDOB
        The designed controller.
    freqs_hz : array_like
        Frequencies in Hz (> 0, below Nyquist), strictly increasing; at least 3.
    response : array_like of complex
        The plant's measured response there (e.g. ``pfcdob tune``'s
        ``frequency_response.csv``, or :func:`pfcdob.robustness.frequency_response`).

    Returns
    -------
    MeasuredLoop

    Raises
    ------
    ValueError
        For frequencies that are not increasing, positive and below Nyquist, a
        response of another length or with non-finite values, or a scheduled
        controller (analyse ``ctl.at(force)``).
    """
    f = np.asarray(freqs_hz, dtype=float).reshape(-1)
    P = np.asarray(response, dtype=complex).reshape(-1)
    if getattr(controller, "model_map", None) is not None:
        raise ValueError("a scheduled controller is linear only at an operating point: "
                         "use loop_measured(ctl.at(force), ...)")
    ts = float(controller.ts)
    if f.size < 3 or P.shape != f.shape:
        raise ValueError(f"need at least 3 frequencies and as many responses, got {f.size} "
                         f"and {P.size}")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(P))):
        raise ValueError("the frequencies and the response must be finite")
    if np.any(np.diff(f) <= 0) or f[0] <= 0 or f[-1] >= 0.5 / ts:
        raise ValueError(f"frequencies must be increasing, > 0 and below Nyquist "
                         f"({0.5 / ts:g} Hz)")
    z = np.exp(2j * np.pi * f * ts)
    _, Ky = controller_response(controller, z)
    Lw = -Ky * P
    inner = _inner_response(controller, z, P)
    return MeasuredLoop(
        **_grid_numbers(2 * np.pi * f, Lw),
        q_delta_peak=None if inner is None else float(np.max(np.abs(inner))),
        freqs_hz=f, L=Lw, inner=inner)
