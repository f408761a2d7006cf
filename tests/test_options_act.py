"""Every option either acts in the mode it is given in or is refused in one line naming
it (pfcdob.cli.refuse_unused): generated over every option of the command and every mode
of its table, so that an option added later must be placed in the table."""

from __future__ import annotations

import argparse

import pytest

from _options import actions as _actions
from _options import give as _give
from pfcdob.cli import build_parser, main
from pfcdob.cli import identify as identify_cli

# each mode's command line (nothing is read: the refusal comes first)
IDENTIFY_MODES = {
    ("--show", ""): ["--show", "m.toml"],
    ("--static-map", "--virtual"): ["--static-map", "0.1", "--virtual"],
    ("--static-map", "--plant"): ["--static-map", "0.1", "--plant", "udp://127.0.0.1:9"],
    ("--staircase", "DATA.csv"): ["data.csv", "--staircase"],
    ("--staircase", "--virtual"): ["--staircase", "0.02,0.04", "--virtual"],
    ("--staircase", "--plant"): ["--staircase", "0.02,0.04", "--plant", "udp://127.0.0.1:9"],
    ("a step test", "DATA.csv"): ["data.csv"],
    ("a step test", "--virtual"): ["--virtual"],
    ("a step test", "--plant"): ["--plant", "udp://127.0.0.1:9"],
}
#: what chooses the mode and its source (their conflicts have their own messages)
MODE_DESTS = {"show", "static_map", "staircase", "data", "virtual", "plant", "bench"}


def test_every_identify_option_is_in_the_table_and_every_mode_is_tried():
    dests = set(_actions("identify")) - {"func"}
    placed = set().union(*identify_cli.USES.values()) | identify_cli.COMMON
    assert dests - MODE_DESTS <= placed, dests - MODE_DESTS - placed
    assert set(IDENTIFY_MODES) == set(identify_cli.USES)


CASES = [(mode, dest) for mode in IDENTIFY_MODES
         for dest in sorted(set(_actions("identify")) - MODE_DESTS - {"func"})
         if dest not in identify_cli.USES[mode] | identify_cli.COMMON]


@pytest.mark.parametrize("mode, dest", CASES, ids=[f"{m[0]} {m[1]} {d}" for m, d in CASES])
def test_an_option_a_mode_does_not_use_is_refused_naming_it(mode, dest, capsys, tmp_path,
                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    a = _actions("identify")[dest]
    assert main(["identify", *IDENTIFY_MODES[mode], *_give(a)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{a.option_strings[-1]}: no effect with {mode[0]}" in err and "\n" not in err, err
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_the_issue_examples(capsys):
    for argv, words in (
            (["--virtual", "--static-map", "0.1", "--save", "sm.toml"],
             "--save: no effect with --static-map from --virtual"),
            (["d.csv", "--staircase", "--save-data", "copy.csv"],
             "--save-data: no effect with --staircase from DATA.csv")):
        assert main(["identify", *argv]) == 2
        assert words in capsys.readouterr().err


from pfcdob.cli import analyze as analyze_cli  # noqa: E402

ANALYZE_DESIGN = {"--design": ["--design", "d.toml"],
                  "--model": ["--model", "m.toml", "--tclrt", "0.1"]}
ANALYZE_PLANT = {"the virtual finger": [], "--plant-model": ["--plant-model", "p.toml"],
                 "--plant-frf": ["--plant-frf", "f.csv"]}
ANALYZE_MODE_DESTS = {"design", "model", "plant", "plant_model", "plant_frf"}


def test_every_analyze_option_is_in_the_table():
    dests = set(_actions("analyze")) - {"func"} - ANALYZE_MODE_DESTS
    placed = (set().union(*analyze_cli.DESIGN_USES.values(), *analyze_cli.PLANT_USES.values())
              | analyze_cli.COMMON)
    assert dests <= placed, dests - placed
    assert set(ANALYZE_DESIGN) == set(analyze_cli.DESIGN_USES)
    assert set(ANALYZE_PLANT) == set(analyze_cli.PLANT_USES)


A_CASES = [(d, p, dest) for d in ANALYZE_DESIGN for p in ANALYZE_PLANT
           for dest in sorted(set(_actions("analyze")) - {"func", "out"} - ANALYZE_MODE_DESTS)
           if dest not in analyze_cli.DESIGN_USES[d] | analyze_cli.PLANT_USES[p]
           | analyze_cli.COMMON]


@pytest.mark.parametrize("design, plant, dest", A_CASES,
                         ids=[f"{d} {p} {x}" for d, p, x in A_CASES])
def test_an_analyze_option_its_sources_do_not_use_is_refused(design, plant, dest, capsys,
                                                             tmp_path):
    a = _actions("analyze")[dest]
    given = _give(a)
    if dest == "tclrt":
        given = ["--tclrt", "0.2"]
    argv = ["analyze", *ANALYZE_DESIGN[design], *ANALYZE_PLANT[plant], *given, "--out",
            str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert f"{a.option_strings[-1]}: no effect with {design} on {plant}" in err, err
    assert not (tmp_path / "o").exists()


def test_analyze_force_picks_the_measured_operating_points(tmp_path, capsys):
    """--force with --plant-frf: the file's forces it names, or a one-line refusal."""
    import json

    import numpy as np

    import pfcdob
    from pfcdob.modelio import save_model
    from pfcdob.robustness import discrete_response

    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    save_model(tmp_path / "m.toml", m)
    f = np.geomspace(0.2, 100.0, 40)
    g = discrete_response(m.rounded(0.002), 0.002, f)
    (tmp_path / "f.csv").write_text("force,freq_hz,re,im\n" + "".join(
        f"{force},{a!r},{v.real!r},{v.imag!r}\n" for force in (1, 2)
        for a, v in zip(f.tolist(), g.tolist(), strict=True)))
    base = ["analyze", "--model", str(tmp_path / "m.toml"), "--tclrt", "0.1", "--plant-frf",
            str(tmp_path / "f.csv")]
    assert main([*base, "--force", "5", "--out", str(tmp_path / "a")]) == 2
    assert "has operating points 1, 2 N (not 5)" in capsys.readouterr().err
    assert main([*base, "--force", "2", "--out", str(tmp_path / "b")]) == 0
    doc = json.loads((tmp_path / "b" / "analysis.json").read_text())
    assert set(doc["designs"]["pfc_dob"]) == {"2"}
    assert main([*base, "--out", str(tmp_path / "c")]) == 0  # no --force: all the file's
    doc = json.loads((tmp_path / "c" / "analysis.json").read_text())
    assert set(doc["designs"]["pfc_dob"]) == {"1", "2"}


def test_a_watchdog_time_longer_than_the_run_is_refused(tmp_path, capsys):
    """run --watch-grace 100 on a 4 s run would leave the watchdog nothing to judge."""
    for opt in ("--watch-grace", "--watch-window"):
        assert main(["run", "--plant", "virtual", "--duration", "4", opt, "100",
                     "--no-baseline", "--quiet", "--log", str(tmp_path / "r.csv")]) == 2
        err = capsys.readouterr().err.strip()
        assert f"{opt} 100 s: the run lasts 4 s" in err and "\n" not in err, err
    assert not (tmp_path / "r.csv").exists()


# -- the plant's options: taken by the plant's backend, or refused ----------------------------
PLANTS = ("virtual", "udp://127.0.0.1:9", "serial:/dev/pfcdob-test-none")
#: each command's line up to the plant (limits given: a real plant requires them)
PLANT_COMMANDS = {"run": ["--duration", "0.1"], "tune": ["--force", "1"], "check": [],
                  "identify": []}


def _plant_cases():
    from pfcdob.cli.run import PLANT_CONTEXT
    from pfcdob.hw.registry import context_taken

    for command in PLANT_COMMANDS:
        acts = _actions(command)
        for dest, key in PLANT_CONTEXT.items():
            if dest not in acts:
                continue
            for plant in PLANTS:
                yield command, dest, plant, key in context_taken(plant, [key])


@pytest.mark.parametrize("command, dest, plant, taken", list(_plant_cases()))
def test_a_plant_option_its_backend_does_not_take_is_refused(command, dest, plant, taken,
                                                             capsys, tmp_path, monkeypatch):
    """--seed, --baud and --reset-plant in every command that has them, against each
    built-in backend: the one that takes it opens as usual; another is one line and exit
    2 naming the option and the plant, before anything is opened (the virtual finger: its
    seed; UDP: the reset; serial: the baud rate)."""
    monkeypatch.chdir(tmp_path)
    opened = []
    import pfcdob.hw.registry as registry

    monkeypatch.setattr(registry, "open_plant", lambda *a, **kw: opened.append(a) or 1 / 0)
    argv = [command, "--plant", plant, "--u-min", "0", "--u-max", "0.1",
            *PLANT_COMMANDS[command], *_give(_actions(command)[dest])]
    if command == "tune":
        argv += ["--out", str(tmp_path / "t")]
    try:
        rc = main(argv)
    except ZeroDivisionError:  # it reached the backend: the option was not refused
        rc = None
    err = capsys.readouterr().err
    if taken:
        assert "no effect" not in err and opened, err
    else:
        opt = _actions(command)[dest].option_strings[-1]
        assert rc == 2 and not opened, err
        assert err.strip() == (f"pfcdob {command}: error: {opt}: no effect with --plant "
                               f"{plant} (leave it out)")


def test_the_table_of_plant_options_covers_what_each_built_in_backend_takes():
    """The premise of the test above: each built-in backend takes exactly its own."""
    from pfcdob.hw.registry import context_taken

    keys = ("seed", "baudrate", "reset")
    assert [context_taken(p, keys) for p in PLANTS] == [{"seed"}, {"reset"}, {"baudrate"}]
    assert context_taken("virtual?seed=3", keys) == set()  # the URL's own option wins


@pytest.mark.parametrize("argv, inert, source", [
    (["--design", "DESIGN", "--tclrt", "0.05"], "--tclrt", "--design"),
    (["--design", "DESIGN", "--cutoff-hz", "3", "--no-dob"], "--cutoff-hz, --no-dob",
     "--design"),
    (["--design", "DESIGN", "--step-amplitude", "0.03"], "--step-amplitude", "--design"),
    (["--gain", "30", "--time-constant", "0.2", "--delay", "0.02", "--step-amplitude",
      "0.03"], "--step-amplitude", "a model given"),
    (["--model", "m.toml", "--force-model"], "--force-model", "a model given"),
])
def test_run_refuses_what_the_design_source_makes_inert(argv, inert, source, tmp_path,
                                                        capsys, monkeypatch):
    """The design file holds T_CLRT, the cutoff and the DOB flag (they were silently
    replaced by the file's); a model given runs no step test (its options did nothing)."""
    import pfcdob
    from pfcdob.modelio import Design, save_design

    monkeypatch.chdir(tmp_path)
    design = tmp_path / "d.toml"
    save_design(design, Design(pfcdob.FOPDT(30.0, 0.2, 0.02), tclrt=0.1, dob=True,
                               cutoff_hz=3.0, u_min=-0.4, u_max=0.18))
    argv = [str(design) if a == "DESIGN" else a for a in argv]
    assert main(["run", "--duration", "0.1", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"pfcdob run: error: {inert}: no effect with {source}"), err
    assert not list(tmp_path.glob("run-*.csv"))  # nothing ran


# -- tune: offline (--step-csv/--freq-csv) or on a plant ------------------------------------
def test_every_tune_option_is_in_a_mode():
    from pfcdob.cli import tune as tune_cli

    assert set(_actions("tune")) - {"func"} == tune_cli.OFFLINE | tune_cli.ONLINE


def _tune_cases():
    from pfcdob.cli import tune as tune_cli

    for mode, uses, argv in (("offline", tune_cli.OFFLINE, ["--step-csv", "s.csv",
                                                              "--freq-csv", "f.csv"]),
                             ("plant", tune_cli.ONLINE, [])):
        # (--step-csv and --freq-csv choose the mode: given, it is offline)
        for dest in sorted(set(_actions("tune")) - {"func", "step_csv", "freq_csv"} - uses):
            yield mode, argv, dest


@pytest.mark.parametrize("mode, argv, dest", list(_tune_cases()))
def test_a_tune_option_its_mode_does_not_use_is_refused(mode, argv, dest, capsys, tmp_path):
    """--tclrt on a plant (it tries --tclrts there) was ignored; --plant, --seed, the sine
    tests' options offline were ignored: each is one line naming it, before anything runs
    (the files named are not even read)."""
    a = _actions("tune")[dest]
    assert main(["tune", *argv, *_give(a), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{a.option_strings[-1]}: no effect with" in err and "\n" not in err, err
    assert not (tmp_path / "o").exists()


# -- sweep: one design or --grid; --timeout beside --scheduler, --overwrite beside --out -----
def test_every_sweep_option_is_in_a_mode():
    from pfcdob.cli import sweep as sweep_cli

    assert set(_actions("sweep")) - {"func"} == set().union(*sweep_cli.USES.values())


def _sweep_cases():
    from pfcdob.cli import sweep as sweep_cli

    for mode, argv in (("--grid", ["--grid"]), ("one design (no --grid)", [])):
        for dest in sorted(set(_actions("sweep")) - {"func", "grid"} - sweep_cli.USES[mode]):
            yield mode, argv, dest


@pytest.mark.parametrize("mode, argv, dest", list(_sweep_cases()))
def test_a_sweep_option_its_mode_does_not_use_is_refused(mode, argv, dest, capsys):
    """--tclrt with --grid (it sweeps --tclrt-values) and --tclrt-values without it were
    ignored: one line naming the option and the mode, before anything runs."""
    a = _actions("sweep")[dest]
    assert main(["sweep", *argv, *_give(a), "--scenarios", "2", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"pfcdob sweep: error: {a.option_strings[-1]}: no effect with {mode} "
                   "(leave it out)"), err


@pytest.mark.parametrize("dest", ["timeout", "overwrite"])
def test_a_sweep_option_that_needs_another_is_refused_alone(dest, capsys, tmp_path):
    from pfcdob.cli import sweep as sweep_cli

    a = _actions("sweep")[dest]
    assert main(["sweep", *_give(a), "--scenarios", "2", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"pfcdob sweep: error: {a.option_strings[-1]}: no effect without "
                   f"{sweep_cli.NEEDS[dest][1]} (leave it out)"), err


# -- reproduce: what the described experiment does not use -----------------------------------
@pytest.mark.parametrize("argv, config, inert, why", [
    (["--no-dob", "--cutoff-hz", "5"], None, "--cutoff-hz", "without the DOB (--no-dob"),
    (["--no-dob", "--population", "10"], None, "--population", "without the DOB (--no-dob"),
    (["--cutoff-hz", "5", "--population", "0"], "[controller]\ndob = false\n",
     "--cutoff-hz, --population", "without the DOB (dob = false in"),
    (["--force-model"], "[model]\ngain = 40.0\ntime_constant = 0.4\ndelay = 0.05\n",
     "--force-model", "with the model given in"),
])
def test_reproduce_refuses_what_its_experiment_does_not_use(argv, config, inert, why,
                                                           tmp_path, capsys):
    """No PFC+DOB runs (the DOB off) use no Q cutoff and no plant-variation population
    (both study the DOB); a model given in the config has no identification to force.
    Each was silently ignored; now one line and nothing written."""
    if config is not None:
        (tmp_path / "c.toml").write_text(config)
        argv = [*argv, "--config", str(tmp_path / "c.toml")]
    out = tmp_path / "out"
    assert main(["reproduce", "--quick", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"pfcdob reproduce: error: {inert}: no effect {why}"), err
    assert "\n" not in err and not out.exists()



# -- seeds: every --seed is an integer >= 0 (numpy's generators take no negative seed) -------
def _commands_with(dest: str) -> list[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(c for c, p in sub.choices.items() if any(a.dest == dest for a in p._actions))


@pytest.mark.parametrize("command", _commands_with("seed"))
def test_a_negative_seed_is_refused_naming_the_option(command, capsys):
    """It reached numpy as ``expected non-negative integer`` (no option named), or a plant
    URL's error; now argparse's one line for every command that takes --seed."""
    assert len(_commands_with("seed")) >= 9  # premise: the commands are found
    assert main([command, "--seed", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "argument --seed: must be an integer >= 0, got '-1'" in err, err


def test_the_library_refuses_a_negative_seed_in_words():
    import pfcdob

    for make in (lambda: pfcdob.BalloonFinger(seed=-1), lambda: pfcdob.Hand(2, seed=-1)):
        with pytest.raises(ValueError, match="seed must be an integer >= 0"):
            make()
