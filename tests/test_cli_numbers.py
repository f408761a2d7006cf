"""Every option that takes a value takes a negative number in any form float() reads.

argparse alone takes ``-3`` and ``-0.396`` as values but ``-3.96e-1``, ``-inf`` or a list
``-0.02,0.02`` as unknown options. The test is generated over every command's parser and
every option with one value, so that an option added later is covered too.
"""

from __future__ import annotations

import argparse

import pytest

from pfcdob.cli import NEGATIVE_NUMBERS, CLIError, build_parser, comma_floats, finite_float, main

FORMS = ["-3.96e-1", "-3.96E-01", "-0.396", "-.5", "-5.", "-4", "-1_000.5", "-inf",
         "-Infinity", "-nan", "-0.02,0.02", "-1e-3,-2,3", "-1,,2"]
NOT_NUMBERS = ["--u-min", "-x", "-1e", "-e5", "-1,a", "-", "-1.2.3", "-0x10", "--5"]


def _value_options() -> list[tuple[str, argparse.Action, argparse.ArgumentParser]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.option_strings and a.nargs is None and not a.choices and a.const is None \
                    and not isinstance(a, argparse._HelpAction | argparse._VersionAction):
                out.append((name, a, p))
    return out


def test_the_pattern_reads_what_float_reads():
    for s in FORMS:
        assert NEGATIVE_NUMBERS.match(s), s
        for part in s.split(","):
            if part:
                float(part)
    for s in NOT_NUMBERS:
        assert not NEGATIVE_NUMBERS.match(s), s


OPTIONS = _value_options()


@pytest.mark.parametrize("command, action, parser", OPTIONS,
                         ids=[f"{c} {a.option_strings[-1]}" for c, a, _ in OPTIONS])
def test_every_option_takes_every_negative_form(command, action, parser):
    """Parsed by the command's own parser, required options relaxed: the value arrives (an
    int option gets integers; what its type refuses is refused by the type, in one line)."""
    opt = action.option_strings[-1]
    forms = ["-4", "-1_000"] if action.type is int else FORMS
    required = [(a, a.required) for a in (*parser._actions,
                                           *parser._mutually_exclusive_groups)]
    try:
        for a, _ in required:
            a.required = False
        for form in forms:
            for argv in ([opt, form], [f"{opt}={form}"]):
                try:
                    ns = parser.parse_args(argv)
                except SystemExit:  # the type refused the value: not what this is about
                    if action.type in (None, str):
                        raise
                    continue
                got = getattr(ns, action.dest)
                if isinstance(action, argparse._AppendAction):
                    got = got[-1]
                want = form if action.type in (None, str) else action.type(form)
                assert got == want or (got != got and want != want), (argv, got)
    finally:
        for a, r in required:
            a.required = r


def test_a_negative_e_notation_limit_reaches_the_command(tmp_path, capsys):
    """The issue's example, end to end: --u-min -3.96e-1 is the limit, not an option."""
    log = tmp_path / "run.csv"
    rc = main(["run", "--plant", "virtual", "--duration", "0.2", "--u-min", "-3.96e-1",
               "--u-max", "1.8e-1", "--log", str(log), "--no-baseline", "--quiet",
               "--no-status"])
    err = capsys.readouterr().err
    assert "expected one argument" not in err and "unrecognized" not in err, err
    assert rc in (0, 1)
    from pfcdob.hw.runlog import read_log_header

    cfg = read_log_header(log)["config"]
    assert (cfg["run"]["u_min"], cfg["run"]["u_max"]) == (-0.396, 0.18)


NUMBERS = [(c, a, p) for c, a, p in OPTIONS if a.type is finite_float]


def test_every_float_option_is_a_finite_float():
    """No option is read by plain float(): nan or inf would pass it (none means anything)."""
    assert NUMBERS and not [a for _, a, _ in OPTIONS if a.type is float]


@pytest.mark.parametrize("command, action, parser", NUMBERS,
                         ids=[f"{c} {a.option_strings[-1]}" for c, a, _ in NUMBERS])
def test_every_number_option_refuses_non_finite_values_in_one_line(command, action, parser,
                                                                   capsys):
    opt = action.option_strings[-1]
    for bad in ("nan", "inf", "-inf", "1e999"):
        with pytest.raises(SystemExit) as e:
            parser.parse_args([opt, bad])
        assert e.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert f"argument {opt}" in last and "finite number" in last, last


def test_number_lists_refuse_non_finite_values():
    for bad in ("1,nan", "inf", "-inf,2", "1e999"):
        with pytest.raises(CLIError, match="every value must be a finite number"):
            comma_floats(bad, "--force")
    assert comma_floats("-3.96e-1, 2,", "--force") == [-0.396, 2.0]
