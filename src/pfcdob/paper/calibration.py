"""Calibration of the virtual finger on the paper's PFC-alone observations.

The finger's parameters marked "assumption" (:data:`pfcdob.finger.PARAMETER_TABLE`)
are not known from the paper; they are chosen from physics (a first guess each,
:data:`FIRST_GUESS`) and then calibrated, within documented physical ranges
(:data:`SEARCH_RANGES`), so that *PFC alone* reproduces what the paper reports
of it. The PFC+DOB results are then predictions: **the DOB never runs here.**

The rule (docs/finger.md, "Calibration"):

- the identification step test runs on the nominal finger; the experiments
  run on the finger as it has varied since (the experiment plant,
  :class:`pfcdob.paper.variation.PlantVariation`: named physical parameters
  scaled x0.6-x1.7 or shifted, transport delay +0-30 ms), which the search
  chooses too (:data:`VARIATION_RANGES`), with a penalty on its size;
- the objective is the sum of the normalised violations of O0, O1, O2 and O4,
  plus a penalty on each parameter's distance from its first guess (log
  scale) and on the variation's size, so that nothing piles up at a range
  edge and the smallest variation that meets the observations wins.

Each candidate is treated exactly as ``pfcdob reproduce`` treats the shipped
finger: its own identification step test (the settings of
:class:`pfcdob.paper.config.ExperimentConfig`), an FOPDT fit with the delay
rounded to samples, ``PFCDOB(model, ts, tclrt, dob=False, ...)`` limited to
the experiment finger's input range, the same references (held setpoint for
the steps, preview for the sinusoid).

The observations (PFC alone, T_CLRT = 0.10 s unless said):

- **O0** (strict) the step test is first order plus dead time: the fit has no
  findings, its residual RMS is at most :data:`O0_MAX_RESIDUAL` times the
  noise and the identified dead time at most :data:`O0_MAX_DELAY`;
- **O1** settling (5 %) on each of the 1, 2, 3 N steps in 0.75-1.25 s;
- **O2** the model output does not converge to the setpoint:
  ``|model_output_final_error| >= 5 %`` of the step on at least two steps.
  The model output is the PFC's internal model ``yM(k-d)`` aligned with the
  measurement (:func:`model_output`); its final error is the mean of
  ``yM(k-d) - y`` over the last 0.5 s;
- **O3** (reported, not calibrated) T_CLRT = 0.10 s is the smallest
  non-vibrational choice, in two readings: deterministic (at 0.10 s no step
  response is oscillatory by :func:`pfcdob.metrics.oscillation`, at 0.05 s
  and 0.03 s at least two of three are) and noise-driven (the force ripple
  over the last second, sensor noise included, is at least
  :data:`RIPPLE_FACTOR` times the sensor noise: none at 0.10 s, at least two
  of three at 0.05 s and 0.03 s);
- **O4** the sinusoid's max error (after the first period) is 0.23 +- 0.04 N
  and the response lags: the lag (:func:`tracking_lag`) is at least
  :data:`MIN_LAG` and shifting ``y`` back by it at least halves the max error.

Every run is deterministic (fixed noise seed), so a calibration is
reproducible bit for bit. The step runs use the batch engine
(:func:`pfcdob.batch.run_batch`, which equals :func:`pfcdob.simulate` to
1e-12); the sinusoid uses :func:`pfcdob.simulate` (preview).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pfcdob.batch import FingerSpec, run_batch
from pfcdob.finger import BalloonFinger, FingerParams
from pfcdob.identify import fit_fopdt, step_test
from pfcdob.loop import Step, simulate
from pfcdob.metrics import oscillation, settling_time, tracking_metrics
from pfcdob.models import FOPDT, delay_samples
from pfcdob.paper.config import ExperimentConfig
from pfcdob.paper.experiment_plant import LIMITS, PlantVariation
from pfcdob.pfc_dob import PFCDOB

__all__ = [
    "CALIBRATED",
    "FIRST_GUESS",
    "MIN_LAG",
    "O0_MAX_DELAY",
    "O0_MAX_RESIDUAL",
    "RIPPLE_FACTOR",
    "SEARCH_RANGES",
    "TARGETS",
    "TCLRTS",
    "VARIATION_RANGES",
    "Observations",
    "SearchResult",
    "StepObservation",
    "at_edge",
    "candidates",
    "model_output",
    "observations",
    "observations_many",
    "prior_penalty",
    "search",
    "tracking_lag",
]

#: T_CLRT values of O3 (the first is the paper's design, O1, O2 and O4's).
TCLRTS = (0.10, 0.05, 0.03)
#: Window over which O2's model-output final error is averaged (s).
FINAL_WINDOW = 0.5
#: Window at the end of each step run over which O3's noise reading is measured (s).
RIPPLE_WINDOW = 1.0
#: O3's noise reading: a step run "vibrates" when its force ripple (std of y over the
#: last second, sensor noise included) is at least this many times the sensor noise.
RIPPLE_FACTOR = 2.0
#: Smallest lag of the sinusoid's output that counts as "lagging" (s).
MIN_LAG = 0.02
#: O4's target max error and tolerance (N); O1's settling window (s).
O4_TARGET, O4_TOL = 0.23, 0.04
O1_RANGE = (0.75, 1.25)
#: O0 (strict): the largest residual RMS of the step test's fit, in units of the noise,
#: and the largest identified dead time (s).
O0_MAX_RESIDUAL = 2.0
O0_MAX_DELAY = 0.100
#: The observations the calibration scores (O3 is reported, not calibrated).
CALIBRATED = ("O0", "O1", "O2", "O4")


def model_output(u: Any, model: FOPDT, ts: float) -> np.ndarray:
    """The internal model's output ``yM(k-d)`` aligned with the measurement.

    For PFC alone the parallel model is the identified FOPDT, discretised by
    ZOH, driven by the applied (clipped) input: ``yM(k+1) = a yM(k) + b u(k)``
    with ``a = exp(-ts/T)``, ``b = K (1 - a)``, from rest (``yM(0) = 0``),
    then delayed by ``d = round(L/ts)`` samples (zero before).

    Parameters
    ----------
    u : array_like
        Applied input per sample (MPa), ``u[k]`` held from ``k ts`` to ``(k+1) ts``.
    model : FOPDT
        The model the PFC was designed from.
    ts : float
        Sample time in s.
    """
    u = np.asarray(u, dtype=float).reshape(-1)
    a = math.exp(-ts / model.time_constant)
    b = model.gain * (1.0 - a)
    ym = np.empty(u.size)
    x = 0.0
    for k in range(u.size):  # a plain recursion (tests compare it with scipy's lfilter)
        ym[k] = x
        x = a * x + b * u[k]
    d = delay_samples(model.delay, ts, warn=False)
    out = np.zeros(u.size)
    if d < u.size:
        out[d:] = ym[: u.size - d]
    return out


@dataclass(frozen=True)
class StepObservation:
    """One PFC-alone step run: amplitude (N), T_CLRT (s) and what O1-O3 read from it.

    ``input_std`` (MPa) and ``ripple`` (N, sensor noise included) are the
    standard deviations of ``u`` and ``y`` over the run's last second: O3's
    noise reading.
    """

    amplitude: float
    tclrt: float
    settling_time: float
    overshoot_pct: float
    reversals: int
    oscillatory: bool
    model_output_final_error: float
    saturated_fraction: float
    input_std: float = math.nan
    ripple: float = math.nan


@dataclass
class Observations:
    """The PFC-alone observations O0-O4 of one finger (see the module docstring).

    ``params`` is the nominal finger (its step test gives ``model``),
    ``variation`` the change to the experiment plant on which the steps and
    the sinusoid ran.
    """

    params: FingerParams
    model: FOPDT
    fit_r2: float
    fit_findings: tuple[str, ...]
    fit_residual_ratio: float
    steps: list[StepObservation]
    sinusoid_max_error: float
    sinusoid_rms_error: float
    sinusoid_lag: float
    sinusoid_shifted_max_error: float
    config: ExperimentConfig = field(repr=False)
    variation: PlantVariation = field(default_factory=PlantVariation)
    noise_std: float = math.nan

    @property
    def experiment_params(self) -> FingerParams:
        """The experiment plant: ``params`` with ``variation`` applied."""
        return self.variation.apply(self.params)

    def step(self, amplitude: float, tclrt: float) -> StepObservation:
        for s in self.steps:
            if math.isclose(s.amplitude, amplitude) and math.isclose(s.tclrt, tclrt):
                return s
        raise KeyError((amplitude, tclrt))

    def design_steps(self) -> list[StepObservation]:
        """The runs at the design T_CLRT (0.10 s), in step order."""
        return [s for s in self.steps if math.isclose(s.tclrt, TCLRTS[0])]

    def _runs_at(self, tc: float) -> list[StepObservation]:
        return [s for s in self.steps if math.isclose(s.tclrt, tc)]

    # -- the targets -------------------------------------------------------
    def o0(self) -> bool:
        return (not self.fit_findings and self.fit_residual_ratio <= O0_MAX_RESIDUAL
                and self.model.delay <= O0_MAX_DELAY + 1e-12)

    def o1(self) -> bool:
        lo, hi = O1_RANGE
        return all(lo <= s.settling_time <= hi for s in self.design_steps())

    def o2(self) -> bool:
        n = sum(abs(s.model_output_final_error) >= 0.05 * s.amplitude
                for s in self.design_steps())
        return n >= 2

    def vibrates(self, s: StepObservation) -> bool:
        """O3's noise reading of one run: ripple >= RIPPLE_FACTOR x the sensor noise."""
        return bool(s.ripple >= RIPPLE_FACTOR * self.noise_std)

    def _o3_by(self, flag: Any) -> bool | None:
        if any(not self._runs_at(tc) for tc in TCLRTS):
            return None  # not measured (the search runs T_CLRT 0.10 s only)
        if any(flag(s) for s in self.design_steps()):
            return False
        return all(sum(bool(flag(s)) for s in self._runs_at(tc)) >= 2 for tc in TCLRTS[1:])

    def o3(self) -> bool | None:
        """O3, deterministic reading (``metrics.oscillation``); None when not measured."""
        return self._o3_by(lambda s: s.oscillatory)

    def o3_noise(self) -> bool | None:
        """O3, noise reading (the force ripple); None when not measured."""
        if not math.isfinite(self.noise_std) or self.noise_std <= 0:
            return None
        return self._o3_by(self.vibrates)

    def o4(self) -> bool:
        return (abs(self.sinusoid_max_error - O4_TARGET) <= O4_TOL
                and self.sinusoid_lag >= MIN_LAG
                and self.sinusoid_shifted_max_error <= 0.5 * self.sinusoid_max_error)

    def met(self) -> dict[str, bool | None]:
        """Each observation: met or not (O3's deterministic reading; None if not measured)."""
        return {"O0": self.o0(), "O1": self.o1(), "O2": self.o2(), "O3": self.o3(),
                "O4": self.o4()}

    def calibrated_met(self) -> bool:
        """Whether every calibrated observation (:data:`CALIBRATED`) is met."""
        m = self.met()
        return all(m[k] for k in CALIBRATED)

    def rows(self) -> list[dict[str, Any]]:
        """One row per observation: ``id``, ``observation``, ``paper``, ``target``,
        ``this_run`` (text with the numbers), ``met``, ``calibrated`` and ``why``
        (the measured reason when not met)."""
        ok = self.met()
        ds = self.design_steps()
        settle = " / ".join(f"{s.settling_time:.2f}" for s in ds)
        mo = " / ".join(f"{s.model_output_final_error:+.3f}" for s in ds)
        mo_pct = " / ".join(
            f"{100 * abs(s.model_output_final_error) / s.amplitude:.0f} %" for s in ds)
        cfg = self.config
        fit = ("no findings" if not self.fit_findings else "; ".join(self.fit_findings))
        rows = [
            {"id": "O0", "observation": "the identification step test (nominal finger) is "
             "first order plus dead time", "paper": "fitted by an FOPDT (eq. 10)",
             "target": f"no findings, residual RMS <= {O0_MAX_RESIDUAL:g} x noise, dead time "
             f"<= {1000 * O0_MAX_DELAY:.0f} ms",
             "this_run": f"{fit}; residual RMS {self.fit_residual_ratio:.2f} x noise, "
             f"dead time {1000 * self.model.delay:.0f} ms, R² {self.fit_r2:.4f}",
             "met": ok["O0"]},
            {"id": "O1", "observation": "settling 5 %, 1 / 2 / 3 N, T_CLRT 0.10 s",
             "paper": "about 1.0 s", "target": f"{O1_RANGE[0]}-{O1_RANGE[1]} s each",
             "this_run": f"{settle} s", "met": ok["O1"]},
            {"id": "O2", "observation": "model output final error yM(k-d) - y, 1 / 2 / 3 N",
             "paper": "considerably differs", "target": ">= 5 % of the step on >= 2 steps",
             "this_run": f"{mo} N ({mo_pct})", "met": ok["O2"]},
        ]
        if ok["O3"] is not None:
            rows.append(self._o3_row())
        rows.append(
            {"id": "O4", "observation": f"sinusoid {cfg.sinusoid_offset:g} +- "
             f"{cfg.sinusoid_amplitude:g} N at {cfg.sinusoid_frequency:g} Hz (preview), max error",
             "paper": "0.23 N, delayed greatly",
             "target": f"{O4_TARGET} +- {O4_TOL} N, lag >= {1000 * MIN_LAG:.0f} ms "
             "explaining >= half",
             "this_run": f"{self.sinusoid_max_error:.3f} N, lag "
             f"{1000 * self.sinusoid_lag:.0f} ms (shifted: "
             f"{self.sinusoid_shifted_max_error:.3f} N)", "met": ok["O4"],
             "why": self._o4_why()})
        for r in rows:
            r.setdefault("calibrated", r["id"] in CALIBRATED)
            if not r["met"] and not r.get("why"):
                r["why"] = f"this finger gives {r['this_run']}, the target is {r['target']}"
            r.setdefault("why", "")
        return rows

    def o3_readings(self) -> dict[str, Any]:
        """O3's two readings per T_CLRT: runs, verdicts and the numbers behind them."""
        out: dict[str, Any] = {"ripple_factor": RIPPLE_FACTOR, "noise_std": self.noise_std,
                               "deterministic": self.o3(), "noise": self.o3_noise(),
                               "tclrt": {}}
        for tc in TCLRTS:
            runs = self._runs_at(tc)
            out["tclrt"][f"{tc:.2f}"] = [
                {"step": s.amplitude, "oscillatory": s.oscillatory,
                 "overshoot_pct": s.overshoot_pct, "reversals": s.reversals,
                 "input_std": s.input_std, "ripple": s.ripple,
                 "vibrates": self.vibrates(s)} for s in runs]
        return out

    def _o3_row(self) -> dict[str, Any]:
        det, noi = self.o3(), self.o3_noise()
        parts = []
        for tc in TCLRTS:
            runs = self._runs_at(tc)
            parts.append(f"{tc:.2f} s: " + " / ".join(
                f"{'osc' if s.oscillatory else 'no'} ({s.overshoot_pct:.0f} %, "
                f"{s.reversals} rev, ripple {s.ripple / self.noise_std:.1f} x noise)"
                for s in runs))
        text = "; ".join(parts)
        verdict = (f"deterministic reading {'holds' if det else 'does not hold'}, noise "
                   f"reading {'holds' if noi else 'does not hold'}")
        why = "" if det else (
            "reported, not calibrated: in its deterministic reading O3 excludes the paper's "
            "DOB result on every plant modelled (docs/algorithms.md §4.4)")
        return {"id": "O3", "observation": "vibrational at small T_CLRT, 1 / 2 / 3 N: "
                "oscillatory (overshoot, reversals) and force ripple",
                "paper": "0.10 s is the smallest non-vibrational T_CLRT",
                "target": "none at 0.10 s; >= 2 of 3 at 0.05 and 0.03 s (either reading; "
                f"ripple >= {RIPPLE_FACTOR:g} x noise)",
                "this_run": f"{verdict}. {text}", "met": bool(det), "met_noise": noi,
                "calibrated": False, "why": why}

    def _o4_why(self) -> str:
        """The measured reason O4 is not met ('' when it is)."""
        if self.o4():
            return ""
        parts = []
        if abs(self.sinusoid_max_error - O4_TARGET) > O4_TOL:
            parts.append(f"the max error {self.sinusoid_max_error:.3f} N is outside "
                         f"{O4_TARGET} +- {O4_TOL} N")
        if self.sinusoid_shifted_max_error > 0.5 * self.sinusoid_max_error:
            parts.append(f"the error is not lag: shifted back by its {1000 * self.sinusoid_lag:.0f}"
                         f" ms lag the response still misses by "
                         f"{self.sinusoid_shifted_max_error:.3f} N")
        elif self.sinusoid_lag < MIN_LAG:
            parts.append(f"the lag {1000 * self.sinusoid_lag:.0f} ms is under "
                         f"{1000 * MIN_LAG:.0f} ms")
        return "; ".join(parts)

    def table(self) -> str:
        """The calibration table (Markdown): each observation, the paper and this finger."""
        m = self.model
        lines = [
            f"Identified model (nominal finger's step test): K = {m.gain:.4g} N/MPa, "
            f"T = {m.time_constant:.4g} s, L = {m.delay:.4g} s (R^2 = {self.fit_r2:.4f}).",
            "",
            "| observation (PFC alone) | paper | target | this finger | |",
            "|---|---|---|---|---|",
        ]
        for r in self.rows():
            mark = "met" if r["met"] else "**not met**"
            if not r["calibrated"]:
                mark = "reported: " + ("deterministic holds" if r["met"] else
                                       "deterministic does not hold") + ", noise " + (
                    "holds" if r.get("met_noise") else "does not hold")
            lines.append(f"| {r['id']} {r['observation']} | {r['paper']} | {r['target']} | "
                         f"{r['this_run'].replace('; ', '<br>')} | {mark} |")
        return "\n".join(lines)


def tracking_lag(r: np.ndarray, y: np.ndarray, ts: float, max_lag: float
                 ) -> tuple[float, float]:
    """How far ``y`` lags ``r``, and the max error once shifted back by that lag (O4).

    Parameters
    ----------
    r, y : numpy.ndarray
        Reference and output, sampled every ``ts`` (equal lengths).
    ts : float
        Sample time in s.
    max_lag : float
        Largest lag tried, in s (at least one sample).

    Returns
    -------
    tuple of float
        The lag in s (>= 0) maximising the correlation coefficient of ``r`` and
        ``y`` shifted back by it (over the same ``len(r) - max_lag/ts`` samples), and
        ``max |r(k) - y(k + lag)|`` over them.
    """
    nmax = max(1, int(round(max_lag / ts)))
    n = r.size - nmax
    a = r[:n] - r[:n].mean()
    a = a / (np.linalg.norm(a) or 1.0)
    # y's windows y[lag:lag + n] for every lag, each centred and normalised: the Pearson
    # correlation, so that a window that is not whole periods does not bias the lag
    w = np.lib.stride_tricks.sliding_window_view(y, n)[:nmax + 1]
    wc = w - w.mean(axis=1, keepdims=True)
    norms = np.linalg.norm(wc, axis=1)
    scores = (wc @ a) / np.where(norms > 0, norms, 1.0)
    best = int(np.argmax(scores))
    shifted = float(np.max(np.abs(r[:n] - y[best:best + n])))
    return best * ts, shifted


def _identify(params: FingerParams, cfg: ExperimentConfig
              ) -> tuple[FOPDT, float, tuple[str, ...], float]:
    """The design model, R^2, the fit's findings and its residual RMS over the noise level."""
    plant = BalloonFinger(params, seed=cfg.seed)
    data = step_test(plant, cfg.identification_amplitude,
                     duration=cfg.identification_duration, t_step=cfg.identification_t_step)
    fit = fit_fopdt(data.t, data.u, data.y, u_limits=(plant.u_min, plant.u_max))
    ratio = float(fit.checks.get("residual_ratio", math.nan))
    return fit.rounded_model(cfg.ts), float(fit.r2), tuple(fit.warnings), ratio


def _step_runs(cfg: ExperimentConfig, models: list[FOPDT], fingers: list[BalloonFinger],
               tclrts: tuple[float, ...], parallel: bool) -> list[list[StepObservation]]:
    """PFC alone on every step of ``cfg`` at every T_CLRT, per finger (one batch per step)."""
    ctls, specs = [], []
    for model, finger in zip(models, fingers, strict=True):
        for tc in tclrts:
            ctls.append(PFCDOB(model, cfg.ts, tc, dob=False, u_min=finger.u_min,
                               u_max=finger.u_max))
            specs.append(FingerSpec.from_finger(finger))
    nt = len(tclrts)
    steps: list[list[StepObservation]] = [[] for _ in fingers]
    for amp in cfg.steps:
        res = run_batch(ctls, specs, Step(amp), cfg.step_duration, record=True,
                        parallel=parallel)
        n = res.n_steps
        t = np.arange(n) * cfg.ts
        r = np.full(n, amp)
        tail = t >= t[-1] - FINAL_WINDOW + 1e-9
        last = t >= t[-1] - RIPPLE_WINDOW + 1e-9
        for i, finger in enumerate(fingers):
            model = models[i]
            for j, tc in enumerate(tclrts):
                y, u = res.y[i * nt + j], res.u[i * nt + j]
                osc = oscillation(t, r, y)
                mo = model_output(u, model, cfg.ts)
                at_limit = (u >= finger.u_max - 1e-12) | (u <= finger.u_min + 1e-12)
                steps[i].append(StepObservation(
                    amplitude=float(amp), tclrt=tc, settling_time=settling_time(t, r, y),
                    overshoot_pct=osc.overshoot_pct, reversals=osc.reversals,
                    oscillatory=osc.oscillatory,
                    model_output_final_error=float(np.mean(mo[tail] - y[tail])),
                    saturated_fraction=float(np.mean(at_limit)),
                    input_std=float(np.std(u[last])), ripple=float(np.std(y[last])),
                ))
    return steps


def observations_many(
    params: Sequence[FingerParams], config: ExperimentConfig | None = None,
    *, variations: Sequence[PlantVariation] | None = None,
    tclrts: Sequence[float] = TCLRTS, parallel: bool = True,
) -> list[Observations]:
    """:func:`observations` of many fingers (the step runs in one batch per step size).

    Parameters
    ----------
    params : sequence of FingerParams
        The nominal fingers (each one's step test gives its design model).
    config : ExperimentConfig, optional
        The reproduction's settings (default ``ExperimentConfig()``).
    variations : sequence of PlantVariation, optional
        The experiment plant of each finger (default: none, the experiments
        run on the nominal finger).
    tclrts : sequence of float
        T_CLRT values of the step runs: :data:`TCLRTS` (O3 measured), or
        ``(0.10,)`` for O0-O2 and O4 alone (the search).
    parallel : bool
        Let the batch engine use every core.
    """
    cfg = ExperimentConfig() if config is None else config
    params = list(params)
    if not params:
        raise ValueError("params is empty")
    for p in params:
        if not isinstance(p, FingerParams):
            raise ValueError(f"params must be FingerParams, got {type(p).__name__}")
        if abs(p.ts - cfg.ts) > 1e-12:
            raise ValueError(f"finger ts ({p.ts!r}) differs from the config's ({cfg.ts!r})")
    if variations is None:
        variations = [PlantVariation({})] * len(params)
    variations = list(variations)
    if len(variations) != len(params):
        raise ValueError(f"variations has {len(variations)} entries for {len(params)} fingers")
    tclrts = tuple(float(t) for t in tclrts)
    if not tclrts or not math.isclose(tclrts[0], TCLRTS[0]):
        raise ValueError(f"tclrts must start with the design T_CLRT {TCLRTS[0]}, got {tclrts!r}")
    idents = [_identify(p, cfg) for p in params]
    fingers = [BalloonFinger(v.apply(p), seed=cfg.seed)
               for p, v in zip(params, variations, strict=True)]
    steps = _step_runs(cfg, [m for m, *_r in idents], fingers, tclrts, parallel)
    out = []
    sin = cfg.sinusoid()
    duration = cfg.sinusoid_periods / cfg.sinusoid_frequency
    period = 1.0 / cfg.sinusoid_frequency
    for i, finger in enumerate(fingers):
        model, r2, findings, resid = idents[i]
        ctl = PFCDOB(model, cfg.ts, TCLRTS[0], dob=False, u_min=finger.u_min,
                     u_max=finger.u_max)
        res = simulate(ctl, finger, sin, duration, preview=True)
        tm = tracking_metrics(res.t, res.r, res.y, skip=period)
        keep = res.t >= res.t[0] + period - 1e-12
        lag, shifted = tracking_lag(res.r[keep], res.y[keep], cfg.ts, 0.25 * period)
        steps[i].sort(key=lambda s: (tclrts.index(s.tclrt), s.amplitude))
        out.append(Observations(
            params=params[i], model=model, fit_r2=r2, fit_findings=findings,
            fit_residual_ratio=resid, steps=steps[i],
            sinusoid_max_error=tm["max_error"], sinusoid_rms_error=tm["rms_error"],
            sinusoid_lag=lag, sinusoid_shifted_max_error=shifted, config=cfg,
            variation=variations[i], noise_std=finger.params.noise_std,
        ))
    return out


def observations(params: FingerParams | None = None,
                 config: ExperimentConfig | None = None,
                 variation: PlantVariation | None = None) -> Observations:
    """O0-O4 of one finger, PFC alone (the DOB never runs), as ``reproduce`` runs them.

    Parameters
    ----------
    params : FingerParams, optional
        The nominal finger (default: the shipped parameters).
    config : ExperimentConfig, optional
        Identification, step and sinusoid settings and the noise seed
        (default: ``ExperimentConfig()``, the reproduction's).
    variation : PlantVariation, optional
        The experiment plant (default: the config's, which is the shipped
        :data:`pfcdob.paper.variation.EXPERIMENT_PLANT` unless overridden).

    Returns
    -------
    Observations
        Per-run numbers (:class:`StepObservation` per step size and T_CLRT),
        the sinusoid's, the identified model; ``.met()`` and ``.table()``.
    """
    cfg = ExperimentConfig() if config is None else config
    var = cfg.variation() if variation is None else variation
    return observations_many([FingerParams() if params is None else params], cfg,
                             variations=[var])[0]


# ---------------------------------------------------------------------------
# the search
# ---------------------------------------------------------------------------
#: The calibrated parameters (all marked "assumption") and their physical ranges:
#: ``name: (low, high, reason)``.
SEARCH_RANGES: dict[str, tuple[float, float, str]] = {
    "reg_freq": (2.0, 15.0, "pressure loop of an electro-pneumatic regulator loaded by "
                            "~1-3 m of tube and the balloon: a few Hz to tens of Hz"),
    "reg_damping": (0.15, 1.0, "pneumatic pressure loops are underdamped to critically damped"),
    "tau_reg": (0.001, 0.03, "pilot valve of the regulator: ms to tens of ms"),
    "transport_delay": (0.005, 0.03, "tube of ~1-3 m at the speed of sound plus valve dead "
                                     "time"),
    "tau_bal_lo": (0.1, 0.5, "fill/exhaust time of ~10 cm^3 behind a small regulator, high "
                             "pressure"),
    "tau_bal_hi": (0.1, 0.8, "the same just above threshold (most compliant balloon)"),
    "force_k1": (40.0, 100.0, "effective area 40-100 mm^2 of the 445 mm^2 inner projection"),
    "force_k2": (20.0, 400.0, "stiffening of the wrap: local gain x1 to x3 from threshold "
                              "to p0"),
    "contact_angle_deg": (35.0, 65.0, "plate placed within the middle of the 90 deg range"),
    "friction_force": (0.01, 0.3, "tendon friction on the nylon sheet, up to ~0.1 N at the "
                                  "tip"),
    "creep_fraction": (0.05, 0.25, "silicone creep, 5-25 % within seconds"),
}

#: The first guess of each calibrated parameter, from physics before any run:
#: ``name: (value, reason)``. The objective penalises the distance from it.
FIRST_GUESS: dict[str, tuple[float, str]] = {
    "reg_freq": (10.0, "an industrial electro-pneumatic regulator's pressure loop, about "
                       "10 Hz with a short tube"),
    "reg_damping": (0.7, "a well-damped pressure loop, as regulator data sheets show"),
    "tau_reg": (0.01, "pilot valve: ms to tens of ms; 10 ms"),
    "transport_delay": (0.015, "about 2 m of tube (3 ms/m) plus valve dead time"),
    "tau_bal_lo": (0.25, "fill time of balloon + tube through a small regulator"),
    "tau_bal_hi": (0.4, "slower just above threshold, where the balloon is most compliant"),
    "force_k1": (60.0, "an effective area of 60 mm^2"),
    "force_k2": (200.0, "the wrap's local gain roughly doubles from threshold to p0"),
    "contact_angle_deg": (45.0, "the middle of the 90 deg joint range"),
    "friction_force": (0.1, "a nylon sheet under the tendon: small friction"),
    "creep_fraction": (0.12, "silicone creeps by 5-25 %; about 12 %"),
}

#: The experiment plant's search: ``name: (fields, kind, low, high, reason)``; the
#: fields of one name move together (one physical cause). Identity: scale 1, add 0.
VARIATION_RANGES: dict[str, tuple[tuple[str, ...], str, float, float, str]] = {
    "fill_time": (("tau_bal_lo", "tau_bal_hi"), "scale", *LIMITS["scale"],
                  "the balloon's fill/exhaust time since the step test"),
    "force_gain": (("force_k1", "force_k2"), "scale", *LIMITS["scale"],
                   "the balloon's force gain (effective area) since the step test"),
    "tube_delay": (("transport_delay",), "add", *LIMITS["add"]["transport_delay"],
                   "extra tube delay since the step test"),
}

#: Weights of the priors: per parameter ``|ln(x / x0)| / ln(high / low)``; of the
#: variation's size (:meth:`PlantVariation.size`); and a cost per changed cause, so that
#: a variation names as few causes as it needs.
PRIOR_WEIGHT = 0.1
VARIATION_WEIGHT = 0.5
VARIATION_CAUSE_COST = 0.05
#: Changes smaller than this (factor within 2 %, shift within 2 % of its bound) are no
#: change: the search does not report noise-sized causes.
VARIATION_DEADBAND = 0.02

#: The observations a search can score; the calibration rule scores :data:`CALIBRATED`.
TARGETS = ("O0", "O1", "O2", "O3", "O4")


def prior_penalty(params: FingerParams,
                  ranges: dict[str, tuple[float, float, str]] | None = None) -> float:
    """The distance of ``params`` from :data:`FIRST_GUESS` over ``ranges`` (log scale).

    ``PRIOR_WEIGHT * sum |ln(x / x0)| / ln(high / low)`` over the parameters of
    ``ranges`` (default :data:`SEARCH_RANGES`) that have a first guess.
    """
    ranges = SEARCH_RANGES if ranges is None else ranges
    pen = 0.0
    for k, (lo, hi, *_r) in ranges.items():
        if k not in FIRST_GUESS or lo <= 0 or hi <= lo:
            continue
        x0 = FIRST_GUESS[k][0]
        pen += abs(math.log(getattr(params, k) / x0)) / math.log(hi / lo)
    return PRIOR_WEIGHT * pen


def at_edge(value: float, lo: float, hi: float, tol: float = 0.02) -> bool:
    """Whether ``value`` lies within ``tol`` of its range's width from either end."""
    w = hi - lo
    return w > 0 and (value - lo <= tol * w or hi - value <= tol * w)


def _score(obs: Observations, targets: Sequence[str] = CALIBRATED,
           ranges: dict[str, tuple[float, float, str]] | None = None,
           *, priors: bool = True) -> float:
    """Normalised violations of ``targets`` (0 when every one is met), plus the priors'
    and the variation's penalties when ``priors``."""
    lo, hi = O1_RANGE[0] + 0.05, O1_RANGE[1] - 0.05  # a margin inside the target
    pen = 0.0
    ds = obs.design_steps()
    if "O1" in targets:
        for s in ds:
            st = s.settling_time
            pen += 4.0 if not math.isfinite(st) else max(0.0, lo - st, st - hi) / 0.25
    if "O2" in targets:
        mo = sorted((abs(s.model_output_final_error) / s.amplitude for s in ds), reverse=True)
        pen += max(0.0, 0.05 - mo[1]) / 0.05

    def osc_score(s: StepObservation) -> float:  # >= 1 means oscillatory
        return max(s.reversals / 3.0, s.overshoot_pct / 25.0)

    if "O3" in targets:
        pen += sum(max(0.0, osc_score(s) - 0.8) for s in ds)  # a margin below the threshold
        for tc in TCLRTS[1:]:
            sc = sorted((osc_score(s) for s in obs.steps if math.isclose(s.tclrt, tc)),
                        reverse=True)
            pen += max(0.0, 1.2 - min(sc[1], 2.0)) if len(sc) > 1 else 2.0
    if "O4" in targets:
        pen += max(0.0, abs(obs.sinusoid_max_error - O4_TARGET) - 0.5 * O4_TOL) / O4_TOL
        pen += max(0.0, MIN_LAG - obs.sinusoid_lag) / MIN_LAG
        # ... and the lag explains the error: shifted by it, at most half remains (with a
        # margin: 0.45, so the shipped finger is not on the boundary)
        e = obs.sinusoid_max_error
        ratio = obs.sinusoid_shifted_max_error / e if e > 0.0 else math.inf
        pen += min(max(0.0, ratio - 0.45) / 0.5, 2.0) if math.isfinite(ratio) else 2.0
    if "O0" in targets:  # strict: the paper fits its step test by an FOPDT (eq. 10)
        if obs.fit_findings:
            pen += 2.0
        pen += max(0.0, obs.fit_residual_ratio - 0.9 * O0_MAX_RESIDUAL) / O0_MAX_RESIDUAL
        pen += max(0.0, obs.model.delay - O0_MAX_DELAY) / O0_MAX_DELAY
        if not math.isfinite(obs.fit_residual_ratio):
            pen += 2.0
    if priors:
        pen += prior_penalty(obs.params, ranges) + _variation_cost(obs.variation)
    return pen


def _variation_cost(var: PlantVariation) -> float:
    causes = {_CAUSE.get(k, k) for k in var.changes}
    return VARIATION_WEIGHT * var.size() + VARIATION_CAUSE_COST * len(causes)


_CAUSE = {"tau_bal_hi": "tau_bal_lo", "force_k2": "force_k1"}


def _check_targets(targets: Sequence[str]) -> tuple[str, ...]:
    if isinstance(targets, str):
        raise ValueError(f"targets must be a sequence of names from {TARGETS}, got {targets!r}")
    out = tuple(targets)
    bad = [t for t in out if t not in TARGETS]
    if bad or not out:
        raise ValueError(f"targets must be a non-empty subset of {TARGETS}, got {targets!r}")
    return out


def _variation_from(values: dict[str, float], vranges: dict[str, Any]) -> PlantVariation:
    changes = {}
    for name, v in values.items():
        fields_, how, lo, hi, *_r = vranges[name]
        if how == "scale" and abs(math.log(v)) < VARIATION_DEADBAND:
            continue
        if how == "add" and abs(v) < VARIATION_DEADBAND * max(abs(lo), abs(hi)):
            continue
        for f in fields_:
            changes[f] = (how, float(v))
    return PlantVariation(changes)


def _variation_values(var: PlantVariation, vranges: dict[str, Any]) -> dict[str, float]:
    ch = var.changes
    out = {}
    for name, (fields_, how, *_r) in vranges.items():
        v = ch.get(fields_[0])
        out[name] = v[1] if v is not None and v[0] == how else (1.0 if how == "scale" else 0.0)
    return out


def _pair(base: FingerParams, kw: dict[str, float], vv: dict[str, float],
          vranges: dict[str, Any]) -> tuple[FingerParams, PlantVariation] | None:
    """``base`` with ``kw`` and the variation ``vv``; None when either is not physical."""
    try:
        p = FingerParams(**{**base.to_dict(), **kw})
        var = _variation_from(vv, vranges)
        var.apply(p)
    except ValueError:
        return None
    return p, var


def candidates(base: FingerParams, n: int, seed: int = 0,
               ranges: dict[str, tuple[float, float, str]] | None = None,
               variation_ranges: dict[str, Any] | None = None,
               ) -> list[tuple[FingerParams, PlantVariation]]:
    """``n`` (finger, experiment plant) pairs filling the ranges (scrambled Sobol, seeded).

    Parameters
    ----------
    base : FingerParams
        Gives the parameters outside ``ranges``.
    n : int
        Number of points drawn.
    seed : int
        The Sobol scrambling seed.
    ranges : dict, optional
        The nominal finger's ranges (default :data:`SEARCH_RANGES`).
    variation_ranges : dict, optional
        The experiment plant's (default :data:`VARIATION_RANGES`; ``{}``: no
        variation).

    Sets that are not physically valid (``FingerParams`` refuses them, e.g. no
    p0 within the regulator's range) are skipped.
    """
    from scipy.stats import qmc

    ranges = SEARCH_RANGES if ranges is None else ranges
    vranges = VARIATION_RANGES if variation_ranges is None else variation_ranges
    names = list(ranges)
    vnames = list(vranges)
    pts = qmc.Sobol(len(names) + len(vnames), scramble=True, seed=seed).random(n)
    out = []
    for row in pts:
        kw = {k: ranges[k][0] + x * (ranges[k][1] - ranges[k][0])
              for k, x in zip(names, row, strict=False)}
        vv = {k: vranges[k][2] + x * (vranges[k][3] - vranges[k][2])
              for k, x in zip(vnames, row[len(names):], strict=True)}
        pair = _pair(base, kw, vv, vranges)
        if pair is not None:
            out.append(pair)
    return out


def _within(base: FingerParams, var: PlantVariation,
            ranges: dict[str, tuple[float, float, str]], vranges: dict[str, Any]) -> bool:
    """Whether ``(base, var)`` is a point of the search's ranges."""
    bv = _variation_values(var, vranges)
    return (all(lo <= getattr(base, k) <= hi for k, (lo, hi, *_r) in ranges.items())
            and all(vranges[k][2] <= v <= vranges[k][3] for k, v in bv.items())
            and _variation_from(bv, vranges) == var)


def _global_points(base: FingerParams, base_variation: PlantVariation, n: int, seed: int,
                   ranges: dict[str, tuple[float, float, str]], vranges: dict[str, Any]
                   ) -> list[tuple[FingerParams, PlantVariation]]:
    """The global stage's points; the base first when within the ranges (so a search never
    returns a finger worse than the one it started from)."""
    pts = candidates(base, n, seed, ranges, vranges)
    if not pts:
        raise ValueError("no valid candidate in ranges (FingerParams refused every point)")
    if _within(base, base_variation, ranges, vranges):
        pts = [(base, base_variation), *pts]
    return pts


def _check_ranges(ranges: dict[str, tuple[float, float, str]]) -> None:
    if not ranges:
        raise ValueError("ranges is empty")
    known = set(FingerParams.__dataclass_fields__)
    for k, (lo, hi, *_rest) in ranges.items():
        if k not in known:
            raise ValueError(f"ranges: unknown finger parameter {k!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"ranges[{k!r}] must be finite with low <= high, got {(lo, hi)!r}")


def _neighbours(obs: Observations, ranges: dict[str, tuple[float, float, str]],
                vranges: dict[str, Any], n: int, step: float, rng: np.random.Generator
                ) -> list[tuple[FingerParams, PlantVariation]]:
    """``n`` Gaussian perturbations (``step`` of each range, clipped) of a candidate."""
    cur_v = _variation_values(obs.variation, vranges)
    out = []
    for _ in range(n):
        kw = {}
        for k, (lo, hi, _why) in ranges.items():
            v = getattr(obs.params, k) + step * (hi - lo) * rng.standard_normal()
            kw[k] = min(max(v, lo), hi)
        vv = {}
        for k, (_f, _how, lo, hi, _why) in vranges.items():
            v = cur_v[k] + step * (hi - lo) * rng.standard_normal()
            vv[k] = min(max(v, lo), hi)
        pair = _pair(obs.params, kw, vv, vranges)
        if pair is not None:
            out.append(pair)
    return out


@dataclass
class SearchResult:
    """The best (finger, experiment plant) found, its observations and the search's record.

    ``history`` holds ``(score, {name: value})`` per candidate, the variation's
    search variables (:data:`VARIATION_RANGES`) among the names.
    """

    best: FingerParams
    observations: Observations
    score: float
    evaluated: int
    history: list[tuple[float, dict[str, float]]] = field(repr=False, default_factory=list)
    variation: PlantVariation = field(default_factory=PlantVariation)


def search(
    base: FingerParams | None = None, *, n_global: int = 256, n_local: int = 4,
    local_size: int = 32, seed: int = 0, config: ExperimentConfig | None = None,
    progress: Any = None, ranges: dict[str, tuple[float, float, str]] | None = None,
    targets: Sequence[str] = CALIBRATED, base_variation: PlantVariation | None = None,
    variation_ranges: dict[str, Any] | None = None,
) -> SearchResult:
    """Choose the assumption parameters and the experiment plant to meet ``targets``.

    A global stage (``n_global`` scrambled Sobol points over the ranges; ``base``
    with ``base_variation`` competes when within them), then ``n_local`` rounds
    of ``local_size`` Gaussian steps around the best so far (10 % of each range,
    halved every four rounds; clipped). Deterministic for a given ``seed``. The
    DOB is never run.

    Parameters
    ----------
    base : FingerParams, optional
        The starting finger (default: the shipped one); gives every parameter
        outside ``ranges``.
    n_global, n_local, local_size, seed : int
        The search's size and seed.
    config : ExperimentConfig, optional
        The reproduction's settings.
    progress : callable, optional
        ``progress(message)`` after each stage.
    ranges : dict, optional
        Replaces :data:`SEARCH_RANGES` (same layout, e.g. narrowed ranges or an
        added ``stiction_force``).
    targets : sequence of str
        The observations scored (default :data:`CALIBRATED`, the rule; other
        subsets of :data:`TARGETS` are for what-if studies).
    base_variation : PlantVariation, optional
        The experiment plant competing with ``base`` (default: the shipped one).
    variation_ranges : dict, optional
        Replaces :data:`VARIATION_RANGES`; ``{}`` searches no variation (the
        experiments on the nominal finger).
    """
    targets = _check_targets(targets)
    cfg = ExperimentConfig() if config is None else config
    base = FingerParams() if base is None else base
    say = progress or (lambda msg: None)
    history: list[tuple[float, dict[str, float]]] = []
    ranges = SEARCH_RANGES if ranges is None else ranges
    vranges = VARIATION_RANGES if variation_ranges is None else variation_ranges
    _check_ranges(ranges)
    names = list(ranges)
    tclrts = TCLRTS if "O3" in targets else TCLRTS[:1]
    if base_variation is None:
        base_variation = cfg.variation() if vranges else PlantVariation({})

    def evaluate(ps: list[tuple[FingerParams, PlantVariation]]
                 ) -> list[tuple[float, FingerParams, Observations]]:
        obs = observations_many([p for p, _ in ps], cfg, variations=[v for _, v in ps],
                                tclrts=tclrts)
        out = [(_score(o, targets, ranges), o.params, o) for o in obs]
        history.extend(
            (sc, {**{k: getattr(o.params, k) for k in names},
                  **_variation_values(o.variation, vranges)}) for sc, _, o in out)
        return out

    results = []
    pts = _global_points(base, base_variation, n_global, seed, ranges, vranges)
    for a in range(0, len(pts), 64):
        results += evaluate(pts[a:a + 64])
        say(f"global {min(a + 64, len(pts))}/{len(pts)}: best {min(r[0] for r in results):.3f}")
    best = min(results, key=lambda r: r[0])
    rng = np.random.default_rng(seed)
    for rnd in range(n_local):
        if best[0] == 0.0:
            break
        ps = _neighbours(best[2], ranges, vranges, local_size, 0.1 * 0.5 ** (rnd // 4), rng)
        res = evaluate(ps)
        cand = min(res, key=lambda r: r[0])
        if cand[0] < best[0]:
            best = cand
        say(f"local {rnd + 1}/{n_local}: best {best[0]:.3f}")
    return SearchResult(best[1], best[2], best[0], len(history), history,
                        variation=best[2].variation)
