"""Tests of the design file (pfcdob.modelio.Design, save_design, load_design).

The model file itself is tested with ``pfcdob identify`` in test_cli_identify.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pfcdob
from pfcdob.modelio import (
    Design,
    ModelFileError,
    dumps_design,
    load_design,
    load_model,
    save_design,
    save_model,
)

MODEL = pfcdob.FOPDT(38.0, 0.42, 0.044)
FULL = Design(MODEL, ts=0.002, tclrt=0.1, dob=True, cutoff_hz=60.0 / (2.0 * math.pi),
              u_min=-0.3963605794764134, u_max=0.20363942052358658, rate_limit=2.0)


@pytest.mark.parametrize("design", [
    FULL,
    Design(MODEL),
    Design(MODEL, dob=False, u_max=0.2),
    Design(pfcdob.FOPDT(1e-3, 12.5, 0.0), ts=0.01, tclrt=3.0, rate_limit=0.5),
])
def test_round_trip_is_exact(tmp_path, design):
    save_design(tmp_path / "d.toml", design)
    assert load_design(tmp_path / "d.toml") == design


def test_controller_is_the_direct_design():
    ctl = FULL.controller()
    ref = pfcdob.PFCDOB(MODEL, 0.002, 0.1, cutoff_hz=FULL.cutoff_hz, u_min=FULL.u_min,
                        u_max=FULL.u_max, rate_limit=2.0)
    assert (ctl.u_min, ctl.u_max, ctl.rate_limit, ctl.delay_samples) == \
        (ref.u_min, ref.u_max, ref.rate_limit, 22)
    assert ctl.pfc.gains.k0 == ref.pfc.gains.k0 and ctl.dob is not None
    ys = np.linspace(0.0, 2.0, 200)
    assert [ctl.step(1.0, y) for y in ys] == [ref.step(1.0, y) for y in ys]
    assert Design(MODEL, dob=False).controller().dob is None


def test_text_is_documented_and_small():
    text = dumps_design(FULL)
    assert text.splitlines()[1:3] == ['format = "pfcdob-design"', "version = 1"]
    for table in ("[model]", "[design]", "[limits]"):
        assert table in text
    assert "[limits]" not in dumps_design(Design(MODEL))  # no limits: no table


def _write(tmp_path, text):
    p = tmp_path / "d.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("ts = 0.002  # s\n", ""), "design.ts: missing"),
    (lambda s: s.replace("ts = 0.002", "ts = -0.002"), "design.ts: must be > 0"),
    (lambda s: s.replace("tclrt = 0.1", "tclrt = inf"), "design.tclrt: must be finite"),
    (lambda s: s.replace("tclrt = 0.1", 'tclrt = "fast"'), "design.tclrt: must be a number"),
    (lambda s: s.replace("dob = true", "dob = 1"), "design.dob: must be true or false"),
    (lambda s: s.replace("cutoff_hz = 9.549296585513721  # Hz\n", ""),
     "design.cutoff_hz: missing"),
    (lambda s: s.replace("cutoff_hz = 9.549296585513721", "cutoff_hz = 0.0"),
     "design.cutoff_hz: must be > 0"),
    (lambda s: s.replace("u_min = -0.3963605794764134", "u_min = nan"),
     "limits.u_min: must be finite"),
    (lambda s: s.replace("u_min = -0.3963605794764134", "u_min = 0.5"),
     "limits.u_min: must be <= limits.u_max"),
    (lambda s: s.replace("rate_limit = 2.0", "rate_limit = 0.0"), "limits.rate_limit: must be > 0"),
    (lambda s: s.replace("rate_limit", "rate"), "limits.rate: unknown field"),
    (lambda s: s.replace("[design]", "[pfc]"), "pfc: unknown field"),
    (lambda s: s.replace("delay = 0.044", "delay = -1.0"), "model.delay: must be >= 0"),
    (lambda s: s.replace("gain = 38.0\n", "gain = 38.0\nfoo = 1\n"), "model.foo: unknown"),
    (lambda s: s.replace("pfcdob-design", "pfcdob-model"), "format: expected 'pfcdob-design'"),
    (lambda s: s.replace("version = 1", "version = 2"), "version: expected 1"),
    (lambda s: s.replace("[model]", "[model"), "not valid TOML"),
])
def test_bad_fields_name_the_field(tmp_path, edit, message):
    text = dumps_design(FULL)
    edited = edit(text)
    assert edited != text
    with pytest.raises(ModelFileError, match=message.replace("(", r"\(")):
        load_design(_write(tmp_path, edited))


def test_cutoff_optional_without_dob_and_limits_optional(tmp_path):
    text = dumps_design(Design(MODEL, dob=False))
    d = load_design(_write(tmp_path, text.replace("cutoff_hz = 60.0  # Hz\n", "")))
    assert d.dob is False and (d.u_min, d.u_max, d.rate_limit) == (None, None, None)
    ctl = d.controller()
    assert math.isinf(ctl.u_min) and math.isinf(ctl.rate_limit)


def test_missing_file_and_model_file_are_errors(tmp_path):
    with pytest.raises(ModelFileError, match="no such design file"):
        load_design(tmp_path / "none.toml")
    save_model(tmp_path / "m.toml", MODEL)
    with pytest.raises(ModelFileError, match="format"):
        load_design(tmp_path / "m.toml")
    save_design(tmp_path / "d.toml", FULL)
    with pytest.raises(ModelFileError, match="format"):
        load_model(tmp_path / "d.toml")


@pytest.mark.parametrize("fmt", ["pfcdob-model-1", "pfcdob-design", None])
def test_a_reader_of_models_or_maps_names_both_formats(tmp_path, fmt):
    """``load_model_map`` takes a model file too: a wrong format names both."""
    from pfcdob.modelio import load_model_map

    save_model(tmp_path / "m.toml", MODEL)
    text = (tmp_path / "m.toml").read_text()
    head = "" if fmt is None else f'format = "{fmt}"'
    (tmp_path / "m.toml").write_text(text.replace('format = "pfcdob-model"', head))
    with pytest.raises(ModelFileError, match=r"^format: expected 'pfcdob-model' or "
                       r"'pfcdob-model-map', got " + repr(fmt) + "$"):
        load_model_map(tmp_path / "m.toml")


@pytest.mark.parametrize("kw, message", [
    (dict(ts=0.0), "ts must be > 0"),
    (dict(tclrt=math.nan), "tclrt must be finite"),
    (dict(cutoff_hz=-1.0), "cutoff_hz must be > 0"),
    (dict(u_min=1.0, u_max=0.0), "u_min"),
    (dict(u_max=math.inf), "u_max must be finite"),
    (dict(rate_limit=0.0), "rate_limit must be > 0"),
    (dict(dob="yes"), "dob must be True or False"),
])
def test_design_validates_its_fields(kw, message):
    with pytest.raises(ValueError, match=message):
        Design(MODEL, **kw)
    with pytest.raises(TypeError, match="FOPDT"):
        Design("model.toml")  # type: ignore[arg-type]
