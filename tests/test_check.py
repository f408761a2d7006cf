"""Tests of commissioning, ``pfcdob check`` (pfcdob.hw.check, pfcdob.cli.check).

The library's tests run the whole session on a fake clock (the pacing sleeps advance
it, nothing waits), against plants whose truth is known: the virtual finger (its
static map and its transport delay), the finger wired backwards, a sensor that sees
nothing, a plant that keeps its force, a link that drops samples in a known pattern.
One CLI test runs it in real time over UDP against ``pfcdob serve-plant``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import pfcdob
from pfcdob.cli import main
from pfcdob.hw.backends import BackendError, VirtualBackend
from pfcdob.hw.check import commission, default_pulse, planned_seconds

TS = 0.002


class FakeClock:
    """A clock that only moves when slept on (and 1 us a reading: spin loops end)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, s: float) -> None:
        self.now += max(s, 0.0)


def check(backend, limits, clock=None, **kw):
    clock = FakeClock() if clock is None else clock
    return commission(backend, TS, limits, clock=clock, sleep=clock.sleep,
                      loop_seconds=kw.pop("loop_seconds", 1.0), **kw)


def finger_limits(f: pfcdob.BalloonFinger) -> tuple[float, float]:
    return f.u_min, f.u_max


# -- the virtual finger: what it is known to be ---------------------------------------------
def test_the_virtual_finger_passes_with_its_own_gain_and_delay():
    f = pfcdob.BalloonFinger(seed=0)
    lims = finger_limits(f)
    res = check(VirtualBackend(f), lims)
    assert res.verdict == "ok" and res.reasons == [], res.reasons
    pulse = default_pulse(lims, 0.0)
    assert pulse == pytest.approx(min(0.02, lims[1] / 10))
    # the gain: the static map's secant over the pulse, less what the finger's friction
    # holds back of so small a step. Friction can only reduce the settled change (it
    # opposes the motion); the fit's noise is sigma sqrt(2/n) / pulse with n = 1000
    # samples of the top (0.01 N: 0.03 N/MPa), far below the friction's share, so the
    # gain lies between a floor of half the secant and the secant plus 5 noise
    # errors; the sign is certain.
    secant = (f.static_force(pulse) - f.static_force(0.0)) / pulse
    noise = 5 * 0.01 * math.sqrt(2 / 1000) / pulse
    assert res.gain_sign == 1
    assert 0.5 * secant < res.gain < secant + noise, (res.gain, secant)
    # the dead time: the tube's transport delay, plus up to the regulator's lag that an
    # FOPDT fit lumps into it (the fit's delay is the apparent one); never less than
    # the transport delay less one sample (the fit's grid)
    assert f.params.transport_delay - TS <= res.delay <= f.params.transport_delay + 0.1
    # the noise at rest: the sensor's 0.01 N (1 s, 500 samples: relative SE 3 %)
    assert res.noise_std == pytest.approx(f.params.noise_std, rel=0.15)
    # in process nothing is dropped or late on a fake clock; the safe state is held
    assert res.misses == 0 and res.unreadable == 0 and res.suggested_hold_samples == 3
    assert res.warnings == []
    assert res.safe_reached and res.details["safe"]["back_at_rest"]


@pytest.mark.parametrize("safe", [0.0, 0.01, 0.03, 0.06, 0.1])
def test_the_finger_comes_back_from_a_pulse_but_not_all_the_way(safe):
    """Creep and friction keep part of the pulse's response 1 s after the safe command
    (the docs say up to 40 %, at these safe commands); the check passes at each."""
    f = pfcdob.BalloonFinger(seed=0)
    res = check(VirtualBackend(f), finger_limits(f), safe_command=safe)
    assert res.verdict == "ok", res.reasons
    s, p = res.details["safe"], res.details["pulse"]
    kept = (s["force_n"] - s["rest_force_n"]) / p["force_change_n"]
    # below: the two means' noise (0.01 N over 100 and 500 samples: 5 sigma = 0.006 N)
    # is 0.02 of the smallest response here (0.28 N at 0.1 MPa); -0.05 leaves room
    assert -0.05 < kept < 0.4, kept


def test_json_document_has_the_promised_keys_and_finite_numbers():
    f = pfcdob.BalloonFinger(seed=0)
    d = check(VirtualBackend(f), finger_limits(f)).to_dict()
    assert {"noise_std", "gain", "gain_sign", "delay", "latency_ms", "misses",
            "safe_reached", "suggested_hold_samples", "verdict", "reasons"} <= set(d)
    assert set(d["latency_ms"]) == {"p50", "p99"}
    assert 0 <= d["latency_ms"]["p50"] <= d["latency_ms"]["p99"]
    json.dumps(d, allow_nan=False)  # strict JSON: no NaN anywhere


# -- faults it must name --------------------------------------------------------------------
class Inverted:
    """The finger wired backwards: its valve (command u applies -u) or its load cell (the
    force read as -F)."""

    def __init__(self, what: str) -> None:
        self.f, self.what = pfcdob.BalloonFinger(seed=0), what
        self.ts = self.f.ts

    @property
    def output(self) -> float:
        return -self.f.output if self.what == "sensor" else self.f.output

    def step(self, u: float) -> float:
        self.f.step(-u if self.what == "valve" else u)
        return self.output

    def reset(self) -> None:
        self.f.reset()


@pytest.mark.parametrize("what", ["valve", "sensor"])
def test_inverted_wiring_fails_with_the_negative_gain_in_words(what):
    f = pfcdob.BalloonFinger(seed=0)
    if what == "valve":
        # resting at 1 N (at zero force a backwards valve cannot unload the finger
        # further: no response, not a negative gain); the limits as the bench sees them
        plant = Inverted(what)
        plant.f.reset()
        safe, lims = -f.equilibrium_input(1.0), (-f.u_max, -f.u_min)
    else:
        plant, safe, lims = Inverted(what), 0.0, finger_limits(f)
    res = check(VirtualBackend(plant), lims, safe_command=safe)
    assert res.verdict == "fail" and res.gain_sign == -1 and res.gain < 0
    assert any("gain is negative" in r and "inverted wiring" in r for r in res.reasons)


class Deaf:
    """A sensor that sees nothing: 0.3 N plus seeded noise whatever the command."""

    def __init__(self, noise: float = 0.01) -> None:
        self.ts, self.noise = TS, noise
        self.rng = np.random.default_rng(3)
        self.output = 0.3

    def step(self, u: float) -> float:
        self.output = 0.3 + self.noise * self.rng.standard_normal()
        return self.output

    def reset(self) -> None:
        pass


def test_a_pulse_without_response_fails_and_says_so():
    res = check(VirtualBackend(Deaf()), (-0.4, 0.2))
    assert res.verdict == "fail" and res.gain_sign == 0 and res.gain is None
    assert any("no response to the pulse" in r for r in res.reasons)
    assert res.noise_std == pytest.approx(0.01, rel=0.15)


class Latching:
    """A plant that keeps the highest force it was driven to (a stuck valve)."""

    def __init__(self) -> None:
        self.ts, self.output, self.rng = TS, 0.0, np.random.default_rng(4)
        self.top = 0.0

    def step(self, u: float) -> float:
        self.top = max(self.top, 0.9 * self.top + 0.1 * 50.0 * u)
        self.output = self.top + 0.01 * self.rng.standard_normal()
        return self.output

    def reset(self) -> None:
        pass


def test_a_plant_that_keeps_its_force_at_the_safe_command_fails():
    res = check(VirtualBackend(Latching()), (-0.4, 0.2))
    assert res.verdict == "fail" and not res.safe_reached
    assert res.details["safe"]["acknowledged"] and not res.details["safe"]["back_at_rest"]
    assert any("did not come back to rest" in r for r in res.reasons)


class Unacknowledged(VirtualBackend):
    def confirm_safe(self, timeout: float = 0.0) -> bool:
        return False


def test_a_safe_command_that_is_not_acknowledged_fails():
    f = pfcdob.BalloonFinger(seed=0)
    res = check(Unacknowledged(f), finger_limits(f))
    assert res.verdict == "fail" and not res.safe_reached
    assert any("not acknowledged" in r for r in res.reasons)


class Dropping(VirtualBackend):
    """Reads fail in bursts of ``burst`` consecutive samples every ``every`` reads of the
    paced loop (after ``start`` reads: the rest, noise and pulse phases read cleanly)."""

    def __init__(self, plant, start: int, every: int = 97, burst: int = 4) -> None:
        super().__init__(plant)
        self.reads, self.start, self.every, self.burst = 0, start, every, burst

    def read(self, timeout: float = 0.0) -> float:
        self.reads += 1
        k = self.reads - self.start
        if k > 0 and k % self.every < self.burst:
            raise BackendError("dropped")
        return super().read(timeout)


def test_dropped_samples_are_counted_and_give_the_suggested_hold():
    f = pfcdob.BalloonFinger(seed=0)
    # the reads before the loop: the first sample, the rest window (0.5 s), the noise
    # (1 s), the pulse record (0.25 + 2 + 2 s, less its first sample, taken before)
    before = 1 + 250 + 500 + (125 + 1000 + 1000 - 1)
    be = Dropping(f, start=before)
    res = check(be, finger_limits(f), loop_seconds=2.0)
    # 1000 loop reads: k = 1..1000, a burst of 4 at k % 97 in {0..3} except k = 0
    expected = sum(1 for k in range(1, 1001) if k % 97 < 4)
    assert res.unreadable == expected
    assert res.details["loop"]["longest_unreadable_run"] == 4
    assert res.suggested_hold_samples == 9  # 2 x 4 + 1
    assert res.verdict == "ok"  # drops are measured, not a failure


def test_the_round_trip_is_the_time_from_a_write_to_its_read():
    """A link whose measurement arrives 0.4 ms after each command, on the fake clock: the
    round trips are 0.4 ms plus the clock's own 1 us a reading (a few readings a trip)."""
    clock = FakeClock()

    class Slow(VirtualBackend):
        def read(self, timeout: float = 0.0) -> float:
            clock.sleep(0.0004)
            return super().read(timeout)

    f = pfcdob.BalloonFinger(seed=0)
    res = check(Slow(f), finger_limits(f), clock=clock)
    assert res.verdict == "ok", res.reasons
    for q in ("p50", "p99"):
        assert 0.4 < res.latency_ms[q] < 0.4 + 0.01, res.latency_ms


def test_a_loop_that_misses_deadlines_is_a_warning_with_the_count(monkeypatch):
    """Every 20th read of the paced loop takes 1.5 periods (a busy machine, on the fake
    clock): each of those samples ends after the next deadline, a miss, and the one after
    catches up; 25 of 500 (5 %), above MISS_WARN_PCT: a warning naming them; the bench
    itself is sound, so the verdict stays ok."""
    from pfcdob.hw.pacing import MISS_WARN_PCT

    clock = FakeClock()

    class Busy(VirtualBackend):
        n = 0
        loop = False

        def read(self, timeout: float = 0.0) -> float:
            Busy.n += 1
            if Busy.loop and Busy.n % 20 == 0:
                clock.sleep(1.5 * TS)
            return super().read(timeout)

    import pfcdob.hw.check as chk

    real = chk._loop

    def loop(*a, **kw):  # the slow reads are the paced loop's alone
        Busy.loop = True
        real(*a, **kw)
        Busy.loop = False

    monkeypatch.setattr(chk, "_loop", loop)
    f = pfcdob.BalloonFinger(seed=0)
    res = commission(Busy(f), TS, finger_limits(f), clock=clock, sleep=clock.sleep,
                     loop_seconds=1.0)
    assert res.misses == 25 and 100 * 25 / 500 > MISS_WARN_PCT
    assert res.verdict == "ok" and len(res.warnings) == 1, res.warnings
    assert "25 deadline misses (5.00 %)" in res.warnings[0] and "ts 2 ms" in res.warnings[0]
    assert res.to_dict()["warnings"] == res.warnings
    doc = (Path(__file__).resolve().parents[1] / "docs" / "hardware.md").read_text()
    assert f"missing more than {MISS_WARN_PCT:g} % of its deadlines" in doc


def test_a_dead_link_is_a_failure_in_words_not_a_crash():
    class Dead(VirtualBackend):
        def read(self, timeout: float = 0.0) -> float:
            raise BackendError("no packet")

    res = check(Dead(pfcdob.BalloonFinger(seed=0)), (-0.4, 0.18))
    assert res.verdict == "fail"
    assert res.reasons == ["the measurement could not be read at rest"], res.reasons


@pytest.mark.parametrize("kw, match", [
    ({"safe_command": 0.5}, "safe command"),
    ({"pulse": 0.5}, "outside the limits"),
    ({"pulse": 0.0}, "zero"),
    ({"pulse": math.nan}, "outside the limits"),
    ({"loop_seconds": 0.0}, "loop_seconds"),
])
def test_bad_arguments_are_refused_before_the_plant_moves(kw, match):
    f = pfcdob.BalloonFinger(seed=0)
    be = VirtualBackend(f)
    with pytest.raises(ValueError, match=match):
        check(be, finger_limits(f), **kw)
    assert be.last_command is None  # nothing was written


def test_planned_time_is_under_a_minute_and_the_docs_say_it():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    s = round(planned_seconds(10.0))
    assert s < 60
    assert f"about {s} s" in (root / "docs" / "hardware.md").read_text()
    assert f"commission a bench ({s} s)" in (root / "README.md").read_text()
    assert f"commissions a bench in about {s} s" in (root / "CHANGELOG.md").read_text()


# -- the command line -----------------------------------------------------------------------
@pytest.mark.parametrize("argv, match", [
    (["--plant", "udp://127.0.0.1:9"], "--u-min"),
    (["--plant", "udp://127.0.0.1:9", "--u-min", "0"], "--u-max"),
    (["--plant", "virtual", "--ts", "0"], "--ts"),
    (["--plant", "virtual", "--loop-seconds", "nan"], "--loop-seconds"),
    (["--plant", "virtual", "--pulse", "1"], "outside the limits"),
    (["--plant", "nosuch:x", "--u-min", "0", "--u-max", "0.1"], "plant"),
])
def test_cli_usage_errors_are_one_line_and_exit_2(argv, match, capsys):
    rc = main(["check", *argv, "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and match in err, err


@pytest.mark.slow
def test_cli_check_over_udp_against_serve_plant(serve_plant, capsys):
    """The whole session in real time over UDP: ok, the finger's sign, the keys."""
    _, port = serve_plant
    f = pfcdob.BalloonFinger(seed=0)
    rc = main(["check", "--plant", f"udp://127.0.0.1:{port}", "--u-min", repr(f.u_min),
               "--u-max", repr(f.u_max), "--loop-seconds", "2", "--json"])
    out, err = capsys.readouterr()
    d = json.loads(out)
    assert rc == 0 and d["verdict"] == "ok", (d["reasons"], err)
    assert d["gain_sign"] == 1 and d["safe_reached"]
    # the round trips' size is the machine's (a busy PC preempts the client between its
    # write and its read: milliseconds); measured they are, in order
    assert 0 < d["latency_ms"]["p50"] <= d["latency_ms"]["p99"]
