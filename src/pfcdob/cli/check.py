"""``pfcdob check``: commission a plant in under a minute (noise, gain sign, latency, safe).

Examples::

    pfcdob check --plant udp://127.0.0.1:47900 --u-min -0.41 --u-max 0.18
    pfcdob check --plant serial:/dev/ttyACM0 --u-min 0 --u-max 0.2 --json

Exit status 0 when every check passed, 1 when one failed (the reasons in words),
2 for a usage error. What is measured: ``pfcdob.hw.check`` and docs/hardware.md.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from pfcdob.cli import CLIError, rest_timeout, rest_timeout_at, seed_int
from pfcdob.cli._bench import PLANT_HELP, add_bench_option

__all__ = ["register", "run"]


def register(sub: Any) -> None:
    p = sub.add_parser(
        "check", help="commission a plant: noise, gain sign and dead time, latency, safe state",
        description="A short paced session through the backend before the first closed "
        "loop: the sensor noise at rest, a small pulse within the limits (the gain's sign "
        "and size, the dead time), the round-trip latency and deadline misses of a paced "
        "loop, and whether the safe command is reached and held. Exit 0 when all pass, 1 "
        "with the reasons when one fails.")
    p.add_argument("--plant", default=None, metavar="URL",
                   help=PLANT_HELP + " (required, or from --bench)")
    p.add_argument("--u-min", type=float, default=None,
                   help="the plant's input lower limit, MPa (required on a real plant)")
    p.add_argument("--u-max", type=float, default=None,
                   help="the plant's input upper limit, MPa (required on a real plant)")
    p.add_argument("--safe-command", type=float, default=None,
                   help="the rest input held between phases and written last, MPa "
                   "(default 0)")
    p.add_argument("--pulse", type=float, default=None,
                   help="the pulse's height above the safe command, MPa (default a tenth "
                   "of the range, at most 0.02)")
    p.add_argument("--ts", type=float, default=None, help="sample time, s (default 0.002)")
    add_bench_option(p)
    p.add_argument("--loop-seconds", type=float, default=10.0,
                   help="length of the paced loop, s (default 10)")
    p.add_argument("--rest-timeout", type=rest_timeout, default=10.0,
                   help="longest wait for the force to come to rest, s (default 10)")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate")
    p.add_argument("--seed", type=seed_int, default=0, help="virtual: the finger's noise seed")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    p.set_defaults(func=run)


#: one mode on every plant (the plant's own options, --baud and --seed, are the plant
#: table's: cli.run.PLANT_CONTEXT); an option added to check must be placed here
#: (tests/test_options_act.py)
USES: dict[str, set[str]] = {
    "a plant": {"plant", "u_min", "u_max", "safe_command", "pulse", "ts", "bench",
                "loop_seconds", "rest_timeout", "baud", "seed", "json", "no_progress"},
}


def _positive(name: str, v: float) -> float:
    if not (math.isfinite(v) and v > 0):
        raise CLIError(f"{name} must be > 0, got {v!r}")
    return float(v)


def run(args: argparse.Namespace) -> int:
    from pfcdob.cli._bench import apply_bench
    from pfcdob.cli._plant_progress import plant_progress
    from pfcdob.cli.run import in_process, open_backend, plant_limits
    from pfcdob.hw.backends import release
    from pfcdob.hw.check import commission, planned_seconds

    bench = apply_bench(args, ts=0.002, safe_command=0.0)
    if args.plant is None:
        raise CLIError("give the plant: --plant URL, or --bench FILE with its plant")
    ts = _positive("--ts", args.ts)
    loop_s = _positive("--loop-seconds", args.loop_seconds)
    rest_s = rest_timeout_at(args.rest_timeout, ts)
    if in_process(args.plant):  # the finger knows its own limits
        backend, finger = open_backend(args.plant, ts, seed=args.seed, bench=bench,
                                       given=getattr(args, "given", None))
        lo, hi = plant_limits(args, finger)
    else:  # refused before the link is opened
        lo, hi = plant_limits(args, None)
        backend, _ = open_backend(args.plant, ts, seed=args.seed, baud=args.baud, bench=bench,
                                  given=getattr(args, "given", None))
    try:
        with plant_progress("check", planned_seconds(loop_s),
                            enabled=not (args.no_progress or args.json)) as tick:
            res = commission(backend, ts, (lo, hi), safe_command=args.safe_command,
                             pulse=args.pulse, loop_seconds=loop_s, rest_timeout=rest_s,
                             tick=lambda done, phase: tick(done, phase))
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    finally:
        release(backend, args.safe_command)
    doc = res.to_dict()
    if bench is not None:
        doc["bench"] = bench.to_dict()
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        _print(args, doc, ts, (lo, hi))
    return 0 if res.verdict == "ok" else 1


def _num(v: Any, fmt: str, unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def _print(args: argparse.Namespace, d: dict[str, Any], ts: float,
           limits: tuple[float, float]) -> None:
    det = d["details"]
    print(f"check {args.plant} at ts {ts * 1e3:g} ms, limits [{limits[0]:g}, {limits[1]:g}] MPa, "
          f"safe command {args.safe_command:g} MPa")
    rest = det.get("rest", {})
    print(f"  rest: {'at rest' if rest.get('at_rest') else 'NOT at rest'} after "
          f"{_num(rest.get('waited_s'), 'g', ' s')}; noise std {_num(d['noise_std'], '.3g', ' N')}")
    pulse = det.get("pulse", {})
    if pulse:
        print(f"  pulse {pulse['height_mpa']:+g} MPa for {pulse['seconds']:g} s: force change "
              f"{_num(pulse.get('force_change_n'), '+.3g', ' N')}, gain "
              f"{_num(d['gain'], '+.4g', ' N/MPa')}, dead time {_num(d['delay'], '.3g', ' s')}")
        for w in pulse.get("fit_warnings", []):
            print(f"    fit: {w}")
    loop = det.get("loop")
    if loop:
        lat = d["latency_ms"]
        print(f"  paced loop {loop['seconds']:g} s: round trip p50 {_num(lat['p50'], '.3g')} ms, "
              f"p99 {_num(lat['p99'], '.3g')} ms; {d['misses']} deadline misses, "
              f"{d['unreadable']} unreadable samples (longest run "
              f"{loop['longest_unreadable_run']})")
    safe = det.get("safe")
    if safe:
        print(f"  safe command: {'acknowledged' if safe['acknowledged'] else 'NOT acknowledged'}"
              f", force {_num(safe['force_n'], '.3g', ' N')} "
              f"({'back at rest' if safe['back_at_rest'] else 'NOT back at rest'})")
    print(f"  suggested --hold-samples {d['suggested_hold_samples']}")
    for w in d["warnings"]:
        print(f"  WARNING: {w}")
    if d["verdict"] == "ok":
        print("verdict: ok")
    else:
        print(f"verdict: fail ({'; '.join(d['reasons'])})")
