"""Pacing a loop against absolute deadlines, and measuring how well it kept time.

:class:`Pacer` wakes a loop at ``t0 + k ts`` (sleep, then spin for the last
``spin`` s) with an injected clock and sleep; :func:`timing_stats` summarises
lateness, compute time and deadline misses; :func:`empty_loop_baseline` runs an
empty paced loop in a second process at the same time, so that a report can
tell the machine's own hiccups (which hit both loops) from the controller's
cost (which hits only the real one); :func:`calibrate` measures a
controller's step cost before a run.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["Pacer", "calibrate", "empty_loop", "empty_loop_baseline", "timing_stats"]


class Pacer:
    """Wake at absolute deadlines ``t0 + k period``: sleep, then spin the last ``spin`` s.

    Parameters
    ----------
    period : float
        In s, > 0.
    spin : float
        Busy-wait this long before each deadline (s), >= 0; 0 sleeps all the way.
    clock, sleep : callable
        Injected for tests (default ``time.perf_counter`` and ``time.sleep``);
        ``clock()`` returns s, ``sleep(s)`` waits.

    Raises
    ------
    ValueError
        For a non-finite or non-positive ``period`` or a negative ``spin``.

    Notes
    -----
    :meth:`wait` returns ``(k, deadline, wake)``. If the caller is already
    more than a period late, the missed deadlines are skipped: ``k`` jumps to
    the most recent deadline (counted in :attr:`skipped`).
    """

    def __init__(self, period: float, spin: float = 0.0003, *,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be > 0 s, got {period!r}")
        if not (math.isfinite(spin) and spin >= 0):
            raise ValueError(f"spin must be >= 0 s, got {spin!r}")
        self.period = float(period)
        self.spin = float(spin)
        self.clock = clock
        self.sleep = sleep
        self.t0: float | None = None
        self.k = -1
        self.skipped = 0
        self._last_skip = 0

    def start(self, t0: float | None = None) -> None:
        """Set deadline 0 and restart the count (and :attr:`skipped`).

        Parameters
        ----------
        t0 : float, optional
            Time of deadline 0 on ``clock``, in s (default: now); the first
            :meth:`wait` returns at ``t0``.
        """
        self.t0 = self.clock() if t0 is None else float(t0)
        self.k = -1
        self.skipped = 0
        self._last_skip = 0

    def wait(self) -> tuple[int, float, float]:
        """Wait for the next deadline.

        Returns
        -------
        k : int
            The deadline's index (after any skipped ones).
        deadline : float
            Its time on ``clock`` in s, ``t0 + k period``.
        wake : float
            When the wait returned, on ``clock`` (>= ``deadline``).
        """
        if self.t0 is None:
            self.start()
        clock = self.clock
        self.k += 1
        deadline = self.t0 + self.k * self.period
        now = clock()
        late = now - deadline
        self._last_skip = 0
        if late >= self.period:
            skip = int(late // self.period)
            self.k += skip
            self.skipped += skip
            self._last_skip = skip
            deadline = self.t0 + self.k * self.period
        remaining = deadline - now
        if remaining > self.spin:
            self.sleep(remaining - self.spin)
        now = clock()
        while now < deadline:
            now = clock()
        return self.k, deadline, now

    def catch_up(self, wake: float) -> int:
        """After a wait that returned at ``wake`` a period or more after its deadline (the
        sleep itself overslept: :meth:`wait` measures lateness before it sleeps, so it
        returned the deadline it slept for), jump :attr:`k` to the most recent deadline
        at or before ``wake``, counted in :attr:`skipped` and :attr:`last_skip`.

        A paced record calls it so that what it reads at that wake is filed at the
        deadline it belongs to; a control loop does not, and logs the wake's lateness.

        Parameters
        ----------
        wake : float
            The last :meth:`wait`'s ``wake``, on ``clock``.

        Returns
        -------
        int
            The deadlines jumped over (0 for a wake within a period of its deadline).
        """
        if self.t0 is None:
            return 0
        over = int((wake - (self.t0 + self.k * self.period)) // self.period)
        if over < 1:
            return 0
        self.k += over
        self.skipped += over
        self._last_skip += over
        return over

    def resume(self) -> None:
        """Move the deadlines so that the next :meth:`wait` returns one period from now
        (after a pause of the caller: nothing is skipped; :attr:`k` and :attr:`skipped`
        go on)."""
        if self.t0 is None:
            self.start()
            return
        self.t0 = self.clock() - self.k * self.period
        self._last_skip = 0

    @property
    def last_skip(self) -> int:
        """The deadlines the last :meth:`wait` skipped (0 when it was on time)."""
        return self._last_skip

    def skipped_below(self, n: int) -> int:
        """The deadlines skipped before index ``n``: :attr:`skipped` less those the last
        wait jumped over at or beyond ``n`` (a loop of ``n`` deadlines that ends on a late
        wake did not skip the periods after its end).

        Parameters
        ----------
        n : int
            The loop's number of deadlines (it stopped at the first ``k >= n``).
        """
        beyond = max(0, min(self._last_skip, self.k - int(n)))
        return self.skipped - beyond


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else math.nan


#: a paced loop that misses more than this percentage of its deadlines is flagged (run's
#: and check's warnings): a late sample or two is a busy machine, more is a loop that holds
#: or skips samples
MISS_WARN_PCT = 0.1


def miss_warning(stats: dict[str, Any]) -> str | None:
    """The warning of a loop's :func:`timing_stats` when it missed more than
    :data:`MISS_WARN_PCT` % of its deadlines, else None."""
    if not stats.get("n") or not stats["miss_pct"] > MISS_WARN_PCT:
        return None
    return (f"{stats['deadline_misses']} deadline misses ({stats['miss_pct']:.2f} %), "
            f"{stats['skipped']} skipped periods")


def timing_stats(deadlines: Sequence[float], wakes: Sequence[float], dones: Sequence[float],
                 period: float, skipped: int = 0) -> dict[str, Any]:
    """Timing statistics of a paced loop (all times in s).

    Parameters
    ----------
    deadlines : sequence of float
        The deadline of each iteration (as :meth:`Pacer.wait` returns it).
    wakes : sequence of float
        When each iteration woke up.
    dones : sequence of float
        When each iteration finished its work; all three of the same length.
    period : float
        The loop's period in s.
    skipped : int
        Deadlines the pacer skipped (:attr:`Pacer.skipped`), reported as is.

    Returns
    -------
    dict
        ``n``, ``period``, ``period_mean``, ``period_jitter_std`` and
        ``period_jitter_max`` (of wake-to-wake intervals vs ``period``, skipped
        deadlines excluded), ``lateness_p50/p99/max`` (wake - deadline),
        ``compute_p50/p99/max`` (done - wake), ``deadline_misses`` (done > next
        deadline), ``miss_pct``, ``skipped``, and ``late_wake_misses``: the
        misses where the wake-up itself was already late by more than half a
        period (the machine, not the work). NaN where there is no data.
    """
    d = np.asarray(deadlines, dtype=float)
    w = np.asarray(wakes, dtype=float)
    e = np.asarray(dones, dtype=float)
    n = int(d.size)
    late = w - d
    comp = e - w
    miss = e > d + period
    per = np.diff(w)
    step = np.diff(d)
    regular = np.abs(step - period) < 0.5 * period
    per = per[regular]
    jit = per - period
    return {
        "n": n,
        "period": period,
        "period_mean": float(per.mean()) if per.size else math.nan,
        "period_jitter_std": float(jit.std()) if jit.size else math.nan,
        "period_jitter_max": float(np.abs(jit).max()) if jit.size else math.nan,
        "lateness_p50": _pct(late, 50),
        "lateness_p99": _pct(late, 99),
        "lateness_max": float(late.max()) if n else math.nan,
        "compute_p50": _pct(comp, 50),
        "compute_p99": _pct(comp, 99),
        "compute_max": float(comp.max()) if n else math.nan,
        "deadline_misses": int(miss.sum()),
        "late_wake_misses": int((miss & (late > 0.5 * period)).sum()),
        "miss_pct": 100.0 * float(miss.mean()) if n else math.nan,
        "skipped": int(skipped),
    }


def empty_loop(period: float, duration: float, spin: float = 0.0003, *,
               t0: float | None = None, clock: Callable[[], float] = time.perf_counter,
               sleep: Callable[[float], None] = time.sleep) -> dict[str, Any]:
    """An empty paced loop (no work) for ``duration`` s: its :func:`timing_stats`.

    Parameters
    ----------
    period : float
        Loop period in s, > 0.
    duration : float
        Length in s: ``round(duration / period)`` deadlines.
    spin : float
        Busy-wait before each deadline in s (as :class:`Pacer`).
    t0 : float, optional
        Deadline 0 on ``clock`` in s (default: now).
    clock, sleep : callable
        Injected clock (s) and sleep, as in :class:`Pacer`.

    Returns
    -------
    dict
        :func:`timing_stats` of the loop (``dones`` taken right after waking).
    """
    pacer = Pacer(period, spin, clock=clock, sleep=sleep)
    n = int(round(duration / period))
    dl, wk, dn = [], [], []
    pacer.start(t0)
    while True:
        k, deadline, wake = pacer.wait()
        if k >= n:
            break
        dl.append(deadline)
        wk.append(wake)
        dn.append(clock())
    return timing_stats(dl, wk, dn, period, pacer.skipped_below(n))


class _Baseline:
    """An empty paced loop running in a child process (see :func:`empty_loop_baseline`)."""

    def __init__(self, period: float, duration: float, spin: float) -> None:
        code = ("import sys; from pfcdob.hw.pacing import _baseline_main; "
                "_baseline_main(sys.argv[1:])")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, repr(period), repr(duration), repr(spin)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )
        self.ready = self.proc.stdout.readline().strip() == "ready"

    def start(self, t0: float) -> None:
        if self.ready:
            self.proc.stdin.write(f"{t0!r}\n")
            self.proc.stdin.flush()

    def result(self, timeout: float) -> dict[str, Any] | None:
        try:
            out, _ = self.proc.communicate(timeout=timeout)
            return json.loads(out.strip().splitlines()[-1])
        except (subprocess.TimeoutExpired, ValueError, IndexError, OSError):
            self.kill()
            return None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _baseline_main(argv: list[str]) -> None:
    period, duration, spin = (float(a) for a in argv)
    print("ready", flush=True)
    line = sys.stdin.readline()
    if not line.strip():
        return
    t0 = float(line)
    print(json.dumps(empty_loop(period, duration, spin, t0=t0)), flush=True)


def empty_loop_baseline(period: float, duration: float, spin: float = 0.0003) -> _Baseline:
    """Start an empty paced loop in a child process; call ``.start(t0)``, then ``.result()``.

    Both loops use the same clock (``time.perf_counter`` is system-wide on
    Linux, macOS and Windows), so they run over the same interval of real
    time and see the same machine hiccups. ``.start(t0)`` sets the child's
    deadline 0 (the runner passes its own plus half a period, so the two loops
    do not compete for a core at the same instant); ``.result(timeout)``
    returns the child's :func:`timing_stats`, or None if it failed or did not
    finish within ``timeout`` s (it is then killed).

    Parameters
    ----------
    period : float
        Loop period in s (the run's ``ts``).
    duration : float
        Length of the empty loop in s (the run's duration).
    spin : float
        Busy-wait before each deadline in s (as :class:`Pacer`).

    Returns
    -------
    object
        The child process's handle, with ``ready`` (the child started),
        ``start(t0)``, ``result(timeout)`` and ``kill()``.
    """
    return _Baseline(period, duration, spin)


def calibrate(controller: Any, n: int = 300, clock: Callable[[], float] = time.thread_time,
              batch: int = 10) -> dict[str, float]:
    """Cost of ``controller.step`` over ``n`` un-paced steps; resets the controller after.

    The cost is CPU time (this thread's, by default), timed over batches of ``batch``
    steps: a busy machine that preempts the process mid-step (milliseconds) is the
    machine's load, which the run's timing report counts, not the step's cost; a
    wall-clock p99 of 300 steps on a loaded PC was such a preemption, and ``run`` refused
    ``--ts 2 ms`` at random. The batch also shares out the clock's own call (a system
    call for the thread's CPU time).

    Parameters
    ----------
    controller : object
        Controller protocol object (``step(setpoint, y)``, ``reset()``); stepped
        with setpoint 1 and measurement 0.
    n : int
        Steps timed, >= 1, after one untimed step (compiled kernels compile or load from
        their cache at their first call: the run makes that call before its first
        deadline too).
    clock : callable
        Clock in s (default ``time.thread_time``).
    batch : int
        Steps per timing, >= 1.

    Returns
    -------
    dict
        ``step_p50``, ``step_p99`` and ``step_max``: per-step cost in s (each batch's
        time over its steps).
    """
    times = []
    y = 0.0
    batch = max(1, int(batch))
    controller.step(1.0, y)
    for start in range(0, n, batch):
        m = min(batch, n - start)
        t = clock()
        for _ in range(m):
            controller.step(1.0, y)
        times.append((clock() - t) / m)
    controller.reset()
    a = np.asarray(times)
    return {"step_p50": _pct(a, 50), "step_p99": _pct(a, 99), "step_max": float(a.max())}
