"""Tests of the virtual balloon finger (pfcdob.finger)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import pfcdob
from pfcdob.finger import PARAMETER_TABLE, BalloonFinger, FingerParams, format_parameter_table

QUIET = {"noise_std": 0.0, "adc_step": 0.0}


def run(finger: BalloonFinger, u: float | np.ndarray, n: int | None = None) -> np.ndarray:
    """Apply u (a constant for n samples, or a sequence); return true forces after each step."""
    seq = np.full(n, float(u)) if n is not None else np.asarray(u, dtype=float)
    out = np.empty(seq.size)
    for k, uk in enumerate(seq):
        finger.step(uk)
        out[k] = finger.true_force
    return out


# -- protocol -------------------------------------------------------------------------------


def test_protocol_attributes_and_exports():
    f = pfcdob.BalloonFinger(seed=0)
    assert f.ts == 0.002
    assert isinstance(f.output, float)
    y = f.step(0.01)
    assert y == f.output
    assert f.u_max == pytest.approx(f.p0)
    assert f.u_min == pytest.approx(f.p0 - f.params.p_max)
    assert f.u_min < 0.0 < f.u_max


def test_nonfinite_input_raises_without_changing_state():
    f = BalloonFinger(seed=1)
    run(f, 0.03, 100)
    before = (f.state, f.output, f.time)
    for bad in (math.nan, math.inf, -math.inf, "abc", None):
        with pytest.raises(ValueError, match="u must be"):
            f.step(bad)  # type: ignore[arg-type]
    assert (f.state, f.output, f.time) == before


def test_unknown_override_and_bad_parameter_named():
    with pytest.raises(TypeError, match="tau_kreep"):
        BalloonFinger(tau_kreep=1.0)
    with pytest.raises(ValueError, match="tau_reg"):
        BalloonFinger(tau_reg=-0.01)
    with pytest.raises(ValueError, match="creep_fraction"):
        FingerParams(creep_fraction=1.5)
    with pytest.raises(ValueError, match="n_sub"):
        FingerParams(n_sub=0)
    with pytest.raises(ValueError, match="p_max"):
        FingerParams(p_max=0.1)  # balloon cannot overcome the spring: no p0
    with pytest.raises(ValueError, match="seed"):
        BalloonFinger(seed=1.5)  # type: ignore[arg-type]


def test_every_parameter_is_documented_and_overridable():
    names = {f.name for f in FingerParams.__dataclass_fields__.values()}
    assert names == set(PARAMETER_TABLE)
    for row in PARAMETER_TABLE.values():
        assert row["source"].split()[0] in ("paper", "assumption")
        assert row["why"]
    table = format_parameter_table()
    for name in names:
        assert f"`{name}`" in table
    f = BalloonFinger(tau_creep=1.25, ts=0.001)
    assert f.params.tau_creep == 1.25 and f.ts == 0.001
    assert "tau_creep=1.25" in repr(f)


# -- statics --------------------------------------------------------------------------------


def test_static_map_monotone_and_moment_balance():
    f = BalloonFinger()
    u = np.linspace(f.u_min - 0.05, f.u_max + 0.05, 2001)
    F = np.array([f.static_force(v) for v in u])
    assert np.all(np.diff(F) >= -1e-12)
    inside = (u > 1e-3) & (u < f.u_max - 0.02)
    assert np.all(np.diff(F[inside]) > 0)  # strictly increasing while in contact
    assert np.all(F[u <= 0] == 0.0)
    p = f.params
    # eq. 6 by hand: r F1 = l F_cont with F1 = F0 - F_bal(p0 - u)
    for v in (0.02, 0.05, 0.1):
        f1 = p.spring_preload + p.spring_rate * p.pulley_radius * math.radians(p.contact_angle_deg)
        f1 -= p.balloon_force(f.p0 - v)
        assert p.pulley_radius * f1 == pytest.approx(p.finger_length * f.static_force(v))
    assert f.static_force(f.u_max) == pytest.approx(p.max_force)
    assert 3.0 < p.max_force < 8.0  # the paper's 1-3 N steps are reachable


def test_simulated_steady_state_equals_static_map():
    """Brute force: hold u long enough (noise and friction off) and compare."""
    for u in (0.01, 0.04, 0.09, 0.15):
        f = BalloonFinger(friction_force=0.0, **QUIET)
        F = run(f, u, 10000)  # 20 s: ten creep time constants
        assert F[-1] == pytest.approx(f.static_force(u), rel=1e-4, abs=1e-6)


def test_zero_force_at_zero_input():
    f = BalloonFinger(**QUIET)
    assert f.true_force == pytest.approx(0.0, abs=1e-12)
    F = run(f, 0.0, 1500)
    assert np.max(np.abs(F)) < 1e-9
    assert f.state["balloon_pressure"] == pytest.approx(f.p0)
    # after an excursion, friction can leave at most (r/l) F_c on return to p0
    run(f, 0.05, 1500)
    F = run(f, 0.0, 10000)
    assert F[-1] <= f.params.lever_ratio * f.params.friction_force + 1e-4  # + creep residue
    g = BalloonFinger(friction_force=0.0, **QUIET)
    run(g, 0.05, 1500)
    assert run(g, 0.0, 10000)[-1] == pytest.approx(0.0, abs=1e-5)


def test_contact_force_never_negative_and_finger_lifts_off():
    rng = np.random.default_rng(5)
    f = BalloonFinger(seed=2)
    # random piecewise-constant inputs covering and exceeding the whole range
    u = np.repeat(rng.uniform(f.u_min - 0.2, f.u_max + 0.2, 200), 25)
    for uk in u:
        f.step(uk)
        assert f.true_force >= 0.0
        assert f.params.contact_angle_deg <= f.angle_deg <= f.params.joint_range_deg
    g = BalloonFinger(**QUIET)
    run(g, -0.1, 3000)
    assert g.true_force == 0.0 and not g.in_contact
    assert g.angle_deg > g.params.contact_angle_deg
    run(g, g.u_min - 1.0, 3000)  # beyond the regulator: joint limit
    assert g.angle_deg == pytest.approx(g.params.joint_range_deg)


def test_input_range_saturates_at_regulator_limits():
    f = BalloonFinger(friction_force=0.0, creep_fraction=0.0, **QUIET)
    a = run(f, f.u_max, 5000)[-1]
    g = BalloonFinger(friction_force=0.0, creep_fraction=0.0, **QUIET)
    b = run(g, f.u_max + 0.5, 5000)[-1]
    assert a == pytest.approx(b) == pytest.approx(f.params.max_force, rel=1e-3)
    assert g.state["pressure_command"] == 0.0


def test_eq7_coefficients_reproduce_static_map():
    f = BalloonFinger()
    for p in (0.08, 0.15, f.p0, 0.3):
        a, b = f.eq7_coefficients(p)
        assert a == pytest.approx(1.0 / f.params.tau_balloon(p))
        if abs(p - f.p0) > 1e-6:
            # static solution of dF1/dt + a F1 = b p1 is F1 = b p1 / a = F0 - F_bal(p)
            f1 = f.params.spring_force_at_contact - f.params.balloon_force(p)
            assert b * (f.p0 - p) / a == pytest.approx(f1)
    # a(p) is pressure dependent: tau_bal_hi just above threshold, tau_bal_lo far above
    par = f.params
    assert abs(par.tau_bal_hi - par.tau_bal_lo) > 0.2 * par.tau_bal_lo  # premise
    assert par.tau_balloon(0.0) == pytest.approx(par.tau_bal_hi, rel=0.05)
    assert par.tau_balloon(0.6) == pytest.approx(par.tau_bal_lo, rel=0.05)


# -- dynamics ---------------------------------------------------------------------------------


def test_linear_limit_matches_python_control():
    """With the nonlinearities switched off the finger is a known LTI chain.

    u -> delay -> regulator lag and pressure loop -> [(1-c)/(tau_b s+1) + c/(tau_c s+1)]
    -> (r/l) k1.
    python-control's exact ZOH simulation is the reference.
    """
    ts, c, tau_b, tau_c, tau_r = 0.002, 0.2, 0.12, 0.7, 0.03
    kw = dict(force_k2=0.0, p_smooth=1e-4, tau_bal_lo=tau_b, tau_bal_hi=tau_b,
              creep_fraction=c, tau_creep=tau_c, tau_reg=tau_r, transport_delay=0.016,
              friction_force=0.0, n_sub=20, **QUIET)
    f = BalloonFinger(**kw)
    n = 1500
    u = np.where(np.arange(n) >= 50, 0.06, 0.0)
    u[700:] = 0.03
    F = np.concatenate([[f.true_force], run(f, u[:-1])])
    s = control.tf("s")
    k = f.params.lever_ratio * f.params.force_k1
    wn, zeta = 2 * math.pi * f.params.reg_freq, f.params.reg_damping
    assert wn > 0 and zeta < 1  # premise: the default pressure loop is resonant
    G = k / (tau_r * s + 1) * ((1 - c) / (tau_b * s + 1) + c / (tau_c * s + 1))
    G = G * wn**2 / (s**2 + 2 * zeta * wn * s + wn**2)
    Gd = control.c2d(control.ss(G), ts, "zoh")
    d = 8  # 16 ms
    resp = control.forced_response(Gd, T=np.arange(n) * ts, U=np.concatenate([np.zeros(d), u[:-d]]))
    ref = np.asarray(resp.outputs).reshape(-1)
    assert np.max(np.abs(F - ref)) < 2e-3 * np.max(np.abs(ref))


def test_substep_integration_converged():
    """The default sub-step agrees with a 10x finer one on the full nonlinear model."""
    u = np.concatenate([np.zeros(50), np.full(600, 0.07), np.full(600, 0.02), np.full(400, -0.05)])
    a = run(BalloonFinger(**QUIET), u)
    b = run(BalloonFinger(n_sub=100, **QUIET), u)
    assert np.max(np.abs(a - b)) < 5e-3 * np.max(b)


def test_creep_and_hysteresis_are_present():
    # creep: the force keeps rising after the fast mode has settled (a 12 % creep)
    f = BalloonFinger(creep_fraction=0.12, **QUIET)
    F = run(f, 0.05, 2500)
    g = BalloonFinger(creep_fraction=0.0, **QUIET)
    G = run(g, 0.05, 2500)
    k1, k2 = int(2.5 / 0.002), 2499
    assert F[k2] - F[k1] > 10 * abs(G[k2] - G[k1])
    assert F[k2] - F[k1] > 0.02

    # hysteresis: the same u approached from below and from above (quasi-static holds)
    def approach(friction: float, via: float) -> float:
        h = BalloonFinger(creep_fraction=0.0, friction_force=friction, **QUIET)
        run(h, via, 2500)
        return run(h, 0.05, 2500)[-1]

    width = approach(0.15, 0.1) - approach(0.15, 0.0)  # friction opposes the change
    bound = 2 * FingerParams().lever_ratio * 0.15
    assert 0.3 * bound < width <= bound * 1.001  # (slow modes leave ~1e-5 N)
    assert abs(approach(0.0, 0.0) - approach(0.0, 0.1)) < 1e-3 * width


def test_transport_delay_and_positive_gain():
    f = BalloonFinger(**QUIET)
    F0 = f.true_force  # zero up to the rounding of p0 (~1e-15 N)
    assert abs(F0) < 1e-12
    F = run(f, 0.05, 40)
    d = round(f.params.transport_delay / f.ts)
    assert np.all(F[: d - 1] == F0)  # nothing reaches the balloon before the delay
    assert F[-1] > 0.0


# -- sensor and randomness --------------------------------------------------------------------


def test_noise_level_and_resolution_as_documented():
    f = BalloonFinger(seed=3)
    run(f, 0.05, 4000)  # let it settle; creep tail is slow, so compare with true force
    err, ys = [], []
    for _ in range(5000):
        y = f.step(0.05)
        err.append(y - f.true_force)
        ys.append(y)
    err = np.asarray(err)
    q = f.params.adc_step
    assert q == pytest.approx(20.0 / 4096.0)
    levels = np.asarray(ys) / q
    assert np.max(np.abs(levels - np.round(levels))) < 1e-9
    expected = math.sqrt(f.params.noise_std**2 + q**2 / 12.0)  # noise + quantisation
    assert np.std(err) == pytest.approx(expected, rel=0.06)
    assert abs(np.mean(err)) < 0.1 * expected
    g = BalloonFinger(noise_std=0.0, adc_step=0.0)
    run(g, 0.05, 10)
    assert g.output == g.true_force


def test_reproducible_with_seed_and_reset():
    u = np.concatenate([np.zeros(20), np.full(500, 0.05)])
    a, b, c = BalloonFinger(seed=7), BalloonFinger(seed=7), BalloonFinger(seed=8)
    ya = [a.output] + [a.step(v) for v in u]
    yb = [b.output] + [b.step(v) for v in u]
    yc = [c.output] + [c.step(v) for v in u]
    assert ya == yb
    assert ya != yc
    a.reset()
    assert [a.output] + [a.step(v) for v in u] == ya
    assert a.time == pytest.approx(u.size * a.ts)
    n = BalloonFinger(seed=None)
    yn = [n.output] + [n.step(v) for v in u]
    n.reset()
    assert [n.output] + [n.step(v) for v in u] == yn


def test_long_run_stays_finite():
    rng = np.random.default_rng(11)
    f = BalloonFinger(seed=4)
    u = np.repeat(rng.uniform(-0.5, 0.3, 300), 100)  # 60 s
    for v in u:
        f.step(v)
    assert all(math.isfinite(x) for x in f.state.values())
    assert math.isfinite(f.output)
    assert abs(f.state["friction_force"]) <= f.params.friction_force


def test_u_init_starts_in_equilibrium():
    f = BalloonFinger(u_init=0.05, friction_force=0.0, **QUIET)
    assert f.true_force == pytest.approx(f.static_force(0.05))
    F = run(f, 0.05, 500)
    assert np.max(np.abs(F - f.static_force(0.05))) < 1e-9


# -- Monte-Carlo parameter sets ---------------------------------------------------------------


def test_sample_parameter_sets():
    base = FingerParams()
    a = base.sample(1, spread=0.2)
    assert a == base.sample(np.random.default_rng(1), spread=0.2)
    assert a != base.sample(2, spread=0.2)
    for name, row in PARAMETER_TABLE.items():
        v0, v = getattr(base, name), getattr(a, name)
        if row["source"] == "paper" or name in ("n_sub",):
            assert v == v0
        elif v0 != 0.0:
            assert 0.8 - 1e-12 <= v / v0 <= 1.2 + 1e-12
    b = base.sample(3, spread=0.1, include_paper=True)
    assert b.spring_rate != base.spring_rate
    assert b.ts == base.ts
    assert base.sample(4, spread=0.0) == base
    with pytest.raises(ValueError, match="spread"):
        base.sample(0, spread=1.5)
    # every drawn set gives a working finger
    for seed in range(5):
        f = BalloonFinger(base.sample(seed, spread=0.3))
        run(f, 0.05, 50)
        assert f.true_force >= 0.0


# -- static friction (stiction) of the tendon ----------------------------------------------------

#: The shipped defaults before the calibration of the decided rule: the goldens below were
#: recorded with them (their ``params`` are overrides of these).
DEFAULTS_OF_THE_GOLDENS = dict(
    contact_angle_deg=52.0378, tau_reg=0.0235, reg_freq=2.0, reg_damping=0.2733,
    transport_delay=0.024, force_k1=62.2018, force_k2=195.639, tau_bal_lo=0.4253,
    tau_bal_hi=0.2781, creep_fraction=0.0527, friction_force=0.3)


def test_stiction_default_off_reproduces_the_finger_before_it():
    """With ``stiction_force = 0`` (the default) the finger is the one recorded before static
    friction existed (tests/golden/finger_before_stiction.json, written by that code), bit
    for bit, noise and quantisation included."""
    import json
    from pathlib import Path

    gold = json.loads((Path(__file__).parent / "golden" / "finger_before_stiction.json")
                      .read_text())
    assert FingerParams().stiction_force == 0.0
    for name, run_ in gold["runs"].items():
        f = BalloonFinger(seed=3, **{**DEFAULTS_OF_THE_GOLDENS, **run_["params"]})
        y = [f.step(u) for u in gold["u"]]
        assert y == run_["y"], name


def test_stiction_must_not_be_below_sliding_friction():
    with pytest.raises(ValueError, match="stiction_force"):
        FingerParams(friction_force=0.3, stiction_force=0.2)
    with pytest.raises(ValueError, match="stiction_force"):
        FingerParams(stiction_force=-0.1)
    assert FingerParams(friction_force=0.3, stiction_force=0.3).stiction_force == 0.3
    assert FingerParams(friction_force=0.0, stiction_force=0.4).stiction_force == 0.4


def _u_for_balloon_force_change(p: FingerParams, u0: float, dF: float) -> float:
    """The input at which the static balloon force differs from u0's by dF (bisection)."""
    target = p.balloon_force(p.p0 - u0) + dF
    lo, hi = u0 - 0.3, u0 + 0.3  # F_bal falls as u rises
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if p.balloon_force(p.p0 - mid) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_stiction_holds_below_breakaway_and_slips_to_sliding_friction_above(sign):
    """Monotone pressure (no pressure loop): a change of the balloon force below the
    breakaway force leaves the contact force exactly where it was (the tendon holds); one
    above it ends at the static map offset by the *sliding* friction (r/l) F_c."""
    kw = dict(reg_freq=0.0, creep_fraction=0.0, friction_force=0.2, stiction_force=0.5,
              **QUIET)
    p = FingerParams(**kw)
    u0 = 0.08
    f = BalloonFinger(p, u_init=u0)
    f0 = f.true_force
    assert f0 == pytest.approx(f.static_force(u0), abs=1e-12)
    small = _u_for_balloon_force_change(p, u0, -sign * 0.45)  # |dF_bal| 0.45 < 0.5 N
    F = run(f, small, 4000)
    assert np.max(np.abs(F - f0)) < 1e-9
    assert abs(f.static_force(small) - f0) > 0.1  # without stiction it would have moved
    big = _u_for_balloon_force_change(p, u0, -sign * 0.8)  # 0.8 N > 0.5 N: breakaway
    g = BalloonFinger(p, u_init=u0)
    G = run(g, big, 4000)
    expect = g.static_force(big) - sign * p.lever_ratio * p.friction_force
    assert G[-1] == pytest.approx(expect, abs=1e-7)
    # the slip releases the force in one jump: a sub-sample change of more than the
    # breakaway excess (r/l)(F_s - F_c) would take many samples under Dahl friction
    assert np.max(np.abs(np.diff(G))) > 0.9 * p.lever_ratio * (0.5 - 0.2)
    # without stiction the same change ends at the Dahl law's offset, the solution of
    # dF_f/dF = rho (1 - F_f/F_c): F_f = F_c (1 - exp(-rho |dF| / F_c)), and smoothly
    h = BalloonFinger(replace_params(p, stiction_force=0.0), u_init=u0)
    H = run(h, big, 4000)
    dahl = p.friction_force * -math.expm1(-p.friction_rate * 0.8 / p.friction_force)
    assert H[-1] == pytest.approx(g.static_force(big) - sign * p.lever_ratio * dahl, abs=1e-3)
    assert np.max(np.abs(np.diff(H))) < 0.5 * np.max(np.abs(np.diff(G)))


def replace_params(p: FingerParams, **kw) -> FingerParams:
    from dataclasses import replace

    return replace(p, **kw)


def _reference_forces(p: FingerParams, u_seq: np.ndarray, u_init: float) -> np.ndarray:
    """An independent plain-Python finger (docs/finger.md's chain, scipy's expm, math's
    exp): the true contact force after each sample. Noise-free."""
    from scipy.linalg import expm

    dt = p.ts / p.n_sub
    p0, f0, ratio = p.p0, p.spring_force_at_contact, p.lever_ratio
    nd = int(round(p.transport_delay / dt))
    w = 2 * math.pi * p.reg_freq
    E = (expm(np.array([[0.0, 1.0], [-w * w, -2 * p.reg_damping * w]]) * dt)
         if p.reg_freq > 0 else np.zeros((2, 2)))

    def command(u: float) -> float:
        return min(max(p0 - u, 0.0), p.p_max)

    pc = command(u_init)
    preg, pout, vout = pc, pc, 0.0
    hist = [pc] * (nd + 1)
    fss = p.balloon_force(pc)
    c = p.creep_fraction
    fast, creep, fraw, ffric, slip = (1 - c) * fss, c * fss, fss, 0.0, 0
    fc, fs, rho = p.friction_force, p.stiction_force, p.friction_rate
    out = []
    for u in u_seq:
        pcmd = command(u)
        for _ in range(p.n_sub):
            preg += (pcmd - preg) * (1 - math.exp(-dt / p.tau_reg))
            e = pout - preg
            new, vout = preg + E[0, 0] * e + E[0, 1] * vout, E[1, 0] * e + E[1, 1] * vout
            if p.reg_slew > 0:  # flow limit: the outlet's change and its rate bounded
                step = p.reg_slew * dt
                new = min(max(new, pout - step), pout + step)
                vout = min(max(vout, -p.reg_slew), p.reg_slew)
            pout = new
            hist.append(pout)
            pb = hist[-1 - nd]
            fss = p.balloon_force(pb)
            fast += ((1 - c) * fss - fast) * (1 - math.exp(-dt / p.tau_balloon(pb)))
            creep += (c * fss - creep) * (1 - math.exp(-dt / p.tau_creep))
            df = fast + creep - fraw
            fraw = fast + creep
            if fs > 0 and (slip == 0 or slip * df < 0):  # stuck, or stopping: hold
                ffric += df
                if abs(ffric) > fs:  # breakaway
                    slip = 1 if ffric > 0 else -1
                    ffric = slip * fc
                else:
                    slip = 0
            elif fc > 0 and df != 0:  # sliding: Dahl
                g = ffric / fc
                ffric += rho * df * ((1 - g) if df > 0 else (1 + g))
                ffric = min(max(ffric, -fc), fc)
        f1 = f0 - (fraw - ffric)
        out.append(ratio * f1 if f1 >= 0 else 0.0)
    return np.array(out)


@pytest.mark.parametrize("kw", [
    {},
    {"stiction_force": 0.6},
    {"stiction_force": 0.9, "reg_freq": 12.0, "reg_damping": 0.8},
    {"stiction_force": 0.4, "friction_force": 0.0},
    {"reg_slew": 0.8},
    {"reg_slew": 0.5, "reg_freq": 0.0},
    {"reg_slew": 2.0, "stiction_force": 0.6, "reg_freq": 12.0, "reg_damping": 0.8},
])
def test_kernel_equals_plain_python_finger_with_and_without_stiction(kw):
    p = FingerParams(**kw, **QUIET)
    rng = np.random.default_rng(5)
    u = np.repeat(rng.uniform(-0.05, 0.2, 40), 25) + rng.normal(0, 0.002, 1000)
    f = BalloonFinger(p, u_init=0.02)
    got = run(f, u)
    ref = _reference_forces(p, u, 0.02)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    if p.reg_slew > 0:  # premise: the flow limit changed this run
        free = _reference_forces(replace_params(p, reg_slew=0.0), u, 0.02)
        assert np.max(np.abs(free - ref)) > 0.05


# -- flow (slew-rate) limit of the regulator ----------------------------------------------------


def test_flow_limit_default_off_reproduces_the_finger_before_it():
    """With ``reg_slew = 0`` (the default) the finger is the one recorded before the flow
    limit existed (tests/golden/finger_before_flow_limit.json, written by that code: static
    friction, no pressure loop), bit for bit, noise and quantisation included."""
    import json
    from pathlib import Path

    gold = json.loads((Path(__file__).parent / "golden" / "finger_before_flow_limit.json")
                      .read_text())
    assert FingerParams().reg_slew == 0.0
    for name, run_ in gold["runs"].items():
        f = BalloonFinger(seed=3, **{**DEFAULTS_OF_THE_GOLDENS, **run_["params"]})
        y = [f.step(u) for u in gold["u"]]
        assert y == run_["y"], name


def test_sample_draws_a_finger_without_flow_limit_as_before_it():
    """Monte-Carlo populations are reproducible across the flow limit's introduction: the
    draws of tests/golden/finger_sample_before_flow_limit.json were made by the code before
    it (same seeds, spreads and calls)."""
    import json
    from pathlib import Path

    gold = json.loads((Path(__file__).parent / "golden" / "finger_sample_before_flow_limit.json")
                      .read_text())
    rng = np.random.default_rng(7)
    base = FingerParams(**DEFAULTS_OF_THE_GOLDENS)
    drawn = [base.sample(rng, 0.2) for _ in range(3)]
    drawn.append(FingerParams(**DEFAULTS_OF_THE_GOLDENS, stiction_force=0.4).sample(
        11, 0.3, include_paper=True))
    for old, new in zip(gold, drawn, strict=True):
        assert new.reg_slew == 0.0
        assert {k: v for k, v in new.to_dict().items() if k in old} == old


@pytest.mark.parametrize("bad", [-0.1, -math.inf, math.inf, math.nan])
def test_reg_slew_must_be_finite_and_nonnegative(bad):
    with pytest.raises(ValueError, match="reg_slew"):
        FingerParams(reg_slew=bad)
    with pytest.raises(ValueError, match="reg_slew"):
        BalloonFinger(reg_slew=bad)


def test_sample_keeps_no_flow_limit_and_perturbs_a_limit():
    assert all(FingerParams().sample(s, 0.3).reg_slew == 0.0 for s in range(5))
    v = [FingerParams(reg_slew=2.0).sample(s, 0.2).reg_slew for s in range(5)]
    assert all(1.6 - 1e-12 <= x <= 2.4 + 1e-12 for x in v) and len(set(v)) == 5


def _outlet(finger: BalloonFinger, u: np.ndarray) -> np.ndarray:
    out = np.empty(u.size)
    for k, uk in enumerate(u):
        finger.step(uk)
        out[k] = finger.state["regulator_outlet"]
    return out


@pytest.mark.parametrize("loop", [{"reg_freq": 0.0}, {}], ids=["no loop", "default loop"])
@pytest.mark.parametrize("u0, u1", [(0.18, -0.32), (-0.32, 0.18)], ids=["fill", "exhaust"])
def test_flow_limit_bounds_the_outlet_rate_and_reaches_the_command(loop, u0, u1):
    """A 0.5 MPa step of the command at 0.5 MPa/s: the outlet never moves faster than the
    limit per sample, the limit binds (the unlimited finger moves much faster) and the outlet
    ends at the command."""
    slew = 0.5
    p = FingerParams(reg_slew=slew, **loop)
    u = np.full(3000, u1)  # 6 s
    f = BalloonFinger(p, u_init=u0)
    out = _outlet(f, u)
    d = np.diff(np.concatenate([[p.p0 - u0], out]))
    lim = slew * p.ts
    assert np.max(np.abs(d)) <= lim + 1e-12
    assert np.sum(np.abs(d) > 0.999 * lim) > 100  # the limit binds for >= 0.2 s
    free = _outlet(BalloonFinger(p, u_init=u0, reg_slew=0.0), u)
    assert np.max(np.abs(np.diff(free))) > 3 * lim
    assert abs(out[-1] - (p.p0 - u1)) < 1e-6
    # the time to cover 90 % of the change is at least that at the limited rate
    k90 = int(np.argmax(np.abs(out - (p.p0 - u0)) >= 0.9 * abs(u1 - u0)))
    assert k90 * p.ts >= 0.9 * abs(u1 - u0) / slew - p.ts


@pytest.mark.parametrize("loop", [{"reg_freq": 0.0}, {}], ids=["no loop", "default loop"])
def test_flow_limit_leaves_a_slow_ramp_unchanged(loop):
    """A command ramp at 0.1 MPa/s never meets a 0.5 MPa/s limit (the default loop's
    ramp-following rate overshoots by about 40 %): the finger equals the unlimited one."""
    p = FingerParams(reg_slew=0.5, **loop)
    ramp = np.concatenate([np.full(50, 0.15), 0.15 - 0.1 * p.ts * np.arange(1, 2001),
                           np.full(500, 0.15 - 0.1 * p.ts * 2000)])
    f, g = BalloonFinger(p, u_init=0.15), BalloonFinger(p, u_init=0.15, reg_slew=0.0)
    a, b = _outlet(f, ramp), _outlet(g, ramp)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert np.max(np.abs(np.diff(b))) > 0.5 * 0.1 * p.ts  # premise: the outlet did move
    assert f.output == g.output and f.true_force == pytest.approx(g.true_force, abs=1e-12)


@pytest.mark.parametrize("n_sub, delay", [
    (1, 0.0), (2, 0.0), (4, 0.0), (3, 0.0013), (4, 0.0155), (8, 0.0031), (5, 0.0101),
    (7, 0.0333), (16, 0.001),
])
@pytest.mark.parametrize("slew", [0.0, 0.8])
def test_kernel_equals_plain_python_finger_for_any_substeps_and_delay(n_sub, delay, slew):
    """The delay ring against a plain list, for any ``n_sub`` and delay (0, and delays that
    are not a multiple of the sub-step, rounded alike): the regulator's sub-steps are written
    ahead of the balloon's reads, so a ring of fewer than ``n_delay + n_sub`` rows would
    overwrite a pressure still to be read (e.g. (4, 0.0155): 31 + 4 rows)."""
    p = FingerParams(n_sub=n_sub, transport_delay=delay, reg_slew=slew, **QUIET)
    rng = np.random.default_rng(6)
    u = np.repeat(rng.uniform(-0.05, 0.2, 30), 10) + rng.normal(0, 0.002, 300)
    got = run(BalloonFinger(p, u_init=0.02), u)
    np.testing.assert_allclose(got, _reference_forces(p, u, 0.02), rtol=0, atol=1e-9)


def test_ring_rows_is_the_smallest_power_of_two_holding_delay_and_substeps():
    from pfcdob import _finger_kernel as fk

    for nd in range(0, 70):
        for ns in range(1, 20):
            r = fk.ring_rows(nd, ns)
            assert r & (r - 1) == 0 and r >= nd + ns and (r == 1 or r // 2 < nd + ns)


@pytest.mark.parametrize("force", [1.0, 2.0, 3.0])
def test_linearize_predicts_a_small_step_of_the_other_sign(force):
    """The small-signal model (fitted on a +1 % step) against a -1 % step of the nonlinear
    finger from the same operating point: within 2 % of the step's size."""
    finger = pfcdob.BalloonFinger(seed=0)
    model = finger.linearize(force)
    u0 = finger.equilibrium_input(force)
    assert pfcdob.BalloonFinger(seed=0, u_init=u0).true_force == pytest.approx(force, rel=1e-9)
    slope = (pfcdob.BalloonFinger(seed=0, u_init=u0 + 1e-4).true_force - force) / 1e-4
    du = -0.01 * force / slope
    data = pfcdob.step_test(pfcdob.BalloonFinger(seed=0, u_init=u0), du, duration=4.0,
                            t_step=0.5, u0=u0, reset=False)
    predicted = force + model.step_response(data.t, du, 0.5)
    assert np.max(np.abs(data.y_true - predicted)) <= 0.02 * abs(0.01 * force)
    assert 0.4 < model.gain / 52.8 < 0.7  # the static map flattens: far below the 0.05 MPa fit


def test_equilibrium_input_refuses_forces_out_of_range():
    with pytest.raises(ValueError, match="outside the finger's range"):
        pfcdob.BalloonFinger(seed=0).equilibrium_input(50.0)
