"""``pfcdob hand``: the coupling experiment on a virtual hand (docs/hand.md)."""

from __future__ import annotations

import argparse
import base64
import html
import io
import math
from pathlib import Path
from typing import Any

from pfcdob._jsonio import atomic_open, write_json
from pfcdob.cli import CLIError, check_output_dir, finite_float, seed_int

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "hand", help="the coupling experiment on a virtual hand (N fingers, one supply)",
        description="N virtual fingers fed by one supply: identify each (a pulse, the others "
        "held at 1 N), design PFC and PFC+DOB per finger (the paper's T_CLRT and Q), then "
        "each finger in turn steps 1 -> 3 -> 1 N while the others hold 1 N, and a grasp "
        "(all 0 -> 2 N). The same on the hand with the supply coupling off. Writes "
        "hand.json and hand.html.")
    p.add_argument("--channels", type=int, default=4, help="fingers (2-16, default 4)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the fingers and the noise")
    p.add_argument("--spread", type=finite_float, default=0.1,
                   help="relative spread of the fingers' parameters (default 0.1)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier hand.json")
    p.set_defaults(func=cmd_hand)


#: one mode, every option acts (tests/test_options_act.py); an option added to hand must
#: be placed here
USES: dict[str, set[str]] = {"the coupling experiment": {"channels", "seed", "spread", "out",
                                                         "overwrite"}}


def cmd_hand(args: argparse.Namespace) -> int:
    from pfcdob._outdir import OutputExists, staged_output
    from pfcdob.hand.experiment import coupling_experiment

    if not 2 <= args.channels <= 16:
        raise CLIError(f"--channels must be from 2 to 16, got {args.channels}")
    if not 0.0 <= args.spread < 1.0:
        raise CLIError(f"--spread must be in [0, 1), got {args.spread:g}")
    check_output_dir(args.out, "--out")
    out = Path(args.out)
    try:
        x = coupling_experiment(args.channels, seed=args.seed, spread=args.spread)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    summary = x.to_dict()
    try:
        with staged_output(out, overwrite=args.overwrite,
                           names=("hand.json", "hand.html")) as stage:
            write_json(stage / "hand.json", summary)
            with atomic_open(stage / "hand.html", "w") as fh:
                fh.write(page(x))
    except OutputExists as exc:
        raise CLIError(str(exc)) from None
    _print(summary)
    print(f"wrote {out / 'hand.json'} and {out / 'hand.html'}")
    return 0


def _print(d: dict[str, Any]) -> None:
    n = d["channels"]
    print(f"hand: {n} fingers, one supply (set {d['supply']['p_set']:g} MPa, lowest "
          f"{d['supply']['min_pressure']:.3f} MPa)")
    for where, block in (("coupled", d), ("uncoupled", d["uncoupled"])):
        for name, label in (("pfc", "PFC"), ("pfc_dob", "PFC+DOB")):
            dev = block["coupling"][name]["max_deviation"]
            ts = block["grasp"][name]["settling_time"]
            print(f"  {where:9s} {label:8s} held fingers' largest deviation "
                  f"{max(dev):.3f} N (mean {sum(dev) / n:.3f}); grasp settles in "
                  f"{_fmt(max(ts))} s at the slowest")


def _fmt(v: float) -> str:
    return "never" if not math.isfinite(v) else f"{v:.3f}"


def _figure(x: Any) -> str:
    """The first finger's event: the held fingers with PFC and PFC+DOB, coupled and not."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from pfcdob.hand import experiment as ex

    ts = x.ts
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    tr = x.traces
    m = int(round((ex.UP + ex.BACK) / ts))
    lead = int(round(ex.BACK / ts))
    t = np.arange(lead + m) * ts
    for name, style in (("pfc", "C0"), ("pfc_dob", "C3")):
        f = tr["coupled"][name][:lead + m]
        axes[0].plot(t, f[:, 0], style, lw=1.2, label=f"finger 0, {name}")
        axes[1].plot(t, f[:, 1:].mean(axis=1), style, lw=1.2, label=f"{name}, coupled")
        u = tr["uncoupled"][name][:lead + m]
        axes[1].plot(t, u[:, 1:].mean(axis=1), style, lw=0.8, ls="--",
                     label=f"{name}, uncoupled")
        axes[2].plot(t, tr["coupled"][f"{name}_supply"][:lead + m], style, lw=1.2,
                     label=name)
    axes[0].set_title("the stepping finger")
    axes[1].set_title("the held fingers (mean)")
    axes[2].set_title("supply pressure")
    for ax, unit in zip(axes, ("N", "N", "MPa"), strict=True):
        ax.set_xlabel("time [s]")
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def page(x: Any) -> str:
    """hand.html: the experiment's tables and figure (self-contained)."""
    d = x.to_dict()
    n = d["channels"]
    rows = []
    for where, block in (("coupled", d), ("uncoupled", d["uncoupled"])):
        for name, label in (("pfc", "PFC"), ("pfc_dob", "PFC+DOB")):
            dev = block["coupling"][name]["max_deviation"]
            rms = block["coupling"][name]["rms_deviation"]
            st = block["grasp"][name]["settling_time"]
            rows.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in (
                where, label, ", ".join(f"{v:.3f}" for v in dev),
                ", ".join(f"{v:.4f}" for v in rms), ", ".join(_fmt(v) for v in st))) + "</tr>")
    models = "".join(
        f"<tr><td>{m['channel']}</td><td>{m['gain']:.2f}</td><td>{m['time_constant']:.3f}"
        f"</td><td>{m['delay']:.3f}</td><td>"
        + ", ".join(f"{c['channel']}: {c['peak']:+.3f} N at {c['time']:.2f} s"
                    for c in m["coupling"]) + "</td></tr>" for m in d["models"])
    sup = ", ".join(f"{k} {v:g}" for k, v in d["supply"].items())
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>pfcdob hand</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}
img{{max-width:100%}}table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 8px}}</style>
</head><body><h1>A hand of {n} fingers on one supply</h1>
<p>Each finger in turn steps {d['design']['hold_n']:g} &rarr; {d['design']['top_n']:g}
&rarr; {d['design']['hold_n']:g} N while the others hold {d['design']['hold_n']:g} N;
then a grasp (every finger 0 &rarr; {d['design']['grasp_n']:g} N together). PFC and
PFC+DOB are designed per finger from its identified model (T_CLRT
{d['design']['tclrt']:g} s, Q cutoff {d['design']['cutoff_hz']:.4g} Hz). The same hand
with the supply coupling off is the reference. These are measured predictions of the
virtual hand: nothing is tuned to them (docs/hand.md).</p>
<p>Supply: {html.escape(sup)}.</p>
<h2>Held fingers and the grasp</h2>
<table><tr><th>hand</th><th>controller</th><th>largest deviation of each held finger
[N]</th><th>RMS deviation [N]</th><th>grasp settling time per finger [s]</th></tr>
{''.join(rows)}</table>
<h2>The first finger's step</h2>
<img alt="the first finger's step, the held fingers and the supply"
src="data:image/png;base64,{_figure(x)}">
<h2>Identified models, and each step test's coupling</h2>
<table><tr><th>finger</th><th>K [N/MPa]</th><th>T [s]</th><th>L [s]</th>
<th>the others' largest deviation (smoothed) during its pulse</th></tr>{models}</table>
</body></html>
"""
