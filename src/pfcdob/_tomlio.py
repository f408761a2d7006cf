"""Reading a TOML file with one-line errors (model, design and bench files)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


def read_toml(path: str | Path, kind: str, error: type[Exception]) -> tuple[dict[str, Any], str]:
    """``(document, text)`` of a TOML file; ``error`` of one line naming the file otherwise.

    Parameters
    ----------
    path : str or Path
        The file.
    kind : str
        What it is, for the message ("model", "bench", ...).
    error : type
        The exception to raise (its message names the file).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{p}: no such {kind} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{p}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML: {exc}") from None
