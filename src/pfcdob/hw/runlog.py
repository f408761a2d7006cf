"""The append-only run log: a CSV written as the run goes, safe against crashes."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pfcdob._jsonio import jsonable

__all__ = ["LOG_COLUMNS", "LOG_FORMAT", "LogWriteError", "RunLog", "read_log_header"]

LOG_FORMAT = "pfcdob-run-log 1"
#: Columns of the run log: the run signals of :data:`pfcdob.loop.SIGNALS`, then the extras.
LOG_COLUMNS = ("t", "r", "y", "u", "d_hat", "prediction", "model_output",
               "k", "t_wall", "lateness", "compute", "fault", "action")


class LogWriteError(OSError):
    """Writing the run log failed (a full disk, an I/O error); the file ends at a whole line."""


def _fmt(v: float) -> str:
    return repr(float(v))


class RunLog:
    """Append-only CSV run log, written as the run goes.

    Layout: ``# pfcdob-run-log 1``, ``# config: {JSON}``, ``# model: {JSON}``,
    the header line :data:`LOG_COLUMNS`, one row per sample, and at the end
    ``# report: {JSON}``. Rows are buffered in memory as complete lines and
    written with one unbuffered ``write`` of whole lines at least every
    ``flush_interval`` s (and ``os.fsync``-ed if ``fsync``), so a crash or
    ``kill -9`` leaves a file that parses up to the last flush and never ends
    in a partial line. :meth:`pfcdob.ClosedLoopResult.from_csv` reads it.

    Parameters
    ----------
    path : str or pathlib.Path
        The log file; missing parent directories are created.
    config : dict
        The run's configuration, written as JSON in the ``# config:`` line.
    model : dict or None
        The controller's model, written in the ``# model:`` line (``null`` if None).
    flush_interval : float
        Longest time in s rows stay in memory, in (0, 0.1] (default 0.1 s):
        what a crash can lose.
    fsync : bool
        ``os.fsync`` after each write (survives a power loss; slower).
    overwrite : bool
        Truncate an existing file instead of refusing it.
    clock : callable
        Clock in s for the flush interval (default ``time.perf_counter``).
    writer : callable
        ``writer(fd, data) -> bytes written``, default ``os.write`` (tests inject
        one that fails on demand, as a full disk does).
    columns : sequence of str
        The header line's columns (default :data:`LOG_COLUMNS`; a multi-channel run
        has its own: :func:`pfcdob.hw.multichannel.bank_log_columns`).

    Raises
    ------
    FileExistsError
        If ``path`` exists and ``overwrite`` is false.
    ValueError
        If ``flush_interval`` is not in (0, 0.1].
    LogWriteError
        From any write that fails (``ENOSPC``, ``EIO``...): what the failed write
        had put in the file is cut off again, so the file still ends at a whole
        line; the queued rows are dropped and later writes raise the same error.
    """

    def __init__(self, path: str | Path, config: dict[str, Any], model: dict[str, Any] | None,
                 *, flush_interval: float = 0.1, fsync: bool = False, overwrite: bool = False,
                 clock: Callable[[], float] = time.perf_counter,
                 writer: Callable[[int, bytes], int] = os.write,
                 columns: Sequence[str] = LOG_COLUMNS) -> None:
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists (the log is append-only: choose a new "
                                  "name or allow overwriting)")
        if not (math.isfinite(flush_interval) and 0 < flush_interval <= 0.1):
            raise ValueError(f"flush_interval must be in (0, 0.1] s, got {flush_interval!r}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval = flush_interval
        self.fsync = fsync
        self._clock = clock
        self._writer = writer
        self._size = 0  # bytes in the file, all of them whole lines
        self.error: LogWriteError | None = None
        self._fd: int | None = _open_exclusive(self.path, overwrite)
        self._rows: list[str] = []
        self.rows_written = 0
        head = [f"# {LOG_FORMAT}",
                f"# config: {json.dumps(jsonable(config), sort_keys=True)}",
                f"# model: {json.dumps(jsonable(model), sort_keys=True)}",
                ",".join(columns)]
        self._write("\n".join(head) + "\n")
        self._last_flush = clock()

    def _write(self, text: str) -> None:
        if self.error is not None:
            raise self.error
        data = text.encode()
        nbytes = len(data)
        try:
            while data:
                n = self._writer(self._fd, data)
                data = data[n:]
            if self.fsync:
                os.fsync(self._fd)
        except OSError as exc:
            self._rows.clear()
            self.error = LogWriteError(exc.errno, f"writing the run log {self.path} failed: "
                                       f"{exc.strerror or exc}")
            try:  # cut what the failed write left, so the file ends at a whole line
                os.ftruncate(self._fd, self._size)
            except OSError:
                pass
            raise self.error from None
        self._size += nbytes

    def append(self, row: Sequence[Any]) -> None:
        """Queue one row; writes the queued rows when ``flush_interval`` has passed.

        Parameters
        ----------
        row : sequence
            Values in the columns' order: numbers (written with
            ``repr(float(v))``, so exactly) or strings (written as they are).
        """
        self._rows.append(",".join(v if isinstance(v, str) else _fmt(v) for v in row) + "\n")
        if self._clock() - self._last_flush >= self.flush_interval:
            self.flush()

    def flush(self) -> None:
        """Write the queued rows now, in one ``write`` (``os.fsync``-ed if ``fsync``)."""
        if self._rows and self._fd is not None:
            self._write("".join(self._rows))
            self.rows_written += len(self._rows)
            self._rows.clear()
        self._last_flush = self._clock()

    def close(self, report: dict[str, Any] | None = None) -> None:
        """Write the queued rows, the report line, and close the file (idempotent).

        Parameters
        ----------
        report : dict, optional
            The run's report, written as the final ``# report:`` JSON line.
        """
        if self._fd is None:
            return
        try:
            if self.error is None:
                self.flush()
            if report is not None:
                self.error = None  # the report line is worth one more try (it may fit)
                self._write(f"# report: {json.dumps(jsonable(report), sort_keys=True)}\n")
        finally:
            os.close(self._fd)
            self._fd = None


def _open_exclusive(path: Path, overwrite: bool) -> int:
    """The log's descriptor, for appending, held by this run alone.

    Without ``overwrite`` the file is created (``O_EXCL``: a file that appeared
    meanwhile is not taken over); with it, an existing file is truncated only
    once this run holds its lock, so a log another run is writing is never cut.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (0 if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o644)
    except FileExistsError:
        raise FileExistsError(f"{path} exists (the log is append-only: choose a new name "
                              "or allow overwriting)") from None
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no advisory lock
        fcntl = None
    if fcntl is not None:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise FileExistsError(f"{path} is being written by another run") from None
    if overwrite:
        os.ftruncate(fd, 0)
    return fd


def read_log_header(path: str | Path) -> dict[str, Any]:
    """The ``#`` JSON lines of a run log: ``{"config": ..., "model": ..., "report": ...}``.

    Parameters
    ----------
    path : str or pathlib.Path
        A log written by :class:`RunLog`.

    Returns
    -------
    dict
        The lines found, parsed; a line that does not parse (a truncated log)
        gives None, a missing one (no report after a crash) no key.
    """
    out: dict[str, Any] = {}
    with Path(path).open() as fh:
        for line in fh:
            if not line.startswith("# "):
                continue
            key, sep, rest = line[2:].partition(": ")
            if sep and key in ("config", "model", "report"):
                try:
                    out[key] = json.loads(rest)
                except ValueError:
                    out[key] = None
    return out
