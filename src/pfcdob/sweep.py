"""Monte-Carlo robustness sweeps of PFC and PFC+DOB on the virtual finger.

Each scenario draws a plant (a :class:`pfcdob.FingerParams`) and an
identified-model error from documented ranges (:class:`SweepRanges`), designs
the controllers from the perturbed model in Python (a few small matrix
operations per design), and simulates all of them in the compiled batch
engine (:mod:`pfcdob.batch`), with metrics computed on the fly.

Reproducibility: scenario ``i`` of a sweep with seed ``s`` draws everything
from ``numpy.random.default_rng([s, i])``, so its result does not depend on
how the scenarios are split into chunks, on the number of cores, or on where
a chunk runs (locally or on a Dask worker: :func:`run_sweep` with a
``client``).

Model error: the controllers are designed from the FOPDT identified once on
the nominal finger (the paper's step test and fit), with its gain and time
constant multiplied by ``1 + e`` and its delay shifted by ``e_L`` (then
rounded to whole samples) per scenario. Together with the plant's own
variation this is the model mismatch each controller faces.

Reference (``duration`` T): a step from 0 to ``step`` N for ``t < T/2`` (step
metrics over that window) followed by ``step + amplitude sin(2 pi f (t - T/2))``
(tracking error from ``T/2 + 1/f``, or from ``3T/4`` if that is earlier).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from pfcdob import _finger_kernel as fk
from pfcdob import _kernels as kernels
from pfcdob import batch
from pfcdob.dob import PAPER_CUTOFF_HZ
from pfcdob.finger import FingerParams
from pfcdob.models import FOPDT

__all__ = [
    "Design",
    "SweepConfig",
    "SweepError",
    "SweepRanges",
    "SweepResult",
    "draw_scenario",
    "nominal_model",
    "run_chunk",
    "run_sweep",
]


class SweepError(RuntimeError):
    """A sweep could not produce every scenario (the message lists the missing ones)."""


@dataclass(frozen=True)
class SweepRanges:
    """Uniform ranges ``(min, max)`` of the Monte-Carlo draws.

    Each is a pair of finite floats with ``min <= max``.

    Parameters
    ----------
    gain : tuple of float
        Plant: factor (> 0) on the balloon force constants ``force_k1`` and
        ``force_k2`` (the static gain of the balloon), default 0.8-1.25.
    time_constant : tuple of float
        Plant: factor (> 0) on ``tau_bal_lo`` and ``tau_bal_hi`` (eq. 7's
        pressure-dependent time constant), default 0.7-1.4.
    delay : tuple of float
        Plant: pneumatic transport delay in s (>= 0), default 0.018-0.030
        (about +-25 % around the calibrated finger's 24 ms, docs/finger.md).
    creep : tuple of float
        Plant: creep fraction of the force, in [0, 1), default 0.05-0.20.
    tau_creep : tuple of float
        Plant: creep time constant in s (> 0), default 1-3.
    noise : tuple of float
        Plant: sensor noise standard deviation in N (>= 0), default 0.005-0.02.
    model_gain, model_time_constant : tuple of float
        Identified-model error: relative errors ``e`` (> -1) of the design
        model's gain and time constant (multiplied by ``1 + e``), default
        +-10 % and +-15 %.
    model_delay : tuple of float
        Identified-model error: shift of the design model's delay in s, default
        +-2 ms (about +-1 sample: the DOB's robustness limit,
        docs/algorithms.md §4.3); the shifted delay is floored at 0.

    Raises
    ------
    ValueError
        For a non-finite bound, ``min > max`` or a bound outside the ranges above.
    """

    gain: tuple[float, float] = (0.8, 1.25)
    time_constant: tuple[float, float] = (0.7, 1.4)
    delay: tuple[float, float] = (0.018, 0.030)
    creep: tuple[float, float] = (0.05, 0.20)
    tau_creep: tuple[float, float] = (1.0, 3.0)
    noise: tuple[float, float] = (0.005, 0.02)
    model_gain: tuple[float, float] = (-0.10, 0.10)
    model_time_constant: tuple[float, float] = (-0.15, 0.15)
    model_delay: tuple[float, float] = (-0.002, 0.002)

    def __post_init__(self) -> None:
        for name, (lo, hi) in asdict(self).items():
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"range {name} must be finite, got ({lo!r}, {hi!r})")
            if lo > hi:
                raise ValueError(f"range {name}: min ({lo!r}) > max ({hi!r})")
            object.__setattr__(self, name, (float(lo), float(hi)))
        for name in ("gain", "time_constant", "tau_creep"):
            if getattr(self, name)[0] <= 0.0:
                raise ValueError(f"range {name} must be > 0 (a positive factor or time "
                                 f"constant), got min {getattr(self, name)[0]!r}")
        for name in ("delay", "noise"):
            if getattr(self, name)[0] < 0.0:
                raise ValueError(f"range {name} must be >= 0, got min {getattr(self, name)[0]!r}")
        if not (0.0 <= self.creep[0] and self.creep[1] < 1.0):
            raise ValueError(f"range creep must lie in [0, 1), got {self.creep!r}")
        for name in ("model_gain", "model_time_constant"):
            if getattr(self, name)[0] <= -1.0:
                raise ValueError(f"range {name} must be > -1 (a relative error), got "
                                 f"{getattr(self, name)!r}")

    def to_dict(self) -> dict[str, list[float]]:
        """The ranges as ``{name: [min, max]}``, for JSON."""
        return {k: list(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Design:
    """One controller design of a sweep (checked by :class:`SweepConfig`).

    Parameters
    ----------
    kind : str
        ``"pfc"`` (PFC alone: the PFC+DOB design with the observer off) or
        ``"pfc_dob"``.
    tclrt : float
        Desired closed-loop response time T_CLRT in s, > ``ts``.
    cutoff_hz : float
        Cutoff of the DOB's Q filter in Hz, > 0 (unused by ``"pfc"``).
    """

    kind: str
    tclrt: float
    cutoff_hz: float

    @property
    def label(self) -> str:
        """A short unique name, e.g. ``pfc_t0.1`` or ``pfc_dob_t0.1_c60``."""
        if self.kind == "pfc":
            return f"pfc_t{self.tclrt:g}"
        return f"pfc_dob_t{self.tclrt:g}_c{self.cutoff_hz:g}"


@dataclass(frozen=True)
class SweepConfig:
    """Everything that defines a sweep (times in s, forces in N, cutoffs in Hz).

    Parameters
    ----------
    scenarios : int
        Number of Monte-Carlo scenarios, >= 1; each runs every design.
    duration : float
        Length of each run in s, at least ``20 ts``.
    seed : int
        Master seed: scenario ``i`` draws from ``numpy.random.default_rng([seed, i])``.
    ts : float
        Sample time in s, > 0 (controllers and fingers).
    designs : tuple of Design
        The controllers compared, not empty.
    ranges : SweepRanges
        Ranges of the plant and model-error draws.
    step : float
        Height in N of the reference step (from 0, at t = 0), > 0.
    amplitude : float
        Amplitude in N of the sine added in the second half of the run.
    frequency : float
        Frequency in Hz of that sine, > 0.
    model : tuple of float, optional
        The nominal identified FOPDT ``(K, T, L)`` in N/MPa, s, s, from which
        every design model is perturbed; None: :func:`run_sweep` identifies it
        with :func:`nominal_model`.

    Raises
    ------
    ValueError
        For a value outside the ranges above, an unknown design kind, a design
        with ``tclrt <= ts`` or a cutoff <= 0.
    """

    scenarios: int = 1000
    duration: float = 10.0
    seed: int = 0
    ts: float = 0.002
    designs: tuple[Design, ...] = (Design("pfc", 0.1, PAPER_CUTOFF_HZ),
                                   Design("pfc_dob", 0.1, PAPER_CUTOFF_HZ))
    ranges: SweepRanges = field(default_factory=SweepRanges)
    step: float = 2.0
    amplitude: float = 1.0
    frequency: float = 0.5
    model: tuple[float, float, float] | None = None  # the nominal identified (K, T, L)

    def __post_init__(self) -> None:
        n = self.scenarios
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"scenarios must be an integer >= 1, got {n!r}")
        for name in ("duration", "ts", "frequency"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if self.duration < 20 * self.ts:
            raise ValueError(f"duration must be >= {20 * self.ts:g} s, got {self.duration!r}")
        if not self.designs:
            raise ValueError("designs must not be empty")
        for d in self.designs:
            if d.kind not in ("pfc", "pfc_dob"):
                raise ValueError(f"design kind must be 'pfc' or 'pfc_dob', got {d.kind!r}")
            if not (math.isfinite(d.tclrt) and d.tclrt > self.ts):
                raise ValueError(f"tclrt must be > ts ({self.ts:g} s), got {d.tclrt!r}")
            if not (math.isfinite(d.cutoff_hz) and d.cutoff_hz > 0):
                raise ValueError(f"cutoff must be > 0 Hz, got {d.cutoff_hz!r}")
        if not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"step must be > 0 N, got {self.step!r}")

    @property
    def n_steps(self) -> int:
        """Samples per run, ``round(duration / ts)``."""
        return int(round(self.duration / self.ts))

    def windows(self) -> tuple[float, float]:
        """``(step_end, track_start)`` in s."""
        half = self.duration / 2.0
        return half, min(half + 1.0 / self.frequency, 0.75 * self.duration)

    def reference(self) -> np.ndarray:
        """The reference in N at ``k ts``: the step, then step plus sine from ``duration/2``."""
        t = np.arange(self.n_steps) * self.ts
        half = self.duration / 2.0
        sine = self.step + self.amplitude * np.sin(2.0 * math.pi * self.frequency * (t - half))
        return np.where(t < half - 1e-12, self.step, sine)

    def to_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON types (designs and ranges expanded)."""
        return {
            "scenarios": int(self.scenarios), "duration": self.duration, "seed": self.seed,
            "ts": self.ts, "designs": [asdict(d) for d in self.designs],
            "ranges": self.ranges.to_dict(), "step": self.step, "amplitude": self.amplitude,
            "frequency": self.frequency, "model": None if self.model is None else list(self.model),
        }


def nominal_model(ts: float = 0.002, seed: int = 0) -> tuple[float, float, float]:
    """The FOPDT identified on the nominal finger by the paper's step test: ``(K, T, L)``.

    A 0.05 MPa step at 0.5 s of a 3 s test on the default :class:`pfcdob.BalloonFinger`,
    fitted by :func:`pfcdob.identify.fit_fopdt`, its delay rounded to whole samples.

    Parameters
    ----------
    ts : float
        Sample time in s of the test (and of the rounding).
    seed : int
        Seed of the finger's sensor noise.

    Returns
    -------
    tuple of float
        Gain ``K`` in N/MPa, time constant ``T`` in s and delay ``L`` in s.
    """
    from pfcdob.finger import BalloonFinger
    from pfcdob.identify import fit_fopdt, step_test

    data = step_test(BalloonFinger(seed=seed, ts=ts), 0.05, duration=3.0, t_step=0.5)
    m = fit_fopdt(data.t, data.u, data.y).rounded_model(ts)
    return (m.gain, m.time_constant, m.delay)


def draw_scenario(cfg: SweepConfig, i: int) -> dict[str, Any]:
    """Scenario ``i``: finger parameters, noise seed and design model (from ``rng([seed, i])``).

    Parameters
    ----------
    cfg : SweepConfig
        The sweep; its ``model`` must be set (not None).
    i : int
        Scenario index; the draws depend on ``(cfg.seed, i)`` alone.

    Returns
    -------
    dict
        ``"params"`` (the drawn :class:`pfcdob.FingerParams`), ``"noise_seed"``
        (int), ``"model"`` (the perturbed design FOPDT, delay rounded to whole
        samples) and ``"draw"`` (the drawn factors and errors by name, the
        columns of :attr:`SweepResult.draws`).
    """
    assert cfg.model is not None
    rg = cfg.ranges
    rng = np.random.default_rng([int(cfg.seed), int(i)])

    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))

    g, tc, delay, creep, tcreep, noise = (u(rg.gain), u(rg.time_constant), u(rg.delay),
                                          u(rg.creep), u(rg.tau_creep), u(rg.noise))
    ek, et, el = u(rg.model_gain), u(rg.model_time_constant), u(rg.model_delay)
    noise_seed = int(rng.integers(0, 2**63 - 1))
    base = FingerParams(ts=cfg.ts)
    params = replace(base, force_k1=base.force_k1 * g, force_k2=base.force_k2 * g,
                     tau_bal_lo=base.tau_bal_lo * tc, tau_bal_hi=base.tau_bal_hi * tc,
                     transport_delay=delay, creep_fraction=creep, tau_creep=tcreep,
                     noise_std=noise)
    K, T, L = cfg.model
    model = FOPDT(K * (1.0 + ek), T * (1.0 + et), max(0.0, L + el)).rounded(cfg.ts)
    return {"params": params, "noise_seed": noise_seed, "model": model,
            "draw": {"gain": g, "time_constant": tc, "delay": delay, "creep": creep,
                     "tau_creep": tcreep, "noise": noise, "model_gain_error": ek,
                     "model_time_constant_error": et, "model_delay_error": el}}


DRAW_COLUMNS = ("gain", "time_constant", "delay", "creep", "tau_creep", "noise",
                "model_gain_error", "model_time_constant_error", "model_delay_error")


def run_chunk(cfg: SweepConfig, start: int, stop: int, parallel: bool = True
              ) -> dict[str, Any]:
    """Scenarios ``start..stop-1`` for every design: a pure function of its arguments.

    Parameters
    ----------
    cfg : SweepConfig
        The sweep; its ``model`` must be set.
    start, stop : int
        Scenario indices ``start <= i < stop``.
    parallel : bool
        Run the batch engine over all cores (False on Dask workers, which
        run one task per core).

    Returns
    -------
    dict
        ``{"start", "stop", "metrics" (stop-start, n_designs, n_metrics),
        "draws" (stop-start, len(DRAW_COLUMNS)), "design_time", "sim_time",
        "noise_time"}`` (times in s).
    """
    t0 = time.perf_counter()
    n = cfg.n_steps
    m = stop - start
    nd = len(cfg.designs)
    FP = np.zeros((m * nd, fk.F_LEN))
    UI = np.zeros(m * nd)
    seeds = np.zeros(m * nd, dtype=np.int64)
    draws = np.zeros((m, len(DRAW_COLUMNS)))
    models = np.zeros((m, 3))
    lims = np.zeros((m, 2))
    for j in range(m):
        sc = draw_scenario(cfg, start + j)
        draws[j] = [sc["draw"][c] for c in DRAW_COLUMNS]
        p = sc["params"]
        FP[j * nd:(j + 1) * nd] = fk.finger_params(p)
        seeds[j * nd:(j + 1) * nd] = sc["noise_seed"]
        md = sc["model"]
        models[j] = (md.gain, md.time_constant, md.delay)
        lims[j] = (p.p0 - p.p_max, p.p0)
    # every scenario's controllers in one NumPy pass per design (first-order closed form)
    designed = [batch.design_vectors(models, cfg.ts, d.tclrt, d.cutoff_hz, lims[:, 0],
                                     lims[:, 1]) for d in cfg.designs]
    CS = np.zeros((m * nd, max(S.shape[1] for S, _ in designed)))
    CP = np.zeros((m * nd, max(P.shape[1] for _, P in designed)))
    for k, (d, (S, P)) in enumerate(zip(cfg.designs, designed, strict=True)):
        if d.kind == "pfc":
            # the same design with the observer switched off: PFC alone
            P[:, kernels.C_USE_DOB] = 0.0
        CS[k::nd, :S.shape[1]] = S
        CP[k::nd, :P.shape[1]] = P
    t1 = time.perf_counter()
    Z = batch.draw_noise(seeds.tolist(), n + 1)
    t2 = time.perf_counter()
    ref = cfg.reference()
    step_end, track_start = cfg.windows()
    win = batch.metric_windows(ref, cfg.ts, step_end, track_start, None)
    out, _ = batch.run_vectors(CS, CP, FP, UI, Z, ref, win,
                               parallel=parallel)
    t3 = time.perf_counter()
    return {"start": start, "stop": stop, "metrics": out.reshape(m, nd, batch.N_METRICS),
            "draws": draws, "design_time": t1 - t0, "noise_time": t2 - t1,
            "sim_time": t3 - t2}


@dataclass
class SweepResult:
    """Metrics of every scenario and design, with the draws, timings and any missing scenarios.

    Parameters
    ----------
    config : SweepConfig
        The sweep run (its ``model`` filled in).
    metrics : numpy.ndarray
        Shape (scenarios, designs, len(batch.METRICS)), units as in
        :data:`pfcdob.batch.METRICS`; NaN for missing scenarios.
    draws : numpy.ndarray
        Shape (scenarios, 9): each scenario's drawn plant factors and model
        errors (columns ``DRAW_COLUMNS``); NaN for missing scenarios.
    missing : list of int
        Scenarios whose chunk failed on every try (Dask only), sorted.
    wall_time : float
        Wall time in s of the whole sweep, compilation included.
    design_time, sim_time, noise_time : float
        Seconds summed over chunks: designing the controllers, simulating,
        drawing the noise.
    compile_time : float
        Seconds to compile (or load from cache) the batch engine.
    """

    config: SweepConfig
    metrics: np.ndarray  # (scenarios, designs, METRICS), nan where missing
    draws: np.ndarray
    missing: list[int]
    wall_time: float
    design_time: float
    sim_time: float
    noise_time: float
    compile_time: float

    @property
    def scenario_steps(self) -> int:
        """Closed-loop samples simulated: completed scenarios x designs x samples."""
        return (self.config.scenarios - len(self.missing)) * len(self.config.designs) * \
            self.config.n_steps

    def column(self, design: int, name: str) -> np.ndarray:
        """One metric of one design for every scenario.

        Parameters
        ----------
        design : int
            Index into ``config.designs``.
        name : str
            A column of :data:`pfcdob.batch.METRICS`.

        Returns
        -------
        numpy.ndarray
            Shape (scenarios,), a view of :attr:`metrics`.

        Raises
        ------
        ValueError
            If ``name`` is not a metric.
        """
        return self.metrics[:, design, batch.METRICS.index(name)]

    def summary(self) -> dict[str, Any]:
        """Distributions per design (median, 5/95 %, mean), bad-run fractions and timings."""
        out: dict[str, Any] = {}
        for k, d in enumerate(self.config.designs):
            per: dict[str, Any] = {"kind": d.kind, "tclrt": d.tclrt, "cutoff_hz": d.cutoff_hz}
            for name in ("settling_time", "overshoot_pct", "iae", "max_error", "rms_error",
                         "steady_state_error", "prediction_rms_error"):
                v = self.column(k, name)
                fin = v[np.isfinite(v)]
                per[name] = ({"median": float(np.median(fin)), "p5": float(np.percentile(fin, 5)),
                              "p95": float(np.percentile(fin, 95)), "mean": float(np.mean(fin)),
                              "n_nan": int(v.size - fin.size)} if fin.size else
                             {"median": None, "p5": None, "p95": None, "mean": None,
                              "n_nan": int(v.size)})
            ok = np.isfinite(self.column(k, "unstable"))
            uns = self.column(k, "unstable")[ok]
            osc = self.column(k, "oscillating")[ok]
            per["unstable_fraction"] = float(np.mean(uns)) if uns.size else None
            per["oscillating_fraction"] = float(np.mean(osc)) if osc.size else None
            st = self.column(k, "settling_time")[ok]
            per["unsettled_fraction"] = float(np.mean(~np.isfinite(st))) if st.size else None
            per["settling_time"].update(settled_summary(st, self.config.duration))
            out[d.label] = per
        sps = self.scenario_steps / self.sim_time if self.sim_time > 0 else None
        return {
            "config": self.config.to_dict(),
            "designs": out,
            "missing_scenarios": list(self.missing),
            "timing": {"wall_time": self.wall_time, "design_time": self.design_time,
                       "noise_time": self.noise_time, "sim_time": self.sim_time,
                       "compile_time": self.compile_time,
                       "scenario_steps": self.scenario_steps,
                       "scenario_steps_per_second": sps,
                       "scenario_steps_per_second_wall": self.scenario_steps / self.wall_time
                       if self.wall_time > 0 else None},
        }


def settled_summary(settling: np.ndarray, duration: float) -> dict[str, Any]:
    """The settling times of all finished runs, those that never settled counted as slower.

    Returns ``settled_fraction`` and ``median_all``: the median over every run,
    a run that did not settle counting as longer than ``duration`` (None when
    the median itself is such a run: half of them or more did not settle), and
    ``median_all_text`` for tables (``"> 10 s"`` then). The plain ``median``
    and percentiles of :meth:`SweepResult.summary` are over the settled runs
    only.
    """
    st = np.asarray(settling, dtype=float)
    if st.size == 0:
        return {"settled_fraction": None, "median_all": None, "median_all_text": "-"}
    med = float(np.median(np.where(np.isfinite(st), st, np.inf)))
    return {"settled_fraction": float(np.mean(np.isfinite(st))),
            "median_all": med if math.isfinite(med) else None,
            "median_all_text": f"{med:.3f}" if math.isfinite(med) else f"> {duration:g} s"}


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def run_sweep(
    cfg: SweepConfig,
    *,
    chunk: int = 500,
    client: Any = None,
    retries: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> SweepResult:
    """Run a sweep locally (compiled, all cores) or on a Dask ``client``.

    Parameters
    ----------
    cfg : SweepConfig
        The sweep; its ``model`` is filled in by :func:`nominal_model` if None.
    chunk : int
        Scenarios per task.
    client : dask.distributed.Client, optional
        Run the chunks on this cluster (each task is :func:`run_chunk`);
        scenarios of chunks that still fail after their retries are listed in
        :attr:`SweepResult.missing` (their rows are NaN).
    retries : int
        With a ``client``: how many times Dask resubmits a chunk whose task
        raised or whose worker died (default 2). Locally there are no retries:
        an error propagates.
    progress : callable, optional
        ``progress(done_scenarios, total)`` after each chunk.

    Returns
    -------
    SweepResult
    """
    t_start = time.perf_counter()
    if cfg.model is None:
        cfg = replace(cfg, model=nominal_model(cfg.ts))
    chunk = max(1, int(chunk))
    compile_time = batch.compile_engine()
    N, nd = cfg.scenarios, len(cfg.designs)
    metrics = np.full((N, nd, batch.N_METRICS), np.nan)
    draws = np.full((N, len(DRAW_COLUMNS)), np.nan)
    missing: list[int] = []
    times = {"design_time": 0.0, "sim_time": 0.0, "noise_time": 0.0}
    done = 0

    def take(res: dict[str, Any]) -> None:
        nonlocal done
        a, b = res["start"], res["stop"]
        metrics[a:b] = res["metrics"]
        draws[a:b] = res["draws"]
        for k in times:
            times[k] += res[k]
        done += b - a
        if progress is not None:
            progress(done, N)

    parts = _chunks(N, chunk)
    if client is None:
        for a, b in parts:
            take(run_chunk(cfg, a, b))
    else:
        from dask.distributed import as_completed

        futs = {client.submit(run_chunk, cfg, a, b, False, pure=False, retries=retries):
                (a, b) for a, b in parts}
        for fut in as_completed(list(futs)):
            try:
                take(fut.result())
            except Exception:  # the chunk failed even after its retries
                a, b = futs[fut]
                missing.extend(range(a, b))
    missing.sort()
    return SweepResult(config=cfg, metrics=metrics, draws=draws, missing=missing,
                       wall_time=time.perf_counter() - t_start, compile_time=compile_time,
                       **times)


def grid_designs(tclrts: Sequence[float], cutoffs: Sequence[float]) -> tuple[Design, ...]:
    """PFC at each T_CLRT, then PFC+DOB at each (T_CLRT, cutoff) pair."""
    out = [Design("pfc", float(t), float(cutoffs[0])) for t in tclrts]
    out += [Design("pfc_dob", float(t), float(c)) for t in tclrts for c in cutoffs]
    return tuple(out)
