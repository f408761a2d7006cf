"""Figures (drawn like the paper's) and the self-contained ``report.html``.

The report is handed what it draws: a :class:`~pfcdob.paper.results.ReproduceResult`
(runs, metrics, the design summary, the fit). It runs nothing and designs
nothing itself.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pfcdob.paper.constants import CONTROLLER_LABELS, PAPER, STEP_EXPERIMENTS
from pfcdob.paper.results import ReproduceResult

__all__ = ["paper_comparison", "write_figures", "write_html"]

STYLE = {
    "pfc": {"color": "C0", "lw": 1.4},
    "pfc_dob": {"color": "C3", "lw": 1.4},
    "pid": {"color": "0.55", "lw": 1.0, "ls": "-."},
}
FIGURES = {
    "identification": "identification.png",
    "steptests": "steptests.png",
    "step": "fig7_step.png",
    "prediction": "fig8_prediction.png",
    "sinusoid": "fig9_sinusoid.png",
    "robustness": "dob_robustness.png",
    "population": "population.png",
}


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _fixed_margins(fig: Any) -> None:
    """Margins in inches that fit the report's labels (a y label and tick labels on the
    left, an x label below, a title above, and a suptitle when there is one): what
    tight_layout found, without measuring every label again (about 0.2 s a figure)."""
    w, h = fig.get_size_inches()
    left, right, bottom = 0.8, 0.15, 0.55
    top = 0.42 + (0.3 if fig.get_suptitle() else 0.0)
    spec = fig.axes[0].get_subplotspec() if fig.axes else None
    rows, cols = (1, 1) if spec is None else spec.get_gridspec().get_geometry()

    def space(gap: float, size: float, n: int) -> float:
        # subplots_adjust's spacing is a fraction of the mean axes size: a gap in inches
        return gap * n / max(size - gap * (n - 1), 1e-3) if n > 1 else 0.2

    fig.subplots_adjust(left=left / w, right=1.0 - right / w, bottom=bottom / h,
                        top=1.0 - top / h, wspace=space(0.75, w - left - right, cols),
                        hspace=space(0.6, h - bottom - top, rows))


def _save(fig: Any, path: Path) -> Path:
    from pfcdob._jsonio import atomic_open

    _fixed_margins(fig)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, dpi=110, format="png")
    _plt().close(fig)
    return path


def write_figures(res: ReproduceResult,
                  progress: Callable[[float], None] | None = None) -> list[Path]:
    """Write the PNG figures into ``res.out``; returns their paths.

    Parameters
    ----------
    res : ReproduceResult
        What the reproduction produced.
    progress : callable, optional
        ``progress(fraction)`` after each figure (of at most ``len(FIGURES)``).
    """
    import matplotlib

    # titles at a fixed height: no figure has tick labels above its axes, and matplotlib's
    # search for them costs a tenth of a figure
    with matplotlib.rc_context({"axes.titley": 1.0}):
        return _write_figures(res, progress)


def _write_figures(res: ReproduceResult,
                   progress: Callable[[float], None] | None) -> list[Path]:
    plt = _plt()
    out = res.out
    paths: list[Path] = []

    def add(path: Path) -> None:
        paths.append(path)
        if progress is not None:
            progress(len(paths) / len(FIGURES))

    if res.fit is not None:
        fig = res.fit.plot()
        fig.axes[0].set_ylabel("contact force [N]")
        fig.axes[0].set_title("Identification: pressure step on the virtual finger")
        add(_save(fig, out / FIGURES["identification"]))
    if "experiment" in res.step_tests:
        add(_fig_steptests(res, plt))
    steps = [e for e in STEP_EXPERIMENTS if e in res.runs]
    if steps:
        add(_fig7(res, steps, plt))
    pexp = res.metrics.get("prediction_experiment")
    if pexp:
        add(_fig8(res, pexp, plt))
    if "sinusoid" in res.runs:
        runs = res.runs["sinusoid"]
        fig, (a, b) = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
        first = next(iter(runs.values()))
        a.plot(first.t, first.r, "k--", lw=1.0, label="desired value")
        for name, r in runs.items():
            a.plot(r.t, r.y, label=CONTROLLER_LABELS[name], **STYLE[name])
            b.plot(r.t, r.r - r.y, label=CONTROLLER_LABELS[name], **STYLE[name])
        skip = 1.0 / res.config.sinusoid_frequency
        for ax in (a, b):
            ax.axvspan(0, skip, color="0.9", zorder=0)
            ax.grid(True, alpha=0.3)
        a.set_ylabel("contact force [N]")
        a.set_title("(a) sinusoidal reference (first period shaded: excluded from errors)")
        a.legend(fontsize=8)
        b.set_ylabel("error r - y [N]")
        b.set_xlabel("time [s]")
        b.set_title("(b) tracking error")
        fig.suptitle("Fig. 9: sinusoidal tracking")
        add(_save(fig, out / FIGURES["sinusoid"]))
    if res.metrics.get("population") and (res.out / "population.csv").exists():
        add(_fig_population(res, plt))
    rob = res.robustness
    if rob:
        fig, ax = plt.subplots(figsize=(7.5, 4.0))
        freqs = rob["freqs_hz"]
        key = f"{res.config.steps[len(res.config.steps) // 2]:g}"
        for i, (fc, curve) in enumerate(rob["curves"][key].items()):
            ax.loglog(freqs, curve, color=f"C{i}", label=f"Q cutoff {fc} Hz")
        ax.axhline(1.0, color="k", ls="--", lw=1.0, label="small-gain limit")
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("|Q_d Δ|")
        ax.set_title(f"DOB robustness on the finger at {key} N: measured Δ vs the identified "
                     "model")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        add(_save(fig, out / FIGURES["robustness"]))
    return paths


def _fig7(res: ReproduceResult, steps: list[str], plt: Any) -> Path:
    fig, axes = plt.subplots(1, len(steps), figsize=(4.2 * len(steps), 3.6), squeeze=False)
    for ax, exp in zip(axes[0], steps, strict=True):
        runs = res.runs[exp]
        first = next(iter(runs.values()))
        ax.plot(first.t, first.r, "k--", lw=1.0, label="desired value")
        for name, r in runs.items():
            ax.plot(r.t, r.y, label=CONTROLLER_LABELS[name], **STYLE[name])
        ax.set_title(f"step {first.r[-1]:g} N")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("contact force [N]")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Fig. 7: step responses")
    return _save(fig, res.out / FIGURES["step"])


def _fig_steptests(res: ReproduceResult, plt: Any) -> Path:
    """Both step tests (nominal finger, experiment plant; same input) over the model."""
    nom, exp = res.step_tests["nominal"], res.step_tests["experiment"]
    fig, ax = plt.subplots(figsize=(8, 3.8))
    ax.plot(nom.t, nom.y, color="0.35", lw=1.0, label="nominal finger (the identification)")
    ax.plot(exp.t, exp.y, color="C1", lw=1.0, label="experiment plant (as varied since)")
    ax.plot(nom.t, nom.model_output, "k--", lw=1.4, label="identified FOPDT model")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("contact force [N]")
    ax.set_title("Step tests with the same input: the plant has varied since its model")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, res.out / FIGURES["steptests"])


def _fig_population(res: ReproduceResult, plt: Any) -> Path:
    """Histograms of the population's step settling and sinusoid max error, both controllers."""
    from pfcdob._csvio import read_columns

    keys = ("settling_time", "sinusoid_max_error")
    cols = read_columns(res.out / "population.csv",
                        [f"{c}_{k}" for c in ("pfc", "pfc_dob") for k in keys],
                        finite=False, min_rows=0).columns
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, key, unit in zip(axes, ("settling_time", "sinusoid_max_error"), ("s", "N"),
                             strict=True):
        for c in ("pfc", "pfc_dob"):
            x = cols[f"{c}_{key}"].tolist()
            ok = [v for v in x if math.isfinite(v)]
            ax.hist(ok, bins=40, alpha=0.55, color=STYLE[c]["color"],
                    label=f"{CONTROLLER_LABELS[c]} ({len(ok)}/{len(x)} finite)")
        ax.set_xlabel(f"{key.replace('_', ' ')} [{unit}]")
        ax.set_ylabel("fingers")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    pop = res.metrics["population"]
    fig.suptitle(f"Population: {pop['n']} fingers about the experiment plant (assumption "
                 f"parameters x U[1 ± {pop['spread']:g}]), {pop['step']:g} N step and the "
                 "sinusoid")
    return _save(fig, res.out / FIGURES["population"])


def _fig8(res: ReproduceResult, pexp: str, plt: Any) -> Path:
    """Fig. 8: the internal model's output (yM(k-d)) against the measurement, as the paper."""
    runs = {k: v for k, v in res.runs[pexp].items() if k in ("pfc", "pfc_dob")}
    fig, axes = plt.subplots(1, len(runs), figsize=(5.2 * len(runs), 3.6), squeeze=False)
    for ax, (name, r), tag in zip(axes[0], runs.items(), "ab", strict=False):
        ax.plot(r.t, r.r, "k--", lw=0.8, label="desired value")
        ax.plot(r.t, r.y, color="0.35", lw=1.1, label="measured output")
        ax.plot(r.t, r.model_output, color=STYLE[name]["color"], lw=1.5,
                label="predicted output (model, yM(k-d))")
        ax.plot(r.t, r.prediction, color=STYLE[name]["color"], lw=0.6, ls=":",
                label="Smith prediction yp^ (d samples earlier)")
        p = res.metrics["prediction"][name]
        ax.set_title(f"({tag}) {CONTROLLER_LABELS[name]}: model final error "
                     f"{p['model_output_final_error']:+.3f} N", fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("contact force [N]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Fig. 8: predicted (internal model) vs measured output")
    return _save(fig, res.out / FIGURES["prediction"])


def _fmt(v: Any, unit: str = "", digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def _mean_settle(metrics: dict[str, Any], c: str) -> tuple[float, list[str]]:
    """Mean settling time over the steps that settled, and the steps that did not."""
    refs = metrics.get("step_references", {})
    vals, missing = [], []
    for key, v in metrics.get("step", {}).items():
        if c not in v:
            continue
        x = v[c]["settling_time"]
        if x is None or not math.isfinite(x):
            missing.append(f"{refs.get(key, key):g} N")
        else:
            vals.append(x)
    return (sum(vals) / len(vals) if vals else math.nan), missing


def _verdict(paper: float, ours: float | None, missing: list[str]) -> str:
    if ours is None or not math.isfinite(ours):
        verdict = "not available in this run"
        if missing:
            verdict += f": did not settle within ±5 % at {', '.join(missing)}"
        return verdict
    rel = abs(ours - paper) / abs(paper)
    if rel <= 0.2:
        verdict = f"agrees within {100 * rel:.0f} %"
    else:
        verdict = (f"differs from the paper by {100 * rel:.0f} % "
                   f"({'higher' if ours > paper else 'lower'}); not tuned to match")
    if missing:
        verdict = (f"did not settle within ±5 % at {', '.join(missing)}; "
                   f"the mean of the other steps {verdict}")
    return verdict


def _model_output_error(metrics: dict[str, Any], c: str) -> float:
    """Mean over the steps of |model output final error| / step size (Fig. 8's number)."""
    refs = metrics.get("step_references", {})
    vals = []
    for key, per in metrics.get("prediction_by_step", {}).items():
        v = per.get(c, {}).get("model_output_final_error")
        if v is not None and math.isfinite(v) and refs.get(key):
            vals.append(abs(v) / refs[key])
    return sum(vals) / len(vals) if vals else math.nan


def paper_comparison(metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows of "paper vs this run": quantity, paper value, ours, a plain verdict.

    Parameters
    ----------
    metrics : dict
        The reproduction's ``metrics.json`` content.

    Returns
    -------
    list of dict
        ``quantity``, ``paper``, ``this_run``, ``verdict`` and ``kind``:
        ``"calibrated"`` for the PFC-alone observations the virtual finger was
        calibrated on, ``"prediction"`` for the PFC+DOB results.
    """
    sin = metrics.get("sinusoid", {})
    imp = metrics.get("improvement", {})
    refs = metrics.get("step_references", {})
    st_pfc, miss_pfc = _mean_settle(metrics, "pfc")
    st_dob, miss_dob = _mean_settle(metrics, "pfc_dob")
    rows: list[tuple[str, Any, Any, str, str]] = [
        ("Settling time, PFC (mean over the steps) [s]", PAPER["settling_time"]["pfc"],
         st_pfc, _verdict(PAPER["settling_time"]["pfc"], st_pfc, miss_pfc), "calibrated"),
        ("Sinusoid max error, PFC [N]", PAPER["sinusoid_max_error"]["pfc"],
         sin.get("pfc", {}).get("max_error"),
         _verdict(PAPER["sinusoid_max_error"]["pfc"], sin.get("pfc", {}).get("max_error"), []),
         "calibrated"),
    ]
    for key, per in metrics.get("step", {}).items():
        if "pfc_dob" in per:
            x = per["pfc_dob"]["settling_time"]
            miss = [] if x is not None and math.isfinite(x) else [f"{refs.get(key, key):g} N"]
            rows.append((f"Settling time, PFC+DOB, {refs.get(key, key):g} N step [s]",
                         PAPER["settling_time"]["pfc_dob"], x,
                         _verdict(PAPER["settling_time"]["pfc_dob"], x, miss), "prediction"))
    e_dob = sin.get("pfc_dob", {}).get("max_error")
    rows += [
        ("Settling time, PFC+DOB (mean over the steps) [s]", PAPER["settling_time"]["pfc_dob"],
         st_dob, _verdict(PAPER["settling_time"]["pfc_dob"], st_dob, miss_dob), "prediction"),
        ("Sinusoid max error, PFC+DOB [N]", PAPER["sinusoid_max_error"]["pfc_dob"], e_dob,
         _verdict(PAPER["sinusoid_max_error"]["pfc_dob"], e_dob, []), "prediction"),
    ]
    mo = _model_output_error(metrics, "pfc_dob")
    if math.isfinite(mo):
        rows.append(("Model output final error, PFC+DOB (mean over the steps) [% of step]",
                     "promptly coincides", 100 * mo,
                     (f"coincides (within {100 * mo:.1f} % of the step; PFC alone: "
                      f"{100 * _model_output_error(metrics, 'pfc'):.1f} %)") if mo < 0.05 else
                     f"does not coincide: {100 * mo:.1f} % of the step", "prediction"))
    st_imp = imp.get("settling_time_pct")
    rows.append(("Settling-time improvement [%]", PAPER["improvement"]["settling_time_pct"],
                 st_imp, _verdict(PAPER["improvement"]["settling_time_pct"], st_imp,
                                  sorted(set(miss_pfc) | set(miss_dob))), "prediction"))
    si = imp.get("sinusoid_max_error_pct")
    paper_si = PAPER["improvement"]["sinusoid_max_error_pct"]
    if si is None or not math.isfinite(si):
        v = "not available in this run"
    elif si >= paper_si:
        v = f"agrees: over {paper_si:g} %"
    else:
        v = f"below the paper's \"over {paper_si:g} %\"; not tuned to match"
    rows.append(("Sinusoid max-error improvement [%] (paper: over 40)", paper_si, si, v,
                 "prediction"))
    return [{"quantity": label, "paper": paper, "this_run": ours, "verdict": verdict,
             "kind": kind} for label, paper, ours, verdict, kind in rows]


def _img(path: Path, alt: str) -> str:
    if not path.exists():
        return ""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"></figure>'


def _table(head: list[str], rows: list[list[str]], cls: str = "") -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in head)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
    )
    return f'<table class="{cls}"><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>'


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em}h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.8em 0}td,th{border:1px solid #ccc;padding:.3em .6em;
text-align:right}th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
table.paper td:last-child,table.paper th:last-child{text-align:left}
figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.5em 1em}
.small{color:#666;font-size:.9em}
"""


def _section_model(res: ReproduceResult) -> list[str]:
    m = res.model
    rows = [["gain K [N/MPa]", _fmt(m.gain, digits=5)],
            ["time constant T [s]", _fmt(m.time_constant, digits=4)],
            ["dead time L [s] (rounded to samples)", _fmt(m.delay, digits=4)]]
    if res.fit is not None:
        f = res.fit
        rows += [["L as fitted [s]", f"{f.delay:.4g} ± {f.stderr['delay']:.2g}"],
                 ["residual RMS [N]", _fmt(f.residual_rms)], ["R²", f"{f.r2:.5f}"]]
    cfg = res.config
    return ["<h2>Identified model</h2>",
            f"<p class='small'>Step test on the virtual finger: input 0 → "
            f"{cfg.identification_amplitude:g} MPa at {cfg.identification_t_step:g} s, "
            f"{cfg.identification_duration:g} s recorded (the paper gives no step size: a "
            "declared choice).</p>",
            _table(["quantity", "value"], rows), _img(res.out / FIGURES["identification"],
                                                      "identification fit")]


def _change_text(name: str, how: str, v: float) -> str:
    if how == "scale":
        return f"x{v:.3g}"
    return f"{1000 * v:+.3g} ms" if name == "transport_delay" else f"{v:+.3g}"


def _section_plant(res: ReproduceResult) -> list[str]:
    """The experiment plant: the declared variation, its stories, both step tests."""
    met, cfg = res.metrics, res.config
    ep = met.get("experiment_plant")
    if ep is None:
        return []
    head = "<h2>The plant the experiments ran on</h2>"
    if not ep:
        return [head, "<p>The nominal finger, as at its step test: no variation "
                "(<code>--no-variation</code> or an empty <code>[experiment_plant]</code>).</p>"]
    nom = cfg.nominal_params()
    exp = cfg.variation().apply(nom)
    rows = [[k, _change_text(k, how, v), f"{getattr(nom, k):.4g}", f"{getattr(exp, k):.4g}",
             ep["story"][k]] for k, (how, v) in ep["changes"].items()]
    parts = [head,
             "<p>The paper's premise for the DOB is that \"the control performance of PFC "
             "could deteriorate when the real plant varies\", and its PFC-alone results "
             "(the model output \"considerably differs\" from the plant; the sinusoid "
             "response \"delayed greatly\") need a plant that differs from its step-test "
             "model, which a same-day step test fitted with R² near 1 cannot give. So the "
             "identification step test runs on the nominal finger and the experiments on "
             "the finger as it has varied since: a declared variation, chosen by the "
             "calibration with a penalty on its size (the smallest that meets the "
             "PFC-alone observations; docs/finger.md, \"Calibration\").</p>",
             _table(["parameter", "change", "nominal", "experiment plant", "physical story"],
                    rows, "paper")]
    fitm = ep.get("step_test_model")
    if fitm:
        parts.append(
            f"<p class='small'>The experiment plant's own step test (same input; "
            f"<code>runs/steptest_experiment_plant.csv</code>) fitted the same way would give "
            f"K = {fitm['gain']:.4g} N/MPa, T = {fitm['time_constant']:.4g} s, L = "
            f"{fitm['delay']:.4g} s, against the design model's K = {res.model.gain:.4g}, "
            f"T = {res.model.time_constant:.4g} s, L = {res.model.delay:.4g} s. The "
            "controllers never see it.</p>")
    parts.append(_img(res.out / FIGURES["steptests"], "both step tests"))
    return parts


def _section_design(res: ReproduceResult) -> list[str]:
    d = res.metrics.get("design", {})
    pv = d.get("preview", {})
    steps_pv = "previewed" if any(pv.get(e) for e in STEP_EXPERIMENTS) else "held (unannounced)"
    sin_pv = "previewed (a planned trajectory, eq. 2)" if pv.get("sinusoid") else "held"
    return ["<h2>Design</h2>", _table(["parameter", "value"], [
        ["sample time Ts [s]", _fmt(d.get("ts"))],
        ["T_CLRT [s]", _fmt(d.get("tclrt"))],
        ["alpha = exp(-3 Ts / T_CLRT)", f"{d.get('alpha', math.nan):.5f}"],
        ["coincidence points h [samples]", ", ".join(map(str, d.get("coincidence", [])))],
        ["basis functions", str(d.get("n_basis"))],
        ["dead time d [samples]", str(d.get("delay_samples"))],
        ["k0", f"{d.get('k0', math.nan):.5g}"],
        ["DOB Q cutoff [Hz] (2nd-order Butterworth)", _fmt(d.get("cutoff_hz"), digits=4)
         + " (eq. 11 as printed: 60 rad/s)" if abs(d.get("cutoff_hz", 0) - 9.5493) < 1e-3
         else _fmt(d.get("cutoff_hz"), digits=4)],
        ["input range u = p0 - p [MPa]", f"{_fmt(d.get('u_min'))} … {_fmt(d.get('u_max'))}"
         " (the regulator's range)"],
        ["setpoint: steps", steps_pv],
        ["setpoint: sinusoid", sin_pv],
    ])]


def _section_paper(res: ReproduceResult) -> list[str]:
    comp = paper_comparison(res.metrics)
    parts = ["<h2>Paper vs this run</h2>",
             "<p>The virtual finger's assumed parameters were calibrated on the paper's "
             "<b>PFC-alone</b> observations only (rows marked <i>calibrated</i>); the "
             "disturbance observer never ran inside the calibration. The PFC+DOB numbers "
             "(rows marked <i>prediction</i>) are what the same finger and the paper's DOB "
             "then give, reported as they came out.</p>",
             _table(["quantity", "kind", "paper", "this run", "verdict"], [
                 [r["quantity"], r["kind"], _fmt(r["paper"]), _fmt(r["this_run"]),
                  r["verdict"]] for r in comp], "paper")]
    parts.extend(_why(res))
    parts.extend(_why_sinusoid(res))
    obs = res.metrics.get("observations")
    if obs:
        parts.append("<h3>The PFC-alone observations (O0-O4)</h3>")

        def mark(o: dict[str, Any]) -> str:
            if o.get("calibrated", True):
                return "yes" if o["met"] else "NO"
            return ("deterministic: " + ("yes" if o["met"] else "no") + "; noise: "
                    + ("yes" if o.get("met_noise") else "no"))

        parts.append(_table(["", "observation", "paper", "target", "this run", "kind", "met"], [
            [o["id"], o["observation"], o["paper"], o["target"], o["this_run"],
             "calibrated" if o.get("calibrated", True) else "reported", mark(o)]
            for o in obs], "paper"))
        for o in obs:
            if not o["met"] and o.get("why") and o.get("calibrated", True):
                parts.append(f"<p class='note'><b>{o['id']} not met</b> (measured): "
                             f"{html.escape(o['why'])}.</p>")
        parts.append("<p class='small'>Evaluated as the calibration does "
                     "(<code>pfcdob.paper.calibration</code>; PFC alone; the step test on "
                     "the nominal finger, the runs on the experiment plant; O3 adds runs at "
                     "T_CLRT = 0.05 and 0.03 s; oscillatory: docs/algorithms.md §7.1). "
                     "See docs/calibration.md for the search.</p>")
    parts.extend(_section_o3(res))
    return parts


def _section_o3(res: ReproduceResult) -> list[str]:
    """O3 in both readings at T_CLRT 0.03 / 0.05 / 0.10 s (reported, not calibrated)."""
    o3 = res.metrics.get("o3")
    if not o3:
        return []
    noise = o3["noise_std"]
    rows = []
    for tc, runs in sorted(o3["tclrt"].items(), key=lambda kv: float(kv[0])):
        for r in runs:
            rows.append([f"{float(tc):.2f} s", f"{r['step']:g} N",
                         "yes" if r["oscillatory"] else "no",
                         f"{r['overshoot_pct']:.0f} %", str(r["reversals"]),
                         f"{r['input_std']:.2g} MPa", f"{r['ripple']:.3g} N",
                         f"{r['ripple'] / noise:.2f}", "yes" if r["vibrates"] else "no"])

    def verdict(v: bool | None) -> str:
        return "holds" if v else ("does not hold" if v is not None else "not measured")

    return [
        "<h3>O3: the smallest non-vibrational T_CLRT (reported, not calibrated)</h3>",
        "<p>The paper finds 0.10 s the smallest T_CLRT without a vibrational response and "
        "attributes the vibration to \"noise of the plant output and modeling error\". "
        "Two readings, measured on PFC alone on the experiment plant (sensor noise on): "
        "<b>deterministic</b>, a sustained loop oscillation (metrics.oscillation: "
        f"overshoot or reversals): <b>{verdict(o3['deterministic'])}</b>; <b>noise-driven</b>, "
        f"the force ripple over the last second at least {o3['ripple_factor']:g} x the "
        f"sensor noise ({noise:g} N): <b>{verdict(o3['noise'])}</b>. Each holds when no "
        "step vibrates at 0.10 s and at least two of three do at 0.05 and 0.03 s.</p>",
        _table(["T_CLRT", "step", "oscillatory", "overshoot", "reversals",
                "input std, last 1 s", "force ripple, last 1 s", "ripple / noise",
                "vibrates (noise reading)"], rows),
        "<p class='small'>O3 is not calibrated: in its deterministic reading it excludes "
        "the paper's DOB result on every plant modelled. Through a DOB with dead time the "
        "PFC sees the mismatch Δ (1 - Q e^-sL) / (1 + Q Δ e^-sL), and a PFC with T_CLRT "
        "0.05 s is as fast as the 60 rad/s Q, so a plant on which PFC alone oscillates at "
        "0.05 s is one on which PFC+DOB does not settle (docs/algorithms.md §4.4; "
        "tools/studies/README.md).</p>"]


def _why_settling(res: ReproduceResult) -> list[str]:
    """The measured reason, where PFC+DOB settles but not in about the paper's 0.7 s."""
    met = res.metrics
    steps = met.get("step", {})
    st_dob, missing = _mean_settle(met, "pfc_dob")
    paper = PAPER["settling_time"]["pfc_dob"]
    if missing or not math.isfinite(st_dob) or abs(st_dob - paper) <= 0.2 * paper:
        return []
    refs = met.get("step_references", {})
    per = []
    for key, v in steps.items():
        if "pfc" in v and "pfc_dob" in v:
            a, b = v["pfc"], v["pfc_dob"]
            per.append(f"{refs.get(key, key):g} N: rise {_fmt(b.get('rise_time'), ' s')} "
                       f"against PFC's {_fmt(a.get('rise_time'), ' s')}, overshoot "
                       f"{_fmt(b.get('overshoot_pct'), ' %', 2)} against "
                       f"{_fmt(a.get('overshoot_pct'), ' %', 2)}")
    sens = met.get("cutoff_sensitivity", {})
    best = min((v for v in sens.values() if v.get("steps_settled") == v.get("steps_run")
                and math.isfinite(v.get("settling_time_mean", math.nan))),
               key=lambda v: v["settling_time_mean"], default=None)
    text = (f"<p class='note'><b>Why PFC+DOB settles in {_fmt(st_dob, ' s')}, not the "
            f"paper's {paper:g} s</b> (measured): the DOB makes the response rise sooner "
            "but overshoot more (" + "; ".join(per) + "), so the ±5 % band is reached only "
            "after the overshoot decays. The observer's estimate arrives one identified dead "
            f"time ({_fmt(met.get('design', {}).get('delay_samples', 0) * res.config.ts, ' s')})"
            " late.")
    if best is not None:
        text += (f" Of the Q cutoffs tried, {best['cutoff_hz']:g} Hz settles soonest "
                 f"(mean {_fmt(best['settling_time_mean'], ' s')}; supplementary table "
                 "below).")
    return [text + "</p>"]


def _why(res: ReproduceResult) -> list[str]:
    """The measured reason, where PFC+DOB did not settle at the design cutoff."""
    met = res.metrics
    steps = met.get("step", {})
    unsettled = [k for k, v in steps.items() if "pfc_dob" in v
                 and (v["pfc_dob"]["settling_time"] is None
                      or not math.isfinite(v["pfc_dob"]["settling_time"]))]
    if not unsettled:
        return _why_settling(res)
    d = met.get("design", {})
    sens = met.get("cutoff_sensitivity", {})
    ok = [v["cutoff_hz"] for v in sens.values() if v.get("steps_settled") == v.get("steps_run")]
    qd = next((v.get("max_q_delta") for v in sens.values()
               if abs(v["cutoff_hz"] - d.get("cutoff_hz", math.nan)) < 1e-9), math.nan)
    delay = d.get("delay_samples", 0) * d.get("ts", math.nan)
    text = (f"<p class='note'><b>Why PFC+DOB did not settle</b> (measured): on "
            f"{len(unsettled)} of {len(steps)} steps PFC+DOB did not settle at the design "
            f"cutoff {_fmt(d.get('cutoff_hz'), digits=4)} Hz. The observer's own loop "
            f"has measured max |Q_d Δ| = {_fmt(qd)} (on the virtual finger's measured "
            "frequency response, the worst over the operating forces, against the "
            "identified model, at that cutoff) "
            f"({'passes' if qd < 1 else 'fails'} the small-gain test); its estimate "
            f"arrives one identified dead time ({_fmt(delay, ' s')}) late, and the PFC "
            "around the nominalised plant sees a plant unlike its model wherever Q passes "
            "the finger's unmodelled dynamics. ")
    text += (f"Cutoffs at which every step settled: {', '.join(f'{c:g} Hz' for c in ok)}. "
             if ok else "No cutoff in the sensitivity table settled every step. ")
    text += ("On linear plants (model dead times 10-60 ms; gain, dead-time or time-constant "
             "mismatch), wherever PFC alone oscillates at T_CLRT = 0.05 s and not at 0.10 s "
             "(observation O3), the paper's DOB either does not settle or settles later than "
             "PFC alone: a PFC with T_CLRT = 0.05 s is as fast as the paper's Q (60 rad/s) "
             "(<code>tools/studies/o3_dob_boundary.py</code>; docs/algorithms.md §4.4). "
             "The paper's "
             "other results are what a plant slower than its model gives: on a linear plant "
             "with twice the model's time constant PFC alone settles in about 1 s with a "
             "lagging sinusoid error, and the DOB improves both, but PFC alone never "
             "oscillates there at 0.05 s (<code>tools/studies/slow_plant.py</code>; "
             "docs/finger.md, \"Calibration\"; tools/studies/README.md).</p>")
    return [text]


def error_spectrum(t: Any, r: Any, y: Any, skip: float) -> tuple[float, float]:
    """``(peak frequency in Hz, share of power there)`` of the error ``r - y`` after ``skip``.

    The error's mean is removed; the share is the power in the peak's bin and its two
    neighbours over the total (a periodogram, ``numpy.fft.rfft``).
    """
    import numpy as np

    t, r, y = (np.asarray(v, dtype=float) for v in (t, r, y))
    keep = t >= t[0] + skip - 1e-12
    e = r[keep] - y[keep]
    e = e - e.mean()
    power = np.abs(np.fft.rfft(e)) ** 2
    if e.size < 4 or not np.isfinite(power).all() or power[1:].sum() == 0.0:
        return math.nan, math.nan
    k = 1 + int(np.argmax(power[1:]))
    freq = k / (e.size * (t[1] - t[0]))
    return freq, float(power[max(k - 1, 1):k + 2].sum() / power[1:].sum())


def _why_sinusoid(res: ReproduceResult) -> list[str]:
    """The measured reason, where PFC+DOB's sinusoid error exceeds PFC's."""
    sin = res.metrics.get("sinusoid", {})
    runs = res.runs.get("sinusoid", {})
    if "pfc_dob" not in sin or "pfc" not in sin or "pfc_dob" not in runs:
        return []
    e_d, e_p = sin["pfc_dob"]["max_error"], sin["pfc"]["max_error"]
    if not (e_d is not None and e_p is not None and e_d > e_p):
        return []
    f_ref = res.config.sinusoid_frequency
    run = runs["pfc_dob"]
    freq, share = error_spectrum(run.t, run.r, run.y, 1.0 / f_ref)
    if not math.isfinite(freq):
        return []
    where = (f"at the reference's own frequency ({f_ref:g} Hz): the error is mostly lag or "
             "gain" if abs(freq - f_ref) <= 0.1 * f_ref else
             f"at {freq:.2f} Hz, not at the reference's {f_ref:g} Hz: the error is the closed "
             "loop's own oscillation, not lag")
    return [f"<p class='note'><b>Why PFC+DOB tracks the sinusoid worse</b> (measured): its "
            f"max error is {_fmt(e_d, ' N')} against PFC's {_fmt(e_p, ' N')}; "
            f"{100 * share:.0f} % of its error's power (after the first period) is {where}.</p>"]


def _section_steps(res: ReproduceResult) -> list[str]:
    met = res.metrics
    rows = []
    for key, per in met.get("step", {}).items():
        for c, v in per.items():
            run = res.runs.get(f"step_{key}", {}).get(c)
            chatter = math.nan
            if run is not None:
                tail = run.t >= run.t[-1] - 1.0
                chatter = float(run.u[tail].std())
            rows.append([f"{met.get('step_references', {}).get(key, key)} N",
                         CONTROLLER_LABELS.get(c, c), _fmt(v["settling_time"], " s"),
                         _fmt(v["settling_time_2pct"], " s"), _fmt(v["overshoot_pct"], " %"),
                         _fmt(v["iae"]), _fmt(v["steady_state_error"], " N"),
                         _fmt(chatter, " MPa", 2)])
    return ["<h2>Step responses (Fig. 7)</h2>", _img(res.out / FIGURES["step"], "step responses"),
            _table(["step", "controller", "settling 5 %", "settling 2 %", "overshoot",
                    "IAE [N s]", "steady-state error", "input std, last 1 s"], rows),
            "<p class='small'>Settling: from the step until the force stays within ±5 % (2 %) "
            "of the step size around the setpoint; — means it never did within the record. "
            "The input's standard deviation over the last second shows chatter.</p>"]


def _section_prediction(res: ReproduceResult) -> list[str]:
    met = res.metrics
    if not met.get("prediction"):
        return []
    refs = met.get("step_references", {})
    rows = []
    for key, per in met.get("prediction_by_step", {}).items():
        for c, v in per.items():
            rows.append([f"{refs.get(key, key):g} N", CONTROLLER_LABELS[c],
                         _fmt(v["model_output_final_error"], " N"),
                         _fmt(v["model_output_rms_error"], " N"), _fmt(v["rms_error"], " N")])
    return ["<h2>Prediction accuracy (Fig. 8)</h2>",
            "<p>The paper: without the DOB \"the predicted output of the contact force does "
            "not converge in the desired value\" while the measured output does; with it the "
            "two \"promptly coincide\". That predicted output is the internal model's own "
            "output (aligned with the measurement as yM(k-d)): it settles at the model's gain "
            "times the input, off the measurement when the plant's gain differs. The "
            "Smith-type prediction yp^ always converges to the measurement and is drawn as "
            "a thin dotted curve.</p>",
            _img(res.out / FIGURES["prediction"], "model output vs measurement"),
            _table(["step", "controller", "model final error (last 0.5 s)",
                    "model RMS error", "Smith prediction RMS error"], rows)]


def _section_sinusoid(res: ReproduceResult) -> list[str]:
    met, cfg = res.metrics, res.config
    if not met.get("sinusoid"):
        return []
    pv = met.get("design", {}).get("preview", {}).get("sinusoid")
    return ["<h2>Sinusoidal tracking (Fig. 9)</h2>",
            f"<p class='small'>Reference {cfg.sinusoid_offset:g} ± {cfg.sinusoid_amplitude:g} N "
            f"at {cfg.sinusoid_frequency:g} Hz (the paper gives no offset, amplitude or "
            "frequency: declared calibration choices), setpoint "
            f"{'previewed' if pv else 'held'}. Errors exclude the first period.</p>",
            _img(res.out / FIGURES["sinusoid"], "sinusoidal tracking"),
            _table(["controller", "max |r - y| [N]", "RMS error [N]"], [
                [CONTROLLER_LABELS[c], _fmt(v["max_error"]), _fmt(v["rms_error"])]
                for c, v in met["sinusoid"].items()])]


def _section_q(res: ReproduceResult) -> list[str]:
    met = res.metrics
    parts: list[str] = []
    qr = met.get("q_readings")
    if qr:
        parts += [
            "<h2>The Q filter: two readings of eq. (11)</h2>",
            "<p>The paper prints Q(s) = f²/(s² + 1.414 f s + f²) with \"f = 60 Hz\". "
            "Substituted as printed, f = 60 is a natural frequency of 60 rad/s (9.55 Hz): "
            "the default here. Read instead as a 60 Hz -3 dB frequency (2π·60 rad/s), the "
            "filter passes six times higher frequencies. The DOB loop is robustly stable "
            "only while |Q_d Δ| &lt; 1 (small gain), Δ the measured relative error between "
            "the finger and the identified model.</p>",
            _table(["reading", "cutoff [Hz]", "measured max |Q_d Δ|", "small gain",
                    "PFC+DOB mean settling", "steps settled", "sinusoid max error",
                    "input std, last 1 s"],
                   [[v["label"], _fmt(v["cutoff_hz"], digits=4), _fmt(v["max_q_delta"]),
                     v["small_gain"], _fmt(v.get("settling_time_mean"), " s"),
                     f"{v.get('steps_settled', '—')}/{v.get('steps_run', '—')}",
                     _fmt(v.get("sinusoid_max_error"), " N"),
                     _fmt(v.get("input_std"), " MPa", 2)] for v in qr.values()], "paper")]
    sens = met.get("cutoff_sensitivity")
    if sens:
        parts += [
            "<h3>Sensitivity to the Q cutoff (supplementary)</h3>",
            _table(["cutoff [Hz]", "mean settling of settled steps", "steps settled",
                    "sinusoid max error", "input std, last 1 s", "measured max |Q_d Δ|"],
                   [[k, _fmt(v["settling_time_mean"], " s"),
                     f"{v['steps_settled']}/{v['steps_run']}",
                     _fmt(v["sinusoid_max_error"], " N"), _fmt(v["input_std"], " MPa", 2),
                     _fmt(v.get("max_q_delta"))] for k, v in sens.items()]),
            "<p class='small'>max |Q_d Δ| is measured: the finger's sampled frequency "
            "response from small sine tests (noise off) about the operating point of each "
            "step reference, divided by the identified model with its dead time; the worst "
            "of the operating points is shown.</p>",
            _img(res.out / FIGURES["robustness"], "DOB robustness")]
    return parts


def _section_margins(res: ReproduceResult) -> list[str]:
    mg = res.metrics.get("margins")
    if not mg:
        return []
    names = {"pfc": "PFC", "pfc_dob_60rad": "PFC+DOB, Q 60 rad/s (9.55 Hz)",
             "pfc_dob_60hz": "PFC+DOB, Q 60 Hz"}
    rows = []
    for where, per in mg.items():
        for name, d in per.items():
            rows.append([where, names.get(name, name), "yes" if d["stable"] else "no",
                         _fmt(d["gain_margin_db"], " dB"), _fmt(d["phase_margin_deg"], "°"),
                         _fmt(d["delay_margin_ms"], " ms"), _fmt(d["ms"]),
                         _fmt(d["disk_margin"])])
    return ["<h2>Loop margins (both readings of eq. 11)</h2>",
            "<p>The whole loop's margins (pfcdob.analysis.loop): the designs from the "
            "identified model, around that model and around the nominal finger's "
            "small-signal model at the middle step's force (BalloonFinger.linearize). "
            "Ms is the peak of the sensitivity; the disk margin the balanced one.</p>",
            _table(["plant", "design", "stable", "GM", "PM", "delay margin", "Ms",
                    "disk margin"], rows)]


def _section_scheduled(res: ReproduceResult) -> list[str]:
    met = res.metrics
    sch = met.get("scheduled")
    if not sch:
        return []
    names = {"pfc": "PFC", "pfc_dob": "PFC+DOB"}
    rows = []
    for where, plain, sched in (("experiment plant", met, sch),
                                ("nominal finger", met.get("nominal_plant") or {},
                                 sch.get("nominal_plant") or {})):
        for c in ("pfc", "pfc_dob"):
            for label, src in (("one FOPDT", plain), ("scheduled map", sched)):
                step = src.get("step", {})
                sin = src.get("sinusoid", {}).get(c, {})
                if not step:
                    continue
                st = [step.get(k, {}).get(c, {}).get("settling_time") for k in ("1", "2", "3")]
                ov = [step.get(k, {}).get(c, {}).get("overshoot_pct") for k in ("1", "2", "3")]
                rows.append([where, names[c], label, " / ".join(_fmt(v, " s") for v in st),
                             " / ".join(_fmt(v, " %") for v in ov),
                             _fmt(sin.get("max_error"), " N")])
    mm = sch.get("map", {})
    pts = ", ".join(f"{f:.2f} N: K {m['gain']:.1f}, T {m['time_constant']:.3f} s"
                    for f, m in zip(mm.get("forces", []), mm.get("models", []), strict=False))
    pops = [(label, p) for label, p in (("one FOPDT", met.get("population")),
                                          ("scheduled map", sch.get("population"))) if p]
    prow = [[label, names[c], _fmt(p[c]["settling_time"]["p50"], " s"),
             _fmt(p[c]["sinusoid_max_error"]["p50"], " N"),
             _fmt(p["dob_helps_fraction"]["settling_time"] * 100, " %") if c == "pfc_dob"
             else ""] for label, p in pops for c in ("pfc", "pfc_dob")]
    ptable = ([f"<p>On the population ({pops[0][1]['n']} fingers about the experiment "
               "plant, the same fingers for both models):</p>",
               _table(["model", "controller", "median settling (2 N)",
                       "median sinusoid max error", "PFC+DOB settles faster"], prow)]
              if pops else [])
    return ["<h2>Operating-point models (supplementary)</h2>",
            "<p>A staircase step test on the nominal finger (inputs "
            f"{', '.join(f'{v:g}' for v in sch.get('levels', []))} MPa, up and down) gives "
            f"one FOPDT per level: {pts}. PFC and PFC+DOB scheduled over that map (the "
            "setpoint as the operating force) run the same experiments beside the "
            "controllers designed on the one identified FOPDT, as measured.</p>",
            _table(["plant", "controller", "model", "settling 1 / 2 / 3 N",
                    "overshoot 1 / 2 / 3 N", "sinusoid max error"], rows), *ptable]


def _section_variation(res: ReproduceResult) -> list[str]:
    met = res.metrics
    var, pop, nom = met.get("variation"), met.get("population"), met.get("nominal_plant")
    if not var and not pop and not nom:
        return []
    parts = ["<h2>Plant variation (predictions)</h2>",
             "<p>The paper's case for the DOB: PFC \"could deteriorate when the real plant "
             "varies\". The controllers designed on the nominal finger's identified model "
             "run unchanged on the nominal finger itself, on further drifts of the "
             "experiment plant and on a population drawn about it.</p>"]
    if nom:
        refs = met.get("step_references", {})
        rows = []
        for key, per in nom.get("step", {}).items():
            for c in ("pfc", "pfc_dob"):
                if c in per:
                    rows.append([f"step {refs.get(key, key):g} N", CONTROLLER_LABELS[c],
                                 _fmt(per[c]["settling_time"], " s"),
                                 _fmt(met["step"].get(key, {}).get(c, {}).get("settling_time"),
                                      " s")])
        for c, v in nom.get("sinusoid", {}).items():
            rows.append(["sinusoid max error", CONTROLLER_LABELS[c], _fmt(v["max_error"], " N"),
                         _fmt(met.get("sinusoid", {}).get(c, {}).get("max_error"), " N")])
        ni, ei = nom.get("improvement", {}), met.get("improvement", {})
        for k, label in (("settling_time_pct", "settling-time improvement"),
                         ("sinusoid_max_error_pct", "sinusoid max-error improvement")):
            rows.append([label, "PFC+DOB vs PFC", _fmt(ni.get(k), " %"), _fmt(ei.get(k), " %")])
        parts += ["<h3>The same experiments on the nominal finger (supplementary)</h3>",
                  "<p class='small'>The plant as at its step test: the model fits it, so "
                  "there is little for the DOB to remove.</p>",
                  _table(["experiment", "controller", "nominal finger", "experiment plant"],
                         rows)]
    if var:
        rows = []
        for name, v in var.items():
            for c in ("pfc", "pfc_dob"):
                x = v[c]
                rows.append([name, CONTROLLER_LABELS[c], _fmt(x["settling_time_mean"], " s"),
                             f"{x['steps_settled']}/{x['steps_run']}",
                             _fmt(x["sinusoid_max_error"], " N")])
        parts.append(_table(["finger", "controller", "mean settling of settled steps",
                             "steps settled", "sinusoid max error"], rows))
    if pop:
        h = pop["dob_helps_fraction"]
        rows = []
        for c in ("pfc", "pfc_dob"):
            for key, unit in (("settling_time", " s"), ("sinusoid_max_error", " N")):
                p = pop[c][key]
                rows.append([CONTROLLER_LABELS[c], key.replace("_", " "), _fmt(p["p5"], unit),
                             _fmt(p["p50"], unit), _fmt(p["p95"], unit),
                             f"{100 * p['finite_fraction']:.0f} %"])
        parts += [f"<p>{pop['n']} fingers about the experiment plant, every assumption "
                  "parameter times an independent "
                  f"factor in [1 - {pop['spread']:g}, 1 + {pop['spread']:g}]: PFC+DOB beats PFC "
                  f"on the {pop['step']:g} N step's settling on "
                  f"{100 * h['settling_time']:.1f} % of the fingers and on the sinusoid's max "
                  f"error on {100 * h['sinusoid_max_error']:.1f} %. Per-finger numbers: "
                  "<code>population.csv</code>.</p>",
                  _table(["controller", "metric", "p5", "median", "p95", "settled / finite"],
                         rows),
                  _img(res.out / FIGURES["population"], "population")]
    return parts


def write_html(res: ReproduceResult) -> Path:
    """Write ``report.html`` (one self-contained page, images embedded).

    Parameters
    ----------
    res : ReproduceResult
        What the reproduction produced; its figures must have been written.

    Returns
    -------
    pathlib.Path
        The page, written atomically.
    """
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>pfcdob report</title>"
             f"<style>{CSS}</style></head><body>",
             "<h1>PFC with disturbance observer: reproduction on the virtual finger</h1>",
             "<p>After Nagase, Satoh, Saga and Suzumori, <i>Predictive Functional Control "
             "with Disturbance Observer for Tendon-Driven Balloon Actuator</i>. The "
             "controllers were designed only from the model identified from the virtual "
             "finger's own step test. Nothing was tuned to match the paper.</p>"]
    for section in (_section_model, _section_plant, _section_design, _section_paper,
                    _section_steps,
                    _section_prediction, _section_sinusoid, _section_q, _section_margins,
                    _section_scheduled, _section_variation):
        parts.extend(section(res))
    parts.append(
        f"<p class='small'>Generated by pfcdob; wall time {res.wall_time:.1f} s; seed "
        f"{res.config.seed}. Run logs: <code>runs/*.csv</code>; numbers: "
        "<code>metrics.json</code>.</p></body></html>")
    path = res.out / "report.html"
    from pfcdob._jsonio import atomic_open

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(parts))
    return path
