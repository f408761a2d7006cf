"""Compiled per-step kernels for the paper's loop (first-order model with dead time).

One source of truth: :class:`pfcdob.PFC`, :class:`pfcdob.DisturbanceObserver`
and :class:`pfcdob.PFCDOB` call these kernels for first-order models, and the
batch engine (:mod:`pfcdob.batch`) calls the very same functions inside its
compiled loop over scenarios. They are compiled by numba once and cached
(``cache=True``).

State and parameter vectors are float64 arrays with the layouts below (built
by :func:`pfc1_params` / :func:`dob1_params` and the ``*_state`` helpers).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = [
    "dob1_params",
    "dob1_set_steady",
    "dob1_state",
    "dob1_step",
    "interp_rows",
    "pfc1_compute",
    "pfc1_params",
    "pfc1_set_steady",
    "pfc1_state",
    "pfc1_update",
    "pfcdob1_core",
    "pfcdob1_layout",
    "pfcdob1_step",
    "pfcdob1_step_preview",
    "pfcdob1_step_scheduled",
    "schedule_block",
    "schedule_params",
    "schedule_row",
]

#: an empty preview: the setpoint is held constant
NO_PREVIEW = np.empty(0)

# PFC (first order, error degree 0) parameters
P_K0, P_VX, P_A, P_B, P_C, P_UMIN, P_UMAX, P_DU, P_D, P_CG0, P_NH = range(11)
P_HEAD = 11  # then nh setpoint gains, then nh preview indices (d + h_j)
# PFC state
S_X, S_YIDX, S_ULAST, S_E = range(4)
S_HEAD = 4  # then the ring of d+1 model outputs yM(k-d)..yM(k)

# PFC + DOB combined vectors (:func:`pfcdob1_layout`): params = [use_dob, n_pfc_params,
# n_pfc_state, pfc params..., dob params...], state = [pfc state..., dob state...]
C_USE_DOB, C_NPP, C_NPS = range(3)
C_HEAD = 3
#: entries of a DOB parameter block (dob1_params)
Q_LEN = 7

# DOB (first-order nominal) parameters
Q_A1, Q_N0, Q_G0, Q_G1, Q_C1, Q_C2, Q_LAG = range(7)
# DOB state
R_Y1, R_S1, R_D1, R_D2, R_UIDX = range(5)
R_HEAD = 5  # then the ring of lag+1 past inputs


def pfc1_params(k0: float, vx: float, a: float, b: float, c: float, u_min: float,
                u_max: float, du: float, d: int, cg0: float, cg: np.ndarray,
                cidx: np.ndarray) -> np.ndarray:
    nh = len(cg)
    p = np.zeros(P_HEAD + 2 * nh)
    p[:P_HEAD] = [k0, vx, a, b, c, u_min, u_max, du, d, cg0, nh]
    p[P_HEAD:P_HEAD + nh] = cg
    p[P_HEAD + nh:] = cidx
    return p


def pfc1_state(d: int) -> np.ndarray:
    return np.zeros(S_HEAD + d + 1)


def dob1_params(a1: float, n0: float, g0: float, g1: float, c1: float, c2: float,
                lag: int) -> np.ndarray:
    return np.array([a1, n0, g0, g1, c1, c2, float(lag)])


def dob1_state(lag: int) -> np.ndarray:
    return np.zeros(R_HEAD + lag + 1)


@numba.njit(cache=True, fastmath=False)
def pfc1_compute(s, p, setpoint, y, preview):
    """Unclipped PFC input and the prediction yp^(k+d); stores e(k) only."""
    d = int(p[P_D])
    n = d + 1
    x = s[S_X]
    j = int(s[S_YIDX]) + 1  # the ring's oldest entry (a branch: cheaper than %)
    if j >= n:
        j = 0
    ymd = s[S_HEAD + j]
    e = y - ymd
    s[S_E] = e
    pred = p[P_C] * x + e
    m = preview.shape[0]
    if m == 0:
        cterm = p[P_K0] * setpoint
    else:
        last = m - 1
        cterm = p[P_CG0] * preview[d if d < last else last]
        nh = int(p[P_NH])
        for j in range(nh):
            idx = int(p[P_HEAD + nh + j])
            cterm += p[P_HEAD + j] * preview[idx if idx < last else last]
    return cterm - p[P_K0] * e + p[P_VX] * x, pred


@numba.njit(cache=True)
def pfc1_update(s, p, u_model):
    """Advance the parallel model by one sample with input ``u_model``."""
    n = int(p[P_D]) + 1
    x = p[P_A] * s[S_X] + p[P_B] * u_model
    s[S_X] = x
    i = int(s[S_YIDX]) + 1
    if i >= n:
        i = 0
    s[S_HEAD + i] = p[P_C] * x
    s[S_YIDX] = i


@numba.njit(cache=True)
def clip_input(p, u, u_last):
    """Clip to [u_min, u_max] and the rate limit du around ``u_last``."""
    du = p[P_DU]
    lo = p[P_UMIN]
    if u_last - du > lo:
        lo = u_last - du
    hi = p[P_UMAX]
    if u_last + du < hi:
        hi = u_last + du
    if u < lo:
        return lo
    if u > hi:
        return hi
    return u


@numba.njit(cache=True)
def dob1_step(s, q, u_prev, y):
    """d^(k) from u(k-1) and y(k) (see :mod:`pfcdob.dob`)."""
    lag = int(q[Q_LAG])
    n = lag + 1
    i = int(s[R_UIDX]) + 1
    if i >= n:
        i = 0
    s[R_HEAD + i] = u_prev
    s[R_UIDX] = i
    j = i + 1  # u(k-1-lag): the ring's oldest entry, (i - lag) mod n
    if j >= n:
        j = 0
    res = y + q[Q_A1] * s[R_Y1] - q[Q_N0] * s[R_HEAD + j]
    dh = q[Q_G0] * res + q[Q_G1] * s[R_S1] - q[Q_C1] * s[R_D1] - q[Q_C2] * s[R_D2]
    s[R_Y1] = y
    s[R_S1] = res
    s[R_D2] = s[R_D1]
    s[R_D1] = dh
    return dh


@numba.njit(cache=True)
def pfc1_step(s, p, setpoint, y, preview):
    """PFC alone: compute, clip, feed the clipped input to the model.

    A non-finite setpoint or measurement returns ``u = nan`` and changes no state.
    """
    if not (np.isfinite(y) and np.isfinite(setpoint)):
        return np.nan, 0.0
    u, pred = pfc1_compute(s, p, setpoint, y, preview)
    u = clip_input(p, u, s[S_ULAST])
    pfc1_update(s, p, u)
    s[S_ULAST] = u
    return u, pred


@numba.njit(cache=True)
def pfcdob1_core(s, p, setpoint, y, preview):
    """PFC + DOB (docs/algorithms.md, the DOB) on the combined vectors of :func:`pfcdob1_layout`.

    d^ = DOB(u(k-1), y(k)); u = clip(u_pfc - d^); the PFC model is fed u + d^.
    Returns (u, d_hat, prediction). A non-finite setpoint or measurement
    returns ``u = nan`` and changes no state.
    """
    if not (np.isfinite(y) and np.isfinite(setpoint)):
        return np.nan, 0.0, 0.0
    npp = int(p[C_NPP])
    nps = int(p[C_NPS])
    pp = p[C_HEAD:C_HEAD + npp]
    ps = s[:nps]
    u_last = ps[S_ULAST]
    dh = dob1_step(s[nps:], p[C_HEAD + npp:], u_last, y) if p[C_USE_DOB] != 0.0 else 0.0
    u, pred = pfc1_compute(ps, pp, setpoint, y, preview)
    u = clip_input(pp, u - dh, u_last)
    pfc1_update(ps, pp, u + dh)
    ps[S_ULAST] = u
    return u, dh, pred


@numba.njit(cache=True)
def interp_rows(flat, width, grid, v, out):
    """``out[:width]`` = the rows of the table ``flat`` (G rows of ``width``, row-major)
    interpolated linearly at ``v`` over ``grid``.

    Held at the end rows beyond the grid (and for a non-finite ``v``); entries
    equal in both rows come out exactly (``a + w (b - a)``), so integer
    entries stay integers.
    """
    m = grid.shape[0]
    if m == 1 or not np.isfinite(v) or v <= grid[0]:
        for j in range(width):
            out[j] = flat[j]
        return
    if v >= grid[m - 1]:
        base = (m - 1) * width
        for j in range(width):
            out[j] = flat[base + j]
        return
    i = np.searchsorted(grid, v) - 1
    w = (v - grid[i]) / (grid[i + 1] - grid[i])
    lo = i * width
    hi = lo + width
    for j in range(width):
        a = flat[lo + j]
        out[j] = a + w * (flat[hi + j] - a)


def schedule_params(table: np.ndarray, grid: np.ndarray, v: float, out: np.ndarray) -> None:
    """``out`` = the rows of ``table`` (G x L) interpolated at ``v`` (see :func:`interp_rows`)."""
    interp_rows(np.ascontiguousarray(table).ravel(), table.shape[1], grid, v, out)


@numba.njit(cache=True)
def schedule_row(p, width, v):
    """Interpolate a batch row's own schedule (after ``width`` entries) into ``p[:width]``."""
    g = int(p[width + 2])
    start = width + SCHED_HEAD
    interp_rows(p[start + g:start + g + g * width], width, p[start:start + g], v, p)


#: a parameter row followed by a schedule: ``[SCHED_MARK, kind, G, grid (G), table (G x L)]``
SCHED_MARK = 7.0e300
SCHED_HEAD = 3


def schedule_block(table: np.ndarray, grid: np.ndarray, on_measurement: bool) -> np.ndarray:
    """The schedule appended to a parameter row for the batch engine (see :data:`SCHED_MARK`)."""
    return np.concatenate([[SCHED_MARK, 1.0 if on_measurement else 0.0, float(grid.size)],
                           grid, table.ravel()])


@numba.njit(cache=True)
def base_length(p):
    """Length of a combined parameter row without its schedule (``pfcdob1_layout``)."""
    return C_HEAD + int(p[C_NPP]) + Q_LEN


@numba.njit(cache=True)
def pfcdob1_step_scheduled(s, flat, grid, v, scratch, setpoint, y, preview):
    """:func:`pfcdob1_core` with its parameters interpolated at the scheduling variable ``v``
    (``flat``: the table row-major, rows as long as ``scratch``)."""
    interp_rows(flat, scratch.shape[0], grid, v, scratch)
    return pfcdob1_core(s, scratch, setpoint, y, preview)


@numba.njit(cache=True)
def pfcdob1_step(s, p, setpoint, y):
    """:func:`pfcdob1_core` with the setpoint held constant (no preview)."""
    return pfcdob1_core(s, p, setpoint, y, NO_PREVIEW)


@numba.njit(cache=True)
def pfcdob1_step_preview(s, p, setpoint, y, preview):
    """:func:`pfcdob1_core` with a previewed setpoint (``preview[i]`` at k+i)."""
    return pfcdob1_core(s, p, setpoint, y, preview)


def pfc1_set_steady(s: np.ndarray, p: np.ndarray, u_model: float, u_last: float,
                    y0: float) -> float:
    """Set a PFC state at rest with the model fed ``u_model`` for ever and y = ``y0``.

    Returns the model's steady output ``yM``.
    """
    d = int(p[P_D])
    x = p[P_B] * u_model / (1.0 - p[P_A])
    ym = p[P_C] * x
    s[S_X] = x
    s[S_YIDX] = 0.0
    s[S_ULAST] = u_last
    s[S_E] = y0 - ym
    s[S_HEAD:S_HEAD + d + 1] = ym
    return float(ym)


def dob1_set_steady(s: np.ndarray, q: np.ndarray, u0: float, y0: float) -> float:
    """Set an observer state at rest with u = ``u0`` and y = ``y0`` for ever; the steady d^."""
    lag = int(q[Q_LAG])
    res = y0 * (1.0 + q[Q_A1]) - q[Q_N0] * u0
    dh = (q[Q_G0] + q[Q_G1]) * res / (1.0 + q[Q_C1] + q[Q_C2])
    s[R_Y1], s[R_S1], s[R_D1], s[R_D2], s[R_UIDX] = y0, res, dh, dh, 0.0
    s[R_HEAD:R_HEAD + lag + 1] = u0
    return float(dh)


def pfcdob1_layout(pfc_params: np.ndarray, pfc_state: np.ndarray, dob_params: np.ndarray | None,
                   dob_state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Combined ``(state, params)`` vectors (new arrays), laid out as ``C_*`` above.

    Without a DOB (``dob_params is None``) a zero DOB block is laid out and the
    ``C_USE_DOB`` flag is 0.
    """
    if dob_params is None or dob_state is None:
        dob_params, dob_state, use = dob1_params(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0), \
            dob1_state(0), 0.0
    else:
        use = 1.0
    head = np.zeros(C_HEAD)
    head[C_USE_DOB], head[C_NPP], head[C_NPS] = use, len(pfc_params), len(pfc_state)
    p = np.concatenate([head, pfc_params, dob_params])
    s = np.concatenate([pfc_state, dob_state])
    return s, p

