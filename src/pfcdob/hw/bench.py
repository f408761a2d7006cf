"""The bench file: one place for what a bench is (docs/hardware.md, "The bench file").

A lab's bench (``--bench bench.toml``) holds the plant URL, the input limits, the safe
command, the sample time, ``--hold-samples`` and the unit conversions between what the
backend speaks (e.g. volts of a DAQ) and pfcdob's units (N, MPa)::

    plant = "python:mylab.rig:ForceRig?device=Dev1"   # required
    u_min = 0.0          # MPa, required
    u_max = 0.2          # MPa, required
    safe_command = 0.0   # MPa (default 0), within the limits
    ts = 0.002           # s
    hold_samples = 5

    [sensor]             # the backend's reading -> N
    unit = "V"
    scale = 20.0         # N per unit
    offset = -2.0        # N at a reading of 0

    [command]            # MPa -> what the backend writes
    unit = "V"
    table = [[0.0, 0.0], [0.1, 4.6], [0.2, 9.8]]   # (MPa, V), interpolated

On a multi-channel plant (a hand) the conversions apply to every channel alike.

A conversion is linear (``scale``, ``offset``: ``y = scale x + offset``) or a
calibration ``table`` of ``[x, y]`` pairs with strictly increasing ``x``, interpolated
linearly between them. A reading outside the sensor's table is unknown, and becomes
NaN (a bad sample: the runner holds, then goes safe); the command table must cover
``[u_min, u_max]`` (checked when the file is read), and a command outside it is
never sent. Unknown keys, missing required ones, non-finite numbers and limits
that do not hold the safe command are errors naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob.hw.backends import BackendError

__all__ = ["Bench", "BenchFileError", "Conversion", "ConvertedBackend", "load_bench"]

_TOP = {"plant", "u_min", "u_max", "safe_command", "ts", "hold_samples", "sensor", "command"}
_CONV = {"unit", "scale", "offset", "table"}


class BenchFileError(ValueError):
    """A bench file that cannot be read or fails validation (the message names the key)."""


@dataclass(frozen=True)
class Conversion:
    """``y = scale x + offset``, or ``y`` interpolated in a table of ``(x, y)`` pairs.

    Attributes
    ----------
    unit : str
        What ``x`` is measured in (for the log; e.g. ``"V"``).
    scale, offset : float
        The linear conversion (when there is no table).
    table : tuple of (float, float), optional
        Calibration pairs, ``x`` strictly increasing.
    """

    unit: str = ""
    scale: float = 1.0
    offset: float = 0.0
    table: tuple[tuple[float, float], ...] | None = None

    @property
    def domain(self) -> tuple[float, float]:
        """The ``x`` range the conversion knows (all reals without a table)."""
        if self.table is None:
            return -math.inf, math.inf
        return self.table[0][0], self.table[-1][0]

    def __call__(self, x: float) -> float:
        """The converted value; NaN outside a table's range (or for a NaN ``x``)."""
        x = float(x)
        if self.table is None:
            return self.scale * x + self.offset
        lo, hi = self.domain
        if not lo <= x <= hi:
            return math.nan
        xs, ys = zip(*self.table, strict=True)
        return float(np.interp(x, xs, ys))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"unit": self.unit}
        if self.table is None:
            d.update(scale=self.scale, offset=self.offset)
        else:
            d["table"] = [list(p) for p in self.table]
        return d


@dataclass(frozen=True)
class Bench:
    """A bench file's contents (module docstring); ``source`` is its path, ``text`` its
    text (what goes into the log header and the design file)."""

    plant: str
    u_min: float
    u_max: float
    safe_command: float = 0.0
    ts: float | None = None
    hold_samples: int | None = None
    sensor: Conversion | None = None
    command: Conversion | None = None
    source: str = ""
    text: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The file's values (and its path): the ``bench`` entry of a log header."""
        d: dict[str, Any] = {"source": self.source, "plant": self.plant, "u_min": self.u_min,
                             "u_max": self.u_max, "safe_command": self.safe_command}
        if self.ts is not None:
            d["ts"] = self.ts
        if self.hold_samples is not None:
            d["hold_samples"] = self.hold_samples
        for name in ("sensor", "command"):
            conv = getattr(self, name)
            if conv is not None:
                d[name] = conv.to_dict()
        return d

    def wrap(self, backend: Any) -> Any:
        """``backend`` speaking N and MPa: a :class:`ConvertedBackend` when the file has
        conversions, else ``backend`` itself."""
        if self.sensor is None and self.command is None:
            return backend
        return ConvertedBackend(backend, self.sensor, self.command)


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise BenchFileError(f"{key}: must be a number, got {v!r}")
    if not math.isfinite(v):
        raise BenchFileError(f"{key}: must be finite, got {v!r}")
    return float(v)


def _conversion(name: str, t: Any) -> Conversion:
    if not isinstance(t, Mapping):
        raise BenchFileError(f"{name}: must be a table ([{name}])")
    unknown = sorted(set(t) - _CONV)
    if unknown:
        raise BenchFileError(f"{name}.{unknown[0]}: unknown key (known: "
                             f"{', '.join(sorted(_CONV))})")
    unit = t.get("unit", "")
    if not isinstance(unit, str):
        raise BenchFileError(f"{name}.unit: must be a string, got {unit!r}")
    if "table" in t:
        if "scale" in t or "offset" in t:
            raise BenchFileError(f"{name}: give either table or scale/offset, not both")
        rows = t["table"]
        if not isinstance(rows, list) or len(rows) < 2:
            raise BenchFileError(f"{name}.table: must be a list of at least 2 [x, y] pairs")
        pairs = []
        for i, row in enumerate(rows):
            if not isinstance(row, list) or len(row) != 2:
                raise BenchFileError(f"{name}.table[{i}]: must be an [x, y] pair, got {row!r}")
            pairs.append((_number(f"{name}.table[{i}][0]", row[0]),
                          _number(f"{name}.table[{i}][1]", row[1])))
        for i in range(1, len(pairs)):
            if not pairs[i][0] > pairs[i - 1][0]:
                raise BenchFileError(f"{name}.table[{i}]: x must increase strictly "
                                     f"({pairs[i][0]:g} after {pairs[i - 1][0]:g})")
        return Conversion(unit=unit, table=tuple(pairs))
    scale = _number(f"{name}.scale", t.get("scale", 1.0))
    if scale == 0:
        raise BenchFileError(f"{name}.scale: must not be 0")
    return Conversion(unit=unit, scale=scale, offset=_number(f"{name}.offset",
                                                             t.get("offset", 0.0)))


def load_bench(path: str | Path) -> Bench:
    """Read and check a bench file.

    Parameters
    ----------
    path : str or Path
        The TOML file.

    Returns
    -------
    Bench

    Raises
    ------
    BenchFileError
        One line naming the file and the key.
    """
    from pfcdob._tomlio import read_toml

    p = Path(path)
    doc, text = read_toml(p, "bench", BenchFileError)
    try:
        return _bench(doc, str(p), text)
    except BenchFileError as exc:
        raise BenchFileError(f"{p}: {exc}") from None


def _bench(doc: Mapping[str, Any], source: str, text: str) -> Bench:
    unknown = sorted(set(doc) - _TOP)
    if unknown:
        raise BenchFileError(f"{unknown[0]}: unknown key (known: {', '.join(sorted(_TOP))})")
    for key in ("plant", "u_min", "u_max"):
        if key not in doc:
            raise BenchFileError(f"{key}: missing (the bench's plant URL and its input "
                                 "limits in MPa are required)")
    plant = doc["plant"]
    if not isinstance(plant, str) or not plant.strip():
        raise BenchFileError(f"plant: must be a plant URL string, got {plant!r}")
    lo, hi = _number("u_min", doc["u_min"]), _number("u_max", doc["u_max"])
    if not lo < hi:
        raise BenchFileError(f"u_min {lo:g} must be below u_max {hi:g}")
    safe = _number("safe_command", doc.get("safe_command", 0.0))
    if not lo <= safe <= hi:
        raise BenchFileError(f"safe_command {safe:g} is outside [u_min, u_max] = "
                             f"[{lo:g}, {hi:g}]")
    ts = None
    if "ts" in doc:
        ts = _number("ts", doc["ts"])
        if not ts > 0:
            raise BenchFileError(f"ts: must be > 0 s, got {ts:g}")
    hold = None
    if "hold_samples" in doc:
        hold = doc["hold_samples"]
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
            raise BenchFileError(f"hold_samples: must be an integer >= 0, got {hold!r}")
    sensor = _conversion("sensor", doc["sensor"]) if "sensor" in doc else None
    command = _conversion("command", doc["command"]) if "command" in doc else None
    if command is not None:
        a, b = command.domain
        if not (a <= lo and hi <= b):
            raise BenchFileError(f"command.table covers [{a:g}, {b:g}] MPa, not the limits "
                                 f"[{lo:g}, {hi:g}]: a command there would be unknown")
    return Bench(plant=plant, u_min=lo, u_max=hi, safe_command=safe, ts=ts,
                 hold_samples=hold, sensor=sensor, command=command, source=source,
                 text=text)


class ConvertedBackend:
    """A backend that speaks other units, seen in N and MPa.

    ``read`` converts the backend's reading by ``sensor`` (NaN outside its table: a bad
    sample), ``write`` the command by ``command`` (a command outside its table raises
    :class:`BackendError`: it is never sent); everything else (``events``, ``sync``,
    ``confirm_safe``, ``close``, ...) is the backend's.

    Parameters
    ----------
    backend : Backend
        The backend in its own units.
    sensor, command : Conversion or None
        Reading -> N, and MPa -> command; None: no conversion.
    """

    def __init__(self, backend: Any, sensor: Conversion | None,
                 command: Conversion | None) -> None:
        self.backend, self.sensor, self.command = backend, sensor, command

    def __getattr__(self, name: str) -> Any:
        if name == "backend":  # not yet set (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.backend, name)

    def read(self, timeout: float) -> Any:
        """The backend's reading in N (each channel's, for a multi-channel backend)."""
        x = self.backend.read(timeout)
        if self.sensor is None:
            return x
        if np.ndim(x) == 0:
            return self.sensor(x)
        return np.array([self.sensor(v) for v in np.asarray(x, dtype=float)])

    def write(self, u: Any, safe: bool = False) -> None:
        """Write ``u`` (MPa; N values for a multi-channel backend) in the backend's units."""
        if self.command is None:
            self.backend.write(u, safe)
            return
        if np.ndim(u) == 0:
            v: Any = self.command(u)
            bad = [] if math.isfinite(v) else [float(u)]
        else:
            v = np.array([self.command(x) for x in np.asarray(u, dtype=float)])
            bad = [float(x) for x, y in zip(np.asarray(u, dtype=float), v, strict=True)
                   if not math.isfinite(y)]
        if bad:
            raise BackendError(f"the command {bad[0]:g} MPa is outside the bench's command "
                               "table: not sent")
        self.backend.write(v, safe)

    def describe(self) -> dict[str, Any]:
        """The backend's description and the conversions."""
        from pfcdob.hw.backends import describe_backend

        d = describe_backend(self.backend)
        d["conversions"] = {k: c.to_dict() for k, c in (("sensor", self.sensor),
                                                        ("command", self.command)) if c}
        return d
