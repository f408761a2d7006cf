"""An online watchdog for a running loop, and the end-of-run verdict.

:class:`Watchdog` is fed every sample (``update(k, r, y, held)``)
and trips on three kinds of failure, each judged over a sliding window (running
sums, ring buffers and a monotonic queue for the window's largest setpoint:
constant work per sample):

- ``tracking``: the RMS of the error ``r - y`` over the last
  :attr:`WatchdogConfig.window` s exceeds ``max(abs_tol, rel_tol max|r|)``
  (a loop that has lost the setpoint: an inverted model, a runaway, a limit
  cycle wider than the tolerance);
- ``oscillation``: over the last ``2 window`` s the error reverses sign
  (with hysteresis, beyond ``max(band_abs, band_rel max|r|)``) at least
  ``min_reversals`` times more than twice the reference itself does (a
  tracking loop that lags reverses with its reference; one that oscillates
  reverses on its own);
- ``held``: more than ``held_fraction`` of the samples of the last window
  were held by the fault policy (timeouts, lost packets, bad values).

The first two are not judged within ``grace`` s of the start or of a jump of
the reference (the step response itself). Each kind trips once and re-arms
when it clears. :func:`verdict` judges the whole record at the end: the
watchdog's trips, whether the last step settled (5 % band) and did not
oscillate (:func:`pfcdob.metrics.oscillation`), and the fraction held.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["Watchdog", "WatchdogConfig", "WatchdogEvent", "verdict"]


@dataclass(frozen=True)
class WatchdogConfig:
    """Thresholds of the :class:`Watchdog` (forces in N, times in s).

    Parameters
    ----------
    window : float
        Sliding window of the error RMS and of the held fraction.
    grace : float
        No tracking or oscillation verdict this long after the start or a
        reference jump.
    abs_tol, rel_tol : float
        Tracking is lost when the error RMS exceeds ``max(abs_tol, rel_tol max|r|)``.
    band_abs, band_rel : float
        Hysteresis band of the error's reversals.
    min_reversals : int
        Reversals beyond twice the reference's own that make an oscillation.
    held_fraction : float
        Largest fraction of held samples per window, in (0, 1].
    jump : float
        A reference change larger than this in one sample is a jump (N).
    """

    window: float = 1.0
    grace: float = 2.0
    abs_tol: float = 0.2
    rel_tol: float = 0.2
    band_abs: float = 0.1
    band_rel: float = 0.05
    min_reversals: int = 4
    held_fraction: float = 0.2
    jump: float = 0.05

    def __post_init__(self) -> None:
        for name in ("window", "grace", "abs_tol", "rel_tol", "band_abs", "band_rel", "jump"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"watchdog {name} must be a number >= 0, got {v!r}")
        if not self.window > 0:
            raise ValueError(f"watchdog window must be > 0 s, got {self.window!r}")
        if not 0 < self.held_fraction <= 1:
            raise ValueError(f"watchdog held_fraction must be in (0, 1], got "
                             f"{self.held_fraction!r}")
        if int(self.min_reversals) != self.min_reversals or self.min_reversals < 1:
            raise ValueError(f"watchdog min_reversals must be an integer >= 1, got "
                             f"{self.min_reversals!r}")


@dataclass(frozen=True)
class WatchdogEvent:
    """One trip: when, what, and the figure that tripped it."""

    t: float
    kind: str
    message: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Reversals:
    """Sign reversals of a signal with hysteresis, as sample indices (a deque)."""

    def __init__(self) -> None:
        self.sign = 0
        self.at: deque[int] = deque()

    def update(self, k: int, v: float, band: float) -> None:
        s = 1 if v > band else (-1 if v < -band else 0)
        if s != 0:
            if self.sign != 0 and s != self.sign:
                self.at.append(k)
            self.sign = s

    def count(self, since: int) -> int:
        while self.at and self.at[0] < since:
            self.at.popleft()
        return len(self.at)


class Watchdog:
    """The online watchdog (module docstring).

    Parameters
    ----------
    ts : float
        Sample time in s.
    config : WatchdogConfig, optional
        Thresholds (default :class:`WatchdogConfig()`).
    """

    def __init__(self, ts: float, config: WatchdogConfig | None = None) -> None:
        self.ts = float(ts)
        self.config = config or WatchdogConfig()
        c = self.config
        self.n = max(2, int(round(c.window / self.ts)))
        self.grace_n = int(round(c.grace / self.ts))
        self.e2 = np.zeros(self.n)
        #: (k, |r|) of the window, decreasing in |r|: its head is the window's largest |r|
        self.r_max: deque[tuple[int, float]] = deque()
        self.held = np.zeros(self.n, dtype=bool)
        self.sum_e2 = 0.0
        self.n_held = 0
        self.count = 0
        self.last_jump = 0
        self.r_prev = math.nan
        self.r_mean = 0.0
        self.err_rev = _Reversals()
        self.ref_rev = _Reversals()
        self.active: set[str] = set()
        self.events: list[WatchdogEvent] = []

    def update(self, k: int, r: float, y: float, held: bool) -> list[WatchdogEvent]:
        """Feed sample ``k``; the events of the kinds of failure that trip now (often none)."""
        c, i = self.config, k % self.n
        self.sum_e2 -= self.e2[i]  # the slot's old sample leaves the window (0 at first)
        self.n_held -= int(self.held[i])
        e = r - y if (math.isfinite(y) and not held) else 0.0
        self.e2[i] = e * e
        ra = abs(r)
        while self.r_max and self.r_max[-1][1] <= ra:
            self.r_max.pop()
        self.r_max.append((k, ra))
        while self.r_max[0][0] <= k - self.n:
            self.r_max.popleft()
        self.held[i] = held
        self.sum_e2 += e * e
        self.n_held += int(held)
        self.count += 1
        if math.isfinite(self.r_prev) and abs(r - self.r_prev) > c.jump:
            self.last_jump = k
        self.r_prev = r
        # the reference's own reversals about its slow mean (a sinusoid reverses twice a period)
        self.r_mean += (r - self.r_mean) * min(1.0, self.ts / max(c.window, self.ts))
        scale = max(self.r_max[0][1], 1e-12)
        band = max(c.band_abs, c.band_rel * scale)
        self.ref_rev.update(k, r - self.r_mean, band)
        if not held and math.isfinite(y):
            self.err_rev.update(k, e, band)
        found = self._check(k, scale)
        for kind in list(self.active):
            if kind not in found:
                self.active.discard(kind)  # cleared: re-armed
        new = []
        for kind, message in found.items():
            if kind not in self.active:
                self.active.add(kind)
                new.append(WatchdogEvent(k * self.ts, kind, message))
        self.events += new
        return new

    def _check(self, k: int, scale: float) -> dict[str, str]:
        c, found = self.config, {}
        filled = min(self.count, self.n)
        if filled >= self.n and self.n_held > c.held_fraction * self.n:
            found["held"] = (f"{100 * self.n_held / self.n:.0f} % of the samples of the last "
                             f"{c.window:g} s were held (no fresh valid measurement)")
        if k - self.last_jump < self.grace_n or filled < self.n:
            return found
        rms = math.sqrt(max(self.sum_e2, 0.0) / filled)
        tol = max(c.abs_tol, c.rel_tol * scale)
        if rms > tol:
            found["tracking"] = (f"tracking lost: error RMS {rms:.3g} N over the last "
                                 f"{c.window:g} s > {tol:.3g} N")
        since = k - 2 * self.n
        er, rr = self.err_rev.count(since), self.ref_rev.count(since)
        if er >= 2 * rr + c.min_reversals:
            found["oscillation"] = (f"oscillating: the error reversed {er} times in "
                                    f"{2 * c.window:g} s (the setpoint {rr} times)")
        return found


def verdict(t: Any, r: Any, y: Any, held: Any, events: list[WatchdogEvent],
            grace: float = 2.0, max_held: float = 0.1, jump: float = 0.05,
            stop_reason: str = "completed") -> dict[str, Any]:
    """The end-of-run verdict of a record (module docstring).

    Parameters
    ----------
    t, r, y : array_like
        Time (s), setpoint and measurement of the samples run.
    held : array_like of bool
        Whether each sample was held by the fault policy.
    events : list of WatchdogEvent
        The watchdog's trips during the run.
    grace : float
        Settling is judged only when the run went on this long after the last
        reference jump.
    max_held : float
        Largest fraction of held samples of a good run.
    jump : float
        A reference change larger than this in one sample is a step (N).
    stop_reason : str
        Why the run ended; anything but ``"completed"`` (a fault, the watchdog, a safe
        stop, a signal) fails the verdict with that reason first, and its settling is
        not judged (a run cut short says nothing of how it would have settled).

    Returns
    -------
    dict
        ``ok`` (bool), ``reasons`` (list of str), ``settled`` (bool or None:
        not judged), ``settling_time`` (s after the last jump, or None), and when
        judged ``overshoot_pct``, ``rise_time`` and ``step`` (its time, the force it
        started from, the setpoint), all of :func:`pfcdob.metrics.step_metrics`,
        ``oscillating`` (bool or None), ``held_fraction``, ``watchdog``
        (the events as dicts).
    """
    t, r, y = (np.asarray(v, dtype=float) for v in (t, r, y))
    held = np.asarray(held, dtype=bool)
    n = len(t)
    out: dict[str, Any] = {"ok": True, "reasons": [], "settled": None, "settling_time": None,
                           "oscillating": None,
                           "held_fraction": float(held.mean()) if n else 0.0,
                           "watchdog": [e.to_dict() for e in events]}
    stopped = stop_reason != "completed"
    if stopped:
        out["reasons"].append(f"stopped early: {stop_reason}")
    if n == 0 or stopped:
        if stopped:
            _held_and_watchdog(out, events, max_held)
        out["ok"] = not out["reasons"]
        return out
    _judge_last_step(out, t, r, y, np.isfinite(y) & ~held, jump, grace)
    _held_and_watchdog(out, events, max_held)
    out["ok"] = not out["reasons"]
    return out


def _judge_last_step(out: dict[str, Any], t: np.ndarray, r: np.ndarray, y: np.ndarray,
                     valid: np.ndarray, jump: float, grace: float) -> None:
    """The verdict's settling and oscillation of the last step (into ``out``)."""
    from pfcdob.metrics import oscillation, step_metrics, step_start

    n = len(t)
    # the last setpoint change and where the force was then (metrics.step_start): the same
    # numbers as pfcdob plot, the studio and the reproduction (metrics.step_metrics)
    k0, before = step_start(t, r, y, jump=jump, valid=valid)
    seg = slice(k0, n)
    r_seg = r[seg]
    steady = np.ptp(r_seg) < 1e-9 if len(r_seg) else False
    ok_y = valid[seg]
    if steady and t[-1] - t[k0] >= grace and math.isfinite(before) \
            and abs(r_seg[0] - before) > 1e-9 and ok_y.sum() >= 2:
        m = step_metrics(t, r, y, jump=jump, valid=valid)
        st = m["settling_time"]
        tt = t[seg][ok_y] - t[k0]
        rr = np.concatenate([[before], r_seg[ok_y]])
        yy = np.concatenate([[before], y[seg][ok_y]])
        osc = oscillation(np.concatenate([[-1e-9], tt]), rr, yy)
        out["settled"] = bool(math.isfinite(st))
        out["settling_time"] = float(st) if math.isfinite(st) else None
        out["overshoot_pct"] = float(m["overshoot_pct"])
        out["rise_time"] = None if math.isnan(m["rise_time"]) else float(m["rise_time"])
        out["step"] = {"t": float(t[k0]), "from": before, "to": float(r_seg[0])}
        out["oscillating"] = osc.oscillatory
        if not out["settled"]:
            out["reasons"].append("the last step did not settle (5 % band)")
        if osc.oscillatory:
            out["reasons"].append(f"the last step oscillates ({osc.reversals} reversals, "
                                  f"{osc.overshoot_pct:.0f} % overshoot)")


def _held_and_watchdog(out: dict[str, Any], events: list[WatchdogEvent],
                       max_held: float) -> None:
    if out["held_fraction"] > max_held:
        out["reasons"].append(f"{100 * out['held_fraction']:.0f} % of the samples were held "
                              f"(> {100 * max_held:g} %)")
    for kind in sorted({e.kind for e in events}):
        first = next(e for e in events if e.kind == kind)
        out["reasons"].append(f"watchdog at t={first.t:.3f} s: {first.message}")
