"""Calibrate the virtual finger and its experiment plant on the paper's PFC-alone observations.

    PYTHONPATH=src python tools/calibrate_finger.py [--n-global 512] [--n-local 12]
        [--local-size 48] [--seed 0] [--out docs/calibration.md] [--no-search]
        [--targets O0,O1,O2,O4] [--range NAME=LO:HI ...]

Runs :func:`pfcdob.paper.calibration.search` from the first-guess finger
(``FIRST_GUESS``: physics before any run) with no variation: the parameters in
``SEARCH_RANGES`` (all marked "assumption") and the experiment plant's
variation (``VARIATION_RANGES``), each within its documented range, scored on
O0, O1, O2 and O4 with the priors' and the variation's penalties (the DOB
never runs; O3 is reported, not calibrated). It prints the chosen set and the
observations table and writes both, with the table of the shipped defaults
(``FingerParams()`` and ``EXPERIMENT_PLANT``), to ``--out``. The search is
deterministic: the same arguments give the same result bit for bit, whatever
the shipped defaults are. ``--no-search`` only tabulates the shipped defaults.

What-if studies (never the shipped calibration): ``--targets`` scores other
observations (O3 among them), ``--range NAME=LO:HI`` adds a parameter to the
search (or replaces its range), e.g. ``--range reg_slew=0.2:10 --out what_if.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pfcdob.finger import FingerParams
from pfcdob.paper import calibration as cal
from pfcdob.paper.config import ExperimentConfig
from pfcdob.paper.variation import EXPERIMENT_PLANT, PlantVariation


def first_guess() -> FingerParams:
    """The finger before calibration: every searched parameter at its first guess."""
    return FingerParams(**{k: v for k, (v, _why) in cal.FIRST_GUESS.items()})


def parameter_rows(params: FingerParams, ranges: dict) -> list[str]:
    """Markdown rows: parameter, range, first guess, value, its move and an edge flag."""
    rows = []
    for k, (lo, hi, why) in ranges.items():
        v = getattr(params, k)
        g = cal.FIRST_GUESS.get(k, (None, ""))[0]
        move = f"x{v / g:.2f}" if g else "—"
        edge = " **at the range's edge**" if cal.at_edge(v, lo, hi) else ""
        rows.append(f"| `{k}` | {lo:g}-{hi:g} | {g if g is not None else '—'} | {v:.6g} | "
                    f"{move}{edge} | {why} |")
    return rows


def variation_rows(var: PlantVariation) -> list[str]:
    from pfcdob.paper.variation import STORIES

    if not var:
        return ["(none: the experiments run on the nominal finger)"]
    rows = ["| parameter | change | story |", "|---|---|---|"]
    for k, (how, v) in var.changes.items():
        what = f"x{v:.4g}" if how == "scale" else f"+{1000 * v:.3g} ms" if k.endswith(
            "delay") else f"{v:+.4g}"
        rows.append(f"| `{k}` | {how} {what} | {STORIES[k]} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-global", type=int, default=512)
    ap.add_argument("--n-local", type=int, default=12)
    ap.add_argument("--local-size", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("docs/calibration.md"))
    ap.add_argument("--no-search", action="store_true")
    ap.add_argument("--targets", default=",".join(cal.CALIBRATED),
                    help="observations to score, comma-separated (default: O0,O1,O2,O4)")
    ap.add_argument("--range", action="append", default=[], metavar="NAME=LO:HI",
                    help="add a finger parameter to the search, or replace its range")
    args = ap.parse_args(argv)
    if args.no_search and (args.range or args.targets != ",".join(cal.CALIBRATED)):
        print("calibrate_finger: --targets and --range shape a search; --no-search runs none",
              file=sys.stderr)
        return 2
    for name in ("n_global", "n_local", "local_size"):
        if getattr(args, name) < (1 if name != "n_local" else 0):
            print(f"calibrate_finger: --{name.replace('_', '-')} must be a positive integer",
                  file=sys.stderr)
            return 2
    targets = tuple(t.strip() for t in args.targets.split(",") if t.strip())
    ranges = dict(cal.SEARCH_RANGES)
    try:
        for item in args.range:
            name, _, span = item.partition("=")
            lo, _, hi = span.partition(":")
            ranges[name.strip()] = (float(lo), float(hi), "added for this study (--range)")
    except ValueError:
        print(f"calibrate_finger: --range must be NAME=LO:HI, got {item!r}", file=sys.stderr)
        return 2
    lines = ["# Calibration of the virtual finger", "",
             "Written by `tools/calibrate_finger.py` (see `docs/finger.md`, section "
             "Calibration). PFC alone throughout; the DOB never runs. The step test runs on "
             "the nominal finger, the experiments on the experiment plant (the nominal "
             "finger with the variation below).", ""]
    if not args.no_search:
        t0 = time.perf_counter()
        try:
            res = cal.search(first_guess(), n_global=args.n_global, n_local=args.n_local,
                             local_size=args.local_size, seed=args.seed, progress=print,
                             ranges=ranges, targets=targets, base_variation=PlantVariation({}))
        except ValueError as exc:
            print(f"calibrate_finger: {exc}", file=sys.stderr)
            return 2
        wall = time.perf_counter() - t0
        obs = res.observations
        print(f"{res.evaluated} candidates in {wall:.1f} s, score {res.score:.4f}")
        print("chosen:", {k: float(f"{getattr(res.best, k):.6g}") for k in ranges})
        print("variation:", res.variation)
        full = cal.observations(res.best, variation=res.variation)
        print(full.table())
        viol = cal._score(obs, targets, ranges, priors=False)
        lines += [f"## Search (seed {args.seed}, {args.n_global} global + {args.n_local} "
                  f"local rounds of {args.local_size}: {res.evaluated} candidates, "
                  f"{wall:.0f} s)", "",
                  f"Score {res.score:.4f}: violations of {', '.join(targets)} "
                  f"{viol:.4f} (0: every one met), priors "
                  f"{cal.prior_penalty(res.best, ranges):.4f},"
                  f" variation {cal._variation_cost(res.variation):.4f}.", "",
                  "| parameter | range | first guess | chosen | moved | reason for the range |",
                  "|---|---|---|---|---|---|", *parameter_rows(res.best, ranges), "",
                  "Experiment plant (the variation since the step test):", "",
                  *variation_rows(res.variation), "", full.table(), ""]
    obs = cal.observations(FingerParams(), ExperimentConfig(), EXPERIMENT_PLANT)
    print("shipped defaults:", obs.met())
    print(obs.table())
    lines += ["## The shipped defaults (`FingerParams()`, `EXPERIMENT_PLANT`)", "",
              "| parameter | range | first guess | shipped | moved | reason for the range |",
              "|---|---|---|---|---|---|", *parameter_rows(FingerParams(), cal.SEARCH_RANGES),
              "", "Experiment plant:", "", *variation_rows(EXPERIMENT_PLANT), "",
              obs.table(), ""]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
