"""``pfcdob identify``: fit an FOPDT model to step-test data (a CSV file or the virtual finger).

Examples::

    pfcdob identify step.csv                      # columns t,u,y
    pfcdob identify log.csv --t-col time --u-col p1 --y-col force --json
    pfcdob identify --virtual --plot fit.png --save finger.toml
    pfcdob identify --plant udp://127.0.0.1:5005 --u-min -0.4 --u-max 0.18 --save bench.toml
    pfcdob identify step.csv --strict --u-min 0 --u-max 0.2   # findings are errors (exit 2)
    pfcdob identify --show finger.toml            # validate and print a saved model

The fit is checked (``pfcdob.fit_fopdt``; ``docs/algorithms.md``,
"Identification"): each finding is printed as a ``warning:`` line and listed
under ``warnings`` in ``--json``; ``--strict`` turns them into an error.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob.cli import CLIError, check_outputs, rest_timeout, rest_timeout_at, seed_int
from pfcdob.cli._bench import add_bench_option
from pfcdob.identify import MIN_SAMPLES, FitResult, IdentificationError, fit_fopdt, step_test
from pfcdob.modelio import ModelFileError, load_model, save_model
from pfcdob.models import FOPDT

__all__ = ["load_model_arg", "read_step_csv", "register", "run"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "identify",
        help="fit an FOPDT model K exp(-Ls)/(Ts+1) to step-test data",
        description=(
            "Fit G(s) = K exp(-L s)/(T s + 1) by least squares to a recorded step test "
            "(CSV with a header row; u[k] is the input applied from t[k], y[k] the "
            "measurement at t[k]), or run the step test on the built-in virtual finger."
        ),
    )
    p.add_argument("data", nargs="?", metavar="DATA.csv", help="step-test data (CSV)")
    p.add_argument("--t-col", default="t", help="time column name, s (default: t)")
    p.add_argument("--u-col", default="u", help="input column name (default: u)")
    p.add_argument("--y-col", default="y", help="output column name (default: y)")
    p.add_argument("--virtual", action="store_true",
                   help="run the step test on the built-in virtual balloon finger")
    g = p.add_argument_group("step test (with --virtual, or on --plant)")
    g.add_argument("--amplitude", type=float, default=0.05,
                   help="input step, MPa (default 0.05: about 2 N)")
    g.add_argument("--u0", type=float, default=0.0, help="input before the step, MPa")
    g.add_argument("--duration", type=float, default=3.0,
                   help="recorded length, s (default 3; per channel with --channels: 5.5)")
    g.add_argument("--t-step", type=float, default=0.5, help="step time, s")
    g.add_argument("--seed", type=seed_int, default=0, help="sensor-noise seed")
    g.add_argument("--channels", type=int, default=None, help="with --virtual: a hand of "
                   "N fingers on one supply, a pulse of --amplitude per channel, the others "
                   "held at 1 N; --save writes a model bank (docs/hand.md)")
    g.add_argument("--ts", type=float, default=None, help="sample time, s (default 0.002)")
    g.add_argument("--save-data", metavar="FILE.csv", help="write the recorded step test")
    g.add_argument("--rest-timeout", type=rest_timeout, default=10.0,
                   help="--plant: hold --u0 until the force is at rest, at most this long "
                   "(s, default 10), before the step")
    g.add_argument("--no-progress", action="store_true", help="--plant: no progress line")
    sc = p.add_argument_group(
        "staircase (operating-point models; docs/identification.md)",
        "hold the input at each level in turn, up and then down, fit an FOPDT to every "
        "step, and write the map of K, T and L over the force (--save MAP.toml)")
    sc.add_argument("--staircase", metavar="LEVELS", nargs="?", const="record",
                    help="comma-separated input levels, e.g. 0.02,0.04,0.06,0.08 (with "
                    "--virtual); with DATA.csv the steps are read from the record")
    sc.add_argument("--hold", type=float, default=3.0,
                    help="seconds at each level (default 3)")
    sc.add_argument("--static-map", metavar="U_TOP", type=float, default=None,
                    help="instead: a slow ramp of the input from 0 to U_TOP and back "
                    "(--ramp-time s each way), binned into the static force-input "
                    "characteristic going up and coming down (its hysteresis)")
    sc.add_argument("--ramp-time", type=float, default=30.0,
                    help="seconds of each ramp of --static-map (default 30)")
    sc.add_argument("--lag", type=float, default=0.0,
                    help="--static-map: align the force with the input this many s "
                    "earlier (about T + L of the model: a ramp's force is late by it)")
    p.add_argument("--plant", default=None, metavar="URL",
                   help="run the test (the step test, --staircase or --static-map) on a "
                   "plant (udp://HOST:PORT, serial:DEVICE, python:MODULE:CLASS, a registered "
                   "SCHEME:ADDRESS; docs/hardware.md), paced at --ts, within --u-min/--u-max "
                   "(required); the safe command 0 is written at the end")
    add_bench_option(p)
    p.add_argument("--loss", choices=("linear", "soft_l1", "huber", "cauchy"), default="linear",
                   help="least-squares loss (soft_l1 resists outliers)")
    c = p.add_argument_group(
        "checks", "the record and the fit are checked (rest before the step, residuals against "
        "the noise, clipping, record length, SNR); findings are printed as warnings and listed "
        "in --json")
    c.add_argument("--strict", action="store_true",
                   help="treat every finding as an error (exit status 2)")
    c.add_argument("--u-min", type=float, default=None,
                   help="actuator lower limit (input units; --virtual: the finger's)")
    c.add_argument("--u-max", type=float, default=None,
                   help="actuator upper limit (input units; --virtual: the finger's)")
    c.add_argument("--y-min", type=float, default=None,
                   help="output saturation lower limit: samples at or below it are a finding")
    c.add_argument("--y-max", type=float, default=None,
                   help="output saturation upper limit: samples at or above it are a finding")
    p.add_argument("--plot", metavar="FILE.png", help="save a figure of data, fit and residuals")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--save", metavar="MODEL.toml", help="write the model for other commands")
    p.add_argument("--show", metavar="MODEL.toml", help="validate and print a saved model")
    p.add_argument("--overwrite", action="store_true",
                   help="allow replacing existing --save, --save-data and --plot files")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------
# input
# ---------------------------------------------------------------------------
def read_step_csv(path: str | Path, t_col: str = "t", u_col: str = "u",
                  y_col: str = "y") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read columns ``t_col, u_col, y_col`` of a CSV file with a header row.

    By the rules of :mod:`pfcdob._csvio` (every value finite, time strictly
    increasing, at least ``MIN_SAMPLES`` rows). Raises
    :class:`pfcdob.cli.CLIError` with the reader's one-line reason (file and line).
    """
    from pfcdob._csvio import CSVError, read_columns

    try:
        tab = read_columns(path, (t_col, u_col, y_col), increasing=t_col,
                           min_rows=MIN_SAMPLES, rows_are="samples")
    except CSVError as exc:
        raise CLIError(str(exc)) from None
    return tab.columns[t_col], tab.columns[u_col], tab.columns[y_col]


def load_model_arg(path: str | Path) -> FOPDT:
    """Load a model file for a CLI command; a bad file becomes a one-line :class:`CLIError`."""
    try:
        return load_model(path)
    except ModelFileError as exc:
        raise CLIError(f"{path}: {exc}" if not str(exc).startswith(str(path)) else str(exc)) \
            from None


# ---------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------
def _sample_time(t: np.ndarray) -> float | None:
    from pfcdob._csvio import sample_time, time_resolution

    ts = sample_time(t)
    atol = max(1e-12, time_resolution(t))
    return ts if np.allclose(np.diff(t), ts, rtol=1e-6, atol=atol) else None


def _report(fit: FitResult, source: str) -> dict[str, Any]:
    out = fit.to_dict()
    ts = _sample_time(fit.t)
    out["sample_time"] = ts
    out["delay_samples"] = fit.delay / ts if ts else None
    out["source"] = source
    return out


#: the options each mode of identify uses (the rest are refused: refuse_unused); a mode
#: is what is done (a step test, --staircase, --static-map, --show) and from where
_OUT = {"plot", "save", "overwrite"}
_CSV = {"data", "t_col", "u_col", "y_col"}
_FIT = {"u_min", "u_max", "y_min", "y_max", "loss", "strict"}
_STEP = {"amplitude", "u0", "duration", "t_step", "ts", "save_data"}
_PLANT = {"plant", "bench", "ts", "no_progress", "u_min", "u_max"}
USES: dict[tuple[str, str], set[str]] = {
    ("--show", ""): {"show"},
    ("--static-map", "--virtual"): {"static_map", "virtual", "ts", "seed", "ramp_time", "lag"},
    ("--static-map", "--plant"): {"static_map", "ramp_time", "lag"} | _PLANT,
    ("--staircase", "DATA.csv"): {"staircase", "strict"} | _CSV | _OUT,
    ("--staircase", "--virtual"): {"staircase", "virtual", "seed", "ts", "hold", "u_min",
                                   "u_max", "save_data", "strict", "channels"} | _OUT,
    ("--staircase", "--plant"): {"staircase", "hold", "save_data", "strict", "channels",
                                 "rest_timeout"} | _PLANT | _OUT,
    ("a step test", "DATA.csv"): _CSV | _FIT | _OUT,
    ("a step test", "--virtual"): {"virtual", "seed", "channels"} | _STEP | _FIT | _OUT,
    ("a step test", "--plant"): {"seed", "rest_timeout", "channels"} | _PLANT | _STEP | _FIT
    | _OUT,
}
COMMON = {"json"}
#: what chooses the mode and its source (their conflicts have their own messages)
MODE_OPTIONS = {"show", "static_map", "staircase", "data", "virtual", "plant", "bench"}


def _mode(args: argparse.Namespace) -> tuple[str, str]:
    what = ("--show" if args.show else "--static-map" if args.static_map is not None
            else "--staircase" if args.staircase is not None else "a step test")
    if what == "--show":
        return what, ""
    where = ("DATA.csv" if args.data else "--virtual" if args.virtual
             else "--plant" if args.plant or args.bench else "")
    return what, where


def run(args: argparse.Namespace) -> int:
    from pfcdob.cli import refuse_unused
    from pfcdob.cli._bench import apply_bench

    what, where = _mode(args)
    if (what, where) in USES:  # (no source: the mode's own message below)
        refuse_unused(args, USES[what, where] | COMMON | {"data", "virtual", "plant"},
                      f"{what} from {where}" if where else what)
    bench = apply_bench(args, ts=0.002)
    args.safe_command = 0.0 if bench is None else bench.safe_command  # written at the end
    if args.show:
        return _show(args)
    if args.static_map is not None:
        return _static_map(args)
    if args.staircase is not None:
        return _staircase(args)
    sources = [n for n, v in (("DATA.csv", args.data), ("--virtual", args.virtual),
                              ("--plant", args.plant)) if v]
    if len(sources) > 1:
        raise CLIError(f"give one of DATA.csv, --virtual or --plant, not {' and '.join(sources)}")
    if not sources:
        raise CLIError("no data: give DATA.csv (columns t,u,y), --virtual, or --plant URL "
                       "(a step test on the plant)")
    check_outputs({"--save": args.save, "--save-data": args.save_data, "--plot": args.plot},
                  inputs={"DATA.csv": args.data}, overwrite=args.overwrite)
    if args.channels is not None:
        return _channels(args)
    if args.plant:
        t, u, y, u_limits, source = _plant_data(args)
    else:
        t, u, y, u_limits, source = _virtual_data(args) if args.virtual else _csv_data(args)
    fit = _fit(args, t, u, y, u_limits)
    if args.plot:
        _save_plot(fit, args.plot)
    if args.save:
        try:
            save_model(args.save, fit.model, fit=fit.to_dict(), source={"data": source})
        except OSError as exc:
            raise CLIError(f"{args.save}: cannot write: {exc.strerror or exc}") from None

    report = _report(fit, source)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"data: {source}")
        print(fit.summary(report["sample_time"]))
        if args.plot:
            print(f"figure written to {args.plot}")
        if args.save:
            print(f"model written to {args.save}")
    return 0


#: each half of the pulse of ``identify --channels`` without --duration (s): > 4 T + L of
#: the finger (4 x 0.43 + 0.07 = 1.8 s), so each half settles before the next
CHANNEL_PULSE = 2.5


def _channels(args: argparse.Namespace) -> int:
    """``--channels N``: one step test per channel (a pulse, the others held), the coupling;
    on a virtual hand (``--virtual``) or on a multi-channel plant (``--plant``)."""
    from dataclasses import replace

    from pfcdob.cli import refuse_inert
    from pfcdob.finger import BalloonFinger, FingerParams
    from pfcdob.hand import MAX_CHANNELS, Hand
    from pfcdob.hand.experiment import HOLD, identify_channels
    from pfcdob.identify import IdentificationError
    from pfcdob.modelio import save_model_bank

    refuse_inert([o for o, v in (("--plot", args.plot), ("--save-data", args.save_data),
                                 ("--y-min", args.y_min), ("--y-max", args.y_max))
                  if v is not None]
                 + ([o for o, v in (("--u-min", args.u_min), ("--u-max", args.u_max),
                                    ("--ts", None if args.ts == FingerParams().ts
                                     else args.ts)) if v is not None]
                    if args.virtual else []),
                 "with --channels (not yet per channel"
                 + ("; the hand samples at the finger's ts)" if args.virtual else ")"))
    if not 2 <= args.channels <= MAX_CHANNELS:
        raise CLIError(f"--channels must be from 2 to {MAX_CHANNELS}, got {args.channels}")
    if not args.amplitude > 0:
        raise CLIError(f"--amplitude must be > 0 with --channels, got {args.amplitude:g}")
    # the one-channel default (3 s) is too short for a pulse's two halves to settle
    pulse = (args.duration - args.t_step) / 2 if "duration" in getattr(args, "given", {}) \
        else CHANNEL_PULSE
    if not (math.isfinite(args.t_step) and args.t_step >= 0 and pulse > 0):
        raise CLIError(f"--duration {args.duration:g} s must exceed --t-step {args.t_step:g} s "
                       "(>= 0): each channel's pulse is half of what follows --t-step")
    if args.plant:
        fits, source = _plant_channels(args, pulse)
    else:
        hand = Hand(args.channels, seed=args.seed)
        held = [BalloonFinger(replace(p, noise_std=0.0)).equilibrium_input(HOLD)
                for p in hand.params]
        try:
            fits = identify_channels(hand, args.amplitude, held=held, start=args.u0,
                                     rest=args.t_step, pulse=pulse)
        except (IdentificationError, ValueError) as exc:
            raise CLIError(str(exc)) from None
        source = (f"virtual hand of {args.channels} fingers (seed {args.seed}): a "
                  f"{args.amplitude:g} MPa pulse per channel from {args.u0:g} MPa, the "
                  f"others held at {HOLD:g} N")
    if args.save:
        try:
            save_model_bank(args.save, [f.model for f in fits], [f.coupling for f in fits],
                            source={"data": source})
        except OSError as exc:
            raise CLIError(f"{args.save}: cannot write: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"source": source, "channels": [
            {"channel": f.channel, "gain": f.model.gain, "time_constant": f.model.time_constant,
             "delay": f.model.delay, "coupling": f.coupling} for f in fits]}, indent=2))
        return 0
    print(f"data: {source}")
    for f in fits:
        m = f.model
        worst = max(f.coupling, key=lambda c: abs(c["peak"]))
        print(f"channel {f.channel}: K = {m.gain:.4g}, T = {m.time_constant:.4g} s, L = "
              f"{m.delay:.4g} s; its pulse moved channel {worst['channel']} by "
              f"{worst['peak']:+.3g} N at {worst['time']:.2f} s (largest of the others)")
    if args.save:
        print(f"model bank written to {args.save}")
    return 0


def _open_hand(args: argparse.Namespace) -> tuple[Any, float, float, float]:
    """``--plant`` opened as a plant of ``--channels`` channels: the backend, its input
    limits (a real plant's given, the in-process hand's own unless given) and the rest
    wait's timeout; one line (the backend released) when it has another count."""
    from pfcdob.cli.run import in_process_hand, open_backend, plant_limits
    from pfcdob.hw.backends import release

    local = in_process_hand(args.plant)
    if not local:  # a real plant's limits, before it is opened
        lo, hi = plant_limits(args, None, channels=True)
    timeout = rest_timeout_at(args.rest_timeout, args.ts)
    backend, _ = open_backend(args.plant, args.ts, seed=args.seed, bench=args.bench_obj,
                              given=getattr(args, "given", None), channels=True,
                              n_channels=None if local else args.channels)
    try:
        n = getattr(backend, "channels", None)
        if n != args.channels:
            raise CLIError(f"--channels {args.channels}: --plant {args.plant} has "
                           f"{n or 'one'} channel(s)")
        if local:  # the in-process hand's own range (every finger's), unless given
            lo, hi = plant_limits(args, backend, channels=True)
    except BaseException:
        release(backend, args.safe_command)
        raise
    return backend, lo, hi, timeout


def _on_paced_hand(args: argparse.Namespace, backend: Any, timeout: float, planned: float,
                   what: str, experiment: Any) -> Any:
    """``experiment(hand)`` on ``backend`` paced at ``--ts`` (a :class:`PacedHand` waiting
    up to ``timeout`` s for rest), with a progress line of ``planned`` s of plant time
    saying ``what``; a failure is one line; the safe command is written at the end."""
    from pfcdob.cli._plant_progress import plant_progress
    from pfcdob.hw.backends import BackendError, release
    from pfcdob.hw.steptest import PacedHand

    try:
        with plant_progress("identify", planned, enabled=not args.no_progress) as tick:
            hand = PacedHand(backend, args.ts, rest_timeout=timeout,
                             tick=lambda done: tick(done, what, total=max(planned, done)))
            return experiment(hand)
    except (ValueError, BackendError) as exc:  # IdentificationError among them
        raise CLIError(f"--plant {args.plant}: {exc}") from None
    finally:
        release(backend, args.safe_command)


def _plant_channels(args: argparse.Namespace, pulse: float) -> tuple[list[Any], str]:
    """The step tests of ``--channels`` on ``--plant``, paced: every channel held at
    ``--u0`` until at rest (``--rest-timeout``), then each in turn pulsed by
    ``--amplitude``; the safe command written at the end."""
    from pfcdob.hand.experiment import identify_channels
    from pfcdob.hw.backends import release

    backend, lo, hi, timeout = _open_hand(args)
    n = args.channels
    for name, v in (("--u0", args.u0), ("--u0 + --amplitude", args.u0 + args.amplitude)):
        if not (math.isfinite(v) and lo <= v <= hi):
            release(backend, args.safe_command)
            raise CLIError(f"{name} = {v:g} MPa is outside the plant's limits "
                           f"[{lo:g}, {hi:g}]")
    rest = args.t_step
    planned = n * (0.5 + rest + 2 * pulse)  # the least rest wait is its 0.5 s window
    fits = _on_paced_hand(
        args, backend, timeout, planned,
        f"step tests of {n} channels (at most {timeout:g} s of rest wait each)",
        lambda hand: identify_channels(hand, args.amplitude, held=[args.u0] * n, rest=rest,
                                       pulse=pulse))
    source = (f"step tests on {args.plant} ({n} channels): a {args.amplitude:g} MPa pulse "
              f"per channel of {pulse:g} s up and {pulse:g} s back, every channel held at "
              f"{args.u0:g} MPa, paced at {args.ts:g} s")
    return fits, source


def _staircase(args: argparse.Namespace) -> int:
    """``--staircase``: a fit per step, the hysteresis, the map (--save writes it)."""
    from pfcdob.modelio import save_model_map
    from pfcdob.staircase import identify_staircase

    if (bool(args.virtual) + bool(args.data) + bool(args.plant)) != 1:
        raise CLIError("--staircase needs one of --virtual or --plant (with LEVELS), or "
                       "DATA.csv")
    check_outputs({"--save": args.save, "--save-data": args.save_data, "--plot": args.plot},
                  inputs={"DATA.csv": args.data}, overwrite=args.overwrite)
    if args.channels is not None:
        return _staircase_channels(args)
    if "rest_timeout" in getattr(args, "given", {}):
        from pfcdob.cli import refuse_inert

        refuse_inert(["--rest-timeout"], "with one channel's staircase (it starts at rest "
                     "at input 0, as the plant is left)")
    t, u, y, source = _staircase_data(args)
    try:
        res = identify_staircase(t, u, y, strict=args.strict)
        mm = res.model_map()
    except (IdentificationError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    if args.plot:
        _agg()
        _save_figure(res.plot(t, u, y), args.plot)
    if args.save:
        try:
            save_model_map(args.save, mm, source={"data": source})
        except OSError as exc:
            raise CLIError(f"{args.save}: cannot write: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({**res.to_dict(), "source": source}, indent=2))
        return 0
    print(f"data: {source}")
    print("step               force [N]  K [N/MPa]  T [s]   L [s]   (stderr K, T, L)")
    for lv in res.levels:
        se = lv.fit.stderr
        print(f"{lv.direction:4s} {lv.u_from:6.3g} -> {lv.u:<6.3g} {lv.force:8.3f} "
              f"{lv.model.gain:10.3f} {lv.model.time_constant:7.4f} {lv.model.delay:7.4f}   "
              f"({se.get('gain', math.nan):.2g}, {se.get('time_constant', math.nan):.2g}, "
              f"{se.get('delay', math.nan):.2g})")
    for h in res.hysteresis():
        print(f"hysteresis at u = {h['u']:g}: force {h['force_up']:.3f} N going up, "
              f"{h['force_down']:.3f} N coming down")
    for w in res.warnings:
        print(f"warning: {w}")
    if args.plot:
        print(f"figure written to {args.plot}")
    if args.save:
        print(f"map written to {args.save}")
    return 0


def _staircase_channels(args: argparse.Namespace) -> int:
    """``--staircase LEVELS --channels N``: a staircase per channel (the others at rest at
    input 0), each channel's map; ``--save`` writes a model bank of maps."""
    from pfcdob.cli import comma_floats, refuse_inert
    from pfcdob.hand import MAX_CHANNELS, Hand
    from pfcdob.hand.experiment import staircase_channels
    from pfcdob.identify import IdentificationError
    from pfcdob.modelio import save_model_bank
    from pfcdob.staircase import identify_staircase

    refuse_inert([o for o, v in (("--plot", args.plot), ("--save-data", args.save_data))
                  if v is not None]
                 + ([o for o, v in (("--u-min", args.u_min), ("--u-max", args.u_max))
                     if v is not None] + (["--ts"] if "ts" in getattr(args, "given", {})
                                          else []) if args.virtual else []),
                 "with --channels (not yet per channel"
                 + ("; the hand samples at the finger's ts)" if args.virtual else ")"))
    if args.staircase == "record":
        raise CLIError("--staircase LEVELS --channels N: give the input levels, e.g. "
                       "0.02,0.04,0.06,0.08")
    if not 2 <= args.channels <= MAX_CHANNELS:
        raise CLIError(f"--channels must be from 2 to {MAX_CHANNELS}, got {args.channels}")
    levels = comma_floats(args.staircase, "--staircase")
    hold = float(args.hold)
    if not (math.isfinite(hold) and hold > 0):
        raise CLIError(f"--hold must be > 0 s, got {args.hold!r}")
    results = []

    def fit(j: int, d: Any) -> None:  # each channel as soon as its staircase is taken
        try:
            res = identify_staircase(d.t, d.u, d.y, strict=args.strict)
            results.append((res, res.model_map()))
        except (IdentificationError, ValueError) as exc:
            later = (f" (channels {j + 1} to {args.channels - 1} not run)"
                     if j + 1 < args.channels else "")
            raise CLIError(f"channel {j}: {exc}{later}") from None

    if args.plant:
        source = _plant_staircases(args, levels, hold, fit)
    else:
        hand = Hand(args.channels, seed=args.seed)
        try:  # the levels within every finger's range: staircase_channels checks them
            staircase_channels(hand, levels, held=0.0, hold=hold, each=fit)
        except ValueError as exc:
            raise CLIError(f"--staircase: {exc}") from None
        source = (f"virtual hand of {args.channels} fingers (seed {args.seed}): a staircase "
                  f"per channel (levels {args.staircase} MPa, {hold:g} s each, up and down), "
                  "the others at rest at input 0")
    if args.save:
        try:
            save_model_bank(args.save, [mm for _, mm in results], source={"data": source})
        except OSError as exc:
            raise CLIError(f"{args.save}: cannot write: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"source": source, "channels": [
            {"channel": j, **res.to_dict()} for j, (res, _) in enumerate(results)]}, indent=2))
        return 0
    print(f"data: {source}")
    for j, (res, mm) in enumerate(results):
        gains = [m.gain for m in mm.models]
        print(f"channel {j}: a map of {len(mm.forces)} levels, {mm.forces[0]:.3g} to "
              f"{mm.forces[-1]:.3g} N; K from {min(gains):.4g} to {max(gains):.4g} N/MPa")
        for w in res.warnings:
            print(f"warning: channel {j}: {w}")
    if args.save:
        print(f"model bank of maps written to {args.save}")
    return 0


def _plant_staircases(args: argparse.Namespace, levels: list[float], hold: float,
                      each: Any) -> str:
    """The staircases of ``--channels`` on ``--plant``, paced: every channel at rest at
    input 0 (``--rest-timeout``), then each in turn up and down ``levels`` (``each(j,
    record)`` as soon as channel j's is taken: the records go there); the safe command
    written at the end. Returns the records' source."""
    from pfcdob.hand.experiment import staircase_channels
    from pfcdob.hw.backends import release
    from pfcdob.staircase import check_levels, staircase_inputs

    backend, lo, hi, timeout = _open_hand(args)
    n = args.channels
    try:
        check_levels(levels, (lo, hi))
    except ValueError as exc:
        release(backend, args.safe_command)
        raise CLIError(f"--staircase: {exc}") from None
    steps = len(staircase_inputs(levels))
    planned = n * (0.5 + 0.5 + hold * steps)  # the rest window, t_first, each hold
    _on_paced_hand(
        args, backend, timeout, planned,
        f"staircases of {n} channels, {steps} steps of {hold:g} s each",
        lambda hand: staircase_channels(hand, levels, held=[0.0] * n, hold=hold, each=each))
    source = (f"staircases on {args.plant} ({n} channels, levels {args.staircase} MPa, "
              f"{hold:g} s each, up and down, the others at rest at input 0, paced at "
              f"{args.ts:g} s)")
    return source


def _staircase_data(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                       str]:
    if args.data:
        if args.staircase != "record":
            raise CLIError("with DATA.csv the staircase is read from the record: give "
                           "--staircase without LEVELS")
        t, u, y = read_step_csv(args.data, args.t_col, args.u_col, args.y_col)
        return t, u, y, str(args.data)
    from pfcdob.finger import BalloonFinger
    from pfcdob.staircase import check_levels, staircase_test

    if args.staircase == "record":
        raise CLIError("--staircase LEVELS: give the input levels with --virtual, e.g. "
                       "0.02,0.04,0.06,0.08")
    from pfcdob.cli import comma_floats

    levels = comma_floats(args.staircase, "--staircase")
    if args.plant:
        return _staircase_hw(args, levels)
    finger = BalloonFinger(seed=args.seed, ts=args.ts)
    lo = finger.u_min if args.u_min is None else args.u_min
    hi = finger.u_max if args.u_max is None else args.u_max
    try:
        check_levels(levels, (lo, hi))
        data = staircase_test(finger, levels, hold=args.hold)
    except ValueError as exc:
        raise CLIError(f"--staircase: {exc}") from None
    _save_data(args, data)
    source = (f"virtual finger staircase (seed {args.seed}, levels {args.staircase} MPa, "
              f"{args.hold:g} s each, up and down)")
    return data.t, data.u, data.y, source


def _static_map(args: argparse.Namespace) -> int:
    """``--static-map U_TOP``: the ramp up and down, binned (virtual finger or --plant)."""
    from pfcdob.staircase import check_levels, static_map, static_map_test

    if bool(args.virtual) + bool(args.plant) != 1 or args.data:
        raise CLIError("--static-map needs one of --virtual or --plant")
    try:
        if args.plant:
            from pfcdob.cli.run import open_backend, plant_limits
            from pfcdob.hw.backends import BackendError, release
            from pfcdob.hw.steptest import PacedPlant, _say_resumed
            from pfcdob.identify import _samples_read

            check_levels([args.static_map], plant_limits(args, None, "--static-map on --plant"))
            from pfcdob.cli._plant_progress import plant_progress

            backend, _ = open_backend(args.plant, args.ts, seed=args.seed, bench=args.bench_obj,
                                   given=getattr(args, "given", None))
            planned = 0.5 + 2 * args.ramp_time  # static_map_test's rest, then both ramps
            try:
                with plant_progress("identify", planned, enabled=not args.no_progress) as tick:
                    plant = PacedPlant(backend, args.ts, tick=lambda done: tick(
                        done, f"ramp to {args.static_map:g} MPa and back"))
                    data = static_map_test(plant, args.static_map, ramp_time=args.ramp_time)
                _say_resumed(plant, 0, "ramp")
                data = _samples_read(data, "ramp")  # as the step test: 90 % read, or refused
            except BackendError as exc:
                raise CLIError(f"--plant {args.plant}: {exc}") from None
            finally:
                release(backend, args.safe_command)
            source = f"ramp on {args.plant}"
        else:
            from pfcdob.finger import BalloonFinger

            finger = BalloonFinger(seed=args.seed, ts=args.ts)
            data = static_map_test(finger, args.static_map, ramp_time=args.ramp_time)
            source = f"virtual finger ramp (seed {args.seed})"
        good = np.isfinite(data.y)
        sm = static_map(data.t[good], data.u[good], data.y[good], lag=args.lag)
    except (IdentificationError, ValueError) as exc:
        raise CLIError(f"--static-map: {exc}") from None
    source += f", 0 -> {args.static_map:g} -> 0 in {args.ramp_time:g} s each way"
    if args.json:
        print(json.dumps({**sm.to_dict(), "source": source}, indent=2))
        return 0
    print(f"data: {source}; force aligned {args.lag:g} s back")
    print("   u     force up  force down  hysteresis")
    for uu, fu, fd in zip(sm.u, sm.force_up, sm.force_down, strict=True):
        print(f"{uu:7.4f} {fu:9.3f} {fd:10.3f} {fd - fu:11.3f}")
    return 0


def _staircase_hw(args: argparse.Namespace, levels: list[float]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """The staircase through ``--plant`` (UDP or serial), paced at ``--ts``."""
    from pfcdob.cli.run import in_process, open_backend, plant_limits
    from pfcdob.hw.backends import BackendError, release
    from pfcdob.hw.steptest import staircase_test_realtime
    from pfcdob.staircase import check_levels

    if in_process(args.plant):
        raise CLIError(f"--plant {args.plant!r}: the staircase on the virtual finger is "
                       "--staircase LEVELS --virtual")

    lo, hi = plant_limits(args, None, "--staircase on --plant")
    try:
        check_levels(levels, (lo, hi))
        hold = float(args.hold)
        if not (math.isfinite(hold) and hold > 0):
            raise ValueError(f"--hold must be > 0 s, got {args.hold!r}")
    except ValueError as exc:
        raise CLIError(f"--staircase: {exc}") from None
    from pfcdob.cli._plant_progress import plant_progress
    from pfcdob.staircase import staircase_inputs

    steps = len(staircase_inputs(levels))
    planned = 0.5 + hold * steps  # staircase_test_realtime's t_first, then each hold
    backend, _ = open_backend(args.plant, args.ts, seed=args.seed, bench=args.bench_obj,
                                   given=getattr(args, "given", None))
    try:
        with plant_progress("identify", planned, enabled=not args.no_progress) as tick:
            data = staircase_test_realtime(
                backend, args.ts, levels, hold=hold,
                tick=lambda done: tick(done, f"staircase, {steps} steps of {hold:g} s"))
    except (BackendError, ValueError) as exc:
        raise CLIError(f"--plant {args.plant}: {exc}") from None
    finally:
        release(backend, args.safe_command)
    _save_data(args, data)
    source = (f"staircase on {args.plant} (levels {args.staircase}, {hold:g} s each, up and "
              f"down, paced at {args.ts:g} s)")
    return data.t, data.u, data.y, source


def _show(args: argparse.Namespace) -> int:
    """``--show``: validate and print a saved model."""
    if args.data or args.virtual:
        raise CLIError("--show takes no data file and no --virtual")
    m = load_model_arg(args.show)
    if args.json:
        print(json.dumps({"model": m.to_dict(), "source": str(args.show)}, indent=2))
    else:
        print(f"{args.show}: FOPDT  K = {m.gain:.6g}, T = {m.time_constant:.6g} s, "
              f"L = {m.delay:.6g} s")
    return 0


_Data = tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float | None, float | None], str]


def _virtual_data(args: argparse.Namespace) -> _Data:
    """The step test on the virtual finger: t, u, y, the input limits and the source line."""
    from pfcdob.finger import BalloonFinger

    try:
        finger = BalloonFinger(seed=args.seed, ts=args.ts)
        data = step_test(finger, args.amplitude, duration=args.duration,
                         t_step=args.t_step, u0=args.u0)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    t, u, y = data
    u_limits = (finger.u_min if args.u_min is None else args.u_min,
                finger.u_max if args.u_max is None else args.u_max)
    source = (f"virtual finger step test (seed {args.seed}, amplitude {args.amplitude:g} MPa "
              f"at {args.t_step:g} s, {args.duration:g} s)")
    _save_data(args, data)
    return t, u, y, u_limits, source


def _plant_data(args: argparse.Namespace) -> _Data:
    """The paced step test on ``--plant``: from rest at ``--u0`` (waited for), within the
    plant's limits, the safe command 0 written at the end."""
    from pfcdob.cli._plant_progress import plant_progress
    from pfcdob.cli.run import in_process, open_backend, plant_limits
    from pfcdob.hw.backends import BackendError, release
    from pfcdob.hw.steptest import step_test_realtime

    backend_plant = None
    if in_process(args.plant):
        from pfcdob.finger import BalloonFinger

        backend_plant = BalloonFinger(seed=args.seed, ts=args.ts)
    lo, hi = plant_limits(args, backend_plant)
    for name, v in (("--u0", args.u0), ("--u0 + --amplitude", args.u0 + args.amplitude)):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise CLIError(f"{name} = {v:g} MPa is outside the plant's limits [{lo:g}, {hi:g}]")
    timeout = rest_timeout_at(args.rest_timeout, args.ts)
    backend, _ = open_backend(args.plant, args.ts, seed=args.seed, bench=args.bench_obj,
                              given=getattr(args, "given", None))
    window = 0.5  # wait_for_rest's judged window: the least the wait takes
    planned = window + args.duration
    try:
        with plant_progress("identify", planned, enabled=not args.no_progress) as tick:
            rest_end = [math.nan]

            def on_tick(done: float, phase: str) -> None:
                if phase == "rest":  # of unknown length: the step test is still ahead
                    tick(done, f"waiting for rest at u = {args.u0:g} MPa (at most "
                         f"{timeout:g} s)", total=max(planned, done + args.duration))
                else:
                    if math.isnan(rest_end[0]):
                        rest_end[0] = done
                    tick(done, f"step test, {args.amplitude:+g} MPa at {args.t_step:g} s",
                         total=rest_end[0] + args.duration)

            data = step_test_realtime(backend, args.ts, args.amplitude, args.duration,
                                      args.t_step, u0=args.u0, rest_timeout=timeout,
                                      tick=on_tick)
    except (BackendError, ValueError) as exc:
        raise CLIError(f"--plant {args.plant}: {exc}") from None
    finally:
        release(backend, args.safe_command)
    _save_data(args, data)
    source = (f"step test on {args.plant} (amplitude {args.amplitude:g} MPa from "
              f"{args.u0:g} at {args.t_step:g} s, {args.duration:g} s, paced at {args.ts:g} s)")
    return data.t, data.u, data.y, (lo, hi), source


def _save_data(args: argparse.Namespace, data: Any) -> None:
    """``--save-data``: the recorded test as CSV (one line on failure)."""
    if args.save_data:
        try:
            data.to_csv(args.save_data)
        except OSError as exc:
            raise CLIError(f"{args.save_data}: cannot write: {exc.strerror or exc}") from None


def _csv_data(args: argparse.Namespace) -> _Data:
    """The step test from ``DATA.csv``: t, u, y, the input limits and the source line."""
    t, u, y = read_step_csv(args.data, args.t_col, args.u_col, args.y_col)
    return t, u, y, (args.u_min, args.u_max), str(args.data)


def _fit(args: argparse.Namespace, t: np.ndarray, u: np.ndarray, y: np.ndarray,
         u_limits: tuple[float | None, float | None]) -> FitResult:
    """Check the limits and fit; every failure becomes a one-line :class:`CLIError`."""
    y_limits = (args.y_min, args.y_max)
    for (lo, hi), what in ((u_limits, "u"), (y_limits, "y")):
        for v, end in ((lo, "min"), (hi, "max")):
            if v is not None and not np.isfinite(v):
                raise CLIError(f"--{what}-{end} must be a finite number, got {v!r}")
        if lo is not None and hi is not None and not lo < hi:
            raise CLIError(f"--{what}-min ({lo:g}) must be below --{what}-max ({hi:g})")
    where = "" if args.virtual else f"{args.data}: "
    for name, v in (("t", t), ("u", u), ("y", y)):
        big = float(np.max(np.abs(v))) if len(v) else 0.0
        if big > 1e100:
            raise CLIError(f"{where}column {name!r} has values up to {big:.3g}: beyond any "
                           "physical value")
    try:
        return fit_fopdt(t, u, y, loss=args.loss, u_limits=u_limits, y_limits=y_limits,
                         strict=args.strict)
    except IdentificationError as exc:
        raise CLIError(f"{where}{exc}") from None
    except ValueError as exc:  # the data: the limits were checked above
        raise CLIError(f"{where or 'the step test: '}cannot fit the data: {exc}") from None


def _save_plot(fit: FitResult, path: str) -> None:
    """``--plot``: the figure of data, fit and residuals."""
    _agg()
    _save_figure(fit.plot(), path)


def _agg() -> None:
    """Draw off-screen (a command writes its figures to files)."""
    import matplotlib

    matplotlib.use("Agg")


def _save_figure(fig: Any, path: str) -> None:
    """Write ``fig`` to ``path`` (atomic; one line on failure) and close it."""
    import matplotlib.pyplot as plt

    from pfcdob._jsonio import atomic_open

    try:
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, dpi=120, format=Path(path).suffix.lstrip(".") or "png")
    except (OSError, ValueError) as exc:
        raise CLIError(f"{path}: cannot save figure: {exc}") from None
    finally:
        plt.close(fig)
