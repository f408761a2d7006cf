"""Closed-loop verification of designs: what :func:`pfcdob.tune` recommends must work.

Every candidate design (T_CLRT, Q cutoff, DOB on or off) is run as the final
controller, :class:`pfcdob.PFCDOB`, in closed loop: a step from rest to each
operating force and a sinusoid across them, on the measured plant and on any
population of plants given (on the virtual finger: fingers drawn about it).
A run passes when

- a step settles (5 % band) within the run, is not oscillatory
  (:func:`pfcdob.metrics.oscillation`) and overshoots by at most
  :attr:`Criteria.max_overshoot_pct`;
- the sinusoid's RMS tracking error after its first period is at most
  :attr:`Criteria.sine_error_limit` of its amplitude, and it does not
  oscillate about it (the error's reversals at most twice the sinusoid's own).

A candidate is *verified* when every run on the measured plant passes and at
most :attr:`Criteria.population_tolerance` of the population's runs fail.
Among the verified candidates, :func:`choose` takes the smallest cost: mean
settling time, sinusoid RMS error and input standard deviation (the input's
chatter over the last quarter of each step), each divided by the best value
among the verified candidates, multiplied (scale-free: halving any one of the
three is worth the same). See docs/tuning.md.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pfcdob.loop import ClosedLoopResult, Sinusoid, Step, simulate
from pfcdob.metrics import oscillation, settling_time
from pfcdob.models import FOPDT
from pfcdob.pfc_dob import PFCDOB

__all__ = [
    "VERIFY_SINE_PERIODS",
    "Candidate",
    "Criteria",
    "Verdict",
    "VerificationRun",
    "choose",
    "not_run",
    "sinusoid_for",
    "verify",
]


@dataclass(frozen=True)
class Candidate:
    """One design: T_CLRT, the Q cutoff and whether the DOB is on.

    Parameters
    ----------
    tclrt : float
        T_CLRT in s.
    cutoff_hz : float
        Q cutoff in Hz (ignored, and reported as nan, without the DOB).
    dob : bool
        PFC+DOB (``True``) or PFC alone.
    """

    tclrt: float
    cutoff_hz: float
    dob: bool = True

    def __post_init__(self) -> None:
        if not self.dob:
            object.__setattr__(self, "cutoff_hz", math.nan)

    @property
    def label(self) -> str:
        """``PFC+DOB, T_CLRT 0.05 s, Q 3 Hz`` or ``PFC, T_CLRT 0.05 s``."""
        if self.dob:
            return f"PFC+DOB, T_CLRT {self.tclrt:g} s, Q {self.cutoff_hz:.3g} Hz"
        return f"PFC, T_CLRT {self.tclrt:g} s"

    def controller(self, model: FOPDT, ts: float, u_min: float, u_max: float) -> PFCDOB:
        """The controller of this design (at rest)."""
        if self.dob:
            return PFCDOB(model, ts, self.tclrt, cutoff_hz=self.cutoff_hz, dob=True,
                          u_min=u_min, u_max=u_max)
        return PFCDOB(model, ts, self.tclrt, dob=False, u_min=u_min, u_max=u_max)


@dataclass(frozen=True)
class Criteria:
    """What a verification run must achieve (see the module docstring).

    Parameters
    ----------
    max_overshoot_pct : float
        Largest step overshoot in % (default 20).
    sine_error_limit : float
        Largest sinusoid RMS error as a fraction of its amplitude (default 0.5).
    population_tolerance : float
        Fraction of the population's runs that may fail, in [0, 1) (default 0.1).
    """

    max_overshoot_pct: float = 20.0
    sine_error_limit: float = 0.5
    population_tolerance: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_overshoot_pct) and self.max_overshoot_pct > 0):
            raise ValueError(f"max_overshoot_pct must be > 0, got {self.max_overshoot_pct!r}")
        if not (math.isfinite(self.sine_error_limit) and self.sine_error_limit > 0):
            raise ValueError(f"sine_error_limit must be > 0, got {self.sine_error_limit!r}")
        if not (math.isfinite(self.population_tolerance)
                and 0.0 <= self.population_tolerance < 1.0):
            raise ValueError("population_tolerance must be in [0, 1), got "
                             f"{self.population_tolerance!r}")


@dataclass(frozen=True)
class VerificationRun:
    """One closed-loop run of a candidate.

    Parameters
    ----------
    plant : str
        ``"measured"`` or ``"population i"``.
    experiment : str
        ``"step F N"`` or ``"sinusoid"``.
    passed : bool
        Whether the run met the criteria.
    reason : str
        Why it did not ("" when it passed).
    settling_time, overshoot_pct : float
        Step runs: 5 % settling time in s (nan: not settled), overshoot in %.
    reversals : int
        Error reversals (steps: after the first crossing; sinusoid: about it).
    input_std : float
        Step runs: standard deviation of the input over the last quarter (MPa).
    rms_error, max_error : float
        Sinusoid: tracking error after the first period (N).
    result : ClosedLoopResult or None
        The signals (kept for the measured plant only).
    """

    plant: str
    experiment: str
    passed: bool
    reason: str
    settling_time: float = math.nan
    overshoot_pct: float = math.nan
    reversals: int = 0
    input_std: float = math.nan
    rms_error: float = math.nan
    max_error: float = math.nan
    result: ClosedLoopResult | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {"plant": self.plant, "experiment": self.experiment, "passed": self.passed,
                "reason": self.reason, "settling_time": self.settling_time,
                "overshoot_pct": self.overshoot_pct, "reversals": self.reversals,
                "input_std": self.input_std, "rms_error": self.rms_error,
                "max_error": self.max_error}


@dataclass(frozen=True)
class Verdict:
    """A candidate's verification: its runs, whether it is verified, why not, its figures.

    Parameters
    ----------
    candidate : Candidate
        The design.
    runs : tuple of VerificationRun
        Every run, the measured plant's first.
    verified : bool
        Every measured run passed and the population's failures are within tolerance.
    reasons : tuple of str
        Why it is not verified (empty when it is).
    settling_time : float
        Mean step settling time on the measured plant (s; inf if one did not settle).
    overshoot_pct : float
        Largest step overshoot on the measured plant (%).
    input_std : float
        Mean input standard deviation of the measured steps (MPa).
    sine_rms : float
        Sinusoid RMS error on the measured plant (N).
    population_failed : float
        Fraction of the population's runs that failed (nan without a population).
    cost : float
        The selection cost (:func:`choose`; nan until chosen among others).
    """

    candidate: Candidate
    runs: tuple[VerificationRun, ...] = field(repr=False)
    verified: bool
    reasons: tuple[str, ...]
    settling_time: float
    overshoot_pct: float
    input_std: float
    sine_rms: float
    population_failed: float
    cost: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        c = self.candidate
        return {"tclrt": c.tclrt, "cutoff_hz": None if not c.dob else c.cutoff_hz,
                "dob": c.dob, "label": c.label, "verified": self.verified,
                "reasons": list(self.reasons), "settling_time": self.settling_time,
                "overshoot_pct": self.overshoot_pct, "input_std": self.input_std,
                "sine_rms_error": self.sine_rms, "population_failed": self.population_failed,
                "cost": self.cost, "runs": [r.to_dict() for r in self.runs]}


#: the verification sinusoid's length, in periods (:func:`verify`'s default)
VERIFY_SINE_PERIODS = 3.0


def sinusoid_for(forces: Sequence[float], frequency: float = 0.5) -> Sinusoid:
    """The verification sinusoid across the operating forces.

    From the smallest to the largest force (offset the midpoint, amplitude half
    the span); for one force ``f``, ``f +- f/2``.
    """
    lo, hi = min(forces), max(forces)
    if hi - lo < 1e-9:
        return Sinusoid(hi, 0.5 * hi, frequency)
    return Sinusoid(0.5 * (lo + hi), 0.5 * (hi - lo), frequency)


#: ``prepare(plant) -> plant``: bring a plant to rest before a run (the plant run on)
Prepare = Callable[[Any], Any]


def _step_run(name: str, ctl: PFCDOB, plant: Any, force: float, duration: float,
              criteria: Criteria, keep: bool) -> VerificationRun:
    res = simulate(ctl, plant, Step(force), duration, reset=False)
    exp = f"step {force:g} N"
    if not np.all(np.isfinite(res.y)):
        return VerificationRun(name, exp, False, "non-finite output",
                               result=res if keep else None)
    st = settling_time(res.t, res.r, res.y)
    osc = oscillation(res.t, res.r, res.y)
    n = len(res.u)
    ustd = float(np.std(res.u[n - max(2, n // 4):]))
    reasons = []
    if osc.oscillatory:
        reasons.append(f"oscillates ({osc.reversals} reversals, {osc.overshoot_pct:.0f} % "
                       "overshoot)")
    elif not math.isfinite(st):
        reasons.append(f"not settled within {duration:g} s")
    if not osc.oscillatory and osc.overshoot_pct > criteria.max_overshoot_pct:
        reasons.append(f"overshoot {osc.overshoot_pct:.0f} % > "
                       f"{criteria.max_overshoot_pct:g} %")
    return VerificationRun(name, exp, not reasons, "; ".join(reasons), settling_time=st,
                           overshoot_pct=osc.overshoot_pct, reversals=osc.reversals,
                           input_std=ustd, result=res if keep else None)


def _sine_run(name: str, ctl: PFCDOB, plant: Any, sine: Sinusoid, periods: float,
              criteria: Criteria, keep: bool) -> VerificationRun:
    res = simulate(ctl, plant, sine, periods * sine.period, reset=False)
    keep_from = res.t >= sine.period - 1e-12
    e = res.r[keep_from] - res.y[keep_from]
    if not np.all(np.isfinite(e)):
        return VerificationRun(name, "sinusoid", False, "non-finite output",
                               result=res if keep else None)
    rms, mx = float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))
    # reversals of the error beyond 10 % of the amplitude: a tracking loop that lags
    # reverses twice per period, one that oscillates about the sinusoid far more often
    band = 0.1 * sine.amplitude
    s = np.where(e > band, 1, np.where(e < -band, -1, 0))
    s = s[s != 0]
    rev = int(np.count_nonzero(np.diff(s) != 0))
    allowed = int(math.ceil(2 * (periods - 1))) * 2
    reasons = []
    if rms > criteria.sine_error_limit * sine.amplitude:
        reasons.append(f"sinusoid RMS error {rms:.3g} N > {criteria.sine_error_limit:g} x "
                       f"amplitude")
    if rev > allowed:
        reasons.append(f"oscillates about the sinusoid ({rev} reversals)")
    return VerificationRun(name, "sinusoid", not reasons, "; ".join(reasons), reversals=rev,
                           rms_error=rms, max_error=mx, result=res if keep else None)


def _runs_on(name: str, cand: Candidate, model: FOPDT, ts: float, limits: tuple[float, float],
             plant: Any, prepare: Prepare, forces: Sequence[float], sine: Sinusoid,
             step_duration: float, sine_periods: float, criteria: Criteria, keep: bool
             ) -> list[VerificationRun]:
    runs = []
    for f in forces:
        p = prepare(plant)
        runs.append(_step_run(name, cand.controller(model, ts, *limits), p, f, step_duration,
                              criteria, keep))
    p = prepare(plant)
    runs.append(_sine_run(name, cand.controller(model, ts, *limits), p, sine, sine_periods,
                          criteria, keep))
    return runs


def verify(
    candidate: Candidate,
    model: FOPDT,
    ts: float,
    limits: tuple[float, float],
    plant: Any,
    forces: Sequence[float],
    *,
    prepare: Prepare | None = None,
    population: Sequence[Any] = (),
    sine: Sinusoid | None = None,
    step_duration: float = 3.0,
    sine_periods: float = VERIFY_SINE_PERIODS,
    criteria: Criteria | None = None,
) -> Verdict:
    """Run ``candidate`` in closed loop on ``plant`` and ``population``; its :class:`Verdict`.

    Parameters
    ----------
    candidate : Candidate
        The design.
    model : FOPDT
        The model it is designed from.
    ts : float
        Sample time in s.
    limits : (float, float)
        Input limits of the controller (MPa).
    plant : Plant
        The measured plant (``ts``, ``step(u)``, ``reset()``).
    forces : sequence of float
        The step sizes in N (each from rest).
    prepare : callable, optional
        ``prepare(plant) -> plant`` brings a plant to rest before each run and
        returns the plant to run on (default: ``plant.reset()``).
    population : sequence of Plant
        More plants, each run the same way (their runs count against
        ``criteria.population_tolerance``).
    sine : Sinusoid, optional
        The sinusoid (default :func:`sinusoid_for` the forces).
    step_duration, sine_periods : float
        Length of a step run (s) and of the sinusoid (periods, > 1).
    criteria : Criteria, optional
        The pass criteria (default :class:`Criteria()`).

    Returns
    -------
    Verdict
    """
    criteria = Criteria() if criteria is None else criteria
    sine = sinusoid_for(forces) if sine is None else sine
    if not sine_periods > 1:
        raise ValueError(f"sine_periods must be > 1, got {sine_periods!r}")
    prepare = prepare if prepare is not None else _reset
    runs = _runs_on("measured", candidate, model, ts, limits, plant, prepare, forces, sine,
                    step_duration, sine_periods, criteria, keep=True)
    reasons = [f"{r.experiment}: {r.reason}" for r in runs if not r.passed]
    pop_runs: list[VerificationRun] = []
    for i, p in enumerate(population):
        pop_runs += _runs_on(f"population {i}", candidate, model, ts, limits, p, prepare,
                             forces, sine, step_duration, sine_periods, criteria, keep=False)
    failed = math.nan
    if pop_runs:
        failed = sum(not r.passed for r in pop_runs) / len(pop_runs)
        if failed > criteria.population_tolerance:
            # the most frequent reason; a tie goes to the one met first (deterministic:
            # a set's order would follow the interpreter's string hashing)
            worst = Counter(r.reason for r in pop_runs if not r.passed).most_common(1)[0][0]
            reasons.append(f"fails on {100 * failed:.0f} % of the population's runs "
                           f"(> {100 * criteria.population_tolerance:g} %; most often: "
                           f"{worst})")
    steps = [r for r in runs if r.experiment != "sinusoid"]
    settle = [r.settling_time for r in steps]
    return Verdict(
        candidate=candidate, runs=tuple(runs + pop_runs), verified=not reasons,
        reasons=tuple(reasons),
        settling_time=float(np.mean(settle)) if all(map(math.isfinite, settle)) else math.inf,
        overshoot_pct=max(r.overshoot_pct for r in steps),
        input_std=float(np.mean([r.input_std for r in steps])),
        sine_rms=runs[-1].rms_error, population_failed=failed)


def not_run(candidate: Candidate, reasons: Sequence[str]) -> Verdict:
    """The verdict of a candidate rejected before it ran (by ``reasons``): not verified,
    no runs, its figures nan.

    Parameters
    ----------
    candidate : Candidate
        The design.
    reasons : sequence of str
        Why it was not run (at least one).

    Returns
    -------
    Verdict
    """
    if isinstance(reasons, str) or not reasons:
        raise ValueError("a candidate that is not run needs its reasons, a sequence of "
                         f"strings, got {reasons!r}")
    return Verdict(candidate=candidate, runs=(), verified=False,
                   reasons=(*reasons[:-1], f"{reasons[-1]}: not run on the plant"),
                   settling_time=math.nan, overshoot_pct=math.nan, input_std=math.nan,
                   sine_rms=math.nan, population_failed=math.nan)


def _reset(plant: Any) -> Any:
    plant.reset()
    return plant


def choose(verdicts: Sequence[Verdict]) -> tuple[Verdict | None, tuple[Verdict, ...]]:
    """The verified candidate of least cost, and every verdict with its cost.

    The cost of a verified candidate is ``(settling/best) (sine_rms/best)
    (input_std/best)``, each divided by the best (smallest) value among the
    verified candidates (so the best possible cost is 1), each figure counted
    from a floor of 1 % of its median over the verified candidates (a figure
    near zero cannot decide alone); ties go to the earlier candidate. Unverified
    candidates keep a nan cost.

    Returns
    -------
    chosen : Verdict or None
        None when no candidate is verified.
    verdicts : tuple of Verdict
        The verdicts in their order, verified ones with their cost.
    """
    ok = [v for v in verdicts if v.verified]
    if not ok:
        return None, tuple(verdicts)
    keys = ("settling_time", "sine_rms", "input_std")
    # each figure counts from a floor of 1 % of its median over the verified candidates:
    # a figure near zero (a noise-free plant's input std, say) cannot decide alone
    floor = {k: max(0.01 * float(np.median([getattr(v, k) for v in ok])), 1e-12)
             for k in keys}
    best = {k: max(min(getattr(v, k) for v in ok), floor[k]) for k in keys}
    out = []
    for v in verdicts:
        if v.verified:
            cost = math.prod(max(getattr(v, k), floor[k]) / best[k] for k in keys)
            v = Verdict(**{**v.__dict__, "cost": float(cost)})
        out.append(v)
    chosen = min((v for v in out if v.verified), key=lambda v: v.cost)
    return chosen, tuple(out)
