"""Start-up time: ``import pfcdob``, ``pfcdob --help`` and the first paced sample of
``pfcdob run``, side by side with ``python -c "import numpy"`` in the same run.

Run: ``PYTHONPATH=src python benchmarks/bench_startup.py [--repeat 7] [--cold]``. Each
figure is the median wall time of fresh processes (the numba cache warmed first). The
run's figure is its own report's ``startup_s``: launch (the process start, from /proc)
to the first paced sample, with the default empty-loop baseline and without it.

``--cold`` measures the first run on a fresh install against the second, with an
empty ``NUMBA_CACHE_DIR`` (nothing compiled): ``pfcdob reproduce`` with no kernel
compiled, then ``python -m pfcdob._warmup`` (what ``make venv`` runs after
installing) into another empty cache directory followed by the first and the second
``pfcdob reproduce``; it prints the three times and the ratios to the second.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = "import sys; from pfcdob.cli import main; sys.exit(main())"


def wall(args: list[str], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_startup(model: Path, tmp: Path, repeat: int, baseline: bool) -> float:
    vals = []
    for i in range(repeat):
        rep = tmp / f"rep{i}.json"
        cmd = [sys.executable, "-c", CLI, "run", "--model", str(model), "--plant", "virtual",
               "--duration", "0.2", "--log", str(tmp / f"run{i}-{baseline}.csv"), "--overwrite",
               "--report", str(rep), "--quiet"]
        if not baseline:
            cmd.append("--no-baseline")
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        vals.append(json.loads(rep.read_text())["startup_s"])
    return statistics.median(vals)


def _timed(cmd: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env=env)
    return time.perf_counter() - t0


def cold(quick: bool) -> None:
    """First reproduce on an empty numba cache, with and without the install-time warm-up."""
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rep = [sys.executable, "-c", CLI, "reproduce", "--overwrite",
               *(["--quick"] if quick else [])]

        def env(cache: str) -> dict[str, str]:
            return {**os.environ, "NUMBA_CACHE_DIR": str(tmp / cache), "MPLBACKEND": "Agg"}

        no_warm = _timed([*rep, "--out", str(tmp / "a")], env("empty"))
        warm = _timed([sys.executable, "-m", "pfcdob._warmup"], env("installed"))
        first = _timed([*rep, "--out", str(tmp / "b")], env("installed"))
        second = _timed([*rep, "--out", str(tmp / "b")], env("installed"))
    what = "pfcdob reproduce" + (" --quick" if quick else "")
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores; {what}, empty "
          "NUMBA_CACHE_DIR")
    print(f"{'':52s} {'wall s':>8s} {'x second':>9s}")
    for name, t in (("first run, no kernel compiled", no_warm),
                    ("python -m pfcdob._warmup (make venv, install time)", warm),
                    ("first run after the install-time warm-up", first),
                    ("second run", second)):
        print(f"{name:52s} {t:8.2f} {t / second:9.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--cold", action="store_true", help="first run vs second, empty cache")
    ap.add_argument("--quick", action="store_true", help="--cold with reproduce --quick")
    a = ap.parse_args()
    if a.cold:
        cold(a.quick)
        return
    n = a.repeat
    import pfcdob
    from pfcdob.modelio import save_model

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        model = tmp / "M.toml"
        save_model(model, pfcdob.FOPDT(30.0, 0.15, 0.02))
        run_startup(model, tmp, 1, False)  # warm the numba cache
        base = wall(["-c", "import numpy"], n)
        rows = [
            ('python -c "import numpy"', base),
            ('python -c "import pfcdob"', wall(["-c", "import pfcdob"], n)),
            ("pfcdob --help", wall(["-c", CLI, "--help"], n)),
            ("import pfcdob; PFCDOB + BalloonFinger built",
             wall(["-c", "import pfcdob; pfcdob.PFCDOB(pfcdob.FOPDT(30, .15, .02), 0.002, 0.1)"
                   ".step(0.0, 0.0); pfcdob.BalloonFinger().step(0.0)"], n)),
        ]
        first = [("pfcdob run --plant virtual: first paced sample (--no-baseline)",
                  run_startup(model, tmp, n, False)),
                 ("pfcdob run --plant virtual: first paced sample (with baseline)",
                  run_startup(model, tmp, n, True))]
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores, median of {n} processes")
    print(f"{'':62s} {'wall s':>8s} {'x numpy':>8s}")
    for name, t in rows + first:
        print(f"{name:62s} {t:8.3f} {t / base:8.1f}")


if __name__ == "__main__":
    main()
