"""A paced step test keeps its samples on the deadlines' grid when a wait is late.

A wait that woke ``s`` periods late skipped ``s`` deadlines (``Pacer``). Before, the next
sample was recorded at the next index, so every later sample was ``s`` periods later than
its time said (a free-running bench's record stretched at each skip). Now the skipped
deadlines are NaN rows and every read sample is at its deadline's time. Checked against
the truth of two fake plants on a fake clock: a free-running one whose reading is the
clock's time, and a lock-step one whose reading is the count of commands it got.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pfcdob.hw.steptest import PacedHand, PacedPlant

TS = 0.002


class LateClock:
    """A clock that moves only when slept on, and jumps ``late`` s at given sleeps."""

    def __init__(self, late_at: dict[int, float]):
        self.now = 10.0
        self.sleeps = 0
        self.late_at = late_at

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps += 1
        self.now += s + self.late_at.get(self.sleeps, 0.0)


class FreeRunning:
    """A plant on the wall clock: the reading is the time since the start, s."""

    channels = None

    def __init__(self, clock, n: int | None = None):
        self.clock, self.t0, self.writes, self.n = clock, clock(), [], n

    def write(self, u, safe: bool = False) -> None:
        self.writes.append(u)

    def read(self, timeout: float):
        t = self.clock() - self.t0
        return t if self.n is None else np.full(self.n, t)


class LockStep(FreeRunning):
    """A plant that steps once a command: the reading is how many commands it got."""

    def read(self, timeout: float):
        k = float(len(self.writes))
        return k if self.n is None else np.full(self.n, k)


def _record(plant, u, steps: int) -> np.ndarray:
    plant.reset() if isinstance(plant, PacedPlant) else plant.reset(u)
    return np.array([plant.step(u) for _ in range(steps)], dtype=float)


# the 5th sleep wakes 2.5 periods late, the 12th 1.2 periods late
LATE = {5: 2.5 * TS, 12: 1.2 * TS}


def _on_grid(y: np.ndarray, first: float) -> None:
    """Each read sample of a free-running plant against its deadline's time ``first +
    i ts``: never early, and late by less than a period, the sample read at a late wake
    too (LateClock's lateness is a sleep that overslept, which the wait cannot foresee:
    before, that sample was filed at the deadline it slept for, up to its lateness
    late), and no lateness carried into later samples (before: the skipped periods)."""
    read = np.flatnonzero(np.isfinite(y))
    lag = y[read] - (first + read * TS)
    assert np.all(lag >= -1e-12), lag / TS
    assert np.all(lag < TS), lag / TS


def test_a_free_running_plants_record_stays_on_the_grid_when_a_wait_is_late():
    clock = LateClock(LATE)
    plant = PacedPlant(FreeRunning(clock), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    y = _record(plant, 0.01, 30)
    assert plant._pacer.skipped >= 1  # premise: a deadline was skipped
    assert np.sum(np.isnan(y)) == plant._pacer.skipped  # and its sample is a NaN row
    _on_grid(y, TS)
    assert len(plant.backend.writes) == 30  # every step's command was written


def test_a_lock_step_plant_takes_every_step_and_is_read_after_it():
    clock = LateClock(LATE)
    plant = PacedPlant(LockStep(clock), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    y = _record(plant, 0.01, 30)
    read = np.flatnonzero(np.isfinite(y))
    assert len(read) == 30 - plant._pacer.skipped < 30
    assert np.array_equal(y[read], read + 1.0)  # sample i: after i + 1 commands, exactly


def test_without_a_late_wait_nothing_is_left_out():
    clock = LateClock({})
    plant = PacedPlant(FreeRunning(clock), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    y = _record(plant, 0.01, 30)
    assert np.all(np.isfinite(y)) and plant._pacer.skipped == 0
    np.testing.assert_allclose(y, (np.arange(30) + 1) * TS, rtol=0, atol=1e-12)


@pytest.mark.parametrize("plant_cls", [FreeRunning, LockStep])
def test_a_paced_hand_keeps_the_grid_and_counts_the_skipped_rows(plant_cls):
    class Resting(plant_cls):  # at rest (a constant reading) until the test starts
        resting = True
        channels = 2

        def read(self, timeout):
            return np.zeros(2) if self.resting else super().read(timeout)

    clock = LateClock({})
    backend = Resting(clock, n=2)
    hand = PacedHand(backend, TS, rest_timeout=1.0, spin=0.0, clock=clock, sleep=clock.sleep)
    hand.reset(np.zeros(2))
    backend.resting = False
    writes, k0, unread0 = len(backend.writes), hand._pacer.k, hand.unread
    clock.late_at = {clock.sleeps + 5 + d: late
                     for d, late in zip((0, 7), LATE.values(), strict=True)}
    y = np.array([hand.step(np.zeros(2)) for _ in range(30)])
    rows = np.flatnonzero(np.isfinite(y[:, 0]))
    assert hand.unread - unread0 == 30 - len(rows) == hand._pacer.skipped >= 1
    if plant_cls is LockStep:
        assert np.array_equal(y[rows, 1], writes + rows + 1.0)
    else:
        _on_grid(y[:, 1], (k0 + 1) * TS)
    assert not math.isnan(y[-1, 0])


def test_a_pause_of_the_caller_between_experiments_resumes_the_deadlines():
    """A caller that computes between two experiments (check's 10 s loop of its own,
    tune's fits) is not late: the next experiment starts on a fresh grid, with every
    sample read (before the resume, 10 s of deadlines would have been unread rows)."""
    from pfcdob.hw.steptest import RESUME_AFTER

    clock = LateClock({})
    plant = PacedPlant(FreeRunning(clock), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    first = _record(plant, 0.01, 10)
    clock.now += 10.0  # the caller's pause
    after = np.array([plant.step(0.01) for _ in range(30)])
    assert np.all(np.isfinite(first)) and np.all(np.isfinite(after))
    assert plant.resumed == 1 and plant._pacer.skipped == 0
    np.testing.assert_allclose(np.diff(after), TS, rtol=0, atol=1e-12)  # on its new grid
    # a pause shorter than RESUME_AFTER is lateness: its deadlines are unread rows
    clock.now += 0.5 * RESUME_AFTER
    late = np.array([plant.step(0.01) for _ in range(30)])
    assert plant.resumed == 1 and np.sum(np.isnan(late)) == plant._pacer.skipped > 0


def test_a_pause_after_a_late_wake_drops_what_it_owed_and_resumes():
    """A late wake owes its skipped deadlines; a caller that then pauses (check's own 10 s
    loop) must not pay them after the pause: the deadlines behind a pause are dropped,
    and every sample after it is read (before: thousands of unread rows)."""
    clock = LateClock({5: 2.25 * TS})
    plant = PacedPlant(FreeRunning(clock), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    _record(plant, 0.01, 5)  # its last wait (the 5th sleep) woke 2.25 periods late
    plant.step(0.01)  # a step that finds itself late: one deadline skipped, one owed...
    assert plant._owed > 0  # premise
    clock.now += 10.0  # ...then the caller pauses
    after = np.array([plant.step(0.01) for _ in range(30)])
    assert np.all(np.isfinite(after)) and plant.resumed == 1
    np.testing.assert_allclose(np.diff(after), TS, rtol=0, atol=1e-12)


def test_a_caller_computing_within_a_long_period_is_not_late():
    """At ts = 0.1 s a 60 ms computation between steps (over RESUME_AFTER, under a period)
    meets the next deadline: no resume, the record stays on its grid."""
    from pfcdob.hw.steptest import RESUME_AFTER

    ts = 0.1
    assert RESUME_AFTER < 0.06 < ts  # premise

    clock = LateClock({})
    plant = PacedPlant(FreeRunning(clock), ts, spin=0.0, clock=clock, sleep=clock.sleep)
    plant.reset()
    y = []
    for _ in range(6):
        y.append(plant.step(0.01))
        clock.now += 0.06  # the caller's computation
    assert plant.resumed == 0 and np.all(np.isfinite(y))
    np.testing.assert_allclose(y, (np.arange(6) + 1) * ts, rtol=0, atol=1e-12)


def test_a_pause_inside_a_step_test_is_said_as_a_warning(monkeypatch):
    """A pause of the caller between two samples of one step test (a stall) resumes the
    deadlines, which stretches the record there: said, once, in one warning."""
    import warnings

    import pfcdob.hw.steptest as st

    clock = LateClock({})

    class Stalling(PacedPlant):
        def step(self, u):
            if self.samples == 700:  # in the middle of the record
                clock.now += 0.2
            return super().step(u)

    monkeypatch.setattr(st, "PacedPlant", lambda backend, ts, spin: Stalling(
        backend, ts, 0.0, clock=clock, sleep=clock.sleep))  # (no spin: the clock is still)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        data = st.step_test_realtime(FreeRunning(clock), TS, 0.05, duration=2.0)
    said = [str(w.message) for w in seen if "pause" in str(w.message)]
    assert len(said) == 1 and said[0].startswith("identification step test: 1 pause(s)")
    assert len(data.t) == 1001  # every sample read (the pause resumed, nothing owed)


class _Echo:
    """A served plant whose output is the command it was stepped with (so each reply
    names the command it answers); its steps for the commands in ``slow`` take 1.5
    periods, and two of them in a row leave the client, at the second one's deadline,
    only the first's late reply: a measurement that does not answer the last command."""

    ts = 0.02

    def __init__(self, slow, n: int | None = None):
        self.slow, self.n = set(slow), n
        self.reset()

    def reset(self) -> None:
        self.output = 0.0 if self.n is None else np.zeros(self.n)

    def step(self, u) -> None:
        import time

        v = float(np.ravel(u)[0])
        if round(v * 1e3) in self.slow:
            time.sleep(1.5 * self.ts)
        self.output = v if self.n is None else np.full(self.n, v)


@pytest.mark.parametrize("n", [None, 3])
def test_a_measurement_that_does_not_answer_the_command_is_a_sample_not_read(n):
    """Over UDP the newest measurement is returned when the read's time is up even if it
    answers an earlier command (``stale_ack``; the control loop uses it). In a paced
    record on a lock-step plant that is an earlier sample (seen: a -0.1 N outlier in a
    hand's step test after a burst of owed commands): it is left out. Whatever the
    machine's timing, every sample read is the answer to its own command; the slow
    steps make at least one stale measurement certain unless the client itself stalls
    for over a period at just those steps (20 ms)."""
    from pfcdob.hw.backends import PlantServer, UDPBackend, UDPHandBackend

    slow = {10, 11, 25, 26, 40, 41}  # the commands (in mMPa) whose steps are slow
    srv = PlantServer(_Echo(slow, n), free_run_after=60.0, channels=n)
    srv.start_thread()
    host, port = srv.address
    backend = UDPBackend(host, port) if n is None else UDPHandBackend(host, port, channels=n)
    try:
        if n is None:
            paced = PacedPlant(backend, _Echo.ts)
            paced.reset()
        else:
            paced = PacedHand(backend, _Echo.ts)
            paced.reset(np.zeros(n))
        cmds = [1e-3 * k for k in range(1, 50)]
        got = [np.ravel(paced.step(c if n is None else np.full(n, c)))[0] for c in cmds]
    finally:
        backend.close()
        srv.stop()
    read = [(c, y) for c, y in zip(cmds, got, strict=True) if math.isfinite(y)]
    assert [y for _, y in read] == [c for c, _ in read]  # each sample answers its command
    assert backend.events["stale_ack"] >= 1  # the case arose
    assert len(read) >= len(cmds) // 2  # and not every one refused


class _Counting:
    """A served plant whose output is the number of steps it has taken."""

    ts = 0.02

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.k, self.output = 0, 0.0

    def step(self, u) -> None:
        self.k += 1
        self.output = float(self.k)


def test_a_free_run_during_a_late_wake_is_counted_and_said():
    """``serve-plant`` steps once a command, and on its own when commands stop (free run,
    after ``free_run_after``). A record's late wake then writes the owed commands, each
    a step too: the plant ends ahead of the record by its own steps. The record cannot
    undo that; it counts them (``ahead``, from the FREE_RUN measurements) and says so
    once. Checked against the plant's own step count: whatever the timing, ``ahead`` is
    how far the plant is ahead at the end (one stall of 0.15 s, 7.5 periods, at the 15th
    sleep; free runs after 2.5 periods)."""
    import time

    from pfcdob.hw.backends import PlantServer, UDPBackend

    srv = PlantServer(_Counting(), free_run_after=2.5 * _Counting.ts)
    srv.start_thread()
    n = [0]

    def sleep(s):
        n[0] += 1
        time.sleep(s + (0.15 if n[0] == 15 else 0.0))

    backend = UDPBackend(*srv.address)
    try:
        paced = PacedPlant(backend, _Counting.ts, sleep=sleep)
        paced.reset()
        start = paced.output  # the steps taken before the record (none, or a free run's)
        with pytest.warns(UserWarning, match=r"stepped \d+ time\(s\) on its own"):
            y = [paced.step(0.0) for _ in range(40)]
    finally:
        backend.close()
        srv.stop()
    last = max(i for i, v in enumerate(y) if math.isfinite(v))
    assert paced.ahead >= 1  # premise: the plant free-ran during the stall
    lead = y[last] - start - (last + 1)
    if paced.resumed == 0:
        assert lead == paced.ahead  # exactly the plant's lead
    else:  # a busy machine also paused this loop past a free run: that lead is a resume's
        assert lead >= paced.ahead


class _Served:
    """A backend whose ``free_run`` count grows at given reads (a served plant's free
    runs, as UDPBackend counts its FREE_RUN measurements); every read gives 1.0."""

    def __init__(self, bump: dict[int, int]):
        from collections import Counter

        self.events, self.bump, self.reads = Counter(), bump, 0

    def write(self, u, safe: bool = False) -> None:
        pass

    def read(self, timeout: float) -> float:
        self.reads += 1
        self.events["free_run"] += self.bump.get(self.reads, 0)
        return 1.0


@pytest.mark.parametrize("bump, pause, ahead", [
    ({6: 2}, False, 2),  # seen by the read after the late wake
    ({5: 2}, False, 2),  # seen by the read before it (a stall between write and read)
    ({3: 2}, False, 0),  # no late wake follows: no owed commands stepped it again
    ({6: 2}, True, 0),   # the caller paused after the late wake: a resume, nothing owed
])
def test_free_runs_count_as_ahead_only_before_a_late_wakes_commands(bump, pause, ahead):
    """Reads 1 (reset) to 5 (step 4) on time; the 5th sleep oversleeps 3.5 periods, so
    steps 5-7 owe their samples and step 8 reads (read 6); with ``pause`` the caller then
    pauses 10 s before step 6, which resumes the grid and drops what was owed."""
    import warnings

    clock = LateClock({5: 3.5 * TS})
    plant = PacedPlant(_Served(bump), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    plant.reset()
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        y = [plant.step(0.0) for _ in range(5)]
        if pause:
            clock.now += 10.0
        y += [plant.step(0.0) for _ in range(10)]
    assert [math.isnan(v) for v in y[4:7]] == [True, not pause, not pause]  # premise
    assert plant.ahead == ahead
    assert len([w for w in said if "on its own" in str(w.message)]) == (ahead > 0)


def test_the_free_runs_of_a_pause_are_not_a_later_late_wakes():
    """The caller pauses 10 s before step 5 (a resume): the served plant free-runs then,
    258 steps, which the backend counts only at its next read (step 5's, on time). A late
    wake at step 6's sleep then owes commands: the pause's free runs are not that stall's
    (before, the record said the plant was 258 samples ahead)."""
    import warnings

    clock = LateClock({6: 3.5 * TS})
    plant = PacedPlant(_Served({6: 258}), TS, spin=0.0, clock=clock, sleep=clock.sleep)
    plant.reset()
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        y = [plant.step(0.0) for _ in range(4)]
        clock.now += 10.0
        y += [plant.step(0.0) for _ in range(8)]
    assert plant.resumed == 1 and [math.isnan(v) for v in y[4:9]] == [
        False, True, True, True, False]  # premise: the pause, then the late wake's NaNs
    assert plant.ahead == 0
    assert not [w for w in said if "on its own" in str(w.message)]


def test_many_stalls_are_said_as_the_lead_doubles_not_one_line_each():
    """A busy machine: every 10th sleep oversleeps 3.5 periods, and the served plant
    free-runs once before every read (so each stall leaves it 2 steps ahead: the free run
    the read before found, and the late read's). The lead is said at the first stall and
    each time it has doubled since, with the whole lead and the stalls so far."""
    import re
    import warnings

    late = {k: 3.5 * TS for k in range(10, 400, 10)}
    clock = LateClock(late)
    plant = PacedPlant(_Served(dict.fromkeys(range(1, 1000), 1)), TS, spin=0.0,
                       clock=clock, sleep=clock.sleep)
    plant.reset()
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        for _ in range(240):
            plant.step(0.0)
    stalls = sum(1 for k in late if k <= clock.sleeps)
    assert stalls >= 15 and plant.ahead == 2 * stalls  # premise, and every stall counted
    leads, n, last = [], 0, 0
    for i in range(1, stalls + 1):  # the rule: first, then at twice the lead last said
        n = 2 * i
        if n >= 2 * last:
            leads.append((n, i))
            last = n
    got = [tuple(int(v) for v in re.search(r"it is (\d+) sample\(s\) ahead of the record, "
                                           r"after (\d+) such stall", str(w.message)).groups())
           for w in said if "on its own" in str(w.message)]
    assert got == leads and len(got) <= 1 + math.log2(plant.ahead)


def test_a_pause_inside_a_staircase_is_said_as_a_warning(monkeypatch):
    """As the step test's: a stall of the caller inside a staircase stretches it there."""
    import warnings

    import pfcdob.hw.steptest as st

    clock = LateClock({})

    class Stalling(PacedPlant):
        def step(self, u):
            if self.samples == 700:
                clock.now += 0.2
            return super().step(u)

    monkeypatch.setattr(st, "PacedPlant", lambda backend, ts, spin, tick=None: Stalling(
        backend, ts, 0.0, clock=clock, sleep=clock.sleep))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        st.staircase_test_realtime(FreeRunning(clock), TS, [0.02], hold=1.0)
    said = [str(w.message) for w in seen if "pause" in str(w.message)]
    assert len(said) == 1 and said[0].startswith("staircase: 1 pause(s)"), said


def test_a_pause_inside_a_hands_pulse_is_said_naming_the_channel(monkeypatch):
    """A hand's step tests: a stall inside channel 1's pulse is said, naming it; the
    caller's own time between two channels' records (channel 0's fit, 0.2 s here) falls
    in channel 1's rest wait, before its record, and is not said."""
    import types
    import warnings

    import pfcdob.identify as ident
    from pfcdob.hand.experiment import identify_channels

    clock = LateClock({})
    mark = []

    class AtRest:  # a plant at rest: every reading 0.5 N
        channels, events = 2, {}

        def write(self, u, safe=False):
            pass

        def read(self, timeout):
            return np.full(2, 0.5)

    class Stalling(PacedHand):
        def step(self, u):
            # channel 1's rest wait takes 0.5 s (250 samples), then its record 1250
            if mark and self.samples == mark[0] + 800:
                clock.now += 0.2
            return super().step(u)

    def fit(*args, **kwargs):  # the caller's time between records
        mark.append(hand.samples)
        clock.now += 0.2
        return types.SimpleNamespace(check=lambda strict: [],
                                     rounded_model=lambda ts: None)

    monkeypatch.setattr(ident, "fit_fopdt", fit)
    hand = Stalling(AtRest(), TS, rest_timeout=2.0, spin=0.0, clock=clock, sleep=clock.sleep)
    hand.reset(np.zeros(2))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        identify_channels(hand, 0.05, held=[0.0, 0.0], rest=0.5, pulse=1.0)
    said = [str(w.message) for w in seen if "pause" in str(w.message)]
    assert len(mark) == 2 and hand.resumed >= 2  # premise: both pauses resumed the grid
    assert len(said) == 1 and said[0].startswith("channel 1's step test: 1 pause(s)"), said
