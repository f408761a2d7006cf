"""Bad input and failing disks: one line, the right exit status, nothing half-written.

Every case of issue 12's list: CLI cases through ``pfcdob.cli.main`` (stderr must be
exactly one line, no traceback), API cases as ``ValueError``/``TypeError`` naming the
argument, the run log on a disk that fills up (a writer that fails on demand).
"""

from __future__ import annotations

import errno
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import pfcdob
import pfcdob._jsonio
from _proc import not_import_time, start_when_imported
from pfcdob.cli import main
from pfcdob.hw import runner as rt
from pfcdob.hw.backends import VirtualBackend
from pfcdob.hw.runlog import LOG_COLUMNS, LogWriteError, RunLog

MODEL = pfcdob.FOPDT(30.0, 0.15, 0.02)
SRC = Path(pfcdob.__file__).parent.parent


def one_line_error(capsys, argv, status=2) -> str:
    """Run the CLI; assert the exit status and a single stderr line; return that line."""
    assert main(argv) == status
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


# -- reproduce: config files and output paths -----------------------------------------
TOML_CASES = {
    "noise_string": ('[run]\nnoise = "x"\n', "[run] noise must be a number"),
    "model_incomplete": ("[model]\ngain = 30.0\ndelay = 0.02\n", "missing: time_constant"),
    "steps_string": ('[references]\nsteps = "abc"\n', "steps must be a list of numbers"),
    "step_duration_tiny": ("[references]\nstep_duration = 1e-9\n", "below the minimum of 10"),
    "dob_string": ('[controller]\ndob = "no"\n', "dob must be true or false"),
    "experiments_string": ('[run]\nexperiments = "step_1"\n', "experiments must be a list"),
    "ts_tiny": ("[run]\nts = 1e-7\n", "above the limit of 1,000,000"),
    "seed_float": ("[run]\nseed = 1.5\n", "seed must be an integer"),
    "quick_string": ('[run]\nquick = "yes"\n', "quick must be true or false"),
}


@pytest.mark.parametrize("case", sorted(TOML_CASES))
def test_reproduce_refuses_bad_toml_before_any_work(case, tmp_path, capsys):
    text, message = TOML_CASES[case]
    f = tmp_path / "c.toml"
    f.write_text(text)
    out = tmp_path / "out"
    line = one_line_error(capsys, ["reproduce", "--config", str(f), "--out", str(out)])
    assert message in line and str(f) in line
    assert not out.exists()  # refused before anything was written


def test_reproduce_refuses_a_huge_tclrt_up_front(tmp_path, capsys):
    out = tmp_path / "out"
    line = one_line_error(capsys, ["reproduce", "--tclrt", "1e9", "--out", str(out)])
    assert "tclrt" in line and "1,000,000" in line
    assert not out.exists()


def test_reproduce_out_at_a_file(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    line = one_line_error(capsys, ["reproduce", "--quick", "--out", str(f / "sub")])
    assert "is a file, expected a directory" in line


def test_reproduce_out_in_a_read_only_directory(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    # as root the permission bits do not stop a write: ask os.access as a user would
    monkeypatch.setattr(os, "access", lambda p, m: False if Path(p) == ro else real(p, m))
    line = one_line_error(capsys, ["reproduce", "--quick", "--out", str(ro / "x")])
    assert "is not writable" in line
    assert not (ro / "x").exists()


def test_quick_with_config_says_what_it_overrides(tmp_path):
    from pfcdob.cli import reproduce as cli_reproduce
    from pfcdob.paper.config import load_config

    f = tmp_path / "c.toml"
    f.write_text("[references]\nstep_duration = 4.0\n")
    cfg, _ = load_config(f)
    assert cfg.quick_overrides() == {"step_duration": (4.0, 1.5), "sinusoid_periods": (4.0, 2.0)}

    class Args:
        quick, config = True, str(f)

    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        cli_reproduce._say_quick(Args, cfg)
    assert buf.getvalue().strip() == (f"pfcdob reproduce: note: --quick overrides {f}: "
                                      "step_duration 4 -> 1.5, sinusoid_periods 4 -> 2")


# -- run, serve-plant, sweep ------------------------------------------------------------
def test_run_refuses_a_nan_reference(tmp_path, capsys):
    line = one_line_error(capsys, ["run", "--reference", "nan", "--gain", "30",
                                   "--time-constant", "0.15", "--delay", "0.02",
                                   "--log", str(tmp_path / "r.csv")])
    assert "--reference 'nan'" in line and "finite" in line
    assert not (tmp_path / "r.csv").exists()


def test_run_refuses_a_report_path_that_is_a_directory(tmp_path, capsys):
    line = one_line_error(capsys, ["run", "--gain", "30", "--time-constant", "0.15",
                                   "--delay", "0.02", "--log", str(tmp_path / "r.csv"),
                                   "--report", str(tmp_path)])
    assert "--report" in line and "is a directory" in line
    assert not (tmp_path / "r.csv").exists()


def test_serve_plant_refuses_a_port_out_of_range(capsys):
    line = one_line_error(capsys, ["serve-plant", "--port", "99999"])
    assert "--port must be in 0..65535" in line


SWEEP_CASES = {
    "cutoff": (["--cutoff", "1e6"], "below the Nyquist frequency"),
    "duration": (["--duration", "1e6"], "samples per chunk"),
    "scenarios": (["--scenarios", "100000000"], "--scenarios must be in 1..1,000,000"),
    "step": (["--step", "100"], "beyond what the virtual finger can reach"),
    "tclrt": (["--tclrt", "1e9"], "prediction horizon"),
    "grid_cutoff": (["--grid", "--cutoff-values", "10,400"], "--cutoff-values must be below"),
}


@pytest.mark.parametrize("case", sorted(SWEEP_CASES))
def test_sweep_refuses_before_any_work(case, tmp_path, capsys):
    extra, message = SWEEP_CASES[case]
    out = tmp_path / "out"
    argv = ["sweep", "--scenarios", "2", "--duration", "1", "--no-progress",
            "--out", str(out), *extra]
    line = one_line_error(capsys, argv)
    assert message in line
    assert not out.exists()


def test_sweep_refuses_what_reproduce_refuses():
    """The sweep's setpoint limit is the finger's reach, the one reproduce refuses beyond."""
    from pfcdob.paper.experiments import _input_for_force

    finger = pfcdob.BalloonFinger()
    top = pfcdob.FingerParams().max_force
    with pytest.raises(ValueError, match="cannot reach"):
        _input_for_force(finger, top + 0.1)
    _input_for_force(finger, top - 1.0 - 0.01)  # the largest --step the sweep accepts


# -- full disk: every output file is whole or absent -------------------------------------
def _fail_part_files(monkeypatch, after_bytes: int = 0) -> None:
    """Make writes to ``*.part`` files fail with ENOSPC after ``after_bytes`` bytes."""
    real_open = Path.open

    class Full:
        def __init__(self, fh):
            self.fh, self.n = fh, 0

        def write(self, data):
            self.n += len(data)
            if self.n > after_bytes:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.fh.write(data)

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    def fake_open(self, mode="r", *a, **kw):
        fh = real_open(self, mode, *a, **kw)
        return Full(fh) if "w" in mode and self.name.endswith(".part") else fh

    def fake_fdopen(fd, mode="r", *a, **kw):  # atomic_open's staging files
        return Full(os.fdopen(fd, mode, *a, **kw))

    monkeypatch.setattr(Path, "open", fake_open)
    monkeypatch.setattr(pfcdob._jsonio, "_fdopen", fake_fdopen)


def _no_partial_files(root: Path) -> None:
    assert not list(root.rglob("*.part"))


def test_plot_on_a_full_disk(tmp_path, capsys, monkeypatch):
    res = pfcdob.simulate(pfcdob.PFCDOB(MODEL, 0.002, 0.1), pfcdob.BalloonFinger(), 2.0, 0.3)
    log = res.to_csv(tmp_path / "run.csv")
    _fail_part_files(monkeypatch, after_bytes=100)
    line = one_line_error(capsys, ["plot", str(log), "--out", str(tmp_path / "fig")])
    assert "the disk is full" in line
    _no_partial_files(tmp_path)
    assert not list((tmp_path / "fig").glob("*.png"))


def test_sweep_on_a_full_disk(tmp_path, capsys, monkeypatch):
    _fail_part_files(monkeypatch)
    out = tmp_path / "out"
    line = one_line_error(capsys, ["sweep", "--scenarios", "2", "--duration", "0.5",
                                   "--no-progress", "--out", str(out)])
    assert "the disk is full" in line
    _no_partial_files(tmp_path)
    assert not list(out.iterdir())


def test_reproduce_on_a_full_disk(tmp_path, capsys, monkeypatch):
    _fail_part_files(monkeypatch, after_bytes=1000)
    out = tmp_path / "out"
    line = one_line_error(capsys, ["reproduce", "--quick", "--references", "1", "--no-pid",
                                   "--out", str(out)])
    assert "the disk is full" in line
    _no_partial_files(tmp_path)


# -- the API: numbers are numbers, named in the message --------------------------------
API_CASES = {
    "PFC tclrt 1e9": (lambda: pfcdob.PFC(MODEL, 0.002, tclrt=1e9), ValueError,
                      "prediction horizon is 5e\\+11 samples"),
    "PFCDOB dob 'no'": (lambda: pfcdob.PFCDOB(MODEL, 0.002, 0.1, dob="no"), TypeError,
                        "dob must be True or False"),
    "PFCDOB ts string": (lambda: pfcdob.PFCDOB(MODEL, "0.002", 0.1), ValueError,
                         "ts must be a real number"),
    "PFC tclrt string": (lambda: pfcdob.PFC(MODEL, 0.002, "0.1"), ValueError,
                         "tclrt must be a real number"),
    "FOPDT gain string": (lambda: pfcdob.FOPDT("30", 0.15, 0.02), ValueError,
                          "gain must be a real number"),
    "FOPDT gain bool": (lambda: pfcdob.FOPDT(True, 0.15, 0.02), ValueError,
                        "gain must be a real number"),
    "DOB cutoff 1e-9": (lambda: pfcdob.DisturbanceObserver(MODEL, cutoff_hz=1e-9), ValueError,
                        "cutoff_hz"),
    "DOB cutoff string": (lambda: pfcdob.DisturbanceObserver(MODEL, cutoff_hz="9"), ValueError,
                          "cutoff_hz must be a number in Hz or 'auto'"),
    "finger ts string": (lambda: pfcdob.BalloonFinger(ts="0.002"), ValueError, "ts"),
    "step setpoint string": (lambda: pfcdob.PFCDOB(MODEL, 0.002, 0.1).step("2", 0.0),
                             TypeError, "setpoint must be a real number"),
    "simulate duration string": (
        lambda: pfcdob.simulate(pfcdob.PFCDOB(MODEL, 0.002, 0.1), pfcdob.BalloonFinger(), 2.0,
                                duration="1"), ValueError, "duration must be a number"),
    "simulate too long": (
        lambda: pfcdob.simulate(pfcdob.PFCDOB(MODEL, 0.002, 0.1), pfcdob.BalloonFinger(), 2.0,
                                duration=1e6), ValueError, "samples per run"),
    "finger ts too small": (lambda: pfcdob.BalloonFinger(ts=1e-9), ValueError,
                            "delay line's memory budget"),
    "RunConfig too long": (lambda: rt.RunConfig(ts=0.002, duration=1e6), ValueError,
                           "samples per run"),
}


@pytest.mark.parametrize("case", sorted(API_CASES))
def test_api_rejects_with_a_message_naming_the_argument(case):
    func, exc, message = API_CASES[case]
    with pytest.raises(exc, match=message):
        func()


def test_experiment_config_checks_types_in_the_api_too():
    from pfcdob.paper.config import ExperimentConfig

    with pytest.raises(ValueError, match="dob must be true or false"):
        ExperimentConfig(dob="no")
    with pytest.raises(ValueError, match="experiments must be a list"):
        ExperimentConfig(experiments="step_1")
    with pytest.raises(ValueError, match="missing: time_constant"):
        ExperimentConfig(model={"gain": 30.0, "delay": 0.02})


@pytest.mark.parametrize("kw, match", [
    ({"sinusoid_offset": math.nan}, "sinusoid_offset must be finite"),
    ({"sinusoid_amplitude": math.inf}, "sinusoid_amplitude must be finite"),
    ({"sinusoid_amplitude": -1.0}, "sinusoid_amplitude must be >= 0"),
    ({"identification_amplitude": math.nan}, "identification_amplitude must be finite"),
    ({"identification_amplitude": 0.0}, "identification_amplitude must not be 0"),
    ({"identification_t_step": -0.1}, r"identification_t_step must be in \[0"),
    ({"identification_t_step": 3.0}, r"identification_t_step must be in \[0"),
])
def test_experiment_config_refuses_steps_and_sinusoids_that_cannot_run(kw, match):
    from pfcdob.paper.config import ExperimentConfig

    with pytest.raises(ValueError, match=match):
        ExperimentConfig(**kw)
    ExperimentConfig(identification_amplitude=-0.05, sinusoid_amplitude=0.0)  # these can


# -- the run log on a failing disk ---------------------------------------------------------
class FailingWriter:
    """``os.write`` that writes ``budget`` bytes, then half of the next chunk, then fails."""

    def __init__(self, budget: int, err: int = errno.ENOSPC) -> None:
        self.budget, self.err = budget, err

    def __call__(self, fd: int, data: bytes) -> int:
        if len(data) <= self.budget:
            self.budget -= len(data)
            return os.write(fd, data)
        if self.budget > 0:  # a partial write: the disk fills in the middle of a line
            n = os.write(fd, data[: self.budget])
            self.budget = 0
            return n
        raise OSError(self.err, os.strerror(self.err))


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 0.01  # every row flushes after ten calls
        return self.t


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EIO])
def test_log_write_error_goes_safe_and_leaves_whole_lines(tmp_path, err):
    finger = pfcdob.BalloonFinger(seed=0)
    backend = VirtualBackend(finger)
    ctl = pfcdob.PFCDOB(MODEL, 0.002, 0.1, u_min=finger.u_min, u_max=finger.u_max)
    cfg = rt.RunConfig(ts=0.002, duration=2.0, u_min=finger.u_min, u_max=finger.u_max,
                       safe_command=0.0)
    path = tmp_path / "run.csv"
    log = RunLog(path, {"x": 1}, None, clock=Clock(), writer=FailingWriter(20_000, err))
    res = rt.run_realtime(ctl, backend, 2.0, cfg, log=log, paced=False)
    rep = res.report
    assert rep["stop_reason"].startswith("log write failed")
    assert os.strerror(err) in rep["log_error"]
    assert rep["samples"] < cfg.n_samples  # stopped early...
    assert backend.last_command == 0.0 and rep["safe_command_written"]  # ...and went safe
    text = path.read_text()
    assert text.endswith("\n")  # no partial line
    rows = [ln for ln in text.splitlines() if ln and not ln.startswith("#")][1:]
    assert rows and all(len(r.split(",")) == len(LOG_COLUMNS) for r in rows)
    assert len(text.encode()) <= 20_000


def test_log_write_error_keeps_raising_and_the_report_line_is_tried(tmp_path):
    writer = FailingWriter(10_000)
    log = RunLog(tmp_path / "r.csv", {}, None, writer=writer)
    row = [0.0] * 11 + ["", "control"]
    with pytest.raises(LogWriteError, match="No space left"):
        for _ in range(10_000):
            log.append(row)
            log.flush()
    with pytest.raises(LogWriteError):  # a failed log stays failed: no row after the gap
        log.append(row)
        log.flush()
    writer.budget = 10_000  # some space again: the report line gets written
    log._rows.append("never written\n")
    log.close({"stop_reason": "log write failed"})
    text = (tmp_path / "r.csv").read_text()
    assert text.endswith('"stop_reason": "log write failed"}\n') and "never" not in text


def test_cli_run_with_a_failing_log_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    import pfcdob.hw.runlog as runlog

    real = runlog.RunLog.__init__

    def init(self, *a, **kw):
        real(self, *a, **kw, writer=FailingWriter(30_000))

    monkeypatch.setattr(runlog.RunLog, "__init__", init)
    log = tmp_path / "r.csv"
    code = main(["run", "--gain", "30", "--time-constant", "0.15", "--delay", "0.02",
                 "--duration", "3", "--no-baseline", "--log", str(log), "--quiet"])
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "Traceback" not in cap.err
    assert "No space left on device" in err[0] and "safe command written: True" in err[0]
    assert log.read_text().endswith("\n")


# -- SIGINT and a closed stdout: subprocesses ------------------------------------------
def _cli(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(SRC), "MPLBACKEND": "Agg"}
    return subprocess.Popen([sys.executable, "-c",
                             "import sys; from pfcdob.cli import main; sys.exit(main())", *args],
                            env=env, stderr=subprocess.PIPE, text=True, **kw)


#: the installed console script (``make test`` installs the package into the venv)
SCRIPT = Path(sys.executable).with_name("pfcdob")


@pytest.mark.parametrize("delay", [0.0, 0.01, 0.03, 0.06, 0.1, 0.15, 0.25, 0.4, 0.6, 0.9])
def test_sigint_at_any_point_of_reproduce_is_one_line_and_130(tmp_path, delay, machine_load):
    """Through the console script, from the end of ``import pfcdob`` on: 20 moments, none a
    traceback.

    Before that, the first ~15 ms of a process are the interpreter's own start-up (site,
    .pth files), before any pfcdob code runs: a SIGINT there ends the process by the signal
    or with Python's own traceback; pfcdob installs its handler with its first statements
    (pfcdob/__init__.py). The moments count from the child's own report that pfcdob is
    imported (:func:`_proc.start_when_imported`), so a busy machine does not move them; each
    moment is tried idle and beside two CPU-bound processes (``machine_load``).
    """
    if not SCRIPT.exists():  # pragma: no cover - an install without the console script
        pytest.skip("no pfcdob console script next to the interpreter")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    p = start_when_imported(["reproduce", "--quick", "--out", str(tmp_path / "out")], env,
                            stdout=subprocess.DEVNULL)
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    rc, err = p.finish(timeout=120)
    # reproduce --quick takes seconds: an exit 0 here is a Ctrl-C lost (it was, in the
    # full suite, while a test process could hand the child an ignored SIGINT: see _proc)
    lines = not_import_time(err)
    assert rc == 130, (rc, p.parent_sigint, err)
    assert "Traceback" not in err
    assert lines[-1] == "pfcdob reproduce: interrupted" or lines[-1] == "pfcdob: interrupted"


def test_closed_stdout_ends_quietly():
    p = _cli("simulate", "--json", "--duration", "2", stdout=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before the first byte (like `| head -0`)
    err = p.stderr.read()
    p.wait(timeout=60)
    assert p.returncode == 141 and err == ""


def _simulate_runs(monkeypatch, func) -> None:
    """``pfcdob simulate`` runs ``func(args)`` instead (to provoke what main() must handle)."""
    import pfcdob.cli as cli

    real = cli.build_parser

    def build():
        p = real()
        p._subparsers._group_actions[0].choices["simulate"].set_defaults(func=func)
        return p

    monkeypatch.setattr(cli, "build_parser", build)


def test_main_maps_oserror_to_one_line(capsys, monkeypatch):

    def boom(args):
        raise OSError(errno.EIO, "Input/output error", "x.csv")

    _simulate_runs(monkeypatch, boom)
    line = one_line_error(capsys, ["simulate"])
    assert line == "pfcdob simulate: error: Input/output error: x.csv"


# -- inputs beyond a memory budget, absurd values, wrong shapes (issue: hostile input) ----
@pytest.mark.parametrize("argv, text", [
    (["identify", "--virtual", "--duration", "1e9"], "samples per run"),
    (["identify", "--virtual", "--ts", "1e-9"], "delay line's memory budget"),
    (["identify", "--virtual", "--ts", "1e-6", "--duration", "1e3"], "samples per run"),
    (["serve-plant", "--port", "0", "--ts", "1e-9"], "delay line's memory budget"),
    (["simulate", "--delay", "1e7"], "delay line's memory budget"),
    (["run", "--ts", "1e-6", "--duration", "1"], "cannot be paced below 0.0001 s"),
    (["run", "--reference", "1e6", "--duration", "1"], "outside the valid measurement range"),
    (["run", "--reference", "sin:2:100:1", "--duration", "1"], "outside the valid"),
    (["sweep", "--seed", "-1", "--scenarios", "2"], "--seed: must be an integer >= 0"),
])
def test_hostile_cli_inputs_are_one_line(capsys, argv, text):
    assert text in one_line_error(capsys, argv)


def test_a_huge_model_delay_is_one_line_in_export_c(tmp_path, capsys):
    model = tmp_path / "m.toml"
    model.write_text('format = "pfcdob-model"\nversion = 1\n[model]\ntype = "FOPDT"\n'
                     "gain = 52.8\ntime_constant = 0.385\ndelay = 1e7\n")
    assert "delay line's memory budget" in one_line_error(
        capsys, ["export-c", "--model", str(model), "--tclrt", "0.1", "--out",
                 str(tmp_path / "o")])


def test_model_files_refuse_unknown_tables(tmp_path, capsys):
    model = tmp_path / "m.toml"
    model.write_text('format = "pfcdob-model"\nversion = 1\n[model]\ntype = "FOPDT"\n'
                     "gain = 52.8\ntime_constant = 0.385\ndelay = 0.068\n[limitz]\nu_min = 1\n")
    assert "limitz: unknown field" in one_line_error(capsys, ["identify", "--show", str(model)])


def test_step_takes_any_real_and_refuses_absurd_values_unchanged():
    from decimal import Decimal
    from fractions import Fraction

    a, b = (pfcdob.PFCDOB(MODEL, 0.002, 0.1) for _ in range(2))
    assert a.step(Decimal("2.0"), Fraction(1, 10)) == b.step(2.0, 0.1)
    assert a.step(np.float32(2.0), np.int64(0)) == b.step(2.0, 0.0)
    with pytest.raises(ValueError, match="beyond any physical value"):
        a.step(2.0, 1e300)
    assert a.step(2.0, 0.3) == b.step(2.0, 0.3)  # the refused sample left no trace
    with pytest.raises(TypeError, match="setpoint must be a real number"):
        a.step(True, 0.0)


def test_simulate_names_a_missing_plant_and_a_2d_reference():
    ctl = pfcdob.PFCDOB(MODEL, 0.002, 0.1)
    with pytest.raises(TypeError, match="plant must have ts, step, reset, output"):
        pfcdob.simulate(ctl, None, 2.0, 1.0)
    with pytest.raises(ValueError, match="must be 1-D"):
        pfcdob.simulate(ctl, pfcdob.BalloonFinger(), np.ones((100, 2)), 1.0)


def test_identify_warns_when_the_time_column_looks_like_ms(tmp_path, capsys):
    d = pfcdob.step_test(pfcdob.BalloonFinger(seed=0), 0.05)
    path = tmp_path / "ms.csv"
    path.write_text("t,u,y\n" + "".join(f"{1000 * float(t)!r},{float(u)!r},{float(y)!r}\n"
                                        for t, u, y in zip(d.t, d.u, d.y, strict=True)))
    assert main(["identify", str(path)]) == 0
    cap = capsys.readouterr()
    assert "is the time column in seconds (not ms)?" in cap.out + cap.err
    assert main(["identify", "--virtual"]) == 0
    cap = capsys.readouterr()
    assert "time unit" not in cap.out + cap.err


def test_errors_name_the_argument_or_the_data_at_fault(tmp_path, capsys):
    t = np.arange(1500) * 0.002
    path = tmp_path / "huge.csv"
    path.write_text("t,u,y\n" + "".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r}\n" for a, b, c in
        zip(t, np.where(t >= 0.5, 0.05, 0.0), 1e200 * np.minimum(t, 1.0), strict=True)))
    line = one_line_error(capsys, ["identify", str(path)])
    assert "column 'y' has values up to 1e+200" in line and "--u-min" not in line
    assert "argument --disturbance: must be a finite number" in one_line_error(
        capsys, ["simulate", "--disturbance", "nan"])
    assert "argument --u-min: must be a finite number" in one_line_error(
        capsys, ["identify", "--virtual", "--u-min", "nan"])


def test_an_interrupt_python_cannot_raise_is_delivered_again_quietly(capsys, monkeypatch):
    """A KeyboardInterrupt in a finalizer is 'unraisable': no traceback, the run still stops."""

    class Finalized:
        def __del__(self):
            raise KeyboardInterrupt

    def command(args):
        Finalized()  # finalized at once, where the interrupt cannot propagate
        for _ in range(200):
            time.sleep(0.01)
        return 0

    _simulate_runs(monkeypatch, command)
    assert one_line_error(capsys, ["simulate"], status=130) == "pfcdob simulate: interrupted"


def test_a_library_warning_is_one_line_of_the_command(capsys, monkeypatch):
    """Python prints a warning in two lines (the file, the line number and the category,
    then the code); the command says it in one, as its own, and gives the hook back."""
    import warnings

    def command(args):
        warnings.warn("delay 0.068 s is not a whole number of samples\n at ts=0.4 s",
                      UserWarning, stacklevel=1)
        return 0

    _simulate_runs(monkeypatch, command)
    shown = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main(["simulate"]) == 0
    assert capsys.readouterr().err == ("pfcdob simulate: warning: delay 0.068 s is not a "
                                       "whole number of samples at ts=0.4 s\n")
    assert warnings.showwarning is shown


def test_an_interrupt_that_c_code_prints_and_replaces_is_one_line(capsys, monkeypatch):
    """C code can print an exception itself (``PyErr_Print``, through ``sys.excepthook``) and
    raise another: numba's ``_dispatcher`` module does so when its import of
    ``numba._devicearray`` is interrupted, then raises ImportError (a loaded suite's SIGINT
    test caught the traceback before the one line). ``PyRun_SimpleString`` is such C code:
    it runs a statement and prints what it raised with ``PyErr_Print``. Outside main() the
    same call prints the traceback (the hook is the caller's again)."""
    import ctypes

    run_c = ctypes.pythonapi.PyRun_SimpleString
    run_c.argtypes = [ctypes.c_char_p]
    statement = b"import signal; signal.raise_signal(signal.SIGINT)"

    def command(args):
        assert run_c(statement) == -1  # the SIGINT handler raised, the C code printed it
        raise ImportError("numba._devicearray failed to import")

    _simulate_runs(monkeypatch, command)
    assert one_line_error(capsys, ["simulate"], status=130) == "pfcdob simulate: interrupted"
    assert run_c(b"raise KeyboardInterrupt") == -1  # after main(): printed as before
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyboardInterrupt" in err


@pytest.mark.parametrize("cycle", [True, False], ids=["after-main", "while-main-runs"])
def test_a_finalizer_the_interrupt_left_half_built_fails_quietly(capsys, monkeypatch, cycle):
    """Ctrl-C in the middle of a library's constructor (llvmlite's, in numba's compiler: CI
    saw ``AttributeError: ... no attribute '_as_parameter_'`` after the one line) leaves an
    object whose finalizer fails.

    With a cycle it is finalized by the collector after main() returned (when the
    interpreter exits): the console script stays at its one line, and a main() called
    in-process gets its unraisable hook back, which hears of it. Without one it is
    finalized as the interrupt unwinds (when main() drops the KeyboardInterrupt that held
    its frame), while main() still runs: quiet for both (a loaded suite saw that
    AttributeError as a traceback after the one line)."""
    import gc

    import pfcdob.cli as cli

    class HalfBuilt:
        def __init__(self):
            if cycle:
                self.cycle = self
            signal.raise_signal(signal.SIGINT)  # the CLI's handler raises here
            self.handle = 1

        def __del__(self):
            del self.handle  # AttributeError: __init__ never got here

    def command(args):
        HalfBuilt()
        return 0

    _simulate_runs(monkeypatch, command)
    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)  # restored after the test
    for ending in (False, True):
        seen = []

        def hook(info, seen=seen):
            seen.append(info)

        monkeypatch.setattr(sys, "unraisablehook", hook)
        monkeypatch.setattr(cli, "_is_the_command", lambda ending=ending: ending)
        assert one_line_error(capsys, ["simulate"], status=130) == "pfcdob simulate: interrupted"
        gc.collect()
        # in-process: the caller's hook is back
        assert (sys.unraisablehook is hook) is (not ending)
        heard = [AttributeError] if cycle and not ending else []
        assert [type(u.exc_value) for u in seen] == heard
        assert capsys.readouterr().err == ""


def test_a_ctrl_c_the_moment_main_takes_or_gives_back_sigint_does_not_escape(
        capsys, monkeypatch):
    """A loaded suite saw a Ctrl-C 30 ms after the import end as Python's own traceback and
    status -2: main() installed its SIGINT handler before its ``try`` (and put it back in
    ``finally``), so an interrupt raised between the two escaped it.

    A SIGINT delivered the moment the handler is in is the interrupt's one line and 130;
    one delivered as main() gives the handler back (the command has done its work) ends
    with the command's own status, quietly, and the caller's handler is back."""
    import pfcdob.cli as cli

    _simulate_runs(monkeypatch, lambda args: 0)
    before = signal.getsignal(signal.SIGINT)
    real_signal = signal.signal

    def signal_then_ctrl_c(sig, handler):
        old = real_signal(sig, handler)
        if sig == signal.SIGINT and isinstance(getattr(handler, "__self__", None),
                                               cli._InterruptFlag):
            signal.raise_signal(signal.SIGINT)  # the moment main()'s handler is in
        return old

    monkeypatch.setattr(signal, "signal", signal_then_ctrl_c)
    assert one_line_error(capsys, ["simulate"], status=130) == "pfcdob: interrupted"
    monkeypatch.setattr(signal, "signal", real_signal)
    assert signal.getsignal(signal.SIGINT) is before

    real_restore = cli._InterruptFlag.restore
    calls = []

    def ctrl_c_then_restore(self, ending=False):
        calls.append(ending)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGINT)  # as main() ends, its handler still in
        real_restore(self, ending)

    monkeypatch.setattr(cli._InterruptFlag, "restore", ctrl_c_then_restore)
    assert main(["simulate"]) == 0
    assert capsys.readouterr().err == "" and len(calls) == 2
    assert signal.getsignal(signal.SIGINT) is before


def test_a_ctrl_c_that_python_wraps_in_another_exception_is_still_an_interrupt(
        monkeypatch, capsys):
    """A SIGINT that lands in a class body's ``__set_name__`` (numba's import does this:
    CI saw ``RuntimeError: Error calling __set_name__ ...`` and a traceback) surfaces as
    a RuntimeError caused by the KeyboardInterrupt: one line and 130, as any Ctrl-C."""
    import signal

    import pfcdob.cli.simulate as sim
    from pfcdob.cli import main

    class Interrupted:
        def __set_name__(self, owner, name):
            signal.raise_signal(signal.SIGINT)  # the CLI's handler raises here

    def command(args):
        class Lowering:  # a class body, as numba's
            attr = Interrupted()
        return 0

    monkeypatch.setattr(sim, "run", command)
    assert main(["simulate"]) == 130
    assert capsys.readouterr().err.strip() == "pfcdob simulate: interrupted"

    # an error that is not an interrupt's stays an error (a traceback, not 130)
    def broken(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(sim, "run", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["simulate"])
