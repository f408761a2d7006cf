"""Sweeps: determinism with a seed, chunking/Dask invariance, agreement with simulate, bad input."""

import json
import math

import numpy as np
import pytest

import pfcdob
from pfcdob import batch, cli
from pfcdob.sweep import Design, SweepConfig, SweepRanges, draw_scenario, run_chunk, run_sweep

MODEL = (38.0, 0.42, 0.044)  # about what the nominal finger identifies to; fixed for speed


def _cfg(n=6, **kw):
    return SweepConfig(scenarios=n, duration=1.2, seed=7, model=MODEL, **kw)


def test_deterministic_and_independent_of_chunking():
    cfg = _cfg()
    a = run_sweep(cfg, chunk=6)
    b = run_sweep(cfg, chunk=4)
    c = run_sweep(SweepConfig(scenarios=6, duration=1.2, seed=8, model=MODEL), chunk=6)
    np.testing.assert_array_equal(a.metrics, b.metrics)
    np.testing.assert_array_equal(a.draws, b.draws)
    assert not np.array_equal(a.metrics, c.metrics)
    assert a.missing == []
    s = a.summary()
    assert s["timing"]["scenario_steps_per_second"] > 0
    assert set(s["designs"]) == {"pfc_t0.1", "pfc_dob_t0.1_c9.5493"}


def test_scenario_matches_single_loop_objects():
    """A sweep scenario is the same closed loop as simulate(PFCDOB, BalloonFinger)."""
    cfg = _cfg(2)
    res = run_chunk(cfg, 0, 2, parallel=False)
    sc = draw_scenario(cfg, 1)
    p = sc["params"]
    finger = pfcdob.BalloonFinger(p, seed=sc["noise_seed"])
    step_end, track_start = cfg.windows()
    for k, dob in enumerate((False, True)):
        ctl = pfcdob.PFCDOB(sc["model"], cfg.ts, 0.1, dob=dob, u_min=finger.u_min,
                            u_max=finger.u_max)
        r = pfcdob.simulate(ctl, finger, cfg.reference(), cfg.duration)
        k1 = int(round(step_end / cfg.ts))
        want = pfcdob.metrics.step_metrics(r.t[:k1], r.r[:k1], r.y[:k1], start="setpoint")
        got = dict(zip(batch.METRICS, res["metrics"][1, k], strict=True))
        for name in ("settling_time", "overshoot_pct", "iae", "rise_time"):
            v = want[name]
            assert (math.isnan(got[name]) and math.isnan(v)) or got[name] == pytest.approx(
                v, rel=1e-9, abs=1e-12), name
        tr = pfcdob.metrics.tracking_metrics(r.t, r.r, r.y, skip=track_start)
        assert got["max_error"] == pytest.approx(tr["max_error"], rel=1e-9, abs=1e-12)


def test_draws_within_ranges():
    rg = SweepRanges(delay=(0.012, 0.013), noise=(0.0, 0.0))
    cfg = _cfg(1, ranges=rg)
    for i in range(20):
        sc = draw_scenario(cfg, i)
        assert 0.012 <= sc["params"].transport_delay <= 0.013
        assert sc["params"].noise_std == 0.0
        assert 0.8 <= sc["draw"]["gain"] <= 1.25
        assert sc["model"].delay / cfg.ts == pytest.approx(round(sc["model"].delay / cfg.ts))


def test_bad_ranges_and_config():
    with pytest.raises(ValueError, match=r"delay.*min"):
        SweepRanges(delay=(0.02, 0.01))
    with pytest.raises(ValueError, match="time_constant"):
        SweepRanges(time_constant=(-1.0, 1.0))
    with pytest.raises(ValueError, match="noise"):
        SweepRanges(noise=(-0.1, 0.1))
    with pytest.raises(ValueError, match="scenarios"):
        SweepConfig(scenarios=0)
    with pytest.raises(ValueError, match="tclrt"):
        SweepConfig(designs=(Design("pfc", 0.001, 60.0),))


def test_cli_sweep_outputs(tmp_path, capsys):
    out = tmp_path / "o"
    rc = cli.main(["sweep", "--scenarios", "3", "--duration", "1.2", "--out", str(out),
                   "--json", "--no-progress"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "sweep.json").read_text())
    assert printed["designs"] == saved["designs"]
    assert saved["timing"]["scenario_steps_per_second"] > 0
    rows = (out / "scenarios.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 2 and rows[0].startswith("scenario,design,kind")
    assert (out / "distributions.png").stat().st_size > 1000


def test_cli_grid(tmp_path, capsys):
    out = tmp_path / "g"
    rc = cli.main(["sweep", "--scenarios", "2", "--duration", "1.2", "--grid", "--tclrt-values",
                   "0.02,0.1", "--cutoff-values", "30,60", "--out", str(out), "--no-progress"])
    assert rc == 0
    g = json.loads((out / "sweep.json").read_text())["grid"]
    assert g["tclrt"] == [0.02, 0.1] and len(g["pfc_dob"]) == 2 and len(g["pfc_dob"][0]) == 2
    assert "smallest_tclrt_without_oscillation" in g
    assert (out / "grid.png").stat().st_size > 1000


@pytest.mark.parametrize("argv, text", [
    (["--scenarios", "0"], "--scenarios"),
    (["--duration", "-1"], "--duration"),
    (["--range", "delay=0.03:0.01"], "delay"),
    (["--range", "time_constant=-1:1"], "time_constant"),
    (["--range", "bogus=1:2"], "bogus"),
    (["--range", "delay"], "NAME=MIN:MAX"),
    (["--grid", "--tclrt-values", "a,b"], "--tclrt-values"),
    (["--workers", "0"], "--workers"),
])
def test_cli_bad_input(argv, text, capsys):
    assert cli.main(["sweep", "--duration", "1.2", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1


def test_unreachable_scheduler_fails_fast(capsys):
    pytest.importorskip("dask.distributed")
    rc = cli.main(["sweep", "--scenarios", "2", "--duration", "1.2", "--no-progress",
                   "--scheduler", "tcp://127.0.0.1:1", "--timeout", "2"])
    assert rc == 2
    assert "cannot reach Dask scheduler" in capsys.readouterr().err


@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                       protocol="tcp", host="127.0.0.1", scheduler_port=0,
                                       dashboard_address=None)
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


def test_dask_identical_to_local(dask_client):
    cfg = _cfg(5)
    local = run_sweep(cfg, chunk=5)
    remote = run_sweep(cfg, chunk=2, client=dask_client)
    np.testing.assert_array_equal(local.metrics, remote.metrics)
    assert remote.missing == []


def test_failed_chunk_is_reported_not_dropped(dask_client, monkeypatch):
    """A chunk that keeps failing (as if its worker died every time) is listed as missing."""
    import pfcdob.sweep as sweep_mod

    real = sweep_mod.run_chunk

    def flaky(cfg, a, b, parallel=True):
        if a == 2:
            raise RuntimeError("worker died")
        return real(cfg, a, b, parallel)

    monkeypatch.setattr(sweep_mod, "run_chunk", flaky)
    res = sweep_mod.run_sweep(_cfg(5), chunk=2, client=dask_client, retries=1)
    assert res.missing == [2, 3]
    assert np.all(np.isnan(res.metrics[2:4]))
    assert np.all(np.isfinite(res.metrics[:2, :, batch.M_IAE]))


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.2, 1.5])
def test_ctrl_c_on_a_local_dask_sweep_is_one_line_and_130(tmp_path, delay, machine_load):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    pytest.importorskip("dask.distributed")
    script = Path(sys.executable).with_name("pfcdob")
    if not script.exists():  # pragma: no cover
        pytest.skip("no pfcdob console script next to the interpreter")
    from _proc import not_import_time, start_when_imported

    # its own process group, signalled as a terminal's Ctrl-C is: every process in it; the
    # delay counts from a worker's first task (its import of pfcdob.sweep, reported by
    # Python's import-time report), not from the spawn: a Ctrl-C while the local cluster
    # starts is ignored (its workers must inherit an ignored SIGINT) and so lost, a known
    # limit (docs/performance.md), not what this test is about
    # one worker: the local cluster's path whatever their number, for one process less
    p = start_when_imported(["sweep", "--scenarios", "200000", "--workers", "1",
                             "--no-progress"], ready=("pfcdob.sweep", 2),
                            stdout=subprocess.DEVNULL, cwd=tmp_path, start_new_session=True)
    time.sleep(delay)
    os.killpg(p.pid, signal.SIGINT)
    rc, err = p.finish(timeout=120)
    assert rc == 130, err
    assert not_import_time(err) == ["pfcdob sweep: interrupted"], err


# -- honest summaries -----------------------------------------------------------------
def test_settled_summary_counts_runs_that_never_settled_by_hand():
    from pfcdob.sweep import settled_summary

    s = settled_summary(np.array([0.3, np.nan, 0.5, 0.4, np.nan]), 10.0)
    assert s["settled_fraction"] == 0.6
    assert s["median_all"] == 0.5  # sorted 0.3, 0.4, 0.5, >10, >10: the middle one
    worse = settled_summary(np.array([0.3, np.nan, np.nan]), 5.0)
    assert worse["median_all"] is None and worse["median_all_text"] == "> 5 s"
    assert settled_summary(np.array([]), 5.0)["settled_fraction"] is None


def test_the_judging_window_is_the_last_two_seconds_whatever_the_duration():
    ts = 0.002
    for duration in (5.0, 10.0, 30.0):
        r = np.full(int(duration / ts), 2.0)
        w = batch.metric_windows(r, ts, None, 0.0, None)
        assert w[-1] == r.size - int(round(batch.JUDGE_WINDOW / ts))
    short = batch.metric_windows(np.full(1000, 2.0), ts, None, 0.0, None)  # 2 s
    assert short[-1] == 500  # the last half


def test_a_sustained_oscillation_is_oscillating_at_every_duration():
    f = pfcdob.BalloonFinger(seed=0)
    # the model misses the finger's dead time: a limit cycle
    ctl = pfcdob.PFCDOB(pfcdob.FOPDT(52.8, 0.385, 0.0), 0.002, 0.02, dob=False,
                        u_min=f.u_min, u_max=f.u_max)
    spec = batch.FingerSpec.from_params(f.params, seed=0)
    verdicts = []
    for duration in (5.0, 10.0, 20.0):
        res = batch.run_batch([ctl], [spec], pfcdob.Step(2.0), duration)
        verdicts.append((res.column("unstable")[0], res.column("oscillating")[0]))
    assert verdicts == [(0.0, 1.0)] * 3


def test_cli_table_shows_the_settled_fraction_and_the_default_grid_spans_the_tune_range(
        capsys):
    assert cli.main(["sweep", "--scenarios", "4", "--duration", "3", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "settled" in out.splitlines()[1] and "%" in out.splitlines()[2]
    import argparse

    from pfcdob.cli.sweep import register

    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    args = p.parse_args(["sweep"])
    cuts = [float(v) for v in args.cutoff_values.split(",")]
    assert cuts[0] == 0.5 and cuts[-1] == 60.0
    ratios = np.diff(np.log(cuts))
    assert np.all(ratios > 0) and ratios.max() < 1.0  # log-spaced, no gap wider than e
