"""``--bench FILE``: a bench file's values as the command's options (pfcdob.hw.bench).

A command that moves a plant (run, tune, identify, check) takes ``--bench``. Its
options that a bench file also holds (``--plant``, ``--u-min``, ``--u-max``,
``--safe-command``, ``--ts``, ``--hold-samples``) default to None in the parser;
:func:`apply_bench` fills each from the bench file, else from the command's default.
Given both, they must agree, except that ``--u-min``/``--u-max`` may narrow the
bench's range (never widen it): one line and exit 2 otherwise.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from pfcdob.cli import CLIError

__all__ = ["BENCH_KEYS", "PLANT_HELP", "add_bench_option", "apply_bench"]

#: the --help of --plant
PLANT_HELP = ("virtual | udp://HOST:PORT | serial:DEVICE | python:MODULE:CLASS | a "
              "registered SCHEME:ADDRESS, each with ?key=value options (docs/hardware.md)")

#: bench file key -> command-line option
BENCH_KEYS = {"plant": "--plant", "u_min": "--u-min", "u_max": "--u-max",
              "safe_command": "--safe-command", "ts": "--ts",
              "hold_samples": "--hold-samples"}


def add_bench_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bench", default=None, metavar="FILE.toml",
                   help="the bench file: plant URL, limits, safe command, --ts, "
                   "--hold-samples and unit conversions (docs/hardware.md)")


def apply_bench(args: argparse.Namespace, **defaults: Any) -> Any:
    """Fill the bench-file options of ``args`` (module docstring); return the Bench or None.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options; those of :data:`BENCH_KEYS` the command has are filled.
    **defaults
        The command's own default of each option without a bench file (an option
        missing here and from the file stays None: e.g. the limits).
    """
    from pfcdob.hw.bench import BenchFileError, load_bench

    bench = None
    path = getattr(args, "bench", None)
    if path:
        try:
            bench = load_bench(path)
        except BenchFileError as exc:
            raise CLIError(f"--bench {exc}") from None
    args.bench_obj = bench
    for key, opt in BENCH_KEYS.items():
        if not hasattr(args, key):
            continue
        given = getattr(args, key)
        filed = getattr(bench, key, None) if bench is not None else None
        if given is None:
            value = filed if filed is not None else defaults.get(key)
        elif filed is None:
            value = given
        elif key in ("u_min", "u_max"):
            narrower = given >= filed if key == "u_min" else given <= filed
            if not (math.isfinite(given) and narrower):
                raise CLIError(f"{opt} {given:g} widens the bench file's {key} {filed:g} "
                               f"({path}): the command line may only narrow its limits")
            value = given
        elif given != filed:
            raise CLIError(f"{opt} {given} and the bench file's {key} = {filed!r} ({path}) "
                           "disagree: give it in one place")
        else:
            value = given
        setattr(args, key, value)
    return bench
