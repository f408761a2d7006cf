"""N channels' watchdogs in one compiled call per sample (the multi-channel loop's).

:class:`WatchdogBank` keeps, per channel, exactly the state of one
:class:`pfcdob.hw.watchdog.Watchdog` (the error's ring buffer and running sum, the
held ring, the window's largest setpoint as a monotonic queue, the reference's and
the error's reversals) and updates them with the same operations in the same order
(:func:`pfcdob._watch_kernel.watch_update`), so each channel trips when its own
``Watchdog`` would, with the same message. A Python ``Watchdog.update`` costs tens of
microseconds; sixteen of them would eat a 2 ms sample.
"""

from __future__ import annotations

import math

import numpy as np

from pfcdob._watch_kernel import watch_update
from pfcdob.hw.watchdog import WatchdogConfig, WatchdogEvent

__all__ = ["WatchdogBank"]

#: the kinds, in the order of the kernel's flags (and of Watchdog._check's findings)
KINDS = ("held", "tracking", "oscillation")


class WatchdogBank:
    """N channels' :class:`~pfcdob.hw.watchdog.Watchdog`, updated in one compiled call.

    Parameters
    ----------
    ts : float
        Sample time in s.
    n : int
        Number of channels.
    config : WatchdogConfig, optional
        The thresholds, the same for every channel.

    Attributes
    ----------
    events : list of list of WatchdogEvent
        Each channel's trips.
    """

    def __init__(self, ts: float, n: int, config: WatchdogConfig | None = None) -> None:
        self.ts = float(ts)
        self.config = c = config or WatchdogConfig()
        self.n_ch = int(n)
        self.W = W = max(2, int(round(c.window / self.ts)))
        grace_n = int(round(c.grace / self.ts))
        gain = min(1.0, self.ts / max(c.window, self.ts))
        self._cfg = np.array([c.jump, c.band_abs, c.band_rel, c.abs_tol, c.rel_tol,
                              c.held_fraction, c.min_reversals, gain, grace_n], dtype=float)
        self._F = np.zeros((n, 3))
        self._F[:, 1] = math.nan  # r_prev
        self._I = np.zeros((n, 10), dtype=np.int64)
        self._E2 = np.zeros((W, n))
        self._HR = np.zeros((W, n), dtype=np.int64)
        self._QK = np.zeros((W + 1, n), dtype=np.int64)
        self._QV = np.zeros((W + 1, n))
        self._RR = np.zeros((2 * W + 2, n), dtype=np.int64)
        self._ER = np.zeros((2 * W + 2, n), dtype=np.int64)
        self._active = np.zeros((n, 3), dtype=np.bool_)
        self._new = np.zeros((n, 3), dtype=np.bool_)
        self._figs = np.zeros((n, 5))
        self.count = 0
        self.events: list[list[WatchdogEvent]] = [[] for _ in range(n)]

    def update(self, k: int, r: np.ndarray, y: np.ndarray, held: np.ndarray
               ) -> list[tuple[int, WatchdogEvent]]:
        """Feed sample ``k`` of every channel; ``(channel, event)`` of each new trip.

        Parameters
        ----------
        k : int
            Sample index.
        r, y : numpy.ndarray
            Setpoints and measurements (float64, N each; y may be NaN where held).
        held : numpy.ndarray
            Whether each channel's sample was held (bool, N).
        """
        trips = watch_update(self._F, self._I, self._E2, self._HR, self._QK, self._QV,
                             self._RR, self._ER, self._active, self._new, self._figs,
                             self._cfg, self.count, k, r, y, held)
        self.count += 1
        if not trips:
            return []
        out = []
        c = self.config
        for ch, q in zip(*np.nonzero(self._new), strict=True):
            rms, tol, er, rr, n_held = self._figs[ch]
            if q == 0:
                msg = (f"{100 * int(n_held) / self.W:.0f} % of the samples of the last "
                       f"{c.window:g} s were held (no fresh valid measurement)")
            elif q == 1:
                msg = (f"tracking lost: error RMS {rms:.3g} N over the last {c.window:g} s > "
                       f"{tol:.3g} N")
            else:
                msg = (f"oscillating: the error reversed {int(er)} times in "
                       f"{2 * c.window:g} s (the setpoint {int(rr)} times)")
            event = WatchdogEvent(k * self.ts, KINDS[q], msg)
            self.events[int(ch)].append(event)
            out.append((int(ch), event))
        return out
