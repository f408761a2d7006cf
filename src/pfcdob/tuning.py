"""Tuning from measurements: the model, the Q cutoff and T_CLRT chosen on the plant itself.

The paper chose its two design numbers by trial: T_CLRT "the smallest ... such
that it does not become a vibrational response" and the Q cutoff "by
experiment". :func:`tune` automates both on any plant (``ts``, ``output``,
``step(u)``, ``reset()``; for hardware, a backend paced as a plant,
:class:`pfcdob.hw.steptest.PacedPlant`), in four steps (docs/tuning.md):

1. the identification step test and the FOPDT fit with its quality checks
   (:meth:`pfcdob.identify.FitResult.check`);
2. at each named operating force, the input that holds it (found on the plant
   with the model's gain) and sine tests about it
   (:func:`pfcdob.robustness.frequency_response`);
3. the Q cutoff: the largest candidate whose measured ``max |Q_d Delta|`` is
   at most the margin over every operating point
   (:func:`pfcdob.robustness.choose_cutoff`);
4. T_CLRT: closed-loop steps with PFC alone, the slowest candidate first, then
   a bisection for the edge between the candidates that oscillate and those
   that do not (:func:`pfcdob.metrics.oscillation`, the definition the
   reproduction uses; oscillation taken as monotone in T_CLRT, as the paper's
   descent "until it vibrates" takes it); the smallest non-oscillatory one is
   the rule's T_CLRT. The number of trials is bounded.
5. Verification (:mod:`pfcdob.verification`): the candidate designs about
   the rule's choice (a line search over the rule's T_CLRT and slower
   non-oscillatory ones, from the fastest, with the rule's cutoff; then the
   next lower passing cutoff and the DOB off at the T_CLRT of least cost) run
   as the final controller in closed loop:
   steps to every operating force and a sinusoid across them, on the plant
   and on ``population``. The design is the verified candidate of least cost;
   when none is verified there is no design, and the verdicts say why.

Every input the plant receives is clipped to the safe limits, every phase
starts from rest (reset, then the safe input held), and the plant is left at
the safe input. :func:`tune_from_records` applies steps 1 and 3 to a recorded
step test and frequency response (no trials: T_CLRT is given).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pfcdob.dob import BUTTERWORTH_DAMPING
from pfcdob.identify import (
    FitResult,
    StepTestData,
    _samples_read,
    _say_resumed,
    fit_fopdt,
    step_test,
)
from pfcdob.loop import ClosedLoopResult, Step, simulate
from pfcdob.metrics import oscillation, settling_time
from pfcdob.modelio import Design
from pfcdob.models import FOPDT, check_finite, check_positive
from pfcdob.pfc_dob import PFCDOB
from pfcdob.robustness import (
    DEFAULT_CUTOFFS,
    DEFAULT_MARGIN,
    CutoffChoice,
    choose_cutoff,
    frequency_response,
    q_delta,
)
from pfcdob.verification import Candidate, Criteria, Verdict, choose, not_run, verify

__all__ = [
    "DEFAULT_TCLRTS",
    "HIGH_MS",
    "LOW_GM_DB",
    "SineTest",
    "TclrtTrial",
    "TuneResult",
    "planned_plant_time",
    "tune",
    "tune_from_records",
]

#: margins flagged in tune's printout and tune.html: a gain margin under this (dB) ...
LOW_GM_DB = 6.0
#: ... or a sensitivity peak over this (a common robustness floor: 6 dB and Ms 2, about
#: 30 deg of phase margin)
HIGH_MS = 2.0

#: T_CLRT candidates in s: the slowest tried first, then a bisection (:func:`_search_tclrt`).
DEFAULT_TCLRTS = (0.5, 0.3, 0.2, 0.15, 0.1, 0.07, 0.05, 0.03, 0.02)

#: Progress callback: ``progress(phase, done, total)`` in seconds of plant time.
Progress = Callable[[str, float, float], None]


@dataclass(frozen=True)
class SineTest:
    """The sine tests about one operating point (see :func:`pfcdob.robustness.frequency_response`).

    Parameters
    ----------
    freqs_hz : tuple of float
        Test frequencies in Hz (those at or above the Nyquist frequency are dropped).
    amplitude : float
        Sine amplitude in input units (MPa for the finger), > 0: small, for a
        small-signal response.
    settle, transient, min_duration : float
        Hold before each sine, start-up discarded, shortest fit window (s). No
        hold by default: the operating point was just held, and each sine
        starts from the end of the one before, its start-up (at least a period
        and ``transient``) discarded; on the noise-free virtual finger at 1 N
        the response then differs from one measured after a 1 s hold by under
        1 % up to 40 Hz (0.7 % measured; 2-14 % above, where the response is
        under the sensor noise: tests/test_tune.py), for 16 s less plant time
        per force.
    periods : int
        Whole periods fitted.
    """

    freqs_hz: tuple[float, ...] = tuple(float(f) for f in np.geomspace(0.5, 200.0, 16))
    amplitude: float = 0.005
    settle: float = 0.0
    periods: int = 4
    min_duration: float = 1.0
    transient: float = 1.0

    def __post_init__(self) -> None:
        f = tuple(float(v) for v in self.freqs_hz)
        if not f or not all(math.isfinite(v) and v > 0 for v in f):
            raise ValueError(f"freqs_hz must be frequencies > 0 Hz, got {self.freqs_hz!r}")
        object.__setattr__(self, "freqs_hz", f)
        check_positive("amplitude", self.amplitude)
        for name in ("settle", "transient", "min_duration"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be >= 0 s, got {getattr(self, name)!r}")

    def usable(self, ts: float) -> np.ndarray:
        """The frequencies below the Nyquist frequency ``1/(2 ts)``."""
        f = np.asarray(self.freqs_hz)
        return f[f < 0.5 / ts]

    def duration(self, ts: float) -> float:
        """Plant time in s of the tests at one operating point."""
        f = self.usable(ts)
        return float(np.sum(self.settle + np.maximum(1.0 / f, self.transient)
                            + np.maximum(self.periods / f, self.min_duration)))


@dataclass(frozen=True)
class TclrtTrial:
    """One closed-loop step with PFC alone: a T_CLRT, a step to a force, its verdict.

    Parameters
    ----------
    tclrt : float
        T_CLRT in s.
    force : float
        Step size in N (from rest).
    oscillatory : bool
        :func:`pfcdob.metrics.oscillation` of the response.
    reversals : int
        Error reversals after the first crossing.
    overshoot_pct : float
        Overshoot in % of the step.
    settling_time : float
        5 % settling time in s (nan if it did not settle).
    result : ClosedLoopResult
        The run (t from the start of the trial).
    """

    tclrt: float
    force: float
    oscillatory: bool
    reversals: int
    overshoot_pct: float
    settling_time: float
    result: ClosedLoopResult = field(repr=False)


@dataclass(frozen=True)
class TuneResult:
    """What :func:`tune` measured and chose.

    Parameters
    ----------
    model : FOPDT
        The identified model, delay rounded to samples.
    fit : FitResult
        The fit of the step test, with its checks.
    step_test : StepTestData
        The recorded step test.
    ts : float
        Sample time in s.
    forces : tuple of float
        The operating points in N.
    inputs : tuple of float
        The input in MPa that holds each force (nan when read from a record).
    freqs_hz : numpy.ndarray
        The sine-test frequencies in Hz.
    response : numpy.ndarray
        Measured frequency response, complex, shape (points, frequencies).
    cutoff : CutoffChoice
        ``max |Q_d Delta|`` per candidate cutoff and the chosen cutoff.
    trials : tuple of TclrtTrial
        The T_CLRT trials in the order run (empty when T_CLRT was given).
    tclrt : float
        The chosen (or given) T_CLRT in s.
    tclrt_note : str
        How T_CLRT was chosen.
    u_min, u_max : float
        The safe input limits (MPa), also the design's limits.
    verdicts : tuple of Verdict
        The closed-loop verification of every candidate (step 5).
    chosen : Verdict or None
        The verified candidate of least cost, the design; None when no
        candidate was verified (then :meth:`to_design` raises).
    verification_note : str
        What the verification ran on.
    margins : dict
        The design's loop margins (:func:`pfcdob.analysis.loop`) per force
        (``"2"`` -> ``LoopAnalysis.to_dict()``), on the plant's small-signal
        model there (``plant.linearize``) or, without one, the identified model.
    margins_note : str
        What the margins were computed on, and which candidates they rejected.
    margins_measured : dict
        The design's margins on the measured responses per force
        (:func:`pfcdob.analysis.loop_measured`; ``stable`` null).
    plant_time : dict
        Plant time in s spent per phase (``step``, ``sines``, ``tclrt``, ``verify``),
        its ``total`` and the ``planned`` total (:func:`planned_plant_time`); empty
        offline.
    """

    model: FOPDT
    fit: FitResult = field(repr=False)
    step_test: StepTestData = field(repr=False)
    ts: float
    forces: tuple[float, ...]
    inputs: tuple[float, ...]
    freqs_hz: np.ndarray = field(repr=False)
    response: np.ndarray = field(repr=False)
    cutoff: CutoffChoice = field(repr=False)
    trials: tuple[TclrtTrial, ...] = field(repr=False)
    tclrt: float
    tclrt_note: str
    u_min: float
    u_max: float
    verdicts: tuple[Verdict, ...] = field(default=(), repr=False)
    chosen: Verdict | None = None
    verification_note: str = ""
    margins: dict[str, Any] = field(default_factory=dict, repr=False)
    margins_note: str = ""
    margins_measured: dict[str, Any] = field(default_factory=dict, repr=False)
    plant_time: dict[str, float] = field(default_factory=dict, repr=False)

    @property
    def cutoff_hz(self) -> float:
        """The Q cutoff the |Q_d Delta| rule chose, in Hz (the design's is :attr:`chosen`)."""
        return self.cutoff.cutoff_hz

    @property
    def verified(self) -> bool:
        """Whether a candidate passed its closed-loop verification."""
        return self.chosen is not None

    def why_not_verified(self) -> str:
        """One line: why no candidate was verified (the best one's reasons)."""
        if self.chosen is not None:
            return ""
        if not self.verdicts:
            return "no candidate was verified"
        # the closest of those that ran (a candidate not run has no figures), its
        # settling nan counted as the slowest
        ran = [v for v in self.verdicts if v.runs] or list(self.verdicts)
        best = min(ran, key=lambda v: (len(v.reasons), math.inf if math.isnan(
            v.settling_time) else v.settling_time))
        return (f"no candidate design passed its closed-loop verification; the closest, "
                f"{best.candidate.label}: {'; '.join(best.reasons)}")

    def low_margins(self) -> list[str]:
        """The design's margins below what a bench should accept, in words: a gain margin
        under :data:`LOW_GM_DB` dB or a sensitivity peak over :data:`HIGH_MS`, at any
        force, on the model margins and on the measured responses (empty: none)."""
        out = []
        for where, table in (("", self.margins), (" on the measured response",
                                                  self.margins_measured)):
            for f, m in table.items():
                gm = m.get("gain_margin_db")
                if gm is not None and gm < LOW_GM_DB:
                    out.append(f"gain margin {gm:.1f} dB at {f} N{where} (under "
                               f"{LOW_GM_DB:g} dB)")
                if m.get("ms") is not None and m["ms"] > HIGH_MS:
                    out.append(f"Ms {m['ms']:.2f} at {f} N{where} (over {HIGH_MS:g})")
        return out

    def q_delta_curves(self, cutoff_hz: float) -> np.ndarray:
        """``|Q_d Delta|`` at every measured frequency and operating point for one cutoff.

        Parameters
        ----------
        cutoff_hz : float
            The Q cutoff in Hz.

        Returns
        -------
        numpy.ndarray
            Shape (operating points, frequencies).
        """
        return np.array([q_delta(g, self.model, self.ts, self.freqs_hz, cutoff_hz)
                         for g in self.response])

    def to_design(self) -> Design:
        """The verified design (model, T_CLRT, cutoff, DOB, limits) for :func:`save_design`.

        Raises
        ------
        ValueError
            When no candidate was verified (:meth:`why_not_verified`).
        """
        if self.chosen is None:
            raise ValueError(self.why_not_verified())
        c = self.chosen.candidate
        return Design(self.model, ts=self.ts, tclrt=c.tclrt, dob=c.dob,
                      cutoff_hz=c.cutoff_hz if c.dob else self.cutoff_hz,
                      u_min=self.u_min, u_max=self.u_max)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (no traces)."""
        c = self.cutoff
        return {
            "model": {"gain": self.model.gain, "time_constant": self.model.time_constant,
                      "delay": self.model.delay},
            "fit_warnings": list(self.fit.warnings),
            "operating_points": [{"force": f, "input": u} for f, u in
                                 zip(self.forces, self.inputs, strict=True)],
            "cutoff": {"chosen_hz": c.cutoff_hz, "margin": c.margin,
                       "candidates_hz": c.candidates.tolist(),
                       "max_q_delta": c.max_q_delta.tolist(),
                       "per_point": c.per_point.tolist()},
            "tclrt": {"chosen": self.tclrt, "note": self.tclrt_note,
                      "trials": [{"tclrt": t.tclrt, "force": t.force,
                                  "oscillatory": t.oscillatory, "reversals": t.reversals,
                                  "overshoot_pct": t.overshoot_pct,
                                  "settling_time": t.settling_time} for t in self.trials]},
            "limits": {"u_min": self.u_min, "u_max": self.u_max},
            "verification": {"note": self.verification_note,
                             "chosen": None if self.chosen is None else
                             self.chosen.to_dict() | {"runs": None},
                             "why_not": self.why_not_verified() or None,
                             "candidates": [v.to_dict() for v in self.verdicts]},
            "margins": {"note": self.margins_note, "per_force": self.margins,
                        "measured": self.margins_measured, "low": self.low_margins()},
            "plant_time_s": self.plant_time,
        }


class _SafePlant:
    """The plant behind safe limits: every input clipped; a missing sample holds the last
    one (a closed loop's input needs a value), or is NaN while :attr:`hold_missing` is
    False (a record to fit, which leaves it out)."""

    def __init__(self, plant: Any, lo: float, hi: float) -> None:
        self.plant, self.lo, self.hi = plant, lo, hi
        self.ts = float(plant.ts)
        self.hold_missing = True
        self.missing = 0
        self.samples = 0  # the plant time spent: samples x ts
        self.output = 0.0

    def reset(self) -> None:
        self.plant.reset()
        y = float(self.plant.output)
        self.output = y if math.isfinite(y) else self.output

    def step(self, u: float) -> float:
        self.samples += 1
        y = float(self.plant.step(min(max(float(u), self.lo), self.hi)))
        if math.isfinite(y):
            self.output = y
        else:
            self.missing += 1
            if not self.hold_missing:
                return math.nan
        return self.output

    def _fused_finger(self) -> tuple[Any, float, float, bool, Any] | None:
        """The virtual finger behind the limits for :mod:`pfcdob._fused` (inputs clipped,
        a missing sample held as :meth:`step` does), or None for another plant."""
        if "step" in self.__dict__ or not self.hold_missing:  # NaN for a sample not read:
            return None  # the Python loop's (the compiled one holds or counts nothing)
        hand = getattr(self.plant, "_fused_finger", None)
        inner = hand() if hand is not None else None
        if inner is None or inner[1:4] != (-math.inf, math.inf, False):
            return None
        return inner[0], self.lo, self.hi, True, self._fused_done

    def _fused_done(self, stepped: int, missing: int, y: float) -> None:
        self.samples += stepped
        self.missing += missing
        if stepped:
            self.output = y

    def hold(self, u: float, seconds: float) -> np.ndarray:
        """Hold ``u`` for ``seconds``; the measurements."""
        from pfcdob._fused import drive  # compiled for the virtual finger

        return drive(self, np.full(max(1, int(round(seconds / self.ts))), float(u)))[0]


class _Clock:
    """The plant time done (the samples the plant was stepped) against the plan.

    ``plan`` holds each phase's planned plant seconds (an upper bound where the phase
    has one: the trials, the verification). The total reported is what was done, plus
    what the current phase has left of its plan, plus the plans of the phases to come:
    it shrinks when a phase ends early and grows when one overruns its plan, so the
    time left is never a guess kept after the fact.
    """

    def __init__(self, progress: Progress | None, safe: _SafePlant,
                 plan: dict[str, float]) -> None:
        self.progress, self.safe, self.plan = progress, safe, dict(plan)
        self.pending = list(plan)
        self.current: str | None = None
        self.t_current = 0.0
        self.planned = sum(plan.values())  # the first plan, before any phase re-planned
        self.spent: dict[str, float] = {}

    def done(self) -> float:
        return self.safe.samples * self.safe.ts

    def begin(self, phase: str, seconds: float | None = None) -> None:
        """Start a phase of the plan (re-planned to ``seconds`` when given)."""
        self._close()
        if seconds is not None:
            self.plan[phase] = seconds
        if phase in self.pending:
            self.pending.remove(phase)
        self.current, self.t_current = phase, self.done()

    def replan(self, seconds: float) -> None:
        """The current phase has ``seconds`` of plant time left from now."""
        if self.current is not None:
            self.plan[self.current] = self.done() - self.t_current + seconds

    def _close(self) -> None:
        if self.current is not None:
            self.spent[self.current] = self.done() - self.t_current

    def total(self) -> float:
        done = self.done()
        left = 0.0
        if self.current is not None:
            left = max(0.0, self.plan[self.current] - (done - self.t_current))
        return done + left + sum(self.plan[p] for p in self.pending)

    def tick(self, label: str) -> None:
        if self.progress is not None:
            self.progress(label, self.done(), self.total())

    def finish(self) -> None:
        self._close()
        self.current, self.pending = None, []
        self.tick("done")

    def summary(self) -> dict[str, float]:
        """The plant time spent per phase, its total, and the first plan's total (s)."""
        return {**self.spent, "total": self.done(), "planned": self.planned}


def planned_plant_time(forces: Sequence[float], *, ts: float = 0.002, rest: float = 1.0,
                       step_duration: float = 3.0, sine: SineTest | None = None,
                       tclrts: Sequence[float] = DEFAULT_TCLRTS, max_trials: int = 30,
                       trial_duration: float = 3.0, n_cutoff: int = 2,
                       settle: float | None = None) -> dict[str, float]:
    """The plant time :func:`tune` plans, phase by phase, in s.

    ``step``: the rest and the step test (more if the plant is not at rest);
    ``sines``: per force, the operating point (three holds of ``settle``, default
    ``max(rest, 2)``: about, the Newton steps may take one to six) and the sine tests;
    ``tclrt``: at most every T_CLRT trial; ``verify``: the line search over every T_CLRT
    with the rule's cutoff, and the other ``n_cutoff - 1`` cutoffs and the DOB off at the
    best T_CLRT (each candidate steps to every force and a sinusoid; re-planned, longer,
    only when no candidate of the rule's cutoff is verified). ``total`` is their sum: an
    upper bound but for the Newton steps and that case.

    Parameters
    ----------
    forces : sequence of float
        The operating points.
    ts, rest, step_duration, sine, tclrts, max_trials, trial_duration
        As :func:`tune`.
    n_cutoff : int
        Cutoffs verified per T_CLRT (:func:`candidates`).
    settle : float, optional
        One hold of the operating-point search, s.

    Returns
    -------
    dict of str to float
    """
    sine = SineTest() if sine is None else sine
    n = len(tuple(forces))
    hold = max(rest, 2.0) if settle is None else settle
    trials = trials_planned(len(set(tclrts)), n, max_trials)
    plan = {"step": rest + step_duration,
            "sines": n * (3 * hold + sine.duration(ts)),
            "tclrt": trials * (rest + trial_duration + min(rest, 0.1)),
            "verify": (len(tuple(tclrts)) + n_cutoff)
            * _per_candidate(tuple(forces), rest, trial_duration) + min(rest, 0.1)}
    plan["total"] = sum(plan.values())
    return plan


def _per_candidate(forces: Sequence[float], rest: float, duration: float) -> float:
    """Plant time of one candidate's verification (:func:`pfcdob.verification.verify`'s
    defaults): a step to each force and the sinusoid's periods, each from ``rest``."""
    from pfcdob.verification import VERIFY_SINE_PERIODS, sinusoid_for

    sine = sinusoid_for(forces)
    return len(forces) * (rest + duration) + rest + VERIFY_SINE_PERIODS / sine.frequency


def _check_times(**times: float) -> None:
    """Each a finite time in s: ``rest``, ``rest_timeout`` and ``t_step`` >= 0, the
    durations > 0; a one-line ``ValueError`` naming the first that is not."""
    for name, v in times.items():
        positive = name.endswith("duration")
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) \
            and (v > 0 if positive else v >= 0)
        if not ok:
            raise ValueError(f"{name} must be a time in s {'> 0' if positive else '>= 0'}, "
                             f"got {v!r}")
    if times["t_step"] >= times["step_duration"]:
        raise ValueError(f"t_step ({times['t_step']!r} s) must come before the end of the "
                         f"step test (step_duration {times['step_duration']!r} s)")


def _limits(plant: Any, u_limits: tuple[float, float] | None) -> tuple[float, float]:
    if u_limits is None:
        lo, hi = getattr(plant, "u_min", None), getattr(plant, "u_max", None)
        if lo is None or hi is None:
            raise ValueError("u_limits=(u_min, u_max) must be given for a plant without "
                             "u_min/u_max (the safe input limits)")
    else:
        lo, hi = u_limits
    lo, hi = check_finite("u_min", lo), check_finite("u_max", hi)
    if not lo < hi:
        raise ValueError(f"u_limits: u_min ({lo!r}) must be < u_max ({hi!r})")
    return lo, hi


def _forces(forces: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(f) for f in forces)
    except (TypeError, ValueError):
        raise ValueError(f"forces must be numbers in N, got {forces!r}") from None
    if not out:
        raise ValueError("forces: at least one operating point is needed")
    if not all(math.isfinite(f) and f > 0 for f in out):
        raise ValueError(f"forces must be > 0 N, got {list(out)!r}")
    return out


def _identify(safe: _SafePlant, amplitude: float, duration: float, t_step: float,
              u_safe: float, rest: float, strict: bool, rest_timeout: float = 10.0
              ) -> tuple[FitResult, StepTestData]:
    """Step 1: the step test from rest and the fit, its checks applied when ``strict``.

    After ``rest`` s at the safe input the force must be at rest
    (:func:`pfcdob.rest.judge_rest`); if it is not (a plant left loaded), the
    safe input is held on until it is, at most ``rest_timeout`` s more, else the
    tune stops with the drift measured."""
    from pfcdob.rest import judge_rest, not_at_rest, wait_for_rest

    safe.reset()
    held = safe.hold(u_safe, rest)
    if not judge_rest(held, safe.ts).at_rest:
        r = wait_for_rest(safe, u_safe, timeout=rest_timeout)
        if not r.at_rest:
            raise ValueError(not_at_rest(dataclasses.replace(r, waited=r.waited + rest),
                                         u_safe, "--rest-timeout"))
    safe.hold_missing = False  # a sample not read is left out of the fit, not held
    resumed = getattr(safe.plant, "resumed", 0)  # a paced plant's pauses (a stalled caller)
    try:
        data = step_test(safe, amplitude, duration=duration, t_step=t_step, u0=u_safe,
                         reset=False)
    finally:
        safe.hold_missing = True
    _say_resumed(safe.plant, resumed)  # nothing for a plant that counts no pauses
    data = _samples_read(data, "identification step test")  # at most 10 % left out
    try:
        fit = fit_fopdt(data.t, data.u, data.y, u_limits=(safe.lo, safe.hi))
    except ValueError as exc:
        raise ValueError(f"identification step test: {exc}") from None
    if strict:
        fit.check(strict=True)
    return fit, data


def _operating_input(safe: _SafePlant, force: float, model: FOPDT, u_safe: float,
                     margin_u: float, settle: float, iterations: int = 5) -> float:
    """The input that holds ``force`` on the plant: Newton steps with the model's gain.

    Each step holds its input for ``settle`` s, at least ``4 T + L`` of the model (98 %).
    """
    settle = max(settle, 4.0 * model.time_constant + model.delay)
    y_rest = float(np.mean(safe.hold(u_safe, settle)[-10:]))
    u = u_safe + (force - y_rest) / model.gain
    tol = max(0.05 * force, 0.05)  # an operating point, not a setpoint: creep and friction
    for _ in range(iterations):
        if not safe.lo + margin_u <= u <= safe.hi - margin_u:
            raise ValueError(
                f"force {force:g} N is not reachable: it needs about {u:.4g} MPa, beyond the "
                f"safe input limits [{safe.lo:g}, {safe.hi:g}] less the sine amplitude "
                f"{margin_u:g}")
        y = safe.hold(u, settle)
        y_mean = float(np.mean(y[len(y) * 3 // 4:]))
        if abs(y_mean - force) <= tol:
            return u
        u += (force - y_mean) / model.gain
    raise ValueError(f"force {force:g} N is not reachable: the output stays at {y_mean:.3g} N "
                     f"at {u:.4g} MPa after {iterations} corrections")


def _trial(safe: _SafePlant, model: FOPDT, tclrt: float, force: float, u_safe: float,
           rest: float, duration: float) -> TclrtTrial:
    """One closed-loop step with PFC alone from rest; the plant back at the safe input after."""
    safe.reset()
    safe.hold(u_safe, rest)
    ctl = PFCDOB(model, safe.ts, tclrt, dob=False, u_min=safe.lo, u_max=safe.hi)
    res = simulate(ctl, safe, Step(force), duration, reset=False, label=f"tclrt {tclrt:g}")
    osc = oscillation(res.t, res.r, res.y)
    safe.hold(u_safe, min(rest, 0.1))
    return TclrtTrial(tclrt=tclrt, force=force, oscillatory=osc.oscillatory,
                      reversals=osc.reversals, overshoot_pct=osc.overshoot_pct,
                      settling_time=settling_time(res.t, res.r, res.y), result=res)


def _search_tclrt(safe: _SafePlant, model: FOPDT, forces: tuple[float, ...],
                  tclrts: Sequence[float], u_safe: float, rest: float, duration: float,
                  max_trials: int, clock: _Clock) -> tuple[float, str, tuple[TclrtTrial, ...]]:
    """Step 4: the smallest T_CLRT at which PFC alone does not oscillate, by bisection.

    The paper lowers T_CLRT until the response oscillates. A smaller T_CLRT is a
    more aggressive loop, so whether PFC alone oscillates is taken to be monotone
    in T_CLRT (the premise the paper's descent makes too: it stops at the first
    oscillation); on it the same edge is found by bisection over the sorted
    candidates. The slowest is tried first (it must not oscillate), then the middle
    of those between the fastest known not to oscillate and the slowest known to:
    ``1 + ceil(log2(n))`` trials per force for ``n`` candidates (5 for the default 9,
    against 9 for the descent when none oscillates). A candidate slower than one that
    did not oscillate is not oscillatory by the same premise, untried or not.
    """
    order = sorted({check_positive("tclrt", t) for t in tclrts}, reverse=True)
    if not order:
        raise ValueError("tclrts must not be empty")
    trials: list[TclrtTrial] = []

    def oscillates(i: int) -> bool:
        batch = [_trial(safe, model, order[i], f, u_safe, rest, duration) for f in forces]
        trials.extend(batch)
        clock.tick(f"T_CLRT {order[i]:g} s")
        return any(t.oscillatory for t in batch)

    if len(forces) > max_trials:
        return order[0], "no trial (max_trials): the slowest candidate", ()
    if oscillates(0):
        raise ValueError(f"the slowest T_CLRT candidate, {order[0]:g} s, already oscillates "
                         "with PFC alone: give slower candidates (tclrts)")
    good, bad = 0, len(order)  # order[good] does not oscillate; order[bad] does (or none)
    while bad - good > 1:
        if len(trials) + len(forces) > max_trials:
            edge = f"{order[bad]:g} s" if bad < len(order) else "the fastest"
            return order[good], (f"stopped after {len(trials)} trials (max_trials): "
                                 f"{order[good]:g} s is the smallest known not to oscillate; "
                                 f"those between it and {edge} not tried"), tuple(trials)
        mid = (good + bad) // 2
        if oscillates(mid):
            bad = mid
        else:
            good = mid
    if bad == len(order):
        return order[-1], f"no candidate oscillated: {order[-1]:g} s is the smallest tried", \
            tuple(trials)
    return order[good], (f"{order[bad]:g} s oscillates: {order[good]:g} s is the smallest "
                         "that does not"), tuple(trials)


def trials_planned(n_tclrts: int, n_forces: int, max_trials: int) -> int:
    """At most this many trials in :func:`_search_tclrt`'s bisection (one per force each)."""
    batches = 1 + math.ceil(math.log2(n_tclrts)) if n_tclrts > 1 else 1
    return min(int(max_trials) // max(n_forces, 1), batches) * n_forces


def candidates(choice: CutoffChoice, tclrts: Sequence[float], tclrt: float,
               n_cutoff: int = 2) -> tuple[Candidate, ...]:
    """The designs step 5 may verify, about the rules' choice, fastest T_CLRT first.

    T_CLRT: the rule's ``tclrt`` and every slower one of the candidates ``tclrts``
    (not oscillatory, by step 4's premise: tried or not); cutoffs: the rule's and the
    next ``n_cutoff - 1`` lower candidates that passed the margin. For each T_CLRT:
    every cutoff (PFC+DOB), then the DOB off.
    """
    tcs = sorted({float(t) for t in tclrts if t >= tclrt} | {float(tclrt)})
    passing = sorted((float(fc) for fc, q in zip(choice.candidates, choice.max_q_delta,
                                                 strict=True)
                      if q <= choice.margin and fc <= choice.cutoff_hz), reverse=True)
    fcs = passing[:n_cutoff] or [choice.cutoff_hz]
    return tuple(c for tc in tcs for c in
                 (*(Candidate(tc, fc, True) for fc in fcs), Candidate(tc, math.nan, False)))


#: step 5's line search over T_CLRT verifies at least this many values, and stops once
#: the least cost was found :data:`PATIENCE` values back
MIN_TCLRTS = 3
PATIENCE = 2


def _raw_cost(v: Verdict) -> float:
    """The cost's ordering (:func:`pfcdob.verification.choose`: a product of ratios)."""
    return v.settling_time * v.sine_rms * v.input_std if v.verified else math.inf


def _verify_all(cands: Sequence[Candidate], model: FOPDT, ts: float, safe: _SafePlant,
                forces: tuple[float, ...], population: Sequence[Any], u_safe: float,
                rest: float, duration: float, criteria: Criteria | None, clock: _Clock,
                screen: Callable[[Candidate], Sequence[str]] | None = None
                ) -> tuple[Verdict | None, tuple[Verdict, ...]]:
    """Step 5: the candidates in closed loop.

    The candidates of one kind (a cutoff with the DOB, or the DOB off) at every
    T_CLRT, in :func:`candidates`' order: a line search over T_CLRT with the
    first kind (the rule's cutoff), from the fastest, of at least
    :data:`MIN_TCLRTS` values, stopping once the least cost so far was found
    :data:`PATIENCE` values back; then each other kind at the T_CLRT of least
    cost only. A kind of which no candidate was verified leaves no T_CLRT:
    the next kind gets the line search.
    """
    def prepare(plant: Any) -> Any:
        p = plant if isinstance(plant, _SafePlant) else _SafePlant(plant, safe.lo, safe.hi)
        p.reset()
        p.hold(u_safe, rest)
        return p

    def run(c: Candidate) -> Verdict:
        bad = list(screen(c)) if screen is not None else []
        if bad:
            v = not_run(c, bad)
            verdicts.append(v)
            clock.tick(f"not running {c.label}")
            return v
        v = verify(c, model, ts, (safe.lo, safe.hi), safe, forces, prepare=prepare,
                   population=population, step_duration=duration, criteria=criteria)
        verdicts.append(v)
        clock.tick(f"verifying {c.label}")
        return v

    def kind(c: Candidate) -> tuple[float | None, bool]:  # nan is no dict key
        return (c.cutoff_hz if c.dob else None, c.dob)

    tcs = sorted({c.tclrt for c in cands})
    kinds = list(dict.fromkeys(kind(c) for c in cands))
    by = {(c.tclrt, *kind(c)): c for c in cands}
    per = _per_candidate(forces, rest, duration)
    verdicts: list[Verdict] = []
    best_tc: float | None = None
    for n, k in enumerate(kinds):
        left = len(kinds) - n - 1  # the kinds after this one, one candidate each
        if best_tc is not None:
            if (best_tc, *k) in by:
                run(by[best_tc, *k])
            continue
        clock.replan((len(tcs) + left) * per + min(rest, 0.1))
        best_at, best = -1, math.inf
        for i, tc in enumerate(tcs):
            if (tc, *k) not in by:
                continue
            v = run(by[tc, *k])
            if _raw_cost(v) < best:
                best_at, best, best_tc = i, _raw_cost(v), tc
            if i + 1 >= MIN_TCLRTS and best_at >= 0 and i - best_at >= PATIENCE:
                break
        clock.replan(left * per + min(rest, 0.1))
    safe.hold(u_safe, min(rest, 0.1))
    return choose(verdicts)


def tune(
    plant: Any,
    forces: Sequence[float],
    *,
    margin: float = DEFAULT_MARGIN,
    u_limits: tuple[float, float] | None = None,
    u_safe: float = 0.0,
    step_amplitude: float = 0.05,
    step_duration: float = 3.0,
    t_step: float = 0.5,
    sine: SineTest | None = None,
    cutoffs: Sequence[float] = DEFAULT_CUTOFFS,
    tclrts: Sequence[float] = DEFAULT_TCLRTS,
    trial_duration: float = 3.0,
    max_trials: int = 30,
    rest: float = 1.0,
    strict: bool = True,
    damping: float = BUTTERWORTH_DAMPING,
    progress: Progress | None = None,
    population: Sequence[Any] = (),
    criteria: Criteria | None = None,
    max_ms: float = 2.5,
    rest_timeout: float = 10.0,
) -> TuneResult:
    """Identify, measure, choose and verify the design on ``plant`` (module docstring).

    Parameters
    ----------
    plant : Plant
        Any plant (``ts``, ``output``, ``step(u)``, ``reset()``); on hardware a
        :class:`pfcdob.hw.steptest.PacedPlant` (a sample not read is left out of the step
        test's fit, and holds the last one in the later phases).
    forces : sequence of float
        Operating points in N (> 0): the sine tests are made about each and
        the T_CLRT trials step to each from rest.
    margin : float
        Bound on the measured ``max |Q_d Delta|``, > 0 (default 0.5).
    u_limits : (float, float), optional
        Safe input limits in MPa (default the plant's ``u_min``, ``u_max``);
        every input is clipped to them, and they are the design's limits.
    u_safe : float
        The safe (rest) input in MPa, held before every phase and at the end.
    step_amplitude, step_duration, t_step : float
        The identification step test (MPa, s, s).
    sine : SineTest, optional
        The sine tests (default :class:`SineTest()`).
    cutoffs : sequence of float
        Candidate Q cutoffs in Hz.
    tclrts : sequence of float
        Candidate T_CLRT in s (tried from the largest down).
    trial_duration : float
        Length of one closed-loop trial in s.
    max_trials : int
        At most this many trials (each T_CLRT costs one per force).
    rest : float
        Time in s at the safe input before each phase.
    rest_timeout : float
        Before the step test, a force not at rest after ``rest`` is waited for at most
        this much longer (s); then the tune stops with the drift measured.
    strict : bool
        Refuse a step test whose checks found problems (default).
    damping : float
        Damping ratio of the Q filter.
    progress : callable, optional
        ``progress(phase, done, total)`` in seconds of plant time: done is the plant
        time spent, total what is planned (:func:`planned_plant_time`, re-planned as
        each phase starts and ends).
    population : sequence of Plant
        Simulated plants the candidates are verified on too (on the virtual
        finger: fingers drawn about it); none on hardware.
    criteria : Criteria, optional
        The verification's pass criteria (default :class:`Criteria()`).
    max_ms : float
        The robustness constraint: the design's loop must be stable with a
        sensitivity peak at most this at every force (:func:`pfcdob.analysis.loop`
        on ``plant.linearize(force)``, or the identified model); the cheapest
        verified candidate that meets it is the design.

    Returns
    -------
    TuneResult
        ``chosen`` None when no candidate passed its verification.

    Raises
    ------
    ValueError
        For no operating point, ``margin <= 0``, a plant that does not respond
        to the step test (or whose fit fails its checks, ``strict``), an
        unreachable force, no passing cutoff, or an oscillating slowest T_CLRT.
    """
    forces = _forces(forces)
    if not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"margin must be > 0, got {margin!r}")
    if isinstance(max_trials, bool) or int(max_trials) != max_trials or max_trials < 1:
        raise ValueError(f"max_trials must be an integer >= 1, got {max_trials!r}")
    _check_times(rest=rest, rest_timeout=rest_timeout, t_step=t_step,
                 step_duration=step_duration, trial_duration=trial_duration)
    from pfcdob.rest import check_timeout

    check_timeout(rest_timeout, ts=float(plant.ts))  # before the plant moves
    check_positive("step_amplitude", step_amplitude)
    check_positive("max_ms", max_ms)
    sine = SineTest() if sine is None else sine
    lo, hi = _limits(plant, u_limits)
    if not lo <= u_safe <= hi:
        raise ValueError(f"u_safe ({u_safe!r}) must be within the limits [{lo!r}, {hi!r}]")
    safe = _SafePlant(plant, lo, hi)
    ts = safe.ts
    plan = planned_plant_time(forces, ts=ts, rest=rest, step_duration=step_duration,
                              sine=sine, tclrts=tclrts, max_trials=max_trials,
                              trial_duration=trial_duration)
    plan.pop("total")
    clock = _Clock(progress, safe, plan)
    try:
        clock.begin("step")
        fit, data = _identify(safe, step_amplitude, step_duration, t_step, u_safe, rest,
                              strict, rest_timeout)
        model = fit.rounded_model(ts)
        clock.tick("step test")
        freqs = sine.usable(ts)
        hold = max(rest, 4.0 * model.time_constant + model.delay)  # _operating_input's
        clock.begin("sines", len(forces) * (3 * hold + sine.duration(ts)))
        inputs, G = [], []
        for f in forces:
            safe.reset()
            u0 = _operating_input(safe, f, model, u_safe, sine.amplitude, rest)
            G.append(frequency_response(lambda: safe, freqs, u0=u0, amplitude=sine.amplitude,
                                        settle=sine.settle, periods=sine.periods,
                                        min_duration=sine.min_duration,
                                        transient=sine.transient))
            inputs.append(u0)
            safe.hold(u_safe, min(rest, 0.1))
            clock.tick(f"sine tests at {f:g} N")
        choice = choose_cutoff((freqs, np.array(G)), model, ts, candidates=cutoffs,
                               margin=margin, damping=damping)
        clock.begin("tclrt")
        tclrt, note, trials = _search_tclrt(safe, model, forces, tclrts, u_safe, rest,
                                            trial_duration, int(max_trials), clock)
        cands = candidates(choice, tclrts, tclrt)
        clock.begin("verify")  # re-planned by the line search
        mplants, _ = _margin_plants(plant, model, forces)
        usable, _ = _usable_measured((freqs, np.array(G)))

        def screen(c: Candidate) -> list[str]:
            bad = _robustness(c.controller(model, ts, lo, hi), mplants, forces, usable,
                              max_ms)[0]
            return [_margins_reason(bad, max_ms)] if bad else []

        chosen, verdicts = _verify_all(cands, model, ts, safe, forces, population, u_safe,
                                       rest, trial_duration, criteria, clock, screen)
        chosen, verdicts, margins, mnote, measured = _check_margins(
            chosen, verdicts, model, ts, plant, forces, lo, hi, max_ms,
            measured=(freqs, np.array(G)))
    finally:
        safe.hold(u_safe, ts)  # leave the plant at the safe input
    if safe.missing > 0.1 * safe.samples:
        raise ValueError(f"{safe.missing} samples could not be read: the measurement is "
                         "unreliable")
    clock.finish()
    return TuneResult(model=model, fit=fit, step_test=data, ts=ts, forces=forces,
                      inputs=tuple(inputs), freqs_hz=freqs, response=np.array(G),
                      cutoff=choice, trials=trials, tclrt=tclrt, tclrt_note=note,
                      u_min=lo, u_max=hi, verdicts=verdicts, chosen=chosen,
                      verification_note=_note(sum(bool(v.runs) for v in verdicts), forces,
                                              len(population),
                                              not_run=sum(not v.runs for v in verdicts))
                      + _edge(chosen, [v.candidate for v in verdicts], cands),
                      margins=margins, margins_note=mnote, margins_measured=measured,
                      plant_time=clock.summary())


def _why_not_robust(m: dict[str, Any], force: str) -> str:
    what = "unstable" if not m["stable"] else f"Ms {m['ms']:.2f}"
    return f"{what} at {force} N"


#: the largest sensitivity peak tune accepts in its design (2.5: about 4.4 dB of gain and
#: 23 deg of phase margin guaranteed)
MAX_MS = 2.5


def _margin_plants(plant: Any, model: FOPDT, forces: Sequence[float]
                   ) -> tuple[dict[str, Any], str]:
    """The plants the margins are computed on, per force, and where they come from:
    ``plant.linearize(force)`` when the plant has it, else the identified model."""
    linearize = getattr(plant, "linearize", None)
    try:
        if callable(linearize):
            return ({f"{f:g}": linearize(f) for f in forces},
                    "the plant's small-signal model at each force")
        return {f"{f:g}": model for f in forces}, \
            "the identified model (the plant has no linearize())"
    except ValueError:
        return ({f"{f:g}": model for f in forces},
                "the identified model (the plant could not be linearised)")


def _robustness(ctl: Any, plants: dict[str, Any], forces: Sequence[float],
                measured: tuple[Any, Any] | None, max_ms: float
                ) -> tuple[list[str], dict[str, Any], dict[str, Any]]:
    """Why ``ctl`` fails the robustness constraint (empty: it passes), its margins on
    ``plants`` per force, and its Ms on the measured responses ``(freqs_hz, G)``."""
    from pfcdob.analysis import loop, loop_measured

    margins = {f: loop(ctl, p).to_dict() for f, p in plants.items()}
    bad = [_why_not_robust(m, f) for f, m in margins.items()
           if not m["stable"] or m["ms"] > max_ms]
    seen: dict[str, Any] = {}
    if measured is not None:  # the sine tests' own responses: Ms (stability not judged)
        seen = {f"{f:g}": loop_measured(ctl, measured[0], g).to_dict()
                for f, g in zip(forces, measured[1], strict=True)}
        bad += [f"measured Ms {m['ms']:.2f} at {f} N" for f, m in seen.items()
                if m["ms"] > max_ms]
    return bad, margins, seen


def _margins_reason(bad: Sequence[str], max_ms: float) -> str:
    return f"loop margins: {', '.join(bad)} (Ms must be <= {max_ms:g})"


def _usable_measured(measured: tuple[Any, Any] | None) -> tuple[Any, str]:
    """``measured`` when it has enough frequencies for margins, else None and why."""
    if measured is not None and len(measured[0]) < 3:
        return None, "; too few measured frequencies for their margins"
    return measured, ""


def _check_margins(chosen: Verdict | None, verdicts: tuple[Verdict, ...], model: FOPDT,
                   ts: float, plant: Any, forces: Sequence[float], lo: float, hi: float,
                   max_ms: float, measured: tuple[Any, Any] | None = None
                   ) -> tuple[Verdict | None, tuple[Verdict, ...], dict[str, Any], str,
                              dict[str, Any]]:
    """The robustness constraint: the cheapest verified candidate whose loop is stable with
    Ms <= ``max_ms`` at every force, on ``plant.linearize(force)`` (else the model), and
    with Ms <= ``max_ms`` on the measured responses ``(freqs_hz, G)`` too.

    :func:`tune` screens each candidate by the same constraint before it runs on the
    plant, so its verified candidates pass here; a caller's own verdicts may not."""
    import dataclasses

    measured, skipped = _usable_measured(measured)
    plants, where = _margin_plants(plant, model, forces)
    if chosen is None:
        screened = sum(not v.runs and bool(v.reasons)
                       and v.reasons[0].startswith("loop margins") for v in verdicts)
        note = ("" if not screened else
                f"margins on {where}: every candidate is unstable or has Ms > {max_ms:g}"
                if screened == len(verdicts) else
                f"margins on {where}: {screened} of {len(verdicts)} candidates not run (unstable "
                f"or Ms > {max_ms:g}); no other was verified")
        return chosen, verdicts, {}, note, {}
    out = list(verdicts)
    rejected = []
    for v in sorted((v for v in verdicts if v.verified), key=lambda v: v.cost):
        bad, margins, seen = _robustness(v.candidate.controller(model, ts, lo, hi), plants,
                                         forces, measured, max_ms)
        if not bad:
            note = f"margins on {where}" + (
                "; Ms also on the measured responses" if measured is not None else skipped) + (
                f"; rejected for Ms > {max_ms:g} or instability: {', '.join(rejected)}"
                if rejected else "")
            return v, tuple(out), margins, note, seen
        rejected.append(v.candidate.label)
        i = out.index(v)
        out[i] = dataclasses.replace(v, verified=False, reasons=(_margins_reason(bad, max_ms),),
                                     cost=math.nan)
    return None, tuple(out), {}, (f"margins on {where}: every verified candidate is "
                                  f"unstable or has Ms > {max_ms:g}"), {}


def _edge(chosen: Verdict | None, verified: Sequence[Candidate],
          cands: Sequence[Candidate]) -> str:
    """A remark when the design's T_CLRT is the slowest verified and slower ones exist."""
    if chosen is None:
        return ""
    slowest = max(c.tclrt for c in verified)
    if chosen.candidate.tclrt == slowest and any(c.tclrt > slowest for c in cands):
        return (f"; the design's T_CLRT, {slowest:g} s, is the slowest verified: slower "
                "candidates (not oscillatory with PFC alone, not verified) might cost less")
    return ""


def _note(n: int, forces: Sequence[float], pop: int, plant: str = "the plant",
          not_run: int = 0) -> str:
    where = f"{plant}" + (f" and {pop} plants of the population" if pop else "")
    return (f"{n} candidates, each as the final controller in closed loop on {where}: "
            f"steps from rest to {', '.join(f'{f:g}' for f in forces)} N and a sinusoid "
            "across them" + (f"; {not_run} more not run, their loop margins failing the "
                             "robustness constraint" if not_run else ""))


def tune_from_records(
    step: StepTestData,
    freq_response: tuple[Any, Any],
    forces: Sequence[float],
    *,
    tclrt: float,
    u_limits: tuple[float, float],
    margin: float = DEFAULT_MARGIN,
    cutoffs: Sequence[float] = DEFAULT_CUTOFFS,
    strict: bool = True,
    damping: float = BUTTERWORTH_DAMPING,
    criteria: Criteria | None = None,
) -> TuneResult:
    """Steps 1, 3 and 5 of :func:`tune` on records: a step test and a measured frequency response.

    Parameters
    ----------
    step : StepTestData
        The recorded identification step test.
    freq_response : tuple (freqs_hz, G)
        Frequencies in Hz and the response, complex, one row per operating point.
    forces : sequence of float
        The operating points of the rows of ``G``, in N.
    tclrt : float
        T_CLRT in s (no closed-loop trials without a plant).
    u_limits : (float, float)
        The design's input limits in MPa.
    margin, cutoffs, strict, damping, criteria
        As in :func:`tune`; the verification runs on the identified model.

    Returns
    -------
    TuneResult
        ``inputs`` nan, ``trials`` empty.

    Raises
    ------
    ValueError
        As :func:`tune`, and when ``G`` has another number of rows than ``forces``.
    """
    forces = _forces(forces)
    if not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"margin must be > 0, got {margin!r}")
    tclrt = check_positive("tclrt", tclrt)
    lo, hi = _limits(None, u_limits)
    try:
        fit = fit_fopdt(step.t, step.u, step.y, u_limits=(lo, hi))
    except ValueError as exc:
        raise ValueError(f"identification step test: {exc}") from None
    if strict:
        fit.check(strict=True)
    model = fit.rounded_model(step.ts)
    freqs = np.asarray(freq_response[0], dtype=float)
    G = np.atleast_2d(np.asarray(freq_response[1], dtype=complex))
    if G.shape[0] != len(forces):
        raise ValueError(f"freq_response has {G.shape[0]} operating points, forces "
                         f"{len(forces)}")
    choice = choose_cutoff((freqs, G), model, step.ts, candidates=cutoffs, margin=margin,
                           damping=damping)
    # no plant offline: the candidates are verified on the identified model itself
    from pfcdob.plants import LTIPlant

    cands = candidates(choice, (), tclrt)
    safe = _SafePlant(LTIPlant(model, step.ts), lo, hi)
    chosen, verdicts = _verify_all(cands, model, step.ts, safe, forces, (), min(max(0.0, lo), hi),
                                   0.0, 3.0,
                                   criteria, _Clock(None, safe, {}))
    chosen, verdicts, margins, mnote, measured = _check_margins(
        chosen, verdicts, model, step.ts, None, forces, lo, hi, MAX_MS, measured=(freqs, G))
    return TuneResult(model=model, fit=fit, step_test=step, ts=step.ts, forces=forces,
                      inputs=tuple(math.nan for _ in forces), freqs_hz=freqs, response=G,
                      cutoff=choice, trials=(), tclrt=tclrt,
                      tclrt_note="given (no closed-loop trials on a record)", u_min=lo,
                      u_max=hi, verdicts=verdicts, chosen=chosen,
                      verification_note=_note(len(verdicts), forces, 0, "the identified model "
                                              "only (no plant offline: check the design on "
                                              "the plant, pfcdob run)"),
                      margins=margins, margins_note=mnote, margins_measured=measured)
