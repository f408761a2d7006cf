"""End-to-end: ``pfcdob reproduce --quick`` files, JSON contract, metrics from the CSVs."""

import html
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pfcdob
from pfcdob import cli
from pfcdob.loop import ClosedLoopResult
from pfcdob.metrics import prediction_error, step_metrics, tracking_metrics
from pfcdob.paper.experiment_plant import EXPERIMENT_PLANT

M_KEYS = {"settling_time", "settling_time_2pct", "overshoot_pct", "iae", "steady_state_error"}


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rep")
    (out / "unrelated.txt").write_text("keep me")
    rc = cli.main(["reproduce", "--quick", "--out", str(out)])
    assert rc == 0
    return out


def _close(a, b):
    if a is None or b is None:
        return a is None and (b is None or not math.isfinite(b))
    return a == pytest.approx(b, rel=1e-9, abs=1e-12)


def test_files_and_layout(report_dir):
    assert (report_dir / "unrelated.txt").read_text() == "keep me"
    for name in ("report.html", "metrics.json", "fig7_step.png", "fig8_prediction.png",
                 "fig9_sinusoid.png", "identification.png"):
        assert (report_dir / name).stat().st_size > 1000, name
    runs = {p.name for p in (report_dir / "runs").glob("*.csv")}
    for exp in ("step_1", "step_2", "step_3", "sinusoid"):
        for c in ("pfc", "pfc_dob", "pid"):
            assert f"{exp}_{c}.csv" in runs
    assert any(n.startswith("identification_") for n in runs)
    for p in (report_dir / "runs").glob("*.csv"):
        assert p.read_text().splitlines()[0] == "t,r,y,u,d_hat,prediction,model_output"


def test_metrics_json_contract(report_dir):
    met = json.loads((report_dir / "metrics.json").read_text())
    assert set(met["identified_model"]) == {"gain", "time_constant", "delay"}
    assert set(met["step"]) == {"1", "2", "3"}
    for per in met["step"].values():
        assert {"pfc", "pfc_dob"} <= set(per)
        for m in per.values():
            assert M_KEYS <= set(m)
    for c in ("pfc", "pfc_dob"):
        assert set(met["sinusoid"][c]) >= {"max_error", "rms_error"}
        assert "rms_error" in met["prediction"][c]
    assert set(met["improvement"]) == {"settling_time_pct", "sinusoid_max_error_pct"}
    assert met["prediction"] == met["prediction_by_step"]["2"]
    for c in ("pfc", "pfc_dob"):
        assert {"model_output_rms_error", "model_output_final_error"} <= set(met["prediction"][c])
    assert set(met["q_readings"]) == {"printed_60_rad_s", "hz_60"}
    assert met["q_readings"]["printed_60_rad_s"]["cutoff_hz"] == pytest.approx(60 / (2 * math.pi))
    assert met["design"]["preview"] == {"step_1": False, "step_2": False, "step_3": False,
                                        "sinusoid": True}
    assert met["identified_model"]["gain"] > 0
    # supplementary: the measured small-gain margin of the DOB per Q cutoff
    rob = met["dob_robustness"]["worst"]
    assert set(rob) == {f"{fc:g}" for fc in met["config"]["cutoff_sensitivity"]}
    assert all(v > 0 for v in rob.values())
    assert (report_dir / "dob_robustness.png").stat().st_size > 1000
    # the experiment plant: {"changes": {name: [kind, value]}, "story": {name: text}}
    ep = met["experiment_plant"]
    assert set(ep) >= {"changes", "story"}
    assert ep["changes"] == {k: list(v) for k, v in EXPERIMENT_PLANT.changes.items()}
    assert set(ep["story"]) == set(ep["changes"]) and all(ep["story"].values())
    assert met["config"]["experiment_plant"] == ep["changes"]
    assert set(met["nominal_plant"]) >= {"step", "sinusoid", "improvement"}


def test_experiment_plant_step_test_is_the_varied_finger(report_dir):
    """runs/steptest_experiment_plant.csv: the identification's input applied to the varied
    finger (checked against a fresh step test of it), the identified model beside it."""
    runs = report_dir / "runs"
    ident = ClosedLoopResult.from_csv(runs / "identification_openloop.csv")
    exp = ClosedLoopResult.from_csv(runs / "steptest_experiment_plant.csv")
    np.testing.assert_array_equal(ident.u, exp.u)
    np.testing.assert_array_equal(ident.model_output, exp.model_output)
    finger = pfcdob.BalloonFinger(EXPERIMENT_PLANT.apply(pfcdob.FingerParams()), seed=0)
    data = pfcdob.step_test(finger, 0.05, duration=3.0, t_step=0.5)
    np.testing.assert_allclose(exp.y, data.y, atol=1e-12)
    assert np.max(np.abs(exp.y - ident.y)) > 0.2  # the plant has varied


def test_no_variation_runs_on_the_nominal_finger(tmp_path):
    out = tmp_path / "nv"
    assert cli.main(["reproduce", "--quick", "--no-variation", "--population", "0",
                     "--references", "step_2", "--no-pid", "--out", str(out)]) == 0
    met = json.loads((out / "metrics.json").read_text())
    assert met["experiment_plant"] == {} and "nominal_plant" not in met
    assert not (out / "runs" / "steptest_experiment_plant.csv").exists()
    finger = pfcdob.BalloonFinger(seed=0)
    model = pfcdob.FOPDT(**met["identified_model"])
    ctl = pfcdob.PFCDOB(model, 0.002, 0.1, dob=False, u_min=finger.u_min, u_max=finger.u_max)
    res = pfcdob.simulate(ctl, finger, pfcdob.Step(2.0), 1.5)
    run = ClosedLoopResult.from_csv(out / "runs" / "step_2_pfc.csv")
    np.testing.assert_allclose(run.y, res.y, atol=1e-9)


def test_metrics_recomputed_from_csv(report_dir):
    met = json.loads((report_dir / "metrics.json").read_text())
    runs = report_dir / "runs"
    settle_imp = []
    for key in ("1", "2", "3"):
        for c in ("pfc", "pfc_dob", "pid"):
            r = ClosedLoopResult.from_csv(runs / f"step_{key}_{c}.csv")
            assert r.r[-1] == pytest.approx(float(key))
            m = step_metrics(r.t, r.r, r.y)
            for k in M_KEYS:
                assert _close(met["step"][key][c][k], m[k]), (key, c, k)
        a = met["step"][key]["pfc"]["settling_time"]
        b = met["step"][key]["pfc_dob"]["settling_time"]
        settle_imp.append(100 * (a - b) / a if a is not None and b is not None else math.nan)
    period = 1.0 / met["config"]["sinusoid_frequency"]
    for c in ("pfc", "pfc_dob"):
        r = ClosedLoopResult.from_csv(runs / f"sinusoid_{c}.csv")
        s = tracking_metrics(r.t, r.r, r.y, skip=period)
        assert _close(met["sinusoid"][c]["max_error"], s["max_error"])
        assert _close(met["sinusoid"][c]["rms_error"], s["rms_error"])
        p = ClosedLoopResult.from_csv(runs / f"{met['prediction_experiment']}_{c}.csv")
        assert _close(met["prediction"][c]["rms_error"],
                      prediction_error(p.y, p.prediction)["rms_error"])
        for key in ("1", "2", "3"):
            q = ClosedLoopResult.from_csv(runs / f"step_{key}_{c}.csv")
            last = q.t >= q.t[-1] - 0.5 + 1e-12
            final = float(np.mean(q.model_output[last] - q.y[last]))
            assert _close(met["prediction_by_step"][key][c]["model_output_final_error"], final)
    assert _close(met["improvement"]["settling_time_pct"], float(np.mean(settle_imp)))
    sp, sd = met["sinusoid"]["pfc"]["max_error"], met["sinusoid"]["pfc_dob"]["max_error"]
    assert _close(met["improvement"]["sinusoid_max_error_pct"], 100 * (sp - sd) / sp)


def test_report_content(report_dir):
    page = (report_dir / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 4
    for text in ("Paper vs this run", "Identified model", "Fig. 7", "Fig. 8", "Fig. 9"):
        assert text in page
    met = json.loads((report_dir / "metrics.json").read_text())
    # this run's numbers are on the page as computed (not the paper's, which it always shows)
    ours = met["sinusoid"]["pfc_dob"]["max_error"]
    assert f"<td>{ours:.3g}</td>" in page
    for v in met["q_readings"].values():
        assert f"<td>{v['max_q_delta']:.3g}</td>" in page and v["label"] in page
    for o in met["observations"]:  # every calibrated observation missed is explained
        if not o["met"] and o["calibrated"]:
            assert o["why"] and html.escape(o["why"]) in page, o["id"]
    assert {o["id"]: o["calibrated"] for o in met["observations"]} == {
        "O0": True, "O1": True, "O2": True, "O3": False, "O4": True}
    # O3 in both readings, each run's numbers on the page
    assert "O3: the smallest non-vibrational T_CLRT (reported, not calibrated)" in page
    for runs in met["o3"]["tclrt"].values():
        for r in runs:
            assert f"<td>{r['ripple']:.3g} N</td>" in page
    assert "deterministic</b>" in page and "noise-driven</b>" in page
    # the variation: its table with every change and story, and both step tests drawn
    ep = met["experiment_plant"]
    assert "The plant the experiments ran on" in page
    for name in ep["changes"]:
        assert f"<td>{name}</td>" in page and html.escape(ep["story"][name]) in page
    assert "Step tests with the same input" not in page  # a figure title, drawn in the PNG
    assert (report_dir / "steptests.png").stat().st_size > 10_000
    assert "The same experiments on the nominal finger" in page
    steps_pv = "held (unannounced)" if not met["design"]["preview"]["step_1"] else "previewed"
    assert steps_pv in page and "previewed (a planned trajectory" in page
    # a worse PFC+DOB sinusoid is explained by its error's spectrum, recomputed here from
    # the run's CSV with scipy's periodogram (independent of the report's numpy FFT)
    if met["sinusoid"]["pfc_dob"]["max_error"] > met["sinusoid"]["pfc"]["max_error"]:
        from scipy.signal import periodogram

        d = np.genfromtxt(report_dir / "runs" / "sinusoid_pfc_dob.csv", delimiter=",",
                          names=True)
        f_ref = met["config"]["sinusoid_frequency"]
        keep = d["t"] >= d["t"][0] + 1.0 / f_ref - 1e-12
        f, p = periodogram(d["r"][keep] - d["y"][keep], fs=1.0 / (d["t"][1] - d["t"][0]),
                           detrend="constant", window="boxcar", scaling="spectrum")
        peak = f[1:][np.argmax(p[1:])]
        assert "Why PFC+DOB tracks the sinusoid worse" in page
        assert f"at {peak:.2f} Hz" in page or "reference's own frequency" in page


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def test_report_renders_in_headless_browser(report_dir, tmp_path):
    browser = _chromium()
    if browser is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is required in CI (.ci/run installs it)")
        pytest.skip("chromium not installed")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    url = (report_dir / "report.html").as_uri()
    dom = subprocess.run([browser, *flags, "--dump-dom", url], capture_output=True, text=True,
                         timeout=120).stdout
    assert "Paper vs this run" in dom and dom.count("<img") >= 5
    for text in ("The plant the experiments ran on", "O3: the smallest non-vibrational",
                 "The same experiments on the nominal finger", 'alt="both step tests"'):
        assert text in dom, text
    shot = tmp_path / "shot.png"
    subprocess.run([browser, *flags, f"--screenshot={shot}", "--window-size=1200,2400", url],
                   capture_output=True, timeout=120)
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    # the figures put colour on the page: many pixels that are neither white nor grey
    rgb = img[..., :3]
    coloured = (np.ptp(rgb, axis=2) > 0.2).mean()
    assert coloured > 0.002, coloured


def test_bad_options(tmp_path, capsys):
    assert cli.main(["reproduce", "--quick", "--out", str(tmp_path), "--tclrt", "0.001"]) == 2
    assert "tclrt" in capsys.readouterr().err
    assert cli.main(["reproduce", "--out", str(tmp_path), "--references", "step_9"]) == 2
    assert "step_9" in capsys.readouterr().err
    cfg = tmp_path / "c.toml"
    cfg.write_text("[controller]\ntclrt = 0.1\nbogus = 1\n")
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert "bogus" in capsys.readouterr().err
    cfg.write_text("[plant]\nnot_a_param = 1.0\n")
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert "not_a_param" in capsys.readouterr().err
    cfg.write_text("this is [ not toml")
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(tmp_path)]) == 2
    assert "TOML" in capsys.readouterr().err
    assert cli.main(["reproduce", "--frobnicate"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unrecognized arguments: --frobnicate" in err, err


def test_config_file_runs_described_experiment(tmp_path):
    cfg = tmp_path / "exp.toml"
    cfg.write_text(
        "[run]\nquick = true\nexperiments = ['step_2']\n"
        "[controller]\ntclrt = 0.15\npid = false\n"
        "[model]\ngain = 40.0\ntime_constant = 0.4\ndelay = 0.05\n"
    )
    out = tmp_path / "o"
    assert cli.main(["reproduce", "--config", str(cfg), "--out", str(out)]) == 0
    met = json.loads((out / "metrics.json").read_text())
    assert met["identified_model"]["gain"] == 40.0
    assert set(met["step"]) == {"2"} and set(met["step"]["2"]) == {"pfc", "pfc_dob"}
    assert met["config"]["tclrt"] == 0.15


def test_interrupt_keeps_finished_runs(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    before = b'{"complete": true}\n'
    (out / "metrics.json").write_bytes(before)
    (out / ".pfcdob-manifest.json").write_text('{"files": ["metrics.json"]}')
    """A run interrupted with Ctrl-C (SIGINT) leaves every finished CSV complete, in
    OUT.interrupted, and OUT (a complete earlier report) as it was."""
    code = (
        "import pfcdob.loop as L, pfcdob.cli as C\n"
        "orig = L.simulate\n"
        "n = [0]\n"
        "def sim(*a, **k):\n"
        "    n[0] += 1\n"
        "    if n[0] == 4: raise KeyboardInterrupt\n"
        "    return orig(*a, **k)\n"
        "import pfcdob.paper.experiments as E\n"
        "E.simulate = sim\n"
        f"raise SystemExit(C.main(['reproduce', '--quick', '--out', {str(out)!r}, "
        "'--overwrite']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 130, proc.stderr
    assert f"{out}.interrupted/runs" in "".join(proc.stderr.split())  # rich wraps lines
    kept = Path(f"{out}.interrupted")
    files = sorted(Path(kept, "runs").glob("step_*.csv"))
    assert len(files) == 3
    for f in files:
        r = ClosedLoopResult.from_csv(f)
        assert len(r.t) == round(1.5 / 0.002)
    met = json.loads((kept / "metrics.json").read_text())
    assert met["interrupted"] is True
    assert not list(tmp_path.rglob("*.part"))
    assert (out / "metrics.json").read_bytes() == before  # the complete report untouched


def test_population_numbers_recomputed_from_its_csv(report_dir):
    import csv

    met = json.loads((report_dir / "metrics.json").read_text())
    pop = met["population"]
    with (report_dir / "population.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == pop["n"] == 100  # --quick
    col = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    for key in ("settling_time", "sinusoid_max_error"):
        a, b = col[f"pfc_{key}"], col[f"pfc_dob_{key}"]
        helps = np.mean((np.isfinite(b) & ~np.isfinite(a))
                        | (np.isfinite(a) & np.isfinite(b) & (b < a)))
        assert pop["dob_helps_fraction"][key] == pytest.approx(helps)
        for c, x in (("pfc", a), ("pfc_dob", b)):
            ok = x[np.isfinite(x)]
            if ok.size:
                assert pop[c][key]["p50"] == pytest.approx(np.median(ok))
            assert pop[c][key]["finite_fraction"] == pytest.approx(ok.size / x.size)
    # the drawn fingers differ (a population, not one finger repeated)
    assert np.std(col["force_k1"]) > 0 and np.std(col["tau_bal_lo"]) > 0
    assert set(met["variation"]) == {"aged balloon (gain -30 %, fill time +50 %)",
                                     "higher friction (x2)", "contact angle +10 deg"}


def test_error_spectrum_finds_a_known_oscillation():
    from pfcdob.paper.report import error_spectrum

    t = np.arange(0, 8.0, 0.002)
    r = 2.0 + np.sin(2 * np.pi * 0.5 * t)
    y = r - 0.3 * np.sin(2 * np.pi * 2.0 * t) - 0.05 * np.sin(2 * np.pi * 0.5 * t + 1.0)
    freq, share = error_spectrum(t, r, y, skip=2.0)
    assert freq == pytest.approx(2.0, abs=1e-9)
    assert share == pytest.approx(0.3**2 / (0.3**2 + 0.05**2), rel=1e-6)
    assert np.isnan(error_spectrum(t, r, r, skip=2.0)[0])  # no error, no peak


def test_the_report_has_the_loop_margins_of_both_q_readings(report_dir):
    from pfcdob.analysis import loop

    met = json.loads((report_dir / "metrics.json").read_text())
    mg = met["margins"]
    assert set(mg) == {"identified model", "finger at 2 N"}
    for per in mg.values():
        assert set(per) == {"pfc", "pfc_dob_60rad", "pfc_dob_60hz"}
    m = met["identified_model"]
    model = pfcdob.FOPDT(m["gain"], m["time_constant"], m["delay"])
    ref = loop(pfcdob.PFCDOB(model, 0.002, met["config"]["tclrt"], dob=False), model,
               n_freq=1500).to_dict()
    assert mg["identified model"]["pfc"]["ms"] == pytest.approx(ref["ms"], rel=1e-9)
    assert "Loop margins (both readings of eq. 11)" in (report_dir / "report.html").read_text()


def test_scheduled_rows_are_the_map_controllers_rerun(report_dir):
    """metrics.json ``scheduled``: the staircase's map, and PFC and PFC+DOB scheduled over it
    on the experiment plant and the nominal finger; one row rerun independently here."""
    from pfcdob.paper.config import ExperimentConfig
    from pfcdob.staircase import identify_staircase, staircase_test

    met = json.loads((report_dir / "metrics.json").read_text())
    sch = met["scheduled"]
    assert set(sch) >= {"step", "sinusoid", "improvement", "nominal_plant", "map",
                        "population"}
    assert sch["population"]["n"] == met["population"]["n"]
    assert set(sch["step"]) == {"1", "2", "3"} and {"pfc", "pfc_dob"} <= set(sch["step"]["2"])
    cfg = ExperimentConfig().quick()
    d = staircase_test(cfg.make_plant(), sch["levels"], hold=3.0)
    mm = identify_staircase(d.t, d.u, d.y).model_map()
    assert sch["map"]["forces"] == pytest.approx(list(mm.forces), rel=1e-12)
    assert [m["gain"] for m in sch["map"]["models"]] == pytest.approx(
        [m.gain for m in mm.models], rel=1e-12)
    plant = cfg.make_experiment_plant()
    ctl = pfcdob.PFCDOB(mm, cfg.ts, cfg.tclrt, cutoff_hz=cfg.cutoff_hz, u_min=plant.u_min,
                        u_max=plant.u_max)
    res = pfcdob.simulate(ctl, plant, pfcdob.Step(cfg.steps[1]), cfg.step_duration)
    st = step_metrics(res.t, res.r, res.y)
    assert _close(sch["step"]["2"]["pfc_dob"]["settling_time"], st["settling_time"])
    assert _close(sch["step"]["2"]["pfc_dob"]["overshoot_pct"], st["overshoot_pct"])
    page = (report_dir / "report.html").read_text()
    assert "Operating-point models" in page and "scheduled map" in page


@pytest.mark.parametrize("over", [{}, {"dob": False},
                                  {"model": {"gain": 40.0, "time_constant": 0.4, "delay": 0.05}},
                                  {"experiment_plant": {}}],
                         ids=["default", "no-dob", "model-given", "no-variation"])
def test_the_progress_goes_phase_by_phase_and_reaches_one_at_the_end(over, tmp_path):
    """Every phase the configuration plans is announced, in order, with its number; the
    fraction never falls and reaches 1 only when everything is done (no bar at 100 %
    while the figures or the analyses run)."""
    from dataclasses import replace

    from pfcdob.paper.experiments import ExperimentConfig, _plan_phases, run_reproduce

    cfg = replace(ExperimentConfig(experiments=("step_1",)), **over).quick()
    figures = not over
    seen = []
    run_reproduce(cfg, tmp_path, progress=lambda label, f: seen.append((label, f)),
                  figures=figures)
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions)
    assert seen[-1] == ("done", 1.0) and all(f < 1.0 for f in fractions[:-1])
    planned = _plan_phases(cfg, figures)
    shown = list(dict.fromkeys(label.rsplit(" (", 1)[0].split(": ")[0]
                               for label, _ in seen[:-1]))
    assert shown == planned
    n = len(planned)
    for i, name in enumerate(planned):  # each phase starts at its own share, numbered
        first = next((label, f) for label, f in seen if label.startswith(name))
        assert first[1] == pytest.approx(i / n) and first[0].endswith(f"({i + 1}/{n})")
    if figures:  # the figures report their own progress within their phase
        parts = [f for label, f in seen if label.startswith("figures and report: figures")]
        assert len(parts) >= 3 and parts[-1] > parts[0]
