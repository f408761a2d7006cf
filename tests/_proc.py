"""Starting the console script in a subprocess, with a readiness signal of its own."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

#: the line ``Child(..., script=False)`` prints once main() is imported
READY = "pfcdob-test: ready"


class Child:
    """A ``pfcdob`` process whose stderr is drained from the start by a thread.

    Python's import-time report (``PYTHONPROFILEIMPORTTIME``, on stderr, inherited by the
    command's worker processes) prints a module's line when its import ends; the line
    of ``pfcdob`` is the readiness signal: from then on pfcdob's SIGINT handler is in.
    With ``script=False`` the child is ``main()`` behind a line of its own instead.
    ``ready=(module, n)``: ready at the n-th import report of ``module`` instead (the
    report reaches worker processes too: the second ``pfcdob.sweep`` is a worker's, as it
    unpickles its first task).
    Draining stderr at once keeps a full pipe from blocking the child (or its workers)
    in a write while the test waits.
    """

    def __init__(self, argv: list[str], env: dict | None = None, script: bool = True,
                 ready: tuple[str, int] = ("pfcdob", 1), **kw) -> None:
        env = {**os.environ, "MPLBACKEND": "Agg", **(env or {})}
        if script:  # the installed console script, ready when its import report says so
            cmd = [sys.executable, str(Path(sys.executable).with_name("pfcdob")), *argv]
            env["PYTHONPROFILEIMPORTTIME"] = "1"
        else:  # main() behind a line of our own (the report would reach worker processes)
            cmd = [sys.executable, "-c", "import sys; from pfcdob.cli import main; "
                   f"sys.stderr.write({READY!r} + '\\n'); sys.stderr.flush(); "
                   "sys.exit(main(sys.argv[1:]))", *argv]
        # a terminal's Ctrl-C meets a default SIGINT: a parent that ignores it (some earlier
        # test in this process may leave it so) would hand the child an ignored SIGINT
        # (kept across exec), and pfcdob rightly leaves an ignored SIGINT alone at start
        self.parent_sigint = signal.getsignal(signal.SIGINT)
        fix = (self.parent_sigint is signal.SIG_IGN
               and threading.current_thread() is threading.main_thread())
        if fix:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            self.popen = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True,
                                          **kw)
        finally:
            if fix:
                signal.signal(signal.SIGINT, self.parent_sigint)
        self.pid = self.popen.pid
        self._lines: list[str] = []
        self._want, self._count = ready
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stderr:
            self._lines.append(line)
            # "import time: self | cumulative | <indent by depth>pfcdob"
            if line.startswith("import time:") and line.rsplit("|", 1)[-1].strip() == self._want:
                self._count -= 1
            if line.rstrip("\n") == READY or self._count == 0:
                self._ready.set()
        self._ready.set()  # the child ended (a failure the caller sees in the status)

    def wait_ready(self, timeout: float = 120.0) -> None:
        assert self._ready.wait(timeout), "the child did not import pfcdob in time"
        assert self.popen.poll() is None, f"the child ended early: {self.stderr()}"

    def send_signal(self, sig: int) -> None:
        self.popen.send_signal(sig)

    def finish(self, timeout: float = 120.0) -> tuple[int, str]:
        """Wait for the child and for the end of its stderr: ``(status, stderr)``."""
        rc = self.popen.wait(timeout)
        self._reader.join(timeout)
        return rc, self.stderr()

    def stderr(self) -> str:
        return "".join(ln for ln in self._lines if ln.rstrip("\n") != READY)


def start_when_imported(argv: list[str], env: dict | None = None, script: bool = True,
                        ready: tuple[str, int] = ("pfcdob", 1), **kw) -> Child:
    """Start ``pfcdob ARGV`` and return once it has imported pfcdob (see :class:`Child`).

    So a delay before a signal counts from that moment, not from the spawn: on a busy
    machine the interpreter's own start-up can take longer than any fixed sleep.
    """
    child = Child(argv, env, script, ready, **kw)
    child.wait_ready()
    return child


def not_import_time(err: str) -> list[str]:
    """The non-empty lines of a child's stderr, less Python's import-time report."""
    return [ln for ln in err.strip().splitlines()
            if ln.strip() and not ln.startswith("import time:")]
