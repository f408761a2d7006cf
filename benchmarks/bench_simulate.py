"""``simulate()`` per sample: the compiled closed loop against the Python loop, side by side.

A plain PFCDOB on the virtual finger runs in one compiled loop (pfcdob._fused); the same
call with a ``callback`` takes the Python loop (the controller's and the finger's
``step`` each sample). Both are timed alternately in one process, best of ``--repeats``,
idle and beside ``--load`` CPU-bound processes, and the ratio printed.

    python benchmarks/bench_simulate.py [--repeats 7] [--seconds 20] [--load 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import pfcdob


def _burn() -> None:  # pragma: no cover - a load process
    while True:
        pass


def _per_sample(fused: bool, seconds: float, repeats: int) -> float:
    f = pfcdob.BalloonFinger(seed=0)
    c = pfcdob.PFCDOB(pfcdob.FOPDT(52.8, 0.385, 0.068), 0.002, 0.1, cutoff_hz=4.0,
                      u_min=f.u_min, u_max=f.u_max)
    kw = {} if fused else {"callback": lambda k: None}
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        pfcdob.simulate(c, f, pfcdob.Step(2.0), seconds, **kw)
        best = min(best, time.perf_counter() - t0)
    return best / round(seconds / 0.002)


def _table(seconds: float, repeats: int) -> tuple[float, float]:
    fused = python = float("inf")
    for _ in range(repeats):  # alternated: both see the same machine
        fused = min(fused, _per_sample(True, seconds, 1))
        python = min(python, _per_sample(False, seconds, 1))
    return fused, python


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--load", type=int, default=2)
    args = ap.parse_args()
    _per_sample(True, 0.1, 1)  # compile or load the kernels first
    for label, load in (("idle", 0), (f"beside {args.load} busy processes", args.load)):
        procs = [mp.Process(target=_burn, daemon=True) for _ in range(load)]
        for p in procs:
            p.start()
        try:
            fused, python = _table(args.seconds, args.repeats)
        finally:
            for p in procs:
                p.terminate()
        print(f"{label}: compiled loop {fused * 1e6:.2f} us/sample, Python loop "
              f"{python * 1e6:.2f} us/sample, {python / fused:.1f}x")


if __name__ == "__main__":
    main()
