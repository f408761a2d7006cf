"""``pfcdob sweep``: Monte-Carlo robustness study of PFC and PFC+DOB on the virtual finger.

Examples::

    pfcdob sweep --scenarios 10000 --duration 10 --out sweep-out
    pfcdob sweep --scenarios 200 --grid --tclrt-values 0.02,0.05,0.1,0.2 \\
        --cutoff-values 0.5,2,10,60 --out grid-out
    pfcdob sweep --scenarios 1000 --range delay=0.01:0.03 --json
    pfcdob sweep --scenarios 1000 --workers 2            # a local Dask cluster
    pfcdob sweep --scenarios 1000 --scheduler tcp://host:8786

Writes ``DIR/sweep.json`` (the summary, printed with ``--json``),
``DIR/scenarios.csv`` (one row per scenario and design: draws and metrics) and
figures: ``distributions.png`` (Monte-Carlo) or ``grid.png`` (the T_CLRT x
cutoff heat-maps).
"""

from __future__ import annotations

import contextlib
import csv
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pfcdob._jsonio import atomic_open, dumps, write_json
from pfcdob.cli import CLIError, check_output_dir, seed_int
from pfcdob.dob import PAPER_CUTOFF_HZ

if TYPE_CHECKING:
    from pfcdob.sweep import SweepConfig, SweepRanges, SweepResult

__all__ = ["register", "run"]

#: the fields of :class:`pfcdob.sweep.SweepRanges`, for the help text without importing the
#: sweep (numba); tests/test_startup.py checks the two agree
RANGE_NAMES = ("gain", "time_constant", "delay", "creep", "tau_creep", "noise",
               "model_gain", "model_time_constant", "model_delay")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="Monte-Carlo robustness sweep of PFC and PFC+DOB over plant uncertainty",
        description=(
            "Draw virtual-finger plants and identified-model errors from documented ranges, "
            "design PFC and PFC+DOB for each and simulate them in the compiled batch engine; "
            "report distributions of settling time, overshoot and tracking error and the "
            "fraction of unstable or oscillating runs. --grid maps T_CLRT x Q cutoff."
        ),
    )
    p.add_argument("--scenarios", type=int, default=1000, help="number of scenarios N (>= 1)")
    p.add_argument("--duration", type=float, default=10.0, help="length of each run, s")
    p.add_argument("--out", metavar="DIR", help="write sweep.json, scenarios.csv and figures")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results of an earlier sweep in --out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the whole sweep")
    p.add_argument("--ts", type=float, default=0.002, help="sample time, s")
    p.add_argument("--tclrt", type=float, default=0.1, help="T_CLRT, s (Monte-Carlo mode)")
    p.add_argument("--cutoff", type=float, default=PAPER_CUTOFF_HZ,
                   help="Q cutoff, Hz (Monte-Carlo mode; default 9.549: the paper's 60 rad/s)")
    p.add_argument("--step", type=float, default=2.0, help="step reference, N")
    p.add_argument("--range", action="append", default=[], metavar="NAME=MIN:MAX",
                   help="override a range (" + ", ".join(RANGE_NAMES)
                   + "); repeatable")
    p.add_argument("--grid", action="store_true", help="grid over T_CLRT x cutoff")
    p.add_argument("--tclrt-values", default="0.02,0.03,0.05,0.07,0.1,0.15,0.2",
                   help="T_CLRT grid, s (comma-separated)")
    p.add_argument("--cutoff-values", default="0.5,1,2,3,5,10,20,40,60",
                   help="cutoff grid, Hz (comma-separated)")
    p.add_argument("--chunk", type=int, default=500, help="scenarios per task")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the chunks on this Dask scheduler (tcp://host:port)")
    p.add_argument("--workers", type=int, help="start a local Dask cluster with N workers")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for the Dask scheduler (default 10)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _floats(name: str, text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CLIError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise CLIError(f"{name} must be positive numbers, got {text!r}")
    return sorted(set(vals))


def _ranges(items: list[str]) -> SweepRanges:
    from pfcdob.sweep import SweepRanges

    known = set(RANGE_NAMES)
    kw: dict[str, tuple[float, float]] = {}
    for item in items:
        name, sep, rest = item.partition("=")
        lo, sep2, hi = rest.partition(":")
        if not sep or not sep2:
            raise CLIError(f"--range must look like NAME=MIN:MAX, got {item!r}")
        if name not in known:
            raise CLIError(f"--range: unknown range {name!r}; choose from "
                           f"{', '.join(sorted(known))}")
        try:
            kw[name] = (float(lo), float(hi))
        except ValueError:
            raise CLIError(f"--range {name}: MIN and MAX must be numbers, got {rest!r}") from None
    try:
        return SweepRanges(**kw)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _client(args: Any) -> tuple[Any, Any]:
    if args.scheduler is None and args.workers is None:
        return None, None
    if args.scheduler is not None and args.workers is not None:
        raise CLIError("give --scheduler or --workers, not both")
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise CLIError("Dask is not installed: pip install 'pfcdob[dask]'") from None
    if args.workers is not None:
        if args.workers < 1:
            raise CLIError(f"--workers must be >= 1, got {args.workers}")
        import logging
        import signal

        # A terminal's Ctrl-C reaches every process of the group: the worker processes,
        # started while SIGINT is ignored, inherit that and leave the interrupt to this
        # one, which shuts them down. silence_logs: their cancelled tasks and closed
        # heartbeats on shutdown are not the user's; task errors still reach the client.
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1,
                                   processes=True, host="127.0.0.1", scheduler_port=0,
                                   dashboard_address="127.0.0.1:0",  # a free port, not 8787
                                   silence_logs=logging.CRITICAL)
        finally:
            signal.signal(signal.SIGINT, old)
        return Client(cluster), cluster
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise CLIError(f"--timeout must be > 0 s, got {args.timeout!r}")
    try:
        return Client(args.scheduler, timeout=f"{args.timeout}s"), None
    except (OSError, TimeoutError, ValueError) as exc:
        raise CLIError(f"cannot reach Dask scheduler {args.scheduler} within "
                       f"{args.timeout:g} s ({type(exc).__name__})") from None


#: the most scenarios one sweep runs (their draws and metrics stay in memory)
MAX_SCENARIOS = 1_000_000
#: the most samples of noise one chunk holds (--chunk x samples per run): 0.8 GB
MAX_CHUNK_SAMPLES = 100_000_000


def _check_bounds(args: Any) -> None:
    """Refuse, before any work, what cannot finish or fit (each limit in its message)."""
    if not 1 <= args.scenarios <= MAX_SCENARIOS:
        raise CLIError(f"--scenarios must be in 1..{MAX_SCENARIOS:,}, got {args.scenarios}")
    if args.chunk < 1:
        raise CLIError(f"--chunk must be >= 1, got {args.chunk}")
    if not (math.isfinite(args.ts) and args.ts > 0):
        raise CLIError(f"--ts must be > 0 s, got {args.ts!r}")
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise CLIError(f"--duration must be > 0 s, got {args.duration!r}")
    n = args.duration / args.ts
    per_chunk = min(args.chunk, args.scenarios) * n
    if per_chunk > MAX_CHUNK_SAMPLES:
        raise CLIError(f"--duration {args.duration:g} s at --ts {args.ts:g} s is {n:.3g} samples "
                       f"per run; x {min(args.chunk, args.scenarios)} scenarios per chunk that "
                       f"is above the limit of {MAX_CHUNK_SAMPLES:,} samples per chunk: "
                       "shorten the runs or lower --chunk")
    nyquist = 0.5 / args.ts
    cuts = [args.cutoff] if not args.grid else []
    for c in cuts:
        if not (math.isfinite(c) and 0 < c < nyquist):
            raise CLIError(f"--cutoff must be in (0, {nyquist:g}) Hz (below the Nyquist "
                           f"frequency 1/(2 ts)), got {c!r}")


def _check_config(cfg: SweepConfig) -> None:
    """Refuse setpoints the finger cannot reach (as ``reproduce`` does) and huge horizons."""
    from pfcdob.finger import FingerParams
    from pfcdob.pfc import MAX_HORIZON_SAMPLES

    top = FingerParams().max_force
    if cfg.step + abs(cfg.amplitude) > top:  # the reference rises to step + the sine
        raise CLIError(f"--step {cfg.step:g} N plus the {cfg.amplitude:g} N sinusoid is beyond "
                       f"what the virtual finger can reach (max contact force {top:.3g} N): "
                       f"use --step <= {top - abs(cfg.amplitude):.2f}")
    worst = max(d.tclrt for d in cfg.designs)
    if worst / cfg.ts > MAX_HORIZON_SAMPLES:
        raise CLIError(f"T_CLRT {worst:g} s / ts {cfg.ts:g} s = {worst / cfg.ts:.3g} samples of "
                       f"prediction horizon, above the limit of {MAX_HORIZON_SAMPLES:,}")


def _stop_workers(cluster: Any) -> None:
    """Ctrl-C: end the local cluster's worker processes now. A graceful close waits for
    each worker's running chunk (seconds) before its nanny kills it; the interrupted
    sweep's results are not wanted."""
    for nanny in list(getattr(cluster, "workers", {}).values()):
        proc = getattr(getattr(nanny, "process", None), "process", None)
        with contextlib.suppress(Exception):  # already gone, or another kind of worker
            proc.terminate()


#: the options each mode of sweep uses (the rest are refused: refuse_unused); an option
#: added to the parser must be placed here (tests/test_options_act.py)
COMMON = {"scenarios", "duration", "out", "overwrite", "json", "seed", "ts", "step", "range",
          "chunk", "scheduler", "workers", "timeout", "no_progress"}
USES = {"--grid": COMMON | {"grid", "tclrt_values", "cutoff_values"},
        "one design (no --grid)": COMMON | {"tclrt", "cutoff"}}
#: options that act only beside another: dest -> (the other's dest, its option)
NEEDS = {"timeout": ("scheduler", "--scheduler"), "overwrite": ("out", "--out")}


def _refuse_unused(args: Any) -> None:
    from pfcdob.cli import refuse_inert, refuse_unused

    mode = "--grid" if args.grid else "one design (no --grid)"
    refuse_unused(args, USES[mode], mode)
    given = getattr(args, "given", {})
    for dest, (other, opt) in NEEDS.items():
        if dest in given and getattr(args, other) in (None, ""):
            refuse_inert([given[dest]], f"without {opt}")


def run(args: Any) -> int:
    from pfcdob.sweep import Design, SweepConfig, grid_designs

    _refuse_unused(args)
    _check_bounds(args)
    ranges = _ranges(args.range)
    if args.grid:
        tcl = _floats("--tclrt-values", args.tclrt_values)
        cuts = _floats("--cutoff-values", args.cutoff_values)
        if max(cuts) >= 0.5 / args.ts:
            raise CLIError(f"--cutoff-values must be below the Nyquist frequency 1/(2 ts) = "
                           f"{0.5 / args.ts:g} Hz, got {max(cuts):g}")
        designs = grid_designs(tcl, cuts)
    else:
        designs = (Design("pfc", args.tclrt, args.cutoff), Design("pfc_dob", args.tclrt,
                                                                   args.cutoff))
    if args.seed < 0:
        raise CLIError(f"--seed must be an integer >= 0, got {args.seed}")
    try:
        cfg = SweepConfig(scenarios=args.scenarios, duration=args.duration, seed=args.seed,
                          ts=args.ts, designs=designs, ranges=ranges, step=args.step)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    _check_config(cfg)
    if args.out:
        from pfcdob._outdir import existing_results

        check_output_dir(args.out, "--out")
        found = existing_results(args.out, ("sweep.json", "scenarios.csv"))
        if found and not args.overwrite:
            raise CLIError(f"--out {args.out} already holds results ({', '.join(found[:3])}): "
                           "choose another directory, or --overwrite to replace them")
    client, cluster = _client(args)
    try:
        res = _run_with_progress(cfg, args, client)
    except KeyboardInterrupt:
        if cluster is not None:
            _stop_workers(cluster)
        raise
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    summary = res.summary()
    if args.grid:
        summary["grid"] = _grid_summary(res, tcl, cuts)
    if args.out:
        from pfcdob._outdir import OutputExists, staged_output

        try:
            with staged_output(Path(args.out), overwrite=args.overwrite) as out:
                write_json(out / "sweep.json", summary)
                _write_csv(res, out / "scenarios.csv")
                if args.grid:
                    _plot_grid(summary["grid"], out / "grid.png")
                else:
                    _plot_distributions(res, out / "distributions.png")
        except OutputExists as exc:
            raise CLIError(str(exc)) from None
    if args.json:
        print(dumps(summary, indent=2))
    else:
        _print_summary(summary)
    if res.missing:
        print(f"pfcdob sweep: error: {len(res.missing)} scenario(s) missing after retries: "
              f"{_ranges_text(res.missing)}", file=sys.stderr)
        return 1
    return 0


def _ranges_text(ids: list[int]) -> str:
    out, a = [], None
    for i, v in enumerate(ids):
        if a is None:
            a = v
        if i + 1 == len(ids) or ids[i + 1] != v + 1:
            out.append(f"{a}-{v}" if a != v else f"{a}")
            a = None
    return ",".join(out)


def _run_with_progress(cfg: SweepConfig, args: Any, client: Any) -> SweepResult:
    from pfcdob.sweep import run_sweep

    if args.no_progress:
        return run_sweep(cfg, chunk=args.chunk, client=client)
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("sweep"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("sweep", total=cfg.scenarios)
        return run_sweep(cfg, chunk=args.chunk, client=client,
                         progress=lambda done, total: bar.update(task, completed=done))


def _write_csv(res: SweepResult, path: Path) -> None:
    from pfcdob.batch import METRICS
    from pfcdob.sweep import DRAW_COLUMNS

    with atomic_open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["scenario", "design", "kind", "tclrt", "cutoff_hz", *DRAW_COLUMNS,
                    *METRICS])
        for i in range(res.config.scenarios):
            for k, d in enumerate(res.config.designs):
                w.writerow([i, d.label, d.kind, d.tclrt, d.cutoff_hz,
                            *(repr(float(v)) for v in res.draws[i]),
                            *(repr(float(v)) for v in res.metrics[i, k])])


def _grid_summary(res: SweepResult, tcl: list[float], cuts: list[float]) -> dict[str, Any]:
    """Bad-run fraction, median settling per cell; smallest T_CLRT that does not oscillate."""
    def cell(k: int) -> dict[str, Any]:
        uns = res.column(k, "unstable")
        osc = res.column(k, "oscillating")
        ok = np.isfinite(uns)
        st = res.column(k, "settling_time")[ok]
        from pfcdob.sweep import settled_summary

        s = settled_summary(st, res.config.duration)
        # the median over every run, a run that never settled counted as longer than the
        # duration (None: more than half never settled), and the settled fraction beside it
        return {"bad_fraction": float(np.mean((uns[ok] + osc[ok]) > 0)) if ok.any() else None,
                "median_settling_time": s["median_all"],
                "settled_fraction": s["settled_fraction"]}

    designs = res.config.designs
    pfc = [cell(k) for k, d in enumerate(designs) if d.kind == "pfc"]
    dob = [[cell(len(tcl) + i * len(cuts) + j) for j in range(len(cuts))]
           for i in range(len(tcl))]

    def smallest(cells: list[dict[str, Any]]) -> float | None:
        for t, c in zip(tcl, cells, strict=True):
            if c["bad_fraction"] == 0.0:
                return t
        return None

    return {
        "tclrt": tcl, "cutoff_hz": cuts, "duration": res.config.duration, "pfc": pfc,
        "pfc_dob": dob,
        "smallest_tclrt_without_oscillation": {
            "pfc": smallest(pfc),
            "pfc_dob": {f"{c:g}": smallest([dob[i][j] for i in range(len(tcl))])
                        for j, c in enumerate(cuts)},
        },
    }


def _plot_grid(grid: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tcl, cuts = grid["tclrt"], grid["cutoff_hz"]
    bad = np.array([[c["bad_fraction"] for c in row] for row in grid["pfc_dob"]], dtype=float)
    st = np.array([[np.nan if c["median_settling_time"] is None else c["median_settling_time"]
                    for c in row] for row in grid["pfc_dob"]], dtype=float)
    pbad = np.array([c["bad_fraction"] for c in grid["pfc"]], dtype=float)[:, None]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2),
                             gridspec_kw={"width_ratios": [len(cuts), len(cuts), 1.6]})
    sf = np.array([[np.nan if c.get("settled_fraction") is None else c["settled_fraction"]
                    for c in row] for row in grid["pfc_dob"]], dtype=float)
    dur = grid.get("duration")
    panels = ((axes[0], bad, "PFC+DOB: fraction unstable or oscillating", "Reds", (0, 1)),
              (axes[1], st, "PFC+DOB: median settling time [s] (settled %)\nover every run; "
               "a run that never settled counts as longer than the run", "viridis",
               (None, None)))
    for ax, data, title, cmap, (lo, hi) in panels:
        im = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap, vmin=lo, vmax=hi)
        ax.set_xticks(range(len(cuts)), [f"{c:g}" for c in cuts])
        ax.set_yticks(range(len(tcl)), [f"{t:g}" for t in tcl])
        ax.set_xlabel("Q cutoff [Hz]")
        ax.set_ylabel("T_CLRT [s]")
        ax.set_title(title, fontsize=10)
        for i in range(len(tcl)):
            for j in range(len(cuts)):
                v = data[i, j]
                if data is st:
                    label = (f"{v:.2f}" if np.isfinite(v) else
                             f"> {dur:g}" if dur else "n/a")
                    if np.isfinite(sf[i, j]):
                        label += f"\n{100 * sf[i, j]:.0f} %"
                    ax.text(j, i, label, ha="center", va="center", fontsize=6)
                elif np.isfinite(v):
                    ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
        fig.colorbar(im, ax=ax)
    im = axes[2].imshow(pbad, origin="lower", aspect="auto", cmap="Reds", vmin=0, vmax=1)
    axes[2].set_xticks([0], ["PFC"])
    axes[2].set_yticks(range(len(tcl)), [f"{t:g}" for t in tcl])
    axes[2].set_title("PFC alone: bad", fontsize=10)
    for i, v in enumerate(pbad[:, 0]):
        axes[2].text(0, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, dpi=110, format="png")
    plt.close(fig)


def _plot_distributions(res: SweepResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = (("settling_time", "settling time [s]"), ("overshoot_pct", "overshoot [%]"),
             ("max_error", "sinusoid max |r - y| [N]"), ("rms_error", "sinusoid RMS error [N]"))
    fig, axes = plt.subplots(1, len(names), figsize=(15, 3.6))
    for ax, (name, label) in zip(axes, names, strict=True):
        for k, d in enumerate(res.config.designs):
            v = res.column(k, name)
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=40, alpha=0.55, label="PFC+DOB" if d.kind == "pfc_dob" else "PFC")
        ax.set_xlabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("scenarios")
    axes[0].legend()
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, dpi=110, format="png")
    plt.close(fig)


def _print_summary(summary: dict[str, Any]) -> None:
    t = summary["timing"]
    print(f"{summary['config']['scenarios']} scenarios x {len(summary['designs'])} designs, "
          f"{summary['config']['duration']:g} s each: wall {t['wall_time']:.1f} s "
          f"(design {t['design_time']:.1f} s, simulation {t['sim_time']:.1f} s, noise "
          f"{t['noise_time']:.1f} s, compile/load {t['compile_time']:.1f} s), "
          f"{t['scenario_steps_per_second']:.3g} scenario-steps/s in the engine")
    if len(summary["designs"]) > 4:
        g = summary.get("grid", {}).get("smallest_tclrt_without_oscillation")
        if g:
            print(f"smallest T_CLRT without oscillation: PFC {g['pfc']}, PFC+DOB by cutoff "
                  f"{g['pfc_dob']}")
        return
    print(f"{'design':24s} {'settle med':>10s} {'settled':>8s} {'overshoot':>9s} "
          f"{'sin max':>8s} {'unstable':>8s} {'oscill.':>8s}")
    for label, d in summary["designs"].items():
        st, ov, me = d["settling_time"], d["overshoot_pct"], d["max_error"]

        def f(x: Any, fmt: str = ".3f") -> str:
            return "-" if x is None else format(x, fmt)

        frac = st.get("settled_fraction")
        print(f"{label:24s} {st['median_all_text']:>10s} "
              f"{'-' if frac is None else format(100 * frac, '.0f') + ' %':>8s} "
              f"{f(ov['median'], '.1f'):>9s} {f(me['median']):>8s} "
              f"{f(d['unstable_fraction']):>8s} {f(d['oscillating_fraction']):>8s}")
