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

``--bytecode`` measures what compiling the modules to bytecode at install saves (``make
venv`` does: uv's ``--compile-bytecode``, and ``compileall`` for the package's own
modules): a few commands as fresh processes, alternating, as installed and as an install
that was not compiled, where ``PYTHONDONTWRITEBYTECODE`` is set (``PYTHONPYCACHEPREFIX``
a directory holding the standard library's bytecode alone: every other module compiled
from source in every process); median wall and CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def bytecode(repeat: int) -> None:
    """The same commands with the install's bytecode and with none, alternating."""
    import pfcdob
    from pfcdob.modelio import save_model

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        model = tmp / "M.toml"
        save_model(model, pfcdob.FOPDT(30.0, 0.15, 0.02))
        cmds = {
            "import pfcdob; PFCDOB + BalloonFinger built":
                ["-c", "import pfcdob; pfcdob.PFCDOB(pfcdob.FOPDT(30, .15, .02), 0.002, 0.1)"
                       ".step(0.0, 0.0); pfcdob.BalloonFinger().step(0.0)"],
            "pfcdob run --plant virtual --duration 0.2 --no-baseline":
                ["-c", CLI, "run", "--model", str(model), "--plant", "virtual", "--duration",
                 "0.2", "--no-baseline", "--log", str(tmp / "r.csv"), "--overwrite", "--quiet"],
            "pfcdob analyze --model M --tclrt 0.1":
                ["-c", CLI, "analyze", "--model", str(model), "--tclrt", "0.1", "--out",
                 str(tmp / "a"), "--overwrite"],
        }
        with_env = {**os.environ, "MPLBACKEND": "Agg"}
        none_env = {**with_env, "PYTHONDONTWRITEBYTECODE": "1",
                    "PYTHONPYCACHEPREFIX": str(tmp / "none")}
        import sysconfig

        subprocess.run([sys.executable, "-m", "compileall", "-q", "-j", "0", "-x",
                        r"[/\\](test|tests|idlelib|lib2to3|site-packages)[/\\]",
                        sysconfig.get_path("stdlib")], env=none_env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rows = []
        for name, args in cmds.items():
            got: dict[str, list[tuple[float, float]]] = {"with": [], "none": []}
            subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL,
                           env=with_env)  # numba's cache warm
            for _ in range(repeat):
                for kind, env in (("with", with_env), ("none", none_env)):
                    c0, t0 = _cpu_children(), time.perf_counter()
                    subprocess.run([sys.executable, *args], check=True,
                                   stdout=subprocess.DEVNULL, env=env)
                    got[kind].append((time.perf_counter() - t0, _cpu_children() - c0))
            med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v))
                   for k, v in got.items()}
            rows.append((name, med))
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores, median of {repeat} "
          "processes each, alternating")
    print(f"{'':56s} {'bytecode':>16s} {'none':>16s} {'saved':>14s}")
    print(f"{'':56s} {'wall s':>8s}{'cpu s':>8s} {'wall s':>8s}{'cpu s':>8s} "
          f"{'wall s':>7s}{'cpu s':>7s}")
    for name, med in rows:
        (ww, wc), (nw, nc) = med["with"], med["none"]
        print(f"{name:56s} {ww:8.2f}{wc:8.2f} {nw:8.2f}{nc:8.2f} {nw - ww:7.2f}{nc - wc:7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--cold", action="store_true", help="first run vs second, empty cache")
    ap.add_argument("--quick", action="store_true", help="--cold with reproduce --quick")
    ap.add_argument("--bytecode", action="store_true",
                    help="the install's bytecode against none, side by side")
    a = ap.parse_args()
    if a.bytecode:
        bytecode(a.repeat)
        return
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
