"""Fuzzing where input enters (Hypothesis, derandomized: the same examples on every run):
random bytes as a CSV file, and random values for every option of every command's
parser, give a result or a one-line refusal; never another exception."""

from __future__ import annotations

import argparse
import contextlib
import io
import warnings

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pfcdob._csvio import CSVError, read_columns
from pfcdob.cli import build_parser

SETTINGS = settings(max_examples=300, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])

# text close to what the readers meet: digits, signs, separators, names, quotes, BOMs
PIECES = [*"0123456789.,-+eE \t\r\n#\"'tuyxnaif", "\ufeff", "inf", "nan", "t,u,y\n", "t,u\n"]
CSV_TEXT = st.lists(st.sampled_from(PIECES), max_size=120).map("".join)


@SETTINGS
@given(data=st.one_of(st.binary(max_size=400), CSV_TEXT.map(lambda s: s.encode())))
def test_any_bytes_are_read_or_refused_in_one_line(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fuzz") / "x.csv"
    path.write_bytes(data)
    for kw in ({}, {"increasing": "t", "min_rows": 2},
               {"empty_is_nan": True, "finite": False, "drop_cut_last": True,
                "text": ("y",)}):
        try:
            with warnings.catch_warnings():  # a dropped cut last line is said, and allowed
                warnings.simplefilter("ignore", UserWarning)
                tab = read_columns(path, ["t", "u"], **kw)
        except CSVError as exc:
            assert "\n" not in str(exc) and str(path) in str(exc)
        else:
            assert set(tab.columns) >= {"t", "u"} and len(tab) == len(tab.lines)
    assert path.read_bytes() == data  # an input is never changed


def _value_actions() -> list[tuple[str, argparse.Action, argparse.ArgumentParser]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [(name, a, p) for name, p in sub.choices.items() for a in p._actions
            if a.option_strings and a.nargs is None and a.dest != "help"]


ACTIONS = _value_actions()
VALUES = st.one_of(st.text(max_size=20), st.floats(allow_nan=True).map(repr),
                   st.integers().map(str),
                   st.lists(st.floats(width=32).map(repr), max_size=4).map(",".join))


@pytest.mark.parametrize("command, action, parser", ACTIONS,
                         ids=[f"{c} {a.option_strings[-1]}" for c, a, _ in ACTIONS])
def test_any_option_value_is_parsed_or_refused_in_one_line(command, action, parser):
    opt = action.option_strings[-1]
    required = [(a, a.required) for a in (*parser._actions,
                                           *parser._mutually_exclusive_groups)]

    @settings(max_examples=25, derandomize=True, deadline=None, database=None)
    @given(value=VALUES)
    def check(value):
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            try:
                parser.parse_args([f"{opt}={value}"])
            except SystemExit as exc:
                assert exc.code == 2
                lines = err.getvalue().strip().splitlines()
                assert len(lines) == 1 and "error:" in lines[0], lines

    try:
        for a, _ in required:
            a.required = False
        check()
    finally:
        for a, r in required:
            a.required = r
