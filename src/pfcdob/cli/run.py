"""``pfcdob run``: PFC(+DOB) paced in real time against a plant backend.

The controller runs at ``--ts`` against a plant URL (``virtual``, ``udp://HOST:PORT``,
``serial:DEVICE``, ``python:MODULE:CLASS`` or a registered scheme:
:mod:`pfcdob.hw.registry`), logs every sample and prints timing statistics next to an
empty paced loop run at the same time. See ``docs/hardware.md``.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from pfcdob.cli import (
    CLIError,
    check_outputs,
    realtime_scope,
    refuse_inert,
    refuse_unused,
    run_outcome,
    seed_int,
    status_on,
)
from pfcdob.cli._bench import PLANT_HELP, add_bench_option
from pfcdob.dob import PAPER_CUTOFF_HZ


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run PFC(+DOB) in real time against a plant (virtual, UDP, serial)",
        description="Pace the controller at --ts against a plant backend, log every sample "
        "(append-only CSV), hold-then-safe on faults, print timing statistics next to an "
        "empty paced loop run at the same time.",
    )
    p.add_argument("--plant", default=None,
                   help=PLANT_HELP + " (default virtual)")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate")
    p.add_argument("--duration", type=float, default=10.0, help="run length [s]")
    p.add_argument("--log", default=None, help="CSV log file (default run-<time>.csv)")
    p.add_argument("--overwrite", action="store_true", help="allow replacing an existing log")
    p.add_argument("--report", default=None, help="also write the run report as JSON here")
    p.add_argument("--ts", type=float, default=None, help="sample time [s] (default 0.002)")
    p.add_argument("--spin-us", type=float, default=300.0,
                   help="busy-wait before each deadline [us] (default 300)")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="run the paced loop under Linux's real-time FIFO policy at priority "
                   "N (1-99): ahead of every normal process, so a busy PC does not make it "
                   "late; needs an rtprio limit >= N or CAP_SYS_NICE (docs/hardware.md)")
    p.add_argument("--reference", action="append", default=None,
                   help="VALUE, step:VALUE[:T0] or sin:OFFSET:AMP:FREQ [N, s, Hz] (default "
                   "2.0); on a multi-channel plant once for every channel or once per channel")
    p.add_argument("--channels", type=int, default=None,
                   help="the plant's number of channels (checked against it; a multi-channel "
                   "plant such as virtual-hand:N runs every channel in one loop)")
    p.add_argument("--model", default=None,
                   help="FOPDT model file (TOML, pfcdob.modelio), or a model map file "
                   "(identify --staircase --save): the controller is then scheduled over it")
    p.add_argument("--schedule", choices=("setpoint", "measurement"), default=None,
                   help="with a model map (--model): the operating force is the setpoint "
                   "(default) or the measurement")
    p.add_argument("--design", default=None, metavar="FILE.toml",
                   help="design file (pfcdob tune, export-c --save-design): model, T_CLRT, "
                   "cutoff and limits instead of identifying")
    p.add_argument("--gain", type=float, default=None, help="model gain K [N/MPa]")
    p.add_argument("--time-constant", type=float, default=None, help="model T [s]")
    p.add_argument("--delay", type=float, default=None, help="model dead time L [s]")
    p.add_argument("--step-amplitude", type=float, default=0.05,
                   help="identification step [MPa] when no model is given")
    p.add_argument("--tclrt", type=float, default=0.1, help="T_CLRT [s]")
    p.add_argument("--cutoff-hz", type=float, default=PAPER_CUTOFF_HZ,
                   help="Q-filter cutoff [Hz] (default 9.549: the paper's 60 rad/s)")
    p.add_argument("--no-dob", action="store_true", help="plain PFC")
    p.add_argument("--u-min", type=float, default=None, help="actuator lower limit [MPa]")
    p.add_argument("--u-max", type=float, default=None, help="actuator upper limit [MPa]")
    p.add_argument("--safe-command", type=float, default=None,
                   help="command on faults, stop and exit [MPa] (default 0: pressure p0, "
                   "zero contact force)")
    p.add_argument("--hold-samples", type=int, default=None,
                   help="faulty samples to hold the last command before going safe "
                   "(default 10)")
    add_bench_option(p)
    p.add_argument("--y-min", type=float, default=-1.0, help="valid measurement min [N]")
    p.add_argument("--y-max", type=float, default=50.0, help="valid measurement max [N]")
    p.add_argument("--stuck-samples", type=int, default=500,
                   help="identical readings in a row = stuck sensor (0: off)")
    p.add_argument("--read-timeout-us", type=float, default=None,
                   help="max wait for a fresh sample [us] (default 0.3 ts)")
    p.add_argument("--no-baseline", action="store_true",
                   help="do not run the empty-loop comparison")
    p.add_argument("--inject", action="append", default=[], metavar="KIND@T[:N][#CH]",
                   help="inject a fault (nan, inf, range, timeout, stuck, disconnect) at T s "
                   "for N samples, on channel CH of a multi-channel plant (default every "
                   "channel; a timeout or disconnect is of the whole frame) (demonstration; "
                   "repeatable)")
    p.add_argument("--seed", type=seed_int, default=0, help="virtual finger noise seed")
    p.add_argument("--reset-plant", action="store_true",
                   help="udp: ask a simulated plant to reset to its initial state first")
    p.add_argument("--force", action="store_true",
                   help="run even if --ts is below what this machine can do")
    p.add_argument("--force-model", action="store_true",
                   help="design from the identification step test even if its checks found "
                   "problems (printed as warnings)")
    _add_watch_options(p)
    p.set_defaults(func=cmd_run)


# ---------------------------------------------------------------------------
def _add_watch_options(p: argparse.ArgumentParser) -> None:
    """The watched loop's options: the watchdog, the start, the status and the control channel."""
    p.add_argument("--on-loss", choices=("warn", "safe"), default="warn",
                   help="when the watchdog trips (tracking lost, oscillation, many held "
                   "samples): warn and go on, or go to the safe command and stop "
                   "(default warn)")
    p.add_argument("--watch-grace", type=float, default=2.0,
                   help="watchdog: no tracking verdict this long after a setpoint jump [s]")
    p.add_argument("--watch-window", type=float, default=1.0,
                   help="watchdog: sliding window [s]")
    p.add_argument("--no-bumpless", action="store_true",
                   help="start the controller from rest instead of at the plant's "
                   "operating point")
    p.add_argument("--status", dest="status", action="store_true", default=None,
                   help="live status line (default: on when stderr is a terminal)")
    p.add_argument("--no-status", dest="status", action="store_false",
                   help="no live status line")
    p.add_argument("--control", default=None, metavar="PATH",
                   help="open a control channel, a Unix socket (mode 0600) at PATH: it "
                   "publishes the samples and takes a safe-stop command (pfcdob studio "
                   "attaches to it; docs/hardware.md)")
    p.add_argument("--quiet", action="store_true", help="print only the report")


def parse_reference(text: str) -> Any:
    """``2.0``, ``step:2.0[:T0]`` or ``sin:OFFSET:AMP:FREQ`` -> a reference object."""
    from pfcdob.loop import Sinusoid, Step

    parts = text.split(":")
    try:
        if not all(math.isfinite(float(v)) for v in parts[1 if len(parts) > 1 else 0:]):
            raise ValueError("values must be finite numbers")
        if len(parts) == 1:
            return Step(float(parts[0]))
        if parts[0] == "step" and len(parts) in (2, 3):
            return Step(float(parts[1]), float(parts[2]) if len(parts) == 3 else 0.0)
        if parts[0] == "sin" and len(parts) == 4:
            off, amp, freq = (float(v) for v in parts[1:])
            if not freq > 0:
                raise ValueError("frequency must be > 0")
            return Sinusoid(off, amp, freq)
    except ValueError as exc:
        raise CLIError(f"--reference {text!r}: {exc}") from None
    raise CLIError(f"--reference {text!r}: expected VALUE, step:VALUE[:T0] or "
                   "sin:OFFSET:AMP:FREQ")


def plant_limits(args: argparse.Namespace, plant: Any, what: str = "--plant", *,
                 channels: bool = False) -> tuple[float, float]:
    """The plant input's limits ``(u_min, u_max)`` in MPa: ``--u-min/--u-max``, else the
    in-process plant's own (the virtual finger), else a one-line CLIError naming the options.

    A real bench's pressure range is the bench's: no default stands in for it (a wrong
    default range is a safety defect on hardware). Unless ``channels``, a ``--plant``
    whose backend class has channels is refused first (:func:`refuse_channels`).
    """
    if not channels:
        refuse_channels(getattr(args, "plant", None))
    lo, hi = getattr(args, "u_min", None), getattr(args, "u_max", None)
    if plant is not None:
        lo = plant.u_min if lo is None else lo
        hi = plant.u_max if hi is None else hi
    if lo is None or hi is None:
        missing = " and ".join(n for n, v in (("--u-min", lo), ("--u-max", hi)) if v is None)
        raise CLIError(f"{what} {getattr(args, 'plant', '') or ''}: give the plant's input "
                       f"limits {missing} (MPa, the pressure range the bench may command); "
                       "there is no default for a real plant".replace("  ", " "))
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
        raise CLIError(f"--u-min {lo:g} must be below --u-max {hi:g} (finite, MPa)")
    return lo, hi


def _channels_message(spec: str, n: Any) -> str:
    return (f"--plant {spec}: a plant of {n} channels; this command takes one channel "
            "(pfcdob run runs every channel; pfcdob identify --channels N "
            "identifies each)")


def refuse_channels(spec: Any) -> None:
    """A one-line CLIError if ``spec`` names a multi-channel backend class (one with a
    ``channels`` attribute), told before anything is opened; nothing for any other URL
    (a URL that cannot be loaded is :func:`open_backend`'s to report)."""
    from pfcdob.hw.registry import PlantURLError, load_backend_class, parse_plant_url

    if not isinstance(spec, str) or not spec:
        return
    try:
        scheme, address, _ = parse_plant_url(spec)
        cls, _ = load_backend_class(scheme, address, spec)
    except (PlantURLError, ImportError):
        return
    if hasattr(cls, "channels"):
        n = address if scheme == "virtual-hand" and address.isdigit() else "several"
        raise CLIError(_channels_message(spec, n))


#: the options every command passes to the plant's backend: dest -> the backend's keyword
PLANT_CONTEXT = {"seed": "seed", "baud": "baudrate", "reset_plant": "reset"}


def open_backend(spec: str, ts: float, seed: int = 0, baud: int = 115200,
                 reset: bool = False, bench: Any = None,
                 given: dict[str, str] | None = None, channels: bool = False,
                 n_channels: int | None = None) -> tuple[Any, Any]:
    """``(backend, plant_or_None)`` for a ``--plant`` URL (:mod:`pfcdob.hw.registry`).

    The plant is the in-process plant of a virtual backend (its limits are its own),
    else None. With a bench file (:class:`pfcdob.hw.bench.Bench`), the backend speaks
    N and MPa through its conversions. Every failure to find, build or open the
    backend is a one-line CLIError naming the URL. ``given`` (the options the user gave,
    :func:`pfcdob.cli.given_options`): ``--seed``, ``--baud`` or ``--reset-plant`` given
    for a backend that does not take it (``--baud`` for a UDP plant, ``--seed`` for a real
    one) is refused in one line before the plant is opened. A multi-channel plant (a
    backend with ``channels``, e.g. ``virtual-hand:N``) is closed again and refused in one
    line unless ``channels`` (the command runs every channel: ``pfcdob run``);
    ``n_channels`` (``--channels``) is passed to a backend that takes ``channels``
    (``udp://``: version-2 frames of that many channels).
    """
    from pfcdob.hw.backends import VirtualBackend
    from pfcdob.hw.registry import PlantURLError, context_taken, open_plant

    try:
        wanted = {PLANT_CONTEXT[d]: opt for d, opt in (given or {}).items()
                  if d in PLANT_CONTEXT}
        if wanted:
            taken = context_taken(spec, wanted)
            refuse_inert([opt for key, opt in wanted.items() if key not in taken],
                         f"with --plant {spec}")
        extra = {} if n_channels is None else {"channels": n_channels}
        if extra and not context_taken(spec, ["channels"]):  # before the plant is opened
            raise CLIError(f"--channels {n_channels}: --plant {spec} has one channel")
        backend = open_plant(spec, ts=ts, seed=seed, baudrate=baud, reset=reset, **extra)
    except PlantURLError as exc:
        raise CLIError(f"--plant: {exc}") from None
    n = getattr(backend, "channels", None)
    if n is not None and not channels:
        from pfcdob.hw.backends import release

        release(backend)
        raise CLIError(_channels_message(spec, n))
    plant = backend.plant if isinstance(backend, VirtualBackend) else None
    return (backend if bench is None else bench.wrap(backend)), plant


def in_process(spec: str) -> bool:
    """Whether ``--plant`` names the in-process virtual finger (which has its own limits)."""
    return isinstance(spec, str) and spec.partition("?")[0] == "virtual"


def in_process_hand(spec: str) -> bool:
    """Whether ``--plant`` names the in-process virtual hand ``virtual-hand[:N]`` (its
    fingers' limits are its own)."""
    return isinstance(spec, str) and spec.partition("?")[0].partition(":")[0] == "virtual-hand"


def _model(args: argparse.Namespace, backend: Any, plant: Any,
           u_limits: tuple[float, float] | None = None) -> tuple[Any, dict[str, Any]]:
    """The design model: from ``--model``, ``--gain/...`` or a step test on the plant.

    A step-test fit whose checks found problems (``FitResult.warnings``; inputs
    beyond ``u_limits`` among them) is refused, one line, unless ``--force-model``.
    """
    from pfcdob.identify import IdentificationError, fit_fopdt, step_test
    from pfcdob.models import FOPDT

    given = [args.gain, args.time_constant, args.delay]
    if args.model and any(v is not None for v in given):
        raise CLIError("give either --model or --gain/--time-constant/--delay, not both")
    mm = getattr(args, "design_map", None)
    if mm is not None:
        return mm, {**mm.nominal().to_dict(), "map": mm.to_dict(), "schedule": args.schedule,
                    "source": f"design file {args.design}"}
    if args.model:
        from pfcdob.modelio import ModelFileError, load_model_map

        try:
            mm = load_model_map(args.model)  # a model file reads as its flat map
        except ModelFileError as exc:
            raise CLIError(str(exc)) from None
        if not mm.is_flat:  # scheduled over the map (docs/identification.md)
            return mm, {**mm.nominal().to_dict(), "map": mm.to_dict(),
                        "schedule": args.schedule, "source": f"model map file {args.model}"}
        if "schedule" in getattr(args, "given", {}):
            raise CLIError(f"--schedule: --model {args.model} holds one model, not a model "
                           "map (nothing to schedule; leave it out)")
        m = mm.models[0]
        source = {"source": f"model file {args.model}"}
    elif any(v is not None for v in given):
        if "schedule" in getattr(args, "given", {}) and args.design is None:
            raise CLIError("--schedule: --gain/--time-constant/--delay give one model, not a "
                           "model map (nothing to schedule; leave it out)")
        if any(v is None for v in given):
            raise CLIError("--gain, --time-constant and --delay must be given together")
        try:
            m = FOPDT(args.gain, args.time_constant, args.delay)
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        design = getattr(args, "design", None)
        source = {"source": f"design file {design}" if design else "command line"}
    else:
        try:
            if plant is not None:
                data = step_test(plant, args.step_amplitude)
                plant.reset()
            else:
                from pfcdob.hw.steptest import step_test_realtime

                data = step_test_realtime(backend, args.ts, args.step_amplitude)
                args.start_input = float(data.u[-1])  # the plant is left at the step's top
            fit = fit_fopdt(data.t, data.u, data.y, u_limits=u_limits)
        except (IdentificationError, ValueError) as exc:
            raise CLIError(f"identification failed: {exc}") from None
        if not args.force_model:
            try:
                fit.check(strict=True)
            except IdentificationError as exc:
                raise CLIError(f"step test --step-amplitude {args.step_amplitude:g}: {exc} "
                               "(use --force-model to design from it anyway)") from None
        elif not args.quiet:
            for w in fit.warnings:
                print(f"warning: identification: {w} (--force-model given)", file=sys.stderr)
        m = fit.rounded_model(args.ts)
        source = {"source": "step test", "fit": fit.to_dict()}
    m = m.rounded(args.ts)
    return m, {"gain": m.gain, "time_constant": m.time_constant, "delay": m.delay, **source}


def _apply_design(args: argparse.Namespace) -> None:
    """``--design``: the model, T_CLRT, cutoff, DOB flag and limits (unless given) from the file."""
    if args.design is None:
        return
    from pfcdob.modelio import ModelFileError, load_design

    if args.model or any(v is not None for v in (args.gain, args.time_constant, args.delay)):
        raise CLIError("give either --design or a model (--model, --gain/...), not both")
    try:
        d = load_design(args.design)
    except ModelFileError as exc:
        raise CLIError(f"--design {args.design}: {exc}") from None
    if abs(d.ts - args.ts) > 1e-12:
        raise CLIError(f"--design {args.design}: designed for ts = {d.ts:g} s, not --ts "
                       f"{args.ts:g} s")
    from pfcdob.models import ModelMap

    if isinstance(d.model, ModelMap) and not d.model.is_flat:
        args.design_map, args.schedule = d.model, d.schedule  # scheduled over the map
    else:
        m = d.model.models[0] if isinstance(d.model, ModelMap) else d.model
        args.gain, args.time_constant, args.delay = m.gain, m.time_constant, m.delay
    args.tclrt, args.cutoff_hz, args.no_dob = d.tclrt, d.cutoff_hz, not d.dob
    args.rate_limit = d.rate_limit
    args.u_min = d.u_min if args.u_min is None else args.u_min
    args.u_max = d.u_max if args.u_max is None else args.u_max


def cmd_run(args: argparse.Namespace) -> int:
    from pfcdob.cli._bench import apply_bench
    from pfcdob.hw import backends

    apply_bench(args, plant="virtual", ts=0.002, safe_command=0.0, hold_samples=10)

    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    if not (math.isfinite(args.ts) and args.ts > 0):
        raise CLIError(f"--ts must be > 0, got {args.ts!r}")
    if args.ts < MIN_TS and not args.force:  # before any step test at that rate
        raise CLIError(f"--ts {args.ts:g} s is below what this machine can do: a Python loop "
                       f"cannot be paced below {MIN_TS:g} s (use --force to try anyway)")
    texts = args.reference or ["2.0"]
    references = []
    for text in texts:
        references.append(parse_reference(text))
        _check_reference_range(args, references[-1], text)
    args.reference = texts[0] if len(texts) == 1 else texts
    given = getattr(args, "given", {})
    for dest, opt in (("watch_grace", "--watch-grace"), ("watch_window", "--watch-window")):
        v = getattr(args, dest)  # (its domain: WatchdogConfig's)
        if dest in given and v >= args.duration:  # an option that would do nothing
            raise CLIError(f"{opt} {v:g} s: the run lasts {args.duration:g} s, so the "
                           "watchdog would never judge its tracking (give less than the "
                           "duration)")
    log = args.log if args.log else time.strftime("run-%Y%m%d-%H%M%S.csv")
    check_outputs({"--log": log, "--report": args.report},
                  inputs={"--design": args.design, "--model": args.model},
                  others={"--control": args.control}, overwrite=args.overwrite)
    log = Path(log)
    try:
        faults = [backends.parse_fault(f, args.ts) for f in args.inject]
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    def interrupted(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt  # before/after the loop: main() reports it, exit 130

    # before anything moves: the step test, if one is run, and the loop are paced under it
    with realtime_scope(args) as args.scheduling:
        old_term = signal.signal(signal.SIGTERM, interrupted)
        try:
            return _run(args, references, log, faults, say)
        finally:
            signal.signal(signal.SIGTERM, old_term)


#: run's options that only a source of the design uses: with --design the file holds the
#: design; the step test's options act only when no model is given
DESIGN_HOLDS = ("tclrt", "cutoff_hz", "no_dob", "schedule")
STEP_TEST_ONLY = ("step_amplitude", "force_model")
MODEL_SOURCES = ("model", "gain", "time_constant", "delay")
#: what every source of the design uses: the plant, the loop, its safety, its outputs
COMMON = {"plant", "baud", "duration", "log", "overwrite", "report", "ts", "spin_us",
          "reference", "channels", "u_min", "u_max", "safe_command", "hold_samples", "bench",
          "y_min", "y_max", "stuck_samples", "read_timeout_us", "no_baseline", "inject",
          "seed", "reset_plant", "force", "on_loss", "watch_grace", "watch_window",
          "no_bumpless", "status", "control", "quiet", "realtime_priority"}
#: the options each source of the design uses (the rest are refused in one line:
#: cli.refuse_unused); an option added to run must be placed here
#: (tests/test_options_act.py). The multi-channel loop refuses a few more
#: (cli.run_bank.NOT_PER_CHANNEL).
USES: dict[str, set[str]] = {
    "--design": COMMON | {"design"},
    "a model given": COMMON | {*MODEL_SOURCES, *DESIGN_HOLDS},
    "a step test": COMMON | {*DESIGN_HOLDS, *STEP_TEST_ONLY} - {"schedule"},
}
_WHY = {"--design": "the design file holds the design and its model",
        "a model given": "--model or --gain/--time-constant/--delay: no step test is run",
        "a step test": "no model given: the step test identifies one model"}


def design_source(args: argparse.Namespace) -> str:
    """The row of :data:`USES` that ``args`` select."""
    if args.design is not None:
        return "--design"
    if args.model or any(v is not None for v in (args.gain, args.time_constant, args.delay)):
        return "a model given"
    return "a step test"


def _refuse_unused_design_options(args: argparse.Namespace) -> None:
    """Options the design's source makes inert, refused in one line (never ignored)."""
    source = design_source(args)
    uses = USES[source]
    if source == "--design":  # a model beside the design: its own message (_apply_design)
        uses = uses | set(MODEL_SOURCES)
    refuse_unused(args, uses, f"{source} ({_WHY[source]})" if source in _WHY else source)


def _run(args: argparse.Namespace, references: list[Any], log: Path, faults: list, say: Any
         ) -> int:
    _refuse_unused_design_options(args)
    _apply_design(args)
    if args.schedule is None:
        args.schedule = "setpoint"
    control = _control_channel(args)
    try:
        return _run_with(args, references, log, faults, say, control)
    finally:
        if control is not None:
            control.close("not run")  # a no-op once the run has closed it


def _control_channel(args: argparse.Namespace) -> Any:
    """The opened ``--control`` channel, or None; CLIError if it cannot be opened."""
    if not args.control:
        return None
    from pfcdob.hw.control import ControlChannel, ControlChannelError

    channel = ControlChannel(args.control)
    try:
        channel.open()
    except ControlChannelError as exc:
        raise CLIError(str(exc)) from None
    return channel


def _run_with(args: argparse.Namespace, references: list[Any], log: Path, faults: list,
              say: Any, control: Any) -> int:
    from pfcdob.hw import backends
    from pfcdob.hw.runner import calibrate, format_report, run_realtime
    from pfcdob.pfc_dob import PFCDOB

    if not (in_process(args.plant) or in_process_hand(args.plant)):  # before anything moves
        plant_limits(args, None, channels=True)
    backend, plant = open_backend(args.plant, args.ts, args.seed, args.baud, args.reset_plant,
                                  bench=args.bench_obj, given=getattr(args, "given", None),
                                  channels=True, n_channels=args.channels)
    ran = False
    try:
        if getattr(backend, "channels", None) is not None:
            ran = True
            return _run_channels(args, backend, references, log, say, control, faults)
        reference = _one_channel(args, references)
        if any(f.channel is not None for f in faults):
            raise CLIError(f"--inject ...#CH: --plant {args.plant} has one channel (give the "
                           "fault without #CH)")
        u_min, u_max = plant_limits(args, plant)
        cfg = _config(args, u_min, u_max)
        model, model_info = _model(args, backend, plant, (u_min, u_max))
        if getattr(args, "start_input", None) is not None:
            cfg.start_input = min(max(args.start_input, u_min), u_max)
        say(f"model: K={model_info['gain']:.4g} N/MPa, T={model_info['time_constant']:.4g} s, "
            f"L={model_info['delay']:.4g} s ({model_info['source']}"
            + (f", scheduled on the {args.schedule} over {len(model.forces)} levels)"
               if "map" in model_info else ")"))
        try:
            ctl = PFCDOB(model, args.ts, args.tclrt, cutoff_hz=args.cutoff_hz,
                         dob=not args.no_dob, u_min=u_min, u_max=u_max,
                         rate_limit=getattr(args, "rate_limit", None), schedule=args.schedule)
        except ValueError as exc:
            raise CLIError(f"controller design: {exc}") from None
        cost = calibrate(ctl)
        warn_ts = _check_ts(args, cost)
        if faults:
            backend = backends.FaultInjector(backend, faults)
        say(f"running {args.duration:g} s at ts = {args.ts * 1e3:g} ms against {args.plant}; "
            f"log {log}")
        extra = {"command": sys.argv, "plant": args.plant, "reference": args.reference,
                 "tclrt": args.tclrt, "cutoff_hz": args.cutoff_hz, "dob": not args.no_dob,
                 "calibration": cost}
        if args.bench_obj is not None:
            extra["bench"] = {**args.bench_obj.to_dict(), "text": args.bench_obj.text}
        ran = True
        extra["scheduling"] = args.scheduling
        status = _status_printer() if status_on(args) else None
        try:
            res = run_realtime(ctl, backend, reference, cfg, log=log, model=model_info,
                               extra_config=extra, baseline=not args.no_baseline,
                               overwrite=args.overwrite, on_watchdog=_watchdog_printer(args),
                               status=status, control=control)
        except FileExistsError as exc:
            raise CLIError(str(exc)) from None
        finally:
            if status is not None:
                print(file=sys.stderr)  # end the status line
    finally:
        from pfcdob.hw.backends import release

        # not run: e.g. the identification step test moved the actuator
        release(backend, None if ran else args.safe_command)
    if warn_ts:
        res.report["warnings"].insert(0, warn_ts)
    return run_outcome(res.report, format_report, args.report)


def _check_ts(args: argparse.Namespace, cost: dict[str, float]) -> str | None:
    """``--ts`` against the controller's measured step (:func:`pfcdob.hw.runner.calibrate`):
    refused below 4 steps' p99 (a warning with ``--force``)."""
    min_ts = max(4.0 * cost["step_p99"], 1e-4)
    if args.ts >= min_ts:
        return None
    msg = (f"--ts {args.ts:g} s is below what this machine can do: a controller step "
           f"takes {cost['step_p99'] * 1e6:.0f} us (p99), so ts should be >= {min_ts:.2g} s")
    if not args.force:
        raise CLIError(msg + " (use --force to run anyway)")
    return msg + " (--force given)"


def _one_channel(args: argparse.Namespace, references: list[Any]) -> Any:
    """The one reference of a one-channel plant; --channels or more references refused."""
    if args.channels not in (None, 1):
        raise CLIError(f"--channels {args.channels}: --plant {args.plant} has one channel")
    if len(references) != 1:
        raise CLIError(f"--reference given {len(references)} times: --plant {args.plant} "
                       "has one channel")
    return references[0]


def _run_channels(args: argparse.Namespace, backend: Any, references: list[Any], log: Path,
                  say: Any, control: Any, faults: list) -> int:
    """A multi-channel plant: every channel in one loop (:mod:`pfcdob.cli.run_bank`)."""
    from pfcdob.cli.run_bank import run_bank

    limits = plant_limits(args, backend if hasattr(backend, "u_min") else None,
                          channels=True)
    return run_bank(args, backend, references, log, say, limits, _config(args, *limits),
                    control, faults)


#: the shortest sample time pfcdob run paces (a controller step costs tens of us in Python)
MIN_TS = 1e-4


def _check_reference_range(args: argparse.Namespace, reference: Any, text: str) -> None:
    """Refuse setpoints outside the valid measurement range [--y-min, --y-max]."""
    from pfcdob.loop import Sinusoid, Step

    if isinstance(reference, Step):
        lo, hi = sorted((reference.amplitude, reference.initial))
    elif isinstance(reference, Sinusoid):
        lo, hi = reference.offset - abs(reference.amplitude), \
            reference.offset + abs(reference.amplitude)
    else:  # pragma: no cover - parse_reference gives only these
        return
    if lo < args.y_min or hi > args.y_max:
        raise CLIError(f"--reference {text}: setpoints from {lo:g} to {hi:g} N are "
                       f"outside the valid measurement range [{args.y_min:g}, {args.y_max:g}] N "
                       "(--y-min/--y-max)")


def _config(args: argparse.Namespace, u_min: float, u_max: float) -> Any:
    from pfcdob.hw.runner import RunConfig
    from pfcdob.hw.watchdog import WatchdogConfig

    try:
        return RunConfig(
            ts=args.ts, duration=args.duration, spin=args.spin_us * 1e-6,
            u_min=u_min, u_max=u_max, safe_command=args.safe_command,
            hold_samples=args.hold_samples, y_min=args.y_min, y_max=args.y_max,
            stuck_samples=args.stuck_samples,
            read_timeout=None if args.read_timeout_us is None
            else args.read_timeout_us * 1e-6,
            on_loss=args.on_loss, bumpless=not args.no_bumpless,
            watchdog=WatchdogConfig(window=args.watch_window, grace=args.watch_grace),
        )
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _status_printer() -> Any:
    """A status line rewritten in place (``\r``) on stderr."""
    def show(t: float, r: float, y: float, u: float, e: float, misses: int, held: int) -> None:
        sys.stderr.write(f"\r  t {t:7.2f} s  r {r:6.3f} N  y {y:6.3f} N  u {u:+.4f} MPa  "
                         f"error {e:+.3f} N  misses {misses}  held {held}   ")
        sys.stderr.flush()
    return show


def _watchdog_printer(args: argparse.Namespace) -> Any:
    action = ("going to the safe command" if args.on_loss == "safe"
              else "continuing (--on-loss safe stops)")
    def trip(event: Any) -> None:
        print(f"\nWATCHDOG t={event.t:.3f} s: {event.message}; {action}", file=sys.stderr,
              flush=True)
    return trip


