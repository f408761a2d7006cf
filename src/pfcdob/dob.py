"""Disturbance observer (DOB) with dead time.

Nominal plant ``y = Pn(s) e^{-Ls} (u + dist)``. The observer estimates the
equivalent input disturbance, delayed by the dead time, through a low-pass
Q filter:

    d^(k) = Q[Pn^-1 y](k) - Q[u](k - d)

and the controller subtracts ``d^`` from its output (docs/algorithms.md §4).

Discretisation is chosen so that nominal cancellation is *exact*: with the
ZOH nominal model ``Pn_d(z) = z^-r N(z^-1)/D(z^-1)`` (relative degree r, N(0)
!= 0) and the ZOH discretisation ``Q_d(z) = z^-1 Qn(z^-1)/Qd(z^-1)`` of

    Q(s) = w^2 / (s^2 + 2 zeta w s + w^2),  w = 2 pi cutoff_hz, zeta = 0.707

the y-path is ``Q_d Pn_d^-1 z^-(r-1)`` (the minimal delay that makes it
proper: it uses the newest measurement y(k)) and the u-path is
``Q_d z^-(d+r-1)``. Both share the factor ``Qn/(Qd N)``, so the observer is
one FIR "one-step model residual"

    s(k) = D(z^-1) y(k) - N(z^-1) u(k - d - r)

filtered by ``Qn/(Qd N)``. If the plant equals the nominal model, ``s`` is
identically zero and so is ``d^``; with an input disturbance ``s`` is
``N z^-(d+r)`` times it, and ``d^ = Q_d z^-(d+r-1) dist``. (Discretising
``Q Pn^-1`` by Tustin instead leaves a false estimate of ~17 % of an input
step.)

The paper prints eq. (11) as ``Q(s) = f^2/(s^2 + 1.414 f s + f^2)`` with
"f = 60 Hz". Substituted as printed, f = 60 is a natural frequency of
60 rad/s: ``cutoff_hz = 60/(2 pi)`` (:data:`PAPER_CUTOFF_HZ`, the default). The
other reading, a 60 Hz -3 dB frequency (``cutoff_hz=60``), is a documented
alternative that fails the small-gain test on plants with tens of ms of
unmodelled lag (docs/algorithms.md §4.1).
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from pfcdob._qfilter import (
    BUTTERWORTH_DAMPING,
    PAPER_CUTOFF_HZ,
    q_discrete_coefficients,
    q_filter,
)
from pfcdob.models import DiscreteModel, check_positive, discretize

if TYPE_CHECKING:
    import control

__all__ = [
    "BUTTERWORTH_DAMPING",
    "PAPER_CUTOFF_HZ",
    "DisturbanceObserver",
    "dob_robustness",
    "q_discrete_coefficients",
    "q_filter",
]

#: the slowest Q the observer accepts, as ``w ts`` (w = 2 pi cutoff_hz): below it the
#: ZOH numerator of Q, about ``(w ts)^2 / 2``, drowns in rounding
MIN_Q_OMEGA_TS = 1e-4


class DisturbanceObserver:
    """Disturbance observer for a plant with dead time, exact on the nominal model.

    Parameters
    ----------
    model : FOPDT, control.TransferFunction or control.StateSpace
        The nominal plant ``Pn`` (continuous: ZOH at ``ts``). Its discrete
        zeros must lie inside the unit circle (the observer inverts it); every
        FOPDT qualifies.
    ts : float
        Sample time in s.
    cutoff_hz : float or "auto"
        Cutoff of the 2nd-order Butterworth Q filter in Hz, ``w = 2 pi cutoff_hz``,
        below the Nyquist frequency ``1/(2 ts)``. Default :data:`PAPER_CUTOFF_HZ`
        (the paper's eq. 11 as printed: 60 rad/s). ``"auto"``: the largest of
        :data:`pfcdob.robustness.DEFAULT_CUTOFFS` whose ``max |Q_d Delta|``
        against ``freq_response`` is at most 0.5
        (:func:`pfcdob.robustness.choose_cutoff`; docs/tuning.md).
    delay : float, optional
        Dead time in s (default: the FOPDT's, or 0 for LTI objects).
    damping : float
        Damping ratio of Q (default 0.707: Butterworth).
    freq_response : tuple (freqs_hz, G), optional
        The plant's measured sampled frequency response (``G`` one row per
        operating point), required with ``cutoff_hz="auto"`` and only then.

    Notes
    -----
    Protocol: at sample k call ``d_hat = dob.step(u_prev, y)`` with
    ``u_prev`` the plant input applied over the last interval, u(k-1), and
    ``y`` the measurement y(k); subtract ``d_hat`` from the controller output
    u(k). Robustness: with ``P = Pn (1 + Delta)`` the inner loop is stable if
    ``|Q(jw) Delta(jw)| < 1`` for all w; a dead-time error must be within
    about one sample with a 60 Hz Q, about 25 ms with the paper's 60 rad/s
    (see :func:`pfcdob.dob_robustness`).

    Examples
    --------
    >>> import pfcdob
    >>> dob = pfcdob.DisturbanceObserver(pfcdob.FOPDT(30.0, 0.15, 0.02), ts=0.002)
    >>> dob.step(0.0, 0.0)
    0.0
    """

    def __init__(
        self,
        model: Any,
        ts: float = 0.002,
        cutoff_hz: float | str = PAPER_CUTOFF_HZ,
        *,
        delay: float | None = None,
        damping: float = BUTTERWORTH_DAMPING,
        freq_response: tuple[Any, Any] | None = None,
    ) -> None:
        ts = check_positive("ts", ts)
        if isinstance(model, DiscreteModel) and delay is not None:
            raise ValueError("delay must not be given with a DiscreteModel (it has its own)")
        dm = model if isinstance(model, DiscreteModel) else discretize(model, ts, delay)
        cutoff_hz = resolve_cutoff(cutoff_hz, freq_response, dm, ts, damping)
        if cutoff_hz >= 0.5 / ts:
            raise ValueError(
                f"cutoff_hz ({cutoff_hz!r} Hz) must be below the Nyquist frequency "
                f"1/(2 ts) = {0.5 / ts:g} Hz"
            )
        if 2.0 * math.pi * cutoff_hz * ts < MIN_Q_OMEGA_TS:
            raise ValueError(
                f"cutoff_hz ({cutoff_hz!r} Hz) must be >= {MIN_Q_OMEGA_TS:g}/(2 pi ts) = "
                f"{MIN_Q_OMEGA_TS / (2.0 * math.pi * ts):.3g} Hz: a slower Q filter cannot be "
                "discretised accurately at this sample time"
            )
        damping = check_positive("damping", damping)
        if abs(dm.ts - ts) > 1e-12:
            raise ValueError(f"discrete model has ts={dm.ts!r} but ts={ts!r}")
        num, den = dm.tf_coefficients()  # descending powers of z, den monic
        r = len(den) - len(num)
        if r < 1:
            raise ValueError("nominal model must be strictly proper")
        if len(num) > 1:
            zeros = np.roots(num)
            if np.any(np.abs(zeros) >= 1.0 - 1e-9):
                raise ValueError(
                    "the nominal model's discrete zeros "
                    f"{np.array2string(zeros, precision=4)} are not all inside the unit circle, "
                    "so its inverse is unstable and the observer cannot use it; use a "
                    "minimum-phase nominal model such as an FOPDT"
                )
        qnum, qden = (np.array(v) for v in q_discrete_coefficients(cutoff_hz, damping, ts))
        if len(qnum) != 2 or len(qden) != 3:
            raise RuntimeError("unexpected ZOH discretisation of Q")  # pragma: no cover
        self.ts = ts
        self.cutoff_hz = cutoff_hz
        self.damping = damping
        self.model = dm
        self.delay_samples = dm.delay
        self.relative_degree = r
        self._q_coeffs = (qnum, qden)
        # s(k) = sum D_i y(k-i) - sum N_i u(k-d-r-i)  (z^-1 coefficients)
        self._D = [float(v) for v in den]
        self._N = [float(v) for v in num]
        # filter Qn/(Qd N): numerator qnum (z^-0, z^-1), denominator conv(qden, num)
        fden = np.convolve(qden, num)
        self._fnum = [float(v / fden[0]) for v in qnum]
        self._fden = [float(v / fden[0]) for v in fden[1:]]
        # u(k-d-r-i) for i = 0..m from u_prev = u(k-1): delays of d+r-1+i samples
        self._u_lag = dm.delay + r - 1
        first_order = len(self._D) == 2 and len(self._N) == 1 and len(self._fden) == 2
        self._impl: _CompiledDOB | _PythonDOB = (_CompiledDOB if first_order else _PythonDOB)(self)
        self.reset()

    @property
    def compiled(self) -> bool:
        """Whether :meth:`step` runs the compiled first-order kernel."""
        return isinstance(self._impl, _CompiledDOB)

    @property
    def q_discrete(self) -> control.TransferFunction:
        """The ZOH discretisation ``Q_d(z)`` of the Q filter (python-control)."""
        import control

        return control.tf(*self._q_coeffs, self.ts)

    @property
    def q_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of ``Q_d(z)`` in descending powers of z: the numbers
        :attr:`q_discrete` holds, without importing python-control (3 s)."""
        return self._q_coeffs[0].copy(), self._q_coeffs[1].copy()

    def kernel_params(self) -> np.ndarray | None:
        """The parameter vector of the compiled kernel (a copy), or ``None`` if not compiled."""
        return self._impl.params.copy() if isinstance(self._impl, _CompiledDOB) else None

    def reset(self, u0: float = 0.0, y0: float | None = None) -> float:
        """Return to rest, or start at a steady operating point (bumpless start).

        Parameters
        ----------
        u0 : float
            The plant input held so far (MPa).
        y0 : float, optional
            The measurement there (N); default the nominal model's steady
            output ``K u0`` (no disturbance). The histories are filled as if
            ``u0`` and ``y0`` had held for ever, so the estimate starts at its
            steady value ``y0/K - u0`` and ``step(u0, y0)`` keeps it there.

        Returns
        -------
        float
            The estimate d^ at that operating point.

        Raises
        ------
        TypeError, ValueError
            For a non-real or non-finite value.
        """
        from pfcdob import _validate
        from pfcdob.pfc import steady_gain

        u0, y0 = _validate.operating_point(u0, y0, steady_gain(self.model))
        self._impl.reset()
        self.d_hat = self._impl.set_steady(u0, y0) if (u0 != 0.0 or y0 != 0.0) else 0.0
        return self.d_hat

    def step(self, u_prev: float, y: float) -> float:
        """Update with u(k-1) and y(k); return the estimate d^(k) (input units).

        Parameters
        ----------
        u_prev : float
            The plant input applied over the last interval, u(k-1) (MPa).
        y : float
            The measurement y(k) (N).

        Raises
        ------
        ValueError
            For a non-finite input.
        """
        if not (math.isfinite(u_prev) and math.isfinite(y)):
            raise ValueError(f"non-finite input to the observer: u_prev={u_prev!r}, y={y!r}")
        d = self._impl.step(u_prev, y)
        self.d_hat = d
        return d

    def to_lti(self) -> Any:
        """The linear part as a discrete python-control ``StateSpace`` at Ts (limits ignored).

        See :func:`pfcdob.analysis.to_lti`: inputs ``(r, y)`` (the observer:
        ``(u_prev, y)``), one output.
        """
        from pfcdob.analysis import dob_lti

        return dob_lti(self)

    def __copy__(self) -> DisturbanceObserver:
        # a copy is an independent observer: same design, its own state
        return copy.deepcopy(self)

    def __repr__(self) -> str:
        return (
            f"DisturbanceObserver(order={self.model.order}, ts={self.ts!r}, "
            f"cutoff_hz={self.cutoff_hz!r}, delay={self.delay_samples} samples)"
        )



def resolve_cutoff(cutoff_hz: float | str, freq_response: tuple[Any, Any] | None,
                   model: Any, ts: float, damping: float = BUTTERWORTH_DAMPING) -> float:
    """``cutoff_hz`` checked (> 0), or for ``"auto"`` chosen from ``freq_response``.

    Raises
    ------
    ValueError
        For ``"auto"`` without ``freq_response``, ``freq_response`` with a
        numeric cutoff, a cutoff <= 0, or when no candidate passes the rule.
    """
    if isinstance(cutoff_hz, str):
        if cutoff_hz != "auto":
            raise ValueError(f"cutoff_hz must be a number in Hz or 'auto', got {cutoff_hz!r}")
        if freq_response is None:
            raise ValueError("cutoff_hz='auto' needs freq_response=(freqs_hz, G), the "
                             "measured frequency response")
        from pfcdob.robustness import choose_cutoff

        return choose_cutoff(freq_response, model, ts, damping=damping).cutoff_hz
    if freq_response is not None:
        raise ValueError("freq_response is used only with cutoff_hz='auto'")
    return check_positive("cutoff_hz", cutoff_hz)


#: :mod:`pfcdob._kernels`, bound by the first compiled observer: numba (0.3 s) loads only
#: when one is built, so ``from pfcdob.dob import PAPER_CUTOFF_HZ`` stays light
kernels: Any = None


class _CompiledDOB:
    """The first-order observer on the compiled kernel (:func:`pfcdob._kernels.dob1_step`)."""

    def __init__(self, dob: DisturbanceObserver) -> None:
        global kernels
        if kernels is None:
            from pfcdob import _kernels as kernels
        self.params = kernels.dob1_params(dob._D[1], dob._N[0], *dob._fnum, *dob._fden,
                                          dob._u_lag)
        self.s = kernels.dob1_state(dob._u_lag)

    def reset(self) -> None:
        self.s[:] = 0.0

    def set_steady(self, u0: float, y0: float) -> float:
        return kernels.dob1_set_steady(self.s, self.params, u0, y0)

    def step(self, u_prev: float, y: float) -> float:
        return kernels.dob1_step(self.s, self.params, u_prev, y)


class _PythonDOB:
    """The observer for any nominal model, in plain Python on scalars."""

    def __init__(self, dob: DisturbanceObserver) -> None:
        self.D, self.N = dob._D, dob._N
        self.fnum, self.fden = dob._fnum, dob._fden
        self.u_lag = dob._u_lag

    def reset(self) -> None:
        self.ybuf = [0.0] * len(self.D)  # y(k), y(k-1), ... newest first (shifted)
        self.ubuf = [0.0] * (self.u_lag + len(self.N))
        self.uidx = 0
        self.s_prev = 0.0  # s(k-1)
        self.dbuf = [0.0] * len(self.fden)

    def set_steady(self, u0: float, y0: float) -> float:
        s = sum(self.D) * y0 - sum(self.N) * u0
        d = sum(self.fnum) * s / (1.0 + sum(self.fden))
        self.ybuf = [y0] * len(self.D)
        self.ubuf = [u0] * len(self.ubuf)
        self.s_prev = s
        self.dbuf = [d] * len(self.fden)
        return d

    def step(self, u_prev: float, y: float) -> float:
        # u history: ring of u(k-1), u(k-2), ...; write u(k-1)
        ub = self.ubuf
        nu = len(ub)
        i0 = (self.uidx + 1) % nu
        ub[i0] = u_prev
        self.uidx = i0
        yb = self.ybuf
        for i in range(len(yb) - 1, 0, -1):
            yb[i] = yb[i - 1]
        yb[0] = y
        s = 0.0
        for di, yi in zip(self.D, yb, strict=True):
            s += di * yi
        lag = self.u_lag
        for i, ni in enumerate(self.N):
            s -= ni * ub[(i0 - lag - i) % nu]
        db = self.dbuf
        d = self.fnum[0] * s + self.fnum[1] * self.s_prev
        for ci, di in zip(self.fden, db, strict=True):
            d -= ci * di
        self.s_prev = s
        for i in range(len(db) - 1, 0, -1):
            db[i] = db[i - 1]
        db[0] = d
        return d


def dob_robustness(
    cutoff_hz: float,
    delay_error: float,
    damping: float = BUTTERWORTH_DAMPING,
    w: np.ndarray | None = None,
) -> float:
    """``max_w |Q(jw) Delta(jw)|`` for a dead-time error ``delay_error`` (s).

    ``Delta = e^{-jw dL} - 1``; the DOB loop is robustly stable when this is < 1
    (small-gain theorem).

    Parameters
    ----------
    cutoff_hz : float
        Q cutoff, ``w = 2 pi cutoff_hz``.
    delay_error : float
        Dead-time error dL in s.
    damping : float
        Damping ratio of Q.
    w : numpy.ndarray, optional
        Frequencies in rad/s (default: 0.1 to 1e5, log-spaced).
    """
    if w is None:
        w = np.logspace(-1, 5, 200001)
    wc = 2.0 * math.pi * cutoff_hz
    s = 1j * w
    q = wc * wc / (s * s + 2.0 * damping * wc * s + wc * wc)
    delta = np.exp(-1j * w * delay_error) - 1.0
    return float(np.max(np.abs(q * delta)))
