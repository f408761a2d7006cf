"""``pfcdob reproduce``: the paper's experiments on the virtual finger, with a report."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from pfcdob.cli import CLIError, check_output_dir, refuse_inert, seed_int

_ALIASES = {"1": "step_1", "2": "step_2", "3": "step_3", "sin": "sinusoid",
            "steps": "step_1,step_2,step_3"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's experiments on the virtual finger and write a report",
        description="Identify the virtual finger, design PFC and PFC+DOB from the identified "
        "model, run the paper's step and sinusoid experiments (and a SIMC PI baseline), and "
        "write figures, runs/*.csv, metrics.json and report.html.",
    )
    p.add_argument("--out", default="pfcdob-report", help="output directory "
                   "(default ./pfcdob-report); written whole when the run completes, files "
                   "pfcdob did not write are kept")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier run in --out")
    p.add_argument("--config", metavar="FILE.toml", help="experiment description (TOML)")
    p.add_argument("--tclrt", type=float, help="PFC T_CLRT [s] (default 0.10)")
    p.add_argument("--cutoff-hz", type=float,
                   help="DOB Q-filter cutoff [Hz] (default 9.549: the paper's eq. 11 as "
                   "printed, 60 rad/s; 60 reads it as a 60 Hz -3 dB frequency)")
    p.add_argument("--seed", type=seed_int, help="noise seed (default 0)")
    p.add_argument("--noise", type=float, help="sensor noise std [N] (default: the finger's)")
    p.add_argument("--references", metavar="LIST",
                   help="experiments to run, comma-separated from step_1,step_2,step_3,sinusoid "
                   "(aliases 1,2,3,sin,steps)")
    p.add_argument("--no-dob", action="store_true", help="run PFC alone (no PFC+DOB runs)")
    p.add_argument("--no-pid", action="store_true", help="skip the PI baseline")
    p.add_argument("--preview", action=argparse.BooleanOptionalAction, default=None,
                   help="give PFC the future setpoint in every experiment (--no-preview: in "
                   "none); default: held for the steps (unannounced), previewed for the "
                   "sinusoid (a planned trajectory, eq. 2)")
    p.add_argument("--quick", action="store_true", help="short runs, same design")
    p.add_argument("--population", type=int, default=None,
                   help="fingers in the plant-variation population (default 1000; quick "
                   "100; 0: none)")
    p.add_argument("--no-variation", action="store_true",
                   help="run the experiments on the nominal finger (as at its step test), "
                   "not on the declared experiment plant")
    p.add_argument("--force-model", action="store_true",
                   help="design even if the identification's checks have findings")
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout at the end")
    p.set_defaults(func=run)


def _experiments(text: str) -> tuple[str, ...]:
    names: list[str] = []
    for raw in text.split(","):
        item = raw.strip()
        if not item:
            continue
        names.extend(_ALIASES.get(item, item).split(","))
    if not names:
        raise CLIError("--references: empty list")
    return tuple(dict.fromkeys(names))


#: what every reproduce uses
COMMON = {"out", "overwrite", "config", "tclrt", "seed", "noise", "references", "no_dob",
          "no_pid", "preview", "quick", "no_variation", "json"}
#: the options each kind of experiment uses (the rest are refused in one line); an option
#: added to reproduce must be placed here (tests/test_options_act.py)
USES: dict[str, set[str]] = {
    "the DOB and an identification": COMMON | {"cutoff_hz", "population", "force_model"},
    "the DOB and the config's model": COMMON | {"cutoff_hz", "population"},
    "no DOB and an identification": COMMON | {"force_model"},
    "no DOB and the config's model": COMMON,
}


def _refuse_inert(args: argparse.Namespace, cfg: Any) -> None:
    """Options the described experiment would not use: one line, exit 2.

    Without the DOB (``--no-dob``, or ``dob = false`` in ``--config``) there are no
    PFC+DOB runs, so no Q cutoff and no plant-variation population (both study the DOB);
    with the model given in ``--config`` there is no identification to force.
    """
    given = getattr(args, "given", {})
    model = "an identification" if cfg.model is None else "the config's model"
    kind = f"{'the DOB' if cfg.dob else 'no DOB'} and {model}"
    if not cfg.dob:
        refuse_inert([given[d] for d in ("cutoff_hz", "population")
                      if d in given and d not in USES[kind]],
                     "without the DOB (" + ("--no-dob" if args.no_dob else
                                            f"dob = false in {args.config}")
                     + ": no PFC+DOB runs)")
    if cfg.model is not None:
        refuse_inert([given[d] for d in ("force_model",) if d in given and d not in USES[kind]],
                     f"with the model given in {args.config} (no identification)")
    from pfcdob.cli import refuse_unused

    refuse_unused(args, USES[kind], kind)  # (anything else a later option leaves unused)


def run(args: argparse.Namespace) -> int:
    from pfcdob.paper.experiments import ExperimentConfig, load_config

    try:
        quick = args.quick
        cfg = ExperimentConfig()
        if args.config:
            cfg, q = load_config(args.config)
            quick = quick or q
        over: dict[str, Any] = {}
        for opt, key in (("tclrt", "tclrt"), ("cutoff_hz", "cutoff_hz"), ("seed", "seed"),
                         ("noise", "noise")):
            if getattr(args, opt) is not None:
                over[key] = getattr(args, opt)
        if args.references:
            over["experiments"] = _experiments(args.references)
        if args.no_dob:
            over["dob"] = False
        if args.no_pid:
            over["pid"] = False
        if args.preview is not None:
            over["preview"] = args.preview
        if args.no_variation:
            over["experiment_plant"] = {}
        cfg = replace(cfg, **over)
        _refuse_inert(args, cfg)
        if quick:
            _say_quick(args, cfg)
            cfg = cfg.quick()
        if args.population is not None:  # after --quick: an explicit size wins
            cfg = replace(cfg, population=args.population)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    check_output_dir(args.out, "--out")
    from pfcdob._outdir import OutputExists, staged_output

    out = Path(args.out)
    try:
        with staged_output(out, overwrite=args.overwrite,
                           names=("metrics.json", "report.html")) as stage:
            res = _run_staged(args, cfg, stage, out)
    except OutputExists as exc:
        raise CLIError(str(exc)) from None
    res.out = out
    res.files = [out / f.relative_to(stage) for f in res.files]
    _summary(res)
    if args.json:
        print(json.dumps(json.loads((res.out / "metrics.json").read_text()), indent=2))
    return 0


def _run_staged(args: argparse.Namespace, cfg: Any, stage: Path, out: Path) -> Any:
    """The experiments into the staging directory, with a progress bar."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from pfcdob.paper.experiments import run_reproduce

    console = Console(stderr=True)
    with Progress(TextColumn("[bold]reproduce[/]"), BarColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=console, transient=True) as prog:
        task = prog.add_task("identification", total=1.0)

        def progress(label: str, frac: float) -> None:
            prog.update(task, completed=frac, description=label)

        try:
            return run_reproduce(cfg, stage, progress=progress, force_model=args.force_model)
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        except KeyboardInterrupt:
            console.print(f"interrupted: finished runs are in {out}.interrupted/runs; {out} "
                          "is as it was")
            raise


def _say_quick(args: argparse.Namespace, cfg: Any) -> None:
    """Say what ``--quick`` replaces in the ``--config`` file (nothing said without a file)."""
    changed = cfg.quick_overrides()
    if args.quick and args.config and changed:
        what = ", ".join(f"{k} {a:g} -> {b:g}" for k, (a, b) in changed.items())
        print(f"pfcdob reproduce: note: --quick overrides {args.config}: {what}",
              file=sys.stderr)


def _f(v: Any, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, str):
        return v
    return f"{v:.3g}{unit}"


def _summary(res: Any) -> None:
    from rich.console import Console
    from rich.table import Table

    from pfcdob.paper.constants import CONTROLLER_LABELS
    from pfcdob.paper.report import paper_comparison

    con = Console()
    m = res.model
    con.print(f"identified model: K = {m.gain:.4g} N/MPa, T = {m.time_constant:.4g} s, "
              f"L = {m.delay:.4g} s")
    met = res.metrics
    t = Table(title="pfcdob reproduce: virtual finger")
    for col in ("experiment", "controller", "settling 5 %", "overshoot", "IAE",
                "max |e|", "RMS e"):
        t.add_column(col, justify="left" if col in ("experiment", "controller") else "right")
    for key, per in met["step"].items():
        for c, v in per.items():
            t.add_row(f"step {met['step_references'].get(key, key):g} N", CONTROLLER_LABELS[c],
                      _f(v["settling_time"], " s"), _f(v["overshoot_pct"], " %"), _f(v["iae"]),
                      "", "")
    for c, v in met["sinusoid"].items():
        t.add_row("sinusoid", CONTROLLER_LABELS[c], "", "", "", _f(v["max_error"], " N"),
                  _f(v["rms_error"], " N"))
    con.print(t)
    p = Table(title="paper vs this run (calibrated: PFC alone; prediction: PFC+DOB)")
    for col in ("quantity", "kind", "paper", "this run", "verdict"):
        p.add_column(col, justify="right" if col in ("paper", "this run") else "left")
    for r in paper_comparison(met):
        p.add_row(r["quantity"], r["kind"], _f(r["paper"]), _f(r["this_run"]), r["verdict"])
    con.print(p)
    n_runs = len(list(res.out.glob("runs/*.csv")))
    con.print(f"wrote {res.out}/report.html, metrics.json and {n_runs} run logs "
              f"in {res.wall_time:.1f} s")
