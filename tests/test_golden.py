"""Golden metrics of ``reproduce --quick``: a guard against unintended changes.

Regenerate with ``python tests/golden/make_golden.py`` after an intended change
(and say why in the commit).
"""

import importlib.util
import json
import math
from pathlib import Path

import pytest

HERE = Path(__file__).parent / "golden"


def _load_maker():
    spec = importlib.util.spec_from_file_location("make_golden", HERE / "make_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _compare(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _compare(a[k], b[k], f"{path}.{k}")
    elif a is None or b is None:
        assert a is None and b is None, path
    elif "settling" in path or "rise" in path:
        assert a == pytest.approx(b, abs=0.011), path  # a few samples of 2 ms
    else:
        assert math.isclose(a, b, rel_tol=1e-3, abs_tol=1e-4), (path, a, b)


@pytest.mark.slow
def test_reproduce_quick_matches_golden_metrics():
    expected = json.loads((HERE / "reproduce_quick.json").read_text())
    _compare(_load_maker().golden(), expected)
