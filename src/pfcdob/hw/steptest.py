"""The identification step test through a backend, paced in real time.

A remote plant is not a Python object that steps when asked: it runs on in
real time. :class:`PacedPlant` makes a backend look like a plant (``ts``,
``output``, ``step(u)``, ``reset()``) by writing the command and waiting for
the next period before reading, so that the one step test,
:func:`pfcdob.identify.step_test`, runs unchanged on hardware.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from pfcdob.hw.backends import Backend, BackendError, read_answer
from pfcdob.hw.runner import Pacer
from pfcdob.identify import (  # the pause's rule and warning are the core's
    RESUME_AFTER,
    StepTestData,
    _samples_read,
    _say_resumed,
    step_test,
)
from pfcdob.rest import (  # the rest judgement is the core's (tune uses it too)
    REST_FLOOR,
    REST_SIGMAS,
    Rest,
    judge_rest,
    not_at_rest,
    wait_for_rest,
)

__all__ = ["REST_FLOOR", "REST_SIGMAS", "PacedHand", "PacedPlant", "Rest", "judge_rest",
           "not_at_rest", "step_test_realtime", "wait_for_rest"]


class _OnGrid:
    """The deadline grid of a paced plant: each ``step`` is one deadline, also when a late
    wait skipped some (:class:`pfcdob.hw.pacing.Pacer`).

    A wait that wakes ``s`` periods late (late before it sleeps, or from a sleep that
    overslept: :meth:`pfcdob.hw.pacing.Pacer.catch_up`) owes ``s`` samples: that step and
    the next ``s - 1`` return NaN at once (never read: their deadlines have passed), the
    ``s``-th reads without waiting (its deadline is now). So the record stays ``ts`` apart with
    the missed samples NaN, never stretched; the commands of those steps are still
    written, one after another, so a lock-step plant (which steps once a command) takes
    all its steps and a free-running one holds the newest.

    A caller that paused between two steps for more than :data:`RESUME_AFTER` s and a
    period (it computed between two experiments) is not late: the deadlines resume from
    its next step (:meth:`pfcdob.hw.pacing.Pacer.resume`, counted in ``resumed``), and
    what a late wake still owed is dropped (those deadlines lie behind the pause). Only
    the caller's own time between two steps counts: a wake that is late, however late,
    is lateness.
    """

    _pacer: Pacer
    _owed = 0
    _returned: float | None = None
    #: the caller's pauses between steps that resumed the deadlines
    resumed = 0
    #: steps the plant took on its own (a free run) that a late wake's commands then
    #: stepped again: a plant that otherwise steps once a command is that far ahead
    ahead = 0
    _late = False  # a late wake since the last read
    _free_seen: int | None = None  # the backend's ``free_run`` count at the last read
    _free_prior = 0  # free runs seen by the last read, before a late wake the next finds
    _stalls = 0  # late wakes that free runs preceded
    _said_ahead = 0  # ``ahead`` when last said

    def _due(self) -> bool:
        """Wait for the next deadline; whether its sample is to be read now."""
        pacer = self._pacer
        if self._returned is not None and \
                pacer.clock() - self._returned > max(RESUME_AFTER, pacer.period):
            self._owed = 0
            # the free runs the next read finds are the pause's time (the backend counts
            # them as it reads them): not a late wake's
            self._late, self._free_prior, self._free_seen = False, 0, None
            pacer.resume()
            self.resumed += 1
        if self._owed:
            self._owed -= 1
            return self._owed == 0
        _, _, wake = pacer.wait()
        pacer.catch_up(wake)  # a sleep that overslept: its wake's sample is a later one
        self._owed = pacer.last_skip
        self._late = self._late or self._owed > 0
        return self._owed == 0

    def _free_runs(self, t: float) -> None:
        """After a read (at record time ``t``, s): the plant's own steps since the last
        read (the backend's ``free_run`` count: UDP's FREE_RUN measurements). After a late
        wake they were followed by the owed commands, each a step too; a plant that
        steps once a command otherwise (``pfcdob serve-plant``, which free-runs when
        commands stop) is then ahead of the record: counted in :attr:`ahead`, said at the
        first such stall and again each time the whole lead has doubled since (on a busy
        machine there can be hundreds: a line each would bury the rest). The free runs a
        read sees before the late wake is found (a stall between the write and the read)
        count with it; those of a pause (a resume) do not. A plant on its own clock
        (free-running) is not ahead, and the warning says so."""
        events = getattr(self.backend, "events", None)
        n = int(events.get("free_run", 0)) if events is not None else 0
        new = 0 if self._free_seen is None else n - self._free_seen
        self._free_seen, late, self._late = n, self._late, False
        if not late:  # a stall after the write: the late wake is the next wait's
            self._free_prior = new
            return
        new, self._free_prior = new + self._free_prior, 0
        if new > 0:
            self.ahead += new
            self._stalls += 1
            if self.ahead < 2 * self._said_ahead:
                return
            self._said_ahead = self.ahead
            import warnings

            warnings.warn(
                f"the plant stepped {new} time(s) on its own (a free run) while this process "
                f"was late, before the late samples' commands: if it otherwise steps once a "
                f"command (pfcdob serve-plant), from t = {t:.3f} s on it is {self.ahead} "
                f"sample(s) ahead of the record, after {self._stalls} such stall(s) (said "
                "again when that lead doubles; a response looks early by the lead gained "
                "since its step); repeat the test, or serve the plant with a longer "
                "--free-run-after (a plant on its own clock is not affected)",
                UserWarning, stacklevel=4)

    def _stepped(self) -> None:
        """The step returns now (the start of the caller's time before the next)."""
        self._returned = self._pacer.clock()


class PacedPlant(_OnGrid):
    """A backend seen as a plant: ``step(u)`` writes ``u`` and returns the next sample.

    Parameters
    ----------
    backend : Backend
        The connection to the plant.
    ts : float
        Sample time in s.
    spin : float
        Busy-wait before each deadline in s.
    tick : callable, optional
        ``tick(seconds)`` after every 25th sample (progress).
    clock, sleep : callable
        The pacing clock and sleep (:class:`pfcdob.hw.pacing.Pacer`; injected by tests).

    Notes
    -----
    A sample that cannot be read (timeout, bad packet, disconnection, a measurement that
    does not answer the command written: :func:`pfcdob.hw.backends.read_answer`), or
    whose deadline a late wait skipped (:class:`_OnGrid`), is ``nan``;
    :func:`step_test_realtime` drops those samples and keeps the others' times.
    """

    def __init__(self, backend: Backend, ts: float, spin: float = 0.0003,
                 tick: Callable[[float], None] | None = None, *,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.backend = backend
        self.ts = float(ts)
        self._pacer = Pacer(self.ts, spin, clock=clock, sleep=sleep)
        self.output = math.nan
        #: ``tick(seconds)`` after every 25th sample: the plant time elapsed (progress)
        self.tick = tick
        self.samples = 0

    def _read(self) -> float:
        try:
            y = float(read_answer(self.backend, 0.3 * self.ts))
        except (BackendError, TypeError, ValueError):
            y = math.nan
        self._free_runs(self.samples * self.ts)
        return y

    def reset(self) -> None:
        """Start the pacing clock and take the first sample (the plant itself is not reset)."""
        self._pacer.start()
        self._pacer.wait()
        self._owed = 0
        self.output = self._read()
        self._stepped()

    def step(self, u: float) -> float:
        """Write ``u`` now, wait for the next period, return the sample read then.

        Parameters
        ----------
        u : float
            Plant input in MPa.

        Returns
        -------
        float
            The measurement in N read at the next deadline (waiting at most
            ``0.3 ts``), or NaN if it could not be read or a late wake skipped its
            deadline (then at once, without waiting: :class:`_OnGrid`).

        Raises
        ------
        BackendError
            If the command cannot be written.
        """
        self.backend.write(float(u))
        self.output = self._read() if self._due() else math.nan
        self._stepped()
        self.samples += 1
        if self.tick is not None and self.samples % 25 == 0:
            self.tick(self.samples * self.ts)
        return self.output


def step_test_realtime(backend: Backend, ts: float, amplitude: float, duration: float = 3.0,
                       t_step: float = 0.5, spin: float = 0.0003, *, u0: float = 0.0,
                       rest_timeout: float | None = None,
                       tick: Callable[[float, str], None] | None = None) -> StepTestData:
    """:func:`pfcdob.identify.step_test` through ``backend``, paced at ``ts``.

    With ``rest_timeout``, the input is first held at ``u0`` until the force is
    at rest (:func:`wait_for_rest`; a ValueError naming the drift when it is not
    within ``rest_timeout`` s). Samples that could not be read, or whose deadline a
    late wake skipped, are dropped; the others keep their times.

    Parameters
    ----------
    backend : Backend
        The connection to the plant (not reset: the test starts from its
        current state).
    ts : float
        Sample time in s.
    amplitude : float
        Step size in MPa (from 0 to ``amplitude``).
    duration : float
        Recorded length in s.
    t_step : float
        Time of the step in s, in ``[0, duration)``.
    spin : float
        Busy-wait before each deadline in s (see :class:`~pfcdob.hw.pacing.Pacer`).
    u0 : float
        The input before the step (MPa).
    rest_timeout : float, optional
        Wait for rest at ``u0`` first, at most this long (s).
    tick : callable, optional
        ``tick(seconds, phase)``: the plant time so far, every 25 samples, and the
        phase, ``"rest"`` (waiting for rest) or ``"step"`` (progress).

    Returns
    -------
    StepTestData
        The samples read (``t`` keeps their times, so may have gaps).

    Raises
    ------
    ValueError
        If the plant is not at rest within ``rest_timeout``, if fewer than 90 %
        of the samples could be read, or for arguments
        :func:`pfcdob.identify.step_test` rejects.
    BackendError
        If a command cannot be written.
    """
    plant = PacedPlant(backend, ts, spin)
    if tick is not None:
        plant.tick = lambda seconds: tick(seconds, "step")
    if rest_timeout is None:
        data = step_test(plant, amplitude, duration=duration, t_step=t_step, u0=u0)
        _say_resumed(plant, 0)
    else:
        step_test(_Nothing(ts), amplitude, duration=duration, t_step=t_step, u0=u0)  # checks
        plant.reset()
        step_tick = plant.tick
        if tick is not None:
            plant.tick = lambda seconds: tick(seconds, "rest")
        rest = wait_for_rest(plant, u0, timeout=rest_timeout)
        plant.tick = step_tick
        if not rest.at_rest:
            raise ValueError(not_at_rest(rest, u0))
        if tick is not None:
            tick(plant.samples * plant.ts, "step")  # the step test starts now
        resumed = plant.resumed
        data = step_test(plant, amplitude, duration=duration, t_step=t_step, u0=u0,
                         reset=False)
        _say_resumed(plant, resumed)
    return _samples_read(data, "identification step test")


class PacedHand(_OnGrid):
    """A multi-channel backend seen as a hand (as :class:`pfcdob.Hand` for
    :func:`pfcdob.hand.experiment.identify_channels`): ``ts``, ``n``, ``output`` (N),
    ``step(u) -> N values`` paced at ``ts``, and ``reset(u_init)``, which holds the N
    inputs until every channel is at rest (:func:`pfcdob.rest.wait_for_rest_channels`).

    Parameters
    ----------
    backend : Backend
        The connection to the plant (its ``channels``; ``read`` returns N values,
        ``write`` takes N).
    ts : float
        Sample time in s.
    rest_timeout : float
        The longest wait for rest in one ``reset`` (s); a ValueError naming the channel
        that drifts after it.
    spin : float
        Busy-wait before each deadline in s.
    tick : callable, optional
        ``tick(seconds)`` after every 25th sample (progress).
    clock, sleep : callable
        The pacing clock and sleep (injected by tests).

    Notes
    -----
    A sample that cannot be read (as :class:`PacedPlant`'s), or whose deadline a late
    wait skipped (:class:`_OnGrid`), is N NaNs and counted in :attr:`unread`; the fit leaves such
    samples out, and the others keep their deadlines' times.
    """

    def __init__(self, backend: Backend, ts: float, rest_timeout: float = 10.0,
                 spin: float = 0.0003, tick: Callable[[float], None] | None = None, *,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.backend = backend
        self.ts = float(ts)
        self.n = int(backend.channels)  # type: ignore[attr-defined]
        self.rest_timeout = float(rest_timeout)
        self._pacer = Pacer(self.ts, spin, clock=clock, sleep=sleep)
        self._started = False
        self.output = np.full(self.n, math.nan)
        self.tick = tick
        self.samples = 0
        #: samples that could not be read or were skipped (each N NaNs)
        self.unread = 0

    def _read(self) -> np.ndarray:
        try:
            y = np.asarray(read_answer(self.backend, 0.3 * self.ts), dtype=float)
        except (BackendError, TypeError, ValueError):
            y = None
        self._free_runs(self.samples * self.ts)
        if y is None or y.shape != (self.n,):
            self.unread += 1
            return np.full(self.n, math.nan)
        return y

    def step(self, u: Any) -> np.ndarray:
        """Write the N inputs now, wait for the next period, return the N samples then
        (N NaNs, at once, for a deadline a late wake skipped: :class:`_OnGrid`).

        Parameters
        ----------
        u : array_like
            The N inputs in MPa.
        """
        self.backend.write(np.asarray(u, dtype=float))
        if self._due():
            self.output = self._read()
        else:
            self.unread += 1
            self.output = np.full(self.n, math.nan)
        self._stepped()
        self.samples += 1
        if self.tick is not None and self.samples % 25 == 0:
            self.tick(self.samples * self.ts)
        return self.output

    def reset(self, u_init: Any) -> None:
        """Hold ``u_init`` (N inputs, MPa) until every channel is at rest.

        Parameters
        ----------
        u_init : array_like
            The N inputs to hold, MPa.

        Raises
        ------
        ValueError
            If a channel is not at rest within ``rest_timeout`` (the message names it
            and its drift).
        """
        from pfcdob.rest import wait_for_rest_channels

        u_init = np.asarray(u_init, dtype=float)
        if not self._started:
            self._pacer.start()
            self._pacer.wait()
            self._owed = 0
            self.output = self._read()
            self._stepped()
            self._started = True
        rests = wait_for_rest_channels(self, u_init, timeout=self.rest_timeout)
        for i, r in enumerate(rests):
            if not r.at_rest:
                raise ValueError(f"channel {i}: {not_at_rest(r, float(u_init[i]))}")


class _Nothing:
    """A plant that does nothing: step_test's argument checks before the plant moves."""

    def __init__(self, ts: float) -> None:
        self.ts, self.output = ts, 0.0

    def reset(self) -> None:
        pass

    def step(self, u: float) -> float:
        return 0.0


def staircase_test_realtime(backend: Backend, ts: float, levels: Any, hold: float = 3.0,
                            t_first: float = 0.5, spin: float = 0.0003,
                            safe_command: float = 0.0,
                            tick: Callable[[float], None] | None = None) -> StepTestData:
    """:func:`pfcdob.staircase.staircase_test` through ``backend``, paced at ``ts``.

    The plant is assumed at rest at input 0 when it starts (it is not reset);
    the staircase ends back at 0, and ``safe_command`` is written after it
    (and on any error).

    Parameters
    ----------
    backend : Backend
        The connection to the plant.
    ts : float
        Sample time in s.
    levels : sequence of float
        Input levels in MPa, strictly increasing, above 0.
    hold, t_first : float
        Seconds at each level, and at rest before the first step.
    spin : float
        Busy-wait before each deadline in s.
    safe_command : float
        Written when the test ends.
    tick : callable, optional
        ``tick(seconds)``: the plant time so far, every 25 samples (progress).

    Returns
    -------
    StepTestData
        The samples read (samples that could not be read are dropped).

    Raises
    ------
    ValueError
        If fewer than 90 % of the samples could be read, or for bad levels.
    BackendError
        If a command cannot be written.
    """
    from pfcdob.staircase import staircase_test

    plant = PacedPlant(backend, ts, spin, tick=tick)
    try:
        data = staircase_test(plant, levels, hold=hold, t_first=t_first)
        _say_resumed(plant, 0, "staircase")
    finally:
        with contextlib.suppress(BackendError):
            backend.write(float(safe_command), True)
    return _samples_read(data, "staircase")
