"""JSON output, written once: NaN and infinities become ``null``, files are replaced atomically.

:func:`atomic_open` is the one way pfcdob writes an output file: a staging file
of a unique name next to it (``.NAME.XXXXXXXX.part``, so two writers never
share one), flushed to disk and renamed into place when complete, removed if
writing fails (a full disk leaves the old file, or none, never half of a new
one). A symlink is written through (its target is replaced, the link stays); a
FIFO, a device or a directory in the way is refused (:func:`writable_target`).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_open", "dumps", "jsonable", "writable_target", "write_json"]


def jsonable(x: Any) -> Any:
    """``x`` with NaN/inf as ``None``, numpy scalars and arrays as Python, paths as strings.

    Dict keys become strings, tuples lists; anything else unknown is its ``repr``.

    >>> jsonable({"a": float("nan"), 1: (np.float64(2.5), np.int64(3))})
    {'a': None, '1': [2.5, 3]}
    """
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [jsonable(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, bool | int | float | str):
        return x
    if isinstance(x, Path):
        return str(x)
    return repr(x)


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`jsonable` ``(obj)``: valid JSON whatever the numbers."""
    return json.dumps(jsonable(obj), allow_nan=False, **kwargs)


#: how atomic_open opens its staging file (tests replace it to fill the disk)
_fdopen = os.fdopen


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the process's umask, read once at import (reading it sets it: not from threads later)
_UMASK = _read_umask()


def writable_target(path: str | Path) -> Path:
    """The file a write to ``path`` replaces: ``path``, or a symlink's final target.

    Raises
    ------
    IsADirectoryError
        If it is a directory.
    OSError
        If it exists and is not a regular file (a FIFO, a device, a socket):
        replacing it with a file would destroy it.
    """
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    try:
        st = target.stat()
    except FileNotFoundError:
        return target
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, "is a directory, expected a file", str(path))
    if not stat.S_ISREG(st.st_mode):
        raise OSError(errno.EINVAL, "is not a regular file (a FIFO, device or socket): "
                      "pfcdob writes regular files only", str(path))
    return target


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """Write ``path`` through a unique staging file: renamed into place on success.

    On any error (a full disk, an exception, Ctrl-C) the staging file is
    removed and ``path`` stays as it was. See the module docstring.

    Parameters
    ----------
    path : str or pathlib.Path
        The file to (re)place; a symlink's target is replaced.
    mode : str
        ``"w"`` (text) or ``"wb"``.
    **kwargs
        Passed to :func:`open` (``newline``, ``encoding``).
    """
    target = writable_target(path)
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.",
                                    suffix=".part")
    tmp = Path(tmp_name)
    try:
        try:
            mode_bits = stat.S_IMODE(target.stat().st_mode)  # keep an existing file's mode
        except FileNotFoundError:
            mode_bits = 0o666 & ~_UMASK
        os.fchmod(fd, mode_bits)
        with _fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (:func:`atomic_open`).

    Nothing is left behind when writing fails (e.g. a full disk): the old file,
    if any, stays as it was.
    """
    text = dumps(obj, indent=indent) + "\n"  # before opening: an unserialisable obj writes nothing
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(text)
    return Path(path)
