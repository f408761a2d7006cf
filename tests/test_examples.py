"""The examples run headless and save their figures."""

import importlib.util
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_identify_design_run(tmp_path):
    out = tmp_path / "fig.png"
    settling = _load("identify_design_run").main(str(out))
    assert out.stat().st_size > 10_000
    # on the nominal finger (the plant as at its step test, noise seed 1) both designs settle
    # on the 2 N step: PFC in 0.30 s, PFC+DOB with the paper's Q in 0.28 s
    assert set(settling) == {"PFC", "PFC+DOB"}
    assert 0.2 < settling["PFC"] < 0.5, settling
    assert 0.2 < settling["PFC+DOB"] < 0.5, settling
