"""``pfcdob run`` on a multi-channel plant: one paced loop for every channel.

Called by :mod:`pfcdob.cli.run` when the plant has channels (``virtual-hand:N``, or a
backend with a ``channels`` attribute): a :class:`pfcdob.ControllerBank` designed per
channel runs in :func:`pfcdob.hw.multichannel.run_bank_realtime` (docs/hand.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pfcdob.cli import CLIError, refuse_inert, run_outcome, status_on

#: run's options the multi-channel loop does not take (yet): refused, never ignored
NOT_PER_CHANNEL: tuple[str, ...] = ()


def run_bank(args: argparse.Namespace, backend: Any, references: list[Any], log: Path,
             say: Any, limits: tuple[float, float], cfg: Any, control: Any = None,
             faults: list | None = None) -> int:
    """Design one controller per channel, run them paced, print the report; the exit code.

    Parameters
    ----------
    args : argparse.Namespace
        ``pfcdob run``'s options.
    backend : object
        The opened multi-channel backend (``channels``, ``read``, ``write``...).
    references : list
        One parsed ``--reference`` for every channel, or one per channel.
    log : pathlib.Path
        The run log.
    say : callable
        Prints progress lines (nothing with ``--quiet``).
    limits : tuple of float
        ``(u_min, u_max)`` of every channel, MPa.
    cfg : pfcdob.hw.runner.RunConfig
        The run's settings.
    control : pfcdob.hw.control.ControlChannel, optional
        The opened ``--control`` channel (the studio's Live view attaches to it).
    faults : list of pfcdob.hw.backends.InjectedFault, optional
        ``--inject``: injected on their channels (every channel without one).
    """
    from pfcdob.hw.multichannel import format_bank_report, run_bank_realtime

    n = int(backend.channels)
    given = getattr(args, "given", {})
    if args.channels is not None and args.channels != n:
        raise CLIError(f"--channels {args.channels}: --plant {args.plant} has {n} channel(s)")
    refuse_inert([given[d] for d in NOT_PER_CHANNEL if d in given],
                 f"with a multi-channel plant ({n} channels; not yet per channel)")
    for f in faults or ():
        if f.channel is not None and f.channel >= n:
            raise CLIError(f"--inject {f.kind}...#{f.channel}: --plant {args.plant} has "
                           f"channels 0 to {n - 1}")
    if len(references) not in (1, n):
        raise CLIError(f"--reference: give one (for every channel) or {n} (one per channel), "
                       f"got {len(references)}")
    bank, info = _bank(args, backend, n, limits, say)
    say(f"running {args.duration:g} s at ts = {args.ts * 1e3:g} ms against {args.plant} "
        f"({n} channels, one loop); log {log}")
    extra = {"command": sys.argv, "plant": args.plant, "reference": args.reference,
             "tclrt": args.tclrt, "cutoff_hz": args.cutoff_hz, "dob": not args.no_dob}
    if args.design:
        extra["design"] = str(args.design)
    if getattr(args, "bench_obj", None) is not None:
        extra["bench"] = {**args.bench_obj.to_dict(), "text": args.bench_obj.text}
    if faults:
        from pfcdob.hw.backends import FaultInjector

        backend = FaultInjector(backend, faults)
    extra["scheduling"] = args.scheduling
    status = _status_printer() if status_on(args) else None
    try:
        res = run_bank_realtime(bank, backend, references, cfg, log=log, model=info,
                                extra_config=extra, overwrite=args.overwrite,
                                on_watchdog=_watchdog_printer(args), control=control,
                                baseline=not args.no_baseline, status=status)
    except FileExistsError as exc:
        raise CLIError(str(exc)) from None
    finally:
        if status is not None:
            print(file=sys.stderr)  # end the status line
    return run_outcome(res.report, format_bank_report, args.report)


def _bank(args: argparse.Namespace, backend: Any, n: int, limits: tuple[float, float],
          say: Any) -> tuple[Any, dict[str, Any]]:
    """The bank of N controllers (one design for every channel with ``--design``, else
    one per channel's model) and the log header's model section."""
    from pfcdob.bank import ControllerBank
    from pfcdob.pfc_dob import PFCDOB

    u_min, u_max = limits
    design_map = getattr(args, "design_map", None)  # --design of a scheduled controller
    source = f"design file {args.design} (every channel)"
    if args.model and any(v is not None for v in (args.gain, args.time_constant, args.delay)):
        raise CLIError("give either --model or --gain/--time-constant/--delay, not both")
    read = _model_file(args.model, n) if design_map is None and args.model else None
    maps = None
    if read is not None and read[0] == "map":  # a model map file: scheduled over it
        design_map = read[1]
        source = f"model map file {args.model} (every channel)"
    elif read is not None and read[0] == "maps":
        maps = read[1]
    if design_map is not None:
        models = [design_map] * n
        info = {"source": source, "map": design_map.to_dict(), "schedule": args.schedule}
    elif maps is not None:  # a model bank with a map per channel: each scheduled on its own
        models = maps
        info = {"source": f"model bank file {args.model} (a map per channel)",
                "maps": [m.to_dict() for m in maps], "schedule": args.schedule}
    else:
        if "schedule" in getattr(args, "given", {}) and args.design is None:
            raise CLIError("--schedule: the channels' models are one model each, not a "
                           "model map (nothing to schedule; leave it out)")
        models, info = _models(args, backend, n, None if read is None else read[1])
    try:
        bank = ControllerBank([
            PFCDOB(m, args.ts, args.tclrt, cutoff_hz=args.cutoff_hz, dob=not args.no_dob,
                   u_min=u_min, u_max=u_max, rate_limit=getattr(args, "rate_limit", None),
                   schedule=args.schedule or "setpoint") for m in models])
    except ValueError as exc:
        raise CLIError(f"controller design: {exc}") from None
    if design_map is not None:
        say(f"every channel: scheduled on the {args.schedule} over {len(design_map.forces)} "
            f"levels ({info['source']})")
    elif maps is not None:
        say(f"each channel scheduled on the {args.schedule} over its own map "
            f"({info['source']})")
        for i, m in enumerate(maps):
            say(f"channel {i}: {len(m.forces)} levels, {m.forces[0]:.3g} to "
                f"{m.forces[-1]:.3g} N")
    else:
        say(f"models: {info['source']}")
        for i, m in enumerate(models):
            say(f"channel {i}: K={m.gain:.4g} N/MPa, T={m.time_constant:.4g} s, "
                f"L={m.delay:.4g} s")
    return bank, info


def _models(args: argparse.Namespace, backend: Any, n: int, from_file: list[Any] | None
            ) -> tuple[list[Any], dict[str, Any]]:
    """One FOPDT per channel: a model bank file or one model for all (``from_file``, read
    by :func:`_model_file`), one model from the options, or step tests."""
    from pfcdob.models import FOPDT

    given = [args.gain, args.time_constant, args.delay]  # (not both with --model: _bank)
    if from_file is not None:
        models, source = from_file, f"model file {args.model}"
    elif any(v is not None for v in given):
        if any(v is None for v in given):
            raise CLIError("--gain, --time-constant and --delay must be given together")
        try:
            models = [FOPDT(args.gain, args.time_constant, args.delay)] * n
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        source = (f"design file {args.design} (every channel)" if args.design
                  else "command line (every channel)")
    else:
        fits = _step_tests(args, backend)
        models, source = [f.model for f in fits], "a step test per channel"
        models = [m.rounded(args.ts) for m in models]
        return models, {"source": source, "channels": [
            {**m.to_dict(), "warnings": f.warnings} for m, f in zip(models, fits,
                                                                      strict=True)],
            "forced": bool(args.force_model)}
    models = [m.rounded(args.ts) for m in models]
    return models, {"source": source, "channels": [m.to_dict() for m in models]}


def _model_file(path: str, n: int) -> tuple[str, Any]:
    """A hand's ``--model`` file, read once by its format: ``("map", ModelMap)`` for a map
    (every channel scheduled over it), ``("maps", [ModelMap] * n)`` for a bank with a map
    on any channel (a channel of one model: a flat map), ``("models", [FOPDT] * n)`` for a
    bank of models or one model file (every channel)."""
    from pfcdob.modelio import ModelFileError, load_any_model
    from pfcdob.models import ModelMap

    try:
        kind, what = load_any_model(path)
    except ModelFileError as exc:
        raise CLIError(f"--model: {exc}") from None
    if kind == "map":
        return ("models", [what.models[0]] * n) if what.is_flat else ("map", what)
    if len(what) != n:
        raise CLIError(f"--model {path}: a bank of {len(what)} channel(s); the plant has "
                       f"{n}")
    if any(isinstance(m, ModelMap) for m in what):
        return "maps", [m if isinstance(m, ModelMap) else ModelMap.flat(m) for m in what]
    return "models", list(what)


def _step_tests(args: argparse.Namespace, backend: Any) -> list[Any]:
    """``identify --channels``' step tests on the in-process hand (a real plant: a file):
    each channel's :class:`pfcdob.hand.experiment.ChannelFit`."""
    from dataclasses import replace

    from pfcdob.finger import BalloonFinger
    from pfcdob.hand.experiment import HOLD, identify_channels
    from pfcdob.identify import IdentificationError, UntrustworthyFit

    hand = getattr(backend, "plant", None)
    if hand is None or not hasattr(hand, "u_init"):
        raise CLIError(f"--plant {args.plant}: give the channels' models (--model BANK.toml "
                       "from pfcdob identify --channels N --save, or --gain/--time-constant/"
                       "--delay for every channel)")
    held = [BalloonFinger(replace(p, noise_std=0.0)).equilibrium_input(HOLD)
            for p in hand.params]
    try:
        fits = identify_channels(hand, args.step_amplitude, held=held,
                                 strict=not args.force_model)
    except UntrustworthyFit as exc:
        raise CLIError(f"step test --step-amplitude {args.step_amplitude:g}: {exc} (use "
                       "--force-model to design from it anyway)") from None
    except (IdentificationError, ValueError) as exc:
        raise CLIError(f"identification failed: {exc}") from None
    if not args.quiet:
        for f in fits:
            for w in f.warnings:
                print(f"warning: identification: channel {f.channel}: {w} (--force-model "
                      "given)", file=sys.stderr)
    hand.reset(0.0)
    return fits


def _status_printer() -> Any:
    """A multi-channel status line rewritten in place (``\r``) on stderr: the time, the
    channel furthest from its setpoint and its error, the misses and held samples, and
    every channel's force when there are at most 4."""
    import numpy as np

    def show(t: float, r: Any, y: Any, u: Any, misses: int, held: int) -> None:
        e = np.asarray(r) - np.asarray(y)
        finite = np.isfinite(e)
        worst = int(np.argmax(np.where(finite, np.abs(e), -1.0))) if finite.any() else None
        forces = ("  y " + " ".join(f"{v:6.3f}" for v in y) + " N") if len(y) <= 4 else ""
        far = ("no channel read" if worst is None
               else f"worst channel {worst}: error {e[worst]:+.3f} N")
        sys.stderr.write(f"\r  t {t:7.2f} s  {far}{forces}  misses {misses}  held {held}   ")
        sys.stderr.flush()
    return show


def _watchdog_printer(args: argparse.Namespace) -> Any:
    action = ("going to the safe command" if args.on_loss == "safe"
              else "continuing (--on-loss safe stops)")

    def trip(channel: int, event: Any) -> None:
        print(f"\nWATCHDOG channel {channel} t={event.t:.3f} s: {event.message}; {action}",
              file=sys.stderr, flush=True)
    return trip
