"""PFC and the disturbance observer composed into one force controller."""

from __future__ import annotations

import copy
import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from pfcdob import _kernels as kernels
from pfcdob._validate import check_preview, check_sample
from pfcdob.dob import (
    BUTTERWORTH_DAMPING,
    PAPER_CUTOFF_HZ,
    DisturbanceObserver,
    resolve_cutoff,
)
from pfcdob.models import DiscreteModel, ModelMap, check_positive, delay_samples, discretize
from pfcdob.pfc import PFC, check_horizon, clip_input

__all__ = ["PFCDOB"]

_pfcdob1_step = kernels.pfcdob1_step
_pfcdob1_step_preview = kernels.pfcdob1_step_preview
_pfcdob1_step_scheduled = kernels.pfcdob1_step_scheduled

#: designs per interval of a model map in the scheduled controller's table
SCHEDULE_STEPS = 32
SCHEDULES = ("setpoint", "measurement")
#: scheduled designs' tables without their input limits, by design (see _schedule_table)
_TABLES: dict[Any, np.ndarray] = {}


class PFCDOB:
    """PFC with (or without) a disturbance observer, the paper's controller.

    Parameters
    ----------
    model : FOPDT, ModelMap, control.TransferFunction or control.StateSpace
        The identified (nominal) model, used by both the PFC and the DOB. A
        :class:`pfcdob.ModelMap` schedules the controller over the operating
        force (see ``schedule``); a flat map is the plain controller.
    ts, tclrt : float
        Sample time and desired closed-loop response time in s (see :class:`PFC`).
    cutoff_hz : float or "auto"
        Q-filter cutoff in Hz (default :data:`pfcdob.PAPER_CUTOFF_HZ`: the
        paper's eq. 11 as printed, 60 rad/s; see docs/algorithms.md §4.1).
        ``"auto"`` chooses it from ``freq_response`` as
        :class:`DisturbanceObserver` does (docs/tuning.md).
    dob : bool
        ``False`` gives plain PFC with the same limits: the paper's "PFC vs
        PFC+DOB" comparison is this one flag.
    u_min, u_max, rate_limit : float, optional
        Limits on the *plant* input.
    damping : float
        Damping ratio of the Q filter (default 0.707: Butterworth).
    delay, n_basis, coincidence, error_degree, error_window
        The PFC's options, as in :class:`PFC`. ``delay`` (s) also sets the
        observer's dead time.
    freq_response : tuple (freqs_hz, G), optional
        The plant's measured frequency response, for ``cutoff_hz="auto"`` only.
    schedule : {"setpoint", "measurement"}
        With a ModelMap: what the operating force is read from each sample.
        The controller is designed at each map level and at
        ``SCHEDULE_STEPS - 1`` forces between levels (K and T from
        :meth:`ModelMap.at`; the dead time, which sets the length of the
        delay lines, is one for all: the median of the levels'), and its
        coefficients (the internal model's a and b, its gains, the observer's
        nominal model) are interpolated linearly at the operating force. The
        state carries over, so the input does not jump when the operating
        point moves. Needs a first-order design (the compiled kernel). The
        batch engine and ``export-c`` run it too.

    Notes
    -----
    :attr:`pfc` and :attr:`dob` are the designed components (gains, models,
    filters). The controller keeps its own state: stepping the components
    does not change it, and ``copy.copy`` gives an independent controller.

    Per sample k, with u(k-1) the input the plant really received:

    1. ``d^(k) = dob.step(u(k-1), y(k))``
    2. ``u_pfc = pfc.compute(c, y(k))``
    3. ``u(k) = clip(u_pfc - d^(k))`` (limits, rate limit)
    4. the PFC model is fed ``u(k) + d^(k)``, which equals ``u_pfc`` unless
       the plant input saturated: the PFC sees the nominalised plant and does
       not wind up. The DOB's u-path sees the clipped ``u(k)`` next sample.

    Examples
    --------
    >>> import pfcdob
    >>> ctl = pfcdob.PFCDOB(pfcdob.FOPDT(30.0, 0.15, 0.02), ts=0.002, tclrt=0.1)
    >>> u = ctl.step(1.0, 0.0)
    >>> ctl.d_hat
    0.0
    """

    def __init__(
        self,
        model: Any,
        ts: float = 0.002,
        tclrt: float = 0.1,
        *,
        cutoff_hz: float | str = PAPER_CUTOFF_HZ,
        dob: bool = True,
        u_min: float | None = None,
        u_max: float | None = None,
        rate_limit: float | None = None,
        damping: float = BUTTERWORTH_DAMPING,
        delay: float | None = None,
        n_basis: int = 1,
        coincidence: Sequence[int] | None = None,
        error_degree: int = 0,
        error_window: int | None = None,
        freq_response: tuple[Any, Any] | None = None,
        schedule: str = "setpoint",
    ) -> None:
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be 'setpoint' or 'measurement', got {schedule!r}")
        self.model_map: ModelMap | None = None
        self.schedule: str | None = None
        if isinstance(model, ModelMap):
            if model.is_flat:
                model = model.models[0]
            else:
                self.model_map, self.schedule = model, schedule
                if delay is None:  # one dead time for all: the levels' median, in samples
                    delay = delay_samples(float(np.median([m.delay for m in model.models])),
                                          check_positive("ts", ts), warn=False) * ts
                model = model.nominal()
        if not isinstance(dob, bool | np.bool_):
            raise TypeError(f"dob must be True or False, got {dob!r}")
        if isinstance(model, DiscreteModel) and delay is not None:
            raise ValueError("delay must not be given with a DiscreteModel (it has its own)")
        check_horizon(ts, tclrt)  # before the discretisation says anything of ts
        # discretise once; PFC and DOB share the discrete nominal model
        dm = model if isinstance(model, DiscreteModel) else discretize(
            model, check_positive("ts", ts), delay)
        cutoff_hz = resolve_cutoff(cutoff_hz, freq_response, dm, ts, damping)
        self.pfc = PFC(dm, ts, tclrt, n_basis=n_basis, coincidence=coincidence,
                       error_degree=error_degree, error_window=error_window, u_min=u_min,
                       u_max=u_max, rate_limit=rate_limit)
        self.dob: DisturbanceObserver | None = (
            DisturbanceObserver(dm, ts, cutoff_hz, damping=damping) if dob else None
        )
        self.ts = self.pfc.ts
        self.tclrt = self.pfc.tclrt
        self.cutoff_hz = cutoff_hz
        self.delay_samples = self.pfc.delay_samples
        self.preview_horizon = self.pfc.preview_horizon
        compiled = self.pfc.compiled and (self.dob is None or self.dob.compiled)
        self._impl: _CompiledPFCDOB | _PythonPFCDOB = (
            _CompiledPFCDOB if compiled else _PythonPFCDOB)(self.pfc, self.dob)
        if self.model_map is not None:
            if not compiled:
                raise ValueError("a ModelMap needs a first-order design with error_degree 0 "
                                 "(the compiled controller)")
            self._design_kw = dict(cutoff_hz=cutoff_hz, dob=dob, u_min=u_min, u_max=u_max,
                                   rate_limit=rate_limit, damping=damping, n_basis=n_basis,
                                   coincidence=coincidence)
            self._delay = delay
            grid = _schedule_grid(self.model_map)
            table = self._schedule_table(grid)
            self._impl = _ScheduledPFCDOB(self.pfc, self.dob, table, grid,
                                          schedule == "measurement")
        self.reset()

    @property
    def u_min(self) -> float:
        """Lower limit of the plant input (held by the PFC, whose model sees the same)."""
        return self.pfc.u_min

    @property
    def u_max(self) -> float:
        """Upper limit of the plant input."""
        return self.pfc.u_max

    @property
    def rate_limit(self) -> float:
        """Rate limit of the plant input in units/s (inf: none)."""
        return self.pfc.rate_limit

    @property
    def use_dob(self) -> bool:
        """Whether the disturbance observer is on."""
        return self.dob is not None

    @property
    def compiled(self) -> bool:
        """Whether :meth:`step` runs the compiled first-order kernel."""
        return isinstance(self._impl, _CompiledPFCDOB)

    def reset(self, u0: float = 0.0, y0: float | None = None) -> None:
        """Return to rest, or start at a steady operating point (bumpless start).

        Parameters
        ----------
        u0 : float
            The input the plant has been held at (MPa); within the limits.
        y0 : float, optional
            The measurement there (N); default the model's steady output
            ``K u0``. The observer starts at its steady estimate
            ``d^ = y0/K - u0`` (:meth:`DisturbanceObserver.reset`), the PFC's
            model at rest with the input it would have seen (``u0 + d^``; ``u0``
            without the DOB), the last input ``u0``: ``step(y0, y0)`` returns
            ``u0``, so holding the operating point moves nothing. ``reset()``
            is the rest at zero.

        Raises
        ------
        TypeError, ValueError
            For a non-real or non-finite value, or ``u0`` beyond the limits.
        """
        from pfcdob import _validate
        from pfcdob.pfc import steady_gain

        u0, y0 = _validate.operating_point(u0, y0, steady_gain(self.pfc.model), self.u_min,
                                           self.u_max)
        self._impl.reset()
        self.d_hat = self._impl.set_steady(u0, y0) if (u0 != 0.0 or y0 != 0.0) else 0.0
        self.u = u0
        #: yp^(k+d) from the last step (the PFC's Smith-type prediction)
        self.prediction = y0
        self._y = y0

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None = None) -> float:
        """Measurement y(k) in, plant input u(k) out (clipped).

        Parameters
        ----------
        setpoint : float
            The setpoint c(k) (N).
        y : float
            The measurement y(k) (N).
        preview : sequence of float, optional
            Future setpoints, ``preview[i]`` at k+i (held at its last value
            beyond its end); ``None`` holds the setpoint constant.

        Raises
        ------
        TypeError, ValueError
            For a setpoint or measurement that is not a finite number (the
            state is left unchanged).
        """
        setpoint, y = check_sample(setpoint, y)
        if preview is not None:
            preview = check_preview(preview)
        u, self.d_hat, self.prediction = self._impl.step(setpoint, y, preview)
        self._y = y
        self.u = u
        return u

    def _fused_vectors(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The compiled state and parameters that :mod:`pfcdob._fused` steps in place of
        :meth:`step`, or None (a scheduled or uncompiled design, a subclass, a ``step``
        replaced on the instance)."""
        if type(self) is PFCDOB and type(self._impl) is _CompiledPFCDOB \
                and "step" not in self.__dict__:
            return self._impl.s, self._impl.params
        return None

    def _fused_done(self, y: float, u: float, d_hat: float, prediction: float) -> None:
        """What :meth:`step` keeps of its last sample, after :mod:`pfcdob._fused` ran it."""
        self._y, self.u, self.d_hat, self.prediction = y, u, d_hat, prediction

    @property
    def model_output(self) -> float:
        """yM(k-d) of the last step: the PFC's parallel model aligned with y(k).

        With the DOB the model is fed the nominalised input ``u + d^``.
        """
        return self._y - self._impl.error()

    def _schedule_table(self, grid: np.ndarray) -> np.ndarray:
        """The designs' parameter rows at ``grid``; cached apart from the input limits (a
        population of fingers differs only in those), which are set from this design."""
        kw = self._design_kw
        key = (self.model_map, self.ts, self.tclrt, self._delay, kw["cutoff_hz"], kw["dob"],
               kw["damping"], kw["n_basis"], None if kw["coincidence"] is None
               else tuple(kw["coincidence"]), kw["rate_limit"] is None)
        table = _TABLES.get(key)
        if table is None:
            table = np.stack([self.at(f).kernel_vectors()[1] for f in grid])
            if len(_TABLES) >= 32:
                _TABLES.clear()
            _TABLES[key] = table
        table = table.copy()
        ref = self._impl.params
        for j in (kernels.P_UMIN, kernels.P_UMAX, kernels.P_DU):
            table[:, kernels.C_HEAD + j] = ref[kernels.C_HEAD + j]
        return table

    @property
    def schedule_forces(self) -> np.ndarray | None:
        """The forces (N) of the scheduled controller's table of designs (a copy); ``None``
        without a map. Its coefficients are interpolated linearly between them."""
        if not isinstance(self._impl, _ScheduledPFCDOB):
            return None
        return self._impl.grid.copy()

    def at(self, force: float) -> PFCDOB:
        """The plain controller designed at one operating force of the map.

        Parameters
        ----------
        force : float
            The operating force (N).

        Returns
        -------
        PFCDOB
            Designed on ``model_map.at(force)`` with the scheduled controller's
            dead time and options; without a map, a copy of this controller.
        """
        if self.model_map is None:
            return copy.deepcopy(self)
        return PFCDOB(self.model_map.at(force), self.ts, self.tclrt, delay=self._delay,
                      **self._design_kw)

    def kernel_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """``(state, params)`` of the compiled kernel at rest (copies), for the batch engine.

        Raises
        ------
        ValueError
            If this controller does not run the compiled first-order kernel.
            A controller scheduled over a model map gives its parameters
            followed by its schedule (:func:`pfcdob._kernels.schedule_block`).
        """
        if isinstance(self._impl, _ScheduledPFCDOB):
            return np.zeros_like(self._impl.s), self._impl.batch_params()
        if not isinstance(self._impl, _CompiledPFCDOB):
            raise ValueError(
                "controller must be a pfcdob.PFCDOB with a first-order model and error_degree 0 "
                f"(compiled kernels), got {self!r}"
            )
        return np.zeros_like(self._impl.s), self._impl.params.copy()

    def to_lti(self, preview: bool = False) -> Any:
        """The linear part as a discrete python-control ``StateSpace`` at Ts (limits ignored).

        Parameters
        ----------
        preview : bool, default False
            False: inputs ``(r, y)``, the setpoint held. True: inputs
            ``(r(k + H - 1), y)`` with H = :attr:`preview_horizon`, the same
            as ``step(r(k), y, preview=r[k:k+H])``.

        Returns
        -------
        control.StateSpace
            One output, ``u``. See :func:`pfcdob.analysis.to_lti`.
        """
        from pfcdob.analysis import pfcdob_lti

        if self.model_map is not None:
            raise ValueError("a scheduled controller is linear only at an operating point: "
                             "use ctl.at(force).to_lti()")
        return pfcdob_lti(self, preview)

    def __copy__(self) -> PFCDOB:
        # a copy is an independent controller: same design, its own state
        return copy.deepcopy(self)

    def __repr__(self) -> str:
        return (
            f"PFCDOB(ts={self.ts!r}, tclrt={self.tclrt!r}, dob={self.use_dob}, "
            f"cutoff_hz={self.cutoff_hz!r}, delay={self.delay_samples} samples, "
            f"u_min={self.u_min!r}, u_max={self.u_max!r})"
        )


class _CompiledPFCDOB:
    """PFC (+DOB) on one compiled kernel call per sample (:func:`pfcdob._kernels.pfcdob1_core`).

    Its state and parameters are its own vectors, laid out from the components'
    designs; the components themselves are not stepped.
    """

    def __init__(self, pfc: PFC, dob: DisturbanceObserver | None) -> None:
        pp = pfc.kernel_params()
        dp = None if dob is None else dob.kernel_params()
        self.s, self.params = kernels.pfcdob1_layout(
            pp, kernels.pfc1_state(pfc.delay_samples), dp,
            None if dob is None else kernels.dob1_state(int(dp[kernels.Q_LAG])))

    def reset(self) -> None:
        self.s[:] = 0.0

    def set_steady(self, u0: float, y0: float) -> float:
        p = self.params
        npp, nps = int(p[kernels.C_NPP]), int(p[kernels.C_NPS])
        dh = 0.0
        if p[kernels.C_USE_DOB] != 0.0:
            dh = kernels.dob1_set_steady(self.s[nps:], p[kernels.C_HEAD + npp:], u0, y0)
        kernels.pfc1_set_steady(self.s[:nps], p[kernels.C_HEAD:kernels.C_HEAD + npp],
                                u0 + dh, u0, y0)
        return dh

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None
             ) -> tuple[float, float, float]:
        if preview is None:
            return _pfcdob1_step(self.s, self.params, setpoint, y)
        return _pfcdob1_step_preview(self.s, self.params, setpoint, y, preview)

    def error(self) -> float:
        return float(self.s[kernels.S_E])  # the PFC block comes first in the state


def _schedule_grid(mm: ModelMap) -> np.ndarray:
    """The map's levels and ``SCHEDULE_STEPS - 1`` forces between each pair."""
    f = np.asarray(mm.forces, dtype=float)
    parts = [np.linspace(a, b, SCHEDULE_STEPS + 1)[:-1] for a, b in itertools.pairwise(f)]
    return np.concatenate([*parts, f[-1:]])


class _ScheduledPFCDOB(_CompiledPFCDOB):
    """The compiled PFC (+DOB) with its parameters interpolated each sample over a table."""

    def __init__(self, pfc: PFC, dob: DisturbanceObserver | None, table: np.ndarray,
                 grid: np.ndarray, on_measurement: bool) -> None:
        super().__init__(pfc, dob)
        if table.shape[1] != self.params.shape[0]:
            raise ValueError("the scheduled designs do not share one kernel layout")
        self.table, self.grid, self.on_measurement = table, grid, on_measurement
        self.flat = np.ascontiguousarray(table).ravel().copy()
        self.params = table[0].copy()  # the scratch row, interpolated in place

    def set_steady(self, u0: float, y0: float) -> float:
        kernels.schedule_params(self.table, self.grid, y0, self.params)
        return super().set_steady(u0, y0)

    def batch_params(self) -> np.ndarray:
        """The parameter row of the batch engine: the table's first row, then the schedule."""
        return np.concatenate([self.table[0], kernels.schedule_block(
            self.table, self.grid, self.on_measurement)])

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None
             ) -> tuple[float, float, float]:
        v = y if self.on_measurement else setpoint
        return _pfcdob1_step_scheduled(self.s, self.flat, self.grid, v, self.params, setpoint,
                                       y, kernels.NO_PREVIEW if preview is None else preview)


class _PythonPFCDOB:
    """PFC (+DOB) of any order: its own copies of the components, composed in Python."""

    def __init__(self, pfc: PFC, dob: DisturbanceObserver | None) -> None:
        self.pfc = copy.deepcopy(pfc)
        self.dob = None if dob is None else copy.deepcopy(dob)
        self.du = pfc.rate_limit * pfc.ts  # the rate limit per sample, once

    def reset(self) -> None:
        self.pfc.reset()
        if self.dob is not None:
            self.dob.reset()
        self.u_last = 0.0

    def set_steady(self, u0: float, y0: float) -> float:
        dh = self.dob.reset(u0, y0) if self.dob is not None else 0.0
        self.pfc._impl.set_steady(u0 + dh, u0, y0)
        self.u_last = u0
        return dh

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None
             ) -> tuple[float, float, float]:
        pfc = self.pfc
        ul = self.u_last
        d_hat = self.dob.step(ul, y) if self.dob is not None else 0.0
        u = clip_input(pfc.compute(setpoint, y, preview) - d_hat, pfc.u_min, pfc.u_max, ul,
                       self.du)
        pfc.update(u + d_hat)
        self.u_last = u
        return u, d_hat, pfc.prediction

    def error(self) -> float:
        return self.pfc.model_error
