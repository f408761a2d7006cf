"""The compiled kernel of N channels' watchdogs (:class:`pfcdob.hw._watchbank.WatchdogBank`).

Pure numerical state updates, one call per sample for every channel; the class, its
thresholds and its messages live in :mod:`pfcdob.hw._watchbank`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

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
def watch_update(F, I, E2, HR, QK, QV, RR, ER, active, new, figs, cfg, count, k, r, y,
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
