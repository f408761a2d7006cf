"""The virtual hand: N balloon fingers fed by one supply (docs/hand.md)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from pfcdob import _finger_kernel as fk
from pfcdob._validate import per_channel
from pfcdob.finger import NOISE_BLOCK, FingerParams, _seed_int
from pfcdob.hand import _kernel
from pfcdob.hand.supply import SupplyParams
from pfcdob.models import check_finite

__all__ = ["MAX_CHANNELS", "Hand"]

#: the most fingers a hand takes (a bound on memory, not on the physics)
MAX_CHANNELS = 256

_F64 = np.dtype(np.float64)


class Hand:
    """N virtual balloon fingers fed through their regulators by one supply.

    Each finger is a :class:`pfcdob.BalloonFinger` (the same compiled kernel, all
    fingers stepped in one call); the supply (:class:`SupplyParams`) couples them:
    a finger that fills draws from it, its pressure sags, and every other finger's
    regulator passes part of the sag on (its supply-pressure effect), or all of it
    when the supply falls near its outlet (dropout). ``coupled=False`` is N
    independent fingers: exactly N ``BalloonFinger(params[i], seed=seeds[i])``.

    Parameters
    ----------
    n : int, optional
        Number of fingers (1 to :data:`MAX_CHANNELS`); default ``len(params)``, else 4.
    params : FingerParams or sequence of FingerParams, optional
        Every finger's parameters (one set for all, or one per finger); default
        drawn about the calibrated finger (``FingerParams().sample``, ``spread``).
    spread : float
        Relative half-width of the drawn parameters (default 0.1; 0: N identical
        calibrated fingers). Only without ``params``.
    seed : int or None
        Seed of the draws and of the noise: finger ``i``'s noise is that of
        ``BalloonFinger(seed=seed + i)``; ``None`` draws one seed.
    supply : SupplyParams, optional
        The shared supply (default :class:`SupplyParams()`).
    coupled : bool
        Feed the fingers from the supply (default); False: independent fingers.
    u_init : float or array_like
        Inputs (MPa) at which the fingers start at rest (default 0: zero force).

    Attributes
    ----------
    ts : float
        Sample time in s (every finger's).
    n : int
        Number of fingers.
    output : numpy.ndarray
        Latest measurements in N (a copy).
    supply_pressure : float
        The supply's pressure in MPa (gauge).

    Examples
    --------
    >>> hand = Hand(3, seed=0)
    >>> y = hand.step([0.02, 0.02, 0.02])
    >>> y.shape
    (3,)
    """

    def __init__(self, n: int | None = None, *,
                 params: FingerParams | Sequence[FingerParams] | None = None,
                 spread: float = 0.1, seed: int | None = 0,
                 supply: SupplyParams | None = None, coupled: bool = True,
                 u_init: float | Sequence[float] = 0.0) -> None:
        self._seed = _seed_int(seed)
        fingers = self._fingers(n, params, spread)
        self._n = len(fingers)
        ts = {f.ts for f in fingers}
        nsub = {f.n_sub for f in fingers}
        if len(ts) != 1 or len(nsub) != 1:
            raise ValueError("every finger of a hand must have the same ts and n_sub")
        self._params = tuple(fingers)
        self._ts = fingers[0].ts
        self._supply = SupplyParams() if supply is None else supply
        if not isinstance(self._supply, SupplyParams):
            raise TypeError(f"supply must be a SupplyParams, got {type(supply).__name__}")
        if not isinstance(coupled, bool | np.bool_):
            raise TypeError(f"coupled must be True or False, got {coupled!r}")
        self._coupled = bool(coupled)
        self._S, self._P = fk.block_arrays(np.stack([fk.finger_params(f) for f in fingers]))
        self._G = _kernel.supply_vector(self._supply, self._ts)
        self._sup = np.zeros(1)
        self._before = np.zeros(self._n)
        self._u_init = self._inputs(u_init, "u_init")
        self._p_rest = self._supply.steady_pressure(self._n) if self._coupled else \
            self._supply.p_set
        self.reset()

    # -- construction --------------------------------------------------------
    def _fingers(self, n: int | None, params: Any, spread: float) -> list[FingerParams]:
        if n is not None and (isinstance(n, bool) or not isinstance(n, int | np.integer)
                              or not 1 <= n <= MAX_CHANNELS):
            raise ValueError(f"n must be an integer from 1 to {MAX_CHANNELS}, got {n!r}")
        if params is None:
            spread = check_finite("spread", spread)
            count = 4 if n is None else int(n)
            rng = np.random.default_rng(self._seed)
            base = FingerParams()
            return [base if spread == 0.0 else base.sample(rng, spread)
                    for _ in range(count)]
        if isinstance(params, FingerParams):
            return [params] * (4 if n is None else int(n))
        fingers = list(params)
        if not fingers or not all(isinstance(f, FingerParams) for f in fingers):
            raise TypeError("params must be a FingerParams or a sequence of FingerParams")
        if n is not None and n != len(fingers):
            raise ValueError(f"n ({n}) and the {len(fingers)} params given disagree")
        if len(fingers) > MAX_CHANNELS:
            raise ValueError(f"at most {MAX_CHANNELS} fingers, got {len(fingers)}")
        return fingers

    def _inputs(self, u: Any, name: str = "u") -> np.ndarray:
        return per_channel(u, self._n, name, what="finger")

    # -- the plant protocol, on arrays of N ----------------------------------
    @property
    def ts(self) -> float:
        """Sample time in s."""
        return self._ts

    @property
    def n(self) -> int:
        """Number of fingers."""
        return self._n

    @property
    def output(self) -> np.ndarray:
        """The latest measurements in N (a copy)."""
        return self._S[fk.X_Y].copy()

    def reset(self, u_init: Any = None) -> None:
        """Every finger at rest at ``u_init``, the supply at its rest, the noise re-seeded.

        Parameters
        ----------
        u_init : float or array_like, optional
            New inputs (MPa) to rest at, kept for later resets; default the last ones.
        """
        if u_init is not None:
            self._u_init = self._inputs(u_init, "u_init")
        self._rngs = [np.random.Generator(np.random.PCG64(self._seed + i))
                      for i in range(self._n)]
        self._z = np.empty((NOISE_BLOCK, self._n))
        for i, g in enumerate(self._rngs):
            self._z[:, i] = g.standard_normal(NOISE_BLOCK)
        self._zi = 1
        _kernel.hand_reset(self._S, self._P, self._G, self._sup, self._u_init, self._z[0],
                           self._coupled, self._p_rest)

    def step(self, u: Any) -> np.ndarray:
        """Apply ``u`` (MPa, one per finger, ``p1 = p0 - p``) for one sample; the measurements.

        Parameters
        ----------
        u : array_like
            One input per finger (a scalar: the same for all), held over the sample.

        Returns
        -------
        numpy.ndarray
            The N measurements in N at the end of the sample (a new array).

        Raises
        ------
        ValueError
            For a wrong number of inputs or a non-finite one (the state unchanged).
        """
        if not (type(u) is np.ndarray and u.dtype is _F64 and u.shape == (self._n,)
                and np.isfinite(u).all()):  # the loop's own float arrays go straight on
            u = self._inputs(u)
        if self._zi == NOISE_BLOCK:
            for i, g in enumerate(self._rngs):
                self._z[:, i] = g.standard_normal(NOISE_BLOCK)
            self._zi = 0
        z = self._z[self._zi]
        self._zi += 1
        _kernel.hand_step(self._S, self._P, self._G, self._sup, u, z, self._coupled,
                          self._before)
        return self._S[fk.X_Y].copy()

    # -- analysis access -------------------------------------------------------
    @property
    def params(self) -> tuple[FingerParams, ...]:
        """Every finger's physical parameters."""
        return self._params

    @property
    def supply(self) -> SupplyParams:
        """The shared supply's parameters."""
        return self._supply

    @property
    def coupled(self) -> bool:
        """Whether the fingers are fed from the supply."""
        return self._coupled

    @property
    def u_init(self) -> np.ndarray:
        """The inputs (MPa) the fingers rest at after :meth:`reset` (a copy)."""
        return self._u_init.copy()

    @property
    def supply_pressure(self) -> float:
        """The supply pressure in MPa (gauge)."""
        return float(self._sup[0])

    @property
    def seeds(self) -> tuple[int, ...]:
        """Each finger's noise seed (``BalloonFinger(seed=...)`` draws the same noise)."""
        return tuple(self._seed + i for i in range(self._n))

    @property
    def u_min(self) -> np.ndarray:
        """Each finger's physical input range's low end ``p0 - p_max`` (MPa)."""
        return np.array([f.p0 - f.p_max for f in self._params])

    @property
    def u_max(self) -> np.ndarray:
        """Each finger's physical input range's high end ``p0`` (MPa)."""
        return np.array([f.p0 for f in self._params])

    @property
    def true_force(self) -> np.ndarray:
        """Each fingertip's contact force without the sensor (N)."""
        return self._S[fk.X_FORCE].copy()

    def __repr__(self) -> str:
        return (f"Hand(n={self._n}, coupled={self._coupled}, "
                f"supply_pressure={self.supply_pressure:.4g} MPa)")
