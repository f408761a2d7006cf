"""The finger's calibration on the paper's PFC-alone observations (pfcdob.paper.calibration)."""

import math

import numpy as np
import pytest
from scipy import signal

import pfcdob
from pfcdob.paper import calibration as cal
from pfcdob.paper.config import ExperimentConfig
from pfcdob.paper.experiment_plant import EXPERIMENT_PLANT, PlantVariation


@pytest.fixture(scope="module")
def shipped():
    return cal.observations()


def test_shipped_finger_meets_the_calibrated_observations(shipped):
    """Fails if a change of the finger's defaults, its experiment plant or its physics breaks
    the calibration (O0, O1, O2, O4 on the decided rule; O3 is reported, not calibrated)."""
    met = shipped.met()
    assert all(met[k] for k in cal.CALIBRATED), shipped.table()
    assert shipped.calibrated_met()
    assert shipped.variation == EXPERIMENT_PLANT and shipped.variation  # the plant varied
    # O0 strict: first order plus dead time, from the nominal finger's step test
    assert not shipped.fit_findings
    assert shipped.fit_residual_ratio <= cal.O0_MAX_RESIDUAL
    assert shipped.model.delay <= cal.O0_MAX_DELAY
    ds = shipped.design_steps()
    assert [s.amplitude for s in ds] == [1.0, 2.0, 3.0]
    assert all(0.75 <= s.settling_time <= 1.25 for s in ds)
    assert sum(abs(s.model_output_final_error) >= 0.05 * s.amplitude for s in ds) >= 2
    assert abs(shipped.sinusoid_max_error - 0.23) <= 0.04
    assert shipped.sinusoid_lag >= 0.02
    assert shipped.sinusoid_shifted_max_error <= 0.5 * shipped.sinusoid_max_error


def test_o3_is_reported_in_both_readings_and_not_calibrated(shipped):
    rows = {r["id"]: r for r in shipped.rows()}
    assert rows["O3"]["calibrated"] is False
    assert all(rows[k]["calibrated"] for k in cal.CALIBRATED)
    o3 = shipped.o3_readings()
    assert set(o3["tclrt"]) == {"0.10", "0.05", "0.03"}
    assert o3["deterministic"] == shipped.o3() and o3["noise"] == shipped.o3_noise()
    for runs in o3["tclrt"].values():
        assert [r["step"] for r in runs] == [1.0, 2.0, 3.0]
        for r in runs:
            assert r["vibrates"] == (r["ripple"] >= cal.RIPPLE_FACTOR * o3["noise_std"])
    # measured on the shipped finger: neither reading holds (docs/finger.md)
    assert shipped.o3() is False and shipped.o3_noise() is False


def test_the_experiment_plant_is_the_one_the_runs_used(shipped):
    """The steps ran on the varied finger: one of them equals simulate on it, not on the
    nominal finger."""
    exp = pfcdob.BalloonFinger(EXPERIMENT_PLANT.apply(pfcdob.FingerParams()), seed=0)
    ctl = pfcdob.PFCDOB(shipped.model, 0.002, 0.1, dob=False, u_min=exp.u_min,
                        u_max=exp.u_max)
    res = pfcdob.simulate(ctl, exp, pfcdob.Step(2.0), 3.0)
    st = pfcdob.metrics.settling_time(res.t, res.r, res.y)
    assert shipped.step(2.0, 0.1).settling_time == pytest.approx(st)
    nom = pfcdob.BalloonFinger(seed=0)
    res = pfcdob.simulate(ctl, nom, pfcdob.Step(2.0), 3.0)
    assert pfcdob.metrics.settling_time(res.t, res.r, res.y) != pytest.approx(st)


def test_o0_residual_check_on_hand_made_step_tests():
    """O0 from step tests made by hand: an exact FOPDT with white noise passes; the same with
    a 2 Hz ringing on top (the paper's plant is first order) or a 150 ms dead time fails."""
    import dataclasses

    from pfcdob.identify import fit_fopdt

    ts, rng = 0.002, np.random.default_rng(0)
    t = np.arange(0, 3.0, ts)
    u = np.where(t >= 0.5, 0.05, 0.0)

    def fopdt(delay, ring=0.0):
        x = np.clip(t - 0.5 - delay, 0, None)
        y = 50 * 0.05 * (1 - np.exp(-x / 0.4))
        y = y + ring * np.exp(-x / 1.0) * np.sin(2 * np.pi * 2.0 * x) * (x > 0)
        return y + 0.01 * rng.standard_normal(t.size)

    base = cal.observations()
    for y, expect in ((fopdt(0.06), True), (fopdt(0.06, ring=0.1), False),
                      (fopdt(0.15), False)):
        fit = fit_fopdt(t, u, y)
        obs = dataclasses.replace(base, model=fit.rounded_model(ts),
                                  fit_findings=tuple(fit.warnings),
                                  fit_residual_ratio=fit.checks["residual_ratio"])
        assert obs.o0() is expect, (fit.checks["residual_ratio"], fit.delay, fit.warnings)
        assert (cal._score(obs, ("O0",), priors=False) == 0.0) is expect


def test_variation_bounds_are_enforced_with_one_line_errors():
    ok = PlantVariation({"tau_bal_lo": ("scale", 1.7), "transport_delay": ("add", 0.03),
                         "contact_angle_deg": ("add", -10.0)})
    assert ok.size() == pytest.approx(3.0)
    for changes, msg in (
            ({"tau_bal_lo": ("scale", 1.8)}, "outside the declared 0.6-1.7"),
            ({"force_k1": ("scale", 0.5)}, "outside the declared 0.6-1.7"),
            ({"transport_delay": ("add", 0.031)}, "outside the declared 0-0.03"),
            ({"transport_delay": ("add", -0.001)}, "outside the declared 0-0.03"),
            ({"contact_angle_deg": ("add", 11.0)}, "outside the declared -10-10"),
            ({"force_k1": ("add", 1.0)}, "may only be scaled"),
            ({"p_max": ("scale", 1.1)}, "not a parameter a variation may change"),
            ({"tau_bal_lo": ("times", 1.1)}, "must be"),
            ({"tau_bal_lo": ("scale", math.nan)}, "finite number")):
        with pytest.raises(ValueError, match=msg) as exc:
            PlantVariation(changes)
        assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match="experiment_plant"):
        ExperimentConfig(experiment_plant={"tau_bal_lo": ["scale", 2.0]})
    assert not ExperimentConfig(experiment_plant={}).variation()
    assert ExperimentConfig().variation() == EXPERIMENT_PLANT


def test_cli_refuses_a_variation_beyond_its_bounds(tmp_path, capsys):
    from pfcdob.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[experiment_plant]\ntransport_delay = ["add", 0.05]\n')
    assert main(["reproduce", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "transport_delay add 0.05 is outside the declared 0-0.03" in err[0]


def test_docs_calibration_table_is_the_shipped_finger(shipped):
    """docs/calibration.md (written by tools/calibrate_finger.py) shows the shipped finger's
    observations as a fresh evaluation gives them."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "calibration.md").read_text()
    shipped_part = doc.split("## The shipped defaults", 1)[1]
    assert shipped.table() in shipped_part


def test_model_output_equals_lfilter_and_the_controllers_own_model():
    """yM(k-d) by the recursion == scipy's lfilter over the logged u; and it is the model
    inside the PFC: its prediction y(k) + yM(k) - yM(k-d) gives yM(k) - yM(k-d)."""
    finger = pfcdob.BalloonFinger(seed=1)
    model = pfcdob.FOPDT(39.0, 0.34, 0.142)
    ctl = pfcdob.PFCDOB(model, 0.002, 0.1, dob=False, u_min=finger.u_min, u_max=finger.u_max)
    res = pfcdob.simulate(ctl, finger, pfcdob.Step(3.0), 1.5)
    assert np.mean(res.u >= finger.u_max - 1e-12) > 0.01  # premise: the input saturated
    mo = cal.model_output(res.u, model, 0.002)
    a = math.exp(-0.002 / model.time_constant)
    ym = signal.lfilter([0.0, model.gain * (1 - a)], [1.0, -a], res.u)  # yM(k), u up to k-1
    d = 71
    np.testing.assert_allclose(mo[d:], ym[:-d], rtol=0, atol=1e-12)
    assert np.all(mo[:d] == 0.0)
    # the controller's prediction made at k (logged at k+d) minus y(k) is yM(k) - yM(k-d)
    pred_made_at_k = res.prediction[d:]
    np.testing.assert_allclose(pred_made_at_k - res.y[:-d], ym[:-d] - mo[:-d], atol=1e-9)


def test_observations_match_single_loop_runs():
    """The batch path equals pfcdob.simulate on one of its step runs (settling, O2 number)."""
    p = pfcdob.FingerParams()
    obs = cal.observations(p)
    finger = pfcdob.BalloonFinger(EXPERIMENT_PLANT.apply(p), seed=0)
    ctl = pfcdob.PFCDOB(obs.model, 0.002, 0.05, dob=False, u_min=finger.u_min,
                        u_max=finger.u_max)
    res = pfcdob.simulate(ctl, finger, pfcdob.Step(2.0), 3.0)
    s = obs.step(2.0, 0.05)
    assert s.settling_time == pytest.approx(pfcdob.metrics.settling_time(res.t, res.r, res.y))
    tail = res.t >= res.t[-1] - 0.5 + 1e-9
    mo = cal.model_output(res.u, obs.model, 0.002)
    assert s.model_output_final_error == pytest.approx(np.mean(mo[tail] - res.y[tail]),
                                                       abs=1e-12)
    assert s.oscillatory == pfcdob.metrics.oscillation(res.t, res.r, res.y).oscillatory


def test_search_is_deterministic_and_within_ranges():
    a = cal.search(n_global=4, n_local=1, local_size=2, seed=3)
    b = cal.search(n_global=4, n_local=1, local_size=2, seed=3)
    assert a.history == b.history and a.score == b.score
    for _, kw in a.history:
        for k, v in kw.items():
            if k in cal.SEARCH_RANGES:
                lo, hi, _ = cal.SEARCH_RANGES[k]
            else:
                _f, _how, lo, hi, _ = cal.VARIATION_RANGES[k]
            assert lo <= v <= hi
    for k in cal.SEARCH_RANGES:  # only assumptions are calibrated
        assert pfcdob.finger.PARAMETER_TABLE[k]["source"].startswith("assumption")
        assert k in cal.FIRST_GUESS
        lo, hi, _ = cal.SEARCH_RANGES[k]
        assert lo < cal.FIRST_GUESS[k][0] < hi


def test_search_over_given_ranges_only():
    ranges = {"reg_freq": (8.0, 15.0, "narrowed"), "stiction_force": (0.3, 0.9, "added")}
    res = cal.search(n_global=4, n_local=1, local_size=2, seed=1, ranges=ranges,
                     variation_ranges={})
    base = pfcdob.FingerParams()
    for _, kw in res.history:
        assert set(kw) == set(ranges)
        for k, v in kw.items():
            assert ranges[k][0] <= v <= ranges[k][1]
    for k, v in res.best.to_dict().items():  # the rest is the base's
        if k not in ranges:
            assert v == getattr(base, k)
    assert not res.variation
    with pytest.raises(ValueError, match="unknown finger parameter 'nope'"):
        cal.search(n_global=2, ranges={"nope": (0.0, 1.0, "")})
    with pytest.raises(ValueError, match="low <= high"):
        cal.search(n_global=2, ranges={"reg_freq": (5.0, 1.0, "")})
    with pytest.raises(ValueError, match="ranges is empty"):
        cal.search(n_global=2, ranges={})


def test_score_counts_only_the_targets_and_the_penalties(shipped):
    for t in ("O0", "O2", "O4"):  # the shipped finger meets each calibrated target
        assert cal._score(shipped, (t,), priors=False) == 0.0
    # ... O1 too, but its 1 N step (1.21 s) lies in the objective's 0.05 s margin
    assert shipped.o1() and 0 < cal._score(shipped, ("O1",), priors=False) < 0.1
    parts = sum(cal._score(shipped, (t,), priors=False) for t in cal.CALIBRATED)
    pen = cal.prior_penalty(shipped.params) + cal._variation_cost(shipped.variation)
    assert cal._score(shipped) == pytest.approx(parts + pen)
    assert pen > 0  # it moved from the first guesses, and the plant varied
    res = cal.search(n_global=4, n_local=1, local_size=2, seed=3, targets=("O1", "O2"))
    assert res.score == pytest.approx(cal._score(res.observations, ("O1", "O2")))
    for bad in ((), ("O5",), "O1"):
        with pytest.raises(ValueError, match="targets"):
            cal.search(n_global=2, targets=bad)


def test_priors_and_the_variation_size_by_hand():
    guess = pfcdob.FingerParams(**{k: v for k, (v, _w) in cal.FIRST_GUESS.items()})
    assert cal.prior_penalty(guess) == 0.0
    lo, hi, _ = cal.SEARCH_RANGES["reg_freq"]
    moved = pfcdob.FingerParams(**{**guess.to_dict(), "reg_freq": 2 * cal.FIRST_GUESS[
        "reg_freq"][0] if 2 * cal.FIRST_GUESS["reg_freq"][0] <= hi else hi})
    x = moved.reg_freq / cal.FIRST_GUESS["reg_freq"][0]
    assert cal.prior_penalty(moved) == pytest.approx(
        cal.PRIOR_WEIGHT * math.log(x) / math.log(hi / lo))
    v = PlantVariation({"tau_bal_lo": ("scale", 1.3), "tau_bal_hi": ("scale", 1.3)})
    assert v.size() == pytest.approx(math.log(1.3) / math.log(1.7))  # one cause, once
    assert cal.at_edge(14.9, 2.0, 15.0) and not cal.at_edge(10.0, 2.0, 15.0)


def test_o4_score_requires_the_error_to_be_lag():
    """The objective agrees with O4's definition: a lag that does not explain the error is
    penalised, one that explains it (shifted error well under half) is not."""
    import dataclasses

    base = cal.observations()
    ok = dataclasses.replace(base, sinusoid_max_error=0.23, sinusoid_lag=0.05,
                             sinusoid_shifted_max_error=0.10)
    assert ok.o4() and cal._score(ok, ("O4",), priors=False) == 0.0
    ringing = dataclasses.replace(ok, sinusoid_shifted_max_error=0.23)
    assert not ringing.o4()
    assert cal._score(ringing, ("O4",), priors=False) == pytest.approx(1.1)


def test_search_keeps_the_base_when_it_is_best():
    res = cal.search(n_global=4, n_local=1, local_size=2, seed=3)
    base = pfcdob.FingerParams()
    first = res.history[0][1]
    assert {k: first[k] for k in cal.SEARCH_RANGES} == {
        k: getattr(base, k) for k in cal.SEARCH_RANGES}
    assert first["fill_time"] == EXPERIMENT_PLANT.changes["tau_bal_lo"][1]
    assert res.score <= res.history[0][0] == pytest.approx(cal._score(cal.observations()))
    # a base outside the ranges does not compete
    narrow = {"reg_freq": (5.0, 6.0, "excludes the base's 14 Hz")}
    res = cal.search(n_global=2, n_local=0, seed=3, ranges=narrow)
    assert all(5.0 <= kw["reg_freq"] <= 6.0 for _, kw in res.history)


def test_bad_input():
    with pytest.raises(ValueError, match="empty"):
        cal.observations_many([])
    with pytest.raises(ValueError, match="ts"):
        cal.observations(pfcdob.FingerParams(ts=0.001))


def test_tracking_lag_recovers_a_known_delay():
    ts = 0.002
    t = np.arange(0, 6.0, ts)
    r = 2.0 + np.sin(2 * np.pi * 0.5 * t)
    y = 2.0 + 0.9 * np.sin(2 * np.pi * 0.5 * (t - 0.060))  # 60 ms behind, 10 % low
    lag, shifted = cal.tracking_lag(r, y, ts, 0.5)
    assert lag == pytest.approx(0.060, abs=1e-12)
    assert shifted == pytest.approx(0.1, abs=1e-6)  # only the gain error is left
    assert np.max(np.abs(r - y)) > 0.15  # the lag doubles the error
