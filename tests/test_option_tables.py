"""Every command has a table of the options each of its modes uses (``USES`` in its
module), every option of its parser is placed in it, and an option is either used by the
mode it is given in or refused in one line naming it (``cli.refuse_unused``).

Generated over the commands (a new command without a table fails here), over each
command's options (a new option must be placed) and over its modes. The one-mode
commands' tables say "everything acts": for them each option is given with a value other
than its default and must change what the command does (its output, or what it hands
to the plant, the server or the browser), measured against the command without it.
"""

from __future__ import annotations

import argparse
import importlib
import json
import socket
from pathlib import Path

import pytest

from _options import actions as _actions
from _options import give
from pfcdob.cli import COMMANDS, main


def _module(command: str):
    return importlib.import_module(f"pfcdob.cli.{command}")


def _placed(mod) -> set[str]:
    return (set().union(*mod.USES.values()) | getattr(mod, "COMMON", set())
            | getattr(mod, "MODE_OPTIONS", set()))


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_places_every_option_in_its_table(name):
    mod = _module(name)
    assert isinstance(getattr(mod, "USES", None), dict) and mod.USES, \
        f"pfcdob.cli.{name} has no USES table of its modes' options"
    dests = set(_actions(name.replace("_", "-")))
    assert dests <= _placed(mod), f"not placed in {name}.USES: {dests - _placed(mod)}"
    assert _placed(mod) <= dests, f"stale names in {name}.USES: {_placed(mod) - dests}"


def _give(a: argparse.Action) -> list[str]:
    return give(a, "0.75")


def _refused(capsys, argv: list[str], opt: str) -> str:
    assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip()
    assert f"{opt}: no effect" in err and "\n" not in err, err
    return err


# -- export-c: a design file, a model, a bank; with --channels a bank of one design --------
def _files(tmp_path: Path) -> dict[str, str]:
    import pfcdob
    from pfcdob.modelio import Design, save_design, save_model

    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    save_model(tmp_path / "m.toml", m)
    save_design(tmp_path / "d.toml", Design(m, tclrt=0.1, u_min=-0.4, u_max=0.18))
    return {"m": str(tmp_path / "m.toml"), "d": str(tmp_path / "d.toml")}


EXPORT_MODES = {
    "--design": ["--design", "D"],
    "--design and --channels": ["--design", "D", "--channels", "2"],
    "--model": ["--model", "M", "--tclrt", "0.1"],
    "--model and --channels": ["--model", "M", "--tclrt", "0.1", "--channels", "2"],
    "--bank": ["--bank", "D"],
}
EXPORT_CHOOSERS = {"design", "model", "bank", "channels"}


def test_the_export_c_modes_are_the_table():
    from pfcdob.cli import export_c

    assert set(EXPORT_MODES) == set(export_c.USES)


_EXPORT_CASES = [(m, d) for m in EXPORT_MODES for d in sorted(
    set(_actions("export-c")) - EXPORT_CHOOSERS - _module("export_c").USES[m])]


@pytest.mark.parametrize("mode, dest", _EXPORT_CASES, ids=[f"{m} {d}" for m, d in _EXPORT_CASES])
def test_an_export_c_option_its_mode_does_not_use_is_refused(mode, dest, tmp_path, capsys):
    f = _files(tmp_path)
    argv = [{"D": f["d"], "M": f["m"]}.get(a, a) for a in EXPORT_MODES[mode]]
    a = _actions("export-c")[dest]
    _refused(capsys, ["export-c", *argv, *_give(a), "--out", str(tmp_path / "o")],
             a.option_strings[-1])
    assert not (tmp_path / "o").exists()


def test_export_c_save_design_acts_on_a_bank_of_one_design(tmp_path, capsys):
    """``--model M --channels 2 --save-design F`` wrote no F (the bank path ignored it)."""
    from pfcdob.modelio import load_design

    f = _files(tmp_path)
    assert main(["export-c", "--model", f["m"], "--tclrt", "0.1", "--channels", "2",
                 "--u-min", "-0.4", "--u-max", "0.18", "--save-design",
                 str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")]) == 0
    d = load_design(tmp_path / "s.toml")
    assert (d.tclrt, d.u_min, d.u_max, d.model.gain) == (0.1, -0.4, 0.18, 52.8)
    capsys.readouterr()
    # and it is checked like every output: not replaced without --overwrite
    assert main(["export-c", "--model", f["m"], "--tclrt", "0.2", "--channels", "2",
                 "--save-design", str(tmp_path / "s.toml"), "--out",
                 str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--save-design" in err and "--overwrite" in err and "\n" not in err, err
    assert load_design(tmp_path / "s.toml").tclrt == 0.1 and not (tmp_path / "o2").exists()


# -- run: the source of the design ---------------------------------------------------------
RUN_MODES = {"--design": ["--design", "D"], "a model given": ["--model", "M"],
             "a step test": []}
RUN_CHOOSERS = {"design", "model", "gain", "time_constant", "delay"}


def test_the_run_modes_are_the_table():
    from pfcdob.cli import run

    assert set(RUN_MODES) == set(run.USES)
    assert set(RUN_CHOOSERS) == {"design", *run.MODEL_SOURCES}


_RUN_CASES = [(m, d) for m in RUN_MODES for d in sorted(
    set(_actions("run")) - RUN_CHOOSERS - _module("run").USES[m])]


@pytest.mark.parametrize("mode, dest", _RUN_CASES, ids=[f"{m} {d}" for m, d in _RUN_CASES])
def test_a_run_option_its_design_source_does_not_use_is_refused(mode, dest, tmp_path, capsys,
                                                                monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = _files(tmp_path)
    argv = [{"D": f["d"], "M": f["m"]}.get(a, a) for a in RUN_MODES[mode]]
    a = _actions("run")[dest]
    _refused(capsys, ["run", *argv, *_give(a), "--duration", "0.1", "--quiet", "--log",
                      str(tmp_path / "r.csv")], a.option_strings[-1])
    assert not (tmp_path / "r.csv").exists()


@pytest.mark.parametrize("argv, words", [
    (["--model", "M"], "--model M holds one model, not a model map"),
    (["--gain", "30", "--time-constant", "0.2", "--delay", "0.02"],
     "--gain/--time-constant/--delay give one model, not a model map"),
])
def test_run_schedule_on_one_model_is_refused(argv, words, tmp_path, capsys, monkeypatch):
    """``--schedule measurement`` with one model ran unscheduled and said nothing."""
    monkeypatch.chdir(tmp_path)
    f = _files(tmp_path)
    argv = [f["m"] if a == "M" else a for a in argv]
    assert main(["run", *argv, "--schedule", "measurement", "--duration", "0.1", "--quiet",
                 "--no-baseline", "--log", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert words.replace(" M ", f" {f['m']} ") in err and "\n" not in err, err
    assert not (tmp_path / "r.csv").exists()


# -- reproduce: with or without the DOB, an identification or the config's model -----------
def _reproduce_argv(kind: str, tmp_path: Path) -> list[str]:
    argv = ["--no-dob"] if kind.startswith("no DOB") else []
    if kind.endswith("the config's model"):
        (tmp_path / "c.toml").write_text("[model]\ngain = 40.0\ntime_constant = 0.4\n"
                                         "delay = 0.05\n")
        argv += ["--config", str(tmp_path / "c.toml")]
    return argv


_REPRO_CASES = [(k, d) for k in _module("reproduce").USES for d in sorted(
    set(_actions("reproduce")) - {"no_dob", "config"} - _module("reproduce").USES[k])]


@pytest.mark.parametrize("kind, dest", _REPRO_CASES, ids=[f"{k} {d}" for k, d in _REPRO_CASES])
def test_a_reproduce_option_its_experiment_does_not_use_is_refused(kind, dest, tmp_path,
                                                                   capsys):
    a = _actions("reproduce")[dest]
    out = tmp_path / "out"
    _refused(capsys, ["reproduce", "--quick", *_reproduce_argv(kind, tmp_path), *_give(a),
                      "--out", str(out)], a.option_strings[-1])
    assert not out.exists()


def test_the_reproduce_kinds_are_each_reached():
    """The premise of the test above: each kind of the table has a case (none is dead)."""
    assert {k for k, _ in _REPRO_CASES} == set(_module("reproduce").USES) - {
        "the DOB and an identification"}


# -- rest timeouts: one type for every command ---------------------------------------------
@pytest.mark.parametrize("command", ["check", "identify", "tune"])
def test_a_rest_timeout_shorter_than_the_judged_window_is_refused(command, capsys):
    """The wait lasts at least one judged window (0.5 s): ``--rest-timeout 0.01`` waited
    0.5 s and said nothing. Now argparse's one line, in every command that has it."""
    assert "rest_timeout" in _actions(command)
    assert main([command, "--rest-timeout", "0.01"]) == 2
    err = capsys.readouterr().err.strip()
    assert "argument --rest-timeout: must be at least 0.5 s" in err and "\n" not in err, err


@pytest.mark.parametrize("command", ["check", "identify", "tune"])
def test_a_rest_timeout_shorter_than_twenty_samples_is_refused_before_the_plant(
        command, capsys, tmp_path, monkeypatch):
    """At --ts 0.05 the judged window is 20 samples (1 s): 0.6 s passed argparse and was
    refused by the library after the plant was opened, without naming the option."""
    import pfcdob.hw.registry as registry

    monkeypatch.setattr(registry, "open_plant", lambda *a, **kw: 1 / 0)
    argv = [command, "--plant", "virtual", "--ts", "0.05", "--rest-timeout", "0.6"]
    assert main([*argv, *(["--out", str(tmp_path / "t")] if command == "tune" else [])]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("--rest-timeout: rest timeout 0.6 s is shorter than the window that "
                        "judges rest (1 s): give at least 1 s"), err


def test_the_library_refuses_a_rest_timeout_shorter_than_its_window():
    from pfcdob.rest import wait_for_rest

    class Still:
        ts = 0.05  # 20 samples: a window of 1 s

        def step(self, u):
            return 0.0

    with pytest.raises(ValueError, match=r"rest timeout 0.6 s is shorter than the window "
                       r"that judges rest \(1 s\)"):
        wait_for_rest(Still(), 0.0, timeout=0.6)
    assert wait_for_rest(Still(), 0.0, timeout=1.0).at_rest


# -- the one-mode commands: each option, given, changes what the command does --------------
SIMULATE_VALUES = {"gain": "40", "time_constant": "0.2", "delay": "0.03",
                   "true_gain_factor": "1.0", "disturbance": "0.02", "setpoint": "1.5",
                   "tclrt": "0.15", "cutoff_hz": "5", "ts": "0.001", "duration": "2"}


def _simulate(capsys, *argv: str) -> str:
    assert main(["simulate", *argv]) == 0
    return capsys.readouterr().out


def test_every_simulate_option_changes_the_result(capsys):
    from pfcdob.cli import simulate

    assert set(SIMULATE_VALUES) | {"json"} == simulate.USES["simulate"]
    base = json.loads(_simulate(capsys, "--json"))
    for dest, value in SIMULATE_VALUES.items():
        a = _actions("simulate")[dest]
        assert value != str(a.default)
        got = json.loads(_simulate(capsys, "--json", a.option_strings[-1], value))
        assert got != base, f"{a.option_strings[-1]} {value} changed nothing"
    table = _simulate(capsys)
    assert "PFC+DOB" in table and not table.lstrip().startswith("{")


def _hand(capsys, out: Path, *argv: str) -> tuple[int, dict | None]:
    rc = main(["hand", "--channels", "2", "--out", str(out), *argv])
    capsys.readouterr()
    doc = json.loads((out / "hand.json").read_text()) if rc == 0 else None
    return rc, doc


@pytest.mark.slow
def test_every_hand_option_changes_the_experiment(tmp_path, capsys):
    from pfcdob.cli import hand

    values = {"channels": "3", "seed": "1", "spread": "0.05"}
    assert set(values) | {"out", "overwrite"} == hand.USES["the coupling experiment"]
    _, base = _hand(capsys, tmp_path / "base")
    for dest, value in values.items():
        opt = _actions("hand")[dest].option_strings[-1]
        rc, doc = _hand(capsys, tmp_path / dest, opt, value)
        assert rc == 0 and doc != base, f"{opt} {value} changed nothing"
    assert json.loads((tmp_path / "channels" / "hand.json").read_text())["channels"] == 3
    # --out is where it writes (above); --overwrite is what lets it write there again
    assert _hand(capsys, tmp_path / "base")[0] == 2
    assert _hand(capsys, tmp_path / "base", "--overwrite")[1] == base


def _logs(tmp_path: Path) -> dict[str, Path]:
    """A one-channel log and a log of two channels (``pfcdob run``'s)."""
    logs = {"a run log": tmp_path / "one.csv", "a multi-channel log": tmp_path / "two.csv"}
    for plant, log in zip(("virtual", "virtual-hand:2"), logs.values(), strict=True):
        assert main(["run", "--plant", plant, "--duration", "0.4", "--reference",
                     "step:1:0.1", "--quiet", "--no-status", "--log", str(log)]
                    + (["--no-baseline"] if plant == "virtual" else [])) in (0, 1)
    return logs


def test_every_plot_option_acts_on_both_kinds_of_log(tmp_path, capsys):
    from pfcdob.cli import plot

    logs = _logs(tmp_path)
    assert set(logs) == set(plot.USES)
    capsys.readouterr()
    metrics = []
    for mode, log in logs.items():
        assert plot.USES[mode] == {"run", "out", "overwrite"}
        out = tmp_path / f"out-{log.stem}"
        assert main(["plot", str(log), "--out", str(out)]) == 0, mode
        made = sorted(p.name for p in out.iterdir())
        assert made == [f"{log.stem}.png", f"{log.stem}_metrics.json"], made
        assert not (log.parent / f"{log.stem}.png").exists()  # not beside the log
        assert main(["plot", str(log), "--out", str(out)]) == 2  # there already
        assert "--overwrite" in capsys.readouterr().err
        assert main(["plot", str(log), "--out", str(out), "--overwrite"]) == 0
        metrics.append((out / f"{log.stem}_metrics.json").read_text())
    assert metrics[0] != metrics[1]  # the log given is the one read


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_every_studio_option_acts(tmp_path, capsys, monkeypatch):
    """The server is not started (``uvicorn.Server.run`` is replaced): what each option
    changes is the page's address, the browser opened and the model it starts from."""
    pytest.importorskip("uvicorn")
    import uvicorn

    from pfcdob.cli import studio

    f = _files(tmp_path)
    opened: list[str] = []
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets=None: None)
    monkeypatch.setattr("webbrowser.open", lambda url, *a, **kw: opened.append(url))

    def lines(*argv: str) -> list[str]:
        assert main(["studio", *argv]) == 0
        return capsys.readouterr().out.splitlines()

    base = lines("--port", "0")
    assert base[0].startswith("studio: http://127.0.0.1:") and "token" not in base[0]
    assert "identified on the virtual finger" in base[1] and not opened
    port = _free_port()
    got = {
        "model": lines("--port", "0", "--model", f["m"]),
        "design": lines("--port", "0", "--design", f["d"]),
        "virtual": lines("--port", "0", "--virtual"),
        "host": lines("--port", "0", "--host", "localhost"),
        "port": lines("--port", str(port)),
        "token": lines("--port", "0", "--token", "abc123"),
        "open": lines("--port", "0", "--open"),
    }
    assert set(got) == set().union(*studio.USES.values())
    assert f"model file {f['m']}" in got["model"][1]
    assert f"design file {f['d']}" in got["design"][1]
    assert got["virtual"][1] == base[1]  # --virtual names the default source explicitly
    assert got["host"][0].startswith("studio: http://localhost:")
    assert got["port"][0] == f"studio: http://127.0.0.1:{port}/"
    assert got["token"][0].endswith("/?token=abc123")
    assert opened == [got["open"][0].removeprefix("studio: ")]
    assert main(["studio", "--virtual", "--model", f["m"]]) == 2  # one source
    capsys.readouterr()


def test_every_serve_plant_option_acts(monkeypatch, capsys):
    """What each option hands to the server: the plant (its ts, noise, seed, fingers),
    the address, the free-run time and the duration (the server is a recorder)."""
    import numpy as np

    import pfcdob.hw.backends as backends
    from pfcdob.cli import serve_plant

    made: list[dict] = []

    class Recorder:
        def __init__(self, plant, host, port, free_run_after=None, channels=None):
            u = 0.02 if channels is None else np.full(channels, 0.02)
            ys = [np.asarray(plant.step(u), dtype=float) for _ in range(50)]
            made.append({"ts": plant.ts, "y": np.stack(ys), "host": host, "port": port,
                         "free_run_after": free_run_after, "channels": channels})
            self.address, self.last_command = (host, port), 0.0
            self.stop_event = None
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def serve(self, duration):
            made[-1]["duration"] = duration
            return {}

    monkeypatch.setattr(backends, "PlantServer", Recorder)
    values = {"host": "0.0.0.0", "port": "4700", "ts": "0.001", "seed": "3", "noise": "0.05",
              "free_run_after": "0.01", "duration": "1.5", "channels": "2"}
    assert set(values) == set().union(*serve_plant.USES.values())

    def served(*argv: str) -> dict:
        assert main(["serve-plant", "--port", "4701", *argv]) == 0
        capsys.readouterr()
        return made[-1]

    def differs(a: dict, b: dict) -> bool:
        return any(not np.array_equal(a[k], b[k]) if k == "y" else a[k] != b[k] for k in a)

    for mode, extra in (("one finger", []), ("--channels", ["--channels", "3"])):
        base = served(*extra)
        for dest in sorted(serve_plant.USES[mode]):
            if dest == "channels" and mode == "--channels":
                continue
            opt = _actions("serve-plant")[dest].option_strings[-1]
            got = served(*extra, opt, values[dest])
            assert differs(got, base), f"{mode}: {opt} {values[dest]} changed nothing"
    noisy = served("--channels", "2", "--noise", "0.05")["y"]
    quiet = served("--channels", "2", "--noise", "0")["y"]
    assert np.ptp(np.diff(quiet, axis=0)) < 0.5 * np.ptp(np.diff(noisy, axis=0))


def test_every_check_option_acts(tmp_path, monkeypatch, capsys):
    """What each option hands to the commissioning (``hw.check.commission`` records, with
    one real result of the virtual finger) and to the output."""
    import pfcdob.cli._plant_progress as progress
    import pfcdob.hw.check as hw_check
    from pfcdob.cli import check

    real = hw_check.commission
    calls: list[dict] = []
    result: list = []

    def recorder(backend, ts, limits, **kw):
        if not result:
            result.append(real(backend, ts, limits, **{**kw, "loop_seconds": 0.2}))
        if len(result) == 1 and calls:  # a fresh finger's (not the real check's) reading
            backend.write(0.0)
        calls.append({"ts": ts, "limits": limits, "reading": backend.read(0.0),
                      **{k: v for k, v in kw.items() if k != "tick"}})
        return result[0]

    enabled: list[bool] = []
    real_progress = progress.plant_progress

    def recording_progress(*a, enabled: bool = True, **kw):
        enabled_list.append(enabled)
        return real_progress(*a, enabled=False, **kw)

    enabled_list = enabled
    monkeypatch.setattr(hw_check, "commission", recorder)
    monkeypatch.setattr(progress, "plant_progress", recording_progress)
    (tmp_path / "b.toml").write_text('plant = "virtual"\nu_min = -0.4\nu_max = 0.18\n'
                                     'safe_command = 0.01\n')
    values = {"u_min": "-0.3", "u_max": "0.1", "safe_command": "0.005", "pulse": "0.01",
              "ts": "0.001", "loop_seconds": "2", "rest_timeout": "3",
              "bench": str(tmp_path / "b.toml"), "seed": "4"}

    def checked(*argv: str) -> tuple[dict, bool, str]:
        rc = main(["check", *argv])
        out = capsys.readouterr().out
        assert rc in (0, 1), out
        return calls[-1], enabled[-1], out

    base, base_progress, base_out = checked("--plant", "virtual")
    assert base_progress and base_out.startswith("check virtual")
    for dest, value in values.items():
        opt = _actions("check")[dest].option_strings[-1]
        argv = [opt, value] if dest == "bench" else ["--plant", "virtual", opt, value]
        call, _, _ = checked(*argv)
        if dest == "seed":  # the finger's seed: its noise, so a fresh finger's reading
            other, _, _ = checked("--plant", "virtual", opt, "5")
            assert call["reading"] != other["reading"]
            continue
        assert call != base, f"{opt} {value} changed nothing"
    _, on, out = checked("--plant", "virtual", "--no-progress")
    assert not on
    _, on, out = checked("--plant", "virtual", "--json")
    assert not on and json.loads(out)["verdict"] in ("ok", "fail")
    # --plant is the plant; --baud is the serial plant's (tests/test_options_act.py)
    assert {"plant", "baud", "json", "no_progress"} | set(values) == check.USES["a plant"]
