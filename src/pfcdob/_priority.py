"""Scheduling priorities: background work below a real-time loop, and the loop above.

The studio recomputes a design (its experiments, a population of fingers) while a
``pfcdob run`` may be live on the same cores. Those computations are background work:
they run on one worker thread whose nice value is raised (Linux keeps a nice value per
thread, and the threads that thread starts, numba's among them, inherit it), so that
when the cores are short the scheduler gives them to the loop first. Raising one's own
nice value needs no privilege; where the platform has no per-thread nice value
(macOS, Windows) the worker runs at the normal priority.
"""

from __future__ import annotations

import contextlib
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


def _background_thread() -> None:
    """The worker's set-up: its nice value raised, and its numba parallel regions on one
    thread (numba's count is per launching thread): background work takes one core at
    most, leaving the others to the loop."""
    lower_this_thread()
    if BACKGROUND_NICE > 0:
        import numba

        with contextlib.suppress(ValueError):  # (a worker must start whatever numba says)
            numba.set_num_threads(1)


def background_executor(name: str) -> ThreadPoolExecutor:
    """One worker thread at :data:`BACKGROUND_NICE` (:func:`lower_this_thread`), whose
    numba parallel regions run on one thread."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix=name,
                              initializer=_background_thread)


def realtime(priority: int) -> tuple[int, int]:
    """Run the calling thread under the real-time FIFO policy at ``priority`` (Linux).

    The threads and processes it starts afterwards inherit the policy (the run's
    empty-loop baseline among them). A paced loop under ``SCHED_FIFO`` is woken ahead
    of every normal process (a browser, the studio, a compile), so their load no
    longer makes it late; it still sleeps each period, and Linux keeps 5 % of every
    second for the others (``sched_rt_runtime_us``). An unprivileged user needs an
    ``rtprio`` limit of at least ``priority`` (``/etc/security/limits.conf``,
    ``ulimit -r``) or ``CAP_SYS_NICE``.

    Parameters
    ----------
    priority : int
        1 to 99 (the FIFO policy's range).

    Returns
    -------
    tuple of int
        The policy and priority it replaced, for :func:`restore`.

    Raises
    ------
    ValueError
        For a priority outside 1..99, or a platform without the FIFO policy.
    PermissionError
        When the system refuses it (the message says what to raise).
    """
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ValueError(f"the real-time priority must be an integer from 1 to 99, got "
                         f"{priority!r}")
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        raise ValueError("real-time scheduling (SCHED_FIFO) is Linux's: not on this platform")
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise PermissionError(
            f"the system refused real-time priority {priority} (SCHED_FIFO): raise this "
            "user's rtprio limit (/etc/security/limits.conf, ulimit -r) to at least "
            f"{priority}, or grant CAP_SYS_NICE") from None
    return before


def restore(before: tuple[int, int]) -> None:
    """Put the calling thread back under the policy and priority :func:`realtime` replaced."""
    os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
