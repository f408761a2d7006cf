"""``pfcdob serve-plant``: the virtual finger as a real-time UDP plant server."""

from __future__ import annotations

import argparse
import signal
from typing import Any

from pfcdob.cli import CLIError, seed_int


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "serve-plant", help="serve the virtual finger over UDP in real time",
        description="Run the virtual balloon finger as a UDP plant server (protocol: "
        "pfcdob.hw.wire, version 1). Each command is applied for one sample; without "
        "commands the plant runs on in real time with the last command held.",
    )
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    s.add_argument("--port", type=int, required=True, help="UDP port (0: any free port)")
    s.add_argument("--ts", type=float, default=0.002, help="sample time [s]")
    s.add_argument("--seed", type=seed_int, default=0, help="noise seed")
    s.add_argument("--noise", type=float, default=None,
                   help="sensor noise std [N] (with --channels: every finger's)")
    s.add_argument("--free-run-after", type=float, default=None,
                   help="step on its own after this long without a command [s] (2.5 ts)")
    s.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    s.add_argument("--channels", type=int, default=None,
                   help="serve a virtual hand of N fingers on one supply, in the protocol's "
                   "version-2 frames (docs/hand.md)")
    s.set_defaults(func=cmd_serve)


#: every option acts in both modes (one finger; --channels N, the hand); an option added
#: to serve-plant must be placed here (tests/test_options_act.py)
USES: dict[str, set[str]] = {
    "one finger": {"host", "port", "ts", "seed", "noise", "free_run_after", "duration"},
    "--channels": {"host", "port", "ts", "seed", "noise", "free_run_after", "duration",
                   "channels"},
}


def cmd_serve(args: argparse.Namespace) -> int:
    from pfcdob.finger import BalloonFinger
    from pfcdob.hw.backends import PlantServer

    if not 0 <= args.port <= 65535:
        raise CLIError(f"--port must be in 0..65535 (0: any free port), got {args.port}")
    overrides: dict[str, Any] = {"ts": args.ts}
    if args.noise is not None:
        overrides["noise_std"] = args.noise
    try:
        if args.channels is None:
            plant = BalloonFinger(seed=args.seed, **overrides)
        else:
            plant = _hand(args)
        server = PlantServer(plant, args.host, args.port, free_run_after=args.free_run_after,
                             channels=args.channels)
    except (ValueError, OverflowError, OSError) as exc:
        raise CLIError(str(exc)) from None
    host, port = server.address

    def stop(signum: int, frame: Any) -> None:
        server.stop_event.set()

    old = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    what = "protocol 1" if args.channels is None else f"protocol 2, {args.channels} channels"
    print(f"pfcdob serve-plant: listening on udp://{host}:{port} (ts {args.ts * 1e3:g} ms, "
          f"{what})", flush=True)
    try:
        events = server.serve(args.duration)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        server.sock.close()
    print("pfcdob serve-plant: stopped; " + ", ".join(
        f"{k} {v}" for k, v in sorted(events.items())) +
        f"; last command {_command_text(server.last_command)} MPa", flush=True)
    return 0


def _hand(args: argparse.Namespace) -> Any:
    """``--channels N``: the virtual hand (pfcdob.hw.multichannel.virtual_hand)."""
    from pfcdob.hw.multichannel import virtual_hand
    from pfcdob.hw.wire import MAX_CHANNELS

    if not 1 <= args.channels <= MAX_CHANNELS:
        raise CLIError(f"--channels must be from 1 to {MAX_CHANNELS}, got {args.channels}")
    return virtual_hand(args.channels, args.ts, args.seed, noise_std=args.noise)


def _command_text(u: Any) -> str:
    """The last command as the stop line prints it: ``0.0`` or ``[0.0, 0.0, ...]``."""
    return repr(u) if isinstance(u, float) else repr([float(v) for v in u])
