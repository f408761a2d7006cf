"""Closed-loop verification (pfcdob.verification) against python-control and by hand."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import pfcdob
from _closed_loop import TS, linear_closed_loop
from pfcdob.metrics import oscillation, settling_time
from pfcdob.tuning import tune
from pfcdob.verification import Candidate, Criteria, Verdict, choose, sinusoid_for, verify

MODEL = pfcdob.FOPDT(30.0, 0.15, 0.02)
#: the true plant: the model's gain and lag, 30 ms more dead time
TRUE = control.tf([30.0], [0.15, 1.0])
TRUE_DELAY = 0.05


def _plant() -> pfcdob.LTIPlant:
    return pfcdob.LTIPlant(TRUE, TS, delay=TRUE_DELAY)


def test_step_and_sinusoid_verdicts_are_those_of_the_python_control_loop():
    sine = sinusoid_for([1.0])
    seen = set()
    for tclrt in (0.03, 0.1, 0.3):
        v = verify(Candidate(tclrt, math.nan, False), MODEL, TS, (-100.0, 100.0), _plant(),
                   [1.0], step_duration=2.0, sine_periods=3.0)
        step, sin = v.runs
        ref = linear_closed_loop(MODEL, TRUE, TRUE_DELAY, tclrt, 1.0, 2.0)
        np.testing.assert_allclose(step.result.y, ref, atol=1e-7)
        t = np.arange(len(ref)) * TS
        osc = oscillation(t, np.ones_like(ref), ref)
        st = settling_time(t, np.ones_like(ref), ref)
        expect = not osc.oscillatory and math.isfinite(st) and osc.overshoot_pct <= 20.0
        assert step.passed == expect, (tclrt, step.reason)
        assert step.settling_time == pytest.approx(st, nan_ok=True)
        # the sinusoid: the same loop driven by python-control with the sinusoid
        n = int(round(3.0 * sine.period / TS))
        r = sine(np.arange(n) * TS)
        ys = linear_closed_loop(MODEL, TRUE, TRUE_DELAY, tclrt, r, 3.0 * sine.period)
        keep = np.arange(n) * TS >= sine.period - 1e-12
        rms = float(np.sqrt(np.mean((r[keep] - ys[keep]) ** 2)))
        assert sin.rms_error == pytest.approx(rms, rel=1e-6)
        seen.add(v.verified)
    assert seen == {True, False}  # premise: the T_CLRTs straddle the boundary


def test_a_delay_the_model_misses_fails_with_the_reason():
    v = verify(Candidate(0.03, math.nan, False), MODEL, TS, (-100.0, 100.0), _plant(), [1.0])
    assert not v.verified
    assert any("oscillates" in r for r in v.reasons), v.reasons


def test_population_failures_count_against_the_tolerance():
    good = [pfcdob.LTIPlant(MODEL, TS) for _ in range(7)]
    bad = [_plant(), _plant(), _plant()]
    cand = Candidate(0.03, math.nan, False)
    strict = verify(cand, MODEL, TS, (-100.0, 100.0), pfcdob.LTIPlant(MODEL, TS), [1.0],
                    population=good + bad)
    assert strict.population_failed == pytest.approx(sum(
        not r.passed for r in strict.runs if r.plant != "measured") / 20)
    assert strict.population_failed > 0.1 and not strict.verified
    assert any("population" in r for r in strict.reasons)
    lenient = verify(cand, MODEL, TS, (-100.0, 100.0), pfcdob.LTIPlant(MODEL, TS), [1.0],
                     population=good + bad, criteria=Criteria(population_tolerance=0.5))
    assert lenient.verified


def _verdict(name: float, settle: float, sine: float, ustd: float, ok: bool = True) -> Verdict:
    return Verdict(Candidate(name, 3.0), (), ok, () if ok else ("x",), settle, 1.0, ustd, sine,
                   math.nan)


def test_choose_takes_the_least_product_of_ratios_to_the_best():
    vs = [_verdict(0.1, 0.4, 0.10, 0.004), _verdict(0.2, 0.2, 0.20, 0.002),
          _verdict(0.3, 0.3, 0.12, 0.001), _verdict(0.4, 0.01, 0.01, 1e-5, ok=False)]
    chosen, out = choose(vs)
    # by hand: bests 0.2 s, 0.10 N, 0.001 MPa
    costs = [0.4 / 0.2 * 1.0 * 4.0, 1.0 * 2.0 * 2.0, 1.5 * 1.2 * 1.0]
    np.testing.assert_allclose([v.cost for v in out[:3]], costs)
    assert math.isnan(out[3].cost) and chosen.candidate.tclrt == 0.3
    assert choose([vs[3]])[0] is None


def test_tune_without_a_verified_candidate_writes_no_design_and_says_why():
    plant = pfcdob.LTIPlant(MODEL, TS)
    sine = pfcdob.tuning.SineTest(freqs_hz=(1.0, 5.0), settle=0.2, min_duration=0.5,
                                  transient=0.3)
    res = tune(plant, [1.0], u_limits=(-1.0, 1.0), sine=sine, rest=0.2, trial_duration=1.5,
               tclrts=(0.2, 0.1), criteria=Criteria(sine_error_limit=1e-6))
    assert res.chosen is None and res.verdicts and not res.verified
    assert "sinusoid RMS error" in res.why_not_verified()
    with pytest.raises(ValueError, match="no candidate design passed"):
        res.to_design()
    ok = tune(plant, [1.0], u_limits=(-1.0, 1.0), sine=sine, rest=0.2, trial_duration=1.5,
              tclrts=(0.2, 0.1))
    assert ok.verified and ok.to_design().tclrt in (0.1, 0.2)


@pytest.mark.parametrize("kw, message", [
    ({"max_overshoot_pct": 0.0}, "max_overshoot_pct"),
    ({"sine_error_limit": math.nan}, "sine_error_limit"),
    ({"population_tolerance": 1.0}, "population_tolerance"),
])
def test_criteria_refuse_bad_values(kw, message):
    with pytest.raises(ValueError, match=message):
        Criteria(**kw)


def test_tune_refuses_designs_beyond_the_sensitivity_peak_and_says_why():
    """The robustness constraint (max_ms): margins on the plant model at each force."""
    from pfcdob.analysis import loop

    plant = pfcdob.LTIPlant(MODEL, TS)  # no linearize(): the identified model is used
    sine = pfcdob.tuning.SineTest(freqs_hz=(1.0, 5.0), settle=0.2, min_duration=0.5,
                                  transient=0.3)
    kw = dict(u_limits=(-1.0, 1.0), sine=sine, rest=0.2, trial_duration=1.5,
              tclrts=(0.2, 0.1))
    ok = tune(plant, [1.0], **kw)
    assert ok.verified and set(ok.margins) == {"1"}
    m = ok.margins["1"]
    assert m["stable"] and m["ms"] <= 2.5 and "identified model" in ok.margins_note
    ref = loop(ok.chosen.candidate.controller(ok.model, TS, -1.0, 1.0), ok.model).to_dict()
    assert m["ms"] == pytest.approx(ref["ms"])  # the design's own loop
    strict = tune(plant, [1.0], max_ms=1.0, **kw)  # no loop has Ms <= 1
    assert strict.chosen is None
    assert any("loop margins: Ms" in r for v in strict.verdicts for r in v.reasons)
    assert "Ms > 1" in strict.margins_note


def test_the_constraint_also_reads_ms_on_the_measured_responses():
    """tune's own sine-test responses count too: the design's measured margins are those of
    loop_measured, and a measured Ms above the limit rejects a candidate."""
    from pfcdob.analysis import loop_measured
    from pfcdob.tuning import _check_margins

    plant = pfcdob.LTIPlant(MODEL, TS)
    sine = pfcdob.tuning.SineTest(freqs_hz=(0.5, 1.0, 2.0, 5.0), settle=0.2, min_duration=0.5,
                                  transient=0.3)
    res = tune(plant, [1.0], u_limits=(-1.0, 1.0), sine=sine, rest=0.2, trial_duration=1.5,
               tclrts=(0.2, 0.1))
    assert set(res.margins_measured) == {"1"} and "measured" in res.margins_note
    ctl = res.chosen.candidate.controller(res.model, TS, -1.0, 1.0)
    ref = loop_measured(ctl, res.freqs_hz, res.response[0]).to_dict()
    assert res.margins_measured["1"] == ref and ref["stable"] is None
    assert res.to_dict()["margins"]["measured"]["1"]["ms"] == pytest.approx(ref["ms"])
    # the same candidates against a denser "measured" response of a plant with more gain
    # and dead time: a candidate goes exactly when its measured Ms exceeds the limit
    from pfcdob.robustness import discrete_response

    f = np.geomspace(0.05, 100.0, 300)
    worse = discrete_response(pfcdob.FOPDT(MODEL.gain * 2.0, MODEL.time_constant,
                                           MODEL.delay + 0.04).rounded(TS), TS, f)[None, :]
    chosen, verdicts, _, _note, _seen = _check_margins(res.chosen, res.verdicts, res.model, TS,
                                                     None, [1.0], -1.0, 1.0, 2.5,
                                                     measured=(f, worse))
    ms = {v.candidate.label: loop_measured(v.candidate.controller(res.model, TS, -1.0, 1.0),
                                           f, worse[0]).ms for v in res.verdicts if v.verified}
    print("measured Ms on the worse plant:", {k: round(m, 2) for k, m in ms.items()})
    assert any(m > 2.5 for m in ms.values())  # the check has something to reject
    for v in verdicts:
        if v.candidate.label in ms and ms[v.candidate.label] > 2.5:
            assert not v.verified and any("measured Ms" in r for r in v.reasons)
    fine = [lab for lab, m in ms.items() if m <= 2.5]
    assert (chosen is None) == (not fine)
