"""Every TOML reader, fed generated files: a value or its own one-line error, never
another exception (the model, design, model-map and model-bank files, the bench file,
reproduce's config). The files are built from each reader's own keys and sections with
values of every kind (numbers, non-finite ones, strings, booleans, arrays, tables), so
most examples get past the TOML parser and into the validation."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pfcdob.hw.bench import BenchFileError, load_bench
from pfcdob.modelio import (
    ModelFileError,
    load_design,
    load_model,
    load_model_bank,
    load_model_map,
)
from pfcdob.paper.config import load_config


def _float(f: float) -> str:
    return repr(f) if math.isfinite(f) else ("nan" if f != f else ("inf" if f > 0 else "-inf"))


VALUES = st.one_of(
    st.integers(-3, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(_float),
    st.sampled_from(['"pfcdob-model"', '"pfcdob-design"', '"pfcdob-model-map"',
                     '"pfcdob-model-bank"', '"virtual"', '"V"', '"setpoint"', "true", "[]",
                     "[1.0, 2.0]", '["scale", 2.0]', "{}", '""', "[[1]]", "1e309", "0"]))


def _documents(keys: list[str], sections: list[str]) -> st.SearchStrategy[str]:
    line = st.one_of(st.tuples(st.sampled_from(keys), VALUES).map(lambda kv: f"{kv[0]} = "
                                                                          f"{kv[1]}"),
                     st.sampled_from(sections))
    return st.lists(line, max_size=14).map("\n".join)


MODEL_KEYS = ["format", "version", "gain", "time_constant", "delay", "ts", "tclrt",
              "cutoff_hz", "dob", "u_min", "u_max", "forces", "schedule", "channel",
              "coupling", "peak", "time", "source", "model", "levels", "rate_limit", "x"]
MODEL_SECTIONS = ["[[channel]]", "[[channel.coupling]]", "[model]", "[source]", "[[levels]]",
                  "[design]"]
HEADS = st.sampled_from([f'format = "pfcdob-{k}"\nversion = 1\n'
                         for k in ("model", "design", "model-map", "model-bank")] + [""])
BENCH_KEYS = ["plant", "u_min", "u_max", "safe_command", "ts", "hold_samples", "unit",
              "scale", "offset", "x"]
CONFIG_KEYS = ["ts", "seed", "noise", "quick", "experiments", "observations", "population",
               "tclrt", "cutoff_hz", "dob", "pid", "n_basis", "coincidence", "preview",
               "steps", "step_duration", "sinusoid_offset", "sinusoid_amplitude",
               "sinusoid_frequency", "amplitude", "duration", "t_step", "gain",
               "time_constant", "delay", "p0", "noise_std", "x"]
CONFIG_SECTIONS = [f"[{s}]" for s in ("run", "controller", "references", "identification",
                                      "plant", "model", "experiment_plant", "x")]
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))


def _one_line(exc: Exception) -> None:
    assert str(exc).strip() and "\n" not in str(exc).strip(), repr(exc)


@FUZZ
@given(HEADS, _documents(MODEL_KEYS, MODEL_SECTIONS))
def test_the_model_files_readers_give_a_value_or_a_model_file_error(head, body):
    for load in (load_model, load_design, load_model_map, load_model_bank):
        _check(load, ModelFileError, head + body)


def _check(load, error, text: str) -> None:
    """``load`` of a file holding ``text``: a value, or ``error`` in one line."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.toml"
        path.write_text(text)
        try:
            load(path)
        except error as exc:
            _one_line(exc)


@FUZZ
@given(_documents(BENCH_KEYS, ["[sensor]", "[command]", "[plant]", "[x]"]))
def test_the_bench_file_reader_gives_a_bench_or_a_bench_file_error(text):
    _check(load_bench, BenchFileError, text)


@FUZZ
@given(_documents(CONFIG_KEYS, CONFIG_SECTIONS))
def test_the_config_reader_gives_a_config_or_a_value_error(text):
    """reproduce's --config: its documented error is ValueError (the CLI's one line)."""
    _check(load_config, ValueError, text)
