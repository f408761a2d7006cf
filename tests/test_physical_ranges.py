"""Values outside their physical range are refused where they enter, in their own terms
(the value, its unit, the range that works), never by an overflow deep inside: through
the Python API, a model file, the CLI's flags. (The studio's JSON: tests/test_studio.py.)
The checks live in one place each: FOPDT (the gain), the discretisation (the time
constant against the sample time), the delay line (the delay), PFC (the horizon)."""

from __future__ import annotations

import pytest

import pfcdob
from pfcdob.cli import main
from pfcdob.modelio import save_model

# (model or controller arguments, the message's words)
CASES = [
    (dict(gain=1e308), "gain 1e+308 (output units per input unit"),
    (dict(gain=-1e308), "gain -1e+308"),
    (dict(gain=1e-308), "is outside [1e-09, 1e+09] in magnitude"),
    (dict(time_constant=1e-300), "time constant 1e-300 s is below the sample time's resolution"),
    (dict(delay=1e300), "delay 1e+300 s is 5e+302 samples"),
    (dict(tclrt=1e308), "the prediction horizon is inf samples"),
    (dict(tclrt=1e5), "the prediction horizon is 5e+07 samples"),
]


def _build(kw):
    m = dict(gain=52.8, time_constant=0.385, delay=0.068)
    m.update({k: v for k, v in kw.items() if k in m})
    return pfcdob.PFCDOB(pfcdob.FOPDT(**m), 0.002, kw.get("tclrt", 0.1))


@pytest.mark.parametrize("kw, words", CASES, ids=[str(k) for k, _ in CASES])
def test_the_api_refuses_in_the_value_terms(kw, words):
    with pytest.raises(ValueError, match=None) as e:
        _build(kw)
    assert words in str(e.value) and "\n" not in str(e.value)
    assert len(str(e.value)) < 300  # no 300-digit integer in the message


@pytest.mark.parametrize("kw, words", CASES, ids=[str(k) for k, _ in CASES])
def test_the_cli_refuses_a_model_file_or_flag_in_the_value_terms(tmp_path, capsys, kw, words):
    model = {k: kw.get(k, v) for k, v in (("gain", 52.8), ("time_constant", 0.385),
                                         ("delay", 0.068))}
    path = tmp_path / "m.toml"
    if "tclrt" in kw:
        save_model(path, pfcdob.FOPDT(**model))
    else:  # a file written by hand (save_model refuses the value itself)
        path.write_text('format = "pfcdob-model"\nversion = 1\n[model]\ntype = "FOPDT"\n'
                        + "".join(f"{k} = {v!r}\n" for k, v in model.items()))
    rc = main(["export-c", "--model", str(path), "--tclrt", repr(kw.get("tclrt", 0.1)),
               "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and "\n" not in err and "Traceback" not in err, err
    assert not (tmp_path / "c").exists()
