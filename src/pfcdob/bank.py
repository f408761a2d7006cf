"""A bank of controllers: N channels stepped in one compiled call (docs/hand.md).

:class:`ControllerBank` holds copies of N :class:`pfcdob.PFCDOB` (PFC alone, PFC+DOB,
scheduled over a model map; one design or N different ones) and steps them all with
one call per sample, running the kernels each controller's own ``step`` runs
(:func:`pfcdob._kernels.pfcdob1_core`, the schedule interpolated by
:func:`pfcdob._kernels.schedule_row` as the batch engine does), so each channel's
input equals its controller's, sample by sample.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np

from pfcdob import _kernels as kernels
from pfcdob._validate import per_channel

__all__ = ["ControllerBank"]

_F64 = np.dtype(np.float64)
_ND = np.ndarray
_IN = numba.types.Array(numba.float64, 1, "C", readonly=True)  # (a writeable one matches)
_STATE = numba.types.Array(numba.float64, 2, "C")
_OUT = numba.types.Array(numba.float64, 1, "C")
#: the kernels' signatures, compiled (or loaded from the cache) on import: contiguous
#: float64 setpoints and measurements (read-only or not) and booleans go straight in,
#: with no checks in Python but their types (the checks took 0.4 us of a 2.7 us call);
#: a strided array is refused by numba's dispatcher with a TypeError, and
#: :meth:`ControllerBank.step` then converts it, as it converts anything else first
_SIGNATURE = numba.int64(_STATE, _IN, _IN, _OUT,
                         numba.types.Array(numba.boolean, 1, "C", readonly=True))
_SIGNATURE_ALL = numba.int64(_STATE, _IN, _IN, _OUT)


@numba.njit(cache=True)
def _rows(M, r, y, u, active):
    """Every active channel's :func:`pfcdob._kernels.pfcdob1_core` at its setpoint and
    measurement.

    ``M`` (N, ws + wp + 5): each channel's row is its state (``ws`` values), its
    parameters (``wp``), its schedule offset (-1: none) and kind (1: on the
    measurement), its last d^ and prediction, and ``ws``; ``u`` (N): the inputs out; ``active``
    (N): 0 leaves a channel's state and outputs as they were. One array for the state,
    parameters and outputs keeps the call to few arguments (each array argument costs
    a type check). Returns -1; -2 when an array is not of N (nothing has changed); or
    the first active channel whose setpoint or measurement is not finite (then no state
    has changed).
    """
    n, w = M.shape
    if r.shape[0] != n or y.shape[0] != n or u.shape[0] != n or active.shape[0] != n:
        return -2
    for i in range(n):
        if active[i] and not (np.isfinite(r[i]) and np.isfinite(y[i])):
            return i
    o = w - 5  # the schedule's offset (the parameters end here)
    ws = int(M[0, w - 1])
    for i in range(n):
        if not active[i]:
            continue
        row = M[i]  # (a whole row, then its parts: contiguous slices, as fast as arrays)
        p = row[ws:o]
        off = int(row[o])
        if off >= 0:
            kernels.schedule_row(p, off, y[i] if row[o + 1] != 0.0 else r[i])
        a, b, c = kernels.pfcdob1_core(row[:ws], p, r[i], y[i], kernels.NO_PREVIEW)
        u[i] = a
        row[o + 2] = b
        row[o + 3] = c
    return -1


@numba.njit(_SIGNATURE, cache=True)
def _bank_step(M, r, y, u, active):
    """:func:`_rows` of the ``active`` channels."""
    return _rows(M, r, y, u, active)


@numba.njit(_SIGNATURE_ALL, cache=True)
def _bank_step_all(M, r, y, u):
    """:func:`_rows` of every channel (one argument fewer to check: the usual call)."""
    return _rows(M, r, y, u, np.ones(M.shape[0], dtype=np.bool_))


class ControllerBank:
    """N controllers stepped together: ``u = bank.step(r, y)`` on arrays of N.

    Parameters
    ----------
    controllers : sequence of PFCDOB
        One compiled :class:`pfcdob.PFCDOB` per channel (first-order model, with or
        without the DOB, plain or scheduled), all at one sample time. The bank
        keeps copies: stepping it leaves these objects as they were.

    Attributes
    ----------
    n : int
        Number of channels.
    ts : float
        Sample time in s.
    u, d_hat, prediction : numpy.ndarray
        The last step's inputs, disturbance estimates and predictions yp^(k+d) (copies).

    Examples
    --------
    >>> import pfcdob
    >>> m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    >>> bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, 0.002, 0.1) for _ in range(3)])
    >>> bank.step([1.0, 2.0, 3.0], [0.0, 0.0, 0.0]).shape
    (3,)
    """

    def __init__(self, controllers: Sequence[Any]) -> None:
        from pfcdob.pfc_dob import PFCDOB

        ctls = list(controllers)
        if not ctls:
            raise ValueError("a bank needs at least one controller")
        bad = [i for i, c in enumerate(ctls) if not isinstance(c, PFCDOB)]
        if bad:
            raise TypeError(f"controllers must be pfcdob.PFCDOB, not at channel(s) "
                            f"{', '.join(map(str, bad))}")
        ts = {c.ts for c in ctls}
        if len(ts) != 1:
            raise ValueError(f"every controller must have the same ts, got {sorted(ts)}")
        self._ts = ctls[0].ts
        self._ctls = [copy.deepcopy(c) for c in ctls]
        vectors = []
        for i, c in enumerate(self._ctls):
            try:
                vectors.append(c.kernel_vectors())
            except ValueError as exc:
                raise ValueError(f"channel {i}: {exc}") from None
        n = len(ctls)
        ws = max(s.size for s, _ in vectors)
        wp = max(p.size for _, p in vectors)
        self._ws, self._wp, o = ws, wp, ws + wp
        # state | parameters | schedule offset, kind | d^, prediction | ws
        self._M = np.zeros((n, o + 5))
        self._M[:, o] = -1.0
        self._M[:, o + 4] = ws
        for i, (_, p) in enumerate(vectors):
            self._M[i, ws:ws + p.size] = p
            base = int(kernels.base_length(p))
            if base < p.size and p[base] == kernels.SCHED_MARK:
                self._M[i, o] = base
                self._M[i, o + 1] = int(p[base + 1])
        self._n = n
        self._shape = (n,)
        self._u = np.zeros(n)
        self._all = np.ones(n, dtype=np.bool_)
        self.reset()

    @property
    def _CS(self) -> np.ndarray:
        """The channels' states (a view: one row each)."""
        return self._M[:, :self._ws]

    @property
    def u(self) -> np.ndarray:
        """The last step's inputs (MPa; a copy)."""
        return self._u.copy()

    @property
    def d_hat(self) -> np.ndarray:
        """The last step's disturbance estimates (input units; a copy)."""
        return self._M[:, self._ws + self._wp + 2].copy()

    @property
    def prediction(self) -> np.ndarray:
        """The last step's predictions yp^(k+d) (N; a copy)."""
        return self._M[:, self._ws + self._wp + 3].copy()

    @property
    def n(self) -> int:
        """Number of channels."""
        return self._n

    @property
    def ts(self) -> float:
        """Sample time in s."""
        return self._ts

    @property
    def controllers(self) -> tuple[Any, ...]:
        """The bank's own copies of the controllers (at their construction's state)."""
        return tuple(self._ctls)

    def _array(self, v: Any, name: str) -> np.ndarray:
        return per_channel(v, self._n, name, finite=False)  # finiteness: the kernel's

    def reset(self, u0: Any = 0.0, y0: Any = None) -> None:
        """Every channel at rest, or at its steady operating point (bumpless start).

        Parameters
        ----------
        u0 : float or array_like
            The inputs the plant has been held at (MPa), one per channel or one for all.
        y0 : float or array_like, optional
            The measurements there (N); default each model's steady output. As
            :meth:`pfcdob.PFCDOB.reset`, channel by channel: ``step(y0, y0)`` returns
            ``u0``.
        """
        u0 = self._array(u0, "u0")
        y0 = [None] * self._n if y0 is None else self._array(y0, "y0")
        for i, c in enumerate(self._ctls):
            try:
                c.reset(u0=float(u0[i]), y0=None if y0[i] is None else float(y0[i]))
            except ValueError as exc:
                raise ValueError(f"channel {i}: {exc}") from None
            s, o = c._impl.s, self._ws + self._wp
            self._M[i, :self._ws] = 0.0
            self._M[i, :s.size] = s
            self._u[i] = c.u
            self._M[i, o + 2:o + 4] = c.d_hat, c.prediction

    def step(self, r: Any, y: Any, active: Any = None) -> np.ndarray:
        """Setpoints ``r`` and measurements ``y`` in (N each), the plant inputs out.

        Parameters
        ----------
        r, y : array_like
            One setpoint (N) and one measurement (N) per channel (a scalar: the same
            for all), held constant over the horizon (no preview).
        active : array_like of bool, optional
            The channels to step (default all). An inactive channel is not stepped: its
            state and its last input, estimate and prediction stay as they were, and its
            ``r`` and ``y`` are not read (a faulty measurement may be NaN). The
            real-time runner holds a channel this way on a faulty sample.

        Returns
        -------
        numpy.ndarray
            The N inputs u(k) (MPa, each clipped to its controller's limits; a new array).

        Raises
        ------
        ValueError
            For a wrong number of values or a non-finite one (no channel's state changes).
        """
        bad = -2
        if type(r) is _ND and type(y) is _ND and r.dtype is _F64 and y.dtype is _F64:
            try:  # the loop's own float arrays go straight to the kernel (_SIGNATURE)
                if active is None:
                    bad = _bank_step_all(self._M, r, y, self._u)
                elif type(active) is _ND:
                    bad = _bank_step(self._M, r, y, self._u, active)
            except TypeError:  # not contiguous (numba's refusal costs about 0.1 ms)
                pass
        if bad == -2:  # anything else (a list, a scalar, a wrong length) converted first
            r, y = self._array(r, "r"), self._array(y, "y")
            a = self._all if active is None else np.asarray(active)
            if a.dtype != np.bool_ or a.shape != self._shape:
                raise ValueError(f"active must be {self._n} booleans, got {active!r}")
            bad = _bank_step(self._M, r, y, self._u, np.ascontiguousarray(a))
        if bad >= 0:
            what = "r" if not np.isfinite(r[bad]) else "y"
            v = r[bad] if what == "r" else y[bad]
            raise ValueError(f"{what} must be finite, got {v!r} at channel {bad}")
        return self._u.copy()

    def __repr__(self) -> str:
        return f"ControllerBank(n={self._n}, ts={self._ts:g})"
