"""Does the live status line disturb the paced loop? Misses with and without it, side by side.

Runs the paced PFC+DOB loop against the virtual finger for ``--duration`` s,
alternately without and with the status line (``run_realtime(status=...)``,
written to a null device every 0.25 s from its own thread, as ``pfcdob run``
does), ``--repeats`` times each, and prints the deadline misses and the
compute p99 of each run and the medians.

    python benchmarks/bench_status.py [--duration 5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics

import pfcdob
from pfcdob.hw import runner as rt
from pfcdob.hw.backends import VirtualBackend

TS = 0.002


def one(duration: float, with_status: bool) -> tuple[int, float]:
    f = pfcdob.BalloonFinger(seed=0)
    ctl = pfcdob.PFCDOB(pfcdob.FOPDT(52.8, 0.385, 0.068), TS, 0.1, cutoff_hz=3.0,
                        u_min=f.u_min, u_max=f.u_max)
    cfg = rt.RunConfig(ts=TS, duration=duration, u_min=f.u_min, u_max=f.u_max)
    with open(os.devnull, "w") as null:
        def show(t, r, y, u, e, misses, held):
            null.write(f"\rt {t:7.2f} r {r:.3f} y {y:.3f} u {u:+.4f} e {e:+.3f} "
                       f"misses {misses} held {held}")
            null.flush()

        res = rt.run_realtime(ctl, VirtualBackend(f), 2.0, cfg,
                              status=show if with_status else None)
    tm = res.report["timing"]
    return int(tm["deadline_misses"]), float(tm["compute_p99"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rows: dict[bool, list[tuple[int, float]]] = {False: [], True: []}
    for _ in range(args.repeats):
        for with_status in (False, True):
            rows[with_status].append(one(args.duration, with_status))
    n = int(round(args.duration / TS))
    print(f"paced loop, {n} samples per run, {args.repeats} runs each (alternated)")
    print(f"{'':16s}{'misses per run':>22s}{'compute p99 [us]':>22s}")
    for with_status in (False, True):
        m = [r[0] for r in rows[with_status]]
        c = [1e6 * r[1] for r in rows[with_status]]
        print(f"{'with status' if with_status else 'without':16s}"
              f"{' '.join(map(str, m)):>22s}{statistics.median(c):>22.1f}")
    a = statistics.median(r[0] for r in rows[False])
    b = statistics.median(r[0] for r in rows[True])
    print(f"median misses: without {a:g}, with {b:g} (difference {b - a:+g})")


if __name__ == "__main__":
    main()
