"""The measured figures in README.md and docs/ are the output of tools/docs_figures.py."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


#: the generators, in groups that share one computation (one tune, one reproduction), so
#: that the checks run in parallel without computing anything twice
GROUPS = [("tune_readme", "tune_doc", "tune_plant_time"), ("finger_o3", "finger_dob"),
          ("margins_worked",),
          ("small_signal_gain",), ("input_linearization",), ("analysis_margins",),
          ("embedded_sizes", "readme_c_size", "embedded_instructions"), ("dob_amplifies",),
          ("identification_transient",),
          ("identification_residuals",), ("strict_amplitude",), ("finger_table",),
          ("supply_table", "hand_coupling")]


def _tool():
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import docs_figures
    finally:
        sys.path.pop(0)
    return docs_figures


def _generators() -> dict:
    return _tool().GENERATORS


@pytest.mark.slow
@pytest.mark.parametrize("names", GROUPS, ids=[g[0] for g in GROUPS])
def test_generated_figure_blocks_are_up_to_date(names, capsys):
    # in this process (the tool's own start-up, numpy to numba's kernels, is the worker's):
    # pfcdob's RuntimeWarnings warn as they do when the tool runs alone, not fail
    with warnings.catch_warnings():
        warnings.simplefilter("default", RuntimeWarning)
        rc = _tool().main(["--check", "--only", ",".join(names)])
    out, err = capsys.readouterr()
    assert rc == 0, err + out
    assert out.strip() == "stale: none", out


def test_the_groups_cover_every_generator_once():
    flat = [n for g in GROUPS for n in g]
    assert sorted(flat) == sorted(_generators()) and len(flat) == len(set(flat))


def test_every_block_is_filled_and_known():
    docs_figures = _tool()
    names = set()
    for rel in docs_figures.FILES:
        for m in docs_figures.BLOCK.finditer((ROOT / rel).read_text(encoding="utf-8")):
            assert m.group(3).strip(), f"{rel}: empty figures block {m.group(2)}"
            names.add(m.group(2))
    assert names == set(docs_figures.GENERATORS)  # every generator is used, none unknown
