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
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pfcdob.hw.backends import Backend, BackendError
from pfcdob.hw.runner import Pacer
from pfcdob.identify import StepTestData, step_test

__all__ = ["PacedPlant", "Rest", "step_test_realtime", "wait_for_rest"]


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
    tick : callable, optional
        ``tick(seconds)`` after every 25th sample (progress).
    clock, sleep : callable
        The pacing clock and sleep (:class:`pfcdob.hw.pacing.Pacer`; injected by tests).

    Notes
    -----
    A sample that cannot be read (timeout, bad packet, disconnection) is
    ``nan``; :func:`step_test_realtime` drops those samples.
    """

    def __init__(self, backend: Backend, ts: float, spin: float = 0.0003,
                 tick: Callable[[float], None] | None = None, *,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.backend = backend
        self.ts = float(ts)
        self._pacer = Pacer(self.ts, spin, clock=clock, sleep=sleep)
        self.output = math.nan
        #: ``tick(seconds)`` after every 25th sample: the plant time elapsed (progress)
        self.tick = tick
        self.samples = 0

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
        self.samples += 1
        if self.tick is not None and self.samples % 25 == 0:
            self.tick(self.samples * self.ts)
        return self.output


#: the force has settled when the mean of the last half-window differs from the first
#: half's by at most this many standard errors of that difference (noise alone: |z| > 4
#: once in 16 000 windows) ...
REST_SIGMAS = 4.0
#: ... or by at most this much (N): a quantized, noiseless sensor's constant reading
REST_FLOOR = 1e-3


@dataclass(frozen=True)
class Rest:
    """What :func:`wait_for_rest` measured.

    Parameters
    ----------
    waited : float
        Seconds held before the force was at rest (or the timeout).
    drift : float
        Change of the force over the last window, in N/s (mean of its second
        half minus mean of its first, per half-window).
    noise_std : float
        Standard deviation of the force about the halves' means, in N.
    at_rest : bool
        Whether the force settled within the timeout.
    """

    waited: float
    drift: float
    noise_std: float
    at_rest: bool


def _settled(y: np.ndarray) -> tuple[bool, float, float]:
    """``(at rest, change between the halves in N, noise std)`` of one window."""
    h = len(y) // 2
    a, b = y[:h], y[h:2 * h]
    d = float(np.mean(b) - np.mean(a))
    sd = float(np.sqrt((np.var(a) + np.var(b)) / 2.0))
    se = sd * math.sqrt(2.0 / h)  # of the difference of two means of h samples
    return abs(d) <= max(REST_SIGMAS * se, REST_FLOOR), d, sd


def wait_for_rest(plant: Any, u: float, *, window: float = 0.5, timeout: float = 10.0
                  ) -> Rest:
    """Hold ``u`` until the measured force is at rest, at most ``timeout`` s.

    At rest: over the last ``window`` s the force's mean moved by no more than
    :data:`REST_SIGMAS` standard errors (from the noise measured in the same
    window), or :data:`REST_FLOOR` N. Unreadable samples (NaN) are left out.

    Parameters
    ----------
    plant : object
        A plant (``ts``, ``step(u)``), e.g. :class:`PacedPlant` (already reset).
    u : float
        The input to hold (MPa).
    window : float
        Length of the judged window in s (at least 20 samples).
    timeout : float
        Give up after this long (s); ``Rest.at_rest`` is then False.

    Returns
    -------
    Rest
    """
    ts = float(plant.ts)
    n = max(20, int(round(window / ts)))
    limit = max(n, int(round(timeout / ts)))
    ys: list[float] = []
    d, sd = math.nan, math.nan
    for k in range(1, limit + 1):
        ys.append(float(plant.step(u)))
        if k >= n and k % 5 == 0:
            y = np.asarray(ys[-n:])
            y = y[np.isfinite(y)]
            if len(y) >= 20:
                ok, d, sd = _settled(y)
                if ok:
                    return Rest(k * ts, d / (n * ts / 2.0), sd, True)
    return Rest(limit * ts, d / (n * ts / 2.0), sd, False)


def not_at_rest(rest: Rest, u: float, option: str = "--rest-timeout") -> str:
    """The one-line reason for a plant that did not come to rest (see :func:`wait_for_rest`)."""
    return (f"the plant is not at rest after {rest.waited:g} s at u = {u:g} MPa: the force "
            f"still drifts {rest.drift:+.3g} N/s; let it settle, or wait longer with "
            f"{option} S")


def step_test_realtime(backend: Backend, ts: float, amplitude: float, duration: float = 3.0,
                       t_step: float = 0.5, spin: float = 0.0003, *, u0: float = 0.0,
                       rest_timeout: float | None = None,
                       tick: Callable[[float, str], None] | None = None) -> StepTestData:
    """:func:`pfcdob.identify.step_test` through ``backend``, paced at ``ts``.

    With ``rest_timeout``, the input is first held at ``u0`` until the force is
    at rest (:func:`wait_for_rest`; a ValueError naming the drift when it is not
    within ``rest_timeout`` s). Samples that could not be read are dropped.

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
    u0 : float
        The input before the step (MPa).
    rest_timeout : float, optional
        Wait for rest at ``u0`` first, at most this long (s).
    tick : callable, optional
        ``tick(seconds, phase)``: the plant time so far, every 25 samples, and the
        phase, ``"rest"`` (waiting for rest) or ``"step"`` (progress).

    Returns
    -------
    StepTestData
        The samples read (``t`` keeps their times, so may have gaps).

    Raises
    ------
    ValueError
        If the plant is not at rest within ``rest_timeout``, if fewer than 90 %
        of the samples could be read, or for arguments
        :func:`pfcdob.identify.step_test` rejects.
    BackendError
        If a command cannot be written.
    """
    plant = PacedPlant(backend, ts, spin)
    if tick is not None:
        plant.tick = lambda seconds: tick(seconds, "step")
    if rest_timeout is None:
        data = step_test(plant, amplitude, duration=duration, t_step=t_step, u0=u0)
    else:
        step_test(_Nothing(ts), amplitude, duration=duration, t_step=t_step, u0=u0)  # checks
        plant.reset()
        step_tick = plant.tick
        if tick is not None:
            plant.tick = lambda seconds: tick(seconds, "rest")
        rest = wait_for_rest(plant, u0, timeout=rest_timeout)
        plant.tick = step_tick
        if not rest.at_rest:
            raise ValueError(not_at_rest(rest, u0))
        if tick is not None:
            tick(plant.samples * plant.ts, "step")  # the step test starts now
        data = step_test(plant, amplitude, duration=duration, t_step=t_step, u0=u0,
                         reset=False)
    return _samples_read(data, "identification step test")


class _Nothing:
    """A plant that does nothing: step_test's argument checks before the plant moves."""

    def __init__(self, ts: float) -> None:
        self.ts, self.output = ts, 0.0

    def reset(self) -> None:
        pass

    def step(self, u: float) -> float:
        return 0.0


def _samples_read(data: StepTestData, what: str) -> StepTestData:
    """The samples that could be read; ValueError if fewer than 90 % were."""
    good = np.isfinite(data.y)
    n = len(data)
    if good.sum() < 0.9 * n:
        raise ValueError(f"{what}: only {int(good.sum())} of {n} samples read")
    return StepTestData(t=data.t[good], u=data.u[good], y=data.y[good], ts=data.ts)


def staircase_test_realtime(backend: Backend, ts: float, levels: Any, hold: float = 3.0,
                            t_first: float = 0.5, spin: float = 0.0003,
                            safe_command: float = 0.0,
                            tick: Callable[[float], None] | None = None) -> StepTestData:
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
    tick : callable, optional
        ``tick(seconds)``: the plant time so far, every 25 samples (progress).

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
        data = staircase_test(PacedPlant(backend, ts, spin, tick=tick), levels, hold=hold,
                              t_first=t_first)
    finally:
        with contextlib.suppress(BackendError):
            backend.write(float(safe_command), True)
    return _samples_read(data, "staircase")
