"""Performance metrics computed from recorded ``t, r, y`` (docs/algorithms.md §7).

Conventions: integrals (IAE, ISE) are rectangle sums ``sum(|e|) * ts`` over the
samples from the step on. A metric that is undefined (a run that never
settles) is ``nan`` (written as ``null`` in JSON).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Oscillation",
    "model_output_error",
    "oscillation",
    "prediction_error",
    "settling_time",
    "step_metrics",
    "step_start",
    "tracking_metrics",
]


def _arrays(*arrs: Any) -> list[np.ndarray]:
    out = [np.asarray(a, dtype=float).reshape(-1) for a in arrs]
    n = len(out[0])
    for a in out[1:]:
        if len(a) != n:
            raise ValueError("signals must have equal lengths")
    if n < 2:
        raise ValueError("need at least two samples")
    return out


def _step_index(r: np.ndarray) -> int:
    """Index of the (largest) step in r: the first sample at the new level."""
    dr = np.abs(np.diff(r))
    if not np.any(dr > 0):
        # a step at t=0 from an implied zero initial level
        return 0
    return int(np.argmax(dr)) + 1


#: the force before a setpoint change: its mean over this long before the change (s), at
#: most back to the change before
PRE_WINDOW = 0.05


def step_start(t: Any, r: Any, y: Any, *, jump: float = 0.0,
               valid: Any = None) -> tuple[int, float]:
    """The last setpoint change of a record and where the force was then.

    The change is the last sample where ``r`` moves by more than ``jump`` (``k0``, the
    first sample at the new level; 0 when ``r`` never moves: the setpoint was applied
    at the first sample). The level is the mean of the valid ``y`` over the
    :data:`PRE_WINDOW` before it (not before the change before it), else the last valid
    sample before it; for a change at the first sample, the first valid sample. A run
    that starts where an earlier experiment left the force is measured from there,
    not from zero.

    Parameters
    ----------
    t, r, y : array_like
        Time (s), setpoint and output, equal lengths, at least two samples.
    jump : float
        A change of ``r`` larger than this in one sample is a setpoint change (>= 0).
    valid : array_like of bool, optional
        The samples that count (default: finite ``y``); e.g. not held by a fault policy.

    Returns
    -------
    (int, float)
        ``k0`` and the level (NaN when no valid sample is left to tell).
    """
    t, r, y = _arrays(t, r, y)
    ok = np.isfinite(y) if valid is None else np.asarray(valid, dtype=bool) & np.isfinite(y)
    ch = np.flatnonzero(np.abs(np.diff(r)) > jump)
    k0 = int(ch[-1]) + 1 if ch.size else 0
    if k0 == 0:
        good = np.flatnonzero(ok)
        return 0, float(y[good[0]]) if good.size else math.nan
    prev = int(ch[-2]) + 1 if ch.size > 1 else 0
    lo = max(prev, int(np.searchsorted(t, t[k0] - PRE_WINDOW - 1e-12)))
    win = np.flatnonzero(ok[lo:k0]) + lo
    if win.size:
        return k0, float(np.mean(y[win]))
    before = np.flatnonzero(ok[:k0])
    return k0, float(y[before[-1]]) if before.size else math.nan


def settling_time(
    t: Any, r: Any, y: Any, band: float = 0.05, t_step: float | None = None,
    start_level: float | None = None,
) -> float:
    """Time from the step until ``y`` enters and stays within ``band`` x step size.

    The band is centred on the final setpoint. The step is the largest jump of
    ``r`` (or, if ``r`` is constant, a step from 0 at the first sample). Returns
    ``nan`` if ``y`` is outside the band at the last sample.

    Parameters
    ----------
    t : array_like
        Sample times in s.
    r, y : array_like
        Setpoint and output at ``t`` (same units; equal lengths, at least two
        samples).
    band : float
        Half-width of the band as a fraction of the step size (0.05: 5 %).
    t_step : float, optional
        Time of the step in s (the first sample at or after it starts the
        count); default: found from ``r`` as above.
    start_level : float, optional
        The level the step starts from, for its size (default: ``r`` before the
        step; :func:`step_metrics` gives where the force was, :func:`step_start`).

    Returns
    -------
    float
        Settling time in s (0 if ``y`` never leaves the band, ``nan`` if it
        has not settled by the last sample).

    Raises
    ------
    ValueError
        For unequal lengths, fewer than two samples, or a reference without a step.
    """
    t, r, y = _arrays(t, r, y)
    k0 = _step_index(r) if t_step is None else int(np.searchsorted(t, t_step))
    r_final = r[-1]
    r_before = (r[k0 - 1] if k0 > 0 else 0.0) if start_level is None else start_level
    size = abs(r_final - r_before)
    if not size > 0:
        raise ValueError("reference has no step")
    outside = np.abs(y[k0:] - r_final) > band * size
    if not np.any(outside):
        return 0.0
    last = int(np.flatnonzero(outside)[-1])
    if last == len(outside) - 1:
        return math.nan
    return float(t[k0 + last + 1] - t[k0])


def step_metrics(t: Any, r: Any, y: Any, tail: float = 0.1, *, start: str = "force",
                 jump: float = 0.0, valid: Any = None) -> dict[str, float]:
    """Step-response metrics of the last setpoint change, from where the force was then.

    Returns ``settling_time`` (5 %), ``settling_time_2pct``, ``overshoot_pct``,
    ``rise_time`` (10-90 %), ``steady_state_error`` (final setpoint minus the
    mean of y over the last ``tail`` fraction of the record), ``iae`` and
    ``ise`` (from the step on). The one definition of these numbers for a run's
    verdict, ``pfcdob plot``, the studio and the reproduction.

    The step is the last change of ``r`` (:func:`step_start`), to ``r``'s final value;
    it starts from the force then (``start="force"``: a run that starts loaded, or
    whose setpoint changes before the force arrived, is measured from where the force
    was), or from the setpoint before the change (``start="setpoint"``, 0 for a
    setpoint applied at the first sample: the same for a record that starts at rest at
    that setpoint, as the batch engine's populations do, which compute this one
    streaming). The band, the overshoot and the 10-90 % levels are fractions of the
    step from that start to the final setpoint.

    Parameters
    ----------
    t : array_like
        Sample times in s (the median interval is the integrals' ``ts``).
    r, y : array_like
        Setpoint and output at ``t`` (same units; equal lengths, at least two
        samples).
    tail : float
        Fraction of the record's samples, at its end, averaged for
        ``steady_state_error`` (at least one sample).
    start : {"force", "setpoint"}
        Where the step starts (above).
    jump : float
        A change of ``r`` larger than this in one sample is a setpoint change.
    valid : array_like of bool, optional
        The samples that count (default: finite ``y``): held or faulty samples of a
        run are left out of every number.

    Returns
    -------
    dict of str to float
        Times in s, overshoot in % of the step, errors in the units of ``r``
        (``iae`` in units x s, ``ise`` in units^2 x s); ``nan`` where undefined
        (no settling, no 90 % crossing).

    Raises
    ------
    ValueError
        For unequal lengths, fewer than two samples, a step of size 0 (no step),
        or an unknown ``start``.
    """
    t, r, y = _arrays(t, r, y)
    if start not in ("force", "setpoint"):
        raise ValueError(f"start must be 'force' or 'setpoint', got {start!r}")
    ts = float(np.median(np.diff(t)))
    ok = np.isfinite(y) if valid is None else np.asarray(valid, dtype=bool) & np.isfinite(y)
    if start == "force":
        k0, y0 = step_start(t, r, y, jump=jump, valid=ok)
    else:
        ch = np.flatnonzero(np.abs(np.diff(r)) > jump)
        k0 = int(ch[-1]) + 1 if ch.size else 0
        y0 = float(r[k0 - 1]) if k0 > 0 else 0.0
    r_final = float(r[-1])
    size = r_final - y0
    if not (math.isfinite(size) and size != 0):
        raise ValueError("reference has no step")
    keep = np.flatnonzero(ok[k0:]) + k0
    if keep.size == 0:
        raise ValueError("no valid sample after the step")
    ta, ra, ya = t[keep], r[keep], y[keep]
    sign = 1.0 if size > 0 else -1.0
    peak = float(np.max(sign * (ya - r_final)))
    overshoot = 100.0 * max(0.0, peak) / abs(size)
    frac = sign * (ya - y0) / abs(size)
    i10 = np.flatnonzero(frac >= 0.1)
    i90 = np.flatnonzero(frac >= 0.9)
    rise = float(ta[i90[0]] - ta[i10[0]]) if i10.size and i90.size else math.nan
    yv = y[ok]
    ntail = max(1, int(round(tail * len(yv))))
    sse = r_final - float(np.mean(yv[-ntail:]))
    e = ra - ya

    def settle(band: float) -> float:
        outside = np.abs(ya - r_final) > band * abs(size)
        if not np.any(outside):
            return 0.0
        last = int(np.flatnonzero(outside)[-1])
        return math.nan if last == len(outside) - 1 else float(ta[last + 1] - t[k0])

    return {
        "settling_time": settle(0.05),
        "settling_time_2pct": settle(0.02),
        "overshoot_pct": overshoot,
        "rise_time": rise,
        "steady_state_error": sse,
        "iae": float(np.sum(np.abs(e)) * ts),
        "ise": float(np.sum(e * e) * ts),
    }


def tracking_metrics(t: Any, r: Any, y: Any, skip: float = 0.0) -> dict[str, float]:
    """``max_error`` = max |r - y| and ``rms_error`` over samples with ``t >= t0 + skip``.

    For a periodic reference pass ``skip`` = one period (the paper's Fig. 9).

    Parameters
    ----------
    t : array_like
        Sample times in s.
    r, y : array_like
        Setpoint and output at ``t`` (same units; equal lengths, at least two
        samples).
    skip : float
        Initial time in s left out (the start-up transient).

    Returns
    -------
    dict of str to float
        ``max_error`` and ``rms_error``, in the units of ``r``.

    Raises
    ------
    ValueError
        For unequal lengths, fewer than two samples, or a ``skip`` that leaves no samples.
    """
    t, r, y = _arrays(t, r, y)
    keep = t >= t[0] + skip - 1e-12
    if not np.any(keep):
        raise ValueError(f"skip ({skip} s) leaves no samples")
    e = r[keep] - y[keep]
    return {"max_error": float(np.max(np.abs(e))), "rms_error": float(np.sqrt(np.mean(e * e)))}


def prediction_error(y: Any, prediction: Any) -> dict[str, float]:
    """RMS of ``prediction - y`` where the prediction (made d samples earlier) exists.

    Parameters
    ----------
    y : array_like
        Measured output.
    prediction : array_like
        The controller's prediction aligned with ``y``: ``prediction[k]`` was
        made at ``k - d`` for sample ``k`` (``nan`` where there is none, e.g.
        the first ``d`` samples).

    Returns
    -------
    dict of str to float
        ``rms_error`` in the units of ``y``; ``nan`` without any prediction.

    Raises
    ------
    ValueError
        For unequal lengths, fewer than two samples.
    """
    y, p = _arrays(y, prediction)
    ok = np.isfinite(p)
    if not np.any(ok):
        return {"rms_error": math.nan}
    e = p[ok] - y[ok]
    return {"rms_error": float(np.sqrt(np.mean(e * e)))}


def model_output_error(t: Any, y: Any, model_output: Any, tail: float = 0.5) -> dict[str, float]:
    """How far the internal model's own output is from the measurement (the paper's Fig. 8).

    Parameters
    ----------
    t, y : array_like
        Time in s and the measured output.
    model_output : array_like
        The internal model's output aligned with ``y``, yM(k-d) (``nan`` where missing).
    tail : float
        Length in s of the final window for ``model_output_final_error``.

    Returns
    -------
    dict
        ``model_output_rms_error``: RMS of ``yM(k-d) - y`` where it exists;
        ``model_output_final_error``: the mean of ``yM(k-d) - y`` over the
        last ``tail`` s (positive: the model settles above the plant). Both
        ``nan`` without a model output.
    """
    t, y, m = _arrays(t, y, model_output)
    ok = np.isfinite(m)
    if not np.any(ok):
        return {"model_output_rms_error": math.nan, "model_output_final_error": math.nan}
    e = m - y
    last = ok & (t >= t[-1] - tail + 1e-12)
    return {
        "model_output_rms_error": float(np.sqrt(np.mean(e[ok] ** 2))),
        "model_output_final_error": float(np.mean(e[last])) if np.any(last) else math.nan,
    }
@dataclass(frozen=True)
class Oscillation:
    """Result of :func:`oscillation`; true when the response is oscillatory.

    Parameters
    ----------
    oscillatory : bool
        ``reversals >= min_reversals`` or ``overshoot_pct >= overshoot_limit``.
    reversals : int
        Sign reversals of the error after the first crossing, each reached
        beyond the band (see :func:`oscillation`).
    overshoot_pct : float
        Largest excursion past the final setpoint, % of the step size.
    band : float
        The excursion threshold in signal units (``band`` x step size).
    """

    oscillatory: bool
    reversals: int
    overshoot_pct: float
    band: float

    def __bool__(self) -> bool:
        return self.oscillatory


def oscillation(
    t: Any, r: Any, y: Any, *, band: float = 0.05, min_reversals: int = 3,
    overshoot_limit: float = 25.0,
) -> Oscillation:
    """Is a step response oscillatory ("a vibrational response")?

    Definition: let ``A`` be the step size (the largest jump of ``r``, or a
    step from 0 if ``r`` is constant) and ``e = sign(A) (r_final - y)`` the
    error from the step on (positive before the response reaches the
    setpoint). The error's sign is tracked with hysteresis: it is ``+``
    once ``e > band |A|`` and ``-`` once ``e < -band |A|`` (so every counted
    excursion reaches at least ``band`` x step beyond the setpoint, and noise
    smaller than that cannot count). The *first crossing* is the first change
    from ``+`` to ``-`` (an overshoot beyond the band); ``reversals`` counts
    the sign changes after it. The response is oscillatory if
    ``reversals >= min_reversals`` (defaults: 3 reversals, 5 % band: at
    least over-, under-, over- and undershoot again, about a period and a
    half of a sustained oscillation) or if the overshoot is at least
    ``overshoot_limit`` % of the step (default 25 %).

    Parameters
    ----------
    t, r, y : array_like
        Time (s), setpoint and output, equal lengths, at least two samples
        (``t`` is only checked for length: the definition counts events).
    band : float
        Excursion threshold as a fraction of the step size, in (0, 1).
    min_reversals : int
        Reversals after the first crossing that make a response oscillatory (>= 1).
    overshoot_limit : float
        Overshoot in % of the step that alone makes a response oscillatory (> 0).

    Returns
    -------
    Oscillation

    Raises
    ------
    ValueError
        For unequal lengths, fewer than two samples, a reference without a
        step, or thresholds out of range.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(0, 5, 0.01)
    >>> bool(oscillation(t, np.ones_like(t), 1 - np.cos(6 * t)))
    True
    >>> bool(oscillation(t, np.ones_like(t), 1 - np.exp(-t / 0.3)))
    False
    """
    t, r, y = _arrays(t, r, y)
    if not 0.0 < band < 1.0:
        raise ValueError(f"band must be in (0, 1), got {band!r}")
    if isinstance(min_reversals, bool) or not isinstance(min_reversals, int | np.integer) \
            or min_reversals < 1:
        raise ValueError(f"min_reversals must be an integer >= 1, got {min_reversals!r}")
    if not (math.isfinite(overshoot_limit) and overshoot_limit > 0.0):
        raise ValueError(f"overshoot_limit must be > 0, got {overshoot_limit!r}")
    k0 = _step_index(r)
    r_final = float(r[-1])
    size = r_final - (float(r[k0 - 1]) if k0 > 0 else 0.0)
    if size == 0.0:
        raise ValueError("reference has no step")
    sign = 1.0 if size > 0 else -1.0
    e = sign * (r_final - y[k0:])
    b = band * abs(size)
    # hysteresis sign: +1 above the band, -1 below, carried through the band
    s = np.where(e > b, 1, np.where(e < -b, -1, 0))
    s = s[s != 0]
    changes = np.flatnonzero(np.diff(s) != 0)  # every sign change, in order
    first = next((i for i in changes if s[i] > 0), None)  # first + to - (first crossing)
    reversals = 0 if first is None else int(np.count_nonzero(changes > first))
    overshoot = 100.0 * max(0.0, float(np.max(-e))) / abs(size)
    osc = reversals >= min_reversals or overshoot >= overshoot_limit
    return Oscillation(bool(osc), reversals, overshoot, b)
