"""A paced multi-channel run: 16 channels in one loop against one channel, at 2 ms.

``run_bank_realtime`` of a ``ControllerBank`` (PFC+DOB per channel) against the
virtual hand, paced at ``--ts``, for ``--duration`` s, one channel and
``--channels`` channels alternately (``--repeats`` pairs), idle and beside
``--load`` CPU-bound processes. Prints, per run, the deadline misses, late
wake-ups, skipped periods and the per-sample compute (p50, p99), and the summed
misses of each side (the goal: the 16 channels miss no more deadlines than one).

    python benchmarks/bench_hand_run.py [--channels 16] [--duration 10] [--repeats 2]
                                        [--load 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from typing import Any

import pfcdob
from pfcdob.hand import Hand
from pfcdob.hw.multichannel import VirtualHandBackend, run_bank_realtime
from pfcdob.hw.runner import RunConfig
from pfcdob.loop import Step


def _burn() -> None:  # pragma: no cover - a load process
    while True:
        pass


def _run(n: int, ts: float, duration: float) -> dict[str, Any]:
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    hand = Hand(n, seed=0)
    lo, hi = float(hand.u_min.max()), float(hand.u_max.min())
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, ts, 0.1, u_min=lo, u_max=hi)
                                  for _ in range(n)])
    cfg = RunConfig(ts=ts, duration=duration, u_min=lo, u_max=hi)
    res = run_bank_realtime(bank, VirtualHandBackend(hand), Step(2.0, 0.5), cfg)
    return res.report["timing"]


def _pass(n_big: int, ts: float, duration: float, repeats: int) -> dict[int, list]:
    out: dict[int, list] = {1: [], n_big: []}
    for _ in range(repeats):
        for n in (1, n_big):  # alternated: each sees the same machine
            tm = _run(n, ts, duration)
            out[n].append(tm)
            print(f"  {n:3d} channel(s): misses {tm['deadline_misses']:4d} (late wake-ups "
                  f"{tm['late_wake_misses']}, skipped {tm['skipped']}), compute p50 "
                  f"{tm['compute_p50'] * 1e6:6.1f} us, p99 {tm['compute_p99'] * 1e6:6.1f} us",
                  flush=True)
    return out


def _summary(out: dict[int, list], n_big: int) -> None:
    one = sum(tm["deadline_misses"] for tm in out[1])
    big = sum(tm["deadline_misses"] for tm in out[n_big])
    print(f"  summed misses: 1 channel {one}, {n_big} channels {big} "
          f"({'no more' if big <= one else f'{big - one} more'} than one channel)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--ts", type=float, default=0.002)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--load", type=int, default=2, help="CPU-bound processes for the loaded "
                    "pass (0: idle only)")
    args = ap.parse_args()
    _run(args.channels, args.ts, 0.1)  # compile or load the kernels
    print(f"idle: {args.repeats} x {args.duration:g} s at ts = {args.ts * 1e3:g} ms")
    _summary(_pass(args.channels, args.ts, args.duration, args.repeats), args.channels)
    if args.load:
        burners = [mp.Process(target=_burn, daemon=True) for _ in range(args.load)]
        for b in burners:
            b.start()
        try:
            print(f"beside {args.load} CPU-bound processes:")
            _summary(_pass(args.channels, args.ts, args.duration, args.repeats),
                     args.channels)
        finally:
            for b in burners:
                b.terminate()


if __name__ == "__main__":
    main()
