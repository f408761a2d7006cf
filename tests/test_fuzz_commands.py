"""Whole commands fuzzed (Hypothesis, derandomized: the same examples on every run).

Each command starts from a working command line on files made here (a step-test CSV, a
model file, a run log) and gets one or two of its own options added with random values:
numbers of every size and sign, non-finite ones, text, list forms, and for the options
that name files, the inputs themselves, directories, new names and paths under a file.
Whatever the values, the command

- ends with status 0, 1 or 2 (2: one ``error:`` line on stderr, after at most the
  command's own one-line warnings), never an exception (a traceback), never a numpy
  warning (a number no check stopped), never a warning in Python's two-line form;
- ends within the time a call is given (no hang);
- leaves its input files byte for byte as they were.

(Options a mode does not use are refused by the generated tables of
tests/test_options_act.py; this test runs the commands themselves.) The commands run
in-process in a temporary directory, so that every relative path a random value names
lands there. Left out: those that open a plant by network or serial port and those that
run for minutes by design (``reproduce``, ``sweep``, ``tune`` on a plant, ``check``,
``hand``, ``studio``, ``serve-plant``).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import re
import signal
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pfcdob.cli import build_parser, main

#: seconds one command may take before it counts as a hang (the slowest here, a run
#: paced in real time with its start-up, takes about 2 s on a busy 2-core machine)
HANG_S = 60.0

MODEL = (52.82, 0.3852, 0.068)  # the finger's model: K [N/MPa], T [s], L [s]


class Hang(BaseException):
    """A command ran past :data:`HANG_S` (BaseException: no ``except Exception`` eats it)."""


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """The input files: ``step.csv`` (an FOPDT step test with noise), ``m.toml``, ``fr.csv``
    (its frequency response at 2 N) and ``run.csv`` (a short run on the virtual finger)."""
    from pfcdob.modelio import save_model
    from pfcdob.models import FOPDT

    d = tmp_path_factory.mktemp("fuzz-inputs")
    k, tau, delay = MODEL
    t = np.arange(0, 3.0, 0.002)
    u = np.where(t >= 0.5, 0.05, 0.0)
    s = np.clip(t - 0.5 - delay, 0.0, None)
    y = k * 0.05 * (1 - np.exp(-s / tau)) + np.random.default_rng(0).normal(0, 0.01, t.size)
    (d / "step.csv").write_text("t,u,y\n" + "".join(
        f"{a!r},{b!r},{c!r}\n" for a, b, c in zip(t.tolist(), u.tolist(), y.tolist(),
                                                  strict=True)))
    save_model(d / "m.toml", FOPDT(*MODEL))
    from pfcdob.robustness import discrete_response

    f = np.geomspace(0.5, 50.0, 10)
    g = discrete_response(FOPDT(*MODEL), 0.002, f)
    (d / "fr.csv").write_text("force,freq_hz,re,im\n" + "".join(
        f"2,{a!r},{v.real!r},{v.imag!r}\n" for a, v in zip(f.tolist(), g.tolist(),
                                                          strict=True)))
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", "--plant", "virtual", "--model", str(d / "m.toml"), "--tclrt",
                     "0.1", "--duration", "0.3", "--no-baseline", "--log", str(d / "run.csv"),
                     "--quiet"]) == 0
    return d


#: each command's working line (``{d}``: the directory of the inputs, copied per example)
BASES = {
    "identify": ["identify", "step.csv"],
    "simulate": ["simulate", "--duration", "1"],
    "export-c": ["export-c", "--model", "m.toml", "--tclrt", "0.1", "--out", "c"],
    "analyze": ["analyze", "--model", "m.toml", "--tclrt", "0.1", "--out", "a"],
    "plot": ["plot", "run.csv", "--out", "plots"],
    "tune": ["tune", "--step-csv", "step.csv", "--freq-csv", "fr.csv", "--u-min", "-0.4",
             "--u-max", "0.2", "--force", "2", "--out", "t", "--no-progress"],
    "run": ["run", "--plant", "virtual", "--model", "m.toml", "--tclrt", "0.1",
            "--duration", "0.1", "--no-baseline", "--log", "new.csv", "--quiet"],
}
INPUTS = ("step.csv", "m.toml", "fr.csv", "run.csv")
#: options left out of a command's fuzz, and why
LEFT_OUT = {
    # the network and serial plants (an address that answers nothing waits its timeout)
    "identify": {"plant", "bench", "virtual", "channels"},
    "run": {"plant", "bench", "baud", "channels", "status"},
    "tune": {"plant", "bench", "baud"},
}
#: options whose valid values run for as long as they say: given only short ones
SHORT = {("run", "duration"), ("run", "watch_grace"), ("run", "watch_window"),
         ("identify", "duration"), ("identify", "hold"), ("identify", "rest_timeout"),
         ("identify", "ramp_time")}

NUMBERS = st.one_of(
    st.sampled_from(["0", "-0", "1", "-1", "0.5", "2", "-3.96e-1", "1e-300", "-1e-300",
                     "1e308", "-1e308", "1e400", "nan", "inf", "-inf", "7", "1000",
                     "0.002", "1e-9", "0x10", "1_000", " 1", "", "e", "1,2", "-"]),
    st.floats(-1e4, 1e4, allow_nan=False).map(repr),
    st.floats(1e-3, 10.0).map(repr),  # most options' working range
    st.integers(-10**6, 10**6).map(str))
LISTS = st.lists(st.sampled_from(["0", "-1", "0.5", "2", "1e308", "nan", "-0.02", "x", ""]),
                 max_size=4).map(",".join)
PATHS = st.sampled_from([*INPUTS, "new.csv", "new.toml", "new.png", "out", "a", "c", "t", "plots",
                         "sub/", "step.csv/x.csv", "missing/dir/x.csv", ".", "", " ",
                         "a b.csv", "x" * 300, "/dev/null"])
TEXT = st.one_of(st.text(max_size=12), st.sampled_from(["step:1", "step:1:0.1", "sin:1:2",
                                                        "1", "-1", "nonfinite@0.05",
                                                        "timeout@0.02:3", "t", "y", "u"]))
SHORT_NUMBERS = st.one_of(st.sampled_from(["0", "-1", "nan", "inf", "1e308", "0.05", "x"]),
                          st.floats(-1.0, 0.2, allow_nan=False).map(repr))


def _is_path(a: argparse.Action) -> bool:
    meta = (a.metavar or "") if isinstance(a.metavar, str) else ""
    return any(m in meta for m in ("FILE", "DIR", "PATH", ".csv", ".toml", ".png")) or \
        a.dest in {"log", "report", "out", "model", "design", "control", "save",
                   "save_data", "plot", "show", "data", "run"}


def _values(command: str, a: argparse.Action) -> st.SearchStrategy[list[str]]:
    opt = a.option_strings[-1]
    if a.nargs == 0:
        return st.just([opt])
    if (command, a.dest) in SHORT:
        vals = SHORT_NUMBERS
    elif a.choices:
        vals = st.one_of(st.sampled_from(sorted(a.choices)), TEXT)
    elif _is_path(a):
        vals = PATHS
    elif a.type is not None and a.type is not str:
        vals = NUMBERS
    else:
        vals = st.one_of(LISTS, NUMBERS, TEXT)
    if a.nargs in ("+", "*"):
        return st.lists(vals, min_size=1, max_size=3).map(lambda v: [opt, *v])
    # the = form for values that would read as an option
    return vals.map(lambda v: [f"{opt}={v}"] if v.startswith("-") else [opt, v])


def _options(command: str) -> list[argparse.Action]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [a for a in sub.choices[command]._actions if a.option_strings
            and a.dest not in {"help"} | LEFT_OUT.get(command, set())]


def _extras(command: str) -> st.SearchStrategy[list[str]]:
    one = st.one_of(*(_values(command, a) for a in _options(command)))
    return st.lists(one, min_size=1, max_size=2).map(lambda xs: [w for x in xs for w in x])


#: the options that name a file the command reads
READS = {"--model", "--design", "--bank", "--bench", "--show", "--plant-model",
         "--plant-frf", "--step-csv", "--freq-csv"}


def _read_files(argv: list[str]) -> set[str]:
    """The input files named in ``argv``: its positional file and the READS options'."""
    named = {argv[1]} if len(argv) > 1 and not argv[1].startswith("-") else set()
    for i, word in enumerate(argv):
        opt, eq, value = word.partition("=")
        if opt in READS:
            named.update([value] if eq else argv[i + 1:i + 2])
    return {Path(n).name for n in named if n}


#: a warning as the command says it (one line)
WARNING = re.compile(r"^(pfcdob [\w-]+: )?warning: ")
#: a warning in Python's own form (file, line, category; its code on the next line)
PYTHON_WARNING = re.compile(r"\.py:\d+: \w*Warning: ")


def _as_python_shows(message, category, filename, lineno, file=None, line=None):
    """Python's own printing of a warning (pytest records them instead)."""
    import sys

    (file or sys.stderr).write(warnings.formatwarning(message, category, filename, lineno,
                                                      line))


def _on_alarm(signum, frame):
    raise Hang


def _run(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    old = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
                warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.simplefilter("error", RuntimeWarning)  # numpy's overflow, 0/0, ...
            warnings.showwarning = _as_python_shows  # not pytest's record: as the console
            rc = main(argv)
    except Hang:
        pytest.fail(f"pfcdob {' '.join(argv)}: still running after {HANG_S:g} s")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return rc, err.getvalue()


EXAMPLES = {"identify": 40, "simulate": 40, "export-c": 40, "analyze": 25, "plot": 10,
            "run": 25, "tune": 15}


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(BASES))
def test_a_command_with_random_options_ends_in_a_status_or_one_line(command, inputs,
                                                                    tmp_path_factory,
                                                                    monkeypatch):
    import shutil

    @settings(max_examples=EXAMPLES[command], derandomize=True, deadline=None,
              database=None, suppress_health_check=list(HealthCheck))
    @given(extra=_extras(command))
    def check(extra):
        d = tmp_path_factory.mktemp("fuzz")
        for name in INPUTS:
            shutil.copy(inputs / name, d / name)
        before = {name: _sha(d / name) for name in INPUTS}
        monkeypatch.chdir(d)
        argv = [*BASES[command], *extra]
        rc, err = _run(argv)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc in (0, 1, 2), (argv, rc, err)
        assert "Traceback" not in err, (argv, err)
        errors = [ln for ln in lines if "error:" in ln]
        if rc == 2:  # one error line; before it, if anything, the command's own warnings
            assert len(errors) == 1 and errors[0] == lines[-1], (argv, lines)
            assert all(WARNING.match(ln) for ln in lines[:-1]), (argv, lines)
        assert not [ln for ln in lines if PYTHON_WARNING.search(ln)], (argv, lines)
        read = _read_files(argv)
        for name, sha in before.items():
            path = d / name
            if path.is_file() and _sha(path) == sha:
                continue
            # only a file the command does not read, replaced as asked (--overwrite)
            assert "--overwrite" in argv and name not in read, (argv, f"{name} was changed")

    check()


def test_the_harness_sees_a_warning_as_the_console_shows_it(inputs, monkeypatch, tmp_path):
    """The premise of the warning checks: a library warning reaches the harness's stderr
    (not pytest's record), in the command's one-line form. A delay of 1.36 samples is
    rounded to 1, and said."""
    import shutil

    shutil.copy(inputs / "m.toml", tmp_path / "m.toml")
    monkeypatch.chdir(tmp_path)
    rc, err = _run([*BASES["export-c"], "--ts", "0.05"])
    lines = err.splitlines()
    assert rc == 0 and len(lines) == 1 and WARNING.match(lines[0]), lines
    assert "delay 0.068 s is not a whole number of samples at ts=0.05 s" in lines[0]
