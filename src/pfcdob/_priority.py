"""Background work at a lower scheduling priority than a real-time loop beside it.

The studio recomputes a design (its experiments, a population of fingers) while a
``pfcdob run`` may be live on the same cores. Those computations are background work:
they run on one worker thread whose nice value is raised (Linux keeps a nice value per
thread, and the threads that thread starts, numba's among them, inherit it), so that
when the cores are short the scheduler gives them to the loop first. Raising one's own
nice value needs no privilege; where the platform has no per-thread nice value
(macOS, Windows) the worker runs at the normal priority.
"""

from __future__ import annotations

import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

#: how much less the background worker weighs than a normal thread (nice +10: about a
#: tenth of a normal thread's CPU share when both want a core, in Linux's CFS)
BACKGROUND_NICE = 10


def lower_this_thread(increment: int | None = None) -> bool:
    """Raise the calling thread's nice value by ``increment`` (default
    :data:`BACKGROUND_NICE`); True if it was.

    Linux only (a thread id is a task there); elsewhere, or when refused, nothing
    changes and False is returned.
    """
    increment = BACKGROUND_NICE if increment is None else increment
    if not sys.platform.startswith("linux") or increment <= 0:
        return False
    tid = threading.get_native_id()
    try:
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + int(increment)))
    except OSError:
        return False
    return True


def background_executor(name: str) -> ThreadPoolExecutor:
    """One worker thread at :data:`BACKGROUND_NICE` (:func:`lower_this_thread`)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix=name,
                              initializer=lower_this_thread)
