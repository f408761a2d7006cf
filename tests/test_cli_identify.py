"""Tests of ``pfcdob identify`` and the model file (pfcdob.cli.identify, pfcdob.modelio)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pfcdob
from _unread import assert_refused_as_unread
from pfcdob.cli import main
from pfcdob.modelio import ModelFileError, dumps_model, load_model, save_model

TS = 0.002
TRUE = pfcdob.FOPDT(25.0, 0.12, 0.0151)  # 7.55 samples


def write_csv(path: Path, header: str = "t,u,y", rows: list[str] | None = None,
              noise: float = 0.01, offset: float = 0.3) -> Path:
    """An FOPDT step test (exact continuous response, seeded noise) as CSV."""
    if rows is None:
        t = np.arange(600) * TS
        u = np.where(t >= 0.1, 0.08, 0.0)
        y = offset + TRUE.step_response(t, 0.08, t0=0.1)
        y = y + noise * np.random.default_rng(0).standard_normal(t.size)
        rows = [f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y, strict=True)]
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["identify", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


# -- good input -----------------------------------------------------------------------------


def test_identify_csv_prints_model_and_quality(tmp_path, capsys):
    p = write_csv(tmp_path / "d.csv")
    rc, out, err = run_cli(capsys, str(p))
    assert rc == 0 and err == ""
    assert "K = 24.9" in out and "R^2" in out and "residual RMS" in out
    assert "delay = 7.5" in out  # in samples (true 7.55)


def test_identify_json_is_machine_readable_and_correct(tmp_path, capsys):
    p = write_csv(tmp_path / "d.csv")
    rc, out, _ = run_cli(capsys, str(p), "--json")
    assert rc == 0
    d = json.loads(out)
    m = d["model"]
    assert m["gain"] == pytest.approx(25.0, rel=0.02)
    assert m["time_constant"] == pytest.approx(0.12, rel=0.05)
    assert abs(m["delay"] - 0.0151) < TS
    assert d["sample_time"] == pytest.approx(TS)
    assert d["offset"] == pytest.approx(0.3, abs=0.01)
    assert {"stderr", "residual_rms", "r2", "n_samples", "source"} <= set(d)


def test_identify_column_options(tmp_path, capsys):
    t = np.arange(400) * TS
    u = np.where(t >= 0.1, 1.0, 0.0)
    y = TRUE.step_response(t, 1.0, t0=0.1)
    rows = [f"{float(b)!r},x,{float(c)!r},{float(a)!r}" for a, b, c in zip(t, u, y, strict=True)]
    p = write_csv(tmp_path / "d.csv", header="p1, note, force, time", rows=rows)
    rc, out, _ = run_cli(capsys, str(p), "--t-col", "time", "--u-col", "p1", "--y-col", "force",
                         "--json")
    assert rc == 0
    assert json.loads(out)["model"]["gain"] == pytest.approx(25.0, rel=1e-4)


def test_plot_and_save_then_show(tmp_path, capsys):
    p = write_csv(tmp_path / "d.csv")
    png, toml = tmp_path / "fit.png", tmp_path / "m.toml"
    rc, out, _ = run_cli(capsys, str(p), "--plot", str(png), "--save", str(toml))
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = load_model(toml)
    _rc2, out2, _ = run_cli(capsys, str(p), "--json")
    assert m.to_dict() == json.loads(out2)["model"]
    rc, out, _ = run_cli(capsys, "--show", str(toml))
    assert rc == 0 and f"K = {m.gain:.6g}" in out


def test_virtual_step_test(tmp_path, capsys):
    data = tmp_path / "v.csv"
    rc, out, err = run_cli(capsys, "--virtual", "--json", "--save-data", str(data))
    assert rc == 0, err
    d = json.loads(out)
    # the same numbers as the Python API on the same seeded experiment
    ref = pfcdob.fit_fopdt(*pfcdob.step_test(pfcdob.BalloonFinger(seed=0)))
    assert d["model"] == ref.model.to_dict()
    assert "virtual" in d["source"] and d["warnings"] == []
    t, u, _y = (np.genfromtxt(data, delimiter=",", names=True)[c] for c in ("t", "u", "y"))
    assert u.max() == pytest.approx(0.05) and t.size == 1501


def test_console_script_virtual_plot(tmp_path):
    exe = Path(sys.executable).with_name("pfcdob")
    r = subprocess.run([str(exe), "identify", "--virtual", "--plot", "fit.png"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120,
                       env={"MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert "K =" in r.stdout
    assert (tmp_path / "fit.png").stat().st_size > 1000
    bad = subprocess.run([str(exe), "identify", "missing.csv"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "Traceback" not in bad.stderr


# -- bad input: one line, exit status 2 -------------------------------------------------------

GOOD_ROWS = [f"{k * TS!r},{0.1 if k >= 5 else 0.0},{0.0 if k < 8 else 1.0 + 0.001 * k}"
             for k in range(40)]


def bad_cases(tmp_path: Path) -> list[tuple[list[str], str]]:
    d = tmp_path
    cases: list[tuple[Path | str, str]] = []

    def mk(name: str, text: str | bytes) -> str:
        p = d / name
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
        return str(p)

    rows = list(GOOD_ROWS)
    cases = [
        ([str(d / "nope.csv")], "no such file"),
        ([mk("empty.csv", "")], "empty file"),
        ([mk("blank.csv", "\n\n# only a comment\n")], "empty file"),
        ([mk("binary.csv", b"\xff\xfe\x00\x81garbage")], "not a text CSV"),
        ([mk("cols.csv", "time,u,y\n" + "\n".join(rows))], "missing column(s) 't'"),
        ([mk("cols2.csv", "t,y\n1,2\n")], "missing column(s) 'u'"),
        ([mk("short.csv", "t,u,y\n" + "\n".join(rows[:5]))], "too few samples: 5"),
        ([mk("hdr.csv", "t,u,y\n")], "too few samples: 0"),
        ([mk("malformed.csv", "t,u,y\n" + "\n".join(rows[:9]) + "\n0.5,1\n")],
         "line 11: malformed row"),
        ([mk("text.csv", "t,u,y\n" + "\n".join(rows[:3]) + "\n0.1,abc,1\n")],
         "line 5: column 'u': not a number"),
        ([mk("nan.csv", "t,u,y\n" + "\n".join(rows[:20]) + "\n1.0,0.1,nan\n")],
         "line 22: column 'y': non-finite"),
        ([mk("inf.csv", "t,u,y\n" + "\n".join(rows[:20]) + "\n1.0,inf,1\n")],
         "line 22: column 'u': non-finite"),
        ([mk("dup.csv", "t,u,y\n" + "\n".join([*rows[:20], rows[19], *rows[20:]]))],
         "line 22: duplicated time"),
        ([mk("back.csv", "t,u,y\n" + "\n".join([*rows[:20], rows[3], *rows[20:]]))],
         "line 22: decreasing time"),
        ([mk("nostep.csv", "t,u,y\n" + "\n".join(f"{k * TS},0.1,{k}" for k in range(40)))],
         "no step"),
        ([mk("noresp.csv", "t,u,y\n" + "\n".join(
            f"{k * TS},{0.1 if k > 5 else 0},0.5" for k in range(40)))], "no response"),
        ([mk("dupcol.csv", "t,u,y,y\n1,2,3,4\n")], "more than once"),
        ([], "no data"),
        ([mk("both.csv", "t,u,y\n"), "--virtual"], "not DATA.csv and --virtual"),
        (["--virtual", "--plant", "virtual"], "not --virtual and --plant"),
        (["--plant", "udp://127.0.0.1:9"], "give the plant's input limits --u-min and --u-max"),
        (["--plant", "udp://127.0.0.1:9", "--u-min", "0"], "limits --u-max"),
        (["--plant", "virtual", "--amplitude", "0.5"], "outside the plant's limits"),
        (["--plant", "virtual", "--u-min", "0", "--u-max", "0.1", "--u0", "-0.01"],
         "--u0 = -0.01 MPa is outside"),
        (["--plant", "virtual", "--rest-timeout", "0"],
         "argument --rest-timeout: must be at least 0.5 s"),
        (["--virtual", "--amplitude", "0"], "amplitude"),
        (["--virtual", "--duration", "-1"], "duration"),
    ]
    return cases


def test_every_bad_input_gives_one_line_and_status_2(tmp_path, capsys):
    for argv, message in bad_cases(tmp_path):
        rc, out, err = run_cli(capsys, *argv)
        assert rc == 2, (argv, err)
        assert out == ""
        lines = err.strip().splitlines()
        assert len(lines) == 1, (argv, err)
        assert lines[0].startswith("pfcdob identify: error: ")
        assert message in lines[0], (argv, lines[0])


def test_unwritable_outputs_are_user_errors(tmp_path, capsys):
    p = write_csv(tmp_path / "d.csv")
    for opt in ("--save", "--plot"):
        rc, _, err = run_cli(capsys, str(p), opt, str(tmp_path / "no" / "dir" / "x.png"))
        assert rc == 2 and "cannot" in err and len(err.strip().splitlines()) == 1


# -- model file -------------------------------------------------------------------------------


def test_model_file_roundtrip_exact(tmp_path):
    m = pfcdob.FOPDT(39.123456789012345, 0.4005, 0.048179)
    p = tmp_path / "m.toml"
    save_model(p, m, fit={"r2": 0.999, "stderr": {"gain": 0.01}, "model": m.to_dict()},
               source={"data": 'a "quoted" path\\x.csv'})
    assert load_model(p) == m
    import tomllib

    doc = tomllib.loads(p.read_text())
    assert doc["fit"]["stderr_gain"] == 0.01 and doc["source"]["data"].startswith('a "quoted"')


def _file_with(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


BASE = dumps_model(pfcdob.FOPDT(30.0, 0.15, 0.02))


@pytest.mark.parametrize(
    "edit,field",
    [
        (lambda s: s.replace("time_constant = 0.15", "time_constant = -0.15"),
         "model.time_constant"),
        (lambda s: s.replace("time_constant = 0.15", 'time_constant = "fast"'),
         "model.time_constant"),
        (lambda s: s.replace("gain = 30.0", "gain = 0.0"), "model.gain"),
        (lambda s: s.replace("gain = 30.0", "gain = nan"), "model.gain"),
        (lambda s: s.replace("gain = 30.0\n", ""), "model.gain: missing"),
        (lambda s: s.replace("delay = 0.02", "delay = -1.0"), "model.delay"),
        (lambda s: s.replace('type = "FOPDT"', 'type = "SOPDT"'), "model.type"),
        (lambda s: s.replace("[model]", "[modle]"), "modle: unknown field"),  # the typo named
        (lambda s: s.replace('format = "pfcdob-model"', 'format = "other"'), "format"),
        (lambda s: s.replace("version = 1", "version = 9"), "version"),
        (lambda s: s + "\n[model.extra]\nx = 1\n", "model.extra"),
        (lambda s: s.replace("gain = 30.0", "gain = = 30"), "not valid TOML"),
    ],
)
def test_invalid_model_file_names_the_field(tmp_path, capsys, edit, field):
    p = _file_with(tmp_path, edit(BASE))
    with pytest.raises(ModelFileError, match=field.replace(".", r"\.")):
        load_model(p)
    rc, _, err = run_cli(capsys, "--show", str(p))
    assert rc == 2 and field in err and len(err.strip().splitlines()) == 1


def test_missing_model_file(tmp_path, capsys):
    rc, _, err = run_cli(capsys, "--show", str(tmp_path / "none.toml"))
    assert rc == 2 and "no such model file" in err


# -- quality checks: warnings, --strict, and `run` refusing a doubtful step test ----------------


def write_arrays(path: Path, t, u, y) -> Path:
    rows = [f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y, strict=True)]
    path.write_text("\n".join(["t,u,y", *rows]) + "\n")
    return path


def clipped_csv(tmp_path: Path) -> Path:
    t = np.arange(1500) * TS
    u = np.where(t >= 0.1, 0.08, 0.0)
    y = TRUE.step_response(t, 0.08, t0=0.1)
    y = y + 0.01 * np.random.default_rng(0).standard_normal(t.size)
    return write_arrays(tmp_path / "clip.csv", t, u, np.minimum(y, 1.5))  # true final 2 N


def test_clean_data_prints_no_warning(tmp_path, capsys):
    p = write_csv(tmp_path / "d.csv")
    rc, out, _ = run_cli(capsys, str(p))
    assert rc == 0 and "warning" not in out and "checks: noise 0.01" in out
    rc, out, _ = run_cli(capsys, str(p), "--json", "--strict")
    assert rc == 0 and json.loads(out)["warnings"] == []


def test_findings_are_printed_listed_in_json_and_strict_refuses(tmp_path, capsys):
    p = clipped_csv(tmp_path)
    rc, out, err = run_cli(capsys, str(p))
    assert rc == 0 and err == ""
    assert "warning: output clipped? y sits at its maximum 1.5" in out
    rc, out, _ = run_cli(capsys, str(p), "--json")
    d = json.loads(out)
    assert rc == 0 and len(d["warnings"]) == 1 and d["warnings"][0].startswith("output clipped?")
    assert d["checks"]["flat_maximum"] > 500
    rc, out, err = run_cli(capsys, str(p), "--strict", "--save", str(tmp_path / "m.toml"))
    assert rc == 2 and out == "" and not (tmp_path / "m.toml").exists()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "not trustworthy (1 finding): output clipped?" in lines[0]


def test_known_limits_on_the_command_line(tmp_path, capsys):
    p = write_csv(tmp_path / "d.csv")  # u steps to 0.08
    rc, out, _ = run_cli(capsys, str(p), "--u-max", "0.05", "--json")
    assert rc == 0
    assert json.loads(out)["warnings"][0].startswith("input beyond the actuator's upper limit 0.05")
    rc, out, _ = run_cli(capsys, str(p), "--y-min", "0.35", "--json")
    assert json.loads(out)["warnings"][0].startswith("output at or beyond its lower limit 0.35")
    for argv, msg in [(["--u-min", "1", "--u-max", "0"], "--u-min (1) must be below --u-max"),
                      (["--y-max", "nan"], "--y-max")]:
        rc, _, err = run_cli(capsys, str(p), *argv)
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1


def test_pulse_csv_is_identified_not_refused(tmp_path, capsys):
    t = np.arange(1500) * TS
    u = np.where((t >= 0.1) & (t < 1.0), 0.08, 0.0)
    y = (TRUE.step_response(t, 0.08, t0=0.1) - TRUE.step_response(t, 0.08, t0=1.0)
         + 0.01 * np.random.default_rng(0).standard_normal(t.size))
    rc, out, _ = run_cli(capsys, str(write_arrays(tmp_path / "p.csv", t, u, y)), "--json")
    d = json.loads(out)
    assert rc == 0 and d["model"]["gain"] == pytest.approx(25.0, rel=0.02) and d["warnings"] == []
    assert "changes 2 times" in d["notes"][0]


def test_virtual_step_beyond_the_regulator_range(capsys):
    rc, out, _ = run_cli(capsys, "--virtual", "--amplitude", "5", "--json")
    assert rc == 0
    u_max = f"{pfcdob.BalloonFinger().u_max:.4g}"
    assert any(w.startswith(f"input beyond the actuator's upper limit {u_max}")
               for w in json.loads(out)["warnings"])
    rc, out, err = run_cli(capsys, "--virtual", "--amplitude", "5", "--strict")
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1


def test_run_refuses_to_design_from_a_doubtful_step_test(tmp_path, capsys):
    log = tmp_path / "run.csv"
    rc = main(["run", "--plant", "virtual", "--step-amplitude", "5", "--log", str(log)])
    _, err = capsys.readouterr()
    assert rc == 2 and not log.exists()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pfcdob run: error: step test")
    assert "input beyond the actuator's upper limit" in lines[0] and "--force-model" in lines[0]


def test_run_designs_from_a_clean_step_test_and_force_model_overrides(tmp_path, capsys):
    from pfcdob.hw.runner import read_log_header

    log = tmp_path / "a.csv"
    rc = main(["run", "--plant", "virtual", "--duration", "0.2", "--no-baseline", "--quiet",
               "--log", str(log)])
    capsys.readouterr()
    assert rc == 0
    fit = read_log_header(log)["model"]["fit"]
    ref = pfcdob.fit_fopdt(*pfcdob.step_test(pfcdob.BalloonFinger(), 0.05))
    assert fit["warnings"] == [] and fit["model"]["gain"] == pytest.approx(ref.gain, rel=0.01)
    log = tmp_path / "b.csv"
    rc = main(["run", "--plant", "virtual", "--step-amplitude", "5", "--force-model",
               "--duration", "0.2", "--no-baseline", "--log", str(log)])
    _, err = capsys.readouterr()
    assert rc == 0 and "warning: identification: input beyond" in err
    assert read_log_header(log)["model"]["fit"]["warnings"]


# -- a step test on a plant (paced) ---------------------------------------------------------
def test_step_test_on_a_plant_waits_for_rest_and_fits_as_the_virtual_one(tmp_path, capsys):
    """--plant runs the paced step test (rest first) and prints what --virtual prints; the
    virtual finger behind the paced path gives the virtual step test's model within the
    fit's own uncertainty (another noise realisation: the rest wait comes first)."""
    data = tmp_path / "p.csv"
    rc, out, err = run_cli(capsys, "--plant", "virtual", "--json", "--save-data", str(data),
                           "--no-progress")
    if rc == 2:  # a machine too busy to read 90 % of the samples: the promised refusal
        assert_refused_as_unread(err, 1501)
        return
    assert rc == 0, err
    d = json.loads(out)
    ref = pfcdob.fit_fopdt(*pfcdob.step_test(pfcdob.BalloonFinger(seed=0)))
    for k in ("gain", "time_constant", "delay"):
        # 5 standard errors of the two fits together: two noise realisations of one finger
        tol = 5 * np.hypot(d["stderr"][k], ref.stderr[k])
        assert d["model"][k] == pytest.approx(ref.model.to_dict()[k], abs=tol), k
    assert set(d) == set(json.loads(run_cli(capsys, "--virtual", "--json")[1]))
    assert d["source"].startswith("step test on virtual") and d["warnings"] == []
    t, u = (np.genfromtxt(data, delimiter=",", names=True)[c] for c in ("t", "u"))
    # 1501 samples, 2 ms apart; on a busy machine a deadline a late wake skipped is left
    # out (at most 10 %), and every other sample keeps its deadline's time
    assert 0.9 * 1501 <= t.size <= 1501 and u.max() == pytest.approx(0.05)
    k = t / 0.002
    assert np.all(np.abs(k - np.round(k)) < 1e-6) and np.all(np.diff(k) >= 1 - 1e-6)
    assert 0.0 <= t[0] and t[-1] <= 3.0 + 1e-9


class _Drifting:
    """A plant whose force relaxes as ``a exp(-t / tau)`` plus seeded noise (``tau`` inf:
    a steady ramp that never rests)."""

    def __init__(self, a=1.0, tau=0.5, noise=0.01, ramp=0.0, ts=TS):
        self.ts, self.a, self.tau, self.noise, self.ramp = ts, a, tau, noise, ramp
        self.k, self.rng = 0, np.random.default_rng(1)

    def step(self, u):
        self.k += 1
        t = self.k * self.ts
        return (self.a * np.exp(-t / self.tau) + self.ramp * t
                + self.noise * self.rng.standard_normal())


def test_wait_for_rest_judges_the_drift_against_the_noise():
    from pfcdob.hw.steptest import REST_SIGMAS, wait_for_rest

    # noise alone: at rest at the first judged window (0.5 s)
    r = wait_for_rest(_Drifting(a=0.0), 0.0)
    assert r.at_rest and r.waited == pytest.approx(0.5)
    assert r.noise_std == pytest.approx(0.01, rel=0.2)
    # a relaxation: the halves' means (h = 0.25 s each) of a e^(-s/tau) over [t - 2h, t]
    # differ by d(t) = a (tau/h) (1 - e^(-h/tau))^2 e^(-(t - 2h)/tau); at rest once d is
    # within REST_SIGMAS standard errors, sigma sqrt(2/125) = 1.26e-3 N for 125 samples a
    # half at noise 0.01. The noise moves d by about that se, which at d's slope there
    # (d/tau = 0.017 N/s) is +-0.075 s a standard error: within 0.2 s
    h, tau, se = 0.25, 0.3, 0.01 * np.sqrt(2 / 125)
    expect = 2 * h + tau * np.log((tau / h) * (1 - np.exp(-h / tau)) ** 2 / (REST_SIGMAS * se))
    r = wait_for_rest(_Drifting(a=1.0, tau=tau), 0.0)
    assert r.at_rest and r.waited == pytest.approx(expect, abs=0.2)
    # a steady drift never rests: the timeout, and the drift measured
    r = wait_for_rest(_Drifting(a=0.0, ramp=0.2), 0.0, timeout=2.0)
    assert not r.at_rest and r.waited == pytest.approx(2.0)
    assert r.drift == pytest.approx(0.2, rel=0.1)


def test_step_test_on_a_plant_that_does_not_rest_is_one_line(capsys, monkeypatch):
    """A plant still moving when the test would start (e.g. left loaded): exit 2, the drift
    measured and the option to wait longer named, the safe command written."""
    import pfcdob.hw.steptest as st

    real = st.wait_for_rest
    monkeypatch.setattr(st, "wait_for_rest", lambda plant, u, **kw: real(
        _Drifting(a=0.0, ramp=0.5), u, **kw))
    rc, out, err = run_cli(capsys, "--plant", "virtual", "--rest-timeout", "1", "--no-progress")
    assert rc == 2 and out == ""
    line = err.strip()
    assert "not at rest after 1 s at u = 0 MPa" in line and "--rest-timeout" in line
    assert "drifts +0.5" in line
