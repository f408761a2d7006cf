"""Commissioning a bench: ``pfcdob check`` (docs/hardware.md, "Commissioning").

Before the first closed loop on a new plant, one short paced session through the
backend answers what a wrong wiring, a slow link or a missing safe state would
otherwise reveal at full pressure:

1. **rest and noise**: the safe command held until the force is at rest
   (:func:`pfcdob.rest.wait_for_rest`), then 1 s recorded: its standard
   deviation about its mean is the sensor noise;
2. **a small pulse** within the limits (default up from the safe command by a tenth of
   the room there, at most 0.02 MPa), 2 s up and 2 s back: the FOPDT fit of the pulse
   (:func:`pfcdob.fit_fopdt`, which takes any piecewise-constant input) gives the
   gain's sign and size and the dead time; a change of the settled force smaller
   than 5 noise standard errors is "no response";
3. **the paced loop**: ``loop_seconds`` (default 10) at ``ts``, the safe command
   written every period: deadline misses, unreadable samples, and the round trip of
   one write and the read of the measurement after it (p50, p99);
4. **the safe state**: the safe command written flagged safe, its acknowledgement
   (:func:`pfcdob.hw.runner.confirm_safe`), and 1 s later whether the force is back
   its resting level: within 5 noise standard deviations of it, or having undone at
   least half of the pulse's response (:data:`BACK_FRACTION`). A soft actuator does
   not return exactly: creep and friction keep part of a pulse's response (the virtual
   finger keeps up to 40 % of a 0.02 MPa pulse's 1 s after it, at safe commands of 0 to
   0.1 MPa, tests/test_check.py); a plant that ignores the safe command keeps all of it.

The suggested ``--hold-samples`` is twice the longest run of unreadable samples of
the loop plus one, at least 3: what the link showed it can drop, with room.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pfcdob.hw.backends import Backend, BackendError, read_answer
from pfcdob.hw.pacing import Pacer, miss_warning, timing_stats
from pfcdob.hw.steptest import PacedPlant, wait_for_rest

__all__ = ["CheckResult", "commission", "planned_seconds"]

#: seconds of each phase (the rest wait: at least its judged window, at most its timeout)
NOISE_SECONDS = 1.0
PULSE_SECONDS = 2.0
PRE_SECONDS = 0.25  # recorded at rest before the pulse: the fit's level before its step
SAFE_SECONDS = 1.0
REST_WINDOW = 0.5
#: a settled change below this many standard errors of the noise is no response
RESPONSE_SIGMAS = 5.0
#: back at rest: at most this fraction of the pulse's response left 1 s after the safe
#: command (or within 5 noise standard deviations of the resting force)
BACK_FRACTION = 0.5


@dataclass
class CheckResult:
    """What :func:`commission` measured (the keys of ``pfcdob check --json``).

    Attributes
    ----------
    noise_std : float or None
        Sensor noise at rest, N.
    gain, delay : float or None
        The pulse's FOPDT gain (N/MPa) and dead time (s); None without a response.
    gain_sign : int
        +1, -1, or 0 (no response).
    latency_ms : dict
        ``p50``, ``p99`` of write-then-read round trips, ms.
    misses : int
        Deadline misses of the paced loop.
    unreadable : int
        Samples of the loop that could not be read.
    safe_reached : bool
        The safe command was acknowledged and the force came back to rest.
    suggested_hold_samples : int
    verdict : str
        ``"ok"`` or ``"fail"``.
    reasons : list of str
        Why it failed, in words (empty when ok).
    warnings : list of str
        What holds for this machine now rather than for the bench: the paced loop
        missing more than :data:`pfcdob.hw.pacing.MISS_WARN_PCT` % of its deadlines
        (the verdict stays ``"ok"``: the wiring and the safe state are sound, but a run
        at this ``ts`` would hold or skip samples while the machine is this busy).
    details : dict
        The rest wait, the pulse, the loop's timing statistics, the safe state.
    """

    noise_std: float | None = None
    gain: float | None = None
    gain_sign: int = 0
    delay: float | None = None
    latency_ms: dict[str, float | None] = field(
        default_factory=lambda: {"p50": None, "p99": None})
    misses: int = 0
    unreadable: int = 0
    safe_reached: bool = False
    suggested_hold_samples: int = 3
    verdict: str = "fail"
    reasons: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The JSON document (non-finite numbers as None)."""
        def clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list | tuple):
                return [clean(x) for x in v]
            if isinstance(v, float | np.floating):
                return float(v) if math.isfinite(v) else None
            if isinstance(v, np.integer):
                return int(v)
            return v

        return clean(asdict(self))


def default_pulse(u_limits: tuple[float, float], safe_command: float) -> float:
    """Up from the safe command (more input, more force), a tenth of the room there, at
    most 0.02 MPa; down only when the safe command is at the top of the range."""
    lo, hi = u_limits
    room = hi - safe_command if hi > safe_command else lo - safe_command
    return math.copysign(min(0.02, abs(room) / 10.0), room)


def planned_seconds(loop_seconds: float) -> float:
    """The plant time of :func:`commission`, the rest wait counted at its least."""
    return (REST_WINDOW + NOISE_SECONDS + PRE_SECONDS + 2 * PULSE_SECONDS + loop_seconds
            + SAFE_SECONDS)


def commission(backend: Backend, ts: float, u_limits: tuple[float, float], *,
               safe_command: float = 0.0, pulse: float | None = None,
               loop_seconds: float = 10.0, rest_timeout: float = 10.0,
               tick: Callable[[float, str], None] | None = None,
               clock: Callable[[], float] = time.perf_counter,
               sleep: Callable[[float], None] = time.sleep) -> CheckResult:
    """Commission a plant through ``backend`` (module docstring).

    Parameters
    ----------
    backend : Backend
        The connection (left open; the safe command is written last).
    ts : float
        Sample time in s.
    u_limits : (float, float)
        The plant's input limits, MPa; the pulse stays within them.
    safe_command : float
        The rest input, MPa, within the limits.
    pulse : float, optional
        The pulse's height above ``safe_command`` (MPa; default :func:`default_pulse`).
    loop_seconds : float
        Length of the paced loop, s (> 0).
    rest_timeout : float
        Longest wait for rest, s.
    tick : callable, optional
        ``tick(seconds, phase)``: plant time so far (progress).
    clock, sleep : callable
        The monotonic clock (pacing and latency) and the sleep of the pacing; injected
        by tests.

    Returns
    -------
    CheckResult

    Raises
    ------
    ValueError
        For a pulse or safe command outside the limits, or a bad length.
    """
    lo, hi = (float(v) for v in u_limits)
    if not lo <= safe_command <= hi:
        raise ValueError(f"the safe command {safe_command:g} MPa is outside the limits "
                         f"[{lo:g}, {hi:g}]")
    pulse = default_pulse((lo, hi), safe_command) if pulse is None else float(pulse)
    top = safe_command + pulse
    if not (math.isfinite(pulse) and pulse != 0.0 and lo <= top <= hi):
        raise ValueError(f"the pulse to {top:g} MPa is outside the limits [{lo:g}, {hi:g}] "
                         "(or zero)")
    if not (math.isfinite(loop_seconds) and loop_seconds > 0):
        raise ValueError(f"loop_seconds must be > 0, got {loop_seconds!r}")
    res = CheckResult()
    plant = PacedPlant(backend, ts, clock=clock, sleep=sleep)
    phase = {"name": "rest"}
    if tick is not None:
        plant.tick = lambda s: tick(s, phase["name"])
    try:
        _measure(res, plant, backend, ts, safe_command, pulse, loop_seconds, rest_timeout,
                 phase, clock, sleep)
    except BackendError as exc:
        res.reasons.append(f"the link failed: {exc}")
    finally:
        with contextlib.suppress(BackendError):
            backend.write(float(safe_command), True)
    res.verdict = "ok" if not res.reasons else "fail"
    return res


def _measure(res: CheckResult, plant: PacedPlant, backend: Backend, ts: float,
             safe: float, pulse: float, loop_seconds: float, rest_timeout: float,
             phase: dict[str, str], clock: Callable[[], float],
             sleep: Callable[[float], None]) -> None:
    from pfcdob.hw.runner import confirm_safe
    from pfcdob.identify import IdentificationError, fit_fopdt

    # 1. rest and noise
    plant.reset()
    rest = wait_for_rest(plant, safe, window=REST_WINDOW, timeout=rest_timeout)
    res.details["rest"] = {"waited_s": rest.waited, "drift_n_per_s": rest.drift,
                           "at_rest": rest.at_rest}
    if not math.isfinite(rest.drift):  # nothing (or too little) could be read
        res.reasons.append("the measurement could not be read at rest")
        return
    if not rest.at_rest:
        res.reasons.append(f"the force is not at rest after {rest.waited:g} s at the safe "
                           f"command (drift {rest.drift:+.3g} N/s)")
    phase["name"] = "noise at rest"
    y_rest = np.array([plant.step(safe) for _ in range(_n(NOISE_SECONDS, ts))])
    y_rest = y_rest[np.isfinite(y_rest)]
    if y_rest.size < 20:
        res.reasons.append("the measurement could not be read at rest")
        return
    rest_level = float(np.mean(y_rest))
    res.noise_std = float(np.std(y_rest, ddof=1))
    # 2. the pulse
    phase["name"] = f"pulse {pulse:+g} MPa"
    n_p, n0 = _n(PULSE_SECONDS, ts), _n(PRE_SECONDS, ts)
    u = np.concatenate([np.full(n0, safe), np.full(n_p, safe + pulse), np.full(n_p, safe)])
    y0 = plant.output
    ys = [y0] + [plant.step(v) for v in u[:-1]]
    t = np.arange(len(u)) * ts
    y = np.asarray(ys, dtype=float)
    good = np.isfinite(y)
    tail = max(20, n_p // 5)  # the settled end of the pulse's top
    top = y[n0 + n_p - tail:n0 + n_p][good[n0 + n_p - tail:n0 + n_p]]
    change = float(np.mean(top)) - rest_level if top.size else math.nan
    se = res.noise_std * math.sqrt(1.0 / max(top.size, 1) + 1.0 / y_rest.size)
    res.details["pulse"] = {"height_mpa": pulse, "seconds": PULSE_SECONDS,
                            "force_change_n": change}
    if not (math.isfinite(change) and abs(change) > max(RESPONSE_SIGMAS * se, 1e-9)):
        res.reasons.append(f"no response to the pulse of {pulse:+g} MPa: the force changed "
                           f"{change:+.3g} N, within the noise ({RESPONSE_SIGMAS:g} standard "
                           f"errors = {RESPONSE_SIGMAS * se:.2g} N)")
    else:
        res.gain_sign = 1 if change / pulse > 0 else -1
        try:
            fit = fit_fopdt(t[good], (u - safe)[good], y[good], initial_transient=False)
            res.gain, res.delay = fit.model.gain, fit.model.delay
            res.details["pulse"]["time_constant_s"] = fit.model.time_constant
            res.details["pulse"]["fit_warnings"] = list(fit.warnings)
        except (IdentificationError, ValueError) as exc:
            res.gain = change / pulse
            res.details["pulse"]["fit_error"] = str(exc)
        if res.gain_sign < 0:
            res.reasons.append(f"the gain is negative ({res.gain:+.3g} N/MPa): more input "
                               "gave less force (inverted wiring or sign of the sensor or "
                               "the valve); pfcdob's controllers need force rising with u")
    # 3. the paced loop at the safe command
    phase["name"] = f"paced loop at {ts * 1e3:g} ms"
    _loop(res, backend, ts, safe, loop_seconds, clock, sleep)
    # 4. the safe state
    phase["name"] = "safe command"
    backend.write(float(safe), True)
    acked = confirm_safe(backend)
    after = np.array([plant.step(safe) for _ in range(_n(SAFE_SECONDS, ts))])
    back = after[-max(20, len(after) // 5):]
    back = back[np.isfinite(back)]
    level = float(np.mean(back)) if back.size else math.nan
    tol = max(5 * res.noise_std, BACK_FRACTION * abs(change) if math.isfinite(change) else 0.0)
    held = bool(math.isfinite(level) and abs(level - rest_level) <= tol)
    res.safe_reached = bool(acked and held)
    res.details["safe"] = {"acknowledged": bool(acked), "force_n": level,
                           "rest_force_n": rest_level, "back_at_rest": held}
    if not acked:
        res.reasons.append(f"the safe command {safe:g} MPa was not acknowledged by the plant")
    elif not held:
        res.reasons.append(f"the force did not come back to rest at the safe command: "
                           f"{level:.3g} N, {rest_level:.3g} N before the pulse")


def _n(seconds: float, ts: float) -> int:
    return max(1, int(round(seconds / ts)))


def _loop(res: CheckResult, backend: Backend, ts: float, safe: float, seconds: float,
          clock: Callable[[], float], sleep: Callable[[float], None]) -> None:
    """The paced loop: the safe command each period, the write-then-read round trips."""
    pacer = Pacer(ts, clock=clock, sleep=sleep)
    n = _n(seconds, ts)
    deadlines, wakes, dones, trips = [], [], [], []
    unreadable, run, longest = 0, 0, 0
    pacer.start()
    for _ in range(n):
        _, deadline, wake = pacer.wait()
        t0 = clock()
        backend.write(float(safe))
        try:
            y = float(read_answer(backend, 0.9 * ts))
            ok = math.isfinite(y)
        except (BackendError, TypeError, ValueError):
            ok = False
        done = clock()
        if ok:
            trips.append(done - t0)
            run = 0
        else:
            unreadable += 1
            run += 1
            longest = max(longest, run)
        deadlines.append(deadline)
        wakes.append(wake)
        dones.append(done)
    stats = timing_stats(deadlines, wakes, dones, ts, pacer.skipped)
    res.misses = int(stats["deadline_misses"])
    miss = miss_warning(stats)
    if miss is not None:
        res.warnings.append(f"the paced loop at ts {ts * 1e3:g} ms: {miss}: a run would hold "
                            "or skip samples on this machine as busy as now (close other "
                            "programs, or a longer --ts)")
    res.unreadable = unreadable
    if trips:
        p50, p99 = np.percentile(np.asarray(trips) * 1e3, [50, 99])
        res.latency_ms = {"p50": float(p50), "p99": float(p99)}
    res.suggested_hold_samples = max(3, 2 * longest + 1)
    res.details["loop"] = {"seconds": seconds, "samples": n, "longest_unreadable_run": longest,
                           "timing": stats}
