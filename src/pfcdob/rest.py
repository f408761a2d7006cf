"""Whether a plant's force is at rest: the judgement before a step test.

A step test (``pfcdob identify --plant``, ``pfcdob tune``, ``pfcdob check``) must start
from rest: a plant left loaded by an earlier experiment still relaxes, and its drift
would be fitted as part of the step. The force is at rest when, over a window, the
mean of its second half differs from the first half's by no more than
:data:`REST_SIGMAS` standard errors of that difference (the noise measured in the same
window), or :data:`REST_FLOOR` N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["REST_FLOOR", "REST_SIGMAS", "WINDOW", "Rest", "check_timeout", "judge_rest",
           "not_at_rest", "wait_for_rest"]


#: the force has settled when the mean of the last half-window differs from the first
#: half's by at most this many standard errors of that difference (noise alone: |z| > 4
#: once in 16 000 windows) ...
REST_SIGMAS = 4.0
#: ... or by at most this much (N): a quantized, noiseless sensor's constant reading
REST_FLOOR = 1e-3
#: the judged window's default length, s: the shortest wait that can say "at rest"
WINDOW = 0.5


def check_timeout(timeout: float, window: float = WINDOW, ts: float | None = None) -> float:
    """``timeout`` as a wait for rest takes it: finite and at least the judged window
    (``window`` s, or 20 samples of ``ts`` when that is longer), else ValueError.

    A shorter timeout would still wait one whole window (rest cannot be judged on less),
    so it would silently do nothing.
    """
    timeout = float(timeout)
    if not math.isfinite(timeout):
        raise ValueError(f"rest timeout must be a finite time in s, got {timeout!r}")
    sampled = ts is not None and math.isfinite(ts) and ts > 0  # (a bad ts: its own error)
    shortest = max(20, int(round(window / ts))) * ts if sampled else window
    if not timeout >= shortest * (1 - 1e-9):
        raise ValueError(f"rest timeout {timeout:g} s is shorter than the window that judges "
                         f"rest ({shortest:g} s): give at least {shortest:g} s")
    return timeout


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


def judge_rest(y: Any, ts: float) -> Rest:
    """Whether a record held at one input ends at rest (the criterion of
    :func:`wait_for_rest`, on the record's last 0.5 s; NaN samples left out).

    Parameters
    ----------
    y : array_like
        The force held, N (at least 20 finite samples in its last 0.5 s to judge).
    ts : float
        Its sample time, s.

    Returns
    -------
    Rest
        ``waited`` is the record's length; not at rest when it cannot be judged.
    """
    y = np.asarray(y, dtype=float)
    n = max(20, int(round(0.5 / ts)))
    tail = y[-n:][np.isfinite(y[-n:])]
    if len(y) < n or len(tail) < 20:
        return Rest(len(y) * ts, math.nan, math.nan, False)
    ok, d, sd = _settled(tail)
    return Rest(len(y) * ts, d / (n * ts / 2.0), sd, ok)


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
    check_timeout(timeout, window, ts)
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


def wait_for_rest_channels(plant: Any, u: Any, *, window: float = 0.5, timeout: float = 10.0
                           ) -> list[Rest]:
    """:func:`wait_for_rest` for every channel of a multi-channel plant at once.

    Holds the N inputs ``u`` until every channel's force is at rest by the criterion of
    :func:`wait_for_rest` (each judged on its own noise), at most ``timeout`` s.

    Parameters
    ----------
    plant : object
        ``ts`` and ``step(u) -> N values`` (e.g. :class:`pfcdob.hw.steptest.PacedHand`).
    u : array_like
        The N inputs to hold (MPa).
    window, timeout : float
        As :func:`wait_for_rest`.

    Returns
    -------
    list of Rest
        One per channel: each at rest, or how far from it when the time ran out.
    """
    ts = float(plant.ts)
    check_timeout(timeout, window, ts)
    n = max(20, int(round(window / ts)))
    limit = max(n, int(round(timeout / ts)))
    ys: list[np.ndarray] = []
    judged: list[Rest] = []
    for k in range(1, limit + 1):
        ys.append(np.asarray(plant.step(u), dtype=float))
        if k >= n and k % 5 == 0:
            judged = []
            for y in np.asarray(ys[-n:]).T:
                y = y[np.isfinite(y)]
                ok, d, sd = _settled(y) if len(y) >= 20 else (False, math.nan, math.nan)
                judged.append(Rest(k * ts, d / (n * ts / 2.0), sd, ok))
            if all(r.at_rest for r in judged):
                return judged
    return judged or [Rest(limit * ts, math.nan, math.nan, False)] * len(ys[-1])


def not_at_rest(rest: Rest, u: float, option: str = "--rest-timeout") -> str:
    """The one-line reason for a plant that did not come to rest (see :func:`wait_for_rest`).

    Parameters
    ----------
    rest : Rest
        What the wait measured.
    u : float
        The input held, MPa.
    option : str
        The option that waits longer, named in the message.
    """
    return (f"the plant is not at rest after {rest.waited:g} s at u = {u:g} MPa: the force "
            f"still drifts {rest.drift:+.3g} N/s; let it settle, or wait longer with "
            f"{option} S")


