"""``pfcdob analyze``: the loop margins of a design at each operating force (pfcdob.analysis).

::

    pfcdob analyze --design tuned/design.toml --plant virtual --force 1,2,3 --out A/
    pfcdob analyze --model finger.toml --tclrt 0.1 --plant-model plant.toml --out A/

For each design (PFC alone and PFC+DOB, from the same model, T_CLRT and cutoff)
and each operating force, the loop with the plant model there: on the virtual
finger its small-signal FOPDT at that force (``BalloonFinger.linearize``), or the
``--plant-model`` file (the same at every force). Writes ``DIR/analysis.json``
(``{"designs": {"pfc" | "pfc_dob": {"<force>": {"stable", "gain_margin_db",
"phase_margin_deg", "delay_margin_ms", "disk_margin", "ms", "mt",
"bandwidth_hz"}}}}``, null where a margin does not exist) and
``DIR/analysis.html`` (the loop gain and the sensitivities per force, the table),
and prints the table. See docs/analysis.md.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from pfcdob.cli import CLIError, check_output_dir, comma_floats, seed_int

#: the numbers of analysis.json, per design and force (a contract)
KEYS = ("stable", "gain_margin_db", "phase_margin_deg", "delay_margin_ms", "disk_margin",
        "ms", "mt", "bandwidth_hz")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze", help="loop margins of a design at each operating force",
        description="Gain, phase and delay margins, the disk margin, Ms, Mt and stability of "
        "PFC and PFC+DOB around the plant model at each operating force (the virtual "
        "finger's small-signal model there, or a model file); analysis.json and .html.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--design", metavar="FILE.toml", help="design file (pfcdob tune)")
    src.add_argument("--model", metavar="FILE.toml", help="model file (with --tclrt)")
    p.add_argument("--tclrt", type=float, default=None, help="T_CLRT [s] (with --model)")
    p.add_argument("--cutoff-hz", type=float, default=None,
                   help="Q cutoff [Hz] (default: the design's, or 9.549)")
    p.add_argument("--ts", type=float, default=0.002, help="sample time [s] (with --model)")
    plant = p.add_mutually_exclusive_group()
    plant.add_argument("--plant", choices=("virtual",), default=None,
                       help="the virtual finger, linearised at each force (default)")
    plant.add_argument("--plant-model", metavar="FILE.toml",
                       help="an FOPDT model file for the plant (every force)")
    plant.add_argument("--plant-frf", metavar="FILE.csv",
                       help="the plant's measured frequency response (force,freq_hz,re,im: "
                       "pfcdob tune's frequency_response.csv), at its forces: margins within "
                       "the measured band, stability not judged")
    p.add_argument("--force", default="1,2,3", help="operating forces [N], comma-separated")
    p.add_argument("--seed", type=seed_int, default=0, help="virtual finger seed")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier analyze in --out")
    p.set_defaults(func=cmd_analyze)


def _rounded(model: Any, ts: float) -> Any:
    """An FOPDT rounded to whole samples; a scheduled map as it is (PFCDOB rounds its delay)."""
    from pfcdob.models import ModelMap

    if isinstance(model, ModelMap):
        return model.models[0].rounded(ts) if model.is_flat else model
    return model.rounded(ts)


def _design(args: argparse.Namespace) -> tuple[Any, float, float, float]:
    """``(model, ts, tclrt, cutoff_hz)`` from --design or --model (a model, or a model map:
    the scheduled controller is analysed frozen at each operating force)."""
    from pfcdob.dob import PAPER_CUTOFF_HZ
    from pfcdob.modelio import ModelFileError, load_design, load_model_map

    try:
        if args.design:
            d = load_design(args.design)
            cutoff = d.cutoff_hz if args.cutoff_hz is None else args.cutoff_hz
            return _rounded(d.model, d.ts), d.ts, d.tclrt, cutoff
        m = load_model_map(args.model)  # a model file reads as its flat map
    except ModelFileError as exc:
        raise CLIError(str(exc)) from None
    if args.tclrt is None:
        raise CLIError("--tclrt is required with --model")
    for name, v in (("--tclrt", args.tclrt), ("--ts", args.ts)):
        if not (math.isfinite(v) and v > 0):
            raise CLIError(f"{name} must be > 0, got {v!r}")
    cutoff = PAPER_CUTOFF_HZ if args.cutoff_hz is None else args.cutoff_hz
    return _rounded(m, args.ts), args.ts, args.tclrt, cutoff


def _frozen(ctl: Any, force: float) -> Any:
    """The controller at one operating force: a scheduled one frozen there, else itself."""
    return ctl if ctl.model_map is None else ctl.at(force)


def _model_words(d: dict[str, Any]) -> str:
    """The design's model in words, for the page."""
    m = d["model"]
    if "forces" in m:
        return (f"Model map of {len(m['forces'])} levels at "
                + ", ".join(f"{f:.4g}" for f in m["forces"]) + " N, the scheduled controller "
                "frozen at each operating force")
    return (f"Model K {m['gain']:.4g} N/MPa, T {m['time_constant']:.4g} s, "
            f"L {m['delay']:.4g} s")


def _design_info(model: Any, ts: float, tclrt: float, cutoff: float) -> dict[str, Any]:
    """The ``design`` entry of analysis.json (a map adds ``scheduled``: frozen at each force)."""
    from pfcdob.models import ModelMap

    info = {"model": model.to_dict(), "ts": ts, "tclrt": tclrt, "cutoff_hz": cutoff}
    if isinstance(model, ModelMap):
        info["scheduled"] = "frozen at each operating force (PFCDOB.at)"
    return info


def _forces(text: str) -> list[float]:
    out = comma_floats(text, "--force")
    if not all(math.isfinite(f) and f > 0 for f in out):
        raise CLIError(f"--force {text!r}: expected forces > 0 N")
    return out


def analyze(args: argparse.Namespace) -> dict[str, Any]:
    """The analyses: ``{"designs": ..., "plants": ..., "_results": ...}``."""
    from pfcdob.analysis import loop
    from pfcdob.pfc_dob import PFCDOB

    model, ts, tclrt, cutoff = _design(args)
    if args.plant_frf:
        return _analyze_measured(args, model, ts, tclrt, cutoff)
    forces = _forces(args.force)
    if args.plant_model:
        from pfcdob.modelio import ModelFileError, load_model

        try:
            plant = load_model(args.plant_model)
        except ModelFileError as exc:
            raise CLIError(str(exc)) from None
        plants = {f: plant for f in forces}
    else:
        from pfcdob.finger import BalloonFinger

        finger = BalloonFinger(seed=args.seed, ts=ts)
        try:
            plants = {f: finger.linearize(f) for f in forces}
        except ValueError as exc:
            raise CLIError(str(exc)) from None
    designs: dict[str, dict[str, Any]] = {"pfc": {}, "pfc_dob": {}}
    results: dict[tuple[str, float], Any] = {}
    try:
        ctls = {"pfc": PFCDOB(model, ts, tclrt, dob=False),
                "pfc_dob": PFCDOB(model, ts, tclrt, cutoff_hz=cutoff)}
    except ValueError as exc:
        raise CLIError(f"controller design: {exc}") from None
    for name, ctl in ctls.items():
        for f, p in plants.items():
            res = loop(_frozen(ctl, f), p)
            results[(name, f)] = res
            d = res.to_dict()
            designs[name][f"{f:g}"] = {k: d[k] for k in KEYS}
    return {"designs": designs,
            "design": _design_info(model, ts, tclrt, cutoff),
            "plants": {f"{f:g}": {"gain": p.gain, "time_constant": p.time_constant,
                                  "delay": p.delay} for f, p in plants.items()},
            "_results": results}


def _analyze_measured(args: argparse.Namespace, model: Any, ts: float, tclrt: float,
                      cutoff: float) -> dict[str, Any]:
    """``--plant-frf``: the loops on the measured response at each of its forces."""
    from pfcdob.analysis import loop_measured
    from pfcdob.cli.tune import read_freq_csv
    from pfcdob.pfc_dob import PFCDOB

    forces, freqs, G = read_freq_csv(args.plant_frf)
    if "force" in getattr(args, "given", {}):  # --force picks the file's operating points
        want = _forces(args.force)
        missing = [f for f in want if not any(abs(f - g) <= 1e-9 * max(1.0, abs(f))
                                              for g in forces)]
        if missing:
            raise CLIError(f"--force {args.force}: {args.plant_frf} has operating points "
                           f"{', '.join(f'{f:g}' for f in forces)} N (not "
                           f"{', '.join(f'{f:g}' for f in missing)})")
        keep = [i for i, g in enumerate(forces) if any(abs(f - g) <= 1e-9 * max(1.0, abs(f))
                                                      for f in want)]
        forces, G = [forces[i] for i in keep], G[keep]
    designs: dict[str, dict[str, Any]] = {"pfc": {}, "pfc_dob": {}}
    results: dict[tuple[str, float], Any] = {}
    try:
        ctls = {"pfc": PFCDOB(model, ts, tclrt, dob=False),
                "pfc_dob": PFCDOB(model, ts, tclrt, cutoff_hz=cutoff)}
        for name, ctl in ctls.items():
            for f, g in zip(forces, G, strict=True):
                res = loop_measured(_frozen(ctl, f), freqs, g)
                results[(name, f)] = res
                d = res.to_dict()
                designs[name][f"{f:g}"] = {k: d[k] for k in KEYS}
    except ValueError as exc:
        raise CLIError(f"--plant-frf {args.plant_frf}: {exc}") from None
    return {"designs": designs,
            "design": _design_info(model, ts, tclrt, cutoff),
            "plants": {"measured": str(args.plant_frf),
                       "freq_range_hz": [float(freqs[0]), float(freqs[-1])]},
            "_results": results}


#: the options each source of the design and of the plant uses (refuse_unused)
DESIGN_USES = {"--design": {"design", "cutoff_hz"},
               "--model": {"model", "tclrt", "cutoff_hz", "ts"}}
PLANT_USES = {"the virtual finger": {"plant", "force", "seed"},
              "--plant-model": {"plant_model", "force"},
              "--plant-frf": {"plant_frf", "force"}}
COMMON = {"out", "overwrite"}
#: every pair of sources, as refused (an option added to analyze must be placed in one of
#: the tables above: tests/test_options_act.py)
USES: dict[str, set[str]] = {f"{d} on {p}": DESIGN_USES[d] | PLANT_USES[p] | COMMON
                             for d in DESIGN_USES for p in PLANT_USES}


def _modes(args: argparse.Namespace) -> tuple[str, str]:
    return ("--design" if args.design else "--model",
            "--plant-frf" if args.plant_frf else "--plant-model" if args.plant_model
            else "the virtual finger")


def cmd_analyze(args: argparse.Namespace) -> int:
    from pfcdob._jsonio import atomic_open, write_json
    from pfcdob._outdir import OutputExists, existing_results, staged_output
    from pfcdob.cli import refuse_unused

    mode = "{} on {}".format(*_modes(args))
    refuse_unused(args, USES[mode], mode)
    out = Path(args.out)
    check_output_dir(out, "--out", create=False)
    names = ("analysis.json", "analysis.html")
    if existing_results(out, names) and not args.overwrite:
        raise CLIError(f"--out {out} already holds results: choose another directory, or "
                       "--overwrite to replace them")
    summary = analyze(args)
    results = summary.pop("_results")
    try:
        with staged_output(out, overwrite=args.overwrite, names=names) as stage:
            write_json(stage / "analysis.json", summary)
            with atomic_open(stage / "analysis.html", "w", encoding="utf-8") as fh:
                fh.write(_html(summary, results))
    except OutputExists as exc:
        raise CLIError(str(exc)) from None
    _print(summary)
    print(f"wrote {out / 'analysis.json'} and {out / 'analysis.html'}")
    return 0


def _f(v: Any, fmt: str) -> str:
    return "none" if v is None else format(v, fmt)


def _rows(summary: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, per in summary["designs"].items():
        for force, d in per.items():
            rows.append([{"pfc": "PFC", "pfc_dob": "PFC+DOB"}[name], f"{force} N",
                         "n/a" if d["stable"] is None else "yes" if d["stable"] else "NO",
                         _f(d["gain_margin_db"], ".1f"),
                         _f(d["phase_margin_deg"], ".1f"), _f(d["delay_margin_ms"], ".0f"),
                         f"{d['ms']:.2f}", f"{d['disk_margin']:.2f}"])
    return rows


HEAD = ["design", "force", "stable", "GM [dB]", "PM [deg]", "DM [ms]", "Ms", "disk margin"]


def _print(summary: dict[str, Any]) -> None:
    rows = [HEAD, *_rows(summary)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(HEAD))]
    for r in rows:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))


def _panels(name: str, results: dict[tuple[str, float], Any]) -> Any:
    """One design's figure: Bode of L with the margins, |S| and |T|, Nyquist, |Q_d Delta|."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 3, figsize=(14, 6.6))
    (a_mag, a_st, a_nyq), (a_ph, a_qd, a_none) = axes
    a_none.axis("off")
    for (n, f), res in results.items():
        if n != name:
            continue
        hz, Lw, qd = _curves(res)
        line, = a_mag.loglog(hz, np.abs(Lw), label=f"|L| at {f:g} N")
        c = line.get_color()
        ph = np.degrees(np.unwrap(np.angle(Lw)))
        ph -= 360.0 * np.ceil(ph[0] / 360.0)  # start in (-360, 0]
        a_ph.semilogx(hz, ph, color=c, label=f"{f:g} N")
        if res.crossover_hz is not None:
            for ax in (a_mag, a_ph):
                ax.axvline(res.crossover_hz, color=c, lw=0.6, ls=":")
            a_ph.annotate(f"PM {res.phase_margin_deg:.0f}°", (res.crossover_hz, -180.0
                          + res.phase_margin_deg), color=c, fontsize=7)
        a_st.loglog(hz, np.abs(1 / (1 + Lw)), color=c, label=f"|S| at {f:g} N (Ms {res.ms:.2f})")
        a_st.loglog(hz, np.abs(Lw / (1 + Lw)), color=c, ls="--",
                    label=f"|T| at {f:g} N (Mt {res.mt:.2f})")
        a_nyq.plot(Lw.real, Lw.imag, color=c, label=f"L at {f:g} N")
        _disk(a_nyq, res.disk_margin, c)
        if qd is not None:
            a_qd.loglog(hz, qd, color=c, label=f"{f:g} N (peak {res.q_delta_peak:.2f})")
    a_mag.axhline(1.0, color="k", lw=0.5)
    a_ph.axhline(-180.0, color="k", lw=0.5)
    a_ph.set_ylim(-450.0, 0.0)
    a_ph.set_ylabel("phase of L [deg]")
    a_mag.set_title("Bode of L (dotted: gain crossover)", fontsize=8)
    a_st.axhline(2.5, color="r", lw=0.8, ls=":", label="Ms 2.5")
    a_st.set_title("sensitivity |S| and |T|", fontsize=8)
    a_nyq.plot([-1], [0], "k+", ms=10)
    a_nyq.set(xlim=(-4, 2), ylim=(-3, 3), aspect="equal", xlabel="Re L", ylabel="Im L")
    a_nyq.set_title("Nyquist (dotted: the disk-margin disk)", fontsize=8)
    if name == "pfc_dob":
        a_qd.axhline(1.0, color="r", lw=0.8, ls=":", label="small-gain bound 1")
        a_qd.set_title("|Q_d Delta|: the observer's inner loop", fontsize=8)
    else:
        a_qd.axis("off")
    for ax in (a_mag, a_ph, a_st, a_nyq, a_qd):
        if ax.axison:
            ax.legend(fontsize=7)
    for ax in (a_ph, a_st, a_qd):
        ax.set_xlabel("frequency [Hz]")
    fig.suptitle({"pfc": "PFC alone", "pfc_dob": "PFC+DOB"}[name], fontsize=10)
    # fixed margins that fit the labels: tight_layout and a tight bounding box measured
    # every label again, 1.4 s of a figure's 2.3 s
    fig.subplots_adjust(left=0.055, right=0.99, bottom=0.075, top=0.9, wspace=0.22,
                        hspace=0.3)
    return fig


def _curves(res: Any) -> tuple[Any, Any, Any]:
    """``(hz, L, |Q_d Delta| or None)`` of a model's loop (a fine grid) or a measured one."""
    import numpy as np

    from pfcdob.analysis import MeasuredLoop

    if isinstance(res, MeasuredLoop):  # measured: its own frequencies
        return res.freqs_hz, res.L, None if res.inner is None else np.abs(res.inner)
    ts = res.ts
    hz = 0.5 / ts * np.geomspace(1e-4, 1.0, 800)[:-1]
    fr = res.response(hz)  # by factors: no solve of the loop's states per frequency
    return hz, fr["L"], None if fr["inner"] is None else np.abs(fr["inner"])


def _disk(ax: Any, disk_margin: float, color: str) -> None:
    """The disk the balanced disk margin guarantees L stays out of, around -1."""
    import numpy as np

    r = disk_margin / 2.0
    if r < 1.0:
        c = (1 + r * r) / (1 - r * r)
        rad = 2 * r / (1 - r * r)
        th = np.linspace(0, 2 * np.pi, 200)
        ax.plot(-c + rad * np.cos(th), rad * np.sin(th), ":", color=color, lw=0.8)


def _html(summary: dict[str, Any], results: dict[tuple[str, float], Any]) -> str:
    import base64
    import html
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    for name in ("pfc", "pfc_dob"):
        # titles at a fixed height: matplotlib's search for tick labels above each axes
        # took about a tenth of the page
        with matplotlib.rc_context({"axes.titley": 1.0}):
            fig = _panels(name, results)
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=100)
        plt.close(fig)
        figs.append(f"<figure id='fig-{name}'><img alt='loop of {name}' "
                    "src='data:image/png;base64,"
                    + base64.b64encode(buf.getvalue()).decode("ascii") + "'></figure>")
    head = "".join(f"<th>{html.escape(h)}</th>" for h in HEAD)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in _rows(summary))
    d = summary["design"]
    return ("<!doctype html><html><head><meta charset='utf-8'><title>pfcdob analyze</title>"
            "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}"
            "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
            "img{max-width:100%}</style></head><body><h1>pfcdob analyze</h1>"
            f"<p>{html.escape(_model_words(d))}; T_CLRT {d['tclrt']:g} s; Q cutoff "
            f"{d['cutoff_hz']:.4g} Hz. The loop gain L = -K_y P at the plant input; "
            "S = 1/(1+L), T = L/(1+L).</p>"
            f"<table id='margins'><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
            + "".join(figs) + "</body></html>\n")
