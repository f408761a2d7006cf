"""The real-time runner: pacing (fake clock), timing statistics, faults, the log, signals.

No assertion here depends on how fast the machine is: logic runs un-paced or
with a fake clock; the one paced run checks only that statistics are present.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import pfcdob
from pfcdob.cli import main
from pfcdob.hw import runner as rt
from pfcdob.hw.backends import FaultInjector, InjectedFault, VirtualBackend, parse_fault

# the model the virtual finger identifies to (its own step test, as reproduce does it)
MODEL = pfcdob.fit_fopdt(
    *pfcdob.step_test(pfcdob.BalloonFinger(seed=0), 0.05)).rounded_model(0.002)


class FakeClock:
    """A clock that only moves when slept on or advanced by the test."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        self.now += 1e-6  # every reading costs 1 us (keeps spin loops finite)
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


def make(dob: bool = True) -> tuple[pfcdob.PFCDOB, pfcdob.BalloonFinger]:
    f = pfcdob.BalloonFinger(seed=0)
    return pfcdob.PFCDOB(MODEL, 0.002, 0.1, dob=dob, u_min=f.u_min, u_max=f.u_max), f


def cfg(**kw) -> rt.RunConfig:
    f = pfcdob.BalloonFinger(seed=0)
    base = {"ts": 0.002, "duration": 1.0, "u_min": f.u_min, "u_max": f.u_max,
            "hold_samples": 5, "safe_command": 0.0}
    base.update(kw)
    return rt.RunConfig(**base)


class Recorder:
    """A backend wrapper that records every write (value, safe flag)."""

    def __init__(self, backend):
        self.backend = backend
        self.writes: list[tuple[float, bool]] = []
        self.events = Counter()
        self.closed = False

    def read(self, timeout):
        return self.backend.read(timeout)

    def write(self, u, safe=False):
        self.writes.append((u, safe))
        self.backend.write(u, safe)

    def sync(self):
        self.backend.sync()

    def describe(self):
        return {"type": "recorder", **self.backend.describe()}

    def close(self):
        self.closed = True
        self.backend.close()


# -- pacing and statistics ---------------------------------------------------
def test_pacer_wakes_at_absolute_deadlines_with_a_fake_clock():
    clk = FakeClock()
    p = rt.Pacer(0.002, spin=0.0003, clock=clk, sleep=clk.sleep)
    p.start(clk.now + 0.01)
    t0 = p.t0
    for i in range(5):
        k, deadline, wake = p.wait()
        assert k == i and deadline == pytest.approx(t0 + i * 0.002)
        assert 0 <= wake - deadline < 1e-5
        clk.now += 0.0005 * i  # variable work does not shift later deadlines
    # sleeps stop `spin` short of the deadline, the rest is spun
    assert clk.sleeps[1] == pytest.approx(0.002 - 0.0003, abs=2e-5)


def test_pacer_skips_missed_deadlines_instead_of_bursting():
    clk = FakeClock()
    p = rt.Pacer(0.002, spin=0.0, clock=clk, sleep=clk.sleep)
    p.start(clk.now)
    p.wait()
    clk.now += 0.0071  # a 7 ms freeze: deadlines 1, 2, 3 are gone
    k, deadline, wake = p.wait()
    assert k == 3 and p.skipped == 2
    assert 0 < wake - deadline < 0.002
    assert p.wait()[0] == 4


def test_pacer_counts_only_the_skips_before_the_end_of_a_loop():
    """A loop of n deadlines stops at the first k >= n; a late wake there jumps over
    deadlines after the end, which the loop never had to run (skipped_below)."""
    clk = FakeClock()
    p = rt.Pacer(0.002, spin=0.0, clock=clk, sleep=clk.sleep)
    p.start(clk.now)
    for _ in range(3):
        p.wait()  # k = 0, 1, 2
    clk.now += 0.0071  # deadlines 3, 4, 5 pass: 5 runs late, 3 and 4 are skipped
    assert p.wait()[0] == 5 and p.skipped == 2
    assert p.skipped_below(10) == 2  # both inside a loop of 10
    assert p.skipped_below(4) == 1 and p.skipped_below(3) == 0  # 3 inside / none inside
    assert p.wait()[0] == 6 and p.skipped_below(6) == 2  # an on-time wait skips nothing


def test_a_run_that_freezes_at_its_last_sample_has_no_skipped_periods(tmp_path):
    """A freeze at the last sample makes the final wait (the one that ends the loop) jump
    past the end: those deadlines are not periods of the run, so n + skipped is the run's
    grid (it was 2 more than the grid over UDP under load)."""
    clk = FakeClock()
    ctl, finger = make()
    be = Freezing(VirtualBackend(finger), clk, {499: 0.0071})
    res = rt.run_realtime(ctl, be, pfcdob.Step(1.5), cfg(duration=1.0, spin=0.0),
                          clock=clk, sleep=clk.sleep)
    tm = res.report["timing"]
    assert res.report["samples"] == 500 and tm["skipped"] == 0
    assert tm["n"] + tm["skipped"] == 500


def test_pacer_rejects_bad_arguments():
    with pytest.raises(ValueError, match="period"):
        rt.Pacer(0.0)
    with pytest.raises(ValueError, match="spin"):
        rt.Pacer(0.002, spin=-1)


def test_timing_stats_on_known_numbers():
    ts = 0.002
    d = [i * ts for i in range(6)]
    late = [0, 0.0001, 0, 0.0025, 0, 0]
    w = [a + b for a, b in zip(d, late, strict=True)]
    comp = [0.0001, 0.0001, 0.0021, 0.0001, 0.0001, 0.0001]
    e = [a + b for a, b in zip(w, comp, strict=True)]
    s = rt.timing_stats(d, w, e, ts, skipped=1)
    assert s["n"] == 6 and s["skipped"] == 1
    assert s["deadline_misses"] == 2  # sample 2 (compute) and 3 (late wake)
    assert s["late_wake_misses"] == 1
    assert s["lateness_max"] == pytest.approx(0.0025)
    assert s["compute_max"] == pytest.approx(0.0021)
    assert s["compute_p50"] == pytest.approx(0.0001)
    assert s["period_jitter_max"] == pytest.approx(0.0025)


def test_empty_loop_with_fake_clock_has_no_misses():
    clk = FakeClock()
    s = rt.empty_loop(0.002, 0.1, clock=clk, sleep=clk.sleep)
    assert s["n"] == 50 and s["deadline_misses"] == 0 and s["skipped"] == 0


# -- the runner --------------------------------------------------------------
def test_unpaced_run_equals_simulate_exactly():
    ctl, f = make()
    res = rt.run_realtime(ctl, VirtualBackend(f), pfcdob.Step(2.0), cfg(duration=1.0),
                          paced=False)
    ctl2, f2 = make()
    sim = pfcdob.simulate(ctl2, f2, pfcdob.Step(2.0), 1.0)
    for name in ("t", "r", "y", "u", "d_hat"):
        np.testing.assert_array_equal(getattr(res.result, name), getattr(sim, name))
    np.testing.assert_array_equal(np.isnan(res.result.prediction), np.isnan(sim.prediction))
    ok = ~np.isnan(sim.prediction)
    np.testing.assert_array_equal(res.result.prediction[ok], sim.prediction[ok])
    assert np.isnan(res.result.prediction[: ctl.delay_samples]).all()
    assert res.report["stop_reason"] == "completed"
    assert res.report["faults"] == {} and res.report["safe_command_written"]


def test_commands_are_clipped_to_the_limits():
    class Wild:
        ts, d_hat, prediction, delay_samples, preview_horizon = 0.002, 0.0, 0.0, 0, 1
        u = model_output = 0.0

        def __init__(self):
            self.k = 0

        def reset(self):
            self.k = 0

        def step(self, r, y):
            self.k += 1
            return 1e6 if self.k % 2 else -1e6

    rec = Recorder(VirtualBackend(pfcdob.BalloonFinger(seed=0)))
    c = cfg(duration=0.02, u_min=-0.1, u_max=0.15)
    res = rt.run_realtime(Wild(), rec, 1.0, c, paced=False)
    us = [u for u, safe in rec.writes if not safe]
    assert us[:4] == [0.15, -0.1, 0.15, -0.1]
    assert res.result.u.max() == 0.15 and res.result.u.min() == -0.1


@pytest.mark.parametrize("kind, expected", [
    ("nan", "nonfinite"), ("inf", "nonfinite"), ("range", "out_of_range"),
    ("timeout", "timeout"), ("stuck", "stuck"), ("disconnect", "disconnected"),
])
def test_each_fault_holds_then_goes_safe_and_stops(kind, expected, tmp_path):
    ctl, f = make()
    start, hold = 200, 5
    stuck = 50 if kind == "stuck" else 0
    rec = Recorder(FaultInjector(VirtualBackend(f), [InjectedFault(kind, start)]))
    res = rt.run_realtime(ctl, rec, 2.0, cfg(hold_samples=hold, stuck_samples=stuck),
                          paced=False, log=tmp_path / "run.csv")
    rep = res.report
    actions = list(res.extra["action"])
    first_bad = actions.index("hold")
    if stuck:  # `stuck` identical readings: the last good one (or two, by chance) count
        assert start + stuck - 3 <= first_bad <= start + stuck - 2
    else:
        assert first_bad == start
    assert actions[:first_bad] == ["control"] * first_bad
    assert actions[first_bad:first_bad + hold] == ["hold"] * hold
    assert actions[first_bad + hold] == "safe" and len(actions) == first_bad + hold + 1
    assert rep["stop_reason"].startswith(f"fault: {expected}")
    # a run the fault stopped fails its verdict, with that reason first (never "ok")
    assert not rep["verdict"]["ok"] and rep["verdict"]["settled"] is None
    assert rep["verdict"]["reasons"][0] == f"stopped early: {rep['stop_reason']}"
    assert f"verdict: failed (stopped early: {rep['stop_reason']}" in res.summary()
    assert rep["faults"] == {expected: hold + 1}
    assert [e["action"] for e in rep["fault_events"]] == ["hold", "safe"]
    u_held = res.result.u[first_bad - 1]
    assert list(res.result.u[first_bad:first_bad + hold]) == [u_held] * hold
    assert res.result.u[-1] == 0.0
    if kind == "disconnect":  # the safe command cannot reach a vanished device: reported
        assert not rep["safe_command_written"]
        assert any("could not be delivered" in w for w in rep["warnings"])
    else:
        assert rec.writes[-1] == (0.0, True) and rep["safe_command_written"]
    # the log has every sample and the report
    log = pfcdob.ClosedLoopResult.from_csv(tmp_path / "run.csv")
    assert len(log) == len(actions)
    head = rt.read_log_header(tmp_path / "run.csv")
    assert head["report"]["stop_reason"] == rep["stop_reason"]


def test_a_short_fault_is_ridden_through_and_control_resumes():
    f = pfcdob.BalloonFinger(seed=0)
    # PFC alone from about the calibrated finger's own model, 2 s: it settles in ~1.1 s
    ctl = pfcdob.PFCDOB(pfcdob.FOPDT(39.13, 0.344, 0.142), 0.002, 0.1, dob=False,
                        u_min=f.u_min, u_max=f.u_max)
    inj = FaultInjector(VirtualBackend(f), [InjectedFault("timeout", 300, 4)])
    res = rt.run_realtime(ctl, inj, 2.0, cfg(hold_samples=5, duration=2.0), paced=False)
    assert res.report["stop_reason"] == "completed"
    assert res.report["faults"] == {"timeout": 4}
    assert list(res.extra["action"][300:304]) == ["hold"] * 4
    assert res.extra["action"][304] == "control"
    assert abs(res.result.y[-100:].mean() - 2.0) < 0.1


def test_fault_before_any_valid_sample_goes_safe_at_once():
    ctl, f = make()
    inj = FaultInjector(VirtualBackend(f), [InjectedFault("nan", 0)])
    res = rt.run_realtime(ctl, inj, 2.0, cfg(), paced=False)
    assert list(res.extra["action"]) == ["safe"]
    assert "no valid sample yet" in res.report["stop_reason"]


def test_sigterm_puts_the_actuator_into_the_safe_command():
    class Killer(Recorder):
        def read(self, timeout):
            if len(self.writes) == 50:
                os.kill(os.getpid(), signal.SIGTERM)
            return super().read(timeout)

    old = signal.getsignal(signal.SIGTERM)
    ctl, f = make()
    rec = Killer(VirtualBackend(f))
    res = rt.run_realtime(ctl, rec, 2.0, cfg(safe_command=-0.05), paced=False)
    assert res.report["stop_reason"] == "SIGTERM"
    assert rec.writes[-1] == (-0.05, True)
    assert 50 <= len(res.result) <= 52
    assert rec.closed
    assert signal.getsignal(signal.SIGTERM) is old  # handler restored


def test_unexpected_exception_still_writes_safe_and_closes(tmp_path):
    class Boom(Recorder):
        def read(self, timeout):
            if len(self.writes) == 20:
                raise ZeroDivisionError("bug")
            return super().read(timeout)

    ctl, f = make()
    rec = Boom(VirtualBackend(f))
    with pytest.raises(ZeroDivisionError):
        rt.run_realtime(ctl, rec, 2.0, cfg(), paced=False, log=tmp_path / "b.csv")
    assert rec.writes[-1] == (0.0, True) and rec.closed
    assert len(pfcdob.ClosedLoopResult.from_csv(tmp_path / "b.csv")) == 20


def test_fault_detector():
    det = rt.FaultDetector(-1.0, 10.0, stuck_samples=3)
    assert [det.check(v) for v in (1.0, math.nan, 11.0, -2.0, 2.0, 2.0, 2.0, 2.1)] == [
        None, "nonfinite", "out_of_range", "out_of_range", None, None, "stuck", None]


@pytest.mark.parametrize("kw, match", [
    ({"ts": 0}, "ts"), ({"u_min": 1.0, "u_max": 0.0}, "u_min"),
    ({"safe_command": 5.0}, "safe_command"), ({"hold_samples": -1}, "hold_samples"),
    ({"read_timeout": 0.002}, "read_timeout"), ({"y_min": 5.0, "y_max": 1.0}, "y_min"),
    ({"safe_command": math.nan}, "safe_command"),
])
def test_run_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        cfg(**kw)


def test_parse_fault():
    assert parse_fault("nan@1.0:5", 0.002) == InjectedFault("nan", 500, 5)
    with pytest.raises(ValueError, match="KIND"):
        parse_fault("melt@1", 0.002)


# -- the log -----------------------------------------------------------------
def test_log_layout_and_flushing(tmp_path):
    clk = FakeClock()
    path = tmp_path / "x.csv"
    log = rt.RunLog(path, {"a": 1, "inf": math.inf}, {"gain": 2.0}, clock=clk)
    # one field per column (rt.LOG_COLUMNS): every row of a CSV is as wide as its header
    row = (0.0, 1.0, 0.5, 0.1, 0.0, math.nan, math.nan, "0", 0.0, 0.0, 0.0, "", "control")
    assert len(row) == len(rt.LOG_COLUMNS)
    log.append(row)
    text = path.read_text()
    assert text.count("\n") == 4  # header only: the row is not due yet
    clk.now += 0.1
    log.append((0.002, *row[1:]))  # the next sample: a log's time increases
    assert path.read_text().endswith("nan,0,0.0,0.0,0.0,,control\n")
    log.close({"stop_reason": "completed"})
    lines = path.read_text().splitlines()
    assert lines[0] == "# pfcdob-run-log 1"
    assert json.loads(lines[1][len("# config: "):]) == {"a": 1, "inf": None}
    assert lines[3] == ",".join(rt.LOG_COLUMNS)
    assert rt.read_log_header(path)["report"] == {"stop_reason": "completed"}
    assert len(pfcdob.ClosedLoopResult.from_csv(path)) == 2
    with pytest.raises(FileExistsError):
        rt.RunLog(path, {}, None)
    with pytest.raises(ValueError, match="flush_interval"):
        rt.RunLog(tmp_path / "y.csv", {}, None, flush_interval=0.5)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from pfcdob.cli import main; "
            "sys.exit(main(sys.argv[1:]))", *args]


def test_sigkill_leaves_a_log_that_parses_to_the_last_flush(tmp_path):
    log = tmp_path / "killed.csv"
    proc = subprocess.Popen(_cli("run", "--duration", "30", "--log", str(log), "--no-baseline",
                                 "--gain", "38.05", "--time-constant", "0.4233",
                                 "--delay", "0.044", "--quiet"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # the child's start-up (imports, compiled kernels) on a fresh or busy machine is
        # not bounded by anything this test checks: a generous wait, left as soon as met
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and proc.poll() is None:
            if log.exists() and log.stat().st_size > 20_000:
                break
            time.sleep(0.05)
        assert log.exists() and log.stat().st_size > 20_000, "the run never got going"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    text = log.read_text()
    assert text.endswith("\n")  # whole lines only
    res = pfcdob.ClosedLoopResult.from_csv(log)
    assert len(res) > 100
    assert (np.diff(res.t) > 0).all()  # samples in order (gaps only where periods were skipped)
    assert np.isfinite(res.y).all()
    head = rt.read_log_header(log)
    assert head["model"]["gain"] == 38.05 and "report" not in head


# -- CLI ---------------------------------------------------------------------
def test_cli_ts_below_machine_capability_is_refused(capsys, tmp_path):
    code = main(["run", "--ts", "0.00001", "--duration", "0.1", "--log",
                 str(tmp_path / "a.csv"), "--gain", "38", "--time-constant", "0.4",
                 "--delay", "0.04"])
    assert code == 2
    assert "below what this machine can do" in capsys.readouterr().err


def test_cli_bad_reference_and_existing_log(capsys, tmp_path):
    assert main(["run", "--reference", "sin:1:2", "--log", str(tmp_path / "a.csv")]) == 2
    assert "--reference" in capsys.readouterr().err
    (tmp_path / "b.csv").write_text("x")
    assert main(["run", "--log", str(tmp_path / "b.csv")]) == 2
    assert "exists" in capsys.readouterr().err


def test_cli_paced_run_with_baseline_then_plot(tmp_path, capsys):
    log = tmp_path / "run.csv"
    rep = tmp_path / "rep.json"
    code = main(["run", "--duration", "1.0", "--log", str(log), "--report", str(rep),
                 "--reference", "1.5", "--gain", "38.05", "--time-constant", "0.4233",
                 "--delay", "0.044", "--inject", "nan@0.5:3", "--quiet"])
    assert code == 0
    out = capsys.readouterr().out
    assert "empty loop" in out and "lateness p99" in out and "nonfinite x3" in out
    report = json.loads(rep.read_text())
    for key in ("period_jitter_std", "lateness_p50", "lateness_p99", "lateness_max",
                "deadline_misses", "compute_p50", "compute_p99", "skipped"):
        assert key in report["timing"]
        if report["baseline"] is not None:  # else its child failed, and the run says so
            assert key in report["baseline"]
    if report["baseline"] is None:
        assert any("empty-loop baseline" in w for w in report["warnings"]), report["warnings"]
    # a machine that freezes makes the pacer skip missed periods: every period is
    # either run or counted as skipped
    n = report["timing"]["n"]
    assert n + report["timing"]["skipped"] == 500
    assert "added_misses" in report
    assert main(["plot", str(log), "--out", str(tmp_path / "fig")]) == 0
    m = json.loads((tmp_path / "fig" / "run_metrics.json").read_text())
    assert m["samples"] == n and m["valid_samples"] == n - 3
    assert m["report"]["faults"] == {"nonfinite": 3}
    assert m["rise_time"] > 0
    assert (tmp_path / "fig" / "run.png").stat().st_size > 10_000


def test_cli_plot_reads_a_reproduce_style_csv(tmp_path):
    ctl, f = make()
    sim = pfcdob.simulate(ctl, f, pfcdob.Step(1.0), 1.0)
    path = sim.to_csv(tmp_path / "step_1_pfc_dob.csv")
    assert main(["plot", str(path)]) == 0
    assert Path(tmp_path / "step_1_pfc_dob_metrics.json").exists()
    assert main(["plot", str(tmp_path / "none.csv")]) == 2


def test_hold_then_safe_state_machine_alone():
    """The fault policy without a loop: hold the last valid command for hold_samples
    faulty samples in a row, then the safe command; a good sample resets the count."""
    from pfcdob.hw.faults import HoldThenSafe

    p = HoldThenSafe(hold_samples=2, safe_command=-0.1)
    assert p.fault(0, 0.0, "timeout") == (-0.1, "safe")  # no valid command yet
    assert p.stop_reason("timeout") == "fault: timeout (no valid sample yet), safe command applied"
    p = HoldThenSafe(hold_samples=2, safe_command=-0.1)
    p.valid(0.05)
    assert p.fault(1, 0.002, "nonfinite") == (0.05, "hold")
    assert p.fault(2, 0.004, "nonfinite") == (0.05, "hold")
    p.valid(0.07)  # a good sample in between resumes control and resets the run
    assert p.fault(4, 0.008, "stuck") == (0.07, "hold")
    assert p.fault(5, 0.010, "stuck") == (0.07, "hold")
    assert p.fault(6, 0.012, "stuck") == (-0.1, "safe")
    assert p.stop_reason("stuck") == "fault: stuck (held 2 samples), safe command applied"
    assert p.counts == {"nonfinite": 2, "stuck": 3}
    # one event at the start of each episode, and the safe sample
    assert [(e["k"], e["action"]) for e in p.events] == [(1, "hold"), (4, "hold"), (6, "safe")]


def test_plot_names_each_curve_and_marks_held_and_faulty_samples(tmp_path):
    """``pfcdob plot``: the force and the prediction under their own names (not both "run"),
    the held and faulty samples marked where the log's action and fault columns say."""
    from pfcdob.cli.plot import _flags
    from pfcdob.loop import ClosedLoopResult

    ctl, f = make()
    log = tmp_path / "run.csv"
    rec = Recorder(FaultInjector(VirtualBackend(f), [InjectedFault("timeout", 100, 3)]))
    res = rt.run_realtime(ctl, rec, 2.0, cfg(hold_samples=5), paced=False, log=log)
    actions = np.asarray(res.extra["action"])
    held, faulty = _flags(log, len(res.result))
    assert held.sum() == (actions == "hold").sum() == 3
    assert np.array_equal(faulty, np.asarray(res.extra["fault"]) != "")
    ax = ClosedLoopResult.from_csv(log, label="run").plot(signals=("r", "y", "prediction"))
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["desired value", "measured force (run)", "model prediction (run)"]
    assert main(["plot", str(log)]) == 0 and (tmp_path / "run.png").stat().st_size > 0


class Freezing(Recorder):
    """A backend whose reads freeze the (fake) clock for ``freeze`` s at given reads."""

    def __init__(self, backend, clock, freezes):
        super().__init__(backend)
        self.clock, self.freezes, self.reads = clock, dict(freezes), 0

    def read(self, timeout):
        self.clock.now += self.freezes.get(self.reads, 0.0)
        self.reads += 1
        return super().read(timeout)


def test_a_run_that_skips_periods_keeps_every_sample_it_ran_at_its_own_time(tmp_path):
    """A machine freeze makes the pacer skip missed periods; the result, the log, the
    report and the verdict all hold exactly the samples that ran, each at t = k ts (the
    result used to be cut to the first ``samples`` indices of the full grid: a skipped
    period showed as a NaN row and the run's last samples were lost)."""
    clk = FakeClock()
    ctl, finger = make()
    # 7.1 ms at sample 50: deadlines 51-53 pass, 53 runs late, 51 and 52 are skipped; 4.5 ms
    # at read 200 (sample 202, two having been skipped): 204 runs late, 203 is skipped (the
    # pacer's rule, tested above)
    be = Freezing(VirtualBackend(finger), clk, {50: 0.0071, 200: 0.0045})
    log = tmp_path / "run.csv"
    res = rt.run_realtime(ctl, be, pfcdob.Step(1.5), cfg(duration=1.0, spin=0.0), log=log,
                          clock=clk, sleep=clk.sleep)
    rep = res.report
    skipped = rep["timing"]["skipped"]
    assert skipped == 3 and rep["samples"] == 500 - skipped == len(res.result)
    k = np.round(res.result.t / 0.002).astype(int)
    assert k[0] == 0 and k[-1] == 499  # the run's last sample is kept
    assert sorted(set(range(500)) - set(k)) == [51, 52, 203]
    assert np.isfinite(res.result.y).all() and np.isfinite(res.result.u).all()
    assert len(res.extra["action"]) == len(res.result)
    assert rep["duration_s"] == pytest.approx(1.0)
    # the same samples as the log on disk, row for row
    logged = pfcdob.ClosedLoopResult.from_csv(log)
    np.testing.assert_array_equal(logged.t, res.result.t)
    np.testing.assert_array_equal(logged.y, res.result.y)
    np.testing.assert_array_equal(logged.u, res.result.u)
    # the virtual plant is stepped once per command written, so the samples run are a
    # simulation of the same controller (the step setpoint is the same at every k > 0)
    ctl2, finger2 = make()
    sim = pfcdob.simulate(ctl2, finger2, pfcdob.Step(1.5), len(res.result) * 0.002)
    np.testing.assert_array_equal(res.result.y, sim.y)
    assert rep["verdict"]["ok"], rep["verdict"]


def test_a_run_that_starts_loaded_has_one_verdict_in_the_report_and_in_plot(tmp_path, capsys):
    """The finger left at 2.7 N (u at rest there) runs to a 2 N setpoint: the run's verdict
    and ``pfcdob plot`` of its log give the same settling, overshoot and rise (one
    function, metrics.step_metrics), measured from where the force was: no 34 %
    'overshoot' of a step from 0."""
    from pfcdob.cli import main

    f0 = pfcdob.BalloonFinger(seed=0)
    f = pfcdob.BalloonFinger(seed=0, u_init=f0.equilibrium_input(2.7))
    ctl = pfcdob.PFCDOB(MODEL, 0.002, 0.1, u_min=f.u_min, u_max=f.u_max)
    log = tmp_path / "loaded.csv"
    res = rt.run_realtime(ctl, VirtualBackend(f), pfcdob.Step(2.0),
                          cfg(duration=3.0, start_input=f0.equilibrium_input(2.7)),
                          log=log, paced=False)
    v = res.report["verdict"]
    assert v["step"]["from"] == pytest.approx(2.7, abs=0.05) and v["step"]["to"] == 2.0
    assert main(["plot", str(log)]) == 0
    capsys.readouterr()
    m = json.loads((tmp_path / "loaded_metrics.json").read_text())
    assert m["settling_time"] == v["settling_time"] and m["overshoot_pct"] == v["overshoot_pct"]
    assert m["rise_time"] == v["rise_time"]
    assert v["overshoot_pct"] < 20  # of the 0.7 N step down (34 % was 0.69 N of 2 N)


@pytest.mark.parametrize("where", ["close", "write"])
def test_a_ctrl_c_while_the_run_concludes_never_cuts_the_report_out_of_the_log(tmp_path,
                                                                             where):
    """A SIGINT that lands while the run writes its safe command (``write`` after the loop)
    or closes its backend (``close``), as a second Ctrl-C or a supervisor's signal after a
    safe stop does: the log still ends with the report, then the interrupt is raised."""
    import threading

    if threading.current_thread() is not threading.main_thread():  # pragma: no cover
        pytest.skip("signals reach the main thread only")
    f = pfcdob.BalloonFinger(seed=0)

    class Late(VirtualBackend):
        done = False

        def write(self, u, safe=False):
            super().write(u, safe)
            if where == "write" and safe and not self.done:
                self.done = True
                os.kill(os.getpid(), signal.SIGINT)

        def close(self):
            if where == "close":
                os.kill(os.getpid(), signal.SIGINT)
            super().close()

    ctl = pfcdob.PFCDOB(MODEL, f.ts, 0.1, u_min=f.u_min, u_max=f.u_max)
    log = tmp_path / "run.csv"
    with pytest.raises(KeyboardInterrupt):
        rt.run_realtime(ctl, Late(f), pfcdob.Step(1.0), rt.RunConfig(
            ts=f.ts, duration=0.2, u_min=f.u_min, u_max=f.u_max), log=log, paced=False)
    last = log.read_text().splitlines()[-1]
    assert last.startswith("# report: "), last
    assert json.loads(last.removeprefix("# report: "))["stop_reason"] == "completed"


def test_the_calibration_counts_the_steps_cpu_not_a_busy_machine():
    """``run`` refuses a ``--ts`` under 4x the controller's p99 step cost. Timed on the wall
    clock, a preemption by a busy PC (milliseconds) was counted as the step's cost, and a
    loaded run refused --ts 2 ms at random (CI, beside two busy processes): the cost is
    CPU time. A step that sleeps 5 ms every 50th call (as a preemption takes the CPU) costs
    its CPU only; a step that burns 0.2 ms of CPU costs that.

    Bounds: a sleep of 50 ms in a batch of 10 steps adds 5 ms per step to the wall clock
    and only its system call's CPU to the thread's clock. On a virtual machine the host's
    steal while the thread is current counts as the thread's CPU, so the CPU bound is a
    tenth of the wall clock's addition (0.5 ms per step: 5 ms of CPU in one batch of a
    few microseconds' work), not the step's microsecond."""
    import time as _time

    from pfcdob.hw.pacing import calibrate

    class Preempted:
        n = 0

        def step(self, setpoint, y):
            self.n += 1
            if self.n % 50 == 0:
                _time.sleep(0.05)
            return 0.0

        def reset(self):
            pass

    class Busy(Preempted):
        def step(self, setpoint, y):
            t = _time.thread_time()
            while _time.thread_time() - t < 2e-4:
                pass
            return 0.0

    assert calibrate(Preempted())["step_p99"] < 5e-4
    assert calibrate(Busy(), n=20)["step_p50"] >= 2e-4
    # the premise: on the wall clock the sleeps are a p99 of milliseconds
    assert calibrate(Preempted(), clock=_time.perf_counter)["step_p99"] > 4e-3
