"""The measured figures in README.md and docs/ are the output of tools/docs_figures.py."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_generated_figure_blocks_are_up_to_date():
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "docs_figures.py"), "--check"],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr + proc.stdout


def test_every_block_is_filled_and_known():
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import docs_figures
    finally:
        sys.path.pop(0)
    names = set()
    for rel in docs_figures.FILES:
        for m in docs_figures.BLOCK.finditer((ROOT / rel).read_text(encoding="utf-8")):
            assert m.group(3).strip(), f"{rel}: empty figures block {m.group(2)}"
            names.add(m.group(2))
    assert names == set(docs_figures.GENERATORS)  # every generator is used, none unknown
