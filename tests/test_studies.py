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
    (("o3_dob_boundary.py", "--quick"), "| model dead time |"),
    (("slow_plant.py",), "| gain k | time constant c |"),
    (("o4_sinusoids.py",), "O4 met on"),
])
@pytest.mark.slow
def test_study_runs_and_prints_its_table(args, expect):
    out = _run(str(STUDIES / args[0]), *args[1:])
    assert expect in out, out[:2000]


def test_readme_lists_every_study_and_no_missing_one():
    readme = (STUDIES / "README.md").read_text()
    kept = sorted(p.name for p in STUDIES.glob("*.py"))
    for name in kept:
        assert f"`{name}`" in readme
        assert f"tools/studies/{name}" in readme
