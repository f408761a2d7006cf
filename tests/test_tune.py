"""Tuning from measurements: the cutoff rule, the T_CLRT search, ``pfcdob tune`` end to end.

Truth from outside the code under test: the cutoff rule against the analytic
``max |Q Delta|`` of a known dead-time error (:func:`pfcdob.dob_robustness`), the
T_CLRT search against the linear closed loop built and simulated by python-control.
"""

from __future__ import annotations

import json
import math
import re
import types

import control
import numpy as np
import pytest

import pfcdob
from _closed_loop import linear_closed_loop
from _unread import assert_refused_as_unread
from pfcdob.cli import main
from pfcdob.metrics import oscillation, settling_time
from pfcdob.modelio import load_design
from pfcdob.robustness import choose_cutoff, frequency_response
from pfcdob.tuning import DEFAULT_TCLRTS, SineTest, tune

TS = 0.002
SHORT_SINE = SineTest(freqs_hz=(1.0, 5.0, 20.0), settle=0.2, min_duration=0.5, transient=0.3)


# -- the cutoff rule ------------------------------------------------------------------
def _measured_delay_error(dL: float) -> tuple[np.ndarray, np.ndarray, pfcdob.FOPDT]:
    """The sampled response of an FOPDT plant whose delay is ``dL`` longer than the model's."""
    model = pfcdob.FOPDT(10.0, 0.05, 0.02)
    true = pfcdob.FOPDT(10.0, 0.05, 0.02 + dL)
    freqs = np.geomspace(0.5, 200.0, 60)
    G = frequency_response(lambda: pfcdob.LTIPlant(true, TS), freqs, u0=0.0, amplitude=1.0,
                           settle=0.0, min_duration=0.5, transient=0.5)
    return freqs, G, model


def test_cutoff_rule_on_a_known_delay_error_matches_the_analytic_small_gain_figure():
    dL = 0.010  # 5 samples
    freqs, G, model = _measured_delay_error(dL)
    cands = [1.0, 3.0, pfcdob.PAPER_CUTOFF_HZ, 15.0, 20.0, 60.0]
    choice = choose_cutoff((freqs, G), model, TS, candidates=cands, margin=0.5)
    analytic = np.array([pfcdob.dob_robustness(c, dL) for c in cands])
    # the premise: the margin separates the candidates clearly in the analytic figure
    assert np.min(np.abs(analytic - 0.5)) > 0.05
    np.testing.assert_allclose(choice.max_q_delta, analytic, rtol=0.05, atol=0.01)
    expected = max(c for c, a in zip(cands, analytic, strict=True) if a <= 0.5)
    assert choice.cutoff_hz == expected == pfcdob.PAPER_CUTOFF_HZ
    assert choice.max_q_delta[-1] > 1.0  # the 60 Hz reading fails small gain here


def test_auto_cutoff_in_the_controllers_applies_the_same_rule():
    freqs, G, model = _measured_delay_error(0.010)
    ctl = pfcdob.PFCDOB(model, TS, 0.1, cutoff_hz="auto", freq_response=(freqs, G))
    dob = pfcdob.DisturbanceObserver(model, TS, "auto", freq_response=(freqs, G))
    expected = choose_cutoff((freqs, G), model, TS).cutoff_hz
    assert ctl.cutoff_hz == dob.cutoff_hz == ctl.dob.cutoff_hz == expected
    with pytest.raises(ValueError, match="freq_response"):
        pfcdob.PFCDOB(model, TS, 0.1, cutoff_hz="auto")
    with pytest.raises(ValueError, match="only with cutoff_hz='auto'"):
        pfcdob.DisturbanceObserver(model, TS, 9.5, freq_response=(freqs, G))
    with pytest.raises(ValueError, match="margin"):
        choose_cutoff((freqs, G), model, TS, margin=0.0)
    with pytest.raises(ValueError, match="no frequency or no operating point"):
        choose_cutoff(([], []), model, TS)
    with pytest.raises(ValueError, match="no candidate cutoff"):
        choose_cutoff((freqs, 3.0 * G), model, TS)  # gain 3x off: |Delta(0)| = 2


# -- the T_CLRT search ----------------------------------------------------------------
def test_tclrt_search_matches_the_python_control_closed_loop():
    # an FOPDT-like plant with a lightly damped 6 Hz mode the step test cannot lump
    wn = 2 * math.pi * 6.0
    true = control.tf([38.0 * wn * wn], np.polymul([0.42, 1.0], [1.0, 2 * 0.15 * wn, wn * wn]))
    plant = pfcdob.LTIPlant(true, TS, delay=0.044)
    res = tune(plant, [1.0], u_limits=(-100.0, 100.0), sine=SHORT_SINE, strict=False,
               rest=0.2, trial_duration=2.0)
    n = int(round(2.0 / TS))
    t = np.arange(n) * TS
    verdict = {tc: oscillation(t, np.ones(n), linear_closed_loop(res.model, true, 0.044, tc,
                                                                 1.0, 2.0)).oscillatory
               for tc in DEFAULT_TCLRTS}
    first_bad = next(i for i, tc in enumerate(DEFAULT_TCLRTS) if verdict[tc])
    assert 1 <= first_bad < len(DEFAULT_TCLRTS) - 1  # premise: the threshold is inside
    assert res.tclrt == DEFAULT_TCLRTS[first_bad - 1]  # the edge the descent would find
    tried = [tr.tclrt for tr in res.trials]
    assert tried[0] == DEFAULT_TCLRTS[0]  # the slowest first
    assert {DEFAULT_TCLRTS[first_bad - 1], DEFAULT_TCLRTS[first_bad]} <= set(tried)
    assert len(tried) <= 1 + math.ceil(math.log2(len(DEFAULT_TCLRTS)))
    for tr in res.trials:  # every trial is the linear loop python-control computes
        ref = linear_closed_loop(res.model, true, 0.044, tr.tclrt, 1.0, 2.0)
        np.testing.assert_allclose(tr.result.y, ref, atol=1e-7)
        assert tr.oscillatory == verdict[tr.tclrt]


def test_tclrt_search_is_bounded_by_max_trials():
    wn = 2 * math.pi * 6.0
    true = control.tf([38.0 * wn * wn], np.polymul([0.42, 1.0], [1.0, 2 * 0.15 * wn, wn * wn]))
    res = tune(pfcdob.LTIPlant(true, TS, delay=0.044), [1.0], u_limits=(-100.0, 100.0),
               sine=SHORT_SINE, strict=False, rest=0.2, trial_duration=2.0, max_trials=2)
    # two trials: the slowest, then the middle of the nine; the rule's T_CLRT is the
    # fastest of them that did not oscillate
    assert [t.tclrt for t in res.trials] == [DEFAULT_TCLRTS[0], DEFAULT_TCLRTS[4]]
    calm = [t.tclrt for t in res.trials if not t.oscillatory]
    assert res.tclrt == min(calm) and "max_trials" in res.tclrt_note


@pytest.mark.parametrize("n", [1, 2, 3, 9, 12])
def test_the_tclrt_bisection_finds_the_descents_edge_wherever_it_is(monkeypatch, n):
    """Whatever candidate first oscillates (none, or any but the slowest), the bisection
    gives the T_CLRT the paper's descent from the slowest gives, within its planned
    number of trials, each force tried at each T_CLRT it tries."""
    from pfcdob import tuning

    tcs = tuple(sorted(np.geomspace(0.02, 0.5, n), reverse=True))
    forces = (1.0, 2.0)
    for edge in range(1, n + 1):  # tcs[edge:] oscillate; edge == n: none does
        def trial(safe, model, tclrt, force, *a, edge=edge):
            return tuning.TclrtTrial(tclrt=tclrt, force=force, oscillatory=tclrt < tcs[edge - 1],
                                     reversals=0, overshoot_pct=0.0, settling_time=0.1,
                                     result=None)
        monkeypatch.setattr(tuning, "_trial", trial)
        clock = tuning._Clock(None, types.SimpleNamespace(samples=0, ts=1.0), {"tclrt": 0.0})
        tclrt, note, trials = tuning._search_tclrt(None, None, forces, tcs, 0.0, 0.0, 1.0, 30,
                                                   clock)
        descent = next((tcs[i - 1] for i, tc in enumerate(tcs) if tc < tcs[edge - 1]), tcs[-1])
        assert tclrt == descent, (edge, note)
        assert len(trials) <= tuning.trials_planned(n, len(forces), 30)
        assert all({t.force for t in trials if t.tclrt == tc} == set(forces)
                   for tc in {t.tclrt for t in trials})


# -- bad inputs -----------------------------------------------------------------------
class _DeadPlant:
    """A plant that never responds: noise about zero whatever the input."""

    ts = TS
    u_min, u_max = -1.0, 1.0

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)
        self.output = 0.0

    def reset(self) -> None:
        self.output = 0.0

    def step(self, u: float) -> float:
        self.output = 0.01 * float(self.rng.standard_normal())
        return self.output


def test_bad_inputs_are_one_clear_error():
    finger = pfcdob.BalloonFinger(seed=0)
    with pytest.raises(ValueError, match="at least one operating point"):
        tune(finger, [])
    with pytest.raises(ValueError, match="margin must be > 0"):
        tune(finger, [1.0], margin=0.0)
    with pytest.raises(ValueError, match="identification step test"):
        tune(_DeadPlant(), [1.0])
    with pytest.raises(ValueError, match="u_limits"):
        tune(pfcdob.LTIPlant(pfcdob.FOPDT(1.0, 0.1, 0.0)), [1.0])
    with pytest.raises(ValueError, match="30 N is not reachable"):
        tune(finger, [30.0], sine=SHORT_SINE)


@pytest.mark.parametrize("args, message", [
    (["--force", ","], "--force: no value given"),
    (["--margin", "0"], "--margin must be > 0"),
    (["--force", "30"], "30 N is not reachable"),
    (["--cutoffs", "3,250"], "--cutoffs must be frequencies in (0, 250) Hz"),
    (["--cutoffs", "nan"], "--cutoffs 'nan': every value must be a finite number"),
    (["--cutoffs", "-1"], "--cutoffs must be frequencies"),
    (["--cutoffs", "x"], "--cutoffs 'x': expected numbers"),
    (["--rest", "-1"], "rest must be a time in s >= 0, got -1.0"),
    (["--rest-timeout", "-0.5"], "argument --rest-timeout: must be at least 0.5 s"),
    (["--trial-duration", "0"], "trial_duration must be a time in s > 0"),
    (["--step-amplitude", "-0.05"], "step_amplitude"),
])
def test_cli_bad_inputs_exit_2_with_one_line(tmp_path, capsys, args, message):
    assert main(["tune", "--no-progress", "--out", str(tmp_path / "o"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


# -- end to end -----------------------------------------------------------------------
@pytest.mark.slow
def test_tune_virtual_end_to_end_and_run_uses_the_design(tmp_path, capsys):
    out = tmp_path / "tuned"
    assert main(["tune", "--plant", "virtual", "--force", "1,2", "--out", str(out),
                 "--no-progress"]) == 0
    summary = json.loads((out / "tune.json").read_text())
    design = load_design(out / "design.toml")
    cut = summary["cutoff"]
    cands, worst = np.array(cut["candidates_hz"]), np.array(cut["max_q_delta"])
    rule = cut["chosen_hz"]
    assert rule < 60.0 and worst[cands == rule][0] <= cut["margin"] == 0.5
    assert worst[cands == 60.0][0] > 0.5  # the 60 Hz reading rejected on the finger
    assert np.all(worst[cands > rule] > 0.5)  # the rule: the largest that passes
    trials = summary["tclrt"]["trials"]
    # the T_CLRT rule stopped at an oscillatory one, or none oscillated and it took the
    # smallest tried (the calibrated finger: O3 reported in docs/finger.md)
    assert (any(t["oscillatory"] for t in trials)
            or summary["tclrt"]["chosen"] == min(t["tclrt"] for t in trials))
    # the design is the verified candidate of least cost, about the rules' choice
    ver = summary["verification"]
    ok = [c for c in ver["candidates"] if c["verified"]]
    chosen = min(ok, key=lambda c: c["cost"])
    assert (design.tclrt, design.dob) == (chosen["tclrt"], chosen["dob"])
    assert design.tclrt >= summary["tclrt"]["chosen"]
    assert not any(t["oscillatory"] for t in trials if t["tclrt"] >= design.tclrt)
    # the candidates the robustness screen rejected never ran on the finger; the design
    # meets the constraint on the models and the measured responses
    for c in ver["candidates"]:
        if not c["runs"]:
            assert not c["verified"] and c["reasons"][-1].endswith("not run on the plant")
            assert c["reasons"][0].startswith("loop margins:")
    margins = summary["margins"]
    assert all(m["stable"] and m["ms"] <= 2.5 for m in margins["per_force"].values())
    assert all(m["ms"] <= 2.5 for m in margins["measured"].values())
    if design.dob:
        assert design.cutoff_hz == chosen["cutoff_hz"] <= rule
        assert worst[cands == design.cutoff_hz][0] <= 0.5
    # independent truth: the design run afresh on the finger it was tuned on settles
    # without oscillating at every operating force, with the DOB and as designed
    finger = pfcdob.BalloonFinger(seed=0)
    for force in (1.0, 2.0):
        res = pfcdob.simulate(design.controller(), finger, pfcdob.Step(force), 3.0)
        assert np.isfinite(settling_time(res.t, res.r, res.y)), force
        assert not oscillation(res.t, res.r, res.y).oscillatory, force
    page = (out / "tune.html").read_text()
    assert page.count("data:image/png;base64,") == 4 and "src=\"http" not in page
    assert "Verification in closed loop" in page
    # the offline mode reads the measurements back to the same cutoff rule, and
    # verifies its candidates on the identified model
    f = pfcdob.BalloonFinger()  # a record's plant range is not in the record: given
    assert main(["tune", "--step-csv", str(out / "step_test.csv"), "--freq-csv",
                 str(out / "frequency_response.csv"), f"--u-min={f.u_min!r}",
                 f"--u-max={f.u_max!r}", "--out", str(tmp_path / "off")]) == 0
    off = json.loads((tmp_path / "off" / "tune.json").read_text())
    assert off["cutoff"]["chosen_hz"] == rule
    assert "identified model only" in off["verification"]["note"]
    log = tmp_path / "run.csv"
    capsys.readouterr()
    assert main(["run", "--design", str(out / "design.toml"), "--plant", "virtual",
                 "--duration", "0.5", "--log", str(log), "--no-baseline", "--quiet"]) == 0
    head = log.read_text().split("\n", 3)[:3]
    assert any(f"tclrt={design.tclrt!r}" in h and f"cutoff_hz={design.cutoff_hz!r}" in h
               for h in head), head
    assert any(repr(design.model.gain) in h for h in head)
    assert any(f"design file {out / 'design.toml'}" in h for h in head)  # the model's source


@pytest.mark.slow
def test_tune_over_udp_against_serve_plant(serve_plant, tmp_path, capsys):
    out = tmp_path / "udp"
    f = pfcdob.BalloonFinger()  # the served plant's range, given as a bench user would
    rc = main(["tune", "--plant", f"udp://127.0.0.1:{serve_plant[1]}", "--reset-plant",
               f"--u-min={f.u_min!r}", f"--u-max={f.u_max!r}", "--force", "2", "--freqs",
               "5,10", "--sine-settle", "0.2", "--sine-window", "0.5", "--tclrts", "0.1",
               "--cutoffs", "3", "--rest", "0.3", "--trial-duration", "2", "--out", str(out),
               "--no-progress"])  # one T_CLRT: the search's order is test_tune_virtual's
    err = capsys.readouterr().err
    if rc == 2 and "samples could not be read" in err:  # over 10 % of the whole tune
        assert re.search(r"error: \d+ samples could not be read: the measurement is "
                         r"unreliable$", err.strip()), err
        return
    if rc == 2:  # a machine too busy to read 90 % of the step test's samples
        assert_refused_as_unread(err, 1501, "identification step test")
        return
    assert rc == 0, err
    summary = json.loads((out / "tune.json").read_text())
    m = summary["model"]
    # the served plant is the nominal virtual finger: the same model as in simulation
    local = pfcdob.identify.fit_fopdt(*pfcdob.step_test(pfcdob.BalloonFinger(seed=0), 0.05))
    assert m["gain"] == pytest.approx(local.gain, rel=0.05)
    assert m["delay"] == pytest.approx(local.delay, abs=0.01)
    assert [t["tclrt"] for t in summary["tclrt"]["trials"]] == [0.1]
    design = load_design(out / "design.toml")
    chosen = summary["verification"]["chosen"]
    assert chosen["verified"] and (design.tclrt, design.dob) == (chosen["tclrt"],
                                                                  chosen["dob"])
    assert design.tclrt == 0.1
    assert summary["cutoff"]["candidates_hz"] == [3.0]  # --cutoffs
    assert not design.dob or design.cutoff_hz <= summary["cutoff"]["chosen_hz"]


# -- plant time, rest, margins flagged ------------------------------------------------
def test_the_progress_counts_plant_time_and_never_promises_less_than_it_takes():
    """done is the plant time spent (samples x ts); total is the plan (planned_plant_time,
    re-planned per phase: an upper bound but for the operating-point search); at every
    report total >= done, and at the end total == done == the samples the plant took."""
    from pfcdob.tuning import planned_plant_time

    f = pfcdob.BalloonFinger(seed=0)
    n = {"steps": 0}
    step = f.step

    def counted(u):
        n["steps"] += 1
        return step(u)

    f.step = counted
    seen = []
    kw = dict(sine=SHORT_SINE, rest=0.3, trial_duration=2.0, tclrts=(0.2, 0.1))
    plan = planned_plant_time([1.0, 2.0], settle=2.0, **kw)
    tune(f, [1.0, 2.0], progress=lambda *a: seen.append(a), **kw)
    done = n["steps"] * f.ts
    assert all(total >= d - 1e-9 for _, d, total in seen)
    assert [d for _, d, _ in seen] == sorted(d for _, d, _ in seen)
    assert seen[-1][0] == "done" and seen[-1][1] == pytest.approx(done)
    assert seen[-1][2] == pytest.approx(done)
    # the trials and the verification stay within their planned upper bounds (the
    # verification's plan is exact per candidate: 2 x (0.3 + 2) + 0.3 + 3 periods of the
    # 0.5 Hz sinusoid = 10.9 s, and 4 candidates at most: the line search over the two
    # T_CLRT values with the rule's cutoff, then the lower cutoff and the DOB off)
    last = {lbl.split()[0]: d for lbl, d, _ in seen}
    assert last["T_CLRT"] - last["sine"] <= plan["tclrt"] + 1e-9
    assert last["verifying"] - last["T_CLRT"] <= plan["verify"] + 1e-9
    assert plan["verify"] == pytest.approx(4 * 10.9 + 0.1)
    assert done <= plan["total"] + 2 * 3 * 2.0  # Newton: at most 3 more holds per force


def test_sines_back_to_back_measure_what_sines_after_a_hold_measure():
    """SineTest's default: no hold between the sines (each starts where the one before
    ended, its start-up discarded). On the noise-free finger at 1 N (a deterministic
    simulation: the same on any CPU to rounding) the response differs from the one with a
    1 s hold before each sine by under 1 % up to 40 Hz (0.7 % measured when the default
    was chosen); above, where the finger's response is a few mN per MPa, under the sensor
    noise of the real finger, by more."""
    from pfcdob.tuning import _operating_input, _SafePlant

    sine = SineTest()
    freqs = sine.usable(0.002)
    out = []
    for settle in (0.0, 1.0):
        f = pfcdob.BalloonFinger(seed=0, noise_std=0.0, adc_step=0.0)
        safe = _SafePlant(f, f.u_min, f.u_max)
        u0 = _operating_input(safe, 1.0, pfcdob.FOPDT(52.82, 0.3852, 0.068), 0.0, 0.03, 1.0)
        out.append(frequency_response(lambda s=safe: s, freqs, u0=u0, amplitude=sine.amplitude,
                                      settle=settle, periods=sine.periods,
                                      min_duration=sine.min_duration,
                                      transient=sine.transient))
    assert sine.settle == 0.0
    rel = np.abs(out[0] / out[1] - 1.0)
    assert np.max(rel[freqs <= 40.0]) < 0.01, rel


def _search(monkeypatch, cost, tcs=(0.02, 0.03, 0.05, 0.07, 0.1, 0.15, 0.2), screen=None,
            ran=None):
    """The verification's search with a stand-in ``verify`` whose cost is ``cost(c)``
    (inf: not verified; each takes its planned plant time): the labels verified, in
    order, and the design's. The progress never promises less than was done. ``screen``:
    :func:`tuning._verify_all`'s; ``ran`` collects the labels run on the plant."""
    from pfcdob import tuning
    from pfcdob.robustness import CutoffChoice
    from pfcdob.verification import Verdict

    def fake(c, model, ts, limits, plant, forces, **k):
        plant.hold(0.0, tuning._per_candidate(forces, 0.0, 0.0))  # its planned plant time
        if ran is not None:
            ran.append(c.label)
        x = cost(c)
        ok = math.isfinite(x)
        return Verdict(candidate=c, runs=(), verified=ok, reasons=() if ok else ("no",),
                       settling_time=x if ok else math.nan, overshoot_pct=0.0,
                       input_std=1.0, sine_rms=1.0, population_failed=0.0)

    monkeypatch.setattr(tuning, "verify", fake)
    choice = CutoffChoice(candidates=np.array([2.0, 3.0]), max_q_delta=np.array([0.3, 0.4]),
                          per_point=np.array([[0.3, 0.4]]), margin=0.5, cutoff_hz=3.0)
    cands = tuning.candidates(choice, tcs, min(tcs))
    f = pfcdob.BalloonFinger(seed=0)
    safe = tuning._SafePlant(f, f.u_min, f.u_max)
    seen = []
    clock = tuning._Clock(lambda lbl, d, t: seen.append((d, t)), safe, {"verify": 0.0})
    clock.begin("verify")
    chosen, verdicts = tuning._verify_all(cands, pfcdob.FOPDT(52.8, 0.385, 0.068), f.ts, safe,
                                          (1.0,), (), 0.0, 0.0, 0.0, None, clock, screen)
    assert seen and all(total >= done - 1e-9 for done, total in seen)
    return [v.candidate.label for v in verdicts], chosen.candidate.label if chosen else None


def test_the_verification_searches_t_clrt_with_the_rule_cutoff_then_the_rest_at_the_best(
        monkeypatch):
    """A line search over T_CLRT with the rule's cutoff (3 Hz here), from the fastest: at
    least 3 values, stopping 2 values past the least cost; then the lower cutoff and the
    DOB off at that T_CLRT only. The costs are known: a valley at 0.07 s, and PFC alone
    cheaper there than either cutoff."""
    valley = {0.02: 5.0, 0.03: 4.0, 0.05: 3.0, 0.07: 2.0, 0.1: 2.5, 0.15: 2.6, 0.2: 2.7}

    def cost(c):
        return valley[c.tclrt] * (1.0 if c.dob and c.cutoff_hz == 3.0 else
                                  1.1 if c.dob else 0.9)

    labels, design = _search(monkeypatch, cost)
    assert labels == [f"PFC+DOB, T_CLRT {t:g} s, Q 3 Hz" for t in (0.02, 0.03, 0.05, 0.07,
                                                                     0.1, 0.15)] + [
        "PFC+DOB, T_CLRT 0.07 s, Q 2 Hz", "PFC, T_CLRT 0.07 s"]
    assert design == "PFC, T_CLRT 0.07 s"
    # the least cost at the fastest: the search still tries three values
    labels, _ = _search(monkeypatch, lambda c: c.tclrt)
    assert labels[:3] == [f"PFC+DOB, T_CLRT {t:g} s, Q 3 Hz" for t in (0.02, 0.03, 0.05)]
    assert len(labels) == 5


def test_a_candidate_the_robustness_screen_rejects_is_not_run_and_the_search_goes_past_it(
        monkeypatch):
    """The screen rejects the rule's cutoff below 0.07 s: those candidates are never run on
    the plant (no sample of plant time), their verdicts say why and that they were not
    run, and the line search counts them as unverified: it still finds the valley at 0.07
    s and stops two values past it, the other kinds at 0.07 s only."""
    valley = {0.02: 1.0, 0.03: 1.5, 0.05: 1.8, 0.07: 2.0, 0.1: 2.5, 0.15: 2.6, 0.2: 2.7}

    def screen(c):
        return ["loop margins: Ms 3 at 1 N (Ms must be <= 2.5)"] \
            if c.dob and c.tclrt < 0.07 else []

    ran = []
    labels, design = _search(monkeypatch, lambda c: valley[c.tclrt] * (1 if c.dob else 1.2),
                             screen=screen, ran=ran)
    q3 = [f"PFC+DOB, T_CLRT {t:g} s, Q 3 Hz" for t in (0.02, 0.03, 0.05, 0.07, 0.1, 0.15)]
    assert labels == [*q3, "PFC+DOB, T_CLRT 0.07 s, Q 2 Hz", "PFC, T_CLRT 0.07 s"]
    assert ran == labels[3:]  # the three screened out never ran
    assert design == "PFC+DOB, T_CLRT 0.07 s, Q 3 Hz"
    from pfcdob import verification

    v = verification.not_run(pfcdob.verification.Candidate(0.02, 3.0, True),
                             screen(pfcdob.verification.Candidate(0.02, 3.0, True)))
    assert not v.verified and v.runs == () and math.isnan(v.settling_time)
    assert v.reasons == ("loop margins: Ms 3 at 1 N (Ms must be <= 2.5): not run on the "
                         "plant",)
    for bad in ([], "loop margins: Ms 3"):  # a plain string is not its list of reasons
        with pytest.raises(ValueError, match="needs its reasons"):
            verification.not_run(pfcdob.verification.Candidate(0.02, 3.0, True), bad)
    # no design: the margins note counts the candidates not run for their margins
    from pfcdob.tuning import _check_margins

    failed = verification.Verdict(candidate=pfcdob.verification.Candidate(0.1, 3.0, True),
                                  runs=(), verified=False, reasons=("overshoot 30 %",),
                                  settling_time=0.3, overshoot_pct=30.0, input_std=0.001,
                                  sine_rms=0.1, population_failed=0.0)
    model = pfcdob.FOPDT(52.8, 0.385, 0.068)
    for verdicts, expect in (((v,), "every candidate is unstable or has Ms > 2.5"),
                             ((v, failed), "1 of 2 candidates not run"), ((failed,), "")):
        note = _check_margins(None, verdicts, model, 0.002, object(), [1.0], -0.4, 0.18,
                              2.5)[3]
        assert (expect in note) if expect else note == "", (note, expect)


def test_when_no_rule_cutoff_candidate_is_verified_the_next_kind_gets_the_line_search(
        monkeypatch):
    """The rule's cutoff fails everywhere (all 7 T_CLRT tried); the lower cutoff gets the
    line search, and the DOB off is tried at its best T_CLRT; the progress total grows with
    the re-plan and never falls below what was done."""
    valley = {0.02: 5.0, 0.03: 4.0, 0.05: 3.0, 0.07: 2.0, 0.1: 2.5, 0.15: 2.6, 0.2: 2.7}

    def cost(c):
        if c.dob and c.cutoff_hz == 3.0:
            return math.inf
        return valley[c.tclrt] * (1.0 if c.dob else 1.2)

    labels, design = _search(monkeypatch, cost)
    q3 = [f"PFC+DOB, T_CLRT {t:g} s, Q 3 Hz" for t in valley]
    q2 = [f"PFC+DOB, T_CLRT {t:g} s, Q 2 Hz" for t in (0.02, 0.03, 0.05, 0.07, 0.1, 0.15)]
    assert labels == q3 + q2 + ["PFC, T_CLRT 0.07 s"]
    assert design == "PFC+DOB, T_CLRT 0.07 s, Q 2 Hz"


class _Loaded:
    """A plant left loaded: its force relaxes as 1.5 exp(-t / tau) N, whatever the input,
    plus noise; the step test's response on top (gain 20, first order, 0.1 s)."""

    ts, u_min, u_max = TS, -1.0, 1.0

    def __init__(self, tau: float) -> None:
        self.tau, self.k, self.x = tau, 0, 0.0
        self.rng = np.random.default_rng(5)
        self.output = 0.0

    def reset(self) -> None:
        pass

    def step(self, u: float) -> float:
        self.k += 1
        self.x += (TS / 0.1) * (20.0 * u - self.x)
        self.output = (1.5 * math.exp(-self.k * TS / self.tau) + self.x
                       + 0.01 * self.rng.standard_normal())
        return self.output


def test_tune_waits_for_a_loaded_plant_to_rest_or_names_the_drift():
    with pytest.raises(ValueError, match=r"not at rest after .* drifts -[0-9.e]+ N/s.*"
                                         r"--rest-timeout"):
        tune(_Loaded(tau=3.0), [0.5], sine=SHORT_SINE, rest=0.3, rest_timeout=1.0,
             tclrts=(0.2,), trial_duration=1.0)
    # a relaxation that ends within the timeout is waited for: the step test then starts
    # at rest (the fit finds no initial transient to complain of)
    plant = _Loaded(tau=0.3)
    res = tune(plant, [0.5], sine=SHORT_SINE, rest=0.3, rest_timeout=10.0, tclrts=(0.2,),
               trial_duration=1.0)
    assert not any("rest" in w for w in res.fit.warnings), res.fit.warnings
    assert res.model.gain == pytest.approx(20.0, rel=0.1)


def test_low_margins_are_named_on_the_model_and_the_measured_response():
    from types import SimpleNamespace

    from pfcdob.tuning import HIGH_MS, LOW_GM_DB, TuneResult

    ok = {"gain_margin_db": 9.0, "ms": 1.5}
    res = SimpleNamespace(margins={"1": ok, "2": {"gain_margin_db": 4.9, "ms": 1.9}},
                          margins_measured={"1": {"gain_margin_db": None, "ms": 2.3},
                                            "2": ok})
    low = TuneResult.low_margins(res)
    assert low == ["gain margin 4.9 dB at 2 N (under 6 dB)",
                   "Ms 2.30 at 1 N on the measured response (over 2)"]
    assert (LOW_GM_DB, HIGH_MS) == (6.0, 2.0)
    res.margins["2"]["gain_margin_db"] = LOW_GM_DB  # at the threshold: not flagged
    assert TuneResult.low_margins(res) == low[1:]


def test_offline_tune_from_epoch_timestamps_writes_the_record_sample_time(tmp_path):
    """Timestamps since the epoch carry about 2e-7 s of resolution: the record's sample
    time is their median interval rounded to it (0.002, not 0.002000093...), which
    `pfcdob run --design` accepts."""
    from pfcdob._csvio import sample_time

    t = 1.766e9 + np.arange(2000) * 0.002
    assert float(np.median(np.diff(t))) != 0.002 and sample_time(t) == 0.002
    assert sample_time(np.arange(2000) * 0.0013) == 0.0013  # from zero: unrounded
    u = np.where(t - t[0] > 0.5, 0.05, 0.0)
    rec = pfcdob.LTIPlant(pfcdob.FOPDT(50.0, 0.4, 0.06), 0.002)
    y = [rec.step(v) for v in u]
    step = tmp_path / "step.csv"
    step.write_text("t,u,y\n" + "".join(f"{a!r},{b!r},{c!r}\n" for a, b, c in
                                        zip(t.tolist(), u.tolist(), y, strict=True)))
    freq = tmp_path / "fr.csv"
    f = np.geomspace(0.5, 50.0, 10)
    g = pfcdob.robustness.discrete_response(pfcdob.FOPDT(50.0, 0.4, 0.06), 0.002, f)
    freq.write_text("force,freq_hz,re,im\n" + "".join(
        f"2,{a!r},{v.real!r},{v.imag!r}\n" for a, v in zip(f.tolist(), g.tolist(), strict=True)))
    assert main(["tune", "--step-csv", str(step), "--freq-csv", str(freq), "--u-min", "-0.4",
                 "--u-max", "0.2", "--force", "2", "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 0
    design = load_design(tmp_path / "o" / "design.toml")
    assert design.ts == 0.002
    assert main(["run", "--design", str(tmp_path / "o" / "design.toml"), "--plant", "virtual",
                 "--duration", "0.1", "--no-baseline", "--quiet", "--no-status", "--log",
                 str(tmp_path / "r.csv")]) in (0, 1)  # accepted: it ran (a verdict, not 2)


class _Stalling:
    """An FOPDT plant (the finger's model, 0.01 N sensor noise) on a paced link that
    misses ``drop`` samples in a row, 0.1 s after the step's onset (the input's first
    move; past the dead time, in the rise): NaN, as
    :class:`pfcdob.hw.steptest.PacedPlant` gives a sample not read."""

    TRUE = pfcdob.FOPDT(52.82, 0.3852, 0.068)

    def __init__(self, drop: int, after: int = 50):
        from pfcdob.plants import LTIPlant

        self.p = LTIPlant(self.TRUE, 0.002, noise_std=0.01, seed=0)
        self.drop, self.after, self.u0, self.k = drop, after, None, None
        self.ts = self.p.ts

    @property
    def output(self):
        return self.p.output

    def reset(self):
        self.p.reset()

    def step(self, u):
        y = self.p.step(u)
        if self.u0 is None:
            self.u0 = u
        if self.k is None and u != self.u0:
            self.k = 0
        if self.k is not None:
            self.k += 1
            if self.after < self.k <= self.after + self.drop:
                return math.nan
        return y


def test_the_step_tests_unread_samples_are_left_out_of_the_fit_not_held():
    """tune's step test on a paced plant: a sample not read is left out of the fit (before,
    it held the last one, a sample of another time: with the stall below, 8 % of the
    record held flat in the rise, the fit gave T 0.242 s and L 0.247 s for the plant's
    0.385 s and 0.068 s). With them left
    out, the fit is the plant's own model within the noise's standard errors: 0.01 N on
    a 2.64 N step, K from about 1000 settled samples (1e-4 relative), T and L from the
    rise's 200 samples (about 1e-3 relative, and 0.4 ms); 1 % and one sample (2 ms)
    allowed. More than 10 % missing is refused in one line."""
    from pfcdob.tuning import _identify, _SafePlant

    def fit(drop):
        p = _Stalling(drop)
        return _identify(_SafePlant(p, -0.4, 0.2), 0.05, 3.0, 0.5, 0.0, 0.3, strict=False)

    got, data = fit(120)  # 8 % of 1501 samples: 0.24 s of the rise
    assert len(data) == 1501 - 120 and np.all(np.isfinite(data.y))
    true = _Stalling.TRUE
    assert got.model.gain == pytest.approx(true.gain, rel=0.01)
    assert got.model.time_constant == pytest.approx(true.time_constant, rel=0.01)
    assert abs(got.model.delay - true.delay) <= 0.002
    with pytest.raises(ValueError, match=r"^identification step test: only 1350 of 1501 "
                                         r"samples read \("):
        fit(151)


def test_a_pause_inside_tunes_step_test_is_said():
    """On a paced plant a pause of the caller inside the step test (counted in its
    ``resumed``, as :class:`pfcdob.hw.steptest.PacedPlant` counts it) stretches the
    record there: said, as identify --plant says it."""
    from pfcdob.tuning import _identify, _SafePlant

    class Paused(_Stalling):
        resumed = 0

        def step(self, u):
            if self.k == 300:  # in the record's rise
                self.resumed += 1
            return super().step(u)

    p = Paused(0)
    with pytest.warns(UserWarning, match=r"^identification step test: 1 pause\(s\) of over"):
        _identify(_SafePlant(p, -0.4, 0.2), 0.05, 3.0, 0.5, 0.0, 0.3, strict=False)
