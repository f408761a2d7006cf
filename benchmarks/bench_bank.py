"""A bank of N controllers against one PFCDOB.step, and the virtual hand per sample.

``ControllerBank.step`` of ``--channels`` PFC+DOB channels (one compiled call) and
one ``PFCDOB.step``, timed alternately in one process, best of ``--repeats`` blocks
of ``--calls``; idle and beside ``--load`` CPU-bound processes. Also ``Hand.step``
of the same number of fingers against one ``BalloonFinger.step``. Prints the
per-call times and the ratios (the goal: the bank of 16 at most 3x one step).

    python benchmarks/bench_bank.py [--channels 16] [--repeats 7] [--calls 20000] [--load 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from collections.abc import Callable

import numpy as np

import pfcdob


def _burn() -> None:  # pragma: no cover - a load process
    while True:
        pass


def _per_call(f: Callable[[], object], calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        f()
    return (time.perf_counter() - t0) / calls


def _measure(n: int, repeats: int, calls: int) -> dict[str, float]:
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    one = pfcdob.PFCDOB(m, 0.002, 0.1, u_min=-0.4, u_max=0.18)
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, 0.002, 0.1, u_min=-0.4, u_max=0.18)
                                  for _ in range(n)])
    finger = pfcdob.BalloonFinger(seed=0)
    hand = pfcdob.Hand(n, seed=0)
    r, y, u = np.full(n, 1.0), np.full(n, 0.9), np.full(n, 0.02)
    cases = {"one PFCDOB.step": lambda: one.step(1.0, 0.9),
             f"ControllerBank.step, {n} channels": lambda: bank.step(r, y),
             "one BalloonFinger.step": lambda: finger.step(0.02),
             f"Hand.step, {n} fingers": lambda: hand.step(u)}
    best = {k: float("inf") for k in cases}
    for f in cases.values():
        _per_call(f, 10)  # compile or load
    for _ in range(repeats):  # alternated: each sees the same machine
        for k, f in cases.items():
            best[k] = min(best[k], _per_call(f, calls))
            finger.reset()
            hand.reset()
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--load", type=int, default=2)
    args = ap.parse_args()
    for label, load in (("idle", 0), (f"beside {args.load} busy processes", args.load)):
        procs = [mp.Process(target=_burn, daemon=True) for _ in range(load)]
        for p in procs:
            p.start()
        try:
            best = _measure(args.channels, args.repeats, args.calls)
        finally:
            for p in procs:
                p.terminate()
        k = list(best)
        print(f"{label}: " + ", ".join(f"{name} {v * 1e6:.2f} us" for name, v in best.items()))
        print(f"  bank / one step {best[k[1]] / best[k[0]]:.2f}x "
              f"(a loop of {args.channels} steps: {args.channels}x); "
              f"hand / one finger {best[k[3]] / best[k[2]]:.2f}x")


if __name__ == "__main__":
    main()
