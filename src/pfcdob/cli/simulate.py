"""``pfcdob simulate``: PFC vs PFC+DOB on a linear plant, from the command line."""

from __future__ import annotations

import argparse
import math

from pfcdob._jsonio import dumps
from pfcdob.cli import CLIError
from pfcdob.dob import PAPER_CUTOFF_HZ


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate PFC and PFC+DOB on an FOPDT plant (model mismatch, input disturbance)",
        description="Design PFC (and the DOB) from a nominal FOPDT model, run both against a "
        "true FOPDT plant with a step reference and an input disturbance, print metrics.",
    )
    p.add_argument("--gain", type=float, default=30.0, help="nominal gain K [N/MPa]")
    p.add_argument("--time-constant", type=float, default=0.15, help="nominal T [s]")
    p.add_argument("--delay", type=float, default=0.02, help="nominal dead time L [s]")
    p.add_argument("--true-gain-factor", type=float, default=1.2,
                   help="true gain = factor x nominal (model mismatch)")
    p.add_argument("--disturbance", type=float, default=0.01,
                   help="input disturbance step [MPa] at half the run")
    p.add_argument("--setpoint", type=float, default=2.0, help="step reference [N]")
    p.add_argument("--tclrt", type=float, default=0.1, help="T_CLRT [s]")
    p.add_argument("--cutoff-hz", type=float, default=PAPER_CUTOFF_HZ,
                   help="Q-filter cutoff [Hz] (default 9.549: the paper's 60 rad/s)")
    p.add_argument("--ts", type=float, default=0.002, help="sample time [s]")
    p.add_argument("--duration", type=float, default=3.0, help="run length [s]")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


#: one mode, every option acts (tests/test_options_act.py runs each); an option added to
#: simulate must be placed here
USES: dict[str, set[str]] = {
    "simulate": {"gain", "time_constant", "delay", "true_gain_factor", "disturbance",
                 "setpoint", "tclrt", "cutoff_hz", "ts", "duration", "json"},
}


def run(args: argparse.Namespace) -> int:
    import pfcdob

    for name in ("gain", "time_constant", "delay", "true_gain_factor", "disturbance",
                 "setpoint", "tclrt", "cutoff_hz", "ts", "duration"):
        v = getattr(args, name, None)
        if v is not None and not math.isfinite(v):
            raise CLIError(f"--{name.replace('_', '-')} must be a finite number, got {v!r}")

    try:
        nominal = pfcdob.FOPDT(args.gain, args.time_constant, args.delay)
        true = pfcdob.FOPDT(args.gain * args.true_gain_factor, args.time_constant, args.delay)
        t_dist = args.duration / 2

        def dist(t: float) -> float:
            return args.disturbance if t >= t_dist else 0.0

        out = {}
        for name, use in (("pfc", False), ("pfc_dob", True)):
            ctl = pfcdob.PFCDOB(nominal, args.ts, args.tclrt, cutoff_hz=args.cutoff_hz, dob=use)
            plant = pfcdob.LTIPlant(true, args.ts, disturbance=dist)
            res = pfcdob.simulate(ctl, plant, args.setpoint, args.duration)
            first = res.t < t_dist
            m = pfcdob.metrics.step_metrics(res.t[first], res.r[first], res.y[first])
            after = ~first
            m["disturbance_iae"] = float(
                sum(abs(res.r[after] - res.y[after])) * args.ts
            )
            out[name] = m
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(dumps(out, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"step to {args.setpoint:g} N, input disturbance at {t_dist:g} s")
    table.add_column("metric")
    table.add_column("PFC", justify="right")
    table.add_column("PFC+DOB", justify="right")
    for key in ("settling_time", "settling_time_2pct", "overshoot_pct", "iae",
                "steady_state_error", "disturbance_iae"):
        a, b = out["pfc"][key], out["pfc_dob"][key]
        table.add_row(key, *("-" if math.isnan(v) else f"{v:.4g}" for v in (a, b)))
    Console().print(table)
    return 0
