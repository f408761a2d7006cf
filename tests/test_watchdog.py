"""The run's watchdog and verdict (pfcdob.hw.watchdog), alone and in pfcdob run."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pfcdob
from pfcdob.cli import main
from pfcdob.hw import runner as rt
from pfcdob.hw.backends import VirtualBackend
from pfcdob.hw.watchdog import Watchdog, WatchdogConfig, verdict
from pfcdob.metrics import oscillation, settling_time

TS = 0.002


def _feed(r, y, held=None, config=None):
    w = Watchdog(TS, config)
    held = np.zeros(len(r), dtype=bool) if held is None else held
    for k, (rk, yk, hk) in enumerate(zip(r, y, held, strict=True)):
        w.update(k, float(rk), float(yk), bool(hk))
    return w.events


def _t(seconds):
    return np.arange(int(round(seconds / TS))) * TS


def test_a_settled_noisy_loop_and_a_lagging_sinusoid_are_quiet():
    t = _t(8.0)
    rng = np.random.default_rng(0)
    r = np.full_like(t, 2.0)
    y = 2.0 * (1 - np.exp(-t / 0.1)) + rng.normal(0, 0.02, len(t))
    assert _feed(r, y) == []
    rs = 2.0 + np.sin(2 * np.pi * 0.5 * t)
    ys = 2.0 + 0.9 * np.sin(2 * np.pi * 0.5 * (t - 0.05)) + rng.normal(0, 0.02, len(t))
    assert _feed(rs, ys) == []


def test_a_limit_cycle_trips_oscillation_and_tracking_after_the_grace():
    t = _t(6.0)
    r = np.full_like(t, 2.0)
    y = 2.0 + 1.1 * np.sin(2 * np.pi * 1.7 * t)  # the limit cycle of the issue
    events = _feed(r, y)
    kinds = {e.kind for e in events}
    assert kinds == {"oscillation", "tracking"}
    assert all(2.0 <= e.t <= 2.0 + 0.01 for e in events)  # at the end of the grace
    tracking = next(e for e in events if e.kind == "tracking")
    k = int(round(tracking.t / TS))
    rms = float(np.sqrt(np.mean((r - y)[k - int(1.0 / TS) + 1:k + 1] ** 2)))
    assert f"{rms:.3g} N" in tracking.message  # the window's RMS, computed independently


@pytest.mark.parametrize("factor, trips", [(1.02, True), (0.98, False)])
def test_the_tracking_threshold_is_max_of_abs_and_rel(factor, trips):
    t = _t(4.0)
    r = np.full_like(t, 3.0)  # threshold max(0.2, 0.2 * 3) = 0.6 N
    y = r - 0.6 * factor
    assert bool(_feed(r, y)) == trips


def test_an_inverted_loop_trips_tracking_once_and_rearms_after_recovery():
    t = _t(9.0)
    r = np.full_like(t, 2.0)
    y = np.where((t > 1.0) & (t < 4.0), -0.5, 2.0)
    y = np.where(t > 6.0, 0.0, y)
    events = _feed(r, y)
    assert [e.kind for e in events] == ["tracking", "tracking"]
    assert 2.0 <= events[0].t < 2.1 and 6.0 < events[1].t < 7.1


def test_held_samples_beyond_the_fraction_trip():
    t = _t(3.0)
    r = np.full_like(t, 1.0)
    held = (np.arange(len(t)) % 4 == 0) & (t > 1.0)  # 25 % held after 1 s
    events = _feed(r, r.copy(), held)
    assert [e.kind for e in events] == ["held"]
    k = int(round(events[0].t / TS))
    assert held[k - 499:k + 1].mean() > 0.2 >= held[k - 500:k].mean()  # the first crossing
    assert _feed(r, r.copy(), (np.arange(len(t)) % 10 == 0)) == []  # 10 %: below 20 %


def test_watchdog_config_refuses_bad_values():
    for kw in ({"window": 0.0}, {"held_fraction": 0.0}, {"grace": -1.0},
               {"min_reversals": 0}, {"abs_tol": math.nan}):
        with pytest.raises(ValueError, match="watchdog"):
            WatchdogConfig(**kw)


def test_verdict_of_the_last_step_is_the_metrics_of_it():
    t = _t(4.0)
    r = np.where(t >= 1.0, 2.0, 0.0)
    good = np.where(t >= 1.0, 2.0 * (1 - np.exp(-(t - 1.0) / 0.1)), 0.0)
    bad = np.where(t >= 1.0, 2.0 - 1.0 * np.exp(-(t - 1.0) / 3.0) * np.cos(9 * (t - 1.0)),
                   0.0)
    for y, ok in ((good, True), (bad, False)):
        v = verdict(t, r, y, np.zeros(len(t), bool), [])
        seg = t >= 1.0
        tt, rr, yy = t[seg] - 1.0, r[seg], y[seg]
        st = settling_time(np.r_[-1e-9, tt], np.r_[0.0, rr], np.r_[0.0, yy])
        osc = oscillation(np.r_[-1e-9, tt], np.r_[0.0, rr], np.r_[0.0, yy])
        assert v["ok"] == ok and v["oscillating"] == osc.oscillatory
        assert v["settled"] == math.isfinite(st)
        if ok:
            assert v["settling_time"] == pytest.approx(st)
    short = verdict(t[:600], r[:600], good[:600], np.zeros(600, bool), [])
    assert short["settled"] is None and short["ok"]  # 0.2 s after the step: not judged
    held = verdict(t, r, good, np.arange(len(t)) % 5 == 0, [])
    assert not held["ok"] and "held" in held["reasons"][0]


# -- in the runner and on the command line --------------------------------------------
MODEL = pfcdob.FOPDT(52.8, 0.385, 0.068)


def _run(model, duration=5.0, **kw):
    f = pfcdob.BalloonFinger(seed=0)
    ctl = pfcdob.PFCDOB(model, TS, kw.pop("tclrt", 0.1), dob=kw.pop("dob", True),
                        cutoff_hz=3.0, u_min=f.u_min, u_max=f.u_max)
    cfg = rt.RunConfig(ts=TS, duration=duration, u_min=f.u_min, u_max=f.u_max, **kw)
    seen = []
    res = rt.run_realtime(ctl, VirtualBackend(f), 2.0, cfg, paced=False,
                          on_watchdog=seen.append)
    return res, seen


def test_the_runner_trips_on_an_inverted_model_and_an_oscillating_design():
    good, seen = _run(MODEL)
    assert seen == [] and good.report["verdict"]["ok"]
    inverted, seen = _run(pfcdob.FOPDT(-52.8, 0.385, 0.068))
    assert [e.kind for e in seen] == ["tracking"] and not inverted.report["verdict"]["ok"]
    osc, seen = _run(pfcdob.FOPDT(52.8, 0.385, 0.0), tclrt=0.02, dob=False)
    assert "oscillation" in {e.kind for e in seen}
    assert osc.report["verdict"]["oscillating"]
    safe, seen = _run(pfcdob.FOPDT(-52.8, 0.385, 0.068), on_loss="safe")
    assert safe.report["stop_reason"].startswith("watchdog: tracking lost")
    assert safe.report["samples"] == pytest.approx(2.0 / TS, abs=2)
    assert safe.report["safe_command_written"]


@pytest.mark.slow
def test_cli_verdict_sets_the_exit_status(tmp_path, capsys):
    base = ["run", "--plant", "virtual", "--duration", "3", "--no-baseline", "--quiet",
            "--no-status"]
    # a good design: the exit status is the verdict's (ok on a machine that keeps time; a
    # paced run on a machine too busy to keep its periods may fail it, and says so)
    rc = main([*base, "--log", str(tmp_path / "a.csv")])
    out = capsys.readouterr().out
    assert rc in (0, 1) and ("verdict: ok" in out) == (rc == 0)
    assert ("verdict: failed (" in out) == (rc == 1)
    # an inverted model fails whatever the load: the watchdog sees tracking lost
    assert main([*base, "--log", str(tmp_path / "b.csv"), "--gain", "-52.8",
                 "--time-constant", "0.385", "--delay", "0.068"]) == 1
    cap = capsys.readouterr()
    # judged at the first sample run after the 2 s grace: 2.000 s, or later when a busy
    # machine skipped that period (a loaded proof run judged at 2.004 s)
    from pfcdob.loop import ClosedLoopResult

    t = ClosedLoopResult.from_csv(tmp_path / "b.csv").t
    first = float(t[t >= 2.0 - 1e-9][0])
    assert f"WATCHDOG t={first:.3f} s: tracking lost" in cap.err, cap.err
    assert "verdict: failed (" in cap.out


def test_the_status_callback_runs_beside_a_paced_loop():
    f = pfcdob.BalloonFinger(seed=0)
    ctl = pfcdob.PFCDOB(MODEL, TS, 0.1, u_min=f.u_min, u_max=f.u_max)
    calls = []
    res = rt.run_realtime(ctl, VirtualBackend(f), 2.0, rt.RunConfig(
        ts=TS, duration=1.5, u_min=f.u_min, u_max=f.u_max), status=lambda *a: calls.append(a),
        status_interval=0.25)
    assert res.report["stop_reason"] == "completed"
    assert len(calls) >= 2  # every 0.25 s over 1.5 s: about 6
    t, r, y, _u, e, _misses, held = calls[-1]
    assert 0 < t <= 1.5 and r == 2.0 and e == pytest.approx(r - y) and held == 0


def test_the_runner_starts_bumpless_at_the_start_input():
    """The plant held at u0 near 2 N: the first 50 commands stay near u0 when bumpless."""
    first = {}
    for bumpless in (True, False):
        f = pfcdob.BalloonFinger(seed=0)
        u0 = 2.0 / 52.8
        for _ in range(int(4.0 / TS)):
            y = f.step(u0)
        ctl = pfcdob.PFCDOB(MODEL, TS, 0.1, cutoff_hz=3.0, u_min=f.u_min, u_max=f.u_max)
        cfg = rt.RunConfig(ts=TS, duration=0.2, u_min=f.u_min, u_max=f.u_max,
                           start_input=u0, bumpless=bumpless)
        res = rt.run_realtime(ctl, VirtualBackend(f), float(y), cfg, paced=False)
        first[bumpless] = float(np.max(np.abs(res.result.u[:50] - u0)))
        assert (res.report["start"] is not None) == bumpless
    assert first[True] < 0.01 < first[False]


def test_a_skipped_deadline_does_not_leave_an_old_sample_in_the_window():
    """The pacer skips missed deadlines (k jumps): the slot's old sample must leave the sums."""
    w = Watchdog(TS)
    w.update(0, 5.0, 0.0, False)  # e^2 = 25 in slot 0
    w.update(w.n, 0.0, 0.0, True)  # the same slot, a window later (k skipped ahead)
    assert w.sum_e2 == pytest.approx(float(np.sum(w.e2))) == 0.0
    assert w.n_held == int(np.sum(w.held)) == 1


def test_the_setpoint_scale_is_the_window_maximum():
    """The monotonic queue's head against numpy's max over the same window (brute force)."""
    rng = np.random.default_rng(4)
    w = Watchdog(TS, WatchdogConfig(window=0.05))  # 25 samples
    r = rng.uniform(0, 5, 400)
    for k, rk in enumerate(r):
        w.update(k, float(rk), float(rk), False)
        assert w.r_max[0][1] == np.max(np.abs(r[max(0, k - w.n + 1):k + 1]))
