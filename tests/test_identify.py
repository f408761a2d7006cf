"""Tests of FOPDT identification (pfcdob.identify) against data with known parameters."""

from __future__ import annotations

import functools
import json
import math

import control
import matplotlib
import numpy as np
import pytest

import pfcdob
from pfcdob.identify import (
    FitResult,
    IdentificationError,
    StepTestData,
    _noise_sigma,
    fit_fopdt,
    identify_fopdt,
    step_test,
)

matplotlib.use("Agg")

TS = 0.002
FINE = TS / 100  # python-control reference grid; delays below are multiples of it


def fopdt_data(K, T, L, *, du=1.0, u0=0.0, t_step=0.3, y0=0.0, noise=0.0, t0=0.0,
               duration=None, seed=0):
    """Sampled step response of K e^{-Ls}/(Ts+1) computed by python-control.

    The delay-free response is simulated by python-control on a fine grid
    (FINE = Ts/100) and read off at t_k - t_step - L, which fall exactly on
    that grid, so any delay that is a multiple of FINE (not of Ts) is exact.
    """
    duration = t_step + L + 7 * T if duration is None else duration
    n = int(round(duration / TS)) + 1
    k = np.arange(n)
    ks = int(round(t_step / TS))
    tf_grid = np.arange(int(round(duration / FINE)) + 1) * FINE
    resp = control.step_response(control.tf([K], [T, 1.0]), T=tf_grid)
    g = np.asarray(resp.outputs).reshape(-1)
    idx = np.round(((k - ks) * TS - L) / FINE).astype(int)
    y = np.where(idx > 0, g[np.clip(idx, 0, g.size - 1)], 0.0) * du + y0
    u = np.where(k >= ks, u0 + du, u0)
    rng = np.random.default_rng(seed)
    y = y + noise * rng.standard_normal(n)
    return t0 + k * TS, u, y


CASES = [
    # K, T, L, du, u0, t_step, y0, noise, t0
    (30.0, 0.15, 0.0213, 0.05, 0.0, 0.3, 0.5, 0.015, 0.0),   # 10.65 samples
    (39.7, 0.40, 0.0480, 0.05, 0.02, 0.5, 0.8, 0.01, 0.0),    # finger-like, offset input
    (2.0, 0.05, 0.0051, 1.0, 0.0, 0.1, -1.2, 0.02, 100.0),    # 2.55 samples, t from 100 s
    (-5.0, 1.0, 0.1000, -0.4, 1.0, 0.8, 3.0, 0.02, 0.0),       # negative gain, step down
    (12.0, 0.08, 0.0, 0.25, 0.0, 0.2, 0.0, 0.03, 0.0),         # no delay
]


@pytest.mark.parametrize("K,T,L,du,u0,t_step,y0,noise,t0", CASES)
def test_recovers_known_parameters(K, T, L, du, u0, t_step, y0, noise, t0):
    t, u, y = fopdt_data(K, T, L, du=du, u0=u0, t_step=t_step, y0=y0, noise=noise, t0=t0)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(K, rel=0.02)
    assert r.time_constant == pytest.approx(T, rel=0.05)
    assert abs(r.delay - L) < TS
    assert r.offset == pytest.approx(y0, abs=5 * noise + 1e-9)
    assert r.residual_rms == pytest.approx(noise, rel=0.1)
    assert r.r2 > 0.95
    assert r.t_step == pytest.approx(t0 + t_step)
    assert r.step_amplitude == pytest.approx(du)
    assert r.warnings == [] and r.ok and r.notes == []  # a clean step test passes every check
    assert r.check(strict=True) == []


def test_noise_free_fit_is_exact_and_continuous_delay():
    t, u, y = fopdt_data(30.0, 0.15, 0.0213, du=0.05, y0=0.2)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(30.0, rel=1e-6)
    assert r.time_constant == pytest.approx(0.15, rel=1e-6)
    assert r.delay == pytest.approx(0.0213, abs=1e-7)  # not rounded to samples
    assert r.r2 == pytest.approx(1.0, abs=1e-10)
    assert r.rounded_model(TS).delay == pytest.approx(0.022)


def test_standard_errors_match_monte_carlo_scatter():
    """The reported standard errors agree with the scatter over noise realisations."""
    est, se = [], []
    t, u, y_clean = fopdt_data(10.0, 0.1, 0.0213, du=0.1, y0=0.3, duration=0.8)
    for seed in range(30):
        y = y_clean + 0.02 * np.random.default_rng(seed).standard_normal(t.size)
        r = fit_fopdt(t, u, y)
        est.append((r.gain, r.time_constant, r.delay))
        se.append((r.stderr["gain"], r.stderr["time_constant"], r.stderr["delay"]))
    ratio = np.std(est, axis=0, ddof=1) / np.mean(se, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


def test_general_piecewise_constant_input():
    """Superposition: a staircase input is fitted as well as a single step."""
    K, T, L = 4.0, 0.2, 0.013
    n = 1500
    t = np.arange(n) * TS
    u = np.zeros(n)
    u[100:] = 1.0
    u[700:] = 0.4
    G = control.c2d(control.tf([K], [T, 1.0]), TS / 2, "zoh")  # exact for L = 6.5 Ts
    tt = np.arange(2 * n) * (TS / 2)
    uu = np.repeat(u, 2)
    ud = np.concatenate([np.zeros(13), uu[:-13]])
    yy = np.asarray(control.forced_response(G, T=tt, U=ud).outputs).reshape(-1)
    y = yy[::2] + 0.01 * np.random.default_rng(1).standard_normal(n)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(K, rel=0.02)
    assert r.time_constant == pytest.approx(T, rel=0.05)
    assert abs(r.delay - L) < TS


def test_robust_loss_resists_outliers():
    t, u, y = fopdt_data(30.0, 0.15, 0.0213, du=0.05, y0=0.5, noise=0.01)
    y = y.copy()
    y[[150, 255, 400, 601]] += np.array([3.0, -2.0, 2.5, 4.0])
    r = fit_fopdt(t, u, y, loss="soft_l1")
    assert r.gain == pytest.approx(30.0, rel=0.02)
    assert r.time_constant == pytest.approx(0.15, rel=0.05)
    assert abs(r.delay - 0.0213) < TS
    # the spikes are reported, not mistaken for a model error
    assert r.warnings == [] and r.checks["outliers"] == 4
    assert r.notes[0].startswith("4 isolated outliers in y") and "soft_l1" in r.notes[0]
    assert r.checks["residual_ratio"] < 1.3
    plain = fit_fopdt(t, u, y)
    assert len(plain.warnings) == 1 and plain.warnings[0].startswith("4 isolated outliers")
    assert "the largest 3.9" in plain.warnings[0] and "at t = 1.202 s" in plain.warnings[0]


def test_identify_fopdt_api_and_report():
    t, u, y = fopdt_data(30.0, 0.15, 0.0213, du=0.05, noise=0.01)
    m = pfcdob.identify_fopdt(t, u, y)
    assert isinstance(m, pfcdob.FOPDT)
    m2, rep = identify_fopdt(t, u, y, report=True)
    assert m2 == m and isinstance(rep, FitResult)
    d = rep.to_dict()
    json.dumps(d)
    assert set(d["model"]) == {"gain", "time_constant", "delay"}
    assert set(d["stderr"]) == {"gain", "time_constant", "delay", "offset"}
    assert d["n_samples"] == t.size
    assert "K =" in rep.summary() and "R^2" in rep.summary()
    # the residuals are the noise that was added, up to the (small) fitting error
    _, _, y_clean = fopdt_data(30.0, 0.15, 0.0213, du=0.05)
    noise = y - y_clean
    assert np.max(np.abs(rep.residuals - noise)) < 0.2 * 0.01
    assert rep.residual_rms == pytest.approx(np.std(noise), rel=0.01)
    fig = rep.plot()
    assert len(fig.axes) == 2
    import matplotlib.pyplot as plt

    _, ax = plt.subplots()
    assert rep.plot(ax=ax) is ax.figure
    plt.close("all")


# -- bad input ------------------------------------------------------------------------------


@functools.cache
def _good():
    return fopdt_data(30.0, 0.15, 0.02, du=0.05, noise=0.01)


def good():
    return tuple(a.copy() for a in _good())


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda t, u, y: (t, u, y[:-1]), "same length"),
        (lambda t, u, y: (t[:5], u[:5], y[:5]), "too few samples"),
        (lambda t, u, y: (t, u, np.where(np.arange(t.size) == 300, np.nan, y)),
         "y has 1 non-finite"),
        (lambda t, u, y: (t, np.where(np.arange(t.size) == 3, np.inf, u), y), "u has 1 non-finite"),
        (lambda t, u, y: (np.where(np.arange(t.size) == 50, t[49], t), u, y), "duplicated time"),
        (lambda t, u, y: (np.where(np.arange(t.size) == 50, t[10], t), u, y), "decreasing time"),
        (lambda t, u, y: (t, np.zeros_like(u), y), "no step"),
        (lambda t, u, y: (t, u, np.zeros_like(y)), "no response"),
        (lambda t, u, y: (t, u, 0.01 * np.random.default_rng(0).standard_normal(t.size)),
         "no response"),
        (lambda t, u, y: (t, np.where(np.arange(t.size) >= t.size - 2, 1.0, 0.0), y), "too late"),
        (lambda t, u, y: (t, np.random.default_rng(0).standard_normal(t.size), y),
         "piecewise-constant"),
        (lambda t, u, y: (t.reshape(-1, 1), u, y), "one-dimensional"),
        (lambda t, u, y: (t, u, ["a"] * t.size), "sequence of numbers"),
    ],
)
def test_bad_input_is_refused_with_reason(mutate, match):
    t, u, y = mutate(*good())
    with pytest.raises(IdentificationError, match=match):
        fit_fopdt(t, u, y)
    assert issubclass(IdentificationError, ValueError)


# -- the step-test helper -------------------------------------------------------------------


def test_step_test_on_lti_plant_recovers_it_exactly():
    true = pfcdob.FOPDT(20.0, 0.1, 0.01)  # 5 samples: ZOH data are an exact FOPDT
    plant = pfcdob.LTIPlant(true, ts=TS)
    data = step_test(plant, 0.1, duration=1.0, t_step=0.2, u0=0.0)
    assert isinstance(data, StepTestData) and data.y_true is None
    t, u, y = data
    assert t[0] == 0.0 and t[1] == pytest.approx(TS) and len(data) == t.size
    assert np.all(u[t < 0.2 - 1e-12] == 0.0) and np.all(u[t >= 0.2 - 1e-12] == 0.1)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(20.0, rel=1e-6)
    assert r.time_constant == pytest.approx(0.1, rel=1e-6)
    assert r.delay == pytest.approx(0.01, abs=1e-7)  # timing convention is consistent
    noisy = pfcdob.LTIPlant(true, ts=TS, noise_std=0.01, seed=3)
    r = fit_fopdt(*step_test(noisy, 0.1, duration=1.0, t_step=0.2))
    assert r.gain == pytest.approx(20.0, rel=0.02)
    assert abs(r.delay - 0.01) < TS


def test_step_test_arguments_validated():
    f = pfcdob.BalloonFinger()
    for kw, name in [({"amplitude": 0.0}, "amplitude"), ({"amplitude": math.nan}, "amplitude"),
                     ({"duration": -1.0}, "duration"), ({"t_step": 5.0}, "t_step"),
                     ({"settle": -1.0}, "settle")]:
        with pytest.raises(ValueError, match=name):
            step_test(f, **({"amplitude": 0.05} | kw))
    with pytest.raises(ValueError, match="plant"):
        step_test(object(), 0.05)


def test_step_test_csv_roundtrip(tmp_path):
    data = step_test(pfcdob.BalloonFinger(seed=0), 0.05, duration=0.5, t_step=0.1)
    p = tmp_path / "d.csv"
    data.to_csv(p)
    arr = np.genfromtxt(p, delimiter=",", names=True)
    assert arr.dtype.names == ("t", "u", "y", "y_true")
    assert np.array_equal(arr["y"], data.y) and np.array_equal(arr["t"], data.t)


# -- the finger: what a person would read off the step response ------------------------------


def two_point(t, u, y):
    """Smith's method by hand: K from the levels, T = 1.5 (t63 - t28), L = t63 - T."""
    ks = int(np.flatnonzero(np.diff(u))[0]) + 1
    y_smooth = np.convolve(y, np.ones(15) / 15, mode="same")
    y0 = y[:ks].mean()
    y1 = y[-150:].mean()
    frac = (y_smooth - y0) / (y1 - y0)
    after = np.arange(t.size) >= ks
    t28 = t[np.flatnonzero(after & (frac >= 0.283))[0]] - t[ks]
    t63 = t[np.flatnonzero(after & (frac >= 0.632))[0]] - t[ks]
    T = 1.5 * (t63 - t28)
    return (y1 - y0) / (u[-1] - u[0]), T, t63 - T


def test_finger_model_is_what_a_person_reads_off():
    # without the regulator's pressure loop: the default one rings (2 Hz, damping 0.27),
    # and a two-point (28 %/63 %) reading of an underdamped record misreads T by ~35 %
    finger = pfcdob.BalloonFinger(seed=0, reg_freq=0.0)
    data = step_test(finger)  # the default: 0.05 MPa at 0.5 s, 3 s
    r = fit_fopdt(*data)
    K, T, L = two_point(*data)
    assert r.gain == pytest.approx(K, rel=0.03)
    assert r.time_constant == pytest.approx(T, rel=0.15)
    assert abs(r.delay - L) < 0.015
    assert r.r2 > 0.99
    # physically sensible: slower than the regulator, delay beyond the transport delay
    p = finger.params
    assert r.time_constant > p.tau_reg and r.delay > p.transport_delay
    assert r.gain > 0
    # the true noise-free record is kept for analysis
    assert data.y_true is not None and np.all(data.y_true >= 0)


# -- quality checks: synthetic FOPDT data with known truth --------------------------------------
H = TS / 20  # python-control simulation grid: every time and delay below is a multiple of it


def simulate(K, T, L, t, u, *, u_rest=None, t_rest=0.0, noise=0.0, y0=0.0, seed=0):
    """``y(t_k)`` of ``y0 + K e^{-Ls}/(Ts+1)`` driven by the recorded ``u`` (python-control).

    The plant rests at input ``u_rest`` (default ``u[0]``: at rest) until
    ``t[0] - t_rest``, when its input becomes ``u[0]``; so ``u_rest != u[0]``
    starts the record inside a transient. The ZOH model on the fine grid H
    is exact for piecewise-constant inputs that change on the grid.
    """
    u_rest = u[0] if u_rest is None else u_rest
    tau0 = t[0] - t_rest
    n = int(round((t[-1] - tau0) / H)) + 1
    tau = tau0 + np.arange(n) * H
    idx = np.searchsorted(t, tau + 1e-9 * H, side="right") - 1  # sample whose input acts
    v = np.where(idx >= 0, u[np.maximum(idx, 0)], u[0]) - u_rest
    d = int(round(L / H))
    v = np.concatenate([np.zeros(d), v[: n - d]])
    G = control.c2d(control.tf([K], [T, 1.0]), H, "zoh")
    yf = np.asarray(control.forced_response(G, T=tau, U=v).outputs).reshape(-1)
    at = np.round((t - tau0) / H).astype(int)
    y = y0 + K * u_rest + yf[at]
    return y + noise * np.random.default_rng(seed).standard_normal(t.size)


def record(duration, t_step=0.3, du=0.05, u0=0.0):
    t = np.arange(int(round(duration / TS)) + 1) * TS
    return t, np.where(t >= t_step - 1e-12, u0 + du, u0)


def test_simulator_premise_matches_closed_form():
    t, u = record(1.5)
    y = simulate(30.0, 0.3, 0.0214, t, u)
    assert np.max(np.abs(y - pfcdob.FOPDT(30.0, 0.3, 0.0214).step_response(t, 0.05, 0.3))) < 1e-9


def test_response_recursion_equals_brute_force_superposition_and_its_jacobian():
    """The O(n + m) recursion against the direct sum over changes, any sampling."""
    from pfcdob.identify import _changes, _response

    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0.0, 5.0, 3000))
    u = np.repeat(rng.normal(size=60), 50)
    tj, duj = _changes(t, u)
    theta = np.array([3.0, math.log(0.2), 0.037, 0.5, -0.4, 0.6])
    K, T, L, y0, a, lam = 3.0, 0.2, 0.037, 0.5, -0.4, 0.6
    tau = t[None, :] - tj[:, None] - L
    brute = y0 + K * (duj @ np.where(tau > 0, 1.0 - np.exp(-np.maximum(tau, 0.0) / T), 0.0))
    brute += a * np.exp(-np.maximum(t - t[0] - lam * L, 0.0) / T)
    y, J = _response(theta, t, tj, duj, t[0], jac=True)
    assert np.max(np.abs(y - brute)) < 1e-12 * np.max(np.abs(brute))
    for i in range(theta.size):
        dx = 1e-7 * max(1.0, abs(theta[i]))
        hi, lo = theta.copy(), theta.copy()
        hi[i] += dx
        lo[i] -= dx
        num = (_response(hi, t, tj, duj, t[0])[0] - _response(lo, t, tj, duj, t[0])[0]) / (2 * dx)
        assert np.allclose(J[:, i], num, rtol=1e-5, atol=1e-6 * np.max(np.abs(num))), i


def test_non_uniform_sampling_with_dropped_samples():
    t, u = record(2.5)
    y = simulate(30.0, 0.3, 0.0214, t, u, noise=0.01)
    keep = np.random.default_rng(1).uniform(size=t.size) > 0.1  # 10 % of samples lost
    r = fit_fopdt(t[keep], u[keep], y[keep])
    assert r.gain == pytest.approx(30.0, rel=0.02) and abs(r.delay - 0.0214) < TS
    assert r.warnings == []


def test_pulse_is_identified_from_the_whole_input():
    t, _ = record(3.0)
    u = np.where((t >= 0.3 - 1e-12) & (t < 1.1 - 1e-12), 0.05, 0.0)  # up, then back down
    y = simulate(30.0, 0.3, 0.0214, t, u, noise=0.01, y0=0.2)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(30.0, rel=0.02)
    assert r.time_constant == pytest.approx(0.3, rel=0.05)
    assert abs(r.delay - 0.0214) < TS
    assert r.warnings == []
    assert any("changes 2 times" in n for n in r.notes)


def test_staircase_is_identified_from_the_whole_input():
    t, _ = record(6.0)
    u = np.select([t >= 4.0 - 1e-12, t >= 2.2 - 1e-12, t >= 0.4 - 1e-12], [0.01, 0.06, 0.03], 0.0)
    y = simulate(-12.0, 0.25, 0.031, t, u, noise=0.01, y0=1.0)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(-12.0, rel=0.02)
    assert r.time_constant == pytest.approx(0.25, rel=0.05)
    assert abs(r.delay - 0.031) < TS
    assert r.warnings == [] and any("changes 3 times" in n for n in r.notes)


@pytest.mark.parametrize("t_rest", [0.0, 0.01, 0.2])
def test_record_not_starting_at_rest_gets_an_initial_transient(t_rest):
    """The input changed from 0 to 0.02 ``t_rest`` before the record (0: as it started)."""
    K, T, L = 30.0, 0.3, 0.0214
    t, u = record(3.0, t_step=0.5, du=0.03, u0=0.02)
    y = simulate(K, T, L, t, u, u_rest=0.0, t_rest=t_rest, noise=0.01, y0=0.1)
    r = fit_fopdt(t, u, y)
    assert r.gain == pytest.approx(K, rel=0.03)
    assert r.time_constant == pytest.approx(T, rel=0.05)
    assert abs(r.delay - L) < TS
    assert r.offset == pytest.approx(0.1 + K * 0.02, abs=0.02)  # the level it was heading for
    assert r.initial_transient is not None
    assert r.initial_transient["start"] == pytest.approx(max(L - t_rest, 0.0), abs=2 * TS)
    assert r.residual_rms == pytest.approx(0.01, rel=0.1)
    assert len(r.warnings) == 1 and r.warnings[0].startswith("output not at rest before the step")
    # without the transient the same data give a wrong model, and the checks say so
    bad = fit_fopdt(t, u, y, initial_transient=False)
    assert abs(bad.gain / K - 1.0) > 0.1
    assert any(w.startswith("residual RMS") for w in bad.warnings)
    assert any(w.startswith("residuals not white") for w in bad.warnings)
    with pytest.raises(IdentificationError, match="not at rest"):
        fit_fopdt(t, u, y, strict=True)


def test_drifting_sensor_is_not_at_rest():
    t, u = record(3.0, t_step=0.5)
    y = simulate(30.0, 0.3, 0.0214, t, u, noise=0.01) + 0.2 * t  # 0.1 N over the pre-step window
    r = fit_fopdt(t, u, y)
    w = [w for w in r.warnings if w.startswith("output not at rest")]
    assert len(w) == 1 and "drifts 0.0" in w[0]
    assert r.checks["pre_slope"] == pytest.approx(0.2, rel=0.1)  # N/s, the drift added


def test_clipped_output_is_a_finding_and_costs_gain():
    t, u = record(3.0)
    y = simulate(30.0, 0.3, 0.0214, t, u, noise=0.01)
    assert np.sum(y > 1.0) > 500  # premise: the true response goes well past the clip
    r = fit_fopdt(t, u, np.minimum(y, 1.0))
    assert r.gain < 0.8 * 30.0 and r.r2 > 0.99  # a wrong model with a good-looking R^2 ...
    w = [w for w in r.warnings if w.startswith("output clipped?")]
    assert len(w) == 1 and "maximum 1 " in w[0]  # ... is reported
    with pytest.raises(IdentificationError, match="clipped"):
        r.check(strict=True)
    # the same at the minimum, for a negative gain, on quantised data
    q = 0.005
    yq = np.round(np.maximum(simulate(-30.0, 0.3, 0.0214, t, u, noise=0.01, y0=0.5), -0.5) / q) * q
    r = fit_fopdt(t, u, yq)
    assert any(w.startswith("output clipped? y sits at its minimum -0.5") for w in r.warnings)


def test_quantised_noisy_output_is_not_taken_for_clipping():
    t, u = record(3.0)
    q = 20.0 / 4096.0  # the virtual finger's ADC step, noise 2 quanta
    for seed in range(5):
        y = np.round(simulate(30.0, 0.3, 0.0214, t, u, noise=0.01, seed=seed) / q) * q
        assert fit_fopdt(t, u, y).warnings == []


def test_known_limits_of_input_and_output():
    t, u = record(3.0)
    y = simulate(30.0, 0.3, 0.0214, t, u, noise=0.01)
    assert fit_fopdt(t, u, y, u_limits=(0.0, 0.05), y_limits=(-1.0, 2.0)).warnings == []
    r = fit_fopdt(t, u, y, u_limits=(None, 0.04))
    assert len(r.warnings) == 1
    assert r.warnings[0].startswith("input beyond the actuator's upper limit 0.04: u reaches 0.05")
    r = fit_fopdt(t, u, y, y_limits=(None, 1.4))
    assert len(r.warnings) == 1 and r.warnings[0].startswith("output at or beyond its upper limit")
    for bad in [(1.0, 0.0), (0.0,), "ab", (None, math.nan), ("x", 1.0)]:
        with pytest.raises(ValueError, match="u_limits"):
            fit_fopdt(t, u, y, u_limits=bad)


def test_short_record_is_a_finding():
    t, u = record(0.3 + 0.25, du=0.05)  # ends 0.25 s after the step; T = 0.5 s
    y = simulate(30.0, 0.5, 0.0214, t, u, noise=0.01)
    r = fit_fopdt(t, u, y)
    w = [w for w in r.warnings if w.startswith("record too short")]
    assert len(w) == 1 and "ends 0.25 s after the step" in w[0]
    assert r.checks["settle_needed"] == pytest.approx(4 * r.time_constant + r.delay)
    # long enough: no finding
    t, u = record(0.3 + 2.3, du=0.05)
    assert fit_fopdt(t, u, simulate(30.0, 0.5, 0.0214, t, u, noise=0.01)).warnings == []


def test_small_step_for_the_noise_is_a_finding():
    t, u = record(3.0, du=0.005)  # 0.15 N response in 0.01 N noise
    y = simulate(30.0, 0.3, 0.0214, t, u, noise=0.01)
    r = fit_fopdt(t, u, y)
    assert [w.split(":")[0] for w in r.warnings] == ["step too small for the noise"]
    assert r.checks["snr"] == pytest.approx(15.0, rel=0.1)


def test_short_pre_step_window_cannot_be_checked():
    t, u = record(2.0, t_step=5 * TS)
    r = fit_fopdt(t, u, simulate(30.0, 0.3, 0.0214, t, u, noise=0.01))
    assert len(r.warnings) == 1 and r.warnings[0].startswith("only 5 samples before")


def test_findings_in_dict_summary_and_strict_api():
    t, u = record(0.55)
    y = simulate(30.0, 0.5, 0.0214, t, u, noise=0.01)
    r = fit_fopdt(t, u, y)
    assert not r.ok
    d = json.loads(json.dumps(r.to_dict()))
    assert d["warnings"] == r.warnings and d["notes"] == []
    assert d["checks"]["noise"] == pytest.approx(0.01, rel=0.15)
    assert "warning: record too short" in r.summary()
    assert r.check(strict=False) == r.warnings
    with pytest.raises(IdentificationError, match=r"not trustworthy \(1 finding\): record too"):
        r.check()
    with pytest.raises(IdentificationError, match="record too short"):
        identify_fopdt(t, u, y, strict=True)
    with pytest.raises(ValueError, match="initial_transient"):
        fit_fopdt(t, u, y, initial_transient="yes")


# -- quality checks on the virtual finger ------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_finger_default_step_test_passes_every_check(seed):
    finger = pfcdob.BalloonFinger(seed=seed)
    r = fit_fopdt(*step_test(finger, 0.05), u_limits=(finger.u_min, finger.u_max))
    assert r.warnings == [], r.warnings
    assert r.checks["snr"] > 100
    # the calibrated finger is not exactly first order (the regulator's pressure loop): its
    # residual RMS is a few times the noise, but the part the model misses is small
    assert r.checks["residual_excess"] < 0.02 * r.gain * 0.05


def test_finger_not_at_rest_gives_the_at_rest_gain_or_refuses():
    """u = 0.02 MPa for 0.5 s, then 0.04, the finger starting from u = 0 (not settled)."""
    finger = pfcdob.BalloonFinger(seed=3)
    rest = fit_fopdt(*step_test(finger, 0.02, u0=0.02, t_step=0.5, settle=5.0))
    assert rest.warnings == []
    data = step_test(finger, 0.02, u0=0.02, t_step=0.5)
    assert data.y[250] - data.y[0] > 0.3  # premise: the output moves before the step
    r = fit_fopdt(*data)
    assert r.gain == pytest.approx(rest.gain, rel=0.10)
    assert r.initial_transient is not None
    assert r.warnings and r.warnings[0].startswith("output not at rest")
    with pytest.raises(IdentificationError, match="not at rest"):
        fit_fopdt(*data, strict=True)


def test_finger_step_beyond_the_regulator_range_is_a_finding():
    finger = pfcdob.BalloonFinger()
    r = fit_fopdt(*step_test(finger, 5.0), u_limits=(finger.u_min, finger.u_max))
    assert r.gain < 2.0  # premise: the model is useless (the regulator clipped u at p0)
    assert any(w.startswith("input beyond the actuator's upper limit") for w in r.warnings)


def _reread(y, fraction, rng):
    """``y`` as a late loop reads a sample-and-hold input: a ``fraction`` of its samples
    repeat the one before (the loop read the input again within one of its periods)."""
    again = rng.random(y.size) < fraction
    again[0] = False
    src = np.arange(y.size)
    for i in np.flatnonzero(again):
        src[i] = src[i - 1]
    return y[src]


# The noise level's error: a MAD-based scale of n Gaussian differences has a relative
# standard error of about 1.17 / sqrt(n) (its efficiency is 37 %), the first differences
# of independent samples are correlated by -1/2 between neighbours (x ~1.2), and the
# lattice fit of a quantised record is no worse (measured 0.02-0.05 over 200 seeds for
# the records below). With ~1000 non-zero differences that is ~0.045; 0.15 is over three
# standard errors. The estimate that counted the repeats' zeros gave 0.51-0.74: outside.
NOISE_REL = 0.15


@pytest.mark.parametrize("quantum", [0.0, 0.002, 0.0049, 0.01, 0.02])
@pytest.mark.parametrize("fraction", [0.0, 0.3, 0.5])
def test_noise_level_is_the_sensors_when_samples_are_read_twice(quantum, fraction):
    """Repeated samples (a busy PC reading a DAQ twice) and the quantiser's own zero
    differences leave the noise level at the sensor's."""
    rng = np.random.default_rng(7)
    sigma = 0.01
    x = 0.37 + sigma * rng.standard_normal(1500)
    if quantum:
        x = np.round(x / quantum) * quantum
    y = _reread(x, fraction, rng)
    assert np.mean(np.diff(y) == 0.0) >= fraction * 0.9  # premise: the repeats are there
    assert _noise_sigma(y) == pytest.approx(sigma, rel=NOISE_REL)


@pytest.mark.parametrize("fraction", [0.0, 0.3])
def test_a_record_read_twice_at_rest_is_at_rest(fraction):
    """The step test beside a busy PC: a quantised record at rest before its step, with
    samples read twice, is at rest, and its noise level is the sensor's."""
    rng = np.random.default_rng(11)
    K, T, L, sigma, q = 52.8, 0.385, 0.068, 0.01, 0.0049
    t, u = record(4.0, t_step=1.0, du=0.04)
    y = simulate(K, T, L, t, u, noise=sigma, y0=0.5, seed=3)
    y = _reread(np.round(y / q) * q, fraction, rng)
    r = fit_fopdt(t, u, y)
    assert not any(w.startswith("output not at rest") for w in r.warnings), r.warnings
    assert r.checks["noise"] == pytest.approx(sigma, rel=NOISE_REL)
    assert r.gain == pytest.approx(K, rel=0.03)
