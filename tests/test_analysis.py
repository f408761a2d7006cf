"""Loop analysis (pfcdob.analysis): to_lti against step(), margins against hand and
python-control, the closed loop against simulate(), a known-unstable design."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

import pfcdob
from pfcdob.analysis import loop, to_lti

TS = 0.002
FINGER_MODEL = pfcdob.FOPDT(52.8, 0.385, 0.068)
SYS2 = control.tf([30.0], [0.15, 1.0]) * control.tf([1.0], [0.01, 1.0])


@pytest.mark.parametrize("make", [
    lambda: pfcdob.PFC(FINGER_MODEL, TS, 0.1),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, dob=False),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, cutoff_hz=3.0),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.05, cutoff_hz=9.549, error_degree=1),
    lambda: pfcdob.PFCDOB(SYS2, TS, 0.1, delay=0.02, cutoff_hz=9.549),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, n_basis=2, dob=False),
    lambda: pfcdob.DisturbanceObserver(FINGER_MODEL, TS, 9.549),
], ids=["pfc", "pfcdob-off", "pfcdob", "error-degree-1", "second-order", "two-basis", "dob"])
def test_to_lti_is_step_on_random_inputs(make):
    ctl = make()
    K = ctl.to_lti()
    assert K.isdtime(strict=True) and K.dt == TS and (K.ninputs, K.noutputs) == (2, 1)
    rng = np.random.default_rng(1)
    n = 800
    a, y = rng.normal(2.0, 0.3, n), rng.normal(1.0, 0.5, n)
    ctl.reset()
    u = np.array([ctl.step(ai, yi) for ai, yi in zip(a, y, strict=True)])
    lti = np.squeeze(control.forced_response(K, np.arange(n) * TS, np.vstack([a, y])).outputs)
    np.testing.assert_allclose(lti, u, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(u))))


def _pi(kc: float, ti: float, ts: float) -> control.StateSpace:
    """``kc (1 + 1/(ti s)) (r - y)``, Tustin, one integrator state for both inputs."""
    c = control.ss(control.c2d(control.tf([kc * ti, kc], [ti, 0.0]), ts, "tustin"))
    return control.ss(c.A, np.hstack([c.B, -c.B]), c.C, np.hstack([c.D, -c.D]), ts)


def test_margins_of_a_textbook_fopdt_and_pi_loop_by_hand():
    """K = T = 1, L = 0.1 s, Kc = 2, Ti = T: L(s) = 2 e^{-0.1 s}/s, so the crossover is
    2 rad/s, PM = 90 deg - 0.2 rad, the phase crossover pi/(2 L) and GM = pi/(2 L Kc)."""
    res = loop(_pi(2.0, 1.0, 0.001), pfcdob.FOPDT(1.0, 1.0, 0.1))
    pm = 90.0 - math.degrees(0.2)
    assert res.stable
    assert res.phase_margin_deg == pytest.approx(pm, rel=0.002)
    assert res.crossover_hz == pytest.approx(2.0 / (2 * math.pi), rel=0.002)
    assert res.gain_margin_db == pytest.approx(20 * math.log10(math.pi / 0.4), abs=0.1)
    assert res.delay_margin_ms == pytest.approx(1e3 * math.radians(pm) / 2.0, rel=0.003)
    assert res.mt == pytest.approx(1.0, abs=0.01)  # no resonance: Ms small, Mt at DC
    assert 1.0 < res.ms < 1.3


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")
@pytest.mark.parametrize("kc", [2.0, 8.0])
def test_margins_agree_with_python_control_on_a_short_delay(kc):
    """A PI loop with 5 samples of dead time, where python-control's margins are reliable
    (on PFC's loop it reads a phase crossing at w = 0 from the integrator the internal
    model forms at z = 1, and finds no gain crossover)."""
    res = loop(_pi(kc, 1.0, TS), pfcdob.FOPDT(1.0, 1.0, 0.01))
    gm, pm, _, _, wp, _ = control.stability_margins(res.L)
    assert res.phase_margin_deg == pytest.approx(pm, abs=0.01)
    assert 2 * math.pi * res.crossover_hz == pytest.approx(wp, rel=1e-4)
    assert res.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=0.05)


def test_the_closed_loop_is_simulate_on_the_same_plant():
    ctl = pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, cutoff_hz=3.0)
    res = loop(ctl, FINGER_MODEL)
    sim = pfcdob.simulate(ctl, pfcdob.LTIPlant(FINGER_MODEL, TS), pfcdob.Step(2.0), 2.0)
    r = np.full(len(sim.t), 2.0)
    y = np.squeeze(control.forced_response(res.closed, sim.t, r).outputs)
    np.testing.assert_allclose(y, sim.y, atol=1e-9)


def test_a_known_unstable_design_is_unstable_and_diverges():
    """The model misses the plant's 68 ms dead time; T_CLRT 0.02 s, no DOB."""
    ctl = pfcdob.PFCDOB(pfcdob.FOPDT(52.8, 0.385, 0.0), TS, 0.02, dob=False)
    res = loop(ctl, FINGER_MODEL)
    assert not res.stable
    sim = pfcdob.simulate(ctl, pfcdob.LTIPlant(FINGER_MODEL, TS), pfcdob.Step(1.0), 3.0)
    assert np.max(np.abs(sim.y[-250:])) > 10 * np.max(np.abs(sim.y[:250]))  # it grows
    good = loop(pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, dob=False), FINGER_MODEL)
    assert good.stable and good.ms < 2.0 and good.to_dict()["stable"] is True


def test_bad_arguments():
    with pytest.raises(TypeError, match="to_lti takes"):
        to_lti(object())
    with pytest.raises(TypeError, match="plant_model"):
        loop(pfcdob.PFC(FINGER_MODEL, TS, 0.1), "plant")
    with pytest.raises(ValueError, match="inputs \\(r, y\\)"):
        loop(control.ss(control.tf([1.0], [1.0, 0.5], TS)), FINGER_MODEL)


def test_cli_analyze_writes_the_contract_and_flags_an_oscillating_design(tmp_path, capsys):
    from pfcdob.cli import main
    from pfcdob.metrics import oscillation
    from pfcdob.modelio import save_model

    bad = pfcdob.FOPDT(52.8, 0.385, 0.0)  # misses the finger's dead time
    save_model(tmp_path / "m.toml", bad)
    out = tmp_path / "a"
    assert main(["analyze", "--model", str(tmp_path / "m.toml"), "--tclrt", "0.02",
                 "--plant", "virtual", "--force", "1,2", "--out", str(out)]) == 0
    import json

    doc = json.loads((out / "analysis.json").read_text())
    assert set(doc["designs"]) == {"pfc", "pfc_dob"}
    for per in doc["designs"].values():
        assert set(per) == {"1", "2"}
        for d in per.values():
            assert set(d) >= {"stable", "gain_margin_db", "phase_margin_deg",
                              "delay_margin_ms", "disk_margin", "ms", "mt", "bandwidth_hz"}
    pfc = doc["designs"]["pfc"]["2"]
    assert (not pfc["stable"]) or pfc["ms"] > 2.5  # the analysis says: do not run this
    # and the simulation agrees: PFC alone with this model oscillates on the finger
    finger = pfcdob.BalloonFinger(seed=0)
    res = pfcdob.simulate(pfcdob.PFCDOB(bad, TS, 0.02, dob=False, u_min=finger.u_min,
                                        u_max=finger.u_max), finger, pfcdob.Step(2.0), 4.0)
    assert oscillation(res.t, res.r, res.y).oscillatory
    page = (out / "analysis.html").read_text()
    assert "id='margins'" in page and page.count("data:image/png;base64,") == 2
    assert "id='fig-pfc'" in page and "id='fig-pfc_dob'" in page
    assert "stable" in capsys.readouterr().out
    assert main(["analyze", "--model", str(tmp_path / "m.toml"), "--out", str(out)]) == 2


@pytest.mark.parametrize("make", [
    lambda: pfcdob.PFC(FINGER_MODEL, TS, 0.1, coincidence=(10, 30)),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, cutoff_hz=3.0),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.05, cutoff_hz=9.549, error_degree=1),
    lambda: pfcdob.PFCDOB(SYS2, TS, 0.1, delay=0.02, cutoff_hz=9.549),
    lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, n_basis=2, dob=False),
], ids=["pfc-two-points", "pfcdob", "error-degree-1", "second-order", "two-basis"])
def test_preview_to_lti_is_step_with_the_previewed_setpoint(make):
    """The input is r(k+H-1); step() gets preview=r[k:k+H]. The reference is zero
    for the first H-1 samples (the zero initial state of the delay line)."""
    ctl = make()
    H = ctl.preview_horizon
    K = ctl.to_lti(preview=True)
    assert K.dt == TS and (K.ninputs, K.noutputs) == (2, 1)
    rng = np.random.default_rng(2)
    n = 800
    r = np.concatenate([np.zeros(H - 1), rng.normal(2.0, 0.3, n + 1)])
    y = rng.normal(1.0, 0.5, n)
    ctl.reset()
    u = np.array([ctl.step(r[k], y[k], preview=r[k:k + H]) for k in range(n)])
    ahead = r[H - 1:H - 1 + n]
    lti = np.squeeze(control.forced_response(K, np.arange(n) * TS, np.vstack([ahead, y])).outputs)
    np.testing.assert_allclose(lti, u, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(u))))
    # the preview is on the setpoint path only: the y path is the held controller's
    held = ctl.to_lti()
    w = np.logspace(-1, 3, 50)
    np.testing.assert_allclose(K[0, 1](np.exp(1j * w * TS)), held[0, 1](np.exp(1j * w * TS)),
                               rtol=1e-9, atol=1e-12)


def test_preview_is_refused_for_the_observer():
    with pytest.raises(TypeError, match="no previewed setpoint"):
        to_lti(pfcdob.DisturbanceObserver(FINGER_MODEL, TS, 9.549), preview=True)


@pytest.mark.parametrize("force", [1.0, 3.0])
def test_the_observers_inner_loop_is_q_delta(force):
    """F_u z^-1 + F_y P equals Q_d Delta from pfcdob.robustness.q_delta (the |Q_d Delta|
    rule's own formula on the plant's response), on the finger's model at a force."""
    from pfcdob.robustness import discrete_response, q_delta

    plant = pfcdob.BalloonFinger(seed=0, ts=TS).linearize(force)
    ctl = pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, cutoff_hz=2.0)
    res = loop(ctl, plant)
    f = np.geomspace(0.05, 200.0, 60)
    ours = np.abs(np.squeeze(res.inner(np.exp(2j * np.pi * f * TS))))
    rule = q_delta(discrete_response(plant.rounded(TS), TS, f), FINGER_MODEL.rounded(TS), TS,
                   f, 2.0)
    np.testing.assert_allclose(ours, rule, rtol=1e-7, atol=1e-10)
    assert res.q_delta_peak == pytest.approx(np.max(rule), rel=0.02)
    assert loop(pfcdob.PFC(FINGER_MODEL, TS, 0.1), plant).inner is None


def test_margins_from_a_measured_response_agree_with_the_model():
    """loop_measured on the response of a model (a dense grid) gives loop()'s numbers;
    a band that misses the crossover gives no phase margin rather than a wrong one."""
    from pfcdob.analysis import loop_measured
    from pfcdob.robustness import discrete_response

    plant = pfcdob.BalloonFinger(seed=0, ts=TS).linearize(2.0)
    for ctl in (pfcdob.PFC(FINGER_MODEL, TS, 0.1), pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1,
                                                                 cutoff_hz=2.0)):
        f = np.geomspace(0.02, 200.0, 600)
        got = loop_measured(ctl, f, discrete_response(plant.rounded(TS), TS, f))
        ref = loop(ctl, plant)
        assert got.stable is None and got.to_dict()["stable"] is None
        for k in ("gain_margin_db", "phase_margin_deg", "crossover_hz", "delay_margin_ms",
                  "disk_margin", "ms", "mt", "q_delta_peak"):
            a, b = getattr(got, k), getattr(ref, k)
            if b is None:
                assert a is None, k
            else:
                assert a == pytest.approx(b, rel=5e-3), k
        high = np.geomspace(5.0, 200.0, 50)  # above the crossover
        part = loop_measured(ctl, high, discrete_response(plant.rounded(TS), TS, high))
        assert part.phase_margin_deg is None and part.crossover_hz is None
    with pytest.raises(ValueError, match="increasing"):
        loop_measured(ctl, [2.0, 1.0, 3.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        loop_measured(ctl, [1.0, 2.0, 3.0], [1.0, np.nan, 1.0])


def test_cli_analyze_a_measured_response(tmp_path, capsys):
    import csv
    import json

    from pfcdob.analysis import loop_measured
    from pfcdob.cli import main
    from pfcdob.modelio import save_model
    from pfcdob.robustness import discrete_response

    f = np.geomspace(0.1, 100.0, 60)
    finger = pfcdob.BalloonFinger(seed=0, ts=TS)
    with open(tmp_path / "frf.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["force", "freq_hz", "re", "im"])
        for force in (1.0, 2.0):
            g = discrete_response(finger.linearize(force).rounded(TS), TS, f)
            for fr, v in zip(f, g, strict=True):
                w.writerow([force, repr(float(fr)), repr(float(v.real)), repr(float(v.imag))])
    save_model(tmp_path / "m.toml", FINGER_MODEL)
    out = tmp_path / "a"
    assert main(["analyze", "--model", str(tmp_path / "m.toml"), "--tclrt", "0.1",
                 "--cutoff-hz", "2", "--plant-frf", str(tmp_path / "frf.csv"), "--out",
                 str(out)]) == 0
    doc = json.loads((out / "analysis.json").read_text())
    assert set(doc["designs"]["pfc_dob"]) == {"1", "2"}
    d = doc["designs"]["pfc_dob"]["2"]
    assert d["stable"] is None and d["bandwidth_hz"] is None
    g2 = discrete_response(finger.linearize(2.0).rounded(TS), TS, f)
    ref = loop_measured(pfcdob.PFCDOB(FINGER_MODEL.rounded(TS), TS, 0.1, cutoff_hz=2.0), f, g2)
    assert d["ms"] == pytest.approx(ref.ms, rel=1e-12)
    assert "n/a" in capsys.readouterr().out


# -- the responses by factors (issue: analysis fast on a busy PC) ---------------------------
CONTROLLERS = {
    "pfc": lambda: pfcdob.PFC(FINGER_MODEL, TS, 0.1),
    "pfcdob": lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1),
    "error-degree-1": lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.05, cutoff_hz=9.549,
                                            error_degree=1),
    "second-order": lambda: pfcdob.PFCDOB(SYS2, TS, 0.1, delay=0.02, cutoff_hz=9.549),
    "two-basis": lambda: pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, n_basis=2, dob=False),
    # no dead time: the observer's u(k-1) enters d^ directly (its feedthrough is not zero)
    "no-delay": lambda: pfcdob.PFCDOB(pfcdob.FOPDT(52.8, 0.385, 0.0), TS, 0.1),
}
#: the nominal plant of a controller that is not designed on FINGER_MODEL
PLANTS = {"second-order": SYS2, "no-delay": pfcdob.FOPDT(52.8, 0.385, 0.0)}


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_the_factor_responses_equal_the_lti_objects(name):
    """K_r, K_y by factors against the controller's own StateSpace (to_lti) evaluated by
    python-control, 1e-9 relative: both evaluate the same rational function in double
    precision; python-control's solve of a ~50-state (zI - A) per frequency loses up to
    cond(zI - A) eps, about 1e-12 here, and near a zero of K the relative error of either
    grows as the value shrinks, hence the floor of 1e-9 of the largest value. Near the
    controller's pole at z = 1 (the PFC's integral action) evaluating either form loses
    about eps / |z - 1| relative (a difference of nearly equal terms divided by it):
    1e-12 / |z - 1| allows for it (8e-9 at 0.01 Hz)."""
    from pfcdob.analysis import controller_response

    ctl = CONTROLLERS[name]()
    f = np.geomspace(0.01, 249.0, 60)
    z = np.exp(2j * np.pi * f * TS)
    Kr, Ky = controller_response(ctl, z)
    K = to_lti(ctl)
    rtol = 1e-9 + 1e-12 / np.abs(z - 1.0)
    for got, sub in ((Kr, K[0, 0]), (Ky, K[0, 1])):
        want = np.squeeze(sub(z))
        assert np.all(np.abs(got - want) <= rtol * np.abs(want) + 1e-9 * np.max(np.abs(want)))


@pytest.mark.parametrize("plant", [FINGER_MODEL, pfcdob.FOPDT(40.0, 0.3, 0.05),
                                   SYS2 * control.tf([1.0], [0.02, 1.0]),
                                   control.c2d(control.ss(SYS2), TS)],
                         ids=["fopdt", "fopdt-2", "tf-3rd", "ss-discrete"])
def test_the_loop_response_equals_the_lti_objects(plant):
    """L, S = 1/(1+L), T = L/(1+L) and the inner loop by factors against the LTI objects,
    1e-9 relative (as above). S and T: a relative error e in L is one of e |T| in S and
    e |S| in T, and Mt, Ms <= 2.5 on these four plants, within the bound's margin. The
    inner loop ``F_u z^-1 + F_y P`` is a sum of terms of size up to ``|F_u|`` (about 1)
    that cancel on the nominal plant: compared to 1e-9 of that size, not of itself."""
    from pfcdob.analysis import _dob_response

    ctl = pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1, cutoff_hz=3.0)
    res = loop(ctl, plant)
    f = np.geomspace(0.1, 249.0, 50)
    fr = res.response(f)
    z = np.exp(2j * np.pi * f * TS)
    size = np.max(np.abs(_dob_response(ctl.dob, z)[0]))
    fr["S"], fr["T"] = 1.0 / (1.0 + fr["L"]), fr["L"] / (1.0 + fr["L"])
    for key, obj, scale in (("L", res.L, None), ("inner", res.inner, size), ("S", res.S, None),
                            ("T", res.T, None)):
        want = np.squeeze(obj(z))
        floor = 1e-9 * (np.max(np.abs(want)) if scale is None else scale)
        np.testing.assert_allclose(fr[key], want, rtol=1e-9, atol=floor, err_msg=key)


def _stable_with(ctl, plant_model, gain: float = 1.0, extra_delay: int = 0) -> bool:
    """Brute force: the closed loop's poles with the plant's gain scaled / delayed."""
    from pfcdob.analysis import _closed_loop, _plant_lti

    P = _plant_lti(plant_model, TS) * gain
    if extra_delay:
        P = P * control.tf([1.0], [1.0] + [0.0] * extra_delay, TS)
    A, _, _ = _closed_loop(to_lti(ctl), control.ss(P))
    return bool(np.max(np.abs(np.linalg.eigvals(A))) < 1.0)


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_the_loops_own_realization_is_the_controller(name):
    """``loop`` realizes the controller from plain arrays as it computes (the observer fed
    ``u(k-1)``, one more state), not through python-control. Against the controller itself:
    the realization stepped on 800 random samples is ``ctl.step`` to 1e-9 of max |u| (as
    test_to_lti_is_step_on_random_inputs: a stable recursion of about 80 states in double
    precision, each sample a few hundred operations, rounding about 1e-13 relative). And
    the same stability verdict as the closed loop with ``to_lti`` while the plant's gain is
    scaled through the stability boundary and past it."""
    from pfcdob.analysis import _controller_matrices

    ctl = CONTROLLERS[name]()
    S = _controller_matrices(ctl)
    rng = np.random.default_rng(2)
    r, y = rng.normal(2.0, 0.3, 800), rng.normal(1.0, 0.5, 800)
    ctl.reset()
    want = np.array([ctl.step(ri, yi) for ri, yi in zip(r, y, strict=True)])
    x, got = np.zeros(S.nstates), np.empty(800)
    for k in range(800):
        v = np.array([r[k], y[k]])
        got[k] = S.C[0] @ x + S.D[0] @ v
        x = S.A @ x + S.B @ v
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(want))))
    plant = PLANTS.get(name, FINGER_MODEL)  # the nominal plant
    verdicts = []
    for gain in (0.2, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0, 100.0, 300.0):
        p = plant * gain if name == "second-order" else pfcdob.FOPDT(
            plant.gain * gain, plant.time_constant, plant.delay)
        verdicts.append(loop(ctl, p).stable)
        assert verdicts[-1] == _stable_with(ctl, plant, gain), gain
    assert set(verdicts) == {True, False}, verdicts  # the scan crosses the boundary


@pytest.mark.parametrize("name", ["pfc", "pfcdob", "second-order"])
def test_margins_agree_with_brute_force_pole_scans(name):
    """The gain margin is where scaling the loop gain moves a closed-loop pole onto the
    unit circle (bisection to 1e-4 in gain, 0.001 dB), within 0.1 dB; the delay margin
    lies between the last stable and the first unstable whole-sample extra dead time."""
    ctl = CONTROLLERS[name]()
    plant = SYS2 if name == "second-order" else FINGER_MODEL  # the nominal plant
    res = loop(ctl, plant)
    assert res.stable and _stable_with(ctl, plant)
    lo, hi = 1.0, 1.0
    while _stable_with(ctl, plant, hi):
        lo, hi = hi, hi * 1.5
        assert hi < 1e3
    while hi - lo > 1e-4 * lo:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _stable_with(ctl, plant, mid) else (lo, mid)
    assert res.gain_margin_db == pytest.approx(20 * math.log10(lo), abs=0.1)
    n = 0
    while _stable_with(ctl, plant, 1.0, n + 1):
        n += 1
        assert n < 500
    assert n * TS * 1e3 <= res.delay_margin_ms <= (n + 1) * TS * 1e3 + 1e-9


def test_a_scheduled_controller_is_analysed_at_an_operating_point():
    """A scheduled controller's loop depends on the operating force: ``loop`` refuses it,
    as ``to_lti`` does, and ``ctl.at(force)`` is analysed (it gave the nominal design's
    margins, silently, before)."""
    from pfcdob.analysis import loop_measured

    mm = pfcdob.ModelMap([1.0, 3.0], [FINGER_MODEL, pfcdob.FOPDT(30.0, 0.25, 0.068)])
    ctl = pfcdob.PFCDOB(mm, TS, 0.1)
    with pytest.raises(ValueError, match="linear only at an operating point"):
        loop(ctl, FINGER_MODEL)
    with pytest.raises(ValueError, match="linear only at an operating point"):
        loop_measured(ctl, [1.0, 2.0, 3.0], [1.0, 1.0, 1.0])
    at3 = loop(ctl.at(3.0), pfcdob.FOPDT(30.0, 0.25, 0.068))
    direct = loop(pfcdob.PFCDOB(pfcdob.FOPDT(30.0, 0.25, 0.068), TS, 0.1),
                  pfcdob.FOPDT(30.0, 0.25, 0.068))
    assert at3.ms == pytest.approx(direct.ms, rel=1e-9)


def test_to_lti_names_its_signals():
    ctl = pfcdob.PFCDOB(FINGER_MODEL, TS, 0.1)
    s = to_lti(ctl)
    assert (s.input_labels, s.output_labels) == (["r", "y"], ["u"])
    assert to_lti(ctl.pfc).input_labels == ["r", "y"]
    assert to_lti(ctl, preview=True).input_labels == [f"r[k+{ctl.preview_horizon - 1}]", "y"]
    d = to_lti(ctl.dob)
    assert (d.input_labels, d.output_labels) == (["u_prev", "y"], ["d_hat"])
