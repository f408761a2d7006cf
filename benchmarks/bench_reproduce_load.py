"""``pfcdob reproduce`` on an idle machine and on a busy one, side by side in one run.

Run: ``PYTHONPATH=src python benchmarks/bench_reproduce_load.py [--burners 2] [--quick]``.

It runs ``pfcdob reproduce`` (warm numba cache: one unmeasured run first) alone, then
again beside ``--burners`` CPU-bound processes it starts itself (a lab PC with a browser
and MATLAB beside it), each as the CLI runs it (one BLAS thread unless the user set
one: docs/performance.md), then once more under load with ``OPENBLAS_NUM_THREADS`` set
to the core count (what a thread pool per process costs when the cores are taken).
It prints wall time and user + system CPU of the reproduce process (its children's
``rusage``) and the ratios to the idle run: the goals are user CPU under load at most
1.3x idle, wall at most 2.5x.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import time

CLI = "import sys; from pfcdob.cli import main; sys.exit(main())"


def _burn() -> None:  # pragma: no cover - a burner process
    x = 0
    while True:
        x = (x * 1103515245 + 12345) % 2147483648


def timed(args: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(wall, user + system CPU) of one child process, s."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", CLI, *args], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--burners", type=int, default=2, help="CPU-bound processes beside it")
    ap.add_argument("--quick", action="store_true", help="reproduce --quick")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        args = ["reproduce", "--out", os.path.join(d, "out"), "--overwrite"]
        if a.quick:
            args.append("--quick")
        env = {k: v for k, v in os.environ.items()
               if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        timed(args, env)  # warm: the numba cache, the file cache
        rows = [("idle", *timed(args, env))]
        burners = [mp.Process(target=_burn, daemon=True) for _ in range(a.burners)]
        for p in burners:
            p.start()
        try:
            time.sleep(0.5)
            rows.append((f"beside {a.burners} CPU-bound processes", *timed(args, env)))
            pool = {**env, "OPENBLAS_NUM_THREADS": str(os.cpu_count() or 1)}
            rows.append((f"the same, OPENBLAS_NUM_THREADS={os.cpu_count()}",
                         *timed(args, pool)))
        finally:
            for p in burners:
                p.terminate()
    idle_wall, idle_cpu = rows[0][1], rows[0][2]
    what = "pfcdob reproduce" + (" --quick" if a.quick else "")
    print(f"{what} on {os.cpu_count()} cores (warm numba cache)")
    print("| condition | wall [s] | user+sys CPU [s] | wall / idle | CPU / idle |")
    print("|---|---|---|---|---|")
    for name, w, c in rows:
        print(f"| {name} | {w:.1f} | {c:.1f} | {w / idle_wall:.2f} | {c / idle_cpu:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
