"""Output directories that are never mixed or half-replaced.

A command that writes a directory of results (``reproduce``, ``sweep``, ``tune``)
writes them into a private staging directory inside it
(``NAME/.pfcdob-staging-XXXXXXXX``: the same file system, so every move is a
rename) and, once complete, commits them under a lock (``NAME/.pfcdob.lock``):

1. every destination is checked first (no directory where a file goes, no file
   where a folder goes): a commit that cannot finish does not start;
2. each file is moved into place by a rename;
3. the files of the previous pfcdob run that this one did not write are removed
   (the directory's manifest, ``NAME/.pfcdob-manifest.json``, lists what pfcdob
   wrote there, relative paths inside ``NAME`` only), and so are the outputs the
   run declares but did not write this time (an old ``design.toml`` after a tune
   that verified nothing); then folders those files left empty;
4. the new manifest is written.

Files pfcdob did not write are left alone. While a run writes into ``NAME`` it
holds a lock on the directory itself (released when it ends, also by a crash; no
file is left behind): a second run into the same directory at the same time
refuses at once, in one line, naming the first one's process (its staging
directory carries its process id). So two runs into one directory never interleave (and
commits are serialised besides), an interrupted or failed
run replaces nothing (what it finished is kept as ``NAME.interrupted``), a reused
directory holds only the current run's results, and existing results are
replaced only with ``overwrite`` (``--overwrite``).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path, PurePosixPath

__all__ = ["MANIFEST", "OutputExists", "existing_results", "staged_output"]

MANIFEST = ".pfcdob-manifest.json"
LOCK = ".pfcdob.lock"
STAGING = ".pfcdob-staging-"


class OutputExists(FileExistsError):
    """The directory holds results that only ``overwrite`` may replace, or is in the way."""


def _inside(name: str) -> bool:
    """A relative path that stays inside its directory."""
    p = PurePosixPath(name)
    return bool(name) and not p.is_absolute() and ".." not in p.parts


def _manifest(out: Path) -> list[str]:
    try:
        names = json.loads((out / MANIFEST).read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    if not isinstance(names, list):
        return []
    return [n for n in names if isinstance(n, str) and _inside(n)]


def existing_results(out: str | Path, names: tuple[str, ...] = ()) -> list[str]:
    """Results in ``out`` a new run would replace: its manifest's files and ``names`` there."""
    out = Path(out)
    if not out.is_dir():
        return []
    found = [n for n in _manifest(out) if (out / n).exists()]
    found += [n for n in names if _inside(n) and (out / n).exists() and n not in found]
    return found


def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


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


def _clash(msg: str, out: Path, what: str) -> OutputExists:
    return OutputExists(f"{what} {out}: {msg}")


def _check_destinations(out: Path, new: list[str], what: str) -> None:
    """Step 1: every file can be moved into place (nothing is touched yet)."""
    for name in new:
        parts = PurePosixPath(name).parts
        for i in range(1, len(parts)):
            folder = out.joinpath(*parts[:i])
            if folder.exists() and not folder.is_dir():
                raise _clash(f"{'/'.join(parts[:i])} is a file where the results need a "
                             "folder: move it away", out, what)
        dest = out / name
        if dest.is_dir() and not dest.is_symlink():
            raise _clash(f"{name} is a folder where the results need a file: move it away",
                         out, what)


def _commit(stage: Path, out: Path, overwrite: bool, what: str,
            names: tuple[str, ...]) -> None:
    from pfcdob._jsonio import atomic_open

    with _locked(out):
        new = _files(stage)
        clash = existing_results(out, tuple(new))
        if clash and not overwrite:
            raise _clash(f"already holds results ({', '.join(clash[:3])}"
                         f"{', ...' if len(clash) > 3 else ''}): choose another directory, "
                         "or --overwrite to replace them", out, what)
        _check_destinations(out, new, what)
        old = [n for n in _manifest(out) if n not in new]
        old += [n for n in names if _inside(n) and n not in new and n not in old]
        for name in new:
            dest = out / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / name, dest)
        for name in old:
            with contextlib.suppress(OSError):
                if (out / name).is_file() or (out / name).is_symlink():
                    (out / name).unlink()
        for name in old:  # folders the old files leave empty (and only those)
            parent = PurePosixPath(name).parent
            while str(parent) not in ("", "."):
                with contextlib.suppress(OSError):
                    (out / parent).rmdir()  # fails, harmlessly, when not empty
                parent = parent.parent
        with atomic_open(out / MANIFEST, "w", encoding="utf-8") as fh:
            fh.write(json.dumps({"files": new}, indent=1) + "\n")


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
        Files the run may write: checked before any work (besides the manifest's),
        and removed at the commit when the run did not write them this time.

    Yields
    ------
    pathlib.Path
        The staging directory to write into.

    Raises
    ------
    OutputExists
        Before any work, or at the commit, when ``out`` holds results and
        ``overwrite`` is false, or something is in the way of the results.
    """
    out = Path(os.path.realpath(out))  # "." has a name, and a symlink its target
    clash = existing_results(out, names)
    if clash and not overwrite:
        raise _clash(f"already holds results ({', '.join(clash[:3])}"
                     f"{', ...' if len(clash) > 3 else ''}): choose another directory, "
                     "or --overwrite to replace them", out, what)
    out.mkdir(parents=True, exist_ok=True)
    with _run_lock(out, what):
        stage = Path(tempfile.mkdtemp(dir=out, prefix=f"{STAGING}{os.getpid()}-"))
        try:
            yield stage
            _commit(stage, out, overwrite, what, names)
        except BaseException:
            kept = out.with_name(out.name + ".interrupted")
            with contextlib.suppress(OSError):
                if any(stage.iterdir()):
                    shutil.rmtree(kept, ignore_errors=True)
                    shutil.move(str(stage), str(kept))  # a rename, or a copy across devices
            raise
        finally:
            shutil.rmtree(stage, ignore_errors=True)


@contextlib.contextmanager
def _run_lock(out: Path, what: str) -> Iterator[None]:
    """Hold ``out``'s run lock for the run, or refuse at once: another run holds it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: the commit lock alone
        yield
        return
    fd = os.open(out, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pids = sorted({p.name[len(STAGING):].split("-")[0] for p in out.glob(STAGING + "*")
                           if p.name[len(STAGING):].split("-")[0].isdigit()})
            who = f" (process {', '.join(pids)})" if pids else ""
            raise _clash(f"another pfcdob run{who} is writing its results there now: wait "
                         "for it to end, or choose another directory", out, what) from None
        yield
    finally:
        os.close(fd)  # releases the lock
