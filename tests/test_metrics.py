"""Metrics against hand-computed cases."""

import math

import numpy as np
import pytest

from pfcdob import metrics


def test_settling_time_hand_case():
    t = np.arange(10) * 0.1
    r = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 1.0])
    y = np.array([0, 0.2, 0.8, 1.1, 0.94, 1.04, 0.99, 1.0, 1.0, 1.0])
    # 5 % band [0.95, 1.05]: last outside is index 4 (0.94) -> settles at t[5]; step at t[1]
    assert metrics.settling_time(t, r, y, 0.05) == pytest.approx(0.4)
    # 2 % band: last outside is index 5 (1.04) -> t[6] - t[1]
    assert metrics.settling_time(t, r, y, 0.02) == pytest.approx(0.5)
    m = metrics.step_metrics(t, r, y)
    assert m["overshoot_pct"] == pytest.approx(10.0)
    # IAE from the step: |1-y| for k >= 1
    e = np.abs(1 - y[1:])
    assert m["iae"] == pytest.approx(e.sum() * 0.1)
    assert m["ise"] == pytest.approx((e**2).sum() * 0.1)
    # rise 10-90: first >= 0.1 at k=1, first >= 0.9 at k=3
    assert m["rise_time"] == pytest.approx(0.2)
    assert m["steady_state_error"] == pytest.approx(0.0)


def test_not_settled_is_nan():
    t = np.arange(5) * 0.1
    r = np.ones(5)
    y = np.array([0, 0.5, 0.7, 0.8, 0.85])
    assert math.isnan(metrics.settling_time(t, r, y))


def test_downward_step():
    t = np.arange(6) * 0.1
    r = np.array([2, 2, 1, 1, 1, 1.0])
    y = np.array([2, 2, 1.5, 0.9, 1.0, 1.0])
    m = metrics.step_metrics(t, r, y)
    assert m["overshoot_pct"] == pytest.approx(10.0)
    assert m["settling_time"] == pytest.approx(0.2)


def test_tracking_and_prediction():
    t = np.arange(8) * 0.5
    r = np.zeros(8)
    y = np.array([5, 5, 1, -2, 1, -1, 1, -1.0])
    m = metrics.tracking_metrics(t, r, y, skip=1.0)
    assert m["max_error"] == pytest.approx(2.0)
    assert m["rms_error"] == pytest.approx(math.sqrt((1 + 4 + 1 + 1 + 1 + 1) / 6))
    p = metrics.prediction_error([1, 2, 3.0], [math.nan, 2.5, 2.5])
    assert p["rms_error"] == pytest.approx(0.5)


def test_bad_metric_input():
    with pytest.raises(ValueError, match="no step"):
        metrics.step_metrics([0, 1], [0, 0], [0, 0])
    with pytest.raises(ValueError, match="lengths"):
        metrics.tracking_metrics([0, 1], [0, 0, 0], [0, 0])


# -- oscillation detector on hand-made signals ----------------------------------
def _second_order(t, zeta, wn=10.0):
    """Unit step response of wn^2/(s^2 + 2 zeta wn s + wn^2) (closed form, zeta < 1)."""
    wd = wn * math.sqrt(1 - zeta * zeta)
    phi = math.acos(zeta)
    return 1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta * zeta)


T = np.arange(0, 5, 0.002)
R = np.ones_like(T)


def test_oscillation_lightly_damped_sine_is_oscillatory():
    res = metrics.oscillation(T, R, _second_order(T, 0.1))
    # overshoot exp(-pi zeta / sqrt(1-zeta^2)) = 73 %, peaks decay by 0.73 per half period:
    # |e| > 5 % for 9 half periods after the first crossing
    assert res.oscillatory
    assert res.overshoot_pct == pytest.approx(72.9, abs=0.2)
    assert res.reversals == 8


def test_oscillation_well_damped_sine_is_not():
    # zeta 0.5: overshoot 16.3 %, the undershoot after it 2.7 % (< 5 %): no reversal
    res = metrics.oscillation(T, R, _second_order(T, 0.5))
    assert not res.oscillatory
    assert res.reversals == 0
    assert res.overshoot_pct == pytest.approx(16.3, abs=0.1)


def test_oscillation_sustained_small_oscillation_counts_reversals():
    # first-order rise to the setpoint, then a sustained +-10 % ripple: overshoot only 10 %
    y = 1 - np.exp(-T / 0.1) + 0.1 * np.sin(2 * math.pi * 2.0 * T) * (T > 1.0)
    res = metrics.oscillation(T, R, y)
    assert res.overshoot_pct < 25
    assert res.reversals >= 3 and res.oscillatory


def test_oscillation_reversal_threshold_exact():
    # hand-made error sequence: + (start), -, +, - ... beyond a 5 % band
    def signal(n_excursions):
        y = [0.0, 0.5]
        for i in range(n_excursions):
            y += [1.1 if i % 2 == 0 else 0.9] * 3
        return np.array(y + [1.0] * 5)

    for n, want in ((3, 2), (4, 3)):  # n excursions past the setpoint: n - 1 reversals
        y = signal(n)
        t = np.arange(y.size) * 0.1
        res = metrics.oscillation(t, np.ones(y.size), y)
        assert res.reversals == want
        assert res.oscillatory is (want >= 3)
    # an excursion of 4 % does not reach the band: not a reversal
    y = np.array([0.0, 0.5, 1.1, 1.1, 0.96, 0.96, 1.1, 0.96, 1.0])
    res = metrics.oscillation(np.arange(y.size) * 0.1, np.ones(y.size), y)
    assert res.reversals == 0


def test_oscillation_first_order_rise_is_not():
    res = metrics.oscillation(T, R, 1 - np.exp(-T / 0.3))
    assert (res.oscillatory, res.reversals, res.overshoot_pct) == (False, 0, 0.0)


def test_oscillation_noisy_flat_is_not():
    rng = np.random.default_rng(0)
    # at the setpoint with noise of 1 % of the step (the finger's 0.01 N on a 1 N step)
    y = 1 - np.exp(-T / 0.05) + 0.01 * rng.standard_normal(T.size)
    res = metrics.oscillation(T, R, y)
    assert not res.oscillatory and res.reversals == 0
    # noise as large as the band does reverse: the threshold is what separates them
    y = 1 - np.exp(-T / 0.05) + 0.05 * rng.standard_normal(T.size)
    assert metrics.oscillation(T, R, y).reversals >= 3


def test_oscillation_overshoot_only():
    # one 30 % overshoot decaying without undershoot
    y = 1 - np.exp(-T / 0.01) + 0.3 * (T / 0.2) * np.exp(1 - T / 0.2)
    res = metrics.oscillation(T, R, y)
    assert res.reversals == 0
    assert res.overshoot_pct == pytest.approx(30.0, abs=0.5)
    assert res.oscillatory
    assert not metrics.oscillation(T, R, y, overshoot_limit=35.0).oscillatory


def test_oscillation_downward_step_and_bad_input():
    t = np.arange(0, 5, 0.002)
    r = np.where(t < 1, 3.0, 2.0)
    y = np.where(t < 1, 3.0, 3.0 - _second_order(np.maximum(t - 1, 0), 0.1))
    assert metrics.oscillation(t, r, y).oscillatory
    with pytest.raises(ValueError, match="band"):
        metrics.oscillation(t, r, y, band=0.0)
    with pytest.raises(ValueError, match="min_reversals"):
        metrics.oscillation(t, r, y, min_reversals=0)
    with pytest.raises(ValueError, match="no step"):
        metrics.oscillation(t, np.zeros_like(t), y)


# -- the last step, from where the force was --------------------------------------------
def test_a_record_that_starts_loaded_is_measured_from_where_the_force_was():
    """r = 2 N from the first sample; the force starts at 2.69 N (where an earlier step
    test left it) and relaxes as 2 + 0.69 exp(-t / tau): a downward step of 0.69 N with
    no overshoot, settling (5 %) at tau ln 20 and rising 10-90 % in tau ln 9, to the
    sample grid. Measured from an implied 0 (the old definition) it showed 34.5 %
    overshoot and a rise time of 0."""
    ts, tau = 0.002, 0.1
    t = np.arange(1500) * ts
    r = np.full(t.size, 2.0)
    y = 2.0 + 0.69 * np.exp(-t / tau)
    m = metrics.step_metrics(t, r, y)
    assert m["overshoot_pct"] == 0.0
    assert m["settling_time"] == pytest.approx(tau * math.log(20), abs=ts)
    assert m["rise_time"] == pytest.approx(tau * math.log(9), abs=ts)
    assert metrics.step_start(t, r, y) == (0, pytest.approx(2.69))


def test_the_step_starts_at_the_last_change_from_the_force_before_it():
    """A staircase 0 -> 1 -> 3 N whose second change comes before the force reached 1 N:
    the step is 1 -> 3 N's change, from the force's mean over the 50 ms before it."""
    ts = 0.002
    t = np.arange(1000) * ts
    r = np.where(t < 0.2, 0.0, np.where(t < 0.6, 1.0, 3.0))
    y = np.where(t < 0.2, 0.0, np.where(t < 0.6, 0.8, 3.0))
    y[(t >= 0.6) & (t < 0.7)] = 2.0  # halfway for 0.1 s
    k0, level = metrics.step_start(t, r, y)
    assert t[k0] == pytest.approx(0.6) and level == pytest.approx(0.8)
    m = metrics.step_metrics(t, r, y)
    # outside the 5 % band of the 2.2 N step (0.11 N) until 0.7 s: settles 0.1 s after
    assert m["settling_time"] == pytest.approx(0.1, abs=ts)
    # the start="setpoint" reading: the step from 1 N (the batch engine's, at rest)
    assert metrics.step_metrics(t, r, y, start="setpoint")["overshoot_pct"] == 0.0
    # held samples (valid=False) are left out: a spike there is not an overshoot
    y2 = y.copy()
    y2[800] = 4.0
    assert metrics.step_metrics(t, r, y2)["overshoot_pct"] == pytest.approx(100 / 2.2)
    valid = np.ones(t.size, bool)
    valid[800] = False
    assert metrics.step_metrics(t, r, y2, valid=valid)["overshoot_pct"] == 0.0
    with pytest.raises(ValueError, match="start must be"):
        metrics.step_metrics(t, r, y, start="zero")
