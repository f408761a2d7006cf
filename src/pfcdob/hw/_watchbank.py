"""N channels' watchdogs in one compiled call per sample (the multi-channel loop's).

:class:`WatchdogBank` keeps, per channel, exactly the state of one
:class:`pfcdob.hw.watchdog.Watchdog` (the error's ring buffer and running sum, the
held ring, the window's largest setpoint as a monotonic queue, the reference's and
the error's reversals) and updates them with the same operations in the same order,
so each channel trips when its own ``Watchdog`` would, with the same message. A
Python ``Watchdog.update`` costs tens of microseconds; sixteen of them would eat a
2 ms sample.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pfcdob.hw.watchdog import WatchdogConfig, WatchdogEvent

__all__ = ["WatchdogBank"]

#: the kinds, in the order of the kernel's flags (and of Watchdog._check's findings)
KINDS = ("held", "tracking", "oscillation")
# the integer state's columns
_NHELD, _JUMP, _QH, _QL, _RS, _RH, _RL, _ES, _EH, _EL = range(10)


@numba.njit(cache=True)
def _rev_update(I, RK, ch, s_col, h_col, l_col, k, v, band, oldest):
    """_Reversals.update, then drop reversals before ``oldest`` (never counted again)."""
    cap = RK.shape[0]
    s = 1 if v > band else (-1 if v < -band else 0)
    if s != 0:
        if I[ch, s_col] != 0 and s != I[ch, s_col]:
            RK[(I[ch, h_col] + I[ch, l_col]) % cap, ch] = k
            I[ch, l_col] += 1
        I[ch, s_col] = s
    while I[ch, l_col] > 0 and RK[I[ch, h_col], ch] < oldest:
        I[ch, h_col] = (I[ch, h_col] + 1) % cap
        I[ch, l_col] -= 1


@numba.njit(cache=True)
def _rev_count(I, RK, ch, h_col, l_col, since):
    cap = RK.shape[0]
    while I[ch, l_col] > 0 and RK[I[ch, h_col], ch] < since:
        I[ch, h_col] = (I[ch, h_col] + 1) % cap
        I[ch, l_col] -= 1
    return I[ch, l_col]


@numba.njit(cache=True)
def _bank_update(F, I, E2, HR, QK, QV, RR, ER, active, new, figs, cfg, count, k, r, y,
                 held):
    """Every channel's Watchdog.update at sample k; returns the number of new trips.

    ``F`` (N, 3): sum_e2, r_prev, r_mean; ``I`` (N, 10): the integer state (columns
    above); ``active``/``new`` (N, 3): the kinds tripped and those newly tripped now;
    ``figs`` (N, 5): rms, tol, the error's and the reference's reversals, n_held;
    ``cfg``: jump, band_abs, band_rel, abs_tol, rel_tol, held_fraction, min_reversals,
    the r_mean gain, grace_n; ``count``: samples fed before this one.
    """
    n_ch = F.shape[0]
    W = E2.shape[0]
    cap = QK.shape[0]
    jump, band_abs, band_rel = cfg[0], cfg[1], cfg[2]
    abs_tol, rel_tol, held_fraction = cfg[3], cfg[4], cfg[5]
    min_rev, gain, grace_n = cfg[6], cfg[7], int(cfg[8])
    i = k % W
    filled = min(count + 1, W)
    trips = 0
    for ch in range(n_ch):
        h = held[ch]
        F[ch, 0] -= E2[i, ch]
        I[ch, _NHELD] -= HR[i, ch]
        yv = y[ch]
        rv = r[ch]
        ok = np.isfinite(yv) and not h
        e = rv - yv if ok else 0.0
        E2[i, ch] = e * e
        ra = abs(rv)
        while I[ch, _QL] > 0 and QV[(I[ch, _QH] + I[ch, _QL] - 1) % cap, ch] <= ra:
            I[ch, _QL] -= 1
        j = (I[ch, _QH] + I[ch, _QL]) % cap
        QK[j, ch] = k
        QV[j, ch] = ra
        I[ch, _QL] += 1
        while QK[I[ch, _QH], ch] <= k - W:
            I[ch, _QH] = (I[ch, _QH] + 1) % cap
            I[ch, _QL] -= 1
        HR[i, ch] = 1 if h else 0
        F[ch, 0] += e * e
        I[ch, _NHELD] += 1 if h else 0
        if np.isfinite(F[ch, 1]) and abs(rv - F[ch, 1]) > jump:
            I[ch, _JUMP] = k
        F[ch, 1] = rv
        F[ch, 2] += (rv - F[ch, 2]) * gain
        scale = max(QV[I[ch, _QH], ch], 1e-12)
        band = max(band_abs, band_rel * scale)
        _rev_update(I, RR, ch, _RS, _RH, _RL, k, rv - F[ch, 2], band, k - 2 * W)
        if ok:
            _rev_update(I, ER, ch, _ES, _EH, _EL, k, e, band, k - 2 * W)
        f0 = filled >= W and I[ch, _NHELD] > held_fraction * W
        f1 = False
        f2 = False
        figs[ch, 4] = I[ch, _NHELD]
        if not (k - I[ch, _JUMP] < grace_n or filled < W):
            rms = math.sqrt(max(F[ch, 0], 0.0) / filled)
            tol = max(abs_tol, rel_tol * scale)
            f1 = rms > tol
            since = k - 2 * W
            er = _rev_count(I, ER, ch, _EH, _EL, since)
            rr = _rev_count(I, RR, ch, _RH, _RL, since)
            f2 = er >= 2 * rr + min_rev
            figs[ch, 0] = rms
            figs[ch, 1] = tol
            figs[ch, 2] = er
            figs[ch, 3] = rr
        for q, f in ((0, f0), (1, f1), (2, f2)):
            new[ch, q] = f and not active[ch, q]
            trips += 1 if new[ch, q] else 0
            active[ch, q] = f
    return trips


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
        trips = _bank_update(self._F, self._I, self._E2, self._HR, self._QK, self._QV,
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
