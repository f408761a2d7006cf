"""Argument checks shared by the public constructors and by every controller's ``step``."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np


def limits(u_min: float | None, u_max: float | None) -> tuple[float, float]:
    """Validate input limits; ``None`` means unbounded."""
    lo = -math.inf if u_min is None else float(u_min)
    hi = math.inf if u_max is None else float(u_max)
    if math.isnan(lo):
        raise ValueError("u_min must not be NaN")
    if math.isnan(hi):
        raise ValueError("u_max must not be NaN")
    if lo > hi:
        raise ValueError(f"u_min ({lo!r}) must be <= u_max ({hi!r})")
    return lo, hi


def rate(rate_limit: float | None) -> float:
    """Validate a rate limit in units/s; ``None`` means unlimited."""
    if rate_limit is None:
        return math.inf
    r = float(rate_limit)
    if math.isnan(r) or r <= 0.0:
        raise ValueError(f"rate_limit must be > 0 (units per second), got {rate_limit!r}")
    return r


#: the largest magnitude of a setpoint or measurement (beyond it no value is physical, and
#: one such sample would overflow the controller's state for good)
MAX_SIGNAL = 1e100


def check_sample(setpoint: Any, y: Any) -> tuple[float, float]:
    """``(setpoint, y)`` as floats; raise for a value that is not a finite real (state untouched).

    Any real number is accepted (int, float, numpy scalars, Decimal, Fraction).

    Raises
    ------
    TypeError
        If either is not a real number (e.g. a string).
    ValueError
        If either is nan or infinite, or larger in magnitude than :data:`MAX_SIGNAL`.
    """
    if type(setpoint) is float and type(y) is float:  # the common case, fast
        sp, yy = setpoint, y
    else:
        sp, yy = _reals(setpoint, y)
    if -MAX_SIGNAL <= sp <= MAX_SIGNAL and -MAX_SIGNAL <= yy <= MAX_SIGNAL:
        return sp, yy  # (nan fails the comparisons)
    if not (math.isfinite(yy) and math.isfinite(sp)):
        what = "measurement y" if not math.isfinite(yy) else "setpoint"
        raise ValueError(f"non-finite {what}: setpoint={setpoint!r}, y={y!r}")
    what = "measurement y" if abs(yy) > MAX_SIGNAL else "setpoint"
    raise ValueError(f"{what} beyond any physical value (|value| > {MAX_SIGNAL:g}): "
                     f"setpoint={setpoint!r}, y={y!r}; refused, the state is unchanged")


def _reals(setpoint: Any, y: Any) -> tuple[float, float]:
    """Any real (int, numpy scalar, Decimal, Fraction) as float; TypeError otherwise."""
    import decimal  # a Decimal is a number but not a numbers.Real

    for name, v in (("setpoint", setpoint), ("measurement y", y)):
        ok = (isinstance(v, numbers.Real | decimal.Decimal)
              and not isinstance(v, bool | np.bool_))
        if not ok and isinstance(v, np.ndarray) and v.ndim == 0:
            ok = np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)
        if not ok:  # strings, bytes, bools, complex numbers, None, ...
            raise TypeError(f"{name} must be a real number, got setpoint={setpoint!r}, "
                            f"y={y!r}")
    return float(setpoint), float(y)


def check_preview(preview: Sequence[float]) -> np.ndarray:
    """The previewed setpoints as a float array; raise if any is not finite (state untouched).

    Parameters
    ----------
    preview : sequence of float
        ``preview[i]`` is the setpoint at k+i.

    Raises
    ------
    ValueError
        If a value is nan or infinite, or the sequence is not a one-dimensional
        sequence of numbers (a table of rows is not one trajectory).
    """
    try:
        pv = np.asarray(preview, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"preview must be a sequence of numbers, got {preview!r}") from None
    if pv.ndim != 1:
        raise ValueError(f"preview must be one sequence of setpoints (1-D), got an array of "
                         f"shape {pv.shape}")
    if not np.isfinite(pv).all():
        raise ValueError(f"non-finite value in the previewed setpoints at index "
                         f"{int(np.flatnonzero(~np.isfinite(pv))[0])}")
    return pv


def _real(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return f


def operating_point(u0: Any, y0: Any, gain: float, u_min: float = -math.inf,
                    u_max: float = math.inf) -> tuple[float, float]:
    """``(u0, y0)`` checked for a bumpless reset; ``y0`` defaults to ``gain * u0``.

    Raises
    ------
    TypeError
        If either is not a real number.
    ValueError
        If either is not finite, or ``u0`` is outside ``[u_min, u_max]``.
    """
    u = _real("u0", u0)
    if not u_min <= u <= u_max:
        raise ValueError(f"u0 ({u!r}) is outside the input limits [{u_min!r}, {u_max!r}]")
    if y0 is not None:
        return u, _real("y0", y0)
    if u == 0.0:
        return u, 0.0
    if not math.isfinite(gain):
        raise ValueError("y0 must be given: the model has no steady-state gain")
    return u, gain * u


def per_channel(v: Any, n: int, name: str, *, finite: bool = True,
                what: str = "channel") -> np.ndarray:
    """``v`` as a contiguous float array of ``n`` (a scalar: the same for all), or a
    one-line ``ValueError`` naming ``name`` (the hand's and the bank's inputs).

    ``finite=False`` leaves the finiteness to the caller (the bank's kernel checks it
    without a second pass).
    """
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be real numbers, got {v!r}") from None
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must have one value per {what} ({n}), got shape {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise ValueError(f"{name} must be finite, got {a[i]!r} at {what} {i}")
    return np.ascontiguousarray(a)
