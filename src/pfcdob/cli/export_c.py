"""``pfcdob export-c``: the designed PFC (+ DOB) as dependency-free C (pfcdob.hw.c_export).

Examples::

    pfcdob export-c --design finger_design.toml --out fw/
    pfcdob export-c --model finger_map.toml --schedule measurement --tclrt 0.1 --out fw/
    pfcdob export-c --model hand_maps.toml --tclrt 0.1 --u-min -0.4 --u-max 0.18 --out fw/
    pfcdob export-c --model finger.toml --tclrt 0.1 --cutoff-hz 9.55 \\
        --u-min -0.396 --u-max 0.2036 --float --out fw/ --save-design fw/design.toml

See ``docs/embedded.md``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from pfcdob.cli import CLIError

#: options that describe the design, given with --model (a design file has its own)
_DESIGN_OPTIONS = ("tclrt", "ts", "cutoff_hz", "u_min", "u_max", "rate_limit")

_OUTPUT = {"single", "out", "overwrite"}
_FROM_MODEL = {"model", *_DESIGN_OPTIONS, "no_dob", "schedule", "save_design"}
#: the options each mode uses (the rest are refused in one line: cli.refuse_unused);
#: an option added to export-c must be placed here (tests/test_options_act.py)
USES: dict[str, set[str]] = {
    "--design": {"design"} | _OUTPUT,
    "--design and --channels": {"design", "channels"} | _OUTPUT,
    "--model": _FROM_MODEL | _OUTPUT,
    "--model and --channels": _FROM_MODEL | {"channels"} | _OUTPUT,
    "--bank": {"bank"} | _OUTPUT,
}
#: why a mode leaves the others' options without effect (said in the refusal)
_WHY = {"--design": "the design file holds the design; edit it or use --model",
        "--bank": "each design file holds its channel's design"}


def mode_of(args: argparse.Namespace) -> str:
    """The row of :data:`USES` that ``args`` select."""
    if args.bank:
        return "--bank"
    source = "--design" if args.design is not None else "--model"
    return source + (" and --channels" if args.channels is not None else "")


def refuse_unused_options(args: argparse.Namespace) -> None:
    """Every option the mode does not use: one line naming them (never ignored)."""
    from pfcdob.cli import refuse_unused

    mode = mode_of(args)
    why = _WHY.get(mode.split(" and ")[0])
    refuse_unused(args, USES[mode], f"{mode} ({why})" if why else mode)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export-c",
        help="export the designed PFC(+DOB) as C99 for a microcontroller",
        description="Design PFC (and the DOB) from a design file or a model file and write "
        "pfcdob_ctl.h and pfcdob_ctl.c: C99, no heap, no libm, the gains as constants. "
        "API: pfcdob_init, pfcdob_step, pfcdob_step_preview, pfcdob_reset (docs/embedded.md).",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--design", metavar="FILE.toml",
                     help="design file (format pfcdob-design: model, ts, tclrt, dob, limits)")
    src.add_argument("--bank", nargs="+", metavar="FILE.toml",
                     help="a bank: one design file per channel; writes each channel's "
                     "pfcdob_c<k>_ctl.h and .c, and pfcdob_bank.h and pfcdob_bank.c with "
                     "pfcdob_bank_step(b, r[], y[], u[]) (docs/hand.md)")
    src.add_argument("--model", metavar="MODEL.toml",
                     help="model file (pfcdob identify --save), a model map file "
                     "(identify --staircase --save: the controller is scheduled over it), "
                     "or a model bank (identify --channels N --save: a bank export, each "
                     "channel designed from its own model or map); give --tclrt and the rest")
    g = p.add_argument_group("design (with --model)")
    g.add_argument("--tclrt", type=float, default=None, help="T_CLRT [s] (required)")
    g.add_argument("--ts", type=float, default=None, help="sample time [s] (default 0.002)")
    g.add_argument("--cutoff-hz", type=float, default=None,
                   help="Q-filter cutoff [Hz] (default 9.549: the paper's 60 rad/s, as "
                   "pfcdob run)")
    g.add_argument("--no-dob", action="store_true", help="plain PFC, no disturbance observer")
    g.add_argument("--u-min", type=float, default=None, help="plant-input lower limit [MPa]")
    g.add_argument("--u-max", type=float, default=None, help="plant-input upper limit [MPa]")
    g.add_argument("--rate-limit", type=float, default=None,
                   help="plant-input rate limit [MPa/s]")
    g.add_argument("--schedule", choices=("setpoint", "measurement"), default=None,
                   help="with a model map: the operating force is the setpoint (default) or "
                   "the measurement")
    g.add_argument("--save-design", metavar="FILE.toml", default=None,
                   help="also write the design as a design file")
    p.add_argument("--channels", type=int, default=None,
                   help="a bank of this many channels of the one design (--design or "
                   "--model), as --bank writes it")
    p.add_argument("--float", dest="single", action="store_true",
                   help="single precision (float) code, for FPUs such as the Cortex-M4F's")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="allow replacing an existing export or --save-design file")
    p.set_defaults(func=run)


def _file_error(path: str, exc: Exception) -> CLIError:
    """A model or design file's error in one line, the file named once."""
    return CLIError(str(exc) if str(exc).startswith(str(path)) else f"{path}: {exc}")


def _design_of(args: argparse.Namespace, model: Any) -> Any:
    """The design of ``model`` (a model or a map) from the design options given."""
    from pfcdob.modelio import Design

    kw = {k: getattr(args, k) for k in _DESIGN_OPTIONS if getattr(args, k) is not None}
    return Design(model, dob=not args.no_dob, schedule=args.schedule or "setpoint", **kw)


def _design(args: argparse.Namespace) -> tuple[Any, dict[str, str]]:
    from pfcdob.modelio import ModelFileError, load_any_model, load_design

    if args.design is not None:
        try:
            return load_design(args.design), {"design file": str(args.design)}
        except ModelFileError as exc:
            raise _file_error(args.design, exc) from None
    if args.tclrt is None:
        raise CLIError("--tclrt is required with --model")
    try:
        # a model reads as its flat map; a bank was taken by _bank_file_designs
        _, mm = load_any_model(args.model)
    except ModelFileError as exc:
        raise _file_error(args.model, exc) from None
    if mm.is_flat and args.schedule:
        raise CLIError(f"--schedule: {args.model} holds one model, not a model map")
    model = mm.models[0] if mm.is_flat else mm
    try:
        design = _design_of(args, model)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    return design, {"model file": str(args.model)}


def _bank_file_designs(args: argparse.Namespace) -> list[Any] | None:
    """``--model BANK``: one design per channel, from its own model or map with the
    design options given (each channel's error named); None for a model or a map file."""
    from pfcdob.modelio import BANK_FORMAT, ModelFileError, format_of, load_model_bank
    from pfcdob.models import ModelMap

    if args.model is None or format_of(args.model) != BANK_FORMAT:
        return None
    try:
        models, _ = load_model_bank(args.model)
    except ModelFileError as exc:
        raise _file_error(args.model, exc) from None
    n = len(models)
    if args.channels is not None:
        raise CLIError(f"--channels: {args.model} is a model bank of {n} channel(s), the "
                       "bank's size (leave it out)")
    if args.save_design:
        raise CLIError(f"--save-design: {args.model} gives a design per channel; the export "
                       "holds each channel's (pfcdob_c<k>_ctl.c, with its provenance)")
    if args.tclrt is None:
        raise CLIError("--tclrt is required with --model")
    if args.schedule and not any(isinstance(m, ModelMap) and not m.is_flat for m in models):
        raise CLIError(f"--schedule: {args.model} holds a model per channel, no model map")
    designs = []
    for k, m in enumerate(models):
        if isinstance(m, ModelMap) and m.is_flat:
            m = m.models[0]
        try:
            designs.append(_design_of(args, m))
        except ValueError as exc:
            raise CLIError(f"channel {k}: {exc}") from None
    return designs


def _check_save_design(args: argparse.Namespace) -> None:
    """``--save-design``'s directory exists (or is the ``--out`` being made)."""
    from pathlib import Path

    if args.save_design:
        parent = Path(args.save_design).resolve().parent
        if not (parent.is_dir() or parent == Path(args.out).resolve()):
            raise CLIError(f"--save-design {args.save_design}: no such directory")


def _save_design(args: argparse.Namespace, design: Any) -> None:
    from pfcdob.modelio import save_design

    try:
        save_design(args.save_design, design)
    except OSError as exc:
        raise CLIError(f"--save-design {args.save_design}: {exc.strerror or exc}") from None


def _run_bank(args: argparse.Namespace, designs: list[Any] | None = None) -> int:
    """``--bank``, ``--channels`` or a model bank (its ``designs``): N channels' exports
    and the bank's entry points."""
    from pathlib import Path

    from pfcdob.cli import check_outputs
    from pfcdob.hw.c_bank import MAX_BANK, render_bank_c
    from pfcdob.hw.c_export import write_export
    from pfcdob.modelio import ModelFileError, load_design

    provenance = None
    if designs is not None:
        inputs = {"--model": args.model}
        provenance = {"model bank": str(args.model)}
    elif args.bank:
        designs = []
        for f in args.bank:
            try:
                designs.append(load_design(f))
            except ModelFileError as exc:
                raise _file_error(f, exc) from None
        inputs = {f"--bank {f}": f for f in args.bank}
    else:
        if not 1 <= args.channels <= MAX_BANK:
            raise CLIError(f"--channels must be from 1 to {MAX_BANK}, got {args.channels}")
        design, _ = _design(args)
        designs = [design] * args.channels
        inputs = {"--design": args.design, "--model": args.model}
    try:
        ex = render_bank_c(designs, single_precision=args.single, provenance=provenance)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    out_dir = Path(args.out)
    _check_save_design(args)
    outputs = {f"--out {name}": out_dir / name for name in ex.files()} if out_dir.is_dir() \
        else {}
    check_outputs({**outputs, "--save-design": args.save_design}, inputs=inputs,
                  overwrite=args.overwrite)
    try:
        paths = write_export(ex, args.out)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    if args.save_design:  # (--model and --channels: the one design of every channel)
        _save_design(args, designs[0])
    for k, d in enumerate(designs):
        print(f"channel {k}: {d.describe()}")
    print(f"wrote {len(paths)} files into {args.out}: pfcdob_bank.h and pfcdob_bank.c "
          f"(pfcdob_bank_step over {ex.channels} channels) and each channel's "
          f"pfcdob_c<k>_ctl.h and pfcdob_c<k>_ctl.c; {'float' if args.single else 'double'}")
    open_ = [k for k, d in enumerate(designs) if d.u_min is None or d.u_max is None]
    if open_:
        print(f"note: no input limit on one side on channel(s) {', '.join(map(str, open_))}; "
              "give --u-min/--u-max (your actuators' range)")
    plain = [k for k, d in enumerate(designs) if not d.scheduled]
    if getattr(args, "schedule", None) and plain:
        print(f"note: --schedule acts on the channels with a map; channel(s) "
              f"{', '.join(map(str, plain))} hold one model (not scheduled)")
    return 0


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pfcdob.cli import check_outputs
    from pfcdob.hw.c_export import FILES, render_c, write_export

    refuse_unused_options(args)
    bank = _bank_file_designs(args)
    if bank is not None or args.bank or args.channels is not None:
        return _run_bank(args, bank)
    design, provenance = _design(args)
    _check_save_design(args)
    out_dir = Path(args.out)
    if out_dir.is_dir():
        check_outputs({**{f"--out {name}": out_dir / name for name in FILES},
                       "--save-design": args.save_design},
                      inputs={"--design": args.design, "--model": args.model},
                      overwrite=args.overwrite)
    elif args.save_design:
        check_outputs({"--save-design": args.save_design},
                      inputs={"--design": args.design, "--model": args.model},
                      overwrite=args.overwrite)
    try:
        ctl = design.controller()
        ex = render_c(ctl, single_precision=args.single,
                      provenance={**provenance, "model": design.describe().split(";")[0]})
        paths = write_export(ex, args.out)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    if args.save_design:
        _save_design(args, design)
    real = "float" if args.single else "double"
    size = ex.state_reals * (4 if args.single else 8) + ex.state_ints * 4
    print(design.describe())
    print(f"wrote {', '.join(str(p) for p in paths)}")
    print(f"{real}; model order {ctl.pfc.model.order}, dead time {ctl.delay_samples} samples; "
          f"{ex.flops} flops per step; struct pfcdob_state about {size} bytes")
    if ex.table_reals:
        print(f"scheduled: a table of {ex.table_reals} constants (about "
              f"{ex.table_reals * (4 if args.single else 8)} bytes of flash), interpolated "
              f"at the {design.schedule} each step")
    if not (math.isfinite(ctl.u_min) and math.isfinite(ctl.u_max)):
        print("note: no input limit on one side; give --u-min/--u-max (your actuator's range)")
    return 0
