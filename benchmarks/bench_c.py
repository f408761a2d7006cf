"""Per-step cost of the exported C controller beside ``PFCDOB.step``, in one process.

Exports the reproduction's design (the FOPDT the virtual finger's step test
identifies, ``pfcdob.sweep.nominal_model``; T_CLRT 0.1 s; DOB at 60 rad/s; the
virtual finger's input limits), compiles it on the host
with the checked flags (``-std=c99 -O2 ...``), and times a tight loop of
``pfcdob_step`` in C (one ctypes call runs all the steps) against
``PFCDOB.step`` called from Python on the same measurements, the two
alternated batch by batch so that both see the same machine load. Prints ns
per step (medians), the ratio, the flop count of the step and, when arm-none-eabi-gcc is
installed, the controller's flash/RAM/stack on a Cortex-M4F.

The controller scheduled over the finger's staircase map is timed the same way.

    python benchmarks/bench_c.py [--repeats 15] [--steps 1000000] [--calls 20000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import pfcdob
from pfcdob.hw import c_export as ce

TS = 0.002


def model() -> pfcdob.FOPDT:
    """The model the reproduction identifies on the virtual finger."""
    from pfcdob.sweep import nominal_model

    return pfcdob.FOPDT(*nominal_model(TS)).rounded(TS)


def finger_map() -> pfcdob.ModelMap:
    """The map of the nominal finger's staircase (as ``identify --staircase`` gets it)."""
    from pfcdob.paper.config import ExperimentConfig
    from pfcdob.paper.experiments import STAIRCASE_HOLD, STAIRCASE_LEVELS

    d = pfcdob.staircase_test(ExperimentConfig().make_plant(), STAIRCASE_LEVELS,
                              hold=STAIRCASE_HOLD)
    return pfcdob.identify_staircase(d.t, d.u, d.y).model_map()


def design(dob: bool = True, scheduled: bool = False) -> pfcdob.PFCDOB:
    f = pfcdob.BalloonFinger()
    return pfcdob.PFCDOB(finger_map() if scheduled else model(), TS, 0.1,
                         cutoff_hz=60.0 / (2.0 * math.pi), dob=dob, u_min=f.u_min,
                         u_max=f.u_max)


def interleaved(ctl: pfcdob.PFCDOB, h: ce.HostController, ys_list: list[float],
                steps: int, repeats: int) -> tuple[float, float]:
    """Median s/step of ``ctl.step`` (Python loop) and of the C loop, batches alternated.

    Alternating the two in every repeat exposes both to the same machine load.
    """
    ys = np.resize(np.array(ys_list), steps).astype(h.dtype)
    sp = np.ones(steps, dtype=h.dtype)
    out = np.empty_like(ys)
    step = ctl.step
    tp, tc = [], []
    for _ in range(repeats):
        ctl.reset()
        t0 = time.perf_counter()
        for y in ys_list:
            step(1.0, y)
        tp.append((time.perf_counter() - t0) / len(ys_list))
        h.reset()
        t0 = time.perf_counter()
        h.run(sp, ys, out)
        tc.append((time.perf_counter() - t0) / steps)
    return statistics.median(tp), statistics.median(tc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--steps", type=int, default=1_000_000, help="steps per C loop")
    ap.add_argument("--calls", type=int, default=20000, help="PFCDOB.step calls per batch")
    args = ap.parse_args()

    ys_list = [0.5 + 0.001 * (i % 97) for i in range(args.calls)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, dob, sched in (("PFC+DOB", True, False), ("PFC", False, False),
                                  ("PFC+DOB scheduled", True, True)):
            ctl = design(dob, sched)
            for single in (False, True):
                real = "float" if single else "double"
                out = Path(tmp) / f"{label}-{real}"
                ce.export_c(ctl, out, single_precision=single)
                h = ce.HostController(ce.build_host_library(out))
                py, c = interleaved(ctl, h, ys_list, args.steps, args.repeats)
                flops = ce.render_c(ctl, single_precision=single).flops
                rows.append((f"{label}, C {real}", c, py, flops, out))
        m = model()
        print(f"design: FOPDT K={m.gain:.4g}, T={m.time_constant:.4g} s, L={m.delay:.4g} s "
              f"({m.delay_samples(TS)} samples); T_CLRT 0.1 s; DOB 60 rad/s; finger input "
              "limits; scheduled: over the nominal finger's staircase map, on the setpoint "
              "(1 N: inside the table, a search and an interpolation every step)")
        print(f"{'controller':28s} {'C ns/step':>10s} {'PFCDOB.step ns':>15s} {'x cheaper':>10s} "
              f"{'flops':>6s} {'Gflop/s':>8s}")
        for name, c, py, flops, _ in rows:
            print(f"{name:28s} {c * 1e9:10.2f} {py * 1e9:15.1f} {py / c:10.0f} {flops:6d} "
                  f"{flops / c * 1e-9:8.2f}")
        try:
            print("\nCortex-M4F (arm-none-eabi-gcc -O2, -mfpu=fpv4-sp-d16 -mfloat-abi=hard), "
                  "bytes:")
            print(f"{'controller':28s} {'flash':>6s} {'state':>6s} {'stack':>6s}")
            for name, *_, out in rows:
                s = ce.target_size(out, Path(tmp) / "size" / out.name)
                print(f"{name:28s} {s['text'] + s['data']:6d} {s['state']:6d} {s['stack']:6d}")
            print("(double on the M4F is software floating point: add libgcc's double "
                  "routines, about 2 KB, to its flash)")
        except FileNotFoundError as exc:
            print(f"  skipped: {exc}")


if __name__ == "__main__":
    main()
