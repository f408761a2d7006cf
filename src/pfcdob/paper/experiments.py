"""The paper's experiments on the virtual finger (``pfcdob reproduce``).

1. Identification step test on the nominal finger -> FOPDT model (the
   controller never sees the finger's internals). The experiments below run on
   the experiment plant, the finger as it has varied since its step test
   (:class:`pfcdob.paper.variation.PlantVariation`, declared; its own step
   test with the same input is written beside the identification's).
2. PFC (T_CLRT = 0.10 s, eq. 3 coincidence points) and DOB (eq. 11 as
   printed: 60 rad/s) designed from the identified model; the SIMC PI
   baseline from the same model.
3. Step references 1, 2, 3 N (Fig. 7), setpoint held (a step arrives
   unannounced).
4. The internal model's output vs the measured output without and with DOB
   (Fig. 8), from the step runs.
5. Sinusoidal reference (the paper gives no offset, amplitude or frequency:
   declared choices), previewed (a planned trajectory, eq. 2), tracking error
   after the first period (Fig. 9).
6. Supplementary: PFC+DOB for several Q cutoffs, both readings of eq. (11)
   among them, with the measured ``max |Q_d Delta|`` of the finger; the same
   experiments on the nominal finger (when the plant has varied).

Every finished run is written to ``DIR/runs/<experiment>_<controller>.csv``
as soon as it ends (atomically), so an interrupted run keeps every finished
CSV complete.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob import metrics as _metrics
from pfcdob._jsonio import write_json
from pfcdob.baselines import PIDController
from pfcdob.dob import PAPER_CUTOFF_HZ
from pfcdob.finger import BalloonFinger
from pfcdob.identify import FitResult, fit_fopdt, step_test
from pfcdob.loop import ClosedLoopResult, Step, simulate
from pfcdob.models import FOPDT
from pfcdob.paper.config import ExperimentConfig, load_config
from pfcdob.paper.constants import (
    CONTROLLER_LABELS,
    PAPER,
    PREDICTION_EXPERIMENT,
    STEP_EXPERIMENTS,
)
from pfcdob.paper.results import ReproduceResult
from pfcdob.pfc_dob import PFCDOB

__all__ = [
    "PAPER",
    "ExperimentConfig",
    "ReproduceResult",
    "compute_metrics",
    "load_config",
    "run_reproduce",
]



def _step_key(exp: str) -> str:
    """metrics.json key of a step experiment: "1", "2", "3" (step_1 is the 1 N step)."""
    return exp.split("_")[1]


def _improvement(a: float | None, b: float | None) -> float:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or a == 0:
        return math.nan
    return 100.0 * (a - b) / a


def _prediction(run: ClosedLoopResult) -> dict[str, float]:
    """Fig. 8's numbers of one run: the Smith prediction and the model output against y."""
    return {**_metrics.prediction_error(run.y, run.prediction),
            **_metrics.model_output_error(run.t, run.y, run.model_output)}


def compute_metrics(
    cfg: ExperimentConfig, model: FOPDT, runs: dict[str, dict[str, ClosedLoopResult]]
) -> dict[str, Any]:
    """``metrics.json`` content (layout: the README) from finished runs.

    Parameters
    ----------
    cfg : ExperimentConfig
        The configuration the runs were made with.
    model : FOPDT
        The identified (design) model.
    runs : dict
        ``runs[experiment][controller]``.

    Returns
    -------
    dict
        ``identified_model``, ``step``, ``step_references``, ``sinusoid``,
        ``prediction`` (the 2 N step, or the first step run),
        ``prediction_experiment``, ``prediction_by_step`` and ``improvement``.
    """
    out: dict[str, Any] = {"identified_model": model.to_dict(), "step": {}, "sinusoid": {},
                           "prediction": {}, "prediction_by_step": {}}
    keys = ("settling_time", "settling_time_2pct", "overshoot_pct", "iae",
            "steady_state_error", "rise_time", "ise")
    for exp in STEP_EXPERIMENTS:
        if exp not in runs:
            continue
        out["step"][_step_key(exp)] = {
            c: {k: v for k, v in _metrics.step_metrics(r.t, r.r, r.y).items() if k in keys}
            for c, r in runs[exp].items()
        }
        out["prediction_by_step"][_step_key(exp)] = {
            c: _prediction(r) for c, r in runs[exp].items() if c in ("pfc", "pfc_dob")}
    out["step_references"] = {
        _step_key(e): cfg.steps[i] for i, e in enumerate(STEP_EXPERIMENTS) if e in runs
    }
    if "sinusoid" in runs:
        skip = 1.0 / cfg.sinusoid_frequency
        out["sinusoid"] = {
            c: _metrics.tracking_metrics(r.t, r.r, r.y, skip=skip)
            for c, r in runs["sinusoid"].items()
        }
    pexp = PREDICTION_EXPERIMENT if PREDICTION_EXPERIMENT in runs else next(
        (e for e in STEP_EXPERIMENTS if e in runs), None)
    if pexp is not None:
        out["prediction"] = out["prediction_by_step"][_step_key(pexp)]
        out["prediction_experiment"] = pexp
    imp_settle = [
        _improvement(v.get("pfc", {}).get("settling_time"),
                     v.get("pfc_dob", {}).get("settling_time"))
        for v in out["step"].values()
    ]
    sin = out["sinusoid"]
    out["improvement"] = {
        "settling_time_pct": float(np.mean(imp_settle)) if imp_settle else math.nan,
        "sinusoid_max_error_pct": _improvement(
            sin.get("pfc", {}).get("max_error"), sin.get("pfc_dob", {}).get("max_error")
        ),
    }
    return out


def design_controller(cfg: ExperimentConfig, model: FOPDT, plant: BalloonFinger, *, dob: bool,
                      cutoff_hz: float | None = None, tclrt: float | None = None) -> PFCDOB:
    """The configured PFC (+DOB) design, limited to the finger's input range.

    Parameters
    ----------
    cfg : ExperimentConfig
        T_CLRT, cutoff, basis and coincidence points.
    model : FOPDT
        The identified model.
    plant : BalloonFinger
        Gives the input limits (the regulator's range).
    dob : bool
        With the disturbance observer.
    cutoff_hz, tclrt : float, optional
        Override ``cfg.cutoff_hz`` / ``cfg.tclrt``.
    """
    return PFCDOB(model, cfg.ts, cfg.tclrt if tclrt is None else tclrt, dob=dob,
                  cutoff_hz=cfg.cutoff_hz if cutoff_hz is None else cutoff_hz,
                  u_min=plant.u_min, u_max=plant.u_max, n_basis=cfg.n_basis,
                  coincidence=None if cfg.coincidence is None else list(cfg.coincidence))


def _controllers(cfg: ExperimentConfig, model: FOPDT, plant: BalloonFinger) -> dict[str, Any]:
    ctls: dict[str, Any] = {"pfc": design_controller(cfg, model, plant, dob=False)}
    if cfg.dob:
        ctls["pfc_dob"] = design_controller(cfg, model, plant, dob=True)
    if cfg.pid:
        ctls["pid"] = PIDController.from_fopdt(model, cfg.ts, u_min=plant.u_min,
                                               u_max=plant.u_max)
    return ctls


def design_summary(cfg: ExperimentConfig, ctl: PFCDOB) -> dict[str, Any]:
    """The numbers of the design that the report shows (from the controller that ran).

    Parameters
    ----------
    cfg : ExperimentConfig
        The run's configuration.
    ctl : PFCDOB
        The designed controller.
    """
    g = ctl.pfc.gains
    return {"ts": cfg.ts, "tclrt": cfg.tclrt, "alpha": g.alpha,
            "coincidence": list(g.coincidence), "n_basis": g.n_basis,
            "delay_samples": ctl.delay_samples, "k0": g.k0, "cutoff_hz": cfg.cutoff_hz,
            "u_min": ctl.u_min, "u_max": ctl.u_max,
            "preview": {e: cfg.preview_for(e) for e in (*STEP_EXPERIMENTS, "sinusoid")}}


def cutoff_sensitivity(
    cfg: ExperimentConfig, model: FOPDT, plant: BalloonFinger, plan: list[tuple[str, Any, float]]
) -> dict[str, dict[str, float]]:
    """PFC+DOB on the same references for each Q cutoff in ``cfg.cutoff_sensitivity``.

    A supplementary analysis (not a paper experiment; no CSVs): per cutoff in Hz,
    the mean settling time over the steps that settled, how many settled, the
    sinusoid's max error and the input's standard deviation over the last
    second (chatter), averaged over the runs.

    Parameters
    ----------
    cfg : ExperimentConfig
        The configuration (cutoffs, preview, sinusoid frequency).
    model : FOPDT
        The identified model.
    plant : BalloonFinger
        The finger (reset before each run).
    plan : list of (experiment, reference, duration)
        The runs to repeat.
    """
    out: dict[str, dict[str, float]] = {}
    for fc in cfg.cutoff_sensitivity:
        ctl = design_controller(cfg, model, plant, dob=True, cutoff_hz=fc)
        settle, n_steps, chatter, sin_err = [], 0, [], math.nan
        for exp, ref, duration in plan:
            res = simulate(ctl, plant, ref, duration, preview=cfg.preview_for(exp))
            tail = res.t >= res.t[-1] - 1.0
            chatter.append(float(res.u[tail].std()))
            if exp == "sinusoid":
                sin_err = _metrics.tracking_metrics(res.t, res.r, res.y,
                                                    skip=1.0 / cfg.sinusoid_frequency)["max_error"]
            else:
                n_steps += 1
                st = _metrics.settling_time(res.t, res.r, res.y)
                if math.isfinite(st):
                    settle.append(st)
        out[f"{fc:g}"] = {
            "cutoff_hz": fc,
            "settling_time_mean": float(np.mean(settle)) if settle else math.nan,
            "steps_settled": len(settle),
            "steps_run": n_steps,
            "sinusoid_max_error": sin_err,
            "input_std": float(np.mean(chatter)) if chatter else math.nan,
        }
    return out


#: the two readings of the paper's "f = 60 Hz" in eq. (11), by metrics.json key
Q_READINGS = {
    "printed_60_rad_s": (PAPER_CUTOFF_HZ, "eq. (11) as printed: f = 60 rad/s (9.55 Hz)"),
    "hz_60": (60.0, "60 Hz read as the -3 dB frequency (2 pi 60 rad/s)"),
}


def q_readings(sens: dict[str, dict[str, float]], robust: dict[str, Any] | None
               ) -> dict[str, dict[str, Any]]:
    """The two readings of eq. (11) side by side: runs and measured max |Q_d Delta|.

    Parameters
    ----------
    sens : dict
        :func:`cutoff_sensitivity` output (must include both cutoffs).
    robust : dict or None
        :func:`dob_robustness_analysis` output.
    """
    out = {}
    for key, (fc, label) in Q_READINGS.items():
        row = dict(sens.get(f"{fc:g}", {}))
        qd = (robust or {}).get("worst", {}).get(f"{fc:g}", math.nan)
        row.update(cutoff_hz=fc, label=label, max_q_delta=qd,
                   small_gain="passes" if qd < 1.0 else ("fails" if qd >= 1.0 else "unknown"))
        out[key] = row
    return out


ROBUSTNESS_FREQS = np.geomspace(0.5, 240.0, 48)


def _input_for_force(finger: BalloonFinger, force: float) -> float:
    """The input (MPa) whose static contact force is ``force`` (bisection on the static map)."""
    lo, hi = 0.0, finger.u_max
    if finger.static_force(hi) < force:
        raise ValueError(f"the finger cannot reach {force:g} N")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if finger.static_force(mid) < force:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def dob_robustness_analysis(cfg: ExperimentConfig, model: FOPDT,
                            params: Any = None) -> dict[str, Any]:
    """Measured ``max |Q_d Delta|`` of the finger vs the identified model, per cutoff.

    The finger's sampled frequency response is measured by small sine tests
    (0.002 MPa, noise off) about the operating point of each step reference;
    ``Delta`` is its relative error from the identified FOPDT with its dead
    time. Small-gain: the DOB loop is robustly stable where the max is < 1.

    Parameters
    ----------
    cfg : ExperimentConfig
        Steps (operating points), cutoffs, plant overrides, seed.
    model : FOPDT
        The identified model.
    params : FingerParams, optional
        The finger measured (default: the experiment plant, the one the DOB runs on).
    """
    from dataclasses import replace

    from pfcdob.robustness import frequency_response, q_delta

    if params is None:
        params = cfg.variation().apply(cfg.nominal_params())
    quiet = replace(params, noise_std=0.0, adc_step=0.0)

    def make() -> BalloonFinger:
        return BalloonFinger(quiet, seed=cfg.seed)

    freqs = ROBUSTNESS_FREQS[ROBUSTNESS_FREQS < 0.5 / cfg.ts]
    cutoffs = sorted({*cfg.cutoff_sensitivity, cfg.cutoff_hz})
    per_point: dict[str, Any] = {}
    curves: dict[str, dict[str, list[float]]] = {}
    for force in cfg.steps:
        u0 = _input_for_force(make(), force)
        g = frequency_response(make, freqs, u0=u0, amplitude=0.002)
        key = f"{force:g}"
        per_point[key] = {}
        curves[key] = {}
        for fc in cutoffs:
            qd = q_delta(g, model, cfg.ts, freqs, fc)
            per_point[key][f"{fc:g}"] = {"max": float(qd.max()),
                                         "at_hz": float(freqs[int(np.argmax(qd))])}
            curves[key][f"{fc:g}"] = qd.tolist()
    worst = {f"{fc:g}": max(per_point[k][f"{fc:g}"]["max"] for k in per_point)
             for fc in cutoffs}
    return {"freqs_hz": freqs.tolist(), "operating_points": per_point, "worst": worst,
            "curves": curves}


def _step_record(cfg: ExperimentConfig, data: Any, model_y: np.ndarray, label: str
                 ) -> ClosedLoopResult:
    return ClosedLoopResult(
        t=data.t, r=np.full(len(data.t), math.nan), y=data.y, u=data.u,
        d_hat=np.zeros(len(data.t)), prediction=model_y, model_output=model_y,
        ts=cfg.ts, label=label)


def _identify(cfg: ExperimentConfig, plant: BalloonFinger, runs_dir: Path, force_model: bool
              ) -> tuple[FOPDT, FitResult | None, list[Path], dict[str, ClosedLoopResult]]:
    """The design model: identified from the nominal finger's own step test (or given).

    A fit with findings (:attr:`FitResult.warnings`) is refused unless
    ``force_model``. When the plant has varied, the experiment plant's step
    test with the same input is recorded too (``steptest_experiment_plant.csv``),
    with the identified model's response beside it.
    """
    if cfg.model is not None:
        return FOPDT(**cfg.model).rounded(cfg.ts), None, [], {}
    data = step_test(plant, cfg.identification_amplitude,
                     duration=cfg.identification_duration, t_step=cfg.identification_t_step)
    fit = fit_fopdt(data.t, data.u, data.y, u_limits=(plant.u_min, plant.u_max))
    if not force_model:
        fit.check(strict=True)
    model_y = fit.predict()
    tests = {"nominal": _step_record(cfg, data, model_y, "identification")}
    files = [tests["nominal"].to_csv(runs_dir / "identification_openloop.csv")]
    if cfg.variation():
        exp = cfg.make_experiment_plant()
        d2 = step_test(exp, cfg.identification_amplitude,
                       duration=cfg.identification_duration, t_step=cfg.identification_t_step)
        tests["experiment"] = _step_record(cfg, d2, model_y, "step test, experiment plant")
        files.append(tests["experiment"].to_csv(runs_dir / "steptest_experiment_plant.csv"))
    return fit.rounded_model(cfg.ts), fit, files, tests


def experiment_step_test_model(cfg: ExperimentConfig, test: ClosedLoopResult,
                               plant: BalloonFinger) -> dict[str, float]:
    """The FOPDT the experiment plant's step test would give (the controllers never see it).

    Parameters
    ----------
    cfg : ExperimentConfig
        The run's settings.
    test : ClosedLoopResult
        The experiment plant's step test.
    plant : BalloonFinger
        The experiment plant (its input limits).
    """
    f = fit_fopdt(test.t, test.u, test.y, u_limits=(plant.u_min, plant.u_max))
    return {"gain": f.gain, "time_constant": f.time_constant, "delay": f.delay,
            "r2": f.r2}


def _plan(cfg: ExperimentConfig) -> list[tuple[str, Any, float]]:
    plan: list[tuple[str, Any, float]] = []
    for i, exp in enumerate(STEP_EXPERIMENTS):
        if exp in cfg.experiments:
            plan.append((exp, Step(cfg.steps[i]), cfg.step_duration))
    if "sinusoid" in cfg.experiments:
        plan.append(("sinusoid", cfg.sinusoid(), cfg.sinusoid_periods / cfg.sinusoid_frequency))
    return plan


def _run_plan(cfg: ExperimentConfig, plant: BalloonFinger, ctls: dict[str, Any],
              plan: list[tuple[str, Any, float]], runs_dir: Path, files: list[Path],
              say: _Phases,
              runs: dict[str, dict[str, ClosedLoopResult]]) -> None:
    """Every (experiment, controller) run into ``runs``; each CSV written as its run ends.

    ``runs`` is filled in place, so an interrupt keeps the finished runs.
    """
    total = max(1, len(plan) * len(ctls))
    say.begin("experiments")
    for exp, ref, duration in plan:
        for name, ctl in ctls.items():
            res = simulate(ctl, plant, ref, duration,
                           preview=cfg.preview_for(exp) and name != "pid",
                           label=CONTROLLER_LABELS[name])
            files.append(res.to_csv(runs_dir / f"{exp}_{name}.csv"))
            runs.setdefault(exp, {})[name] = res
            say.within(sum(map(len, runs.values())) / total, f"{exp} {CONTROLLER_LABELS[name]}")


def _observations(plant: BalloonFinger, cfg: ExperimentConfig) -> tuple[list[dict[str, Any]],
                                                                      dict[str, Any]]:
    """The PFC-alone observations O0-O4 (rows) and O3's two readings, as the calibration
    evaluates them: the step test on the nominal finger ``plant``, the runs on the
    experiment plant."""
    from pfcdob.paper.calibration import observations

    obs = observations(plant.params, cfg, cfg.variation())
    return obs.rows(), obs.o3_readings()


def _predictions_and_observations(cfg: ExperimentConfig, model: FOPDT, plant: BalloonFinger,
                                  met: dict[str, Any], out: Path, files: list[Path],
                                  say: _Phases) -> None:
    """The calibrated observations O0-O4 and the plant-variation study, into ``met``."""
    if cfg.observations and cfg.model is None:
        say.begin("PFC-alone observations O0-O4")
        met["observations"], met["o3"] = _observations(plant, cfg)
    if cfg.dob and cfg.population > 0:
        say.begin("plant variation")
        say.within(0.0, f"{cfg.population} fingers")
        files.append(_variation(cfg, model, met, out))


def _variation(cfg: ExperimentConfig, model: FOPDT, met: dict[str, Any], out: Path) -> Path:
    """Named drifts and the population (about the experiment plant) into ``met``; the
    population's CSV into ``out``."""
    from pfcdob.paper import variation

    params = cfg.variation().apply(cfg.nominal_params())
    met["variation"] = variation.variation(cfg, model, params)
    met["population"], table = variation.population(cfg, model, params, cfg.population,
                                                    seed=cfg.seed)
    return variation.write_population_csv(table, out / "population.csv")


def _nominal_runs(cfg: ExperimentConfig, model: FOPDT, plan: list[tuple[str, Any, float]]
                  ) -> dict[str, Any]:
    """Supplementary: PFC and PFC+DOB on the nominal finger (the plant as at its step test),
    the same experiments; metrics.json's ``nominal_plant`` (``step``, ``sinusoid``,
    ``improvement`` as the top-level ones)."""
    plant = cfg.make_plant()
    ctls = {"pfc": design_controller(cfg, model, plant, dob=False)}
    if cfg.dob:
        ctls["pfc_dob"] = design_controller(cfg, model, plant, dob=True)
    runs: dict[str, dict[str, ClosedLoopResult]] = {}
    for exp, ref, duration in plan:
        for name, ctl in ctls.items():
            runs.setdefault(exp, {})[name] = simulate(ctl, plant, ref, duration,
                                                      preview=cfg.preview_for(exp))
    m = compute_metrics(cfg, model, runs)
    return {k: m[k] for k in ("step", "sinusoid", "prediction_by_step", "improvement")}


def _supplementary(met: dict[str, Any], sens: dict[str, Any] | None,
                   robust: dict[str, Any] | None, margins: dict[str, Any] | None = None,
                   scheduled: dict[str, Any] | None = None) -> None:
    """Add the Q-cutoff sensitivity, both readings of eq. (11), max |Q_d Delta|, the loop
    margins and the scheduled controllers' runs to ``met``."""
    if margins is not None:
        met["margins"] = margins
    if scheduled is not None:
        met["scheduled"] = scheduled
    if sens is not None:
        for fc, v in sens.items():
            v["max_q_delta"] = (robust or {}).get("worst", {}).get(fc, math.nan)
        met["cutoff_sensitivity"] = sens
        met["q_readings"] = q_readings(sens, robust)
    if robust is not None:
        met["dob_robustness"] = {k: v for k, v in robust.items() if k != "curves"}


def loop_margins(cfg: ExperimentConfig, model: FOPDT) -> dict[str, Any]:
    """The whole loop's margins (:func:`pfcdob.analysis.loop`) of PFC and of PFC+DOB in
    both readings of eq. (11), on the identified model and on the nominal finger's
    small-signal model at the middle step's force."""
    from pfcdob.analysis import loop
    from pfcdob.dob import PAPER_CUTOFF_HZ

    force = float(cfg.steps[len(cfg.steps) // 2])
    plants = {"identified model": model,
              f"finger at {force:g} N": cfg.make_plant().linearize(force)}
    designs = {"pfc": {"dob": False},
               "pfc_dob_60rad": {"cutoff_hz": PAPER_CUTOFF_HZ},
               "pfc_dob_60hz": {"cutoff_hz": 60.0}}
    out: dict[str, Any] = {}
    for where, plant in plants.items():
        out[where] = {name: loop(PFCDOB(model, cfg.ts, cfg.tclrt, **kw), plant,
                                 n_freq=1500).to_dict() for name, kw in designs.items()}
    return out


#: the staircase of the operating-point models (MPa): about 1, 2, 3 and 4 N on the finger
STAIRCASE_LEVELS = (0.02, 0.04, 0.06, 0.08)
STAIRCASE_HOLD = 3.0


def scheduled_runs(cfg: ExperimentConfig, plan: list[tuple[str, Any, float]]
                   ) -> dict[str, Any]:
    """Supplementary: PFC and PFC+DOB scheduled over the operating-point map.

    The map is identified by a staircase on the nominal finger (its own test, as
    the FOPDT's); the scheduled controllers (schedule on the setpoint) run the
    same experiments on the experiment plant and on the nominal finger.
    metrics.json's ``scheduled``: ``step``, ``sinusoid``, ``improvement`` (the
    experiment plant, as the top-level ones), ``nominal_plant`` (the same on
    the nominal finger), ``population`` (as the top-level one, the same
    fingers) and ``map``.
    """
    from pfcdob.models import ModelMap
    from pfcdob.staircase import identify_staircase, staircase_test

    nominal = cfg.make_plant()
    data = staircase_test(nominal, STAIRCASE_LEVELS, hold=STAIRCASE_HOLD)
    mm: ModelMap = identify_staircase(data.t, data.u, data.y).model_map()
    out: dict[str, Any] = {"map": mm.to_dict(), "levels": list(STAIRCASE_LEVELS),
                           "schedule": "setpoint"}
    for where, plant in (("experiment", cfg.make_experiment_plant()), ("nominal", nominal)):
        ctls = {"pfc": PFCDOB(mm, cfg.ts, cfg.tclrt, dob=False, u_min=plant.u_min,
                              u_max=plant.u_max)}
        if cfg.dob:
            ctls["pfc_dob"] = PFCDOB(mm, cfg.ts, cfg.tclrt, cutoff_hz=cfg.cutoff_hz,
                                     u_min=plant.u_min, u_max=plant.u_max)
        runs: dict[str, dict[str, ClosedLoopResult]] = {}
        for exp, ref, duration in plan:
            for name, ctl in ctls.items():
                runs.setdefault(exp, {})[name] = simulate(ctl, plant, ref, duration,
                                                          preview=cfg.preview_for(exp))
        m = compute_metrics(cfg, mm.nominal(), runs)
        m = {k: m[k] for k in ("step", "sinusoid", "improvement")}
        if where == "experiment":
            out.update(m)
        else:
            out["nominal_plant"] = m
    if cfg.dob and cfg.population > 0:  # the same population as the plain controllers'
        from pfcdob.paper import variation

        params = cfg.variation().apply(cfg.nominal_params())
        out["population"], _ = variation.population(cfg, mm, params, cfg.population,
                                                    seed=cfg.seed)
    return out


def _run_supplementary(cfg: ExperimentConfig, model: FOPDT, exp_plant: BalloonFinger,
                       plan: list[tuple[str, Any, float]], say: _Phases,
                       extra: dict[str, Any]) -> None:
    """The Q-cutoff sensitivity, max |Q_d Delta| and the nominal finger's runs into ``extra``."""
    if cfg.dob and cfg.cutoff_sensitivity:
        say.begin("Q-cutoff sensitivity")
        extra["sens"] = cutoff_sensitivity(cfg, model, exp_plant, plan)
        extra["robust"] = dob_robustness_analysis(cfg, model, exp_plant.params)
    if cfg.dob and cfg.cutoff_sensitivity:
        say.begin("loop margins")
        extra["margins"] = loop_margins(cfg, model)
    if cfg.variation():
        say.begin("the same experiments on the nominal finger")
        extra["nominal"] = _nominal_runs(cfg, model, plan)
    if cfg.model is None:  # the staircase runs on the finger itself
        say.begin("operating-point models (a staircase, scheduled controllers)")
        extra["scheduled"] = scheduled_runs(cfg, plan)


def _plant_metrics(cfg: ExperimentConfig, met: dict[str, Any],
                   step_tests: dict[str, ClosedLoopResult], exp_plant: BalloonFinger,
                   nominal: dict[str, Any] | None) -> None:
    """``experiment_plant`` (with the FOPDT of its own step test) and ``nominal_plant``."""
    met["experiment_plant"] = cfg.variation().to_dict()
    if "experiment" in step_tests:
        met["experiment_plant"]["step_test_model"] = experiment_step_test_model(
            cfg, step_tests["experiment"], exp_plant)
    if nominal is not None:
        met["nominal_plant"] = nominal


class _Phases:
    """The reproduction's progress, phase by phase: ``progress(label, fraction)``.

    The phases are planned up front from the configuration (:func:`_plan_phases`); each
    helper announces its phase with :meth:`begin` before its work and, where it has
    parts, :meth:`within` as they finish. ``label`` names the phase, its number and the
    part (``"loop margins (6/9)"``); ``fraction`` is the whole reproduction's, each
    phase one equal share, so the bar stands at a phase's start while it works and
    reaches 1 only when everything is done.
    """

    def __init__(self, names: list[str], progress: Callable[[str, float], None] | None):
        self.names, self.progress = names, progress
        self.i = -1
        self.begun: list[str] = []

    def begin(self, name: str) -> None:
        self.i = self.names.index(name)
        self.begun.append(name)
        self.within(0.0)

    def within(self, fraction: float, part: str | None = None) -> None:
        if self.progress is None or self.i < 0:
            return
        n = len(self.names)
        what = self.names[self.i] + (f": {part}" if part else "")
        self.progress(f"{what} ({self.i + 1}/{n})", (self.i + min(max(fraction, 0.0), 1.0)) / n)

    def done(self) -> None:
        if self.progress is not None:
            self.progress("done", 1.0)


def _plan_phases(cfg: ExperimentConfig, figures: bool) -> list[str]:
    """The phases :func:`run_reproduce` goes through for ``cfg``, in order."""
    names = []
    if cfg.model is None:
        names.append("identification")
    names.append("experiments")
    if cfg.dob and cfg.cutoff_sensitivity:
        names += ["Q-cutoff sensitivity", "loop margins"]
    if cfg.variation():
        names.append("the same experiments on the nominal finger")
    if cfg.model is None:
        names.append("operating-point models (a staircase, scheduled controllers)")
    if cfg.observations and cfg.model is None:
        names.append("PFC-alone observations O0-O4")
    if cfg.dob and cfg.population > 0:
        names.append("plant variation")
    if figures:
        names.append("figures and report")
    return names


def _write_report(result: ReproduceResult, files: list[Path], say: _Phases,
                  t_start: float) -> None:
    """The figures and report.html (the last phase), into ``files``."""
    from pfcdob.paper import report

    say.begin("figures and report")
    share = len(report.FIGURES) / (len(report.FIGURES) + 1)  # the page is one part more
    files.extend(report.write_figures(result,
                                      progress=lambda f: say.within(f * share, "figures")))
    result.wall_time = time.perf_counter() - t_start
    files.append(report.write_html(result))


def run_reproduce(
    cfg: ExperimentConfig,
    out: str | Path,
    *,
    progress: Callable[[str, float], None] | None = None,
    figures: bool = True,
    force_model: bool = False,
) -> ReproduceResult:
    """Run the experiments, write CSVs, metrics.json, figures and report.html.

    Parameters
    ----------
    cfg : ExperimentConfig
        What to run.
    out : path
        Output directory (created; unrelated files are kept).
    progress : callable, optional
        ``progress(label, fraction)``: the phase (named, numbered) and the fraction of
        the whole done, at each phase's start and as its parts finish (the runs, the
        figures); ``"done", 1.0`` at the end.
    figures : bool
        Also draw the figures and write ``report.html`` (default).
    force_model : bool
        Design even from an identification whose checks have findings
        (otherwise :class:`pfcdob.identify.IdentificationError`).

    Returns
    -------
    ReproduceResult

    Notes
    -----
    On ``KeyboardInterrupt`` the finished runs' CSVs are already on disk;
    ``metrics.json`` is written for them (marked ``"interrupted": true``) and
    the interrupt is re-raised.
    """
    t_start = time.perf_counter()
    out = Path(out)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    plant = cfg.make_plant()
    exp_plant = cfg.make_experiment_plant()
    say = _Phases(_plan_phases(cfg, figures), progress)
    if cfg.model is None:
        say.begin("identification")
    model, fit, files, step_tests = _identify(cfg, plant, runs_dir, force_model)
    ctls = _controllers(cfg, model, exp_plant)
    plan = _plan(cfg)
    runs: dict[str, dict[str, ClosedLoopResult]] = {}
    extra: dict[str, Any] = {}
    interrupted = False
    try:
        _run_plan(cfg, exp_plant, ctls, plan, runs_dir, files, say, runs)
        _run_supplementary(cfg, model, exp_plant, plan, say, extra)
    except KeyboardInterrupt:
        interrupted = True
    sens, robust, nominal = (extra.get(k) for k in ("sens", "robust", "nominal"))
    met = compute_metrics(cfg, model, runs)
    _plant_metrics(cfg, met, step_tests, exp_plant, nominal)
    _supplementary(met, sens, robust, extra.get("margins"), extra.get("scheduled"))
    met["design"] = design_summary(cfg, ctls["pfc"])
    if not interrupted:
        _predictions_and_observations(cfg, model, plant, met, out, files, say)
    met["config"] = cfg.to_dict()
    if fit is not None:
        met["identification"] = fit.to_dict()
    if interrupted:
        met["interrupted"] = True
    files.append(write_json(out / "metrics.json", met))
    result = ReproduceResult(cfg, model, fit, runs, met, out, files=files, robustness=robust,
                             step_tests=step_tests)
    if interrupted:
        raise KeyboardInterrupt
    if figures:
        _write_report(result, files, say, t_start)
    result.wall_time = time.perf_counter() - t_start
    say.done()
    return result
