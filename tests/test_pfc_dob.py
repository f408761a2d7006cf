"""PFC + DOB composition and the PID baseline."""

import copy
import math

import numpy as np
import pytest

import pfcdob

TS = 0.002
M = pfcdob.FOPDT(30.0, 0.15, 0.02)


def test_dob_off_is_plain_pfc():
    a = pfcdob.PFCDOB(M, TS, 0.1, dob=False, u_min=0.0, u_max=0.06)
    b = pfcdob.PFC(M, TS, 0.1, u_min=0.0, u_max=0.06)
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(35.0, 0.2, 0.022), TS, noise_std=0.01, seed=0)
    ra = pfcdob.simulate(a, plant, 1.5, 1.0)
    rb = pfcdob.simulate(b, plant, 1.5, 1.0)
    assert np.array_equal(ra.u, rb.u)
    assert np.all(ra.d_hat == 0.0)


def test_nominal_plant_dob_is_silent():
    plant = pfcdob.LTIPlant(M, TS)
    with_dob = pfcdob.simulate(pfcdob.PFCDOB(M, TS, 0.1), plant, 2.0, 1.0)
    without = pfcdob.simulate(pfcdob.PFCDOB(M, TS, 0.1, dob=False), plant, 2.0, 1.0)
    assert np.max(np.abs(with_dob.d_hat)) < 1e-11
    assert np.allclose(with_dob.y, without.y, atol=1e-10)


def test_composition_matches_manual_wiring_under_saturation():
    """PFC model fed u_applied + d_hat, DOB fed the clipped input (DESIGN.md 3.3)."""
    true = pfcdob.FOPDT(40.0, 0.2, 0.02)
    ctl = pfcdob.PFCDOB(M, TS, 0.1, u_min=0.0, u_max=0.07)
    pfc = pfcdob.PFC(M, TS, 0.1)
    dob = pfcdob.DisturbanceObserver(M, TS)
    p1 = pfcdob.LTIPlant(true, TS, disturbance=-0.02)
    p2 = pfcdob.LTIPlant(true, TS, disturbance=-0.02)
    y1, y2, u_prev = p1.output, p2.output, 0.0
    saturated = 0
    for _ in range(1500):
        u1 = ctl.step(2.5, y1)
        d = dob.step(u_prev, y2)
        u_pfc = pfc.compute(2.5, y2)
        u2 = min(max(u_pfc - d, 0.0), 0.07)
        pfc.update(u2 + d)
        saturated += u2 in (0.0, 0.07)
        assert u1 == pytest.approx(u2, abs=1e-12)
        y1, y2, u_prev = p1.step(u1), p2.step(u2), u2
    assert saturated > 50  # the limits were really active


def test_dob_rejects_input_disturbance_better():
    def dist(t):
        return 0.03 if t >= 1.0 else 0.0

    out = {}
    for use in (False, True):
        plant = pfcdob.LTIPlant(M, TS, disturbance=dist)
        res = pfcdob.simulate(pfcdob.PFCDOB(M, TS, 0.1, dob=use), plant, 1.0, 3.0)
        after = res.t >= 1.0
        out[use] = np.sum(np.abs(res.r[after] - res.y[after])) * TS
        assert abs(res.y[-1] - 1.0) < 2e-3  # both remove the offset eventually
    assert out[True] < 0.5 * out[False]


def test_pfcdob_bad_arguments():
    with pytest.raises(ValueError, match="cutoff_hz"):
        pfcdob.PFCDOB(M, TS, 0.1, cutoff_hz=300.0)
    with pytest.raises(ValueError, match="u_min"):
        pfcdob.PFCDOB(M, TS, 0.1, u_min=1.0, u_max=0.0)
    with pytest.raises(TypeError, match="gain_schedule"):
        pfcdob.PFCDOB(M, TS, 0.1, gain_schedule=True)
    ctl = pfcdob.PFCDOB(M, TS, 0.1)
    ctl.step(1.0, 0.0)
    state = (ctl.pfc.state.copy(), ctl.d_hat)
    with pytest.raises(ValueError, match="measurement"):
        ctl.step(1.0, math.nan)
    assert np.array_equal(ctl.pfc.state, state[0]) and ctl.d_hat == state[1]


def test_simc_pi_tuning_rule():
    kc, ti = pfcdob.simc_pi(M)
    # SIMC with tau_c = L: Kc = T/(K 2L), Ti = min(T, 8L)
    assert kc == pytest.approx(0.15 / (30.0 * 0.04))
    assert ti == pytest.approx(min(0.15, 0.16))


def test_pid_baseline_controls_the_plant():
    pid = pfcdob.PIDController.from_fopdt(M, TS, u_min=0.0, u_max=0.2)
    res = pfcdob.simulate(pid, pfcdob.LTIPlant(M, TS), 2.0, 2.0)
    assert abs(res.y[-1] - 2.0) < 1e-3
    assert res.metrics()["overshoot_pct"] < 20  # SIMC's tight tuning: modest overshoot
    assert np.all(np.isnan(res.prediction))


def test_pid_uses_simple_pid_with_injected_dt():
    import simple_pid

    pid = pfcdob.PIDController(2.0, 10.0, 0.0, TS)
    ref = simple_pid.PID(2.0, 10.0, 0.0, setpoint=1.0, sample_time=None)
    for k in range(50):
        y = 0.01 * k
        assert pid.step(1.0, y) == pytest.approx(ref(y, dt=TS))


@pytest.mark.parametrize("make", [
    lambda: pfcdob.PFCDOB(M, TS, 0.1, u_min=-0.1, u_max=0.1),            # compiled kernel
    lambda: pfcdob.PFCDOB(M, TS, 0.1, error_degree=1, u_min=-0.1, u_max=0.1),  # Python path
    lambda: pfcdob.PFC(M, TS, 0.1),
    lambda: pfcdob.PFC(M, TS, 0.1, error_degree=1),
])
@pytest.mark.parametrize("how", [copy.copy, copy.deepcopy])
def test_copies_are_independent_controllers(make, how):
    """A copy continues from the same state, and stepping it leaves the original alone."""
    a, ref = make(), make()
    ys = [0.0, 0.3, 0.7, 1.1, 1.4]
    for y in ys:
        a.step(2.0, y)
        ref.step(2.0, y)
    b = how(a)
    u_b = [b.step(2.0, y) for y in (1.6, 1.7, 1.8)]
    u_ref = [ref.step(2.0, y) for y in (1.6, 1.7, 1.8)]
    assert u_b == u_ref  # the copy carried the state on
    assert b.u == u_b[-1]
    # the original did not move: it continues exactly as a twin that never saw b's steps
    twin = make()
    for y in ys:
        twin.step(2.0, y)
    assert a.step(2.0, 1.6) == twin.step(2.0, 1.6)


def test_components_are_designs_not_shared_state():
    """Stepping ctl.pfc or ctl.dob does not change the controller, and vice versa."""
    ctl, ref = pfcdob.PFCDOB(M, TS, 0.1), pfcdob.PFCDOB(M, TS, 0.1)
    for y in (0.0, 0.5, 1.0):
        ctl.step(2.0, y)
        ref.step(2.0, y)
    ctl.pfc.step(5.0, 3.0)
    ctl.dob.step(0.2, 3.0)
    assert ctl.step(2.0, 1.2) == ref.step(2.0, 1.2)


def test_a_subclass_overriding_step_is_used():
    class Logged(pfcdob.PFCDOB):
        def step(self, setpoint, y, preview=None):
            self.calls = getattr(self, "calls", 0) + 1
            return super().step(setpoint, y, preview)

    ctl = Logged(M, TS, 0.1)
    res = pfcdob.simulate(ctl, pfcdob.LTIPlant(M, TS), 1.0, 0.1)
    assert ctl.calls == len(res)


def test_string_input_is_a_clear_type_error():
    ctl = pfcdob.PFCDOB(M, TS, 0.1)
    with pytest.raises(TypeError, match="setpoint must be a real number"):
        ctl.step("2", 0.0)
    with pytest.raises(TypeError, match="measurement y must be a real number"):
        ctl.step(2.0, "0")
    assert ctl.u == 0.0 and ctl.step(1.0, 0.0) == pfcdob.PFCDOB(M, TS, 0.1).step(1.0, 0.0)


@pytest.mark.parametrize("dob", [True, False])
@pytest.mark.parametrize("error_degree", [0, 1])
def test_a_non_finite_preview_is_refused_and_leaves_the_state_alone(dob, error_degree):
    ctl = pfcdob.PFCDOB(M, TS, 0.1, dob=dob, error_degree=error_degree)
    ref = pfcdob.PFCDOB(M, TS, 0.1, dob=dob, error_degree=error_degree)
    good = [1.0] * ctl.preview_horizon
    ctl.step(1.0, 0.1, good)
    ref.step(1.0, 0.1, good)
    bad = list(good)
    bad[ctl.delay_samples] = math.nan
    with pytest.raises(ValueError, match="previewed setpoints at index"):
        ctl.step(1.0, 0.2, bad)
    # a table of trajectories (or one number) is not one trajectory: refused, not flattened
    for shape in ((3, ctl.preview_horizon), (ctl.preview_horizon, 1), ()):
        with pytest.raises(ValueError, match="one sequence of setpoints"):
            ctl.step(1.0, 0.2, np.ones(shape))
        with pytest.raises(ValueError, match="one sequence of setpoints"):
            pfcdob.PFC(M, TS, 0.1).step(1.0, 0.2, np.ones(shape))
    assert ctl.step(1.0, 0.3, good) == ref.step(1.0, 0.3, good)


# -- bumpless start: reset(u0=..., y0=...) ----------------------------------------------
def _converged(ctl, true_gain: float, dist: float, r: float, seconds: float = 20.0):
    """Brute force: ``ctl`` from rest holds ``r`` on a plant with another gain and an input
    disturbance for ``seconds``; the controller, its last input and the plant's output."""
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(true_gain, 0.15, 0.02), TS, disturbance=dist)
    res = pfcdob.simulate(ctl, plant, r, seconds)
    return ctl, float(res.u[-1]), float(plant.output)


@pytest.mark.parametrize("dob", [True, False])
def test_reset_at_an_operating_point_is_the_converged_state(dob):
    """The analytic rest equals the state a long closed loop converges to (brute force)."""
    long, u0, y0 = _converged(pfcdob.PFCDOB(M, TS, 0.1, dob=dob, cutoff_hz=20.0), 36.0,
                              0.004, 1.5)
    assert y0 == pytest.approx(1.5, abs=1e-9)  # premise: converged
    fresh = pfcdob.PFCDOB(M, TS, 0.1, dob=dob, cutoff_hz=20.0)
    fresh.reset(u0=u0, y0=y0)
    assert fresh.d_hat == pytest.approx(long.d_hat, abs=1e-9)
    assert fresh.model_output == pytest.approx(long.model_output, abs=1e-8)
    # from here on both controllers are the same controller: same inputs, same outputs
    rng = np.random.default_rng(0)
    for _ in range(300):
        r, y = 1.5 + rng.normal(0, 0.2), y0 + rng.normal(0, 0.05)
        assert fresh.step(r, y) == pytest.approx(long.step(r, y), abs=1e-8)


def test_reset_at_holds_the_operating_point_in_every_implementation():
    sys2 = control_tf()
    for ctl in (pfcdob.PFCDOB(M, TS, 0.1), pfcdob.PFCDOB(M, TS, 0.1, dob=False),
                pfcdob.PFC(M, TS, 0.1), pfcdob.PFCDOB(sys2, TS, 0.1, delay=0.02),
                pfcdob.PFCDOB(M, TS, 0.1, error_degree=1)):
        ctl.reset(u0=0.04, y0=1.3)
        assert ctl.u == 0.04 and ctl.prediction == 1.3
        us = [ctl.step(1.3, 1.3) for _ in range(100)]
        np.testing.assert_allclose(us, 0.04, atol=1e-12)
    dob = pfcdob.DisturbanceObserver(M, TS, 20.0)
    assert dob.reset(0.04, 1.3) == pytest.approx(1.3 / 30.0 - 0.04, abs=1e-12)
    assert dob.step(0.04, 1.3) == pytest.approx(1.3 / 30.0 - 0.04, abs=1e-12)
    assert dob.reset() == 0.0 and dob.step(0.0, 0.0) == 0.0


def control_tf():
    import control

    return control.tf([30.0], [0.15, 1.0]) * control.tf([1.0], [0.01, 1.0])


def test_reset_at_checks_its_arguments():
    ctl = pfcdob.PFCDOB(M, TS, 0.1, u_min=0.0, u_max=0.06)
    with pytest.raises(ValueError, match="outside the input limits"):
        ctl.reset(u0=0.1, y0=1.0)
    with pytest.raises(ValueError, match="y0 must be finite"):
        ctl.reset(u0=0.01, y0=math.nan)
    with pytest.raises(TypeError, match="u0 must be a real number"):
        ctl.reset(u0="0.01")
    ctl.reset(u0=0.02)  # y0 defaults to the model's K u0: no disturbance
    assert ctl.d_hat == pytest.approx(0.0, abs=1e-12) and ctl.prediction == pytest.approx(0.6)


def test_bumpless_start_on_the_finger_keeps_du_small():
    """On the finger held near 2 N, holding the force there: the largest |du| over the
    first 50 samples against the same over 50 samples 3 s later (the sensor's noise alone),
    with and without the bumpless start."""
    finger = pfcdob.BalloonFinger(seed=0)
    model = pfcdob.FOPDT(52.8, 0.385, 0.068)
    u_hold = 2.0 / 52.8
    for _ in range(int(4.0 / TS)):
        y = finger.step(u_hold)
    state = copy.deepcopy(finger)
    first, later = {}, {}
    for bumpless in (True, False):
        plant = copy.deepcopy(state)
        ctl = pfcdob.PFCDOB(model, TS, 0.1, cutoff_hz=3.0, u_min=finger.u_min,
                            u_max=finger.u_max)
        if bumpless:
            ctl.reset(u0=u_hold, y0=y)
        yk, u = y, [u_hold]
        for _ in range(int(3.1 / TS)):
            u.append(ctl.step(y, yk))
            yk = plant.step(u[-1])
        du = np.abs(np.diff(u))
        first[bumpless], later[bumpless] = du[:50].max(), du[-50:].max()
    assert first[True] <= 2.0 * later[True]  # no bump: as still as the settled loop
    assert first[False] > 10.0 * later[False]  # the zero history: the estimate jumps
