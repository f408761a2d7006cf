"""``pfcdob tune``: the model, the Q cutoff and T_CLRT chosen from measurements (pfcdob.tuning).

::

    pfcdob tune --plant virtual --force 1,2,3 --out tuned/
    pfcdob tune --plant udp://127.0.0.1:9000 --force 2 --out tuned/
    pfcdob tune --step-csv step.csv --freq-csv freq.csv --force 1,2 --tclrt 0.1 --out tuned/

Every candidate design about the rules' choice is verified in closed loop (steps
and a sinusoid, on the plant and, on the virtual finger, on a population of fingers
drawn about it); the design is the verified one of least cost. Writes
``DIR/design.toml`` (``pfcdob run --design``, ``pfcdob export-c --design``; not
written, exit status 2, when no candidate is verified),
``DIR/tune.html`` (self-contained: figures embedded), ``DIR/tune.json``, and the
measurements ``DIR/step_test.csv`` and ``DIR/frequency_response.csv`` (columns
``force,freq_hz,re,im``: the offline mode reads them back). See docs/tuning.md.
"""

from __future__ import annotations

import argparse
import base64
import csv
import html
import io
import math
import sys
from pathlib import Path
from typing import Any

from pfcdob.cli import (
    CLIError,
    check_output_dir,
    comma_floats,
    rest_timeout,
    rest_timeout_at,
    seed_int,
)
from pfcdob.cli._bench import PLANT_HELP, add_bench_option


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune", help="choose the Q cutoff and T_CLRT from measurements on the plant",
        description="Step test and FOPDT fit, sine tests about the operating forces, the "
        "largest Q cutoff whose measured max |Q_d Delta| <= --margin, and the smallest "
        "non-oscillatory T_CLRT (PFC alone, the slowest first, then bisecting for the "
        "edge); then every candidate "
        "design about them verified in closed loop (PFC+DOB and PFC alone, steps and a "
        "sinusoid, on the plant and a population of virtual fingers), the verified one of "
        "least cost written to design.toml, every verdict to tune.html. Offline with "
        "--step-csv and --freq-csv (T_CLRT from --tclrt, verified on the model).",
    )
    p.add_argument("--plant", default=None,
                   help=PLANT_HELP + " (default virtual)")
    p.add_argument("--step-csv", metavar="FILE", help="offline: recorded step test (t,u,y)")
    p.add_argument("--freq-csv", metavar="FILE",
                   help="offline: frequency response (force,freq_hz,re,im)")
    p.add_argument("--force", default="1,2,3", help="operating forces [N], comma-separated")
    p.add_argument("--margin", type=float, default=0.5, help="bound on max |Q_d Delta|")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier tune in --out")
    p.add_argument("--ts", type=float, default=None,
                   help="sample time [s] (default 0.002; offline: the record's)")
    p.add_argument("--u-min", type=float, default=None, help="safe input minimum [MPa]")
    p.add_argument("--u-max", type=float, default=None, help="safe input maximum [MPa]")
    p.add_argument("--safe-command", type=float, default=None,
                   help="rest input [MPa] (default 0)")
    add_bench_option(p)
    p.add_argument("--step-amplitude", type=float, default=0.05, help="step test [MPa]")
    p.add_argument("--freqs", default=None, help="sine frequencies [Hz], comma-separated")
    p.add_argument("--sine-amplitude", type=float, default=0.005, help="sine amplitude [MPa]")
    p.add_argument("--sine-settle", type=float, default=0.0,
                   help="hold at the operating point before each sine [s] (default 0: each "
                   "sine starts where the one before ended)")
    p.add_argument("--sine-window", type=float, default=1.0, help="shortest fit window [s]")
    p.add_argument("--cutoffs", default=None,
                   help="Q cutoff candidates [Hz], comma-separated, each below the Nyquist "
                   "frequency (default: 0.5 to 60 Hz, robustness.DEFAULT_CUTOFFS)")
    p.add_argument("--tclrts", default=None, help="T_CLRT candidates [s], comma-separated")
    p.add_argument("--tclrt", type=float, default=0.1, help="offline: T_CLRT [s]")
    p.add_argument("--trial-duration", type=float, default=3.0, help="one trial [s]")
    p.add_argument("--max-trials", type=int, default=30, help="at most this many trials")
    p.add_argument("--rest", type=float, default=1.0,
                   help="rest at the safe input before each phase [s] (default 1)")
    p.add_argument("--rest-timeout", type=rest_timeout, default=10.0,
                   help="before the step test, wait at most this much longer for the force "
                   "to come to rest [s] (default 10)")
    p.add_argument("--force-model", action="store_true",
                   help="tune from a step test whose checks found problems")
    p.add_argument("--population", type=int, default=20,
                   help="virtual: verify on this many fingers drawn about the finger "
                   "(default 20; 0: none)")
    p.add_argument("--population-spread", type=float, default=0.2,
                   help="relative half-width of the population's parameter factors")
    p.add_argument("--seed", type=seed_int, default=0, help="virtual finger noise seed")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate")
    p.add_argument("--reset-plant", action="store_true", help="udp: reset a simulated plant")
    p.add_argument("--spin-us", type=float, default=300.0, help="busy-wait [us]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_tune)


def read_freq_csv(path: str | Path) -> tuple[list[float], Any, Any]:
    """``(forces, freqs_hz, G)`` of a ``force,freq_hz,re,im`` CSV (one block per force)."""
    import numpy as np

    from pfcdob._csvio import CSVError, read_columns

    try:
        tab = read_columns(path, ("force", "freq_hz", "re", "im"))
    except CSVError as exc:
        raise CLIError(str(exc)) from None
    c = tab.columns
    rows: dict[float, list[tuple[float, complex]]] = {}
    for f, fr, re_, im in zip(c["force"], c["freq_hz"], c["re"], c["im"], strict=True):
        rows.setdefault(float(f), []).append((float(fr), complex(re_, im)))
    if not rows:
        raise CLIError(f"{path}: no operating point")
    forces = sorted(rows)
    freqs = [f for f, _ in rows[forces[0]]]
    if any([f for f, _ in rows[k]] != freqs for k in forces):
        raise CLIError(f"{path}: every force must have the same frequencies")
    return forces, np.array(freqs), np.array([[g for _, g in rows[k]] for k in forces])


def write_freq_csv(path: Path, res: Any) -> None:
    from pfcdob._jsonio import atomic_open

    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["force", "freq_hz", "re", "im"])
        for f, g in zip(res.forces, res.response, strict=True):
            for fr, v in zip(res.freqs_hz, g, strict=True):
                w.writerow([repr(float(f)), repr(float(fr)), repr(float(v.real)),
                            repr(float(v.imag))])


def _limits(args: argparse.Namespace, plant: Any, what: str = "--plant") -> tuple[float,
                                                                                 float]:
    from pfcdob.cli.run import plant_limits

    return plant_limits(args, plant, what)


def _offline(args: argparse.Namespace, forces: list[float]) -> Any:
    from pfcdob.cli.identify import read_step_csv
    from pfcdob.identify import StepTestData
    from pfcdob.tuning import tune_from_records

    if not (args.step_csv and args.freq_csv):
        raise CLIError("offline tuning needs both --step-csv and --freq-csv")
    t, u, y = read_step_csv(args.step_csv)
    ts = _data_ts(t, args)
    fr_forces, freqs, G = read_freq_csv(args.freq_csv)
    if args.force_given and sorted(forces) != fr_forces:
        raise CLIError(f"--force {args.force}: {args.freq_csv} has operating points "
                       f"{', '.join(f'{f:g}' for f in fr_forces)} N")
    return tune_from_records(StepTestData(t, u, y, ts), (freqs, G), fr_forces,
                             tclrt=args.tclrt,
                             u_limits=_limits(args, None, "offline tuning (--step-csv)"),
                             margin=args.margin, strict=not args.force_model,
                             **args.cutoff_kw)


def _data_ts(t: Any, args: argparse.Namespace) -> float:
    """The sample time of a record: the median interval, its jitter said, --ts compared."""
    import sys

    import numpy as np

    from pfcdob._csvio import sample_time

    dt = np.diff(np.asarray(t, dtype=float))
    if dt.size == 0 or not np.all(dt > 0):
        raise CLIError(f"{args.step_csv}: the time column must increase")
    ts = sample_time(t)
    jitter = float(np.max(np.abs(dt - ts))) / ts
    if jitter > 0.01:
        print(f"pfcdob tune: warning: {args.step_csv}: sample intervals vary by up to "
              f"{100 * jitter:.3g} % of the median {ts:g} s; tuning at {ts:g} s",
              file=sys.stderr)
    if args.ts_given and abs(args.ts - ts) > 1e-6 * ts:
        print(f"pfcdob tune: warning: --ts {args.ts:g} s differs from the record's "
              f"{ts:g} s; the record's is used (the design runs at it)", file=sys.stderr)
    return ts


def _online(args: argparse.Namespace, forces: list[float], progress: Any) -> Any:
    from pfcdob.cli.run import in_process, open_backend
    from pfcdob.tuning import DEFAULT_TCLRTS, SineTest, tune

    kw: dict[str, Any] = {"amplitude": args.sine_amplitude, "settle": args.sine_settle,
                          "min_duration": args.sine_window,
                          "transient": min(1.0, args.sine_window)}
    if args.freqs:
        kw["freqs_hz"] = tuple(comma_floats(args.freqs, "--freqs"))
    tclrts = comma_floats(args.tclrts, "--tclrts") if args.tclrts else DEFAULT_TCLRTS
    if not in_process(args.plant):  # before anything is opened or moved
        _limits(args, None)
    backend, plant = open_backend(args.plant, args.ts, args.seed, args.baud, args.reset_plant,
                                  bench=args.bench_obj, given=getattr(args, "given", None))
    try:
        sine = SineTest(**kw)
        if not args.no_progress:
            _announce_plan(args, forces, sine, tclrts)
        if plant is None:
            from pfcdob.hw.steptest import PacedPlant

            plant_obj: Any = PacedPlant(backend, args.ts, args.spin_us * 1e-6)
        else:
            plant_obj = plant
        return tune(plant_obj, forces, margin=args.margin, u_limits=_limits(args, plant),
                    u_safe=args.safe_command, step_amplitude=args.step_amplitude, sine=sine,
                    tclrts=tclrts, trial_duration=args.trial_duration,
                    max_trials=args.max_trials, rest=args.rest,
                    rest_timeout=args.rest_timeout,
                    strict=not args.force_model, progress=progress,
                    population=_population(args, plant), **args.cutoff_kw)
    finally:
        from pfcdob.hw.backends import release

        release(backend, args.safe_command)


def _population(args: argparse.Namespace, plant: Any) -> list[Any]:
    """Fingers drawn about the virtual finger (none for a real plant)."""
    if plant is None or args.population == 0:
        return []
    import numpy as np

    from pfcdob.finger import BalloonFinger

    return [BalloonFinger(plant.params.sample(np.random.default_rng([args.seed, i]),
                                              args.population_spread),
                          seed=args.seed + 1 + i)
            for i in range(args.population)]


#: the options each mode of tune uses (the rest are refused: refuse_unused); an option
#: added to the parser must be placed here (tests/test_options_act.py)
COMMON = {"force", "margin", "out", "overwrite", "ts", "u_min", "u_max", "bench", "cutoffs",
          "force_model", "no_progress"}
OFFLINE = COMMON | {"step_csv", "freq_csv", "tclrt"}
ONLINE = COMMON | {"plant", "safe_command", "step_amplitude", "freqs", "sine_amplitude",
                   "sine_settle", "sine_window", "tclrts", "trial_duration", "max_trials",
                   "rest", "rest_timeout", "population", "population_spread", "seed", "baud",
                   "reset_plant", "spin_us"}
USES: dict[str, set[str]] = {"offline tuning (--step-csv/--freq-csv)": OFFLINE,
                             "tuning on a plant (--plant)": ONLINE}


def cmd_tune(args: argparse.Namespace) -> int:
    from pfcdob.cli import refuse_unused
    from pfcdob.cli._bench import apply_bench

    mode = [*USES][0 if args.step_csv or args.freq_csv else 1]
    refuse_unused(args, USES[mode], mode)
    apply_bench(args, plant="virtual", safe_command=0.0)  # --ts: the record's offline
    forces = comma_floats(args.force, "--force")
    args.ts_given = args.ts is not None
    args.ts = 0.002 if args.ts is None else args.ts
    if not (args.step_csv or args.freq_csv):  # on a plant: the wait for rest, at this ts
        rest_timeout_at(args.rest_timeout, args.ts)
    args.force_given = args.force != "1,2,3"
    if not (math.isfinite(args.margin) and args.margin > 0):
        raise CLIError(f"--margin must be > 0, got {args.margin!r}")
    if not (math.isfinite(args.ts) and args.ts > 0):
        raise CLIError(f"--ts must be > 0, got {args.ts!r}")
    if not 0 <= args.population <= 1000:
        raise CLIError(f"--population must be in [0, 1000], got {args.population!r}")
    args.cutoff_kw = {}
    if args.cutoffs is not None:  # checked before anything moves: the rule runs late
        cutoffs = comma_floats(args.cutoffs, "--cutoffs")
        # offline the record's sample time decides the Nyquist frequency (checked there)
        nyq = math.inf if args.step_csv or args.freq_csv else 0.5 / args.ts
        if not all(0 < c < nyq for c in cutoffs):
            raise CLIError(f"--cutoffs must be frequencies in (0, {nyq:g}) Hz (below the "
                           f"Nyquist frequency), got {args.cutoffs!r}")
        args.cutoff_kw = {"cutoffs": tuple(cutoffs)}
    if not (math.isfinite(args.population_spread) and 0 <= args.population_spread < 1):
        raise CLIError(f"--population-spread must be in [0, 1), got "
                       f"{args.population_spread!r}")
    out = Path(args.out)
    _check_out(out, args.overwrite)
    try:
        if args.step_csv or args.freq_csv:
            res = _offline(args, forces)
        else:
            res = _with_progress(args, forces)
    except ValueError as exc:  # IdentificationError included
        raise CLIError(str(exc)) from None
    _write(out, res, args.overwrite, args.bench_obj)
    print(f"model: K={res.model.gain:.4g} N/MPa, T={res.model.time_constant:.4g} s, "
          f"L={res.model.delay:.4g} s")
    print(f"Q cutoff: {res.cutoff_hz:.4g} Hz (max |Q_d Delta| "
          f"{max(res.cutoff.max_q_delta[res.cutoff.candidates == res.cutoff_hz]):.3g} "
          f"<= {args.margin:g})")
    print(f"T_CLRT: {res.tclrt:g} s ({res.tclrt_note})")
    print(f"verification: {res.verification_note}")
    if res.chosen is None:
        raise CLIError(f"{res.why_not_verified()} (no design written; see "
                       f"{out / 'tune.html'})")
    v = res.chosen
    print(f"design: {v.candidate.label} (verified: settling {v.settling_time:.3g} s, "
          f"overshoot {v.overshoot_pct:.1f} %, sinusoid RMS error {v.sine_rms:.3g} N, "
          f"input std {v.input_std:.2g} MPa"
          + ("" if math.isnan(v.population_failed) else
             f", {100 * v.population_failed:.0f} % of the population's runs failed") + ")")
    _print_margins(res)
    print(f"wrote {out / 'design.toml'} and {out / 'tune.html'}")
    return 0


def _gm_pm(m: dict[str, Any]) -> tuple[str, str]:
    gm = "inf" if m["gain_margin_db"] is None else f"{m['gain_margin_db']:.1f} dB"
    pm = "none" if m["phase_margin_deg"] is None else f"{m['phase_margin_deg']:.1f} deg"
    return gm, pm


def _print_margins(res: Any) -> None:
    """Per force: on the plant's small-signal model where it has one, else the identified
    model's once (the same at every force) and each force's measured response; then the
    low margins flagged."""
    per_force = len({repr(sorted(m.items())) for m in res.margins.values()}) > 1 or \
        len(res.margins) == 1
    if per_force:
        for f, m in res.margins.items():
            gm, pm = _gm_pm(m)
            print(f"  margins at {f} N: GM {gm}, PM {pm}, Ms {m['ms']:.2f}, disk margin "
                  f"{m['disk_margin']:.2f} ({'stable' if m['stable'] else 'UNSTABLE'})")
    elif res.margins:
        m = next(iter(res.margins.values()))
        gm, pm = _gm_pm(m)
        print(f"  margins on the identified model (one model, the same at every force): "
              f"GM {gm}, PM {pm}, Ms {m['ms']:.2f}, disk margin {m['disk_margin']:.2f} "
              f"({'stable' if m['stable'] else 'UNSTABLE'})")
    for f, m in res.margins_measured.items():
        gm, pm = _gm_pm(m)
        print(f"  margins on the measured response at {f} N: GM {gm}, PM {pm}, "
              f"Ms {m['ms']:.2f}")
    for w in res.low_margins():
        print(f"  WARNING: low margin: {w}")


def _announce_plan(args: argparse.Namespace, forces: list[float], sine: Any,
                   tclrts: Any) -> None:
    """The planned plant time, before anything moves."""
    from pfcdob.tuning import planned_plant_time

    p = planned_plant_time(forces, ts=args.ts, rest=args.rest, sine=sine, tclrts=tclrts,
                           max_trials=args.max_trials, trial_duration=args.trial_duration)
    print(f"pfcdob tune: plant time at most about {p['total']:.0f} s "
          f"({p['total'] / 60:.1f} min): step test {p['step']:.0f} s, operating points and "
          f"sine tests about {p['sines']:.0f} s, T_CLRT trials at most {p['tclrt']:.0f} s, "
          f"verification at most {p['verify']:.0f} s", file=sys.stderr)


def _with_progress(args: argparse.Namespace, forces: list[float]) -> Any:
    if args.no_progress:
        return _online(args, forces, None)
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    with Progress(TextColumn("[bold]tune[/]"), BarColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
                  console=console, transient=True) as prog:
        task = prog.add_task("step test", total=1.0)

        def progress(phase: str, done: float, total: float) -> None:
            prog.update(task, completed=done, total=total, description=phase)

        return _online(args, forces, progress)


#: the files tune writes into --out
OUTPUTS = ("design.toml", "tune.html", "tune.json", "step_test.csv", "frequency_response.csv")


def _check_out(out: Path, overwrite: bool) -> None:
    """Before any measurement: --out writable, and no earlier results there unless --overwrite."""
    from pfcdob._outdir import existing_results

    check_output_dir(out, "--out", create=False)
    found = existing_results(out, OUTPUTS)
    if found and not overwrite:
        raise CLIError(f"--out {out} already holds results ({', '.join(found[:3])}): choose "
                       "another directory, or --overwrite to replace them")


def _with_bench(design: Any, bench: Any) -> Any:
    """The design with the bench file it was made on (its path and text), if any."""
    import dataclasses

    if bench is None:
        return design
    return dataclasses.replace(design, bench_source=bench.source, bench_text=bench.text)


def _write(out: Path, res: Any, overwrite: bool, bench: Any = None) -> None:
    """All outputs staged, then committed together: an old design.toml never survives a
    tune that verified none, and a failed write leaves the earlier results whole."""
    from pfcdob._jsonio import atomic_open, write_json
    from pfcdob._outdir import OutputExists, staged_output
    from pfcdob.modelio import save_design

    try:
        with staged_output(out, overwrite=overwrite, names=OUTPUTS) as stage:
            if res.chosen is not None:
                save_design(stage / "design.toml", _with_bench(res.to_design(), bench))
            res.step_test.to_csv(stage / "step_test.csv")
            write_freq_csv(stage / "frequency_response.csv", res)
            write_json(stage / "tune.json", res.to_dict())
            with atomic_open(stage / "tune.html", "w", encoding="utf-8") as fh:
                fh.write(report_html(res))
    except OutputExists as exc:
        raise CLIError(str(exc)) from None


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------
def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<figure><img alt="figure" src="data:image/png;base64,{data}"></figure>'


def _fig_response(res: Any) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from pfcdob.robustness import discrete_response

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    model = discrete_response(res.model, res.ts, res.freqs_hz)
    for f, g in zip(res.forces, res.response, strict=True):
        a1.loglog(res.freqs_hz, np.abs(g), "o-", ms=3, label=f"measured at {f:g} N")
        a2.semilogx(res.freqs_hz, np.degrees(np.unwrap(np.angle(g))), "o-", ms=3)
    a1.loglog(res.freqs_hz, np.abs(model), "k--", label="identified model")
    a2.semilogx(res.freqs_hz, np.degrees(np.unwrap(np.angle(model))), "k--")
    a1.set_ylabel("|G| [N/MPa]")
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("frequency [Hz]")
    a1.legend(fontsize=8)
    return _png(fig)


def _fig_q_delta(res: Any) -> str:
    import matplotlib.pyplot as plt

    c = res.cutoff
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.semilogx(c.candidates, c.max_q_delta, "o-", label="worst over operating points")
    a1.axhline(c.margin, color="r", ls="--", label=f"margin {c.margin:g}")
    a1.axvline(c.cutoff_hz, color="g", ls=":", label=f"chosen {c.cutoff_hz:.3g} Hz")
    a1.set_xlabel("Q cutoff [Hz]")
    a1.set_ylabel("max |Q_d Delta|")
    a1.legend(fontsize=8)
    for fc in sorted({c.cutoff_hz, float(c.candidates[-1])}):
        for f, q in zip(res.forces, res.q_delta_curves(fc), strict=True):
            a2.semilogx(res.freqs_hz, q, label=f"{fc:.3g} Hz at {f:g} N")
    a2.axhline(c.margin, color="r", ls="--")
    a2.set_xlabel("frequency [Hz]")
    a2.set_ylabel("|Q_d Delta|")
    a2.legend(fontsize=7)
    return _png(fig)


def _fig_trials(res: Any) -> str:
    import matplotlib.pyplot as plt

    if not res.trials:
        return "<p>No closed-loop trials (T_CLRT given).</p>"
    forces = sorted({t.force for t in res.trials})
    fig, axes = plt.subplots(1, len(forces), figsize=(5 * len(forces), 3.5), squeeze=False)
    for ax, f in zip(axes[0], forces, strict=True):
        for t in (t for t in res.trials if t.force == f):
            ax.plot(t.result.t, t.result.y, lw=1.0 if t.tclrt != res.tclrt else 2.0,
                    ls="--" if t.oscillatory else "-",
                    label=f"{t.tclrt:g} s{' (oscillatory)' if t.oscillatory else ''}")
        ax.axhline(f, color="k", lw=0.5)
        ax.set_title(f"step to {f:g} N, PFC alone")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("force [N]")
        ax.legend(fontsize=7)
    return _png(fig)


def _fig_verification(res: Any) -> str:
    import matplotlib.pyplot as plt

    shown = [v for v in res.verdicts if v is res.chosen]
    if res.chosen is None and res.verdicts:
        ran = [v for v in res.verdicts if v.runs]
        shown = [min(ran, key=lambda v: (len(v.reasons), math.inf if math.isnan(
            v.settling_time) else v.settling_time))] if ran else []
    if not shown:
        return ""
    v = shown[0]
    runs = [r for r in v.runs if r.plant == "measured" and r.result is not None]
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.3), squeeze=False)
    for ax, r in zip(axes[0], runs, strict=True):
        ax.plot(r.result.t, r.result.r, "k", lw=0.8, label="setpoint")
        ax.plot(r.result.t, r.result.y, lw=1.2, label="force")
        ax.set_title(f"{r.experiment}: {'passed' if r.passed else r.reason}", fontsize=8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("force [N]")
        ax.legend(fontsize=7)
    fig.suptitle(v.candidate.label + (" (the design)" if v is res.chosen else
                                      " (closest; not verified)"), fontsize=9, y=1.04)
    return _png(fig)


def _verification_table(res: Any) -> str:
    def pct(x: float) -> str:
        return "n/a" if math.isnan(x) else f"{100 * x:.0f} %"

    return _table(["candidate", "verified", "settling [s]", "overshoot %", "sinusoid RMS [N]",
                   "input std [MPa]", "population failed", "cost", "why not"],
                  [[("▶ " if v is res.chosen else "") + v.candidate.label,
                    "yes" if v.verified else "no", *([
                        f"{v.settling_time:.3g}", f"{v.overshoot_pct:.1f}",
                        f"{v.sine_rms:.3g}", f"{v.input_std:.2g}", pct(v.population_failed)]
                        if v.runs else ["not run"] * 5),
                    "" if math.isnan(v.cost) else f"{v.cost:.3g}", "; ".join(v.reasons)]
                   for v in res.verdicts])


def _margins_table(res: Any) -> str:
    def f(v: Any, fmt: str) -> str:
        return "none" if v is None else format(v, fmt)

    return _table(["force", "stable", "GM [dB]", "PM [deg]", "delay margin [ms]", "Ms", "Mt",
                   "disk margin"],
                  [[f"{k} N", "yes" if m["stable"] else "no", f(m["gain_margin_db"], ".1f"),
                    f(m["phase_margin_deg"], ".1f"), f(m["delay_margin_ms"], ".0f"),
                    f"{m['ms']:.2f}", f"{m['mt']:.2f}", f"{m['disk_margin']:.2f}"]
                   for k, m in res.margins.items()]) + (
        "<p>On the measured responses (the sine tests; within their band, stability "
        "not judged):</p>" + _table(
            ["force", "GM [dB]", "PM [deg]", "delay margin [ms]", "Ms", "Mt", "disk margin"],
            [[f"{k} N", f(m["gain_margin_db"], ".1f"), f(m["phase_margin_deg"], ".1f"),
              f(m["delay_margin_ms"], ".0f"), f"{m['ms']:.2f}", f"{m['mt']:.2f}",
              f"{m['disk_margin']:.2f}"] for k, m in res.margins_measured.items()])
        if res.margins_measured else "")


def _low_margins_html(res: Any) -> str:
    """The low margins (TuneResult.low_margins), flagged in red; nothing when none."""
    low = res.low_margins()
    if not low:
        return ""
    items = "".join(f"<li>{html.escape(w)}</li>" for w in low)
    return (f'<div class="low-margins" style="color:#b00;border:2px solid #b00;padding:4px">'
            f"<b>Low margins</b> (a gain margin under 6 dB or Ms over 2.0: little room "
            f"for a plant that differs from its model):<ul>{items}</ul></div>")


def _table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def report_html(res: Any) -> str:
    """The self-contained tune.html (figures embedded as base64 PNG)."""
    m, c = res.model, res.cutoff
    design = _table(["quantity", "value"], [
        ["model", f"K {m.gain:.4g} N/MPa, T {m.time_constant:.4g} s, L {m.delay:.4g} s"],
        ["fit findings", "; ".join(res.fit.warnings) or "none"],
        ["Q cutoff", f"{c.cutoff_hz:.4g} Hz (margin {c.margin:g})"],
        ["T_CLRT rule", f"{res.tclrt:g} s ({res.tclrt_note})"],
        ["verified design", res.chosen.candidate.label if res.chosen is not None
         else "none: " + res.why_not_verified()],
        ["input limits", f"[{res.u_min:.4g}, {res.u_max:.4g}] MPa"],
        ["operating points", ", ".join(f"{f:g} N" + ("" if math.isnan(u) else f" at {u:.4g} MPa")
                                       for f, u in zip(res.forces, res.inputs, strict=True))],
    ])
    cut = _table(["cutoff [Hz]", "max |Q_d Delta|", *[f"at {f:g} N" for f in res.forces],
                  "verdict"],
                 [[f"{fc:.4g}", f"{q:.3f}", *[f"{v:.3f}" for v in c.per_point[:, i]],
                   ("chosen" if fc == c.cutoff_hz else
                    "passes" if q <= c.margin else "rejected")]
                  for i, (fc, q) in enumerate(zip(c.candidates, c.max_q_delta, strict=True))])
    trials = _table(["T_CLRT [s]", "step [N]", "oscillatory", "reversals", "overshoot %",
                     "settling [s]"],
                    [[f"{t.tclrt:g}", f"{t.force:g}", "yes" if t.oscillatory else "no",
                      str(t.reversals), f"{t.overshoot_pct:.1f}", f"{t.settling_time:.3g}"]
                     for t in res.trials])
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>pfcdob tune</title>"
        "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
        "img{max-width:100%}</style></head><body><h1>pfcdob tune</h1>"
        f"<h2>Design</h2>{design}"
        f"<h2>Measured frequency response</h2>{_fig_response(res)}"
        f"<h2>|Q_d Delta| per cutoff</h2><p>The chosen cutoff is the largest candidate whose "
        f"measured max |Q_d Delta| over every operating point is at most the margin.</p>"
        f"{_fig_q_delta(res)}{cut}"
        f"<h2>T_CLRT trials</h2><p>PFC alone, from rest: the slowest T_CLRT, then a bisection "
        f"for the edge between the oscillatory and the calm candidates.</p>"
        f"{_fig_trials(res)}{trials}"
        f"<h2>Verification in closed loop</h2><p>{html.escape(res.verification_note)}. "
        "A step passes when it settles (5 % band) within the run, does not oscillate and "
        "overshoots by at most 20 %; the sinusoid when its RMS error after the first period "
        "is at most half its amplitude and it does not oscillate about it. A candidate is "
        "verified when every run on the plant passes and at most 10 % of the population's "
        "runs fail. The design is the verified candidate of least cost: settling time, "
        "sinusoid RMS error and input std, each relative to the best verified value, "
        f"multiplied.</p>{_fig_verification(res)}{_verification_table(res)}"
        f"<h2>Loop margins of the design</h2><p>{html.escape(res.margins_note)} "
        "(pfcdob.analysis.loop; the design must be stable with Ms at most 2.5 at every "
        f"force).</p>{_low_margins_html(res)}{_margins_table(res)}"
        "</body></html>\n"
    )
