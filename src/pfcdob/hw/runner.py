"""The real-time runner: a paced control loop, timing statistics, faults, an append-only log.

:func:`run_realtime` runs any pfcdob controller against a backend
(:mod:`pfcdob.hw.backends`) at sample time ``ts``. Per sample k:

1. wait for the absolute deadline ``t0 + k ts`` (:class:`Pacer`: sleep, then
   spin for the last ``spin`` s);
2. ``y = backend.read(read_timeout)`` and check it (:class:`FaultDetector`):
   non-finite, out of ``[y_min, y_max]``, no fresh sample (timeout, a missed
   packet), the device gone, or the same value ``stuck_samples`` times in a row;
3. if the sample is good: ``u = controller.step(r(k), y)``; if not, the
   controller is *not* stepped: the last valid command is held for up to
   ``hold_samples`` faulty samples in a row, after which the safe command is
   written and the run stops with a report. A good sample in between resumes
   control;
4. ``backend.write(clip(u))``: every command is clipped to ``[u_min, u_max]``;
5. append the sample to the log (:class:`RunLog`, flushed every
   ``flush_interval`` s).

A :class:`~pfcdob.hw.watchdog.Watchdog` watches every sample for lost
tracking, oscillation and a high fraction of held samples; on a trip the run
warns (``on_loss="warn"``, the default: ``on_watchdog`` is called at once) or
goes to the safe command and stops (``on_loss="safe"``). The report ends
with a verdict (:func:`~pfcdob.hw.watchdog.verdict`): did the last step
settle, does it oscillate, how much was held, what tripped. An optional
``status`` callback receives a live status about every ``status_interval``
s, from its own thread (the loop only queues a tuple).

The controller starts bumpless (``reset(u0=start_input, y0=y(0))``) at the
first good sample when it takes an operating point and ``bumpless`` is set:
the plant is assumed held at ``start_input`` (default the safe command).

The run always ends by writing the safe command: at the end of the duration,
on a persistent fault, on Ctrl-C or SIGTERM (caught while the run is active),
and on any unexpected exception.

Timing (:func:`timing_stats`): lateness = wake-up time - deadline; compute =
time from wake-up to the end of the sample's work (read, step, write, log);
a deadline miss is a sample whose work ended after the next deadline; when
the loop wakes more than one period late, the missed deadlines are skipped
(``skipped``; the log's ``t`` column jumps) rather than run back to back.
:func:`empty_loop_baseline` runs an empty paced loop in a second process at
the same time, so the report can tell the machine's own hiccups (which hit
both loops) from the controller's cost (which hits only the real one).
"""

from __future__ import annotations

import contextlib
import gc
import inspect
import math
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob.hw.backends import (
    Backend,
    BackendError,
    ReadTimeout,
    backend_events,
    describe_backend,
    sync_backend,
)
from pfcdob.hw.faults import FaultDetector, HoldThenSafe
from pfcdob.hw.pacing import (
    Pacer,
    calibrate,
    empty_loop,
    empty_loop_baseline,
    miss_warning,
    timing_stats,
)
from pfcdob.hw.runlog import LOG_COLUMNS, LOG_FORMAT, LogWriteError, RunLog, read_log_header
from pfcdob.hw.watchdog import Watchdog, WatchdogConfig, WatchdogEvent, verdict
from pfcdob.loop import LoopRecorder, reference_signal, run_samples
from pfcdob.protocols import Controller

__all__ = [
    "LOG_COLUMNS",
    "LOG_FORMAT",
    "FaultDetector",
    "HoldThenSafe",
    "Pacer",
    "RunConfig",
    "RunLog",
    "RunResult",
    "calibrate",
    "empty_loop",
    "empty_loop_baseline",
    "format_report",
    "read_log_header",
    "run_realtime",
    "timing_stats",
]


# ---------------------------------------------------------------------------
# the runner
# ---------------------------------------------------------------------------
@dataclass
class RunConfig:
    """Settings of a real-time run (times in s, forces in N, pressures in MPa).

    Parameters
    ----------
    ts : float
        Sample time (default 2 ms).
    duration : float
        Run length.
    spin : float
        Busy-wait before each deadline.
    u_min, u_max : float
        Actuator limits; every command is clipped to them.
    safe_command : float
        Written on a persistent fault, on Ctrl-C/SIGTERM and at the end.
    hold_samples : int
        Faulty samples in a row during which the last valid command is held
        before going to the safe command (0: go to safe at once).
    y_min, y_max : float
        Valid measurement range.
    stuck_samples : int
        Identical readings in a row that count as a stuck sensor (0: off).
    read_timeout : float, optional
        How long a read may wait for a fresh sample (default 0.3 ts).
    flush_interval : float
        Log flush interval (<= 0.1 s).
    on_loss : {"warn", "safe"}
        What a watchdog trip does: warn and go on, or go safe and stop.
    watchdog : WatchdogConfig
        The watchdog's thresholds.
    start_input : float, optional
        The input the plant holds when the run starts (default the safe command),
        for the bumpless start.
    bumpless : bool
        Start the controller at ``(start_input, y(0))`` (when it takes them).
    """

    ts: float = 0.002
    duration: float = 10.0
    spin: float = 0.0003
    u_min: float = -math.inf
    u_max: float = math.inf
    safe_command: float = 0.0
    hold_samples: int = 10
    y_min: float = -1.0
    y_max: float = 50.0
    stuck_samples: int = 500
    read_timeout: float | None = None
    flush_interval: float = 0.1
    on_loss: str = "warn"
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    start_input: float | None = None
    bumpless: bool = True

    def __post_init__(self) -> None:
        if self.on_loss not in ("warn", "safe"):
            raise ValueError(f"on_loss must be 'warn' or 'safe', got {self.on_loss!r}")
        if not isinstance(self.watchdog, WatchdogConfig):
            raise TypeError("watchdog must be a pfcdob.hw.watchdog.WatchdogConfig")
        for name in ("ts", "duration"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool)
                    and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0 s, got {v!r}")
        run_samples(self.duration, self.ts)  # at most MAX_SAMPLES
        if not (math.isfinite(self.spin) and 0 <= self.spin):
            raise ValueError(f"spin must be >= 0 s, got {self.spin!r}")
        if not self.u_min < self.u_max:
            raise ValueError(f"u_min ({self.u_min!r}) must be < u_max ({self.u_max!r})")
        if not (math.isfinite(self.safe_command)
                and self.u_min <= self.safe_command <= self.u_max):
            raise ValueError(f"safe_command ({self.safe_command!r}) must be finite and within "
                             f"[u_min, u_max] = [{self.u_min!r}, {self.u_max!r}]")
        if int(self.hold_samples) != self.hold_samples or self.hold_samples < 0:
            raise ValueError(f"hold_samples must be an integer >= 0, got {self.hold_samples!r}")
        if int(self.stuck_samples) != self.stuck_samples or self.stuck_samples < 0:
            raise ValueError(f"stuck_samples must be an integer >= 0, got "
                             f"{self.stuck_samples!r}")
        if not self.y_min < self.y_max:
            raise ValueError(f"y_min ({self.y_min!r}) must be < y_max ({self.y_max!r})")
        if self.read_timeout is None:
            self.read_timeout = 0.3 * self.ts
        if not (math.isfinite(self.read_timeout) and 0 <= self.read_timeout < self.ts):
            raise ValueError(f"read_timeout must be in [0, ts), got {self.read_timeout!r}")
        if self.start_input is not None and not (
                math.isfinite(self.start_input) and self.u_min <= self.start_input <= self.u_max):
            raise ValueError(f"start_input ({self.start_input!r}) must be finite and within "
                             f"[u_min, u_max]")

    @property
    def n_samples(self) -> int:
        return int(round(self.duration / self.ts))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


#: ``status(t, r, y, u, error, misses, held)``: the live status of a run
Status = Callable[[float, float, float, float, float, int, int], None]


@dataclass
class RunResult:
    """A real-time run: the signals (:class:`pfcdob.ClosedLoopResult`) and the report.

    ``report`` holds ``stop_reason``, ``samples``, ``faults`` (counts by kind),
    ``fault_events`` (first sample, kind, action of each fault episode),
    ``backend_events`` (the backend's event counts during the run: bad input it
    discarded, stale acknowledgements, a served plant's free runs;
    ``backend_events_before_run`` before it), ``timing``,
    ``baseline`` (the empty loop's timing, if run), ``added_misses``,
    ``safe_command_written`` (true only when the plant acknowledged the safe
    command: see :func:`confirm_safe`), ``log_error`` (why writing the log
    failed, or None), ``first_sample_unix`` (``time.time()`` at the first paced
    sample) and ``warnings``.

    Parameters
    ----------
    result : ClosedLoopResult
        The recorded signals of the samples run.
    report : dict
        The run report (above).
    log_path : pathlib.Path, optional
        The run log, if one was written.
    extra : dict of numpy.ndarray
        Per-sample ``t_wall``, ``lateness``, ``compute`` (s), ``fault`` and ``action``.
    """

    result: Any
    report: dict[str, Any]
    log_path: Path | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> str:
        return format_report(self.report)


def _ms(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) \
        else f"{1e3 * v:.3f} ms"


def format_report(rep: dict[str, Any]) -> str:
    """Human-readable lines of a run report.

    Parameters
    ----------
    rep : dict
        :attr:`RunResult.report`.
    """
    lines = [f"stop: {rep.get('stop_reason')}  ({rep.get('samples')} samples, "
             f"{rep.get('duration_s', 0):.3f} s)"]
    tm = rep.get("timing") or {}
    bl = rep.get("baseline")
    if tm:
        lines.append("timing           this loop" + ("      empty loop" if bl else ""))
        rows = [("period mean", "period_mean"), ("jitter std", "period_jitter_std"),
                ("jitter max", "period_jitter_max"), ("lateness p50", "lateness_p50"),
                ("lateness p99", "lateness_p99"), ("lateness max", "lateness_max"),
                ("compute p50", "compute_p50"), ("compute p99", "compute_p99"),
                ("compute max", "compute_max")]
        for name, key in rows:
            s = f"  {name:<14} {_ms(tm.get(key)):>12}"
            if bl:
                s += f"    {_ms(bl.get(key)):>12}"
            lines.append(s)
        for name, key in (("deadline misses", "deadline_misses"),
                          ("  late wake-ups", "late_wake_misses"),
                          ("skipped periods", "skipped")):
            s = f"  {name:<14} {tm.get(key)!s:>12}"
            if bl:
                s += f"    {bl.get(key)!s:>12}"
            lines.append(s)
        if bl:
            lines.append(f"  misses added by the controller (this - empty): "
                         f"{rep.get('added_misses')}")
    if rep.get("faults"):
        lines.append("faults: " + ", ".join(f"{k} x{v}" for k, v in rep["faults"].items()))
        events = rep.get("fault_events", [])
        lines.append(f"fault episodes: {len(events)} (each its first sample; the counts above "
                     "are samples)")
        for ev in events[:20]:
            lines.append(f"  t={ev['t']:.3f} s: {ev['fault']} -> {ev['action']}")
        if len(events) > 20:
            lines.append(f"  ... and {len(events) - 20} more episodes (all in the log's report)")
    else:
        lines.append("faults: none")
    be = rep.get("backend_events") or {}
    if be:
        lines.append("backend: " + ", ".join(f"{k} {v}" for k, v in sorted(be.items())))
    lines.append(f"safe command written: {rep.get('safe_command_written')}")
    if rep.get("startup_s") is not None:
        lines.append(f"start-up: first paced sample {rep['startup_s']:.3f} s after launch")
    for w in rep.get("warnings", []):
        lines.append(f"WARNING: {w}")
    v = rep.get("verdict")
    if v:
        lines.append(_verdict_line(v))
    return "\n".join(lines)


def _verdict_line(v: dict[str, Any]) -> str:
    held = f"{100 * v.get('held_fraction', 0.0):.1f} % held"
    if v.get("settled") is None:
        step = "settling not judged (no step long enough before the end)"
    else:
        st = v.get("settling_time")
        step = (f"settled in {st:.3g} s" if st is not None else "not settled") + (
            ", oscillating" if v.get("oscillating") else ", not oscillating")
    if v.get("ok"):
        return f"verdict: ok ({step}, {held}, watchdog quiet)"
    return "verdict: failed (" + "; ".join(v.get("reasons", [])) + ")"


class _Signals:
    """SIGINT/SIGTERM -> a flag, while a run is active (main thread only).

    Nested uses share the outermost one: the whole run (its start, the loop, the
    safe command, the report and the log's close) turns a Ctrl-C into the flag,
    so a second Ctrl-C (or a SIGINT after the loop ended) cannot cut the report
    out of the log; :func:`run_realtime` raises ``KeyboardInterrupt`` after it.
    """

    _active: _Signals | None = None

    def __init__(self) -> None:
        self.received: str | None = None
        self._old: dict[int, Any] = {}
        self._outer: _Signals | None = None

    def __enter__(self) -> _Signals:
        if _Signals._active is not None:  # inside a run's guard: its flag
            self._outer = _Signals._active
            return self._outer
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
            _Signals._active = self
        return self

    def _handler(self, signum: int, frame: Any) -> None:
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc: Any) -> None:
        if self._outer is not None:
            return
        for sig, old in self._old.items():
            signal.signal(sig, old)
        if _Signals._active is self:
            _Signals._active = None


@contextlib.contextmanager
def collector_off(paced: bool) -> Iterator[None]:
    """Collect and freeze what exists, and keep the cyclic garbage collector off while
    paced: it can pause for milliseconds once the recorded columns are long (the loop
    makes no reference cycles; reference counting frees the rest).

    Parameters
    ----------
    paced : bool
        Only a paced run turns the collector off.
    """
    was_enabled = gc.isenabled()
    if paced:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        yield
    finally:
        if paced:
            gc.unfreeze()
            if was_enabled:
                gc.enable()


def drive(pacer: Pacer, paced: bool, n: int, clock: Callable[[], float],
          sample: Callable[[int, float, float], bool],
          progress: Callable[[int], None] | None = None,
          poll: Callable[[], bool] | None = None) -> tuple[int, str | None]:
    """The samples of a run (one channel or many): ``sample(k, deadline, wake)`` at each
    deadline of the started ``pacer`` (un-paced: at once) until ``n`` samples, a SIGINT
    or SIGTERM, ``poll()`` true or ``sample`` false.

    Parameters
    ----------
    pacer : Pacer
        Started at the run's first deadline.
    paced : bool
        ``False``: the samples back to back (logic tests).
    n : int
        Samples in the run.
    clock : callable
        The clock of an un-paced run's times.
    sample : callable
        ``sample(k, deadline, wake) -> bool``: one sample; false stops the run.
    progress : callable, optional
        ``progress(k)`` after each sample.
    poll : callable, optional
        Asked before each sample; true stops the run (it has gone safe).

    Returns
    -------
    tuple
        The periods skipped within the run (the last wait may jump past its end), and
        the signal's name if one ended it (else None).
    """
    k = -1
    received = None
    with _Signals() as signals:
        while True:
            if paced:
                k, deadline, wake = pacer.wait()
            else:
                k += 1
                deadline = wake = clock()
            if k >= n:
                break
            if signals.received:
                received = signals.received
                break
            if poll is not None and poll():
                break
            if not sample(k, deadline, wake):
                break
            if progress is not None:
                progress(k)
    return (pacer.skipped_below(n) if k >= n else pacer.skipped), received


def run_realtime(
    controller: Controller,
    backend: Backend,
    reference: Any,
    config: RunConfig,
    *,
    log: str | Path | RunLog | None = None,
    model: dict[str, Any] | None = None,
    extra_config: dict[str, Any] | None = None,
    paced: bool = True,
    baseline: bool = False,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    on_watchdog: Callable[[WatchdogEvent], None] | None = None,
    status: Status | None = None,
    status_interval: float = 0.25,
    control: Any = None,
) -> RunResult:
    """Run ``controller`` against ``backend`` in real time (see the module docstring).

    Parameters
    ----------
    controller : Controller
        Follows :class:`pfcdob.protocols.Controller`; its ``ts`` must equal ``config.ts``.
    backend : Backend
        :class:`pfcdob.hw.backends.Backend`.
    reference : float, callable of t, Step, Sinusoid or array
        The setpoint in N, sampled at ``k ts``.
    config : RunConfig
        Timing, limits and fault handling.
    log : path or RunLog, optional
        The append-only CSV log (``config`` and ``model`` go into its header).
    model : dict, optional
        The model the controller was designed from, recorded in the log header.
    extra_config : dict, optional
        More settings recorded in the log header (command line, design).
    paced : bool
        ``False`` runs as fast as possible (logic tests; no timing meaning).
    baseline : bool
        Run :func:`empty_loop_baseline` alongside (paced runs only).
    clock, sleep
        Injected clock (s) and sleep.
    overwrite : bool
        Allow replacing an existing log file.
    progress : callable, optional
        ``progress(k)`` after each sample.
    on_watchdog, status, status_interval
        ``on_watchdog(event)`` when the watchdog trips (in the loop); ``status(t,
        r, y, u, error, misses, held)`` every ``status_interval`` s (> 0), own thread.
    control : pfcdob.hw.control.ControlChannel, optional
        Publishes the samples, takes a safe-stop command (its own thread).

    Returns
    -------
    RunResult
        The backend is closed and the log finished in every case.

    Raises
    ------
    ValueError
        If the controller's ``ts`` differs from ``config.ts``.
    """
    ts = config.ts
    if abs(float(controller.ts) - ts) > 1e-12:
        raise ValueError(f"controller ts ({controller.ts!r}) differs from config.ts ({ts!r})")
    runlog = _open_log(log, controller, backend, config, model, extra_config, clock, overwrite)
    run = _Run(controller, backend, config, reference_signal(reference, config.n_samples, ts),
               runlog, clock)
    run.on_watchdog = on_watchdog
    return _guarded(run, Pacer(ts, config.spin, clock=clock, sleep=sleep), paced, baseline,
                    progress, control, status, status_interval)


def _guarded(run: _Run, pacer: Pacer, paced: bool, baseline: bool,
             progress: Callable[[int], None] | None, control: Any, status: Status | None,
             status_interval: float) -> RunResult:
    """The run from its baseline to its report, SIGINT/SIGTERM a flag throughout
    (:class:`_Signals`); an interrupt that came after the loop is raised after the report."""
    with _Signals() as signals:
        base = _start_baseline(run.config, run.warnings) if (paced and baseline) else None
        error = _loop_watched(run, pacer, paced, base, progress, control, status,
                              status_interval)
        try:
            result = _conclude(run, base, paced, error)
        finally:
            run.stopped.set()
            if control is not None:
                control.close(run.stop_reason)
    if signals.received and run.stop_reason != signals.received:
        raise KeyboardInterrupt  # it came after the loop: the report is written, then this
    return result


def _loop_watched(run: _Run, pacer: Pacer, paced: bool, base: Any,
                  progress: Callable[[int], None] | None, control: Any,
                  status: Status | None, status_interval: float) -> BaseException | None:
    """The loop with its control channel and status thread; the exception it ended on."""
    printer, error = None, None
    try:
        if control is not None:
            control.start(run)
        if status is not None:
            printer = _StatusThread(status, run, status_interval)
        run.loop(pacer, paced, base, progress)
    except BaseException as exc:  # the actuator goes safe whatever happened
        run.stop_reason, error = f"error: {type(exc).__name__}: {exc}", exc
    finally:
        if printer is not None:
            printer.stop()
    return error


def _conclude(run: _Run, base: Any, paced: bool, error: BaseException | None) -> RunResult:
    """After the loop: the safe command (again if unacknowledged), the report, the log."""
    backend, config = run.backend, run.config
    if not run.safe_written:
        if run.safe_tried:
            run.warnings.append("the plant did not acknowledge the safe command; sent again")
        run.safe_written = _final_safe(backend, config.safe_command, run.warnings)
    run.safe_reached.set()  # a safe stop asked for as the loop ended is answered now
    early = error is None and run.stop_reason != "completed"
    if early and base is not None:  # its comparison is of the whole duration: not to wait for
        run.warnings.append("the empty-loop baseline was stopped with the run (it stopped early)")
    base_stats = _baseline_result(base, config, run.warnings, error is not None or early)
    report = None if error is not None else run.report(paced, base_stats)
    _finish(run.runlog, backend, report, run.warnings)
    if error is not None:
        raise error
    return run.result(report)


def _open_log(log: str | Path | RunLog | None, controller: Controller, backend: Backend,
              config: RunConfig, model: dict[str, Any] | None,
              extra_config: dict[str, Any] | None, clock: Callable[[], float],
              overwrite: bool) -> RunLog | None:
    if isinstance(log, RunLog) or log is None:
        return log
    full_config = {"run": config.to_dict(), "controller": repr(controller),
                   "backend": describe_backend(backend), **(extra_config or {})}
    return RunLog(log, full_config, model, flush_interval=config.flush_interval, clock=clock,
                  overwrite=overwrite)


class _Run:
    """The state of one real-time run: the loop, its fault policy, timing and records."""

    def __init__(self, controller: Controller, backend: Backend, config: RunConfig,
                 r_all: np.ndarray, runlog: RunLog | None, clock: Callable[[], float]) -> None:
        self.controller, self.backend, self.config = controller, backend, config
        self.r_all, self.runlog, self.clock = r_all, runlog, clock
        n = config.n_samples
        self.rec = LoopRecorder(controller, n, config.u_min, config.u_max)
        self.policy = HoldThenSafe(config.hold_samples, config.safe_command)
        self.detector = FaultDetector(config.y_min, config.y_max, int(config.stuck_samples))
        self.extra: dict[str, list[Any]] = {c: [] for c in
                                            ("t_wall", "lateness", "compute", "fault", "action")}
        #: the sample index k of each sample run (a skipped period has none)
        self.ks: list[int] = []
        self.deadlines: list[float] = []
        self.wakes: list[float] = []
        self.dones: list[float] = []
        self.warnings: list[str] = []
        self.stop_reason = "completed"
        self.safe_written = False
        self.safe_tried = False
        self.log_error: str | None = None
        self.first_sample_unix: float | None = None
        self.write_fault: str | None = None
        self.skipped = 0
        self.t_start = 0.0
        self.events_before = Counter()
        self.watch = Watchdog(config.ts, config.watchdog)
        self.on_watchdog: Callable[[WatchdogEvent], None] | None = None
        self.held_flags: list[bool] = []
        self.live_misses = 0
        self.live_held = 0
        #: (t, r, y, u, error, misses, held) of the last sample, for the status thread
        self.latest: tuple[float, float, float, float, float, int, int] | None = None
        self.started = False
        self.start_note: str | None = None
        #: set from another thread (the control channel) to stop on the safe command
        self.stop_request: str | None = None
        #: set once the loop has ended and the safe command is written
        self.stopped = threading.Event()
        #: set when a requested stop has written the safe command (before the report)
        self.safe_reached = threading.Event()

    def request_stop(self, reason: str) -> None:
        """Ask the loop, from any thread, to write the safe command and stop.

        Parameters
        ----------
        reason : str
            The stop reason the report gives.
        """
        self.stop_request = reason

    def _bumpless(self, y: float) -> None:
        """Start the controller at the plant's operating point (first good sample)."""
        self.started = True
        cfg = self.config
        if not cfg.bumpless:
            return
        reset = getattr(self.controller, "reset", None)
        try:
            params = inspect.signature(reset).parameters if reset is not None else {}
        except (TypeError, ValueError):
            params = {}
        if "u0" not in params or "y0" not in params:
            return
        u0 = cfg.safe_command if cfg.start_input is None else cfg.start_input
        try:
            reset(u0=u0, y0=y)
        except (TypeError, ValueError) as exc:
            self.warnings.append(f"bumpless start skipped: {exc}")
            return
        self.start_note = f"bumpless start at u0 = {u0:.6g}, y0 = {y:.6g}"

    def _prepare(self) -> None:
        # compiled kernels are compiled (or loaded from cache) at their first call: do
        # that now, not in the first paced sample
        self.controller.step(0.0, 0.0)
        self.controller.reset()
        sync_backend(self.backend)  # drop input that piled up before the run
        self.events_before = backend_events(self.backend)

    def loop(self, pacer: Pacer, paced: bool, base: Any, progress: Callable[[int], None] | None
             ) -> None:
        """The paced loop; returns at the end, on a signal or after going safe."""
        self._prepare()
        with collector_off(paced):
            self.t_start = self.clock() + (0.05 if base is not None else 0.0)
            if base is not None:
                base.start(self.t_start + 0.5 * self.config.ts)
            pacer.start(self.t_start)
            self.skipped, received = drive(pacer, paced, self.config.n_samples, self.clock,
                                           self.sample, progress, self._stop_requested)
        if received:
            self.stop_reason = received

    def _stop_requested(self) -> bool:
        """A safe stop asked for from another thread: written now, and the loop ends."""
        if self.stop_request is None:
            return False
        self._safe_stop(self.stop_request)
        return True

    def _read(self) -> tuple[float, str | None]:
        fault, self.write_fault = self.write_fault, None
        if fault is not None:
            return math.nan, fault
        try:
            y = float(self.backend.read(self.config.read_timeout))
        except ReadTimeout:
            return math.nan, "timeout"
        except BackendError:
            return math.nan, "disconnected"
        except (TypeError, ValueError):
            return math.nan, "nonfinite"
        return y, self.detector.check(y)

    def sample(self, k: int, deadline: float, wake: float) -> bool:
        """One sample: read, control (or hold/safe), write, log. ``False``: stop."""
        ts = self.config.ts
        y, fault = self._read()
        r = float(self.r_all[k])
        if fault is None:
            if not self.started:
                self._bumpless(y)
            u = self.rec.control(k, r, y)
            self.policy.valid(u)
            action = "control"
        else:
            u, action = self.policy.fault(k, k * ts, fault)
            self.rec.hold(k, y, u)
        try:
            self.backend.write(u, action == "safe")
            if action == "safe":
                self.safe_written = confirm_safe(self.backend)
                self.safe_tried = True
        except BackendError:
            self.write_fault = "disconnected"
        done = self.clock()
        y_, u_, dh, pred, ym = self.rec.row(k)
        row = (k * ts, r, y_, u_, dh, pred, ym, str(k), wake - self.t_start, wake - deadline,
               done - wake, fault or "", action)
        for c, v in zip(("t_wall", "lateness", "compute", "fault", "action"), row[8:],
                        strict=True):
            self.extra[c].append(v)
        if k == 0:
            self.first_sample_unix = time.time()
        if self.runlog is not None:
            try:
                self.runlog.append(row)
            except LogWriteError as exc:  # stop: run_realtime applies the safe command
                self.log_error = str(exc)
                self.stop_reason = f"log write failed: {exc}"
                action = "safe"
        self.ks.append(k)
        self.wakes.append(wake)
        self.dones.append(done)
        self.deadlines.append(deadline)
        held = action != "control"
        self.held_flags.append(held)
        self.live_held += held
        if done - deadline > ts:
            self.live_misses += 1
        self.latest = (k * ts, r, y_, u_, r - y_, self.live_misses, self.live_held)
        if action == "safe":
            if self.log_error is None:
                self.stop_reason = self.policy.stop_reason(fault or "")
            return False
        events = self.watch.update(k, r, y_, held) if self.watch is not None else ()
        for event in events:
            if self.on_watchdog is not None:
                self.on_watchdog(event)
        if events and self.config.on_loss == "safe":
            return self._watchdog_safe(events[0])
        return True

    def _watchdog_safe(self, event: WatchdogEvent) -> bool:
        """``on_loss="safe"``: write the safe command now and stop."""
        return self._safe_stop(f"watchdog: {event.message}")

    def _safe_stop(self, reason: str) -> bool:
        """Write the safe command now and stop (``False``), with ``reason``."""
        self.stop_reason = reason
        try:
            self.backend.write(self.config.safe_command, True)
            self.safe_written = confirm_safe(self.backend)
        except BackendError:
            self.safe_written = False
        self.safe_tried = True
        self.safe_reached.set()
        return False

    def report(self, paced: bool, base_stats: dict[str, Any] | None) -> dict[str, Any]:
        """The run report (see :class:`RunResult`)."""
        ts = self.config.ts
        timing = (timing_stats(self.deadlines, self.wakes, self.dones, ts, self.skipped)
                  if paced else None)
        rep: dict[str, Any] = {
            "stop_reason": self.stop_reason,
            "samples": len(self.deadlines),
            "duration_s": (self.ks[-1] + 1) * ts if self.ks else 0.0,
            "faults": dict(self.policy.counts),
            "fault_events": self.policy.events,
            "backend_events": dict(backend_events(self.backend, self.events_before)),
            "backend_events_before_run": dict(self.events_before),
            "timing": timing,
            "baseline": base_stats,
            "safe_command": self.config.safe_command,
            "safe_command_written": self.safe_written,
            "log_error": self.log_error,
            "first_sample_unix": self.first_sample_unix,
            "warnings": self.warnings,
        }
        run = self.rec.result(self.r_all, ts, index=self.ks, label="run")
        rep["verdict"] = verdict(run.t, run.r, run.y, self.held_flags, self.watch.events,
                                 grace=self.config.watchdog.grace,
                                 jump=self.config.watchdog.jump,
                                 stop_reason=self.stop_reason)
        rep["start"] = self.start_note
        if timing and base_stats:
            rep["added_misses"] = timing["deadline_misses"] - base_stats["deadline_misses"]
        if timing:
            _timing_warnings(timing, base_stats, ts, self.warnings)
        return rep

    def result(self, report: dict[str, Any] | None) -> RunResult:
        res = self.rec.result(self.r_all, self.config.ts, index=self.ks, label="run")
        extra: dict[str, np.ndarray] = {
            c: np.asarray(self.extra[c], dtype=float) for c in ("t_wall", "lateness", "compute")}
        extra["fault"] = np.asarray(self.extra["fault"], dtype=object)
        extra["action"] = np.asarray(self.extra["action"], dtype=object)
        return RunResult(result=res, report=report or {},
                         log_path=self.runlog.path if self.runlog is not None else None,
                         extra=extra)


class _StatusThread:
    """Calls ``status(*run.latest)`` every ``interval`` s from its own thread."""

    def __init__(self, status: Status, run: _Run, interval: float) -> None:
        if not (math.isfinite(interval) and interval > 0):
            raise ValueError(f"status_interval must be > 0 s, got {interval!r}")
        self.status, self.run, self.interval = status, run, interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="pfcdob-status", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        while not self._stop.wait(self.interval):
            latest = self.run.latest
            if latest is not None:
                try:
                    self.status(*latest)
                except Exception:  # a status display must never stop the loop
                    return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


def _start_baseline(config: RunConfig, warnings: list[str]) -> Any:
    base = empty_loop_baseline(config.ts, config.duration, config.spin)
    if not base.ready:
        warnings.append("empty-loop baseline process did not start; no comparison")
        base.kill()
        return None
    return base


def _baseline_result(base: Any, config: RunConfig, warnings: list[str], failed: bool
                     ) -> dict[str, Any] | None:
    if base is None:
        return None
    if failed:
        base.kill()
        return None
    stats = base.result(timeout=config.duration + 5.0)
    if stats is None:
        warnings.append("empty-loop baseline gave no result")
    return stats


def _timing_warnings(tm: dict[str, Any], bl: dict[str, Any] | None, ts: float,
                     warnings: list[str]) -> None:
    if tm["n"] == 0:
        return
    if tm["compute_p99"] > 0.5 * ts:
        warnings.append(f"compute p99 {tm['compute_p99'] * 1e3:.3f} ms is above half the "
                        f"period ({ts * 1e3:g} ms): this machine cannot keep up reliably")
    msg = miss_warning(tm)
    if msg is not None:
        if bl is not None:
            msg += (f"; the empty loop had {bl['deadline_misses']} over the same time "
                    f"(the difference is the controller's)")
        warnings.append(msg)


#: seconds to wait for the plant to acknowledge the safe command
SAFE_CONFIRM_TIMEOUT = 0.2


def confirm_safe(backend: Backend, timeout: float = SAFE_CONFIRM_TIMEOUT) -> bool:
    """Whether the plant acknowledged the safe command just written.

    A backend with a ``confirm_safe(timeout) -> bool`` method answers for itself
    (UDP: a measurement acknowledging the SAFE packet; serial: the board's echo
    of the S line; virtual: applied). For one without, the write returning
    without error is all there is to go on.

    Parameters
    ----------
    backend : Backend
        The backend the safe command was written to.
    timeout : float
        Longest wait for the acknowledgement, s.
    """
    confirm = getattr(backend, "confirm_safe", None)
    if confirm is None:
        return True
    try:
        return bool(confirm(timeout))
    except Exception:  # a dead link is an unconfirmed command, never a crash
        return False


def _final_safe(backend: Backend, safe: float, warnings: list[str]) -> bool:
    try:
        backend.write(safe, True)
    except Exception as exc:  # report, never mask the run's result
        warnings.append(f"the safe command could not be delivered: {exc}")
        return False
    if not confirm_safe(backend):
        warnings.append("the safe command was sent but the plant did not acknowledge it "
                        f"within {SAFE_CONFIRM_TIMEOUT:g} s")
        return False
    return True


def _finish(runlog: RunLog | None, backend: Backend, report: dict[str, Any] | None,
            warnings: list[str]) -> None:
    try:
        backend.close()
    except Exception as exc:
        warnings.append(f"backend close failed: {exc}")
    if runlog is not None:
        try:
            runlog.close(report)
        except LogWriteError:
            pass  # already reported as the run's log_error; the file ends at a whole line
