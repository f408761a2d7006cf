"""Starting the console script in a subprocess, with a readiness signal of its own."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def start_when_imported(argv: list[str], env: dict | None = None, **kw) -> subprocess.Popen:
    """Start the console script and return once ``pfcdob`` is imported (its handler is in).

    The readiness signal is the child's own: Python's import-time report
    (``PYTHONPROFILEIMPORTTIME``, on stderr) prints a module's line when its import ends.
    So the delay before a signal counts from that moment, not from the spawn: on a busy
    machine the interpreter's own start-up can take longer than any fixed sleep.
    """
    script = Path(sys.executable).with_name("pfcdob")  # the installed console script
    env = {**os.environ, "MPLBACKEND": "Agg", **(env or {}), "PYTHONPROFILEIMPORTTIME": "1"}
    p = subprocess.Popen([sys.executable, str(script), *argv], env=env,
                         stderr=subprocess.PIPE, text=True, **kw)
    for line in p.stderr:  # "import time: self | cumulative | <indent by depth>pfcdob"
        if line.startswith("import time:") and line.rsplit("|", 1)[-1].strip() == "pfcdob":
            return p
    raise AssertionError(f"the child ended before importing pfcdob (status {p.wait()})")


def not_import_time(err: str) -> list[str]:
    """The non-empty lines of a child's stderr, less Python's import-time report."""
    return [ln for ln in err.strip().splitlines()
            if ln.strip() and not ln.startswith("import time:")]
