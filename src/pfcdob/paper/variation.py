"""The plant as it has varied since its step test, named drifts and a population.

The paper's reason for the DOB is that "the control performance of PFC could
deteriorate when the real plant varies ... to compensate for the variation and
nominalize the actual plant". A same-day step test fitted with R^2 > 0.99
cannot show that, so the reproduction declares the variation:

- **the experiment plant** (:class:`PlantVariation`, shipped as
  :data:`EXPERIMENT_PLANT`): the identification step test runs on the nominal
  finger, the experiments on the finger with named physical parameters scaled
  (x0.6-x1.7) or shifted (transport delay +0-30 ms, contact angle +-10 deg),
  each with a physical story (:data:`STORIES`). The calibration chooses it,
  with a penalty on its size (:mod:`pfcdob.paper.calibration`);
- **named drifts** (:data:`DRIFTS`) of the experiment plant: an aged balloon,
  higher tendon friction, a plate 10 deg further along the joint range; every
  experiment of the reproduction with :func:`pfcdob.simulate`;
- **a population** of fingers drawn by :meth:`pfcdob.FingerParams.sample`
  about the experiment plant (every assumption parameter times an independent
  factor uniform in ``[1 - spread, 1 + spread]``), on the batch engine: the
  2 N step (held setpoint) and the sinusoid (previewed), PFC alone and
  PFC+DOB.

The controllers are designed once, from the model identified on the nominal
finger; each finger's input limits are its own regulator range. The PFC+DOB
numbers are predictions: nothing here is calibrated against them.
"""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob import metrics as _metrics
from pfcdob._jsonio import atomic_open
from pfcdob.batch import FingerSpec, run_batch
from pfcdob.finger import BalloonFinger, FingerParams
from pfcdob.loop import Step, simulate
from pfcdob.models import FOPDT
from pfcdob.paper.config import ExperimentConfig
from pfcdob.paper.constants import STEP_EXPERIMENTS
from pfcdob.paper.experiment_plant import EXPERIMENT_PLANT, LIMITS, STORIES, PlantVariation
from pfcdob.pfc_dob import PFCDOB

__all__ = [
    "DRIFTS",
    "EXPERIMENT_PLANT",
    "LIMITS",
    "STORIES",
    "PlantVariation",
    "drifted",
    "population",
    "variation",
    "write_population_csv",
]

#: Named drifts of the finger: parameter -> ("scale" | "add", value).
DRIFTS: dict[str, dict[str, tuple[str, float]]] = {
    "aged balloon (gain -30 %, fill time +50 %)": {
        "force_k1": ("scale", 0.7), "force_k2": ("scale", 0.7),
        "tau_bal_lo": ("scale", 1.5), "tau_bal_hi": ("scale", 1.5)},
    "higher friction (x2)": {"friction_force": ("scale", 2.0)},
    "contact angle +10 deg": {"contact_angle_deg": ("add", 10.0)},
}


def drifted(params: FingerParams, name: str) -> FingerParams:
    """The finger ``params`` with the named drift of :data:`DRIFTS` applied.

    Parameters
    ----------
    params : FingerParams
        The nominal finger.
    name : str
        A key of :data:`DRIFTS`.
    """
    changes = {}
    for field, (how, v) in DRIFTS[name].items():
        x = getattr(params, field)
        changes[field] = x * v if how == "scale" else x + v
    return replace(params, **changes)


def _design(cfg: ExperimentConfig, model: FOPDT, finger: BalloonFinger, dob: bool) -> PFCDOB:
    return PFCDOB(model, cfg.ts, cfg.tclrt, dob=dob, cutoff_hz=cfg.cutoff_hz,
                  u_min=finger.u_min, u_max=finger.u_max, n_basis=cfg.n_basis,
                  coincidence=None if cfg.coincidence is None else list(cfg.coincidence))


def _summary(settle: list[float], sin_err: float) -> dict[str, Any]:
    ok = [s for s in settle if math.isfinite(s)]
    return {"settling_time_mean": float(np.mean(ok)) if ok else math.nan,
            "steps_settled": len(ok), "steps_run": len(settle), "sinusoid_max_error": sin_err}


def variation(cfg: ExperimentConfig, model: FOPDT, params: FingerParams) -> dict[str, Any]:
    """PFC and PFC+DOB (designed on the nominal finger) on each named drift.

    Parameters
    ----------
    cfg : ExperimentConfig
        The reproduction's settings (steps, sinusoid, design).
    model : FOPDT
        The model identified on the nominal finger.
    params : FingerParams
        The nominal finger.

    Returns
    -------
    dict
        Per drift: ``changes`` and, per controller, the mean settling time of
        the steps that settled, how many did, and the sinusoid's max error.
    """
    out: dict[str, Any] = {}
    period = 1.0 / cfg.sinusoid_frequency
    for name in DRIFTS:
        finger = BalloonFinger(drifted(params, name), seed=cfg.seed)
        row: dict[str, Any] = {"changes": {k: list(v) for k, v in DRIFTS[name].items()}}
        for c, dob in (("pfc", False), ("pfc_dob", True)):
            ctl = _design(cfg, model, finger, dob)
            settle = []
            for i, _ in enumerate(STEP_EXPERIMENTS):
                r = simulate(ctl, finger, Step(cfg.steps[i]), cfg.step_duration,
                             preview=cfg.preview_for(STEP_EXPERIMENTS[i]))
                settle.append(_metrics.settling_time(r.t, r.r, r.y))
            r = simulate(ctl, finger, cfg.sinusoid(), cfg.sinusoid_periods * period,
                         preview=cfg.preview_for("sinusoid"))
            err = _metrics.tracking_metrics(r.t, r.r, r.y, skip=period)["max_error"]
            row[c] = _summary(settle, err)
        out[name] = row
    return out


def _percentiles(x: np.ndarray) -> dict[str, float]:
    ok = x[np.isfinite(x)]
    if ok.size == 0:
        return {"p5": math.nan, "p50": math.nan, "p95": math.nan, "finite_fraction": 0.0}
    p5, p50, p95 = np.percentile(ok, [5, 50, 95])
    return {"p5": float(p5), "p50": float(p50), "p95": float(p95),
            "finite_fraction": float(ok.size / x.size)}


def _helps(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction where ``b`` (PFC+DOB) beats ``a`` (PFC): lower, or finite where ``a`` is not."""
    better = (np.isfinite(b) & ~np.isfinite(a)) | (np.isfinite(a) & np.isfinite(b) & (b < a))
    return float(np.mean(better))


def population(cfg: ExperimentConfig, model: FOPDT, params: FingerParams, n: int,
               *, spread: float = 0.2, seed: int = 0) -> tuple[dict[str, Any], dict[str, Any]]:
    """PFC and PFC+DOB on ``n`` fingers drawn about ``params`` (batch engine).

    Parameters
    ----------
    cfg : ExperimentConfig
        The reproduction's settings (the 2 N step is ``cfg.steps[1]``).
    model : FOPDT or ModelMap
        The model identified on the nominal finger (the design of every
        scenario), or a map of them (the controllers scheduled over it).
    params : FingerParams
        The nominal finger.
    n : int
        Number of fingers, >= 1.
    spread : float
        Relative half-width of :meth:`FingerParams.sample`'s factors.
    seed : int
        Seed of the draws (finger ``i`` from ``default_rng([seed, i])``; its
        noise seed is ``cfg.seed + i``).

    Returns
    -------
    summary : dict
        ``n``, ``spread``, the fraction of fingers where PFC+DOB beats PFC on
        each metric, percentiles per controller, the worst cases for the DOB.
    table : dict
        Per-finger arrays (drawn parameters and both controllers' metrics) for
        :func:`write_population_csv`.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"population must be an integer >= 1, got {n!r}")
    n = int(n)
    drawn = [params.sample(np.random.default_rng([seed, i]), spread) for i in range(n)]
    specs = [FingerSpec.from_params(p, seed=cfg.seed + i) for i, p in enumerate(drawn)]
    first = BalloonFinger(drawn[0], seed=cfg.seed)
    period = 1.0 / cfg.sinusoid_frequency
    table: dict[str, Any] = {"finger": np.arange(n)}
    # one design, each finger's own regulator range as its limits (the limits enter only
    # the clip: the same runs as a design per finger, tests/test_batch.py); the range is
    # BalloonFinger's u_min, u_max, read from the parameters (a finger each cost ~0.5 ms)
    lims = [(p.p0 - p.p_max, p.p0) for p in drawn]
    for c, dob in (("pfc", False), ("pfc_dob", True)):
        ctls = [_design(cfg, model, first, dob)] * n
        st = run_batch(ctls, specs, Step(cfg.steps[1]), cfg.step_duration,
                       preview=cfg.preview_for(STEP_EXPERIMENTS[1]), u_limits=lims)
        sn = run_batch(ctls, specs, cfg.sinusoid(), cfg.sinusoid_periods * period,
                       track_start=period, preview=cfg.preview_for("sinusoid"),
                       u_limits=lims)
        settle = st.column("settling_time")
        settle[st.column("unstable") > 0] = math.nan
        table[f"{c}_settling_time"] = settle
        table[f"{c}_sinusoid_max_error"] = sn.column("max_error")
    for name in ("force_k1", "tau_bal_lo", "tau_bal_hi", "reg_freq", "reg_damping",
                 "transport_delay", "friction_force", "contact_angle_deg"):
        table[name] = np.array([getattr(p, name) for p in drawn])
    a, b = table["pfc_settling_time"], table["pfc_dob_settling_time"]
    sa, sb = table["pfc_sinusoid_max_error"], table["pfc_dob_sinusoid_max_error"]
    worse = np.where(np.isfinite(sb), sb, np.inf) - np.where(np.isfinite(sa), sa, np.inf)
    worst = [int(i) for i in np.argsort(-np.nan_to_num(worse, nan=np.inf))[:3]]
    summary = {
        "n": n, "spread": spread, "step": cfg.steps[1],
        "dob_helps_fraction": {"settling_time": _helps(a, b),
                               "sinusoid_max_error": _helps(sa, sb)},
        "pfc": {"settling_time": _percentiles(a), "sinusoid_max_error": _percentiles(sa)},
        "pfc_dob": {"settling_time": _percentiles(b), "sinusoid_max_error": _percentiles(sb)},
        "worst_for_dob": [{"finger": i, "pfc_sinusoid_max_error": float(sa[i]),
                           "pfc_dob_sinusoid_max_error": float(sb[i]),
                           "pfc_settling_time": float(a[i]),
                           "pfc_dob_settling_time": float(b[i])} for i in worst],
    }
    return summary, table


def write_population_csv(table: dict[str, Any], path: str | Path) -> Path:
    """Write the per-finger table (one row per finger); atomic.

    Parameters
    ----------
    table : dict
        The second result of :func:`population`.
    path : str or Path
        The CSV file.
    """
    path = Path(path)
    cols = list(table)
    with atomic_open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in zip(*(np.asarray(table[c]).tolist() for c in cols), strict=True):
            w.writerow([repr(v) for v in row])
    return path
