"""Multi-channel real-time runs: one paced loop for N channels (docs/hand.md).

:func:`run_bank_realtime` runs a :class:`pfcdob.ControllerBank` against a
multi-channel backend (``read(timeout)`` returns N measurements, ``write(u, safe)``
takes N commands; :class:`VirtualHandBackend` is the virtual hand) with the policy of
:func:`pfcdob.hw.runner.run_realtime`, channel by channel. Per sample k:

1. wait for the deadline ``t0 + k ts`` (:class:`pfcdob.hw.pacing.Pacer`);
2. read the N measurements and check each (its own
   :class:`~pfcdob.hw.faults.FaultDetector`); a read that times out, a device gone or
   a frame of the wrong length is a fault of every channel;
3. step the bank once for the channels whose sample is good
   (``ControllerBank.step(..., active=good)``); a faulty channel is not stepped and
   holds its last valid command for up to ``hold_samples`` faulty samples in a row
   (its own :class:`~pfcdob.hw.faults.HoldThenSafe`);
4. when any channel's fault persists, **every** channel gets the safe command and
   the run stops, saying which channel(s) and why;
5. write the N clipped commands and append one row to the log (columns
   :func:`bank_log_columns`: ``r0..``, ``y0..``, ``u0..``, ``d_hat0..`` per channel).

Each channel has its own :class:`~pfcdob.hw.watchdog.Watchdog` and its own end-of-run
verdict; the run is ok when every channel's is. The run always ends on the safe
command (the end, a persistent fault, a safe watchdog trip, Ctrl-C or SIGTERM, any
exception), and the log is finished in every case.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob.hw._watchbank import WatchdogBank
from pfcdob.hw.backends import (
    BackendError,
    ReadTimeout,
    VirtualBackend,
    backend_events,
    describe_backend,
    sync_backend,
)
from pfcdob.hw.faults import FaultDetector, HoldThenSafe
from pfcdob.hw.pacing import Pacer, timing_stats
from pfcdob.hw.runlog import LogWriteError, RunLog
from pfcdob.hw.runner import (
    RunConfig,
    _baseline_result,
    _finish,
    _Signals,
    _start_baseline,
    _StatusThread,
    _timing_warnings,
    _verdict_line,
    collector_off,
    confirm_safe,
    drive,
    format_report,
)
from pfcdob.hw.watchdog import WatchdogEvent, verdict
from pfcdob.loop import reference_signal

__all__ = ["BankRunResult", "VirtualHandBackend", "bank_log_columns", "format_bank_report",
           "run_bank_realtime", "virtual_hand"]

#: the per-channel signals of a multi-channel log, each as ``NAME0 .. NAME{N-1}``
CHANNEL_SIGNALS = ("r", "y", "u", "d_hat")
#: the columns after the per-channel ones (as in the one-channel log)
EXTRA_COLUMNS = ("k", "t_wall", "lateness", "compute", "fault", "action")


#: ``status(t, r, y, u, misses, held)``: a multi-channel run's live status (arrays of N)
BankStatus = Callable[[float, np.ndarray, np.ndarray, np.ndarray, int, int], None]


def bank_log_columns(n: int) -> tuple[str, ...]:
    """The columns of an N-channel run log.

    Parameters
    ----------
    n : int
        Number of channels.

    Returns
    -------
    tuple of str
        ``t``, then ``r0..r{n-1}``, ``y0..``, ``u0..``, ``d_hat0..``, then ``k``,
        ``t_wall``, ``lateness``, ``compute``, ``fault`` (``i:kind`` per faulty channel,
        ``;``-separated) and ``action`` (``control``, ``hold`` or ``safe``).

    Examples
    --------
    >>> bank_log_columns(2)[:5]
    ('t', 'r0', 'r1', 'y0', 'y1')
    """
    return ("t", *(f"{s}{i}" for s in CHANNEL_SIGNALS for i in range(n)), *EXTRA_COLUMNS)


# ---------------------------------------------------------------------------
# the virtual hand as a backend
# ---------------------------------------------------------------------------
def virtual_hand(n: int, ts: float = 0.002, seed: int = 0,
                 noise_std: float | None = None) -> Any:
    """The virtual hand of ``n`` fingers at sample time ``ts``: ``Hand(n, seed=seed)``'s
    fingers (drawn about the calibrated finger, spread 0.1), sampled at ``ts``.

    The hand ``virtual-hand:N``, ``serve-plant --channels N`` and ``identify --virtual
    --channels N`` draw for one seed (at the finger's ts, the same hand).

    Parameters
    ----------
    n : int
        Fingers.
    ts : float
        Sample time, s.
    seed : int
        The seed of the draw and of the noise.
    noise_std : float, optional
        Every finger's sensor noise std, N, in place of its drawn one (the rest of the
        draw is unchanged).
    """
    import dataclasses

    from pfcdob.finger import FingerParams
    from pfcdob.hand import Hand

    rng = np.random.default_rng(int(seed))
    base = FingerParams(ts=float(ts))
    params = [base.sample(rng, 0.1) for _ in range(int(n))]
    if noise_std is not None:
        params = [dataclasses.replace(p, noise_std=float(noise_std)) for p in params]
    return Hand(params=params, seed=int(seed))


class VirtualHandBackend(VirtualBackend):
    """The in-process virtual hand (:class:`pfcdob.Hand`) as a multi-channel backend.

    :class:`pfcdob.hw.backends.VirtualBackend` on arrays: ``write(u)`` applies the N
    commands for one sample time (steps the hand); ``read`` returns the N measurements.
    Paced by :func:`run_bank_realtime`, this is the virtual hand in real time.

    Parameters
    ----------
    hand : pfcdob.Hand, optional
        Default ``Hand(4, seed=0)``.
    """

    def __init__(self, hand: Any = None) -> None:
        if hand is None:
            from pfcdob.hand import Hand

            hand = Hand(4, seed=0)
        super().__init__(hand)

    @classmethod
    def from_url(cls, address: str = "", *, ts: float = 0.002, seed: int = 0,
                 channels: int | None = None) -> VirtualHandBackend:
        """``virtual-hand:N``: a fresh :class:`pfcdob.Hand` of N fingers (:func:`virtual_hand`).

        Parameters
        ----------
        address : str
            The number of fingers (empty: ``channels``, else 4).
        ts : float
            The hand's sample time, s.
        seed : int
            Its seed (finger i draws its noise from ``seed + i``).
        channels : int, optional
            ``--channels``: the number of fingers, which the address must agree with.
        """
        from pfcdob.hand import MAX_CHANNELS

        text = address.strip() or str(4 if channels is None else channels)
        if not text.isdigit() or not 1 <= int(text) <= MAX_CHANNELS:
            raise ValueError(f"virtual-hand:N takes a number of fingers from 1 to "
                             f"{MAX_CHANNELS}, got {address!r}")
        if channels is not None and int(text) != channels:
            raise ValueError(f"virtual-hand:{text} has {text} channel(s), not {channels}")
        return cls(virtual_hand(int(text), ts, seed))

    @property
    def channels(self) -> int:
        """Number of channels (fingers)."""
        return int(self.plant.n)

    @property
    def u_min(self) -> float:
        """The input range every finger takes: the highest of their low ends (MPa)."""
        return float(np.max(self.plant.u_min))

    @property
    def u_max(self) -> float:
        """The input range every finger takes: the lowest of their high ends (MPa)."""
        return float(np.min(self.plant.u_max))

    def read(self, timeout: float = 0.0) -> np.ndarray:  # type: ignore[override]
        """The N latest measurements (N); never waits (``timeout`` is ignored).

        Parameters
        ----------
        timeout : float
            Ignored (as :meth:`VirtualBackend.read`).
        """
        if self._closed:
            raise BackendError("virtual hand is closed")
        return self.plant.output

    def write(self, u: Any, safe: bool = False) -> None:
        """Apply the N commands for one sample time (:meth:`VirtualBackend.write`).

        Parameters
        ----------
        u : float or array_like
            The N commands in MPa (a scalar: the same for all); a copy is kept in
            ``last_command``.
        safe : bool
            Marks the safe command.
        """
        u = np.array(np.broadcast_to(np.asarray(u, dtype=float), (self.channels,)))
        super().write(u, safe)  # type: ignore[arg-type]

    def describe(self) -> dict[str, Any]:
        """``{"type": "virtual-hand", "channels": N, "plant": repr(hand)}``."""
        return {"type": "virtual-hand", "channels": self.channels, "plant": repr(self.plant)}


# ---------------------------------------------------------------------------
# the runner
# ---------------------------------------------------------------------------
@dataclass
class BankRunResult:
    """A multi-channel real-time run: the signals per channel and the report.

    Attributes
    ----------
    t : numpy.ndarray
        Time of each sample run (s), length n.
    r, y, u, d_hat : numpy.ndarray
        (n, N): setpoint, measurement (NaN where the read failed), command written
        and disturbance estimate of every sample and channel.
    held : numpy.ndarray
        (n, N) bool: the channel's command was held or safe, not controlled.
    report : dict
        ``channels``, ``stop_reason``, ``stopped_by`` (the channels whose fault or
        watchdog stopped the run, else []), ``samples``, ``duration_s``, ``faults``
        (per channel: counts by kind), ``fault_events`` (each with its ``channel``),
        ``backend_events``, ``timing``, ``safe_command``, ``safe_command_written``,
        ``log_error``, ``first_sample_unix``, ``warnings``, ``start`` and ``verdict``
        (``ok``: every channel's; ``channels``: one
        :func:`pfcdob.hw.watchdog.verdict` per channel).
    log_path : pathlib.Path, optional
    """

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d_hat: np.ndarray
    held: np.ndarray
    report: dict[str, Any]
    log_path: Path | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> str:
        """The report's lines (:func:`format_bank_report`)."""
        return format_bank_report(self.report)


def _references(references: Any, n_ch: int, n: int, ts: float) -> np.ndarray:
    """(N, n) setpoints: one reference for every channel, or one per channel."""
    if isinstance(references, list | tuple):
        if len(references) == 1:
            references = list(references) * n_ch
        if len(references) != n_ch:
            raise ValueError(f"give one reference or {n_ch} (one per channel), got "
                             f"{len(references)}")
        return np.stack([reference_signal(ref, n, ts) for ref in references])
    return np.tile(reference_signal(references, n, ts), (n_ch, 1))


def run_bank_realtime(
    bank: Any,
    backend: Any,
    references: Any,
    config: RunConfig,
    *,
    log: str | Path | None = None,
    model: dict[str, Any] | None = None,
    extra_config: dict[str, Any] | None = None,
    paced: bool = True,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
    on_watchdog: Callable[[int, WatchdogEvent], None] | None = None,
    control: Any = None,
    baseline: bool = False,
    status: BankStatus | None = None,
    status_interval: float = 0.25,
) -> BankRunResult:
    """Run ``bank`` against an N-channel ``backend`` in real time (module docstring).

    Parameters
    ----------
    bank : pfcdob.ControllerBank
        N channels; its ``ts`` must equal ``config.ts``.
    backend : object
        ``read(timeout) -> N values``, ``write(u, safe)``, ``close()``, ``channels``;
        optionally ``confirm_safe``, ``sync``, ``describe`` (as one channel's backend).
    references : reference or sequence of N references
        Each as :func:`pfcdob.hw.runner.run_realtime` takes (a number, ``Step``,
        ``Sinusoid``, samples, a function of t); one for all channels or one per channel.
    config : RunConfig
        Timing, limits (the same for every channel) and the fault policy.
    log : path, optional
        The append-only CSV log (:func:`bank_log_columns`).
    model, extra_config : dict, optional
        The models the bank was designed from, and more settings (the log header).
    paced, clock, sleep, overwrite, progress
        As :func:`pfcdob.hw.runner.run_realtime` (``paced=False``: as fast as possible).
    on_watchdog : callable, optional
        ``on_watchdog(channel, event)`` when a channel's watchdog trips.
    control : pfcdob.hw.control.ControlChannel, optional
        Publishes the samples (each signal a list per channel) and takes a safe stop,
        as for one channel (:mod:`pfcdob.hw.control`).
    baseline : bool
        Run the empty paced loop alongside in a second process
        (:func:`pfcdob.hw.runner.empty_loop_baseline`; paced runs only): the report's
        ``baseline`` and ``added_misses``, as for one channel.
    status, status_interval
        ``status(t, r, y, u, misses, held)`` every ``status_interval`` s (> 0) from its
        own thread: the last sample's setpoints, measurements and commands (arrays of
        N), the misses so far and the samples with a channel held.

    Returns
    -------
    BankRunResult
        The backend is closed and the log finished in every case.

    Raises
    ------
    ValueError
        If the bank's ``ts`` differs from ``config.ts``, or the backend's channels from
        the bank's, or the references do not match the channels.
    """
    ts, n_ch = config.ts, int(bank.n)
    _check_channels(bank, backend, ts)
    r_all = _references(references, n_ch, config.n_samples, ts)
    runlog = None if log is None else _open_log(log, bank, backend, config, model,
                                                 extra_config, clock, overwrite)
    run = _BankRun(bank, backend, config, r_all, runlog, clock)
    run.on_watchdog = on_watchdog
    pacer = Pacer(ts, config.spin, clock=clock, sleep=sleep)
    with _Signals():
        report, error = _guarded(run, pacer, paced, progress, control, baseline,
                                 (status, status_interval))
    if error is not None:
        raise error
    return run.result(report)


def _guarded(run: _BankRun, pacer: Pacer, paced: bool,
             progress: Callable[[int], None] | None, control: Any, baseline: bool = False,
             status: tuple[BankStatus | None, float] = (None, 0.25)
             ) -> tuple[dict[str, Any] | None, BaseException | None]:
    """The loop (beside its empty-loop baseline and its status thread), the safe command
    whatever happened, the report and the log's end; the control channel served
    throughout and closed last."""
    error: BaseException | None = None
    printer, base = None, None
    try:
        try:
            base = _start_baseline(run.config, run.warnings) if (paced and baseline) else None
            if control is not None:
                control.start(run)
            if status[0] is not None:
                printer = _StatusThread(status[0], run, status[1])
            run.loop(pacer, paced, progress, base)
        except BaseException as exc:  # the actuators go safe whatever happened
            run.stop_reason, error = f"error: {type(exc).__name__}: {exc}", exc
        finally:
            if printer is not None:
                printer.stop()
        if not run.safe_written:
            run.safe_written = run.final_safe()
        run.safe_reached.set()  # a safe stop asked for as the loop ended: answered
        early = error is None and run.stop_reason != "completed"
        if early and base is not None:  # its comparison is of the whole duration
            run.warnings.append("the empty-loop baseline was stopped with the run (it "
                                "stopped early)")
        base_stats = _baseline_result(base, run.config, run.warnings,
                                      error is not None or early)
        report = None if error is not None else run.report(paced, base_stats)
        _finish(run.runlog, run.backend, report, run.warnings)
    finally:
        run.stopped.set()
        if control is not None:
            control.close(run.stop_reason)
    return report, error


def _check_channels(bank: Any, backend: Any, ts: float) -> None:
    if abs(float(bank.ts) - ts) > 1e-12:
        raise ValueError(f"the bank's ts ({bank.ts!r}) differs from config.ts ({ts!r})")
    channels = getattr(backend, "channels", None)
    if channels != bank.n:
        raise ValueError(f"the backend has {channels} channel(s), the bank {bank.n}")


def _open_log(log: str | Path, bank: Any, backend: Any, config: RunConfig,
              model: dict[str, Any] | None, extra_config: dict[str, Any] | None,
              clock: Callable[[], float], overwrite: bool) -> RunLog:
    full = {"run": config.to_dict(), "channels": int(bank.n), "controller": repr(bank),
            "backend": describe_backend(backend), **(extra_config or {})}
    return RunLog(log, full, model, flush_interval=config.flush_interval, clock=clock,
                  overwrite=overwrite, columns=bank_log_columns(int(bank.n)))


class _BankRun:
    """The state of one multi-channel run."""

    def __init__(self, bank: Any, backend: Any, config: RunConfig, r_all: np.ndarray,
                 runlog: RunLog | None, clock: Callable[[], float]) -> None:
        self.bank, self.backend, self.config = bank, backend, config
        self.r_all, self.runlog, self.clock = r_all, runlog, clock
        n_ch, n = r_all.shape
        self.n_ch = n_ch
        self.detectors = [FaultDetector(config.y_min, config.y_max, int(config.stuck_samples))
                          for _ in range(n_ch)]
        self.policies = [HoldThenSafe(config.hold_samples, config.safe_command)
                         for _ in range(n_ch)]
        self.watch = WatchdogBank(config.ts, n_ch, config.watchdog)
        self.on_watchdog: Callable[[int, WatchdogEvent], None] | None = None
        self.r_rows = np.ascontiguousarray(r_all.T)  # one sample's setpoints: a row
        self.Y = np.full((n, n_ch), math.nan)
        self.U = np.full((n, n_ch), math.nan)
        self.D = np.full((n, n_ch), math.nan)
        self.H = np.zeros((n, n_ch), dtype=bool)
        self.ks: list[int] = []
        self.deadlines: list[float] = []
        self.wakes: list[float] = []
        self.dones: list[float] = []
        self.warnings: list[str] = []
        self.stop_reason = "completed"
        self.stopped_by: list[int] = []
        self.safe_written = False
        self.log_error: str | None = None
        self.first_sample_unix: float | None = None
        self.write_fault: str | None = None
        self.started = False
        self.start_note: str | None = None
        self.skipped = 0
        self.t_start = 0.0
        self.events_before: Counter = Counter()
        self.u_last = np.full(n_ch, config.safe_command)
        self.safe_vec = np.full(n_ch, config.safe_command)
        self.no_hold = np.zeros(n_ch, dtype=bool)
        self.all_held = np.ones(n_ch, dtype=bool)
        #: set from another thread (the control channel) to stop on the safe command
        self.stop_request: str | None = None
        self.safe_tried = False
        #: set once the loop has ended and the safe command is written
        self.stopped = threading.Event()
        #: set when a requested stop has written the safe command (before the report)
        self.safe_reached = threading.Event()
        #: (t, r, y, u, misses, held) of the last sample, for the status thread
        self.latest: tuple[float, np.ndarray, np.ndarray, np.ndarray, int, int] | None = None
        self.live_misses = 0
        self.live_held = 0

    def request_stop(self, reason: str) -> None:
        """Ask the loop, from any thread, to write the safe command on every channel and
        stop (as :meth:`pfcdob.hw.runner._Run.request_stop`)."""
        self.stop_request = reason

    def _stop_requested(self) -> bool:
        if self.stop_request is None:
            return False
        self._safe_stop(self.stop_request, [])
        return True

    # -- the loop --------------------------------------------------------------
    def _prepare(self) -> None:
        zeros = np.zeros(self.n_ch)
        self.bank.step(zeros, zeros)  # compiled (or loaded) now, not in the first paced sample
        self.bank.reset()
        WatchdogBank(self.config.ts, self.n_ch, self.config.watchdog).update(
            0, zeros, zeros, self.no_hold)
        sync_backend(self.backend)
        self.events_before = backend_events(self.backend)

    def loop(self, pacer: Pacer, paced: bool, progress: Callable[[int], None] | None,
             base: Any = None) -> None:
        self._prepare()
        with collector_off(paced):  # as run_realtime: no collector pauses while paced
            self.t_start = self.clock() + (0.05 if base is not None else 0.0)
            if base is not None:  # the empty loop on the same deadlines, half a period off
                base.start(self.t_start + 0.5 * self.config.ts)
            pacer.start(self.t_start)
            self.skipped, received = drive(pacer, paced, self.config.n_samples, self.clock,
                                           self.sample, progress, self._stop_requested)
        if received:
            self.stop_reason = received

    def _read(self) -> tuple[np.ndarray, list[str | None] | None]:
        """The N readings and each one's fault (None: every channel good)."""
        n_ch = self.n_ch
        fault, self.write_fault = self.write_fault, None
        if fault is None:
            try:
                y = np.asarray(self.backend.read(self.config.read_timeout), dtype=float)
            except ReadTimeout:
                fault = "timeout"
            except BackendError:
                fault = "disconnected"
            except (TypeError, ValueError):
                fault = "malformed"
            else:
                if y.shape != (n_ch,):
                    fault = "malformed"
        if fault is not None:
            return np.full(n_ch, math.nan), [fault] * n_ch
        faults = [d.check(v) for d, v in zip(self.detectors, y.tolist(), strict=True)]
        return y, (None if faults.count(None) == n_ch else faults)

    def _bumpless(self, y: np.ndarray) -> None:
        self.started = True
        cfg = self.config
        if not cfg.bumpless:
            return
        u0 = cfg.safe_command if cfg.start_input is None else cfg.start_input
        try:
            self.bank.reset(u0=u0, y0=y)
        except ValueError as exc:
            self.warnings.append(f"bumpless start skipped: {exc}")
            return
        self.start_note = f"bumpless start at u0 = {u0:.6g} on every channel"

    def _control(self, k: int, r: np.ndarray, y: np.ndarray, faults: list[str | None] | None
                 ) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """The commands, which channels are held, and those that go safe now."""
        cfg = self.config
        if faults is None:  # every channel good: one step of the bank
            if not self.started:
                self._bumpless(y)
            u = self.bank.step(r, y)
            np.clip(u, cfg.u_min, cfg.u_max, out=u)
            for p, v in zip(self.policies, u.tolist(), strict=True):
                p.valid(v)
            return u, self.no_hold, []
        good = np.array([f is None for f in faults])
        u = self.u_last.copy()
        if good.any():
            u_c = self.bank.step(r, np.where(good, y, 0.0), good)
            u[good] = np.clip(u_c[good], cfg.u_min, cfg.u_max)
        safe = []
        for i, f in enumerate(faults):
            if f is None:
                self.policies[i].valid(float(u[i]))
            else:
                u[i], action = self.policies[i].fault(k, k * cfg.ts, f)
                if action == "safe":
                    safe.append(i)
        return u, ~good, safe

    def sample(self, k: int, deadline: float, wake: float) -> bool:
        """One sample of every channel: read, control (or hold/safe), write, log."""
        ts = self.config.ts
        y, faults = self._read()
        r = self.r_rows[k]
        u, held, safe_now = self._control(k, r, y, faults)
        if safe_now:
            u, held, action = self.safe_vec.copy(), self.all_held, "safe"
            self.safe_tried = True
        else:
            action = "control" if faults is None else "hold"
        try:
            self.backend.write(u, action == "safe")
            if action == "safe":
                self.safe_written = confirm_safe(self.backend)
        except BackendError:
            self.write_fault = "disconnected"
        done = self.clock()
        self.u_last = u
        d_hat = self.bank.d_hat
        self.Y[k], self.U[k], self.D[k], self.H[k] = y, u, d_hat, held
        self.live_held += bool(held.any())
        self.live_misses += done - deadline > ts
        self.latest = (k * ts, r, self.Y[k], self.U[k], self.live_misses, self.live_held)
        if k == 0:
            self.first_sample_unix = time.time()
        if self.runlog is not None:
            fault_text = "" if faults is None else ";".join(
                f"{i}:{f}" for i, f in enumerate(faults) if f is not None)
            row = (k * ts, *r.tolist(), *y.tolist(), *u.tolist(), *d_hat.tolist(), str(k),
                   wake - self.t_start, wake - deadline, done - wake, fault_text, action)
            try:
                self.runlog.append(row)
            except LogWriteError as exc:
                self.log_error = str(exc)
                return self._safe_stop(f"log write failed: {exc}", [])
        self.ks.append(k)
        self.deadlines.append(deadline)
        self.wakes.append(wake)
        self.dones.append(done)
        if safe_now:
            first = self.policies[safe_now[0]].stop_reason(faults[safe_now[0]] or "")
            self.stopped_by = safe_now
            self.stop_reason = f"{_channels(safe_now, self.n_ch)}: {first} to every channel"
            return False
        trips = self.watch.update(k, r, y, held)
        if trips:
            if self.on_watchdog is not None:
                for ch, event in trips:
                    self.on_watchdog(ch, event)
            if self.config.on_loss == "safe":
                ch, event = trips[0]
                return self._safe_stop(f"channel {ch}: watchdog: {event.message}", [ch])
        return True

    def _safe_stop(self, reason: str, channels: list[int]) -> bool:
        self.stop_reason = reason
        self.stopped_by = channels
        try:
            self.backend.write(self.safe_vec, True)
            self.safe_written = confirm_safe(self.backend)
        except BackendError:
            self.safe_written = False
        self.safe_tried = True
        self.safe_reached.set()
        return False

    # -- the control channel's view (pfcdob.hw.control) -----------------------------
    def samples_message(self, grid: list[int]) -> dict[str, Any]:
        """The samples at grid indices ``grid``: ``t``, and ``r``, ``y``, ``u``, ``d_hat``
        each a list per channel (non-finite values as None)."""
        ts = self.config.ts
        ks = np.asarray(grid, dtype=int)

        def per_channel(a: np.ndarray) -> list[list[float | None]]:
            return [[x if math.isfinite(x) else None for x in row]
                    for row in np.round(a, 6).tolist()]

        return {"t": [round(k * ts, 6) for k in grid],
                "r": per_channel(self.r_all[:, ks]), "y": per_channel(self.Y[ks].T),
                "u": per_channel(self.U[ks].T), "d_hat": per_channel(self.D[ks].T)}

    def end_message(self) -> dict[str, Any]:
        """The ``end`` message's counts: the samples in which a channel was held, and the
        faults in all; each channel's held samples and faults; the channels that stopped
        the run."""
        held = [int(h) for h in self.H[self._rows()].sum(axis=0).tolist()]
        per = [dict(p.counts) for p in self.policies]
        total: Counter = Counter()
        for c in per:
            total.update(c)
        rows = int(self.H[self._rows()].any(axis=1).sum())  # samples with a channel held
        return {"held": rows, "faults": dict(total), "channels": self.n_ch,
                "held_per_channel": held, "faults_per_channel": per,
                "stopped_by": list(self.stopped_by)}

    def final_safe(self) -> bool:
        """The safe command on every channel at the end (its acknowledgement)."""
        try:
            self.backend.write(self.safe_vec, True)
        except Exception as exc:  # report, never mask the run's result
            self.warnings.append(f"the safe command could not be delivered: {exc}")
            return False
        if not confirm_safe(self.backend):
            self.warnings.append("the safe command was sent but the plant did not "
                                 "acknowledge it")
            return False
        return True

    # -- the results -------------------------------------------------------------
    def _rows(self) -> np.ndarray:
        return np.asarray(self.ks, dtype=int)

    def report(self, paced: bool, base_stats: dict[str, Any] | None = None) -> dict[str, Any]:
        cfg, ts = self.config, self.config.ts
        timing = (timing_stats(self.deadlines, self.wakes, self.dones, ts, self.skipped)
                  if paced else None)
        ks = self._rows()
        t = ks * ts
        jumps = np.abs(np.diff(self.r_all[:, ks], axis=1)) > cfg.watchdog.jump  # (N, n-1)
        verdicts = [self._verdict(i, ks, t, jumps) for i in range(self.n_ch)]
        fault_events = [{"channel": i, **ev} for i, p in enumerate(self.policies)
                        for ev in p.events]
        fault_events.sort(key=lambda ev: (ev["k"], ev["channel"]))
        rep: dict[str, Any] = {
            "channels": self.n_ch,
            "stop_reason": self.stop_reason,
            "stopped_by": self.stopped_by,
            "samples": len(self.ks),
            "duration_s": (self.ks[-1] + 1) * ts if self.ks else 0.0,
            "faults": [dict(p.counts) for p in self.policies],
            "fault_events": fault_events,
            "backend_events": dict(backend_events(self.backend, self.events_before)),
            "timing": timing,
            "baseline": base_stats,
            "safe_command": cfg.safe_command,
            "safe_command_written": self.safe_written,
            "log_error": self.log_error,
            "first_sample_unix": self.first_sample_unix,
            "warnings": self.warnings,
            "start": self.start_note,
            "verdict": {"ok": all(v["ok"] for v in verdicts), "channels": verdicts},
        }
        if timing and base_stats:
            rep["added_misses"] = timing["deadline_misses"] - base_stats["deadline_misses"]
        if timing:
            _timing_warnings(timing, base_stats, ts, self.warnings)
        return rep

    def _verdict(self, i: int, ks: np.ndarray, t: np.ndarray, jumps: np.ndarray
                 ) -> dict[str, Any]:
        """Channel i's verdict: its last step judged up to the first setpoint jump of
        another channel after it (what follows is the coupling, not this channel's step
        response: ``coupling_deviation``, the largest |r - y| there, N)."""
        cfg = self.config
        stop = self.stop_reason if (not self.stopped_by or i in self.stopped_by) \
            else f"stopped with channel(s) {', '.join(map(str, self.stopped_by))}"
        if self.stop_reason == "completed":
            stop = "completed"
        r, y, held = self.r_all[i, ks], self.Y[ks, i], self.H[ks, i]
        own = np.flatnonzero(jumps[i])
        k0 = int(own[-1]) + 1 if len(own) else 0
        others = np.flatnonzero((jumps.sum(axis=0) > jumps[i])[k0:]) + k0 + 1
        end = int(others[0]) if len(others) else len(ks)
        out = verdict(t[:end], r[:end], y[:end], held[:end], self.watch.events[i],
                      grace=cfg.watchdog.grace, jump=cfg.watchdog.jump, stop_reason=stop)
        rest = np.isfinite(y[end:]) & ~held[end:]
        out["judged_until"] = float(t[end - 1]) if end else None
        out["coupling_deviation"] = float(np.max(np.abs(r[end:] - y[end:])[rest])) \
            if rest.any() else None
        return out

    def result(self, report: dict[str, Any] | None) -> BankRunResult:
        ks = self._rows()
        extra = {"t_wall": np.asarray(self.wakes) - self.t_start,
                 "lateness": np.asarray(self.wakes) - np.asarray(self.deadlines),
                 "compute": np.asarray(self.dones) - np.asarray(self.wakes)}
        return BankRunResult(
            t=ks * self.config.ts, r=self.r_all[:, ks].T.copy(), y=self.Y[ks], u=self.U[ks],
            d_hat=self.D[ks], held=self.H[ks], report=report or {},
            log_path=self.runlog.path if self.runlog is not None else None, extra=extra)


def _channels(chs: Sequence[int], n_ch: int) -> str:
    if len(chs) == n_ch and n_ch > 1:
        return "every channel"
    return ("channel " if len(chs) == 1 else "channels ") + ", ".join(map(str, chs))


def format_bank_report(rep: dict[str, Any]) -> str:
    """Human-readable lines of a multi-channel run report (:class:`BankRunResult`).

    Parameters
    ----------
    rep : dict
        :attr:`BankRunResult.report`.
    """
    total: Counter = Counter()
    for c in rep.get("faults", []):
        total.update(c)
    n_ch = int(rep.get("channels", 0))
    groups: dict[tuple[int, str, str], list[dict[str, Any]]] = {}
    for ev in rep.get("fault_events", []):  # one line for a fault of the whole frame
        groups.setdefault((ev["k"], ev["fault"], ev["action"]), []).append(ev)
    events = [{**evs[0], "fault": f"{_channels([e['channel'] for e in evs], n_ch)}: "
               f"{evs[0]['fault']}"} for evs in groups.values()]
    head = format_report({**rep, "faults": dict(total), "fault_events": events,
                          "verdict": None})
    lines = [head]
    v = rep.get("verdict") or {}
    for i, cv in enumerate(v.get("channels", [])):
        lines.append(f"channel {i}: {_verdict_line(cv)}")
    if v:
        n_bad = sum(not cv["ok"] for cv in v.get("channels", []))
        lines.append("verdict: ok (every channel)" if v.get("ok") else
                     f"verdict: failed ({n_bad} of {len(v.get('channels', []))} channels)")
    return "\n".join(lines)
