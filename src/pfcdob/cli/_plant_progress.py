"""The progress line of a command that moves the actuator: plant time done, planned, left.

A test on a real plant runs in real time, so its length is known before it starts: the
planned experiments' seconds. The line shows the plant time elapsed, the planned total
and what is left of it (``planned - elapsed``, never an estimate from the speed so far);
a phase of unknown length (waiting for the force to come to rest) says so and how long
it may take at most.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["plant_progress"]

#: a command that moves the actuator for longer than this shows its progress
MIN_SECONDS = 2.0


@contextlib.contextmanager
def plant_progress(what: str, planned: float, *, enabled: bool = True
                   ) -> Iterator[Callable[..., None]]:
    """A progress line on stderr; yields ``tick(done_s, phase=None, total=None)``.

    Parameters
    ----------
    what : str
        The command's name, first on the line.
    planned : float
        The planned plant time in s (the line's total).
    enabled : bool
        False, or ``planned`` at most :data:`MIN_SECONDS`: no line (``tick`` does nothing).
    """
    if not enabled or planned <= MIN_SECONDS:
        yield lambda done, phase=None, total=None: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn

    console = Console(stderr=True)
    cols: list[Any] = [TextColumn(f"[bold]{what}[/]"), TextColumn("{task.description}"),
                       BarColumn(),
                       TextColumn("{task.completed:5.1f} of {task.total:.1f} s plant time, "
                                  "{task.fields[left]}")]
    with Progress(*cols, console=console, transient=True) as prog:
        task = prog.add_task("", total=planned, left=f"{planned:.1f} s left")

        def tick(done: float, phase: str | None = None, total: float | None = None) -> None:
            """``done`` s of plant time so far; a new ``phase`` name; a new planned
            ``total`` (a phase of unknown length ran longer than planned)."""
            kw: dict[str, Any] = {}
            if total is not None:
                kw["total"] = total
            top = total if total is not None else (prog.tasks[0].total or planned)
            shown = min(done, top)
            kw.update(completed=shown, left=f"{max(top - shown, 0.0):.1f} s left")
            if phase is not None:
                kw["description"] = phase
            prog.update(task, **kw)

        try:
            yield tick
        finally:
            sys.stderr.flush()
