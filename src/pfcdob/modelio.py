"""Save and load an identified model, and a controller design, as small TOML files.

Format (version 1)::

    format = "pfcdob-model"
    version = 1

    [model]
    type = "FOPDT"
    gain = 39.67            # output per input unit (N/MPa for the finger)
    time_constant = 0.4005  # s
    delay = 0.0482          # s, continuous (rounded to samples at design time)

    [fit]                   # optional: the fit report
    residual_rms = 0.0109
    r2 = 0.9998
    ...

    [source]                # optional: free-form strings
    data = "step.csv"

A design file (format ``pfcdob-design``, version 1) holds the same
``[model]`` table and what a controller is designed with: the sample time,
T_CLRT, whether the DOB is used and its Q cutoff, and the plant-input limits
(see :class:`Design`)::

    format = "pfcdob-design"
    version = 1

    [model]                 # as in a model file
    type = "FOPDT"
    gain = 38.0
    time_constant = 0.42
    delay = 0.044

    [design]
    ts = 0.002              # s
    tclrt = 0.1             # s, T_CLRT
    dob = true
    cutoff_hz = 9.5493      # Hz, Q-filter cutoff (required when dob = true)

    [limits]                # optional, and so is each field: absent = no limit
    u_min = -0.396          # plant input units (MPa for the finger)
    u_max = 0.2036
    rate_limit = 2.0        # input units per s

A design scheduled over a model map holds the map's ``[[level]]`` tables (as
in a map file, below) instead of ``[model]``, and ``schedule = "setpoint"``
(or ``"measurement"``) in ``[design]``.

Written by a small hand-formatted writer (no extra dependency), read with the
standard library's ``tomllib``. :func:`load_model` and :func:`load_design`
validate every field and raise :class:`ModelFileError` naming the field (e.g.
``model.time_constant``, ``design.tclrt``); unknown fields are errors too.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pfcdob.dob import PAPER_CUTOFF_HZ
from pfcdob.models import FOPDT, ModelMap, check_finite, check_positive

if TYPE_CHECKING:
    from pfcdob.pfc_dob import PFCDOB

__all__ = [
    "BANK_FORMAT",
    "BANK_VERSION",
    "DESIGN_FORMAT",
    "DESIGN_VERSION",
    "FORMAT",
    "MAP_FORMAT",
    "MAP_VERSION",
    "VERSION",
    "Design",
    "ModelFileError",
    "dumps_design",
    "dumps_model",
    "dumps_model_bank",
    "dumps_model_map",
    "format_of",
    "load_any_model",
    "load_design",
    "load_model",
    "load_model_bank",
    "load_model_map",
    "save_design",
    "save_model",
    "save_model_bank",
    "save_model_map",
]

FORMAT = "pfcdob-model"
VERSION = 1
MAP_FORMAT = "pfcdob-model-map"
MAP_VERSION = 1
DESIGN_FORMAT = "pfcdob-design"
DESIGN_VERSION = 1
BANK_FORMAT = "pfcdob-model-bank"
BANK_VERSION = 1


class ModelFileError(ValueError):
    """A model file that cannot be read or fails validation (the message names the field)."""


def _toml_value(name: str, v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite to be saved, got {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    raise TypeError(f"{name}: cannot write {type(v).__name__} to TOML")


def dumps_model(model: FOPDT, *, fit: Mapping[str, Any] | None = None,
                source: Mapping[str, str] | None = None) -> str:
    """The TOML text of a model file (see the module docstring).

    Parameters
    ----------
    model : FOPDT
        The model (gain in output per input unit, time constant and delay in s).
    fit : mapping of str to scalar, optional
        Flat fit report written as the ``[fit]`` table; entries that are not a
        bool, int, float or str, and non-finite floats, are left out.
    source : mapping of str to str, optional
        Notes on where the model came from, written as the ``[source]`` table
        (values converted with ``str``).

    Returns
    -------
    str
        The file's text, ending in a newline; :func:`load_model` reads it back
        to the same model.

    Raises
    ------
    TypeError
        If ``model`` is not an :class:`FOPDT`.
    """
    if not isinstance(model, FOPDT):
        raise TypeError(f"model must be a pfcdob.FOPDT, got {type(model).__name__}")
    lines = [
        "# pfcdob model: G(s) = gain * exp(-delay s) / (time_constant s + 1)",
        f"format = {_toml_value('format', FORMAT)}",
        f"version = {VERSION}",
        "",
        *_model_table(model),
    ]
    if fit:
        lines += ["", "[fit]"]
        for k, v in fit.items():
            if isinstance(v, bool | int | float | str) and not (
                isinstance(v, float) and not math.isfinite(v)
            ):
                lines.append(f"{k} = {_toml_value('fit.' + k, v)}")
    if source:
        lines += ["", "[source]"]
        for k, v in source.items():
            lines.append(f"{k} = {_toml_value('source.' + k, str(v))}")
    return "\n".join(lines) + "\n"


def _model_table(model: FOPDT) -> list[str]:
    return [
        "[model]",
        'type = "FOPDT"',
        f"gain = {_toml_value('model.gain', model.gain)}",
        f"time_constant = {_toml_value('model.time_constant', model.time_constant)}  # s",
        f"delay = {_toml_value('model.delay', model.delay)}  # s",
    ]


def save_model(path: str | Path, model: FOPDT, *, fit: Mapping[str, Any] | None = None,
               source: Mapping[str, str] | None = None) -> None:
    """Write ``model`` (and optionally a flat fit report and source notes) to ``path``.

    ``fit`` may be :meth:`pfcdob.identify.FitResult.to_dict`: nested entries
    such as ``stderr`` are flattened to ``stderr_gain`` etc.

    Parameters
    ----------
    path : str or Path
        The model file (TOML), replaced if it exists.
    model : FOPDT
        The model to write.
    fit : mapping, optional
        Fit report; one level of nested mappings is flattened (``{"stderr":
        {"gain": ...}}`` becomes ``stderr_gain``; a nested ``model`` is left
        out), then written as by :func:`dumps_model`.
    source : mapping of str to str, optional
        Notes on the model's origin (the ``[source]`` table).

    Raises
    ------
    TypeError
        If ``model`` is not an :class:`FOPDT`.
    OSError
        If the file cannot be written.
    """
    flat: dict[str, Any] = {}
    for k, v in (fit or {}).items():
        if isinstance(v, Mapping):
            if k == "model":
                continue
            for kk, vv in v.items():
                flat[f"{k}_{kk}"] = vv
        else:
            flat[k] = v
    from pfcdob._jsonio import atomic_open

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(dumps_model(model, fit=flat, source=source))


def _number(doc: Mapping[str, Any], table: str, field: str) -> float:
    if field not in doc:
        raise ModelFileError(f"{table}.{field}: missing")
    v = doc[field]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ModelFileError(f"{table}.{field}: must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ModelFileError(f"{table}.{field}: must be finite, got {v!r}")
    return v


def _read_toml(path: str | Path, kind: str, fmt: str, version: int,
               also: tuple[str, ...] = ()) -> dict[str, Any]:
    """Read a TOML file and check its ``format`` and ``version`` keys (``also``: the other
    formats the caller accepts, named in the error)."""
    from pfcdob._tomlio import read_toml

    doc, _ = read_toml(path, kind, ModelFileError)
    if doc.get("format") != fmt:
        *rest, last = [repr(f) for f in (*also, fmt)]
        names = f"{', '.join(rest)} or {last}" if rest else last
        raise ModelFileError(f"format: expected {names}, got {doc.get('format')!r}")
    if doc.get("version") != version:
        raise ModelFileError(f"version: expected {version}, got {doc.get('version')!r}")
    return doc


def _table(doc: Mapping[str, Any], name: str, allowed: set[str], *,
           required: bool = True) -> dict[str, Any]:
    t = doc.get(name)
    if t is None and not required:
        return {}
    if not isinstance(t, dict):
        raise ModelFileError(f"{name}: missing [{name}] table")
    unknown = sorted(set(t) - allowed)
    if unknown:
        raise ModelFileError(f"{name}.{unknown[0]}: unknown field")
    return t


def _parse_model(doc: Mapping[str, Any]) -> FOPDT:
    m = doc.get("model")
    if not isinstance(m, dict):
        raise ModelFileError("model: missing [model] table")
    if m.get("type") != "FOPDT":
        raise ModelFileError(f"model.type: expected 'FOPDT', got {m.get('type')!r}")
    gain = _number(m, "model", "gain")
    if gain == 0.0:
        raise ModelFileError("model.gain: must be non-zero")
    tc = _number(m, "model", "time_constant")
    if tc <= 0.0:
        raise ModelFileError(
            f"model.time_constant: must be > 0 (<= 0 is an unstable or integrating model, "
            f"which PFC does not support), got {tc!r}"
        )
    delay = _number(m, "model", "delay")
    if delay < 0.0:
        raise ModelFileError(f"model.delay: must be >= 0, got {delay!r}")
    _table(doc, "model", {"type", "gain", "time_constant", "delay"})
    try:  # the model's own ranges (FOPDT): one place for files, flags and the API
        return FOPDT(gain=gain, time_constant=tc, delay=delay)
    except ValueError as exc:
        raise ModelFileError(f"model: {exc}") from None


def load_model(path: str | Path) -> FOPDT:
    """Read and validate a model file; return the :class:`FOPDT`.

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_model` (``format = "pfcdob-model"``,
        ``version = 1``, a ``[model]`` table of type FOPDT).

    Returns
    -------
    FOPDT
        Non-zero gain, time constant > 0 s, delay >= 0 s.

    Raises
    ------
    ModelFileError
        (a ``ValueError``) if the file is missing, is not TOML, or a field is
        missing or invalid; the message starts with the field name.
    """
    doc = _read_toml(path, "model", FORMAT, VERSION)
    unknown = sorted(set(doc) - {"format", "version", "model", "fit", "source"})
    if unknown:
        raise ModelFileError(f"{unknown[0]}: unknown field (a model file has format, "
                             "version, [model] and optionally [fit] and [source])")
    return _parse_model(doc)


# ---------------------------------------------------------------------------
# design files
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Design:
    """What a PFC (+ DOB) controller is designed from: the content of a design file.

    Parameters
    ----------
    model : FOPDT or ModelMap
        The (identified) plant model. Its delay is rounded to whole samples of
        ``ts`` at design time. A :class:`pfcdob.ModelMap` schedules the
        controller over the operating force (``schedule``).
    ts : float
        Sample time in s.
    tclrt : float
        Desired closed-loop 95 % response time T_CLRT in s.
    dob : bool
        Use the disturbance observer (``False``: plain PFC).
    cutoff_hz : float
        Q-filter cutoff in Hz (used when ``dob``; default
        :data:`pfcdob.PAPER_CUTOFF_HZ`, the paper's 60 rad/s).
    u_min, u_max, rate_limit : float, optional
        Plant-input limits (input units) and rate limit (input units per s);
        ``None`` is no limit.
    schedule : {"setpoint", "measurement"}
        With a model map: what the operating force is read from (see
        :class:`pfcdob.PFCDOB`); ignored for a single model.
    bench_source, bench_text : str, optional
        The bench file the design was made on (``--bench``): its path and its text,
        kept in the design file's ``[bench]`` table as a record (not applied when the
        design is run: a run takes its own ``--bench``).

    Examples
    --------
    >>> d = Design(FOPDT(38.0, 0.42, 0.044), ts=0.002, tclrt=0.1, cutoff_hz=9.55)
    >>> d.controller().delay_samples
    22
    """

    model: FOPDT | ModelMap
    ts: float = 0.002
    tclrt: float = 0.1
    dob: bool = True
    cutoff_hz: float = PAPER_CUTOFF_HZ
    u_min: float | None = None
    u_max: float | None = None
    rate_limit: float | None = None
    schedule: str = "setpoint"
    bench_source: str | None = None
    bench_text: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.model, FOPDT | ModelMap):
            raise TypeError("model must be a pfcdob.FOPDT or a pfcdob.ModelMap, got "
                            f"{type(self.model).__name__}")
        if self.schedule not in ("setpoint", "measurement"):
            raise ValueError("schedule must be 'setpoint' or 'measurement', got "
                             f"{self.schedule!r}")
        if not isinstance(self.model, ModelMap):  # nothing to schedule: the default, so that
            object.__setattr__(self, "schedule", "setpoint")  # a saved design reads back equal
        for name in ("ts", "tclrt", "cutoff_hz"):
            object.__setattr__(self, name, check_positive(name, getattr(self, name)))
        if not isinstance(self.dob, bool):
            raise ValueError(f"dob must be True or False, got {self.dob!r}")
        for name in ("u_min", "u_max"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, check_finite(name, v))
        if self.rate_limit is not None:
            object.__setattr__(self, "rate_limit", check_positive("rate_limit",
                                                                  self.rate_limit))
        if self.u_min is not None and self.u_max is not None and self.u_min > self.u_max:
            raise ValueError(f"u_min ({self.u_min!r}) must be <= u_max ({self.u_max!r})")

    def controller(self) -> PFCDOB:
        """The designed :class:`pfcdob.PFCDOB` (raises ``ValueError`` for a bad design)."""
        from pfcdob.pfc_dob import PFCDOB

        return PFCDOB(self.model, self.ts, self.tclrt, cutoff_hz=self.cutoff_hz, dob=self.dob,
                      u_min=self.u_min, u_max=self.u_max, rate_limit=self.rate_limit,
                      schedule=self.schedule)

    @property
    def scheduled(self) -> bool:
        """Whether the design is scheduled over a model map of more than one level."""
        return isinstance(self.model, ModelMap) and not self.model.is_flat

    def describe(self) -> str:
        """One line: the model and the design parameters (for logs and provenance)."""
        m = self.model
        if isinstance(m, ModelMap):
            if self.scheduled:
                return (f"{_describe_map(m)}, scheduled on the {self.schedule}; "
                        + self._describe_design())
            m = m.models[0]
        return (f"FOPDT K={m.gain!r}, T={m.time_constant!r} s, L={m.delay!r} s; "
                + self._describe_design())

    def _describe_design(self) -> str:
        lim = ", ".join(f"{k}={v!r}" for k, v in (("u_min", self.u_min), ("u_max", self.u_max),
                                                   ("rate_limit", self.rate_limit))
                        if v is not None) or "no input limits"
        dob = f"DOB cutoff {self.cutoff_hz!r} Hz" if self.dob else "no DOB"
        return f"Ts={self.ts!r} s, T_CLRT={self.tclrt!r} s, {dob}; {lim}"


def _describe_map(mm: ModelMap) -> str:
    """The map in a few words: its levels and the ranges of K, T and L."""
    def rng(vals: list[float], unit: str) -> str:
        return f"{min(vals):.4g}-{max(vals):.4g}{unit}"

    ms = mm.models
    return (f"model map of {len(ms)} levels at " + ", ".join(f"{f:.4g}" for f in mm.forces)
            + f" N (K {rng([m.gain for m in ms], '')}, T {rng([m.time_constant for m in ms], ' s')}"
            f", L {rng([m.delay for m in ms], ' s')})")


def dumps_design(design: Design) -> str:
    """The TOML text of a design file (see the module docstring).

    Parameters
    ----------
    design : Design
        The design: its model and its ``[design]`` numbers are always
        written, the ``[limits]`` table only with at least one limit.

    Returns
    -------
    str
        The file's text, ending in a newline; :func:`load_design` reads it
        back to an equal design.

    Raises
    ------
    TypeError
        If ``design`` is not a :class:`Design`.
    """
    if not isinstance(design, Design):
        raise TypeError(f"design must be a pfcdob.modelio.Design, got {type(design).__name__}")
    lines = [
        "# pfcdob design: PFC (+ DOB) designed from the model below",
        f"format = {_toml_value('format', DESIGN_FORMAT)}",
        f"version = {DESIGN_VERSION}",
        "",
        *(_model_table(design.model) if isinstance(design.model, FOPDT)
          else _level_tables(design.model)),
        "",
        "[design]",
        f"ts = {_toml_value('design.ts', design.ts)}  # s",
        f"tclrt = {_toml_value('design.tclrt', design.tclrt)}  # s",
        f"dob = {_toml_value('design.dob', design.dob)}",
        f"cutoff_hz = {_toml_value('design.cutoff_hz', design.cutoff_hz)}  # Hz",
    ]
    if isinstance(design.model, ModelMap):
        lines.append(f"schedule = {json.dumps(design.schedule)}  # the operating force")
    limits = [(k, getattr(design, k)) for k in ("u_min", "u_max", "rate_limit")]
    if any(v is not None for _, v in limits):
        lines += ["", "[limits]  # absent: no limit"]
        lines += [f"{k} = {_toml_value('limits.' + k, float(v))}" for k, v in limits
                  if v is not None]
    if design.bench_text is not None:  # JSON strings are TOML basic strings
        lines += ["", "[bench]  # the bench file the design was made on (a record)",
                  f"source = {json.dumps(design.bench_source or '')}",
                  f"text = {json.dumps(design.bench_text)}"]
    return "\n".join(lines) + "\n"


def save_design(path: str | Path, design: Design) -> None:
    """Write ``design`` to ``path`` as a design file.

    Parameters
    ----------
    path : str or Path
        The design file (TOML), replaced if it exists.
    design : Design
        The design (see :func:`dumps_design`).

    Raises
    ------
    TypeError
        If ``design`` is not a :class:`Design`.
    OSError
        If the file cannot be written.
    """
    from pfcdob._jsonio import atomic_open

    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(dumps_design(design))


def load_design(path: str | Path) -> Design:
    """Read and validate a design file; return the :class:`Design`.

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_design` (``format = "pfcdob-design"``,
        ``version = 1``).

    Returns
    -------
    Design
        Validated as by the :class:`Design` constructor.

    Raises
    ------
    ModelFileError
        (a ``ValueError``) if the file is missing, is not TOML, or a field is
        missing, non-finite, out of range or unknown; the message starts with
        the field name (``design.tclrt``, ``limits.u_max``, ...).
    """
    doc = _read_toml(path, "design", DESIGN_FORMAT, DESIGN_VERSION)
    unknown = sorted(set(doc) - {"format", "version", "model", "level", "design", "limits",
                                 "bench"})
    if unknown:
        raise ModelFileError(f"{unknown[0]}: unknown field")
    if "level" in doc and "model" in doc:
        raise ModelFileError("level: a design holds either a [model] table or a map's "
                             "[[level]] tables, not both")
    model: FOPDT | ModelMap = _parse_levels(doc) if "level" in doc else _parse_model(doc)
    d = _table(doc, "design", {"ts", "tclrt", "dob", "cutoff_hz", "schedule"})
    schedule = d.get("schedule", "setpoint")
    if "schedule" in d and not isinstance(model, ModelMap):
        raise ModelFileError("design.schedule: only with a model map ([[level]] tables)")
    if schedule not in ("setpoint", "measurement"):
        raise ModelFileError(f"design.schedule: must be \"setpoint\" or \"measurement\", "
                             f"got {schedule!r}")
    ts = _number(d, "design", "ts")
    tclrt = _number(d, "design", "tclrt")
    for name, v in (("ts", ts), ("tclrt", tclrt)):
        if v <= 0.0:
            raise ModelFileError(f"design.{name}: must be > 0, got {v!r}")
    if "dob" not in d:
        raise ModelFileError("design.dob: missing")
    dob = d["dob"]
    if not isinstance(dob, bool):
        raise ModelFileError(f"design.dob: must be true or false, got {dob!r}")
    cutoff = 60.0
    if dob or "cutoff_hz" in d:
        cutoff = _number(d, "design", "cutoff_hz")
        if cutoff <= 0.0:
            raise ModelFileError(f"design.cutoff_hz: must be > 0, got {cutoff!r}")
    lim = _table(doc, "limits", {"u_min", "u_max", "rate_limit"}, required=False)
    vals = {k: _number(lim, "limits", k) if k in lim else None
            for k in ("u_min", "u_max", "rate_limit")}
    if vals["rate_limit"] is not None and vals["rate_limit"] <= 0.0:
        raise ModelFileError(f"limits.rate_limit: must be > 0, got {vals['rate_limit']!r}")
    if (vals["u_min"] is not None and vals["u_max"] is not None
            and vals["u_min"] > vals["u_max"]):
        raise ModelFileError(f"limits.u_min: must be <= limits.u_max, got {vals['u_min']!r} "
                             f"> {vals['u_max']!r}")
    bench = _table(doc, "bench", {"source", "text"}, required=False)
    for k in ("source", "text"):
        if k in bench and not isinstance(bench[k], str):
            raise ModelFileError(f"bench.{k}: must be a string, got {bench[k]!r}")
    if bench and "text" not in bench:
        raise ModelFileError("bench.text: missing")
    return Design(model, ts=ts, tclrt=tclrt, dob=dob, cutoff_hz=cutoff, schedule=schedule,
                  bench_source=bench.get("source") if bench else None,
                  bench_text=bench.get("text"), **vals)


# -- the model map ------------------------------------------------------------------------


def dumps_model_map(mm: Any, *, source: Mapping[str, str] | None = None) -> str:
    """A :class:`pfcdob.ModelMap` as TOML (format ``pfcdob-model-map``, version 1)::

        format = "pfcdob-model-map"
        version = 1

        [[level]]
        force = 1.7117          # N, the operating force
        gain = 52.82            # N/MPa
        time_constant = 0.4113  # s
        delay = 0.0626          # s

    one ``[[level]]`` per point, in increasing force.

    Parameters
    ----------
    mm : ModelMap
        The map.
    source : mapping of str to str, optional
        Notes on its origin (a ``[source]`` table).
    """

    if not isinstance(mm, ModelMap):
        raise TypeError(f"expected a pfcdob.ModelMap, got {type(mm).__name__}")
    lines = [f'format = "{MAP_FORMAT}"', f"version = {MAP_VERSION}", "",
             *_level_tables(mm), ""]
    if source:
        lines.append("[source]")
        lines += [f"{k} = {json.dumps(str(v))}" for k, v in source.items()]
    return "\n".join(lines).rstrip() + "\n"


def save_model_map(path: str | Path, mm: Any, *, source: Mapping[str, str] | None = None
                   ) -> None:
    """Write a :class:`pfcdob.ModelMap` to ``path`` (see :func:`dumps_model_map`).

    Parameters
    ----------
    path : str or Path
        The map file (TOML), replaced if it exists.
    mm : ModelMap
        The map.
    source : mapping of str to str, optional
        Notes on its origin.
    """
    from pfcdob._jsonio import atomic_open

    text = dumps_model_map(mm, source=source)
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def format_of(path: str | Path) -> str | None:
    """The ``format`` field of a TOML file, or None when it has none or cannot be read
    (the reader of its kind then says why).

    Parameters
    ----------
    path : str or Path
        Any file.

    Returns
    -------
    str or None
        E.g. ``"pfcdob-model"``, ``"pfcdob-model-map"``, ``"pfcdob-model-bank"``.
    """
    try:
        head = tomllib.loads(Path(path).read_text(encoding="utf-8")).get("format")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    return head if isinstance(head, str) else None


def load_any_model(path: str | Path) -> tuple[str, Any]:
    """Read a model, model map or model bank file, by its ``format``.

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_model`, :func:`save_model_map` or
        :func:`save_model_bank`.

    Returns
    -------
    tuple of (str, object)
        ``("map", ModelMap)`` for a model or map file (a model reads as its flat
        map), ``("bank", models)`` for a bank (one FOPDT or ModelMap per channel).

    Raises
    ------
    ModelFileError
        For a missing file, bad TOML, another format (naming the three), or a missing
        or invalid field (its name first).
    """
    head = format_of(path)
    if head == BANK_FORMAT:
        return "bank", load_model_bank(path)[0]
    if head in (FORMAT, MAP_FORMAT):
        return "map", load_model_map(path)
    # raises: no such file, not TOML, or another format
    _read_toml(path, "model, model map or model bank", BANK_FORMAT, BANK_VERSION,
               also=(FORMAT, MAP_FORMAT))
    raise ModelFileError(f"format: expected {FORMAT!r}, {MAP_FORMAT!r} or {BANK_FORMAT!r}")


def load_model_map(path: str | Path) -> Any:
    """Read and validate a map file; a model file gives the flat map of its model.

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_model_map` (or :func:`save_model`).

    Returns
    -------
    ModelMap

    Raises
    ------
    ModelFileError
        For a missing file, bad TOML, or a missing or invalid field (its name first).
    """
    p = Path(path)
    head = format_of(p)
    if head == FORMAT:
        return ModelMap.flat(load_model(p))
    if head == BANK_FORMAT:
        raise ModelFileError(f"format: {BANK_FORMAT!r} is a model per channel of a hand "
                             "(a multi-channel plant takes it); give a model or a model map")
    doc = _read_toml(p, "model or model map", MAP_FORMAT, MAP_VERSION, also=(FORMAT,))
    unknown = sorted(set(doc) - {"format", "version", "level", "source"})
    if unknown:
        raise ModelFileError(f"{unknown[0]}: unknown field (a map file has format, version, "
                             "[[level]] tables and optionally [source])")
    return _parse_levels(doc)


def _level_tables(mm: ModelMap) -> list[str]:
    """The ``[[level]]`` tables of a map (blank lines between)."""
    lines: list[str] = []
    for f, m in zip(mm.forces, mm.models, strict=True):
        lines += ["", "[[level]]", f"force = {_toml_value('level.force', f)}  # N",
                  f"gain = {_toml_value('level.gain', m.gain)}",
                  f"time_constant = {_toml_value('level.time_constant', m.time_constant)}  # s",
                  f"delay = {_toml_value('level.delay', m.delay)}  # s"]
    return lines[1:]


def _fopdt(table: Mapping[str, Any], name: str) -> FOPDT:
    """The FOPDT of a table's ``gain``, ``time_constant`` and ``delay`` (a level, a channel),
    its ranges checked by :class:`FOPDT` and named with the table."""
    gain, tc, delay = (_number(table, name, f) for f in ("gain", "time_constant", "delay"))
    try:
        return FOPDT(gain, tc, delay)
    except ValueError as exc:
        raise ModelFileError(f"{name}: {exc}") from None


def _tables(items: Any, name: str, fields: set[str]) -> list[tuple[str, dict[str, Any]]]:
    """``(name[i], table)`` of an array of tables, each a table of known fields only.

    ``items`` is what the document holds under ``name`` (missing: an empty array);
    ModelFileError, its name first, for anything else.
    """
    if not isinstance(items, list):
        raise ModelFileError(f"{name}: must be an array of tables ([[...]])")
    out = []
    for i, table in enumerate(items):
        tname = f"{name}[{i}]"
        if not isinstance(table, dict):
            raise ModelFileError(f"{tname}: must be a table")
        unknown = sorted(set(table) - fields)
        if unknown:
            raise ModelFileError(f"{tname}.{unknown[0]}: unknown field")
        out.append((tname, table))
    return out


def _parse_levels(doc: Mapping[str, Any], where: str = "level") -> ModelMap:
    """The map of a document's ``[[level]]`` tables, validated (named ``where``)."""
    levels = doc.get("level")
    if not isinstance(levels, list) or not levels:
        raise ModelFileError(f"{where}: missing [[{where}]] tables")
    forces, models = [], []
    for name, lv in _tables(levels, where, {"force", "gain", "time_constant", "delay"}):
        forces.append(_number(lv, name, "force"))
        models.append(_fopdt(lv, name))
    try:
        return ModelMap(forces, models)
    except ValueError as exc:
        raise ModelFileError(f"{where}: {exc}") from None


# -- a bank of models: one per channel of a hand -------------------------------------------
def dumps_model_bank(models: Sequence[FOPDT | ModelMap],
                     coupling: Sequence[Sequence[Mapping[str, float]]] | None = None, *,
                     source: Mapping[str, str] | None = None) -> str:
    """One model per channel as TOML (format ``pfcdob-model-bank``, version 1)::

        format = "pfcdob-model-bank"
        version = 1

        [[channel]]
        gain = 53.03            # N/MPa
        time_constant = 0.434   # s
        delay = 0.074           # s

        [[channel.coupling]]    # what this channel's step test did to channel 1
        channel = 1
        peak = -0.09            # N, its largest (smoothed) deviation, signed
        time = 2.9              # s after the step began

    one ``[[channel]]`` per channel, in order (docs/hand.md). A channel may hold a
    model map instead (gain scheduling over its own operating points, as
    ``identify --staircase LEVELS --channels N`` measures)::

        [[channel]]

        [[channel.level]]
        force = 0.52            # N
        gain = 31.2             # N/MPa
        time_constant = 0.51    # s
        delay = 0.066           # s

    its ``[[channel.level]]`` tables in increasing force, as a map file's ``[[level]]``.

    Parameters
    ----------
    models : sequence of FOPDT or ModelMap
        The channels' models (a map: its levels).
    coupling : sequence of sequence of mapping, optional
        Per channel, its step test's effect on each other channel (``channel``,
        ``peak``, ``time``), as :func:`pfcdob.hand.experiment.identify_channels` gives.
    source : mapping of str to str, optional
        Notes on its origin (a ``[source]`` table).
    """
    models = list(models)
    if not models or not all(isinstance(m, (FOPDT, ModelMap)) for m in models):
        raise TypeError("models must be a non-empty sequence of pfcdob.FOPDT or "
                        "pfcdob.ModelMap")
    coupling = [[] for _ in models] if coupling is None else [list(c) for c in coupling]
    if len(coupling) != len(models):
        raise ValueError(f"coupling has {len(coupling)} entries for {len(models)} models")
    lines = [f'format = "{BANK_FORMAT}"', f"version = {BANK_VERSION}"]
    for m, c in zip(models, coupling, strict=True):
        if isinstance(m, ModelMap):
            lines += ["", "[[channel]]"]
            lines += ["", *("[[channel.level]]" if t == "[[level]]" else t
                            for t in _level_tables(m))]
        else:
            lines += ["", "[[channel]]", *_model_table(m)[2:]]  # without [model], its type
        for e in c:
            lines += ["", "[[channel.coupling]]", f"channel = {int(e['channel'])}",
                      f"peak = {_toml_value('coupling.peak', float(e['peak']))}  # N",
                      f"time = {_toml_value('coupling.time', float(e['time']))}  # s"]
    if source:
        lines += ["", "[source]", *(f"{k} = {json.dumps(str(v))}" for k, v in source.items())]
    return "\n".join(lines) + "\n"


def save_model_bank(path: str | Path, models: Sequence[FOPDT | ModelMap],
                    coupling: Sequence[Sequence[Mapping[str, float]]] | None = None, *,
                    source: Mapping[str, str] | None = None) -> None:
    """Write a model bank to ``path`` (see :func:`dumps_model_bank`), replacing it.

    Parameters
    ----------
    path : str or Path
        The bank file (TOML).
    models, coupling, source
        As :func:`dumps_model_bank`.
    """
    from pfcdob._jsonio import atomic_open

    text = dumps_model_bank(models, coupling, source=source)
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def load_model_bank(path: str | Path
                    ) -> tuple[list[FOPDT | ModelMap], list[list[dict[str, float]]]]:
    """Read and validate a model bank: ``(models, coupling)``, one entry per channel
    (a channel's model is a :class:`pfcdob.FOPDT`, or a :class:`pfcdob.ModelMap` when it
    holds ``[[channel.level]]`` tables).

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_model_bank`.

    Returns
    -------
    tuple of (list of FOPDT or ModelMap, list of list of dict)

    Raises
    ------
    ModelFileError
        For a missing file, bad TOML, or a missing or invalid field (its name first).
    """
    doc = _read_toml(path, "model bank", BANK_FORMAT, BANK_VERSION)
    unknown = sorted(set(doc) - {"format", "version", "channel", "source"})
    if unknown:
        raise ModelFileError(f"{unknown[0]}: unknown field (a bank file has format, version, "
                             "[[channel]] tables and optionally [source])")
    chans = doc.get("channel")
    if not isinstance(chans, list) or not chans:
        raise ModelFileError("channel: missing [[channel]] tables")
    models, coupling = [], []
    for i, (name, ch) in enumerate(_tables(chans, "channel", {"gain", "time_constant",
                                                              "delay", "coupling", "level"})):
        if "level" in ch:
            both = sorted({"gain", "time_constant", "delay"} & set(ch))
            if both:
                raise ModelFileError(f"{name}.{both[0]}: a channel holds one model (gain, "
                                     "time_constant, delay) or a map ([[channel.level]]), "
                                     "not both")
            models.append(_parse_levels({"level": ch["level"]}, f"{name}.level"))
        else:
            models.append(_fopdt(ch, name))
        rows = []
        for ename, e in _tables(ch.get("coupling", []), f"{name}.coupling",
                                {"channel", "peak", "time"}):
            other = e.get("channel")
            if isinstance(other, bool) or not isinstance(other, int) \
                    or not 0 <= other < len(chans) or other == i:
                raise ModelFileError(f"{ename}.channel: must be another channel's index "
                                     f"(0 to {len(chans) - 1}), got {other!r}")
            rows.append({"channel": other, "peak": _number(e, ename, "peak"),
                         "time": _number(e, ename, "time")})
        coupling.append(rows)
    return models, coupling
