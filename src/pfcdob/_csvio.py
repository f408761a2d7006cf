"""One reader for every CSV file pfcdob reads: step tests, frequency responses, run logs.

The rules (docs/identification.md, "CSV files"), the same for every file:

- UTF-8 text, with or without a byte-order mark; LF or CRLF line ends;
- blank lines and lines starting with ``#`` (after spaces) are skipped: a run
  log's header lines, a user's comments;
- the first other line is the header: column names, spaces around them ignored,
  in any order, other columns allowed; a column the reader needs must appear
  once;
- every other line is one row with as many fields as the header;
- a value is what :func:`float` reads; an empty field is a missing value where
  the file format allows one (a run log's ``nan``), an error elsewhere;
  non-finite values are refused where the format needs finite ones;
- a time column must increase strictly (one run, not two appended);
- a cut last row (a log whose writer stopped mid-line) can be dropped with a
  warning where the format allows it (run logs).

Every error is one line, :class:`CSVError` (a ``ValueError``), naming the file
and the line number as an editor shows it.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CSVError", "Table", "read_columns", "sample_time", "time_resolution"]


class CSVError(ValueError):
    """A CSV file that does not follow the rules: one line, naming the file and line."""


@dataclass(frozen=True)
class Table:
    """The columns read, and the file line of each row.

    Attributes
    ----------
    path : pathlib.Path
    columns : dict of str to numpy.ndarray
        The columns asked for (optional and text ones only when present; text
        ones as arrays of str).
    lines : numpy.ndarray of int
        The file line number of each row (1-based, as an editor counts).
    """

    path: Path
    columns: dict[str, np.ndarray]
    lines: np.ndarray

    def __len__(self) -> int:
        return int(self.lines.size)


def _text(path: Path) -> str:
    try:
        with path.open(encoding="utf-8-sig", newline="") as fh:
            return fh.read()
    except FileNotFoundError:
        raise CSVError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise CSVError(f"{path}: is a directory, not a CSV file") from None
    except UnicodeDecodeError:
        raise CSVError(f"{path}: not a text CSV file (UTF-8 expected)") from None
    except OSError as exc:
        raise CSVError(f"{path}: cannot read: {exc.strerror or exc}") from None


def read_columns(path: str | Path, required: Sequence[str], *,
                 optional: Sequence[str] = (), empty_is_nan: bool = False,
                 finite: bool = True, increasing: str | None = None,
                 drop_cut_last: bool = False, min_rows: int = 1,
                 rows_are: str = "rows", text: Sequence[str] = ()) -> Table:
    """Read the named numeric columns of a CSV file by the rules above.

    Parameters
    ----------
    path : str or pathlib.Path
        The file.
    required, optional : sequence of str
        Columns that must be present, and columns read when present.
    empty_is_nan : bool
        An empty field is ``nan`` (else an error).
    finite : bool
        Refuse non-finite values (``nan``, ``inf``) in the columns read.
    increasing : str, optional
        A column that must increase strictly from row to row (time).
    drop_cut_last : bool
        A malformed last row is dropped with a warning (a log cut by a crash).
    min_rows : int
        Fewest rows accepted.
    rows_are : str
        What a row is, for the messages (``"samples"``).
    text : sequence of str
        Columns read as text when present (stripped, not parsed): a run log's
        ``action`` and ``fault``.

    Returns
    -------
    Table

    Raises
    ------
    CSVError
        One line naming the file and, for a bad row, its line number.
    """
    path = Path(path)
    names = [*required, *optional]
    content = _text(path)
    rows: list[tuple[int, list[str]]] = []
    for i, line in enumerate(content.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        rows.append((i, next(csv.reader([line]))))
    want = f" (expected a header row with columns {','.join(required)})"
    if not rows:
        raise CSVError(f"{path}: empty file" + want)
    header = [c.strip() for c in rows[0][1]]
    missing = [c for c in required if c not in header]
    if missing:
        raise CSVError(f"{path}: missing column(s) {', '.join(repr(c) for c in missing)} "
                       f"(found: {', '.join(header) if any(header) else 'none'})")
    present = [c for c in names if c in header]
    dup = [c for c in present if header.count(c) > 1]
    if dup:
        raise CSVError(f"{path}: column {dup[0]!r} appears more than once in the header")
    idx = [header.index(c) for c in present]
    tcols = [c for c in text if c in header and c not in present]
    tidx = [header.index(c) for c in tcols]
    strings: list[list[str]] = []
    data: list[list[float]] = []
    lines: list[int] = []
    body = rows[1:]
    for n, (line, row) in enumerate(body):
        try:
            vals = _row(path, line, row, len(header), present, idx, empty_is_nan, finite)
            if increasing is not None and not math.isfinite(vals[present.index(increasing)]):
                raise CSVError(f"{path}: line {line}: column {increasing!r}: a time must be "
                               "a finite number")
        except CSVError as exc:
            if drop_cut_last and n == len(body) - 1:
                warnings.warn(f"{path}: dropped a malformed last line (line {line}: "
                              f"{str(exc).rpartition(': ')[2]})", stacklevel=2)
                break
            raise
        if increasing is not None and data:
            j = present.index(increasing)
            if not vals[j] > data[-1][j]:
                what = "duplicated" if vals[j] == data[-1][j] else "decreasing"
                raise CSVError(f"{path}: line {line}: {what} time ({increasing} {vals[j]:g} "
                               f"after {data[-1][j]:g}; time must increase strictly: one "
                               "run per file)")
        data.append(vals)
        strings.append([row[j].strip() for j in tidx])
        lines.append(line)
    if len(data) < min_rows:
        raise CSVError(f"{path}: too few {rows_are}: {len(data)} (need at least {min_rows})")
    arr = np.asarray(data, dtype=float).reshape(len(data), len(present))
    columns = {c: arr[:, k].copy() for k, c in enumerate(present)}
    for k, c in enumerate(tcols):
        columns[c] = np.array([r[k] for r in strings], dtype=object)
    return Table(path=path, columns=columns, lines=np.asarray(lines, dtype=int))


def _row(path: Path, line: int, row: list[str], width: int, present: list[str],
         idx: list[int], empty_is_nan: bool, finite: bool) -> list[float]:
    if len(row) != width:
        raise CSVError(f"{path}: line {line}: malformed row: expected {width} fields, got "
                       f"{len(row)}")
    out = []
    for name, j in zip(present, idx, strict=True):
        s = row[j].strip()
        if not s:
            if empty_is_nan:
                out.append(math.nan)
                continue
            raise CSVError(f"{path}: line {line}: column {name!r}: empty")
        try:
            v = float(s)
        except ValueError:
            raise CSVError(f"{path}: line {line}: column {name!r}: not a number: {s!r}") \
                from None
        if finite and not math.isfinite(v):
            raise CSVError(f"{path}: line {line}: column {name!r}: non-finite value {s!r}")
        out.append(v)
    return out


def sample_time(t: np.ndarray) -> float:
    """A record's sample time: the median interval, to the resolution of its timestamps.

    Timestamps since the epoch (about 1.7e9 s) are resolved to about 2e-7 s in a
    double, so their intervals carry that error: 0.002000093... for a 2 ms
    record. The median is rounded to the decade above eight units in the last
    place of the largest timestamp (1e-6 s there; no rounding that matters for
    times from zero).
    """
    t = np.asarray(t, dtype=float)
    ts = float(np.median(np.diff(t)))
    res = time_resolution(t)
    if not (math.isfinite(ts) and ts > 0 and res > 0):
        return ts
    digits = -math.ceil(math.log10(res))
    return float(round(ts, digits)) if digits < 15 else ts


def time_resolution(t: np.ndarray) -> float:
    """What a record's intervals can be trusted to: eight units in the last place of its
    largest timestamp (an interval is a difference of two rounded times)."""
    return 8.0 * float(np.spacing(np.max(np.abs(np.asarray(t, dtype=float)))))
