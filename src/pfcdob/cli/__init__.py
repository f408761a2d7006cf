"""The ``pfcdob`` command line tool: one module per command.

Each command module has ``register(subparsers)``, which adds its parser and
sets ``func(args) -> int``; it imports what the command needs only when the
command runs, so ``pfcdob --help`` stays light. User errors are raised as
:class:`CLIError` and printed as one line with exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import math
import os
import re
import signal
import sys
import threading
import time
import typing
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

__all__ = ["COMMANDS", "CLIError", "RunFailed", "build_parser", "check_output_dir",
           "check_output_file", "check_outputs", "comma_floats", "launch_time", "main"]

#: command modules, in the order ``pfcdob --help`` lists them
COMMANDS = (
    "reproduce",
    "identify",
    "simulate",
    "run",
    "check",
    "serve_plant",
    "plot",
    "sweep",
    "export_c",
    "tune",
    "analyze",
    "studio",
    "hand",
)


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class RunFailed(Exception):
    """The command ran but failed (e.g. the run log could not be written): one line, status 1."""


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line (as every other error of the CLI)."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every command registered."""
    parser = _Parser(
        prog="pfcdob",
        description="Force control of soft pneumatic actuators by PFC with a disturbance observer.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"pfcdob.cli.{name}").register(sub)
    for p in (parser, *sub.choices.values()):
        # argparse's own pattern knows -3 and -0.396 but not -3.96e-1, -inf or
        # -0.02,0.02: those would be taken for options ("expected one argument")
        p._negative_number_matcher = NEGATIVE_NUMBERS
        for a in p._actions:
            if a.type is float:  # no option of any command means anything by nan or inf
                a.type = finite_float
    return parser


def given_options(parser: argparse.ArgumentParser, args: argparse.Namespace
                  ) -> dict[str, str]:
    """``dest -> how the user wrote it`` for each option of the command given a value
    other than its default (the positional arguments by their metavar)."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = {}
    for a in sub.choices[args.command]._actions:
        if a.dest in ("help", "func") or a.default == argparse.SUPPRESS:
            continue
        if getattr(args, a.dest, a.default) != a.default:
            out[a.dest] = a.option_strings[-1] if a.option_strings else (a.metavar or a.dest)
    return out


def refuse_unused(args: argparse.Namespace, uses: set[str], mode: str) -> None:
    """A one-line :class:`CLIError` naming every option given that ``mode`` does not use
    (an option either acts or is refused: it never silently does nothing)."""
    refuse_inert([opt for dest, opt in getattr(args, "given", {}).items() if dest not in uses],
                 f"with {mode}")


def refuse_inert(options: Sequence[str], why: str) -> None:
    """The one-line :class:`CLIError` of options that would have no effect ``why`` (``"with
    --design (...)"``, ``"without --out"``); nothing when ``options`` is empty."""
    if options:
        raise CLIError(f"{', '.join(options)}: no effect {why} (leave "
                       f"{'it' if len(options) == 1 else 'them'} out)")


def seed_int(text: str) -> int:
    """A ``--seed``: an integer >= 0 (numpy's generators take no negative seed; argparse's
    ``type``, so the message names the option)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return v


def finite_float(text: str) -> float:
    """An option's number: what :func:`float` reads, finite (argparse's ``type``)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return v


def rest_timeout(text: str) -> float:
    """A ``--rest-timeout``: finite and at least the window that judges rest
    (:data:`pfcdob.rest.WINDOW`; a shorter one would wait that long anyway)."""
    v = finite_float(text)
    from pfcdob.rest import WINDOW

    if v < WINDOW:
        raise argparse.ArgumentTypeError(f"must be at least {WINDOW:g} s (the window that "
                                         f"judges rest), got {text!r}")
    return v


def rest_timeout_at(value: float, ts: float) -> float:
    """``--rest-timeout`` at sample time ``ts``: at least the judged window (20 samples
    when that is longer than 0.5 s), else a one-line :class:`CLIError` naming it."""
    from pfcdob.rest import check_timeout

    try:
        return check_timeout(value, ts=ts)
    except ValueError as exc:
        raise CLIError(f"--rest-timeout: {exc}") from None


_NUM = (r"(?:(?:\d(?:_?\d)*)?\.\d(?:_?\d)*|\d(?:_?\d)*\.?)(?:e[-+]?\d(?:_?\d)*)?"
        r"|inf(?:inity)?|nan")
#: An argument that starts with ``-`` and is a number as :func:`float` reads it, or a
#: comma-separated list of them (``-3.96e-1``, ``-inf``, ``-0.02,0.02``): a value, never
#: an option, for every command's parser.
NEGATIVE_NUMBERS = re.compile(rf"^-(?:{_NUM})(?:,\s*(?:[-+]?(?:{_NUM}))?)*$", re.IGNORECASE)


def run_outcome(report: dict[str, Any], text: typing.Callable[[dict[str, Any]], str],
                json_path: str | None) -> int:
    """The end of ``pfcdob run`` (one channel or many): the start-up time into ``report``,
    ``text(report)`` (the report's lines) printed, the JSON written, and the exit status: 130
    interrupted, 0 when the verdict is ok, else 1 (a log that could not be written:
    :class:`RunFailed`)."""
    from pfcdob._jsonio import write_json

    first = report.get("first_sample_unix")
    report["startup_s"] = None if first is None else first - launch_time()
    print(text(report))
    if json_path:
        write_json(json_path, report)
    if report.get("log_error"):
        raise RunFailed(f"{report['log_error']}; stopped at sample {report['samples']}, "
                        f"safe command written: {report['safe_command_written']}")
    if report["stop_reason"] in ("SIGINT", "SIGTERM"):
        return 130
    # a fault, the watchdog or an operator's safe stop: the run did not complete, its
    # verdict failed (stopped early) and says why
    return 0 if report["verdict"]["ok"] else 1


def launch_time() -> float:
    """The process's start as ``time.time()`` (from ``/proc`` on Linux, 10 ms resolution).

    Elsewhere (or if ``/proc`` cannot be read) the time ``pfcdob.cli`` was imported.
    """
    try:
        fields = Path("/proc/self/stat").read_text().rpartition(")")[2].split()
        ticks = int(fields[19])  # field 22 of proc(5): starttime, clock ticks after boot
        boot = next(float(line.split()[1]) for line in Path("/proc/stat").read_text()
                    .splitlines() if line.startswith("btime "))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return _IMPORTED


_IMPORTED = time.time()


def check_output_file(path: str | Path, what: str) -> Path:
    """``path`` as a file the command can write, checked before any work, or :class:`CLIError`.

    Parameters
    ----------
    path : str or pathlib.Path
        The output file; its directory must exist (or be creatable) and be writable.
    what : str
        The option, for the message (``--report``).
    """
    if str(path).endswith(("/", os.sep)):  # Path() would drop the slash
        raise CLIError(f"{what} {path}: names a directory (it ends in /), expected a file")
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{what} {p}: is a directory, expected a file")
    check_output_dir(p.parent if str(p.parent) else Path("."), what, create=False)
    return p


def comma_floats(text: str, name: str) -> list[float]:
    """``"1,2,3"`` -> ``[1.0, 2.0, 3.0]`` for option ``name``, or a one-line :class:`CLIError`."""
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CLIError(f"{name} {text!r}: expected numbers separated by commas") from None
    if not vals:
        raise CLIError(f"{name}: no value given")
    if not all(math.isfinite(v) for v in vals):
        raise CLIError(f"{name} {text!r}: every value must be a finite number")
    return vals


def check_outputs(outputs: dict[str, str | Path | None], *,
                  inputs: dict[str, str | Path | None] | None = None,
                  overwrite: bool = False,
                  others: dict[str, str | Path | None] | None = None) -> dict[str, Path]:
    """Every output file checked before any work: nothing is destroyed, or :class:`CLIError`.

    The one check of every output path of every command. An output must not be an
    input, another output or one of ``others`` (the same file, also through a
    link), must not be a directory (or a name ending in ``/``), a FIFO or a
    device, and replaces an existing file only with ``overwrite``
    (``--overwrite``); its folder must be writable.

    Parameters
    ----------
    outputs : dict
        Option (``--save``) -> path; None entries are skipped.
    inputs : dict, optional
        Option or name -> path of the files the command reads.
    overwrite : bool
        Allow replacing existing output files.
    others : dict, optional
        Option -> path of other files the command creates itself (a control
        socket): only kept distinct from the outputs.

    Returns
    -------
    dict
        Option -> the path to write (a symlink's target).
    """
    from pfcdob._jsonio import writable_target

    def key(p: Path) -> str:
        return os.path.realpath(p)

    seen: dict[str, str] = {key(Path(v)): k for k, v in (inputs or {}).items() if v}
    for k, v in (others or {}).items():
        if v:
            seen.setdefault(key(Path(v)), k)
    out: dict[str, Path] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        p = Path(path)
        other = seen.get(key(p))
        if other is not None:
            kind = "the input" if other in (inputs or {}) else "also"
            raise CLIError(f"{what} {p} is {kind} {other}: writing it would destroy that; "
                           "choose another name")
        seen[key(p)] = what
        check_output_file(path, what)  # as given: a trailing / is part of what was meant
        try:
            target = writable_target(p)
        except OSError as exc:
            raise CLIError(f"{what} {p}: {exc.strerror}") from None
        if target.exists() and not overwrite:
            raise CLIError(f"{what} {p} exists: choose another name, or --overwrite to "
                           "replace it")
        out[what] = target
    return out


def check_output_dir(path: str | Path, what: str, *, create: bool = True) -> Path:
    """``path`` as a writable directory (created if ``create``), or :class:`CLIError`.

    Parameters
    ----------
    path : str or pathlib.Path
        The output directory.
    what : str
        The option, for the message (``--out``).
    create : bool
        Create it (and its parents) if missing.
    """
    p = Path(path)
    probe = p
    while not probe.exists():  # the nearest existing ancestor decides
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise CLIError(f"{what} {p}: {probe} is a file, expected a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise CLIError(f"{what} {p}: {probe} is not writable")
    if create:
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CLIError(f"{what} {p}: {exc.strerror or exc}") from None
    return p


def _os_error(exc: OSError) -> str:
    name = f": {exc.filename}" if exc.filename else ""
    if exc.errno == errno.ENOSPC:
        return f"the disk is full{name} (no space left on device); nothing half-written kept"
    return f"{exc.strerror or exc}{name}"


def status_on(args: argparse.Namespace) -> bool:
    """Whether ``run`` shows its live status line: ``--status``/``--no-status``, else
    when stderr is a terminal and not ``--quiet``."""
    if args.status is not None:
        return bool(args.status)
    return not args.quiet and sys.stderr.isatty()


@contextlib.contextmanager
def realtime_scope(args: argparse.Namespace) -> Iterator[dict[str, Any]]:
    """``--realtime-priority N``: the command's thread under SCHED_FIFO for the block
    (entered before anything moves; one line and exit 2 when the system refuses) and
    given back after it; yields the log header's ``scheduling``."""
    if args.realtime_priority is None:
        yield {"policy": "normal"}
        return
    from pfcdob._priority import realtime, restore

    try:
        before = realtime(args.realtime_priority)
    except (ValueError, PermissionError) as exc:
        raise CLIError(f"--realtime-priority {args.realtime_priority}: {exc}") from None
    try:
        yield {"policy": "SCHED_FIFO", "priority": args.realtime_priority}
    finally:
        restore(before)  # the caller's thread as it was (main() called in a program)


#: the variables by which a user chooses BLAS / OpenMP thread counts themselves
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                         "BLIS_NUM_THREADS")


@contextlib.contextmanager
def _one_blas_thread() -> Iterator[None]:
    """One BLAS thread for a command, unless the user chose a count (docs/performance.md).

    pfcdob's matrices are small (tens of states): a BLAS thread pool only spins on them,
    and on a busy PC its spinning threads wait for cores the other programs hold
    (``reproduce`` took 5-18x the CPU time beside two busy processes). The variables are
    set for the command (every BLAS loaded during it reads them, and its worker
    processes, Dask workers or a run the studio starts, inherit them) and restored after;
    the BLAS libraries already loaded (``main()`` called in a Python process that had
    numpy) are limited by threadpoolctl for the command's duration. The library itself
    (``import pfcdob``) never changes a host program's threads.
    """
    if any(os.environ.get(v) for v in BLAS_THREAD_VARIABLES):
        yield
        return
    # the variables, for every BLAS loaded from now on (scipy's own OpenBLAS is another
    # library than numpy's, loaded when a command first needs scipy.linalg: a limit set
    # on the libraries loaded before it does not reach it) and for the command's worker
    # processes; restored after the command
    names = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")  # not OMP: numba's threads
    saved = {v: os.environ.get(v) for v in names}
    for v in names:
        os.environ[v] = "1"
    try:
        if "numpy" not in sys.modules:
            yield
            return
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):  # the ones already loaded
            yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status.

    User errors and OS errors (a full disk, a read-only directory) are one line
    on stderr and exit status 2; Ctrl-C at any point is one line and 130; a closed
    stdout (``pfcdob simulate --json | head -1``) ends the command quietly, 141.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default ``sys.argv[1:]``).
    """
    command = "pfcdob"
    ending = _is_the_command()
    interrupts = _InterruptFlag()
    shown = warnings.showwarning

    def one_line(message: Any, category: Any, filename: str, lineno: int, file: Any = None,
                 line: str | None = None) -> None:
        # a library warning as the command's own: one line, not Python's two
        out = sys.stderr if file is None else file
        if out is None:  # no stderr (closed): nowhere to say it, as Python's own
            return
        text = " ".join(str(message).split())
        with contextlib.suppress(OSError):  # a closed pipe: as Python's own, say nothing
            print(f"{command}: warning: {text}", file=out)

    try:
        interrupts.install()
        warnings.showwarning = one_line
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, or a usage error argparse printed in one line
            return exc.code if isinstance(exc.code, int) else 2
        if args.command is None:
            parser.print_help()
            return 2
        command = f"pfcdob {args.command}"
        args.given = given_options(parser, args)
        with _one_blas_thread():
            status = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
        if interrupts.received and status != 130:
            # a Ctrl-C that some library code caught and dropped: still an interrupt
            print(f"{command}: interrupted", file=sys.stderr)
            return 130
        return status
    except CLIError as exc:
        print(f"{command}: error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"{command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away: say nothing, and keep Python's exit-time flush quiet
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as exc:
        print(f"{command}: error: {_os_error(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:
        # Ctrl-C in an import can surface as an ImportError (numpy's C extensions) or a
        # RuntimeError caused by it (a class body's __set_name__: numba's): an interrupt
        if interrupts.received and (isinstance(exc, ImportError) or _from_interrupt(exc)):
            print(f"{command}: interrupted", file=sys.stderr)
            return 130
        raise
    finally:
        while True:  # the handler first: a Ctrl-C as the command ends must not escape here
            try:
                interrupts.restore(ending=ending)
                break
            except KeyboardInterrupt:  # too late to stop anything: the command has ended
                interrupts.received = True
        warnings.showwarning = shown


def _is_the_command() -> bool:
    from pfcdob import _is_the_command as is_command

    return is_command()


def _from_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is among the exception's causes or contexts."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


class _InterruptFlag:
    """Record SIGINT (then raise KeyboardInterrupt as usual) while :func:`main` runs.

    A KeyboardInterrupt that lands where Python cannot raise it (a finalizer run
    by the garbage collector in the middle of an import, say) would be printed as
    "Exception ignored" with a traceback, and lost: the hook keeps it quiet and
    delivers the interrupt to the main thread again, where it can be raised.

    After an interrupt, the hook says nothing of a finalizer that fails while main() still
    runs: Ctrl-C in a library's constructor (llvmlite's, in numba's compiler) leaves an
    object half built, finalized as the interrupt unwinds (a busy suite saw its
    ``AttributeError`` as a traceback after the one line).

    C code may print an exception itself (``PyErr_Print``, through ``sys.excepthook``)
    and raise another: numba's ``_dispatcher`` does so when its import of
    ``numba._devicearray`` is interrupted, as does numpy's ``import_array`` in every C
    extension built on numpy, and raises ImportError, which :func:`main` reads as the
    interrupt. The interrupt it printed would be a traceback before the
    one line: while main() runs, ``sys.excepthook`` says nothing of a KeyboardInterrupt
    that this handler raised.
    """

    def __init__(self) -> None:
        self.received = False
        self._old: Any = None
        self._old_hook: Any = None
        self._old_excepthook: Any = None

    def install(self) -> None:
        """The hooks, then the SIGINT handler: :func:`main` calls it as the first step of
        its ``try``, so that every KeyboardInterrupt the handler raises is raised there
        (a Ctrl-C before it meets the handler that was in place: the console script's
        own, one line and 130)."""
        if threading.current_thread() is threading.main_thread():
            self._old_hook = sys.unraisablehook
            sys.unraisablehook = self._unraisable
            self._old_excepthook = sys.excepthook
            sys.excepthook = self._excepthook
            self._old = signal.getsignal(signal.SIGINT)  # known before a Ctrl-C can come
            signal.signal(signal.SIGINT, self._handler)

    def _handler(self, signum: int, frame: Any) -> None:
        self.received = True
        raise KeyboardInterrupt

    def _unraisable(self, info: Any) -> None:
        if isinstance(info.exc_value, KeyboardInterrupt):
            import _thread

            # from another thread, so that it is raised at the main thread's next step,
            # not here (where it would be unraisable again)
            timer = threading.Timer(0.01, _thread.interrupt_main)
            timer.daemon = True
            timer.start()
            return
        if self.received:  # an object the interrupt left half built, finalized on the way out
            return
        (self._old_hook or sys.__unraisablehook__)(info)

    def _excepthook(self, kind: type[BaseException], value: BaseException, tb: Any) -> None:
        if self.received and issubclass(kind, KeyboardInterrupt):
            return  # main() says "interrupted" itself
        (self._old_excepthook or sys.__excepthook__)(kind, value, tb)

    def restore(self, ending: bool = False) -> None:
        """Put back the SIGINT handler, the unraisable hook and ``sys.excepthook``.

        Parameters
        ----------
        ending : bool
            The process ends when :func:`main` returns (the console script). After an
            interrupt, the hook then stays quiet: a Ctrl-C can leave a library's object
            half built (llvmlite's, in the middle of numba's compiler), and its finalizer
            fails when the interpreter exits, a traceback after the one line the
            interrupt promised.
        """
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None
        if self._old_hook is not None:
            sys.unraisablehook = _quiet if (ending and self.received) else self._old_hook
            self._old_hook = None
        if self._old_excepthook is not None:
            sys.excepthook = self._old_excepthook
            self._old_excepthook = None


def _quiet(info: Any) -> None:
    """An unraisable hook that says nothing (the process is ending after an interrupt)."""


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
