"""The identification step test through a backend, paced in real time.

A remote plant is not a Python object that steps when asked: it runs on in
real time. :class:`PacedPlant` makes a backend look like a plant (``ts``,
``output``, ``step(u)``, ``reset()``) by writing the command and waiting for
the next period before reading, so that the one step test,
:func:`pfcdob.identify.step_test`, runs unchanged on hardware.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np

from pfcdob.hw.backends import Backend, BackendError
from pfcdob.hw.runner import Pacer
from pfcdob.identify import StepTestData, step_test

__all__ = ["PacedPlant", "step_test_realtime"]


class PacedPlant:
    """A backend seen as a plant: ``step(u)`` writes ``u`` and returns the next sample.

    Parameters
    ----------
    backend : Backend
        The connection to the plant.
    ts : float
        Sample time in s.
    spin : float
        Busy-wait before each deadline in s.

    Notes
    -----
    A sample that cannot be read (timeout, bad packet, disconnection) is
    ``nan``; :func:`step_test_realtime` drops those samples.
    """

    def __init__(self, backend: Backend, ts: float, spin: float = 0.0003) -> None:
        self.backend = backend
        self.ts = float(ts)
        self._pacer = Pacer(self.ts, spin)
        self.output = math.nan

    def _read(self) -> float:
        try:
            return float(self.backend.read(0.3 * self.ts))
        except (BackendError, TypeError, ValueError):
            return math.nan

    def reset(self) -> None:
        """Start the pacing clock and take the first sample (the plant itself is not reset)."""
        self._pacer.start()
        self._pacer.wait()
        self.output = self._read()

    def step(self, u: float) -> float:
        """Write ``u`` now, wait for the next period, return the sample read then.

        Parameters
        ----------
        u : float
            Plant input in MPa.

        Returns
        -------
        float
            The measurement in N read at the next deadline (waiting at most
            ``0.3 ts``), or NaN if it could not be read.

        Raises
        ------
        BackendError
            If the command cannot be written.
        """
        self.backend.write(float(u))
        self._pacer.wait()
        self.output = self._read()
        return self.output


def step_test_realtime(backend: Backend, ts: float, amplitude: float, duration: float = 3.0,
                       t_step: float = 0.5, spin: float = 0.0003) -> StepTestData:
    """:func:`pfcdob.identify.step_test` through ``backend``, paced at ``ts``.

    Samples that could not be read are dropped.

    Parameters
    ----------
    backend : Backend
        The connection to the plant (not reset: the test starts from its
        current state).
    ts : float
        Sample time in s.
    amplitude : float
        Step size in MPa (from 0 to ``amplitude``).
    duration : float
        Recorded length in s.
    t_step : float
        Time of the step in s, in ``[0, duration)``.
    spin : float
        Busy-wait before each deadline in s (see :class:`~pfcdob.hw.pacing.Pacer`).

    Returns
    -------
    StepTestData
        The samples read (``t`` keeps their times, so may have gaps).

    Raises
    ------
    ValueError
        If fewer than 90 % of the samples could be read, or for arguments
        :func:`pfcdob.identify.step_test` rejects.
    BackendError
        If a command cannot be written.
    """
    data = step_test(PacedPlant(backend, ts, spin), amplitude, duration=duration,
                     t_step=t_step)
    return _samples_read(data, "identification step test")


def _samples_read(data: StepTestData, what: str) -> StepTestData:
    """The samples that could be read; ValueError if fewer than 90 % were."""
    good = np.isfinite(data.y)
    n = len(data)
    if good.sum() < 0.9 * n:
        raise ValueError(f"{what}: only {int(good.sum())} of {n} samples read")
    return StepTestData(t=data.t[good], u=data.u[good], y=data.y[good], ts=data.ts)


def staircase_test_realtime(backend: Backend, ts: float, levels: Any, hold: float = 3.0,
                            t_first: float = 0.5, spin: float = 0.0003,
                            safe_command: float = 0.0) -> StepTestData:
    """:func:`pfcdob.staircase.staircase_test` through ``backend``, paced at ``ts``.

    The plant is assumed at rest at input 0 when it starts (it is not reset);
    the staircase ends back at 0, and ``safe_command`` is written after it
    (and on any error).

    Parameters
    ----------
    backend : Backend
        The connection to the plant.
    ts : float
        Sample time in s.
    levels : sequence of float
        Input levels in MPa, strictly increasing, above 0.
    hold, t_first : float
        Seconds at each level, and at rest before the first step.
    spin : float
        Busy-wait before each deadline in s.
    safe_command : float
        Written when the test ends.

    Returns
    -------
    StepTestData
        The samples read (samples that could not be read are dropped).

    Raises
    ------
    ValueError
        If fewer than 90 % of the samples could be read, or for bad levels.
    BackendError
        If a command cannot be written.
    """
    from pfcdob.staircase import staircase_test

    try:
        data = staircase_test(PacedPlant(backend, ts, spin), levels, hold=hold,
                              t_first=t_first)
    finally:
        with contextlib.suppress(BackendError):
            backend.write(float(safe_command), True)
    return _samples_read(data, "staircase")
