"""The hand's compiled sample: the supply, every finger's regulator command, the block.

One call steps all fingers (:func:`pfcdob._finger_kernel.finger_block_step`, the
kernel of every virtual finger) and the shared supply (:mod:`pfcdob.hand.supply`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from pfcdob import _finger_kernel as fk

# supply parameters (vector)
(G_PSET, G_VOL, G_DECAY, G_TAU, G_QMAX, G_CAP, G_DROOP, G_DROP, G_BLEED, G_TS) = range(10)
G_LEN = 10


def supply_vector(s: object, ts: float) -> np.ndarray:
    """The kernel's supply parameters from a :class:`SupplyParams` ``s``, at sample time ``ts``."""
    v = np.zeros(G_LEN)
    v[G_PSET] = s.p_set
    v[G_VOL] = s.volume
    v[G_DECAY] = math.exp(-ts / s.tau)
    v[G_TAU] = s.tau
    v[G_QMAX] = s.max_flow
    v[G_CAP] = s.capacity
    v[G_DROOP] = s.droop
    v[G_DROP] = s.dropout
    v[G_BLEED] = s.bleed
    v[G_TS] = ts
    return v


@numba.njit(cache=True, inline="always")
def _command(P, G, i, u, ps):
    """Finger ``i``'s input as its regulator gets it from a supply at ``ps``: its command
    ``p0 - u`` raised by the supply-pressure effect and capped by the dropout."""
    pc = P[fk.F_P0, i] - u + G[G_DROOP] * (G[G_PSET] - ps)
    cap = ps - G[G_DROP]
    pc = cap if pc > cap else pc
    return P[fk.F_P0, i] - pc


@numba.njit(cache=True)
def hand_step(S, P, G, sup, u, z, coupled, before):
    """One sample of the hand: inputs ``u`` (MPa, finite), noise ``z``; returns nothing.

    ``before`` is scratch of one entry per finger (the outlets before the sample).

    ``sup[0]`` is the supply pressure, updated; the measurements go to ``S[X_Y]``.
    Uncoupled (``coupled`` False) the fingers get ``u`` as it is: N independent
    fingers. Coupled, each regulator's command ``p0 - u`` rises by ``droop`` times the
    supply's fall below its set pressure and is capped at the supply less
    ``dropout``; after the fingers' sample, the supply loses what their outlets'
    rises drew (and the bleed) and refills towards its set pressure: exactly, for a
    demand held over the sample (first order with time constant ``tau``), or at
    ``max_flow`` when the refill is saturated.
    """
    m = S.shape[1]
    ps = sup[0]
    for i in range(m):
        S[fk.X_Z, i] = z[i]
        if coupled:
            S[fk.X_U, i] = _command(P, G, i, u[i], ps)
            before[i] = S[fk.X_POUT, i]
        else:
            S[fk.X_U, i] = u[i]
    fk.finger_block_step(S, P)
    if not coupled:
        return
    ts = G[G_TS]
    drawn = 0.0
    for i in range(m):
        rise = S[fk.X_POUT, i] - before[i]
        if rise > 0.0:
            drawn += rise
    demand = G[G_CAP] * drawn / ts + m * G[G_BLEED]  # MPa L/s, held over the sample
    vol = G[G_VOL]
    if (G[G_PSET] - ps) * vol / G[G_TAU] <= G[G_QMAX]:
        rest = G[G_PSET] - G[G_TAU] * demand / vol
        ps = rest + (ps - rest) * G[G_DECAY]
    else:
        ps = ps + (G[G_QMAX] - demand) * ts / vol
    sup[0] = ps


@numba.njit(cache=True)
def hand_reset(S, P, G, sup, u, z, coupled, p_rest):
    """Every finger at rest at its input ``u`` with the supply at ``p_rest`` (its rest)."""
    m = S.shape[1]
    sup[0] = p_rest
    for i in range(m):
        S[fk.X_Z, i] = z[i]
        if coupled:
            S[fk.X_U, i] = _command(P, G, i, u[i], p_rest)
        else:
            S[fk.X_U, i] = u[i]
    fk.finger_block_reset(S, P)
