"""Staircase identification and the model map (pfcdob.staircase, pfcdob.ModelMap):
a synthetic plant with a known K(F), T(F) and L recovered within 5 %, bad levels
refused in one line, the map's interpolation, the CLI's JSON and map file."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

import pfcdob
from _unread import assert_refused_as_unread
from pfcdob.identify import IdentificationError
from pfcdob.staircase import check_levels, identify_staircase, staircase_test

TS = 0.002
DELAY = 0.05


def g(u):
    """The synthetic plant's static map (N from MPa): it flattens, as a balloon's does."""
    return 60.0 * u - 100.0 * u * u


def tau(y):
    """Its time constant grows with the force."""
    return 0.3 + 0.03 * y


class SyntheticPlant:
    """y' = (g(u(t - L)) - y) / tau(y), integrated with 10 substeps a sample."""

    def __init__(self):
        self.ts, self.u_min, self.u_max = TS, 0.0, 0.1
        self.reset()

    def reset(self):
        self.y = 0.0
        self.line = [0.0] * int(round(DELAY / TS))
        self.output = 0.0

    def step(self, u):
        self.line.append(u)
        ud = self.line.pop(0)
        for _ in range(10):
            self.y += TS / 10 * (g(ud) - self.y) / tau(self.y)
        self.output = self.y
        return self.y


LEVELS = (0.02, 0.04, 0.06, 0.08)


def test_the_staircase_recovers_a_known_map_within_5_percent():
    d = staircase_test(SyntheticPlant(), LEVELS, hold=3.0)
    res = identify_staircase(d.t, d.u, d.y)
    assert len(res.levels) == 2 * len(LEVELS)
    for lv in res.levels:
        k_true = (g(lv.u) - g(lv.u_from)) / (lv.u - lv.u_from)  # the step's secant gain
        assert lv.force_from == pytest.approx(g(lv.u_from), abs=3e-3)  # settled to e^-6
        assert lv.force_to == pytest.approx(g(lv.u), abs=3e-3)
        assert lv.model.gain == pytest.approx(k_true, rel=0.05)
        assert lv.model.time_constant == pytest.approx(tau(lv.force), rel=0.05)
        # a time constant that moves with the force during the step skews its shape,
        # which one step's dead time absorbs (shorter going up, longer coming down) ...
        assert lv.model.delay == pytest.approx(DELAY, abs=2 * TS)
    mm = res.model_map()
    assert len(mm.forces) == len(LEVELS)
    for f, m in zip(mm.forces, mm.models, strict=True):
        u = np.interp(f, [g(v) for v in np.linspace(0, 0.1, 1001)], np.linspace(0, 0.1, 1001))
        assert m.gain == pytest.approx(60.0 - 200.0 * u, rel=0.05)  # g'(u) at the force
        assert m.time_constant == pytest.approx(tau(f), rel=0.05)
        assert m.delay == pytest.approx(DELAY, rel=0.05)  # ... and up and down cancel
    assert all(abs(h["force_difference"]) < 3e-3 for h in res.hysteresis())  # none here


def test_the_finger_shows_its_friction_as_hysteresis():
    d = staircase_test(pfcdob.BalloonFinger(seed=0), LEVELS, hold=3.0)
    res = identify_staircase(d.t, d.u, d.y)
    hyst = res.hysteresis()
    assert len(hyst) == len(LEVELS)  # every up step has its down step
    # coming down, the force stays above where it was going up (friction); at the top
    # level both are the same hold
    assert all(h["force_difference"] > 0.05 for h in hyst[:-1])
    assert hyst[-1]["force_difference"] == 0.0
    assert res.warnings == []


@pytest.mark.parametrize("levels, reason", [
    ((0.04, 0.02), "strictly increasing"),
    ((0.02, 0.02), "strictly increasing"),
    ((0.0, 0.02), "above the rest input 0"),
    ((0.02, 0.5), "outside the actuator's limits"),
    ((0.02, float("nan")), "not finite"),
    ((), "at least one level"),
])
def test_bad_levels_are_refused_in_one_line(levels, reason):
    with pytest.raises(ValueError, match=reason) as e:
        check_levels(levels, (0.0, 0.1))
    assert "\n" not in str(e.value)


def test_a_hold_too_short_to_settle_is_refused():
    d = staircase_test(SyntheticPlant(), LEVELS, hold=0.6)
    with pytest.raises(IdentificationError, match="too short to settle") as e:
        identify_staircase(d.t, d.u, d.y)
    assert "\n" not in str(e.value)


def test_model_map_interpolates_and_holds_the_ends():
    a, b = pfcdob.FOPDT(40.0, 0.3, 0.06), pfcdob.FOPDT(20.0, 0.5, 0.08)
    mm = pfcdob.ModelMap([1.0, 3.0], [a, b])
    assert mm.at(2.0) == pfcdob.FOPDT(30.0, 0.4, 0.07)
    assert mm.at(0.0) == a and mm.at(9.0) == b
    assert not mm.is_flat and pfcdob.ModelMap.flat(a).is_flat
    assert pfcdob.ModelMap.flat(a).at(5.0) == a
    for bad, reason in ((([2.0, 1.0], [a, b]), "strictly increasing"),
                        (([1.0], [a, b]), "as many models"),
                        (([1.0, 2.0], [a, pfcdob.FOPDT(-1.0, 0.3)]), "same sign")):
        with pytest.raises(ValueError, match=reason):
            pfcdob.ModelMap(*bad)


def test_cli_identify_staircase_json_and_map_file(tmp_path, capsys):
    from pfcdob.cli import main
    from pfcdob.modelio import load_model_map

    out = tmp_path / "map.toml"
    assert main(["identify", "--virtual", "--staircase", "0.02,0.04,0.06", "--json",
                 "--save", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["levels"]) == 6
    for lv in doc["levels"]:
        assert {"u", "force", "gain", "time_constant", "delay"} <= set(lv)
    mm = load_model_map(out)
    assert list(mm.forces) == pytest.approx(doc["map"]["forces"])
    assert mm.models[0].gain == pytest.approx(doc["map"]["models"][0]["gain"])
    for bad in ("0.04,0.02", "0.02,0.9", "x"):
        assert main(["identify", "--virtual", "--staircase", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err
    assert main(["identify", "--virtual", "--staircase", "0.02,0.04", "--hold", "0.3"]) == 2
    assert "too short to settle" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_staircase_over_udp_against_the_served_finger(tmp_path, capsys):
    """``identify --staircase LEVELS --plant udp://...`` and ``identify --plant udp://...``:
    paced through the backend, the same fits as the in-process finger within the noise
    (the served finger is the same)."""
    import subprocess
    import sys

    from pfcdob.cli import main

    cli = [sys.executable, "-c", "import sys; from pfcdob.cli import main; sys.exit(main())"]
    srv = subprocess.Popen([*cli, "serve-plant", "--port", "0", "--free-run-after", "60"],
                           stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    try:
        import re

        port = None
        while port is None:
            line = srv.stdout.readline()
            assert line, "serve-plant did not start"
            m = re.search(r"udp://[^:\s]+:(\d+)", line)
            port = m[1] if m else None
        rc = main(["identify", "--staircase", "0.02,0.04", "--hold", "2", "--plant",
                   f"udp://127.0.0.1:{port}", "--u-min", "-0.41", "--u-max", "0.18",
                   "--json"])
        out, err = capsys.readouterr()
        if rc == 2:  # a machine too busy to read 90 % of the samples: the promised refusal
            assert_refused_as_unread(err, 4251, "staircase")
            return
        assert rc == 0, err
        doc = json.loads(out)
        assert [lv["direction"] for lv in doc["levels"]] == ["up", "up", "down", "down"]
        for lv in doc["levels"]:
            assert 35.0 < lv["gain"] < 70.0 and 0.3 < lv["time_constant"] < 0.5
        assert main(["identify", "--staircase", "0.02", "--plant",
                     f"udp://127.0.0.1:{port}"]) == 2
        assert "give the plant's input limits --u-min and --u-max" in capsys.readouterr().err
        # the plain step test on the same served finger, from where the staircase left it
        # (at rest at 0): the model of the in-process finger's step test within the noise
        rc = main(["identify", "--plant", f"udp://127.0.0.1:{port}", "--u-min", "-0.41",
                   "--u-max", "0.18", "--json", "--no-progress"])
        out, err = capsys.readouterr()
        if rc == 2:  # a machine too busy to read 90 % of the samples: the promised refusal
            assert_refused_as_unread(err, 1501)
            return
        assert rc == 0, err
        m = json.loads(out)["model"]
        ref = pfcdob.fit_fopdt(*pfcdob.step_test(pfcdob.BalloonFinger(seed=0))).model
        assert m["gain"] == pytest.approx(ref.gain, rel=0.05)
        assert m["delay"] == pytest.approx(ref.delay, abs=0.01)
    finally:
        srv.terminate()
        srv.wait(10)


def test_the_static_map_of_a_ramp_with_and_without_friction(capsys):
    """A ramp up and down, binned: on the frictionless synthetic plant, aligned by its
    lag (T + L), the characteristic is g(u) within 0.015 N between the end bins and shows
    no hysteresis (< 0.03 N); the finger's friction shows as more than 0.05 N."""
    from pfcdob.cli import main
    from pfcdob.staircase import static_map, static_map_test

    d = static_map_test(SyntheticPlant(), 0.08, ramp_time=30.0)
    raw = static_map(d.t, d.u, d.y)
    sm = static_map(d.t, d.u, d.y, lag=0.4)
    inner = slice(1, -1)  # the ramp's start and turn are not quasi-static
    np.testing.assert_allclose(sm.force_up[inner], g(sm.u[inner]), atol=0.015)
    np.testing.assert_allclose(sm.force_down[inner], g(sm.u[inner]), atol=0.015)
    assert np.max(np.abs(sm.hysteresis[inner])) < 0.03
    assert np.max(np.abs(raw.hysteresis[inner])) > 0.08  # unaligned: the lag looks like it
    assert main(["identify", "--virtual", "--static-map", "0.08", "--lag", "0.45",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["u"]) == 16 and min(doc["hysteresis"][1:-1]) > 0.05
    assert main(["identify", "--virtual", "--static-map", "0.9"]) == 2
    assert "outside the actuator's limits" in capsys.readouterr().err
    with pytest.raises(ValueError, match="lag"):
        static_map(d.t, d.u, d.y, lag=-1.0)


def test_plot_with_the_staircase_draws_the_record_the_fits_and_the_map(tmp_path, capsys):
    """``--plot`` with ``--staircase``: the figure is written (it was silently ignored),
    each step's fit drawn at its place in the record (within the record's noise there)."""
    import matplotlib

    matplotlib.use("Agg")
    from pfcdob.cli import main
    from pfcdob.staircase import identify_staircase, staircase_test

    png = tmp_path / "sc.png"
    assert main(["identify", "--virtual", "--staircase", "0.02,0.04", "--hold", "2",
                 "--plot", str(png)]) == 0
    assert f"figure written to {png}" in capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    d = staircase_test(pfcdob.BalloonFinger(seed=0), [0.02, 0.04], hold=2.0)
    res = identify_staircase(d.t, d.u, d.y)
    fig = res.plot(d.t, d.u, d.y)
    assert len(fig.axes) == 5
    for lv in res.levels:  # the fit at its own times in the record: residual ~ the noise
        k = np.searchsorted(d.t, lv.t0 + lv.fit.t - 1e-9)
        assert np.sqrt(np.mean((d.y[k] - lv.fit.predict()) ** 2)) < 3 * lv.fit.residual_rms


@pytest.mark.parametrize("missed", [50, 400])
def test_cli_static_map_on_a_plant_refuses_a_ramp_that_missed_over_a_tenth(missed, capsys,
                                                                           monkeypatch):
    """``identify --static-map --plant``: the ramp's unread samples are left out, and more
    than 10 % unread is refused in one line, as the step test and the staircase are
    (before, any number was left out silently). The ramp: 0.5 s at rest and 1 s each way,
    1251 samples at 2 ms; ``missed`` reads time out from the 200th. The ramp is paced in
    real time, so a busy machine can miss more (late wakes): the count said is then
    lower, never higher."""
    import pfcdob.cli.run as cli_run
    from pfcdob.cli import main
    from pfcdob.hw.backends import FaultInjector, InjectedFault, VirtualBackend

    def backend(*args, **kwargs):
        return FaultInjector(VirtualBackend(), [InjectedFault("timeout", 200, missed)]), None

    monkeypatch.setattr(cli_run, "open_backend", backend)
    rc = main(["identify", "--static-map", "0.08", "--ramp-time", "1", "--lag", "0.45",
               "--plant", "udp://127.0.0.1:9", "--u-min", "-0.41", "--u-max", "0.18",
               "--no-progress"])
    out, err = capsys.readouterr()
    if rc == 0:
        assert missed < 0.1 * 1251 and "hysteresis" in out, err
        return
    assert rc == 2 and err.count("\n") == 1, err
    m = re.search(r"error: --static-map: ramp: only (\d+) of 1251 samples read \(", err)
    assert m and int(m[1]) < 0.9 * 1251 and int(m[1]) <= 1251 - missed, err
