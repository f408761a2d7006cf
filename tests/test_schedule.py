"""PFC+DOB scheduled over a ModelMap: a flat map is the plain controller, a level is
that level's design, the schedule is bumpless, and what does not support it says so."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import pfcdob
from pfcdob import _kernels as kernels

TS = 0.002
A = pfcdob.FOPDT(56.0, 0.42, 0.066)
B = pfcdob.FOPDT(44.6, 0.38, 0.066)
C = pfcdob.FOPDT(40.0, 0.36, 0.066)
MAP = pfcdob.ModelMap([1.0, 2.0, 3.0], [A, B, C])
KW = dict(cutoff_hz=2.0, u_min=-0.41, u_max=0.18)


def _run(ctl, ref, duration=4.0, noise=None):
    f = pfcdob.BalloonFinger(seed=0) if noise is None else pfcdob.BalloonFinger(
        pfcdob.FingerParams(noise_std=noise), seed=0)
    return pfcdob.simulate(ctl, f, ref, duration)


@pytest.mark.parametrize("dob", [True, False])
def test_a_flat_map_is_the_plain_controller(dob):
    plain = pfcdob.PFCDOB(A, TS, 0.1, dob=dob, **KW)
    for mm in (pfcdob.ModelMap.flat(A), pfcdob.ModelMap([1.0, 3.0], [A, A])):
        ctl = pfcdob.PFCDOB(mm, TS, 0.1, dob=dob, **KW)
        for ref in (pfcdob.Step(2.0), pfcdob.Sinusoid(2.0, 1.0, 0.5)):
            a, b = _run(ctl, ref), _run(plain, ref)
            np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12)
            np.testing.assert_allclose(a.d_hat, b.d_hat, rtol=0, atol=1e-12)


@pytest.mark.parametrize("level", [0, 1, 2])
def test_at_a_level_the_schedule_is_that_levels_design(level):
    """With the setpoint held at a level's force the interpolation gives that level's row
    exactly: the run equals the plain controller designed on the level's model."""
    force = MAP.forces[level]
    ctl = pfcdob.PFCDOB(MAP, TS, 0.1, **KW)
    plain = pfcdob.PFCDOB(MAP.models[level], TS, 0.1, **KW)
    a, b = _run(ctl, pfcdob.Step(force)), _run(plain, pfcdob.Step(force))
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12)
    assert ctl.at(force).kernel_vectors()[1] == pytest.approx(plain.kernel_vectors()[1])


def test_the_schedule_is_bumpless():
    """Scheduled on the measurement, on a noise-free finger along a setpoint ramp through
    every level: each sample's input differs from the input the controller frozen at
    the previous sample's operating point gives from the same state by at most
    0.05 MPa per N the operating point moved (the state carries over; only the
    coefficients move, continuously). Switching to the nearest level instead jumps by
    more than 1e-3 MPa at a crossing, where the operating point moves by about 1e-3 N."""
    ctl = pfcdob.PFCDOB(MAP, TS, 0.1, schedule="measurement", **KW)
    finger = pfcdob.BalloonFinger(pfcdob.FingerParams(noise_std=0.0), seed=0)
    n = 3000
    ref = np.linspace(0.8, 3.2, n)
    impl = ctl._impl
    ctl.reset()
    y = finger.reset() or finger.output
    v_prev, worst, nearest_jump = y, 0.0, 0.0
    p_prev = np.empty_like(impl.params)
    p_near = np.empty_like(impl.params)
    for k in range(n):
        kernels.schedule_params(impl.table, impl.grid, v_prev, p_prev)
        s_before = impl.s.copy()
        u = ctl.step(ref[k], y)
        u_frozen = kernels.pfcdob1_core(s_before.copy(), p_prev, ref[k], y,
                                        kernels.NO_PREVIEW)[0]
        if k > 0 and y != v_prev:
            worst = max(worst, abs(u - u_frozen) / abs(y - v_prev))
        i = int(np.argmin(np.abs(np.asarray(MAP.forces) - y)))
        kernels.schedule_params(impl.table, impl.grid, MAP.forces[i], p_near)
        u_near = kernels.pfcdob1_core(s_before.copy(), p_near, ref[k], y,
                                      kernels.NO_PREVIEW)[0]
        nearest_jump = max(nearest_jump, abs(u_near - u_frozen))
        v_prev = y
        y = finger.step(u)
    print(f"bumpless: |u - u_frozen| <= {worst:.3g} MPa per N the operating point moved; "
          f"nearest-level switching jumps up to {nearest_jump:.3g} MPa")
    assert worst < 0.05  # MPa per N: continuous in the operating point
    assert nearest_jump > 1e-3  # the test can tell a bump from none


def test_a_bumpless_start_on_the_map():
    ctl = pfcdob.PFCDOB(MAP, TS, 0.1, **KW)
    u0 = 0.05
    y0 = 2.4
    ctl.reset(u0=u0, y0=y0)
    # between table rows the observer's static gain is 1 to about 1e-6 (the rows are
    # designs 1/32 of a level apart, interpolated linearly)
    assert ctl.step(y0, y0) == pytest.approx(u0, abs=1e-6)


def test_what_does_not_schedule_says_so():
    ctl = pfcdob.PFCDOB(MAP, TS, 0.1, **KW)
    with pytest.raises(ValueError, match="at an operating point"):
        ctl.to_lti()
    with pytest.raises(ValueError, match="schedule must be"):
        pfcdob.PFCDOB(MAP, TS, 0.1, schedule="time")
    with pytest.raises(ValueError, match="first-order"):
        pfcdob.PFCDOB(MAP, TS, 0.1, error_degree=1)
    assert copy.copy(ctl).model_map == MAP


def test_run_takes_a_map_file_and_schedules_over_it(tmp_path, capsys):
    """``pfcdob run --model MAP.toml``: the map from the file, scheduled; the log says so."""
    import json

    from pfcdob.cli import main
    from pfcdob.modelio import save_model_map

    save_model_map(tmp_path / "map.toml", MAP)
    log = tmp_path / "run.csv"
    assert main(["run", "--plant", "virtual", "--model", str(tmp_path / "map.toml"),
                 "--schedule", "measurement", "--duration", "1.5", "--cutoff-hz", "2",
                 "--log", str(log), "--no-status", "--quiet"]) == 0
    head = next(line for line in log.read_text().splitlines() if line.startswith("# model: "))
    model = json.loads(head.removeprefix("# model: "))
    assert model["schedule"] == "measurement"
    assert model["map"]["forces"] == list(MAP.forces)
    report = json.loads(log.read_text().splitlines()[-1].removeprefix("# report: "))
    assert report["stop_reason"] == "completed" and report["verdict"]["ok"]


@pytest.mark.parametrize("schedule", ["setpoint", "measurement"])
def test_the_batch_engine_runs_the_schedule_as_simulate_does(schedule):
    """Scheduled and plain controllers in one batch: each equals simulate() exactly."""
    from pfcdob.batch import run_batch

    ctls = [pfcdob.PFCDOB(MAP, TS, 0.1, schedule=schedule, **KW), pfcdob.PFCDOB(A, TS, 0.1, **KW),
            pfcdob.PFCDOB(MAP, TS, 0.1, dob=False, schedule=schedule, **KW)]
    finger = pfcdob.BalloonFinger(seed=3)
    for ref, preview in ((pfcdob.Step(2.5), False), (pfcdob.Sinusoid(2.0, 1.0, 0.5), True)):
        b = run_batch(ctls, finger, ref, 3.0, record=True, parallel=False, preview=preview)
        for i, c in enumerate(ctls):
            sim = pfcdob.simulate(c, finger, ref, 3.0, preview=preview)
            np.testing.assert_array_equal(b.u[i], sim.u)
            np.testing.assert_array_equal(b.y[i], sim.y)


def test_the_table_is_each_forces_own_design_with_this_controllers_limits():
    """The cached table (built once per design, limits set per controller) equals the
    designs at the grid's forces made afresh with each controller's own limits."""
    for kw in (dict(cutoff_hz=2.0, u_min=-0.41, u_max=0.18),
               dict(cutoff_hz=2.0, u_min=-0.3, u_max=0.25, rate_limit=5.0)):
        ctl = pfcdob.PFCDOB(MAP, TS, 0.1, **kw)
        impl = ctl._impl
        for i, f in enumerate(impl.grid):
            np.testing.assert_array_equal(impl.table[i], ctl.at(f).kernel_vectors()[1])


# -- design files holding a map -----------------------------------------------------------


def test_a_design_file_holds_a_map_and_its_schedule(tmp_path):
    """save_design / load_design round trip; the controller it builds is the scheduled one."""
    from pfcdob.modelio import Design, ModelFileError, load_design, save_design

    d = Design(MAP, tclrt=0.1, cutoff_hz=2.0, u_min=-0.41, u_max=0.18, schedule="measurement")
    assert d.scheduled and "model map of 3 levels at 1, 2, 3 N" in d.describe()
    save_design(tmp_path / "d.toml", d)
    text = (tmp_path / "d.toml").read_text()
    assert text.count("[[level]]") == 3 and "[model]" not in text
    back = load_design(tmp_path / "d.toml")
    assert back == d
    ctl, ref = back.controller(), pfcdob.PFCDOB(MAP, TS, 0.1, schedule="measurement", **KW)
    finger = pfcdob.BalloonFinger(seed=1)
    np.testing.assert_array_equal(pfcdob.simulate(ctl, finger, pfcdob.Step(2.5), 2.0).u,
                                  pfcdob.simulate(ref, finger, pfcdob.Step(2.5), 2.0).u)
    # a single-model design has no schedule
    plain = Design(A, cutoff_hz=2.0)
    save_design(tmp_path / "p.toml", plain)
    assert "schedule" not in (tmp_path / "p.toml").read_text()
    for edit, message in (
            (lambda s: s.replace('"measurement"', '"time"'), "design.schedule: must be"),
            (lambda s: s.replace("[design]", "[model]\ntype = \"FOPDT\"\ngain = 1.0\n"
                                 "time_constant = 1.0\ndelay = 0.0\n\n[design]"),
             "either a .model. table or a map's"),
            (lambda s: s.replace("force = 2.0", "force = 0.5"), "level: "),
    ):
        (tmp_path / "bad.toml").write_text(edit(text))
        with pytest.raises(ModelFileError, match=message):
            load_design(tmp_path / "bad.toml")
    (tmp_path / "bad.toml").write_text((tmp_path / "p.toml").read_text().replace(
        "[design]", '[design]\nschedule = "setpoint"'))
    with pytest.raises(ModelFileError, match=r"design\.schedule: only with a model map"):
        load_design(tmp_path / "bad.toml")


def test_run_design_with_a_map_runs_the_scheduled_controller(tmp_path):
    """``pfcdob run --design`` of a scheduled design: the map and its schedule, in the log."""
    import json

    from pfcdob.cli import main
    from pfcdob.modelio import Design, save_design

    save_design(tmp_path / "d.toml", Design(MAP, tclrt=0.1, cutoff_hz=2.0, u_min=-0.41,
                                            u_max=0.18, rate_limit=4.0,
                                            schedule="measurement"))
    log = tmp_path / "run.csv"
    assert main(["run", "--plant", "virtual", "--design", str(tmp_path / "d.toml"),
                 "--duration", "1.5", "--log", str(log), "--no-status", "--quiet"]) == 0
    lines = log.read_text().splitlines()
    model = json.loads(next(ln for ln in lines if ln.startswith("# model: "))
                       .removeprefix("# model: "))
    assert model["schedule"] == "measurement" and model["map"]["forces"] == list(MAP.forces)
    assert model["source"] == f"design file {tmp_path / 'd.toml'}"
    report = json.loads(lines[-1].removeprefix("# report: "))
    assert report["stop_reason"] == "completed" and report["verdict"]["ok"]
    # the design's rate limit holds: 4 MPa/s is 0.008 MPa per sample
    import csv

    rows = [r for r in csv.DictReader(ln for ln in lines if not ln.startswith("#"))]
    u = np.array([float(r["u"]) for r in rows if r["u"] not in ("", "nan")])
    assert np.max(np.abs(np.diff(u))) <= 0.008 + 1e-12


@pytest.mark.slow
def test_analyze_freezes_a_scheduled_design_at_each_force(tmp_path, capsys):
    """``pfcdob analyze --design`` of a map: the margins of ``ctl.at(force)`` at each force."""
    import json

    from pfcdob.analysis import loop
    from pfcdob.cli import main
    from pfcdob.modelio import Design, save_design

    save_design(tmp_path / "d.toml", Design(MAP, tclrt=0.1, cutoff_hz=2.0))
    out = tmp_path / "a"
    assert main(["analyze", "--design", str(tmp_path / "d.toml"), "--force", "1,2.5",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "analysis.json").read_text())
    assert summary["design"]["model"]["forces"] == list(MAP.forces)
    assert "frozen" in summary["design"]["scheduled"]
    finger = pfcdob.BalloonFinger(seed=0)
    for f in (1.0, 2.5):
        want = loop(pfcdob.PFCDOB(MAP, TS, 0.1, cutoff_hz=2.0).at(f), finger.linearize(f))
        got = summary["designs"]["pfc_dob"][f"{f:g}"]
        assert got["phase_margin_deg"] == pytest.approx(want.phase_margin_deg, rel=1e-9)
    assert "Model map of 3 levels" in (out / "analysis.html").read_text()


def test_the_studio_refuses_a_scheduled_design_in_one_line(tmp_path, capsys):
    from pfcdob.cli import main
    from pfcdob.modelio import Design, save_design

    save_design(tmp_path / "d.toml", Design(MAP, cutoff_hz=2.0))
    assert main(["studio", "--design", str(tmp_path / "d.toml"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "scheduled over a model map" in err and err.count("\n") == 1


def test_run_refuses_schedule_with_design_and_a_single_model_design_reads_back_equal(
        tmp_path, capsys):
    from pfcdob.cli import main
    from pfcdob.modelio import Design, load_design, save_design

    save_design(tmp_path / "d.toml", Design(MAP, cutoff_hz=2.0))
    assert main(["run", "--design", str(tmp_path / "d.toml"), "--schedule", "measurement",
                 "--duration", "0.2", "--log", str(tmp_path / "r.csv"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--schedule: no effect with --design" in err and err.count("\n") == 1
    assert not (tmp_path / "r.csv").exists()
    one = Design(A, cutoff_hz=2.0, schedule="measurement")  # nothing to schedule
    save_design(tmp_path / "one.toml", one)
    assert load_design(tmp_path / "one.toml") == one and one.schedule == "setpoint"
