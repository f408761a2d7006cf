"""The CLI's options as the option tests give them (tests/test_options_act.py,
tests/test_option_tables.py)."""

from __future__ import annotations

import argparse

from pfcdob.cli import build_parser, rest_timeout, seed_int


def actions(command: str) -> dict[str, argparse.Action]:
    """``dest -> action`` of every option of ``command`` (not --help)."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a for a in sub.choices[command]._actions if a.dest not in ("help", "func")}


def give(a: argparse.Action, number: str = "0.0123") -> list[str]:
    """The option with a value other than its default: ``number`` for a number."""
    opt = a.option_strings[-1]
    if a.nargs == 0:
        return [opt]
    if a.choices:
        return [opt, next(c for c in a.choices if c != a.default)]
    if a.type in (int, seed_int):
        return [opt, "7"]
    if a.type is rest_timeout:  # (at least the 0.5 s window that judges rest)
        return [opt, "3"]
    if a.type is not None and a.type is not str:
        return [opt, number]
    return [opt, "/tmp/pfcdob-test-not-written"]
