"""PFC and PFC+DOB vs a linear MPC (OSQP) on the same plant: per-step cost and tracking.

The MPC (``pfcdob.MPCController``: horizon 50, input limits, warm start, dead
time by state augmentation) and the PFC designs use the same model,
identified on the virtual finger by the paper's step test. All run on the
virtual finger for the same references (2 N step; 2 +- 1 N sinusoid at 0.5 Hz)
with the same noise seed. Per-step cost is the median over repeats of the
controller's ``step`` alone, measured side by side in one process.

    python benchmarks/bench_mpc.py [--repeats 7] [--calls 2000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import pfcdob
from pfcdob.mpc import MPCController
from pfcdob.sweep import nominal_model

TS = 0.002


def per_call(ctl, ys, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        ctl.reset()
        t0 = time.perf_counter()
        for y in ys:
            ctl.step(2.0, y)
        times.append((time.perf_counter() - t0) / len(ys))
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    K, T, L = nominal_model(TS)
    model = pfcdob.FOPDT(K, T, L)
    finger = pfcdob.BalloonFinger(seed=0)
    lim = {"u_min": finger.u_min, "u_max": finger.u_max}
    ctls = {
        "PFC": pfcdob.PFCDOB(model, TS, 0.1, dob=False, **lim),
        "PFC+DOB": pfcdob.PFCDOB(model, TS, 0.1, **lim),
        "MPC (OSQP, N=50)": MPCController(model, TS, horizon=50, **lim),
    }
    ys = [0.5 + 0.001 * (i % 97) for i in range(args.calls)]
    cost = {name: per_call(c, ys, args.repeats) for name, c in ctls.items()}
    print(f"identified model: K={K:.4g} N/MPa, T={T:.4g} s, L={L:.4g} s; virtual finger, seed 0")
    print(f"{'controller':18s} {'us/step':>9s} {'x MPC':>8s} {'settle[s]':>10s} "
          f"{'overshoot%':>11s} {'IAE':>7s} {'sin max':>8s} {'sin RMS':>8s}")
    mpc = cost["MPC (OSQP, N=50)"]
    sine = pfcdob.Sinusoid(2.0, 1.0, 0.5)
    for name, c in ctls.items():
        st = pfcdob.simulate(c, finger, pfcdob.Step(2.0), 5.0).metrics("step")
        tr = pfcdob.simulate(c, finger, sine, 8.0).metrics("tracking", skip=2.0)
        # a ratio is only worth printing for a controller that controls
        if not (math.isfinite(st["settling_time"]) and tr["rms_error"] < 0.5 * sine.amplitude):
            raise SystemExit(f"{name} does not track (settling {st['settling_time']:.3g} s, "
                             f"sinusoid RMS error {tr['rms_error']:.3g} N): no cost ratio")
        print(f"{name:18s} {cost[name] * 1e6:9.2f} {cost[name] / mpc:8.4f} "
              f"{st['settling_time']:10.3f} {st['overshoot_pct']:11.1f} {st['iae']:7.3f} "
              f"{tr['max_error']:8.3f} {tr['rms_error']:8.3f}")
    print(f"MPC / PFC+DOB per-step cost: {mpc / cost['PFC+DOB']:.0f} x "
          f"(target >= 100 x)")


if __name__ == "__main__":
    main()
