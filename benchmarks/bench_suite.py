"""Where the test suite's time goes: every test's CPU (its process and its children) and wall.

Runs ``pytest -n auto`` with a small plugin (this file, loaded by ``-p``) that records,
for each test, the CPU seconds of the worker (``RUSAGE_SELF``) and of the processes it
waited for (``RUSAGE_CHILDREN``: servers, CLI subprocesses, browsers, and the load
processes of the ``machine_load`` fixture), and its wall time; then prints the suite's
wall and CPU, the tests and the files that take the most.

    python benchmarks/bench_suite.py [--top 30] [pytest arguments ...]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

_OUT = os.environ.get("PFCDOB_SUITE_CPU")


def _cpu() -> tuple[float, float]:
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Each test's CPU and wall, appended to the run's record (the plugin's one hook)."""
    if not _OUT:
        yield
        return
    own, children = _cpu()
    t0 = time.perf_counter()
    yield
    own2, children2 = _cpu()
    with open(Path(_OUT) / f"{os.getpid()}.jsonl", "a") as f:
        f.write(json.dumps({"id": item.nodeid, "self": own2 - own,
                            "children": children2 - children,
                            "wall": time.perf_counter() - t0}) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--top", type=int, default=30)
    args, rest = ap.parse_known_args()
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "PFCDOB_SUITE_CPU": out, "MPLBACKEND": "Agg",
               "PYTHONPATH": os.pathsep.join(
                   p for p in (str(root / "benchmarks"), os.environ.get("PYTHONPATH")) if p)}
        t0 = time.perf_counter()
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-n", "auto",
                              "-p", "no:cacheprovider", "-p", "bench_suite", *rest],
                             cwd=root, env=env, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        rows = [json.loads(line) for p in Path(out).glob("*.jsonl") for line in open(p)]
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    print(f"pytest exit {rc}: {len(rows)} tests, wall {wall:.1f} s, CPU {cpu:.1f} s "
          f"({cpu / wall:.2f} cores busy on average)")
    rows.sort(key=lambda r: -(r["self"] + r["children"]))
    print(f"\nthe {args.top} tests of most CPU (s): total = own + children, wall")
    for r in rows[:args.top]:
        print(f"{r['self'] + r['children']:7.1f} = {r['self']:6.1f} + {r['children']:6.1f}, "
              f"wall {r['wall']:6.1f}  {r['id']}")
    files: collections.Counter[str] = collections.Counter()
    for r in rows:
        files[r["id"].split("::")[0]] += r["self"] + r["children"]
    print(f"\nthe {args.top} files of most CPU (s)")
    for name, v in files.most_common(args.top):
        print(f"{v:7.1f}  {name}")


if __name__ == "__main__":
    main()
