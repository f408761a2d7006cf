"""Output directories that are never mixed or half-replaced.

A command that writes a directory of results (``reproduce``, ``sweep``, ``tune``)
writes them into a private staging directory next to it
(``.NAME.staging-XXXXXXXX``) and, once complete, commits them under a lock
(``NAME/.pfcdob.lock``): each file is moved into place by a rename, the files of
the previous pfcdob run that this one did not write are removed (the directory's
manifest, ``NAME/.pfcdob-manifest.json``, lists what pfcdob wrote there), and
files pfcdob did not write are left alone. So:

- two runs into one directory never interleave: each stages apart, commits
  are serialised, and the directory ends as the last commit left it;
- an interrupted or failed run replaces nothing: its staging directory is kept
  as ``NAME.interrupted`` (what it finished) and the complete result stays;
- a reused directory holds only the current run's results, never stale files
  of another configuration;
- existing results are replaced only with ``overwrite`` (``--overwrite``).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["MANIFEST", "OutputExists", "existing_results", "staged_output"]

MANIFEST = ".pfcdob-manifest.json"
LOCK = ".pfcdob.lock"


class OutputExists(FileExistsError):
    """The directory holds results that only ``overwrite`` may replace."""


def _manifest(out: Path) -> list[str]:
    try:
        names = json.loads((out / MANIFEST).read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    return [str(n) for n in names if isinstance(n, str) and ".." not in Path(n).parts]


def existing_results(out: str | Path, names: tuple[str, ...] = ()) -> list[str]:
    """Results in ``out`` a new run would replace: its manifest's files and ``names`` there."""
    out = Path(out)
    if not out.is_dir():
        return []
    found = [n for n in _manifest(out) if (out / n).exists()]
    found += [n for n in names if (out / n).exists() and n not in found]
    return found


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    fd = os.open(out / LOCK, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        try:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX)  # waits for another commit to finish
        except ImportError:  # pragma: no cover - not POSIX
            pass
        yield
    finally:
        os.close(fd)


def _commit(stage: Path, out: Path, overwrite: bool, what: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        new = _files(stage)
        clash = existing_results(out, tuple(new))
        if clash and not overwrite:
            raise OutputExists(f"{what} {out} already holds results ({', '.join(clash[:3])}"
                               f"{', ...' if len(clash) > 3 else ''}): choose another "
                               "directory, or --overwrite to replace them")
        for name in _manifest(out):
            if name not in new:
                with contextlib.suppress(OSError):
                    (out / name).unlink()
        for name in new:
            dest = out / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.is_dir() and not dest.is_symlink():
                shutil.rmtree(dest)
            os.replace(stage / name, dest)
        from pfcdob._jsonio import atomic_open

        with atomic_open(out / MANIFEST, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"files": new}, indent=1) + "\n")
        for d in sorted((p for p in out.rglob("*") if p.is_dir()), reverse=True):
            if not any(d.iterdir()):
                with contextlib.suppress(OSError):
                    d.rmdir()  # a folder emptied of the old run's files


@contextlib.contextmanager
def staged_output(out: str | Path, *, overwrite: bool = False, what: str = "--out",
                  names: tuple[str, ...] = ()) -> Iterator[Path]:
    """Stage a directory of results; commit it into ``out`` on success (module docstring).

    Parameters
    ----------
    out : str or Path
        The output directory (created if missing).
    overwrite : bool
        Allow replacing results already there.
    what : str
        The option, for messages.
    names : tuple of str
        Files the run will write, checked before any work (besides the manifest's).

    Yields
    ------
    pathlib.Path
        The staging directory to write into.

    Raises
    ------
    OutputExists
        Before any work, or at the commit, when ``out`` holds results and
        ``overwrite`` is false.
    """
    out = Path(out)
    clash = existing_results(out, names)
    if clash and not overwrite:
        raise OutputExists(f"{what} {out} already holds results ({', '.join(clash[:3])}"
                           f"{', ...' if len(clash) > 3 else ''}): choose another directory, "
                           "or --overwrite to replace them")
    parent = out.parent if str(out.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=parent, prefix=f".{out.name}.staging-"))
    try:
        yield stage
        _commit(stage, out, overwrite, what)
    except BaseException:
        kept = out.with_name(out.name + ".interrupted")
        with contextlib.suppress(OSError):
            if any(stage.iterdir()):
                shutil.rmtree(kept, ignore_errors=True)
                os.replace(stage, kept)
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)
