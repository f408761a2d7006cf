"""Smoke tests of tools/studies: each study runs and prints its table (tools/studies/README.md)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STUDIES = REPO / "tools" / "studies"


def _run(*args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.mark.parametrize("args, expect", [
    # one dead time of the coarse grid: its three rows, no other dead time's
    (("o3_dob_boundary.py", "--quick", "--dead-times", "0.044"),
     ["| model dead time |", "| 44 ms | gain k |", "| 44 ms | extra dead time |",
      "| 44 ms | time constant c |"]),
    (("slow_plant.py",), ["| gain k | time constant c |"]),
    # the two fastest frequencies only (the slowest runs are the longest)
    (("o4_sinusoids.py", "--frequencies", "0.7,1"), ["O4 met on", "sinusoids, O4 met"]),
])
def test_study_runs_and_prints_its_table(args, expect):
    out = _run(str(STUDIES / args[0]), *args[1:])
    for text in expect:
        assert text in out, out[:2000]
    if args[0] == "o3_dob_boundary.py":
        assert out.count("| 44 ms |") == 3 and "| 10 ms |" not in out


def test_readme_lists_every_study_and_no_missing_one():
    readme = (STUDIES / "README.md").read_text()
    kept = sorted(p.name for p in STUDIES.glob("*.py"))
    for name in kept:
        assert f"`{name}`" in readme
        assert f"tools/studies/{name}" in readme
