"""Plant models: the FOPDT type, and discretisation of LTI models with dead time.

Conventions (docs/algorithms.md §1-2): a model is a continuous (or discrete) LTI
system plus an input delay ``L``. The discrete model is the zero-order-hold
discretisation at the sample time ``ts``; the delay becomes ``d = round(L/ts)``
whole samples, with a warning when ``L/ts`` is not within 1e-6 of an integer.
Discrete models have no direct feedthrough.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import control

__all__ = [
    "FOPDT",
    "DiscreteModel",
    "ModelMap",
    "check_finite",
    "check_positive",
    "delay_samples",
    "discretize",
]


def check_finite(name: str, value: float) -> float:
    """Return ``value`` as a finite float, or raise ``ValueError`` naming ``name``.

    Parameters
    ----------
    name : str
        The argument's name, quoted in the error message.
    value : float
        The value to check; anything ``float()`` accepts.

    Returns
    -------
    float
        ``float(value)``.

    Raises
    ------
    ValueError
        If ``value`` is not a real number (strings and booleans are not, even
        ``"2"``), or is NaN or infinite.
    """
    try:
        if isinstance(value, str | bytes | bool | np.bool_):
            raise TypeError
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def check_positive(name: str, value: float) -> float:
    """Return ``value`` as a finite float > 0, or raise ``ValueError`` naming ``name``.

    Parameters
    ----------
    name : str
        The argument's name, quoted in the error message.
    value : float
        The value to check.

    Returns
    -------
    float
        ``float(value)``.

    Raises
    ------
    ValueError
        If ``value`` is not a real number, not finite, or ``<= 0``.
    """
    v = check_finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return v


@dataclass(frozen=True)
class FOPDT:
    """First-order plus dead-time model ``G(s) = K exp(-L s) / (T s + 1)``.

    Parameters
    ----------
    gain : float
        Static gain ``K`` (output units per input unit, N/MPa for the finger).
        Must be finite and non-zero.
    time_constant : float
        Time constant ``T`` in s, > 0.
    delay : float
        Dead time ``L`` in s, >= 0.

    Examples
    --------
    >>> m = FOPDT(gain=30.0, time_constant=0.15, delay=0.02)
    >>> m.delay_samples(0.002)
    10
    """

    gain: float
    time_constant: float
    delay: float = 0.0

    def __post_init__(self) -> None:
        gain = check_finite("gain", self.gain)
        if gain == 0.0:
            raise ValueError("gain must be non-zero")
        if not MIN_GAIN <= abs(gain) <= MAX_GAIN:
            raise ValueError(f"gain {gain:g} (output units per input unit, N/MPa for the "
                             f"finger) is outside [{MIN_GAIN:g}, {MAX_GAIN:g}] in magnitude: "
                             "a units mistake, and beyond what the controller's arithmetic "
                             "resolves")
        object.__setattr__(self, "gain", gain)
        tc = check_positive("time_constant", self.time_constant)
        object.__setattr__(self, "time_constant", tc)
        delay = check_finite("delay", self.delay)
        if delay < 0.0:
            raise ValueError(f"delay must be >= 0, got {self.delay!r}")
        object.__setattr__(self, "delay", delay)

    def tf(self) -> control.TransferFunction:
        """The delay-free part ``K/(T s + 1)`` as a python-control transfer function."""
        import control

        return control.tf([self.gain], [self.time_constant, 1.0])

    def delay_samples(self, ts: float) -> int:
        """The delay in whole samples at ``ts``, ``round(delay/ts)``.

        Parameters
        ----------
        ts : float
            Sample time in s, > 0.

        Returns
        -------
        int
            ``d``; a ``UserWarning`` is issued when ``delay/ts`` is not within 1e-6
            of an integer.

        Raises
        ------
        ValueError
            If ``ts`` is not finite and > 0.
        """
        return delay_samples(self.delay, ts)

    def step_response(self, t: np.ndarray, amplitude: float = 1.0, t0: float = 0.0) -> np.ndarray:
        """Continuous (exact) response to a step of ``amplitude`` applied at ``t0``.

        Parameters
        ----------
        t : array_like
            Times in s.
        amplitude : float
            Step height in input units (MPa for the finger).
        t0 : float
            Time of the step in s; the output starts moving at ``t0 + delay``.

        Returns
        -------
        numpy.ndarray
            ``K a (1 - exp(-(t - t0 - L)/T))`` where ``t > t0 + L``, 0 before; same
            shape as ``t``, in output units (N).
        """
        t = np.asarray(t, dtype=float)
        tau = t - t0 - self.delay
        out = np.zeros_like(t)
        pos = tau > 0
        out[pos] = self.gain * amplitude * (1.0 - np.exp(-tau[pos] / self.time_constant))
        return out

    def rounded(self, ts: float) -> FOPDT:
        """The same model with its delay rounded to whole samples of ``ts`` (for design).

        Parameters
        ----------
        ts : float
            Sample time in s, > 0.

        Returns
        -------
        FOPDT
            Same gain and time constant, delay ``round(L/ts) * ts`` s (no warning).
        """
        return FOPDT(self.gain, self.time_constant, delay_samples(self.delay, ts, warn=False) * ts)

    def to_dict(self) -> dict[str, float]:
        """``{"gain", "time_constant", "delay"}`` (N/MPa, s, s for the finger), for JSON."""
        return {"gain": self.gain, "time_constant": self.time_constant, "delay": self.delay}


@dataclass(frozen=True)
class ModelMap:
    """Operating-point models: an FOPDT at each operating force, linear in between.

    The balloon's coefficients depend on the pressure (the paper's eq. 7): a
    staircase step test (:func:`pfcdob.identify.identify_staircase`) fits one
    FOPDT per level. ``at(force)`` interpolates K, T and L linearly in the
    force, and holds the end levels beyond the range.

    Parameters
    ----------
    forces : sequence of float
        Operating forces (output units, N for the finger), finite and strictly
        increasing; at least one.
    models : sequence of FOPDT
        The model at each force; the gains must all have the same sign.

    Examples
    --------
    >>> m = ModelMap([1.0, 3.0], [FOPDT(40.0, 0.3, 0.06), FOPDT(20.0, 0.5, 0.06)])
    >>> m.at(2.0)
    FOPDT(gain=30.0, time_constant=0.4, delay=0.06)
    >>> ModelMap.flat(FOPDT(30.0, 0.15, 0.02)).is_flat
    True
    """

    forces: tuple[float, ...]
    models: tuple[FOPDT, ...]

    def __post_init__(self) -> None:
        try:
            forces = tuple(float(f) for f in self.forces)
            models = tuple(self.models)
        except (TypeError, ValueError):
            raise ValueError("forces must be a sequence of numbers and models a sequence of "
                             "FOPDT") from None
        if not forces or len(forces) != len(models):
            raise ValueError(f"need as many models as forces (at least one), got "
                             f"{len(forces)} forces and {len(models)} models")
        if not all(math.isfinite(f) for f in forces):
            raise ValueError(f"forces must be finite, got {list(forces)}")
        if any(b <= a for a, b in itertools.pairwise(forces)):
            raise ValueError(f"forces must be strictly increasing, got {list(forces)}")
        for m in models:
            if not isinstance(m, FOPDT):
                raise TypeError(f"models must be pfcdob.FOPDT, got {type(m).__name__}")
        if len({m.gain > 0 for m in models}) > 1:
            raise ValueError("the models' gains must all have the same sign")
        object.__setattr__(self, "forces", forces)
        object.__setattr__(self, "models", models)

    @classmethod
    def flat(cls, model: FOPDT, force: float = 0.0) -> ModelMap:
        """The map of one model everywhere (a controller on it is the plain one).

        Parameters
        ----------
        model : FOPDT
            The model.
        force : float
            Where it is placed (it holds at every force).
        """
        return cls((force,), (model,))

    @property
    def is_flat(self) -> bool:
        """Whether every level has the same model."""
        return len(set(self.models)) == 1

    def at(self, force: float) -> FOPDT:
        """The FOPDT at ``force``: K, T and L linear between levels, held beyond them.

        Parameters
        ----------
        force : float
            The operating force (finite).
        """
        f = check_finite("force", force)
        if len(self.forces) == 1 or self.is_flat:
            return self.models[0]
        xs = self.forces
        return FOPDT(*(float(np.interp(f, xs, [getattr(m, k) for m in self.models]))
                       for k in ("gain", "time_constant", "delay")))

    def nominal(self) -> FOPDT:
        """The model at the middle of the force range (the design's reference)."""
        return self.at(0.5 * (self.forces[0] + self.forces[-1]))

    def to_dict(self) -> dict[str, list[Any]]:
        """``{"forces": [...], "models": [{"gain", "time_constant", "delay"}, ...]}``."""
        return {"forces": list(self.forces), "models": [m.to_dict() for m in self.models]}


#: the longest dead time in samples a model may have (a delay line of 8 MB)
MAX_DELAY_SAMPLES = 1_000_000

#: An FOPDT's gain magnitude, in output units per input unit, lies within these: the
#: finger's is about 50 N/MPa; 1e-9 or 1e9 is a units mistake, and 1e308 would overflow
#: the controller's arithmetic (its inverse and its products with the input).
MIN_GAIN, MAX_GAIN = 1e-9, 1e9

#: The largest ``ts / T`` a discretisation takes: beyond it ``exp(-ts/T)`` is below
#: 1e-300 (a static plant at that rate) and the ZOH's matrix exponential overflows.
MAX_TS_OVER_T = 690.0


def delay_samples(delay: float, ts: float, *, warn: bool = True) -> int:
    """The dead time in whole samples, ``round(delay/ts)``: the one rounding rule.

    Parameters
    ----------
    delay : float
        Dead time in s, >= 0.
    ts : float
        Sample time in s, > 0.
    warn : bool
        Warn when ``delay/ts`` is not within 1e-6 of an integer (default).
    """
    delay = check_finite("delay", delay)
    ts = check_positive("ts", ts)
    if delay < 0.0:
        raise ValueError(f"delay must be >= 0, got {delay!r}")
    ratio = delay / ts
    if ratio > MAX_DELAY_SAMPLES:
        raise ValueError(f"delay {delay:g} s is {ratio:.3g} samples at ts={ts:g} s, above the "
                         f"limit of {MAX_DELAY_SAMPLES:,} samples (the delay line's memory "
                         "budget, 8 MB)")
    d = int(round(ratio))
    if warn and abs(ratio - d) > 1e-6:
        warnings.warn(
            f"delay {delay:g} s is not a whole number of samples at ts={ts:g} s "
            f"({ratio:.4f} samples); using d={d} samples ({d * ts:g} s)",
            stacklevel=3,
        )
    return d


@dataclass(frozen=True, eq=False)
class DiscreteModel:
    """A discrete state-space model ``x+ = A x + B u, y = C x`` with ``d`` samples delay.

    Usually built by :func:`discretize`; the fields are stored as given, not checked.

    Parameters
    ----------
    A : numpy.ndarray
        State matrix, shape (n, n).
    B : numpy.ndarray
        Input vector, shape (n,) (SISO).
    C : numpy.ndarray
        Output vector, shape (n,); there is no direct feedthrough.
    ts : float
        Sample time in s.
    delay : int
        Input delay ``d`` in whole samples: ``u(k - d)`` drives the state.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    ts: float
    delay: int

    @property
    def order(self) -> int:
        """The number of states n (delay not counted)."""
        return int(self.A.shape[0])

    @property
    def dc_gain(self) -> float:
        """Static gain ``C (I - A)^-1 B`` (the delay does not change it)."""
        n = self.order
        return float(self.C @ np.linalg.solve(np.eye(n) - self.A, self.B))

    def poles(self) -> np.ndarray:
        """Eigenvalues of ``A`` (the delay's poles at z = 0 not included)."""
        return np.linalg.eigvals(self.A)

    def tf_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and monic denominator of ``C (zI - A)^-1 B`` in descending powers of z."""
        if self.order == 1:
            num = np.array([float(self.C[0] * self.B[0])])
            den = np.array([1.0, -float(self.A[0, 0])])
            return num, den
        return ss2tf(self.A, self.B, self.C)

    def to_ss(self) -> control.StateSpace:
        """The delay-free part as a discrete python-control ``StateSpace`` (dt = ts)."""
        import control

        return control.ss(self.A, self.B.reshape(-1, 1), self.C.reshape(1, -1), 0.0, self.ts)


def is_control_lti(obj: Any) -> bool:
    """Whether ``obj`` is a python-control LTI object, decided without importing ``control``.

    ``import pfcdob`` leaves python-control unloaded (it costs about a second);
    an object of one of its classes can only exist once the user has imported it.
    """
    return type(obj).__module__.split(".")[0] == "control" and hasattr(obj, "ninputs")


def _as_siso_ss(sys: Any, ts: float) -> control.StateSpace:
    if is_control_lti(sys):
        import control

        if sys.ninputs != 1 or sys.noutputs != 1:
            raise ValueError(
                f"model must be SISO, got {sys.ninputs} inputs and {sys.noutputs} outputs"
            )
        ss = control.ss(sys)
        if ss.nstates == 0:
            raise ValueError("model must have at least one state (a static gain is not a plant)")
        if control.isctime(ss, strict=True):
            ss = control.c2d(ss, ts, method="zoh")
        elif control.isdtime(ss, strict=True):
            if abs(ss.dt - ts) > 1e-12 * max(1.0, ts):
                raise ValueError(
                    f"discrete model has dt={ss.dt!r} but ts={ts!r}; they must be equal"
                )
        else:
            raise ValueError("model must be continuous (dt=0) or have dt equal to ts")
        return ss
    raise TypeError(
        "model must be a pfcdob.FOPDT, a control.TransferFunction or a control.StateSpace, "
        f"got {type(sys).__name__}"
    )


def zoh(A: np.ndarray, B: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``dx/dt = A x + B u`` at ``ts``.

    ``[[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] ts)``, scipy's matrix exponential:
    the computation ``scipy.signal.cont2discrete(method="zoh")`` makes, without
    importing ``scipy.signal`` (which loads ``scipy.stats``: 0.5 s).

    Parameters
    ----------
    A : numpy.ndarray
        ``(n, n)`` state matrix.
    B : numpy.ndarray
        ``(n,)`` input vector.
    ts : float
        Sample time in s.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        ``Ad`` ``(n, n)`` and ``Bd`` ``(n,)``.
    """
    from scipy.linalg import expm

    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = np.asarray(B, dtype=float).reshape(-1)
    E = expm(M * ts)
    return E[:n, :n].copy(), E[:n, n].copy()


def ss2tf(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and monic denominator of ``C (zI - A)^-1 B``, descending powers.

    ``den = det(zI - A)``, ``num = det(zI - A + B C) - det(zI - A)`` (the rank-one
    determinant identity ``scipy.signal.ss2tf`` also uses, for ``D = 0``), with
    leading numerator zeros (the relative degree) stripped.

    Parameters
    ----------
    A : numpy.ndarray
        ``(n, n)``.
    B, C : numpy.ndarray
        ``(n,)`` each.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        ``num`` and ``den`` (``den[0] == 1``).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(-1, 1)
    C = np.asarray(C, dtype=float).reshape(1, -1)
    den = np.poly(A)
    num = np.poly(A - B @ C) - den
    num = num[1:]  # the leading coefficients cancel exactly
    nz = np.flatnonzero(np.abs(num) > 1e-14 * max(1.0, float(np.max(np.abs(num)))))
    num = num[nz[0]:] if nz.size else np.zeros(1)
    return num, den


def discretize(model: Any, ts: float, delay: float | None = None) -> DiscreteModel:
    """Discretise ``model`` by zero-order hold at ``ts``.

    Parameters
    ----------
    model : FOPDT, control.TransferFunction or control.StateSpace
        Continuous models are discretised by ZOH at ``ts``; discrete ones must
        have ``dt == ts``.
    ts : float
        Sample time in s, > 0.
    delay : float, optional
        Input delay in s. For an ``FOPDT`` it defaults to the model's delay;
        for LTI objects to 0. Rounded to whole samples.

    Raises
    ------
    ValueError
        For ``ts <= 0``, a negative or non-finite delay, a non-SISO model, a
        discrete model with another ``dt`` or a model with direct feedthrough.
    """
    ts = check_positive("ts", ts)
    if isinstance(model, FOPDT):
        L = model.delay if delay is None else delay
        L = check_finite("delay", L)
        if L < 0.0:
            raise ValueError(f"delay must be >= 0, got {L!r}")
        # the common case, kept fast for sweeps: scipy's ZOH of dx/dt = (-x + K u)/T
        T, K = model.time_constant, model.gain
        if ts / T > MAX_TS_OVER_T:
            raise ValueError(f"time constant {T:g} s is below the sample time's resolution "
                             f"(ts / {MAX_TS_OVER_T:g} = {ts / MAX_TS_OVER_T:.3g} s at ts "
                             f"{ts:g} s): the plant is static at this rate; give a time "
                             f"constant >= {ts / MAX_TS_OVER_T:.3g} s or a smaller ts")
        Ad, Bd = zoh(np.array([[-1.0 / T]]), np.array([K / T]), ts)
        return DiscreteModel(A=Ad, B=Bd, C=np.array([1.0]), ts=ts, delay=delay_samples(L, ts))
    else:
        L = 0.0 if delay is None else delay
        sys = model
    L = check_finite("delay", L)
    if L < 0.0:
        raise ValueError(f"delay must be >= 0, got {L!r}")
    d = delay_samples(L, ts)
    ss = _as_siso_ss(sys, ts)
    A = np.asarray(ss.A, dtype=float)
    B = np.asarray(ss.B, dtype=float).reshape(-1)
    C = np.asarray(ss.C, dtype=float).reshape(-1)
    D = float(np.asarray(ss.D, dtype=float).reshape(-1)[0])
    if D != 0.0:
        raise ValueError(
            "the discrete model has direct feedthrough (D != 0); pfcdob's models must be "
            "strictly proper"
        )
    for name, arr in (("A", A), ("B", B), ("C", C)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"model matrix {name} has non-finite entries")
    return DiscreteModel(A=A, B=B, C=C, ts=ts, delay=d)
