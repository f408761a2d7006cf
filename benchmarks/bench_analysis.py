"""Loop analysis against a simulation of the same loop, side by side in one run.

``analysis.loop(ctl, model)`` for PFC+DOB on the finger's model (K 52.82 N/MPa,
T 0.3852 s, L 0.068 s, ts 2 ms, T_CLRT 0.1 s, the paper's 60 rad/s Q) against one
``simulate`` of the same loop for 10 s (5000 samples) on that model as an LTI plant.
The goal: the analysis at most 2x the simulation. Each figure is the median of
``--repeat`` calls; ``--load N`` starts N CPU-bound processes beside the measurement.

    python benchmarks/bench_analysis.py [--repeat 7] [--load 2]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

import pfcdob
from pfcdob import analysis

MODEL = pfcdob.FOPDT(52.82, 0.3852, 0.068)
TS = 0.002


def _median(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes beside it")
    args = ap.parse_args()
    ctl = pfcdob.PFCDOB(MODEL, TS, 0.1, u_min=-0.4, u_max=0.2)
    plant = pfcdob.LTIPlant(MODEL, TS)
    load = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.load)]
    try:
        analysis.loop(ctl, MODEL)  # warm: imports, numba
        pfcdob.simulate(ctl, plant, pfcdob.Step(2.0), duration=10.0)
        t_an = _median(lambda: analysis.loop(ctl, MODEL), args.repeat)
        t_sim = _median(lambda: pfcdob.simulate(ctl, plant, pfcdob.Step(2.0), duration=10.0),
                        args.repeat)
    finally:
        for p in load:
            p.kill()
            p.wait()
    res = analysis.loop(ctl, MODEL)
    print(f"analysis.loop(PFC+DOB, finger model), 4000 frequencies: {1e3 * t_an:.1f} ms")
    print(f"simulate 10 s (5000 samples), same loop:               {1e3 * t_sim:.1f} ms")
    print(f"ratio analysis / simulate: {t_an / t_sim:.2f} (goal <= 2)"
          f"{'' if not args.load else f'  [{args.load} CPU-bound processes beside it]'}")
    print(f"(margins: GM {res.gain_margin_db:.2f} dB, PM {res.phase_margin_deg:.1f} deg, "
          f"Ms {res.ms:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
