"""Batch engine vs the single-loop objects (the truth): traces and metrics agree."""

import math
from dataclasses import replace

import numpy as np
import pytest

import pfcdob
from pfcdob import _finger_kernel as finger_kernel
from pfcdob import _kernels as kernels
from pfcdob import batch
from pfcdob.metrics import prediction_error, step_metrics, tracking_metrics

MODEL = pfcdob.FOPDT(36.0, 0.3, 0.02)


def _scenarios(n=4, spread=0.2):
    # odd scenarios with tendon stiction (its stick/slip switching must agree too), the
    # third with the regulator's flow limit (a block mixing limited and unlimited fingers)
    params = [pfcdob.FingerParams().sample(i, spread) for i in range(n)]
    params = [replace(p, stiction_force=2.0 * p.friction_force) if i % 2 else p
              for i, p in enumerate(params)]
    if n > 2:
        params[2] = replace(params[2], reg_slew=1.0)
    fingers = [pfcdob.BalloonFinger(p, seed=100 + i) for i, p in enumerate(params)]
    ctls = []
    for i, f in enumerate(fingers):
        m = pfcdob.FOPDT(MODEL.gain * (1 + 0.05 * i), MODEL.time_constant, 0.002 * (9 + i))
        ctls.append(pfcdob.PFCDOB(m, 0.002, 0.08 + 0.02 * i, dob=i % 2 == 0,
                                  u_min=f.u_min, u_max=f.u_max))
    return ctls, fingers


@pytest.mark.parametrize("reference", [pfcdob.Step(2.0, t0=0.1), pfcdob.Sinusoid(2.0, 1.0, 1.0)])
def test_traces_agree_with_simulate(reference):
    ctls, fingers = _scenarios()
    res = batch.run_batch(ctls, fingers, reference, 1.5, record=True, chunk=3)
    for i, (c, f) in enumerate(zip(ctls, fingers, strict=True)):
        r = pfcdob.simulate(c, f, reference, 1.5)
        np.testing.assert_allclose(res.y[i], r.y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.u[i], r.u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.d_hat[i], r.d_hat, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.prediction[i], r.prediction, rtol=0, atol=1e-12)


def test_metrics_agree_with_metrics_module():
    ctls, fingers = _scenarios()
    ref = pfcdob.Step(2.0, t0=0.1)
    res = batch.run_batch(ctls, fingers, ref, 2.0, track_start=1.0, parallel=False)
    for i, (c, f) in enumerate(zip(ctls, fingers, strict=True)):
        r = pfcdob.simulate(c, f, ref, 2.0)
        want = step_metrics(r.t, r.r, r.y, start="setpoint")  # the batch engine: streaming
        want.update(tracking_metrics(r.t, r.r, r.y, skip=1.0))
        want["prediction_rms_error"] = prediction_error(r.y, r.prediction)["rms_error"]
        for k, v in want.items():
            got = res.column(k)[i]
            if math.isnan(v):
                assert math.isnan(got), k
            else:
                assert got == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_step_window_and_pfc_only_from_dob_params():
    """Metrics over a step window; PFC alone = the PFC+DOB parameters with the DOB flag off."""
    f = pfcdob.BalloonFinger(seed=3)
    model = pfcdob.FOPDT(39.0, 0.34, 0.142)  # about the finger's own (a run that settles)
    both = pfcdob.PFCDOB(model, 0.002, 0.1, u_min=f.u_min, u_max=f.u_max)
    alone = pfcdob.PFCDOB(model, 0.002, 0.1, dob=False, u_min=f.u_min, u_max=f.u_max)
    S, P = batch.controller_vectors(both)
    P[kernels.C_USE_DOB] = 0.0
    r = pfcdob.simulate(alone, f, pfcdob.Step(2.0), 3.0)
    fp = finger_kernel.finger_params(f.params)[None, :]
    Z = batch.draw_noise([3], r.t.size + 1)
    ref = np.full(r.t.size, 2.0)
    win = batch.metric_windows(ref, 0.002, 2.6, 0.0, None)
    out, tr = batch.run_vectors(S[None, :], P[None, :], fp, np.zeros(1), Z, ref, win, record=True)
    np.testing.assert_allclose(tr[0][0], r.y, rtol=0, atol=1e-12)
    k1 = 1300
    want = step_metrics(r.t[:k1], r.r[:k1], r.y[:k1], start="setpoint")
    got = dict(zip(batch.METRICS, out[0], strict=True))
    for k in ("settling_time", "overshoot_pct", "iae", "steady_state_error", "rise_time"):
        assert math.isfinite(want[k])
        assert got[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), k


def test_serial_and_parallel_identical_and_deterministic():
    ctls, fingers = _scenarios(6)
    a = batch.run_batch(ctls, fingers, 2.0, 1.0, parallel=True)
    b = batch.run_batch(ctls, fingers, 2.0, 1.0, parallel=False, chunk=4)
    np.testing.assert_array_equal(a.metrics, b.metrics)
    assert a.scenario_steps_per_second > 0


def test_unstable_and_oscillating_flags():
    f = pfcdob.BalloonFinger(seed=0)
    lim = {"u_min": f.u_min, "u_max": f.u_max}
    good = pfcdob.PFCDOB(MODEL, 0.002, 0.1, dob=False, **lim)
    # a model with far too small a gain and a fast T_CLRT: a large limit cycle
    wild = pfcdob.PFCDOB(pfcdob.FOPDT(3.0, 0.3, 0.0), 0.002, 0.01, dob=False, **lim)
    res = batch.run_batch([good, wild], f, pfcdob.Step(2.0), 3.0)
    unstable, osc = res.column("unstable"), res.column("oscillating")
    assert unstable[0] == 0 and osc[0] == 0
    assert unstable[1] == 1 or osc[1] == 1
    assert res.column("final_max_error")[1] > 0.05 * 2.0


def test_bad_input():
    f = pfcdob.BalloonFinger(seed=0)
    c = pfcdob.PFCDOB(MODEL, 0.002, 0.1)
    with pytest.raises(ValueError, match="at least one scenario"):
        batch.run_batch([], [], 1.0, 1.0)
    with pytest.raises(ValueError, match="fingers"):
        batch.run_batch([c, c], [f, f, f], 1.0, 1.0)
    with pytest.raises(ValueError, match="duration"):
        batch.run_batch([c], [f], 1.0, -1.0)
    with pytest.raises(ValueError, match="ts"):
        batch.run_batch([c], [pfcdob.BalloonFinger(ts=0.001)], 1.0, 1.0)
    fourth = pfcdob.PFCDOB(MODEL, 0.002, 0.1, error_degree=1, dob=False)
    with pytest.raises(ValueError, match="first-order"):
        batch.run_batch([fourth], [f], 1.0, 1.0)
    with pytest.raises(ValueError, match="unknown metric"):
        batch.run_batch([c], [f], 1.0, 0.1).column("bogus")


def _ulps(got, want):
    return np.max(np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300)))


@pytest.mark.parametrize(("name", "lo", "hi", "ref", "ulps"), [
    ("vexp", -745.0, 0.0, math.exp, 1), ("vexp", 0.0, 709.0, math.exp, 1),
    ("vexp", -1e-3, 1e-3, math.exp, 1), ("vexpm1", -40.0, 5.0, math.expm1, 2),
    ("vexpm1", -0.34, 0.34, math.expm1, 1), ("vexpm1", -1e-3, 0.0, math.expm1, 1),
    ("vlog1p", 0.0, 1.0, math.log1p, 1), ("vlog1p", 0.0, 1e-9, math.log1p, 1),
])
def test_vectorisable_transcendentals_agree_with_libm(name, lo, hi, ref, ulps):
    fn = getattr(finger_kernel, name)
    x = np.random.default_rng(0).uniform(lo, hi, 20000)
    got = np.array([fn(v) for v in x])
    assert _ulps(got, np.array([ref(v) for v in x])) <= ulps
    # special values as libm
    if name == "vexp":
        for v, want in ((-np.inf, 0.0), (np.inf, np.inf), (0.0, 1.0), (-800.0, 0.0),
                        (-744.0, math.exp(-744.0)), (-708.5, math.exp(-708.5)), (710.0, np.inf)):
            assert fn(v) == want, v
    if name == "vexpm1":
        assert fn(-np.inf) == -1.0 and fn(np.inf) == np.inf and fn(0.0) == 0.0
    if name == "vlog1p":
        assert fn(0.0) == 0.0 and fn(1.0) == math.log1p(1.0)
    assert math.isnan(fn(math.nan))


def test_block_kernel_columns_are_single_fingers():
    """One block of fingers with different parameters (delays, friction off, a zero delay)
    steps each column exactly as the single finger does (the same kernel, a block of one)."""
    params = [pfcdob.FingerParams().sample(i, 0.3) for i in range(5)]
    params += [pfcdob.FingerParams(transport_delay=0.0), pfcdob.FingerParams(friction_force=0.0),
               pfcdob.FingerParams(reg_freq=4.0, reg_damping=0.25),
               pfcdob.FingerParams(stiction_force=0.6), pfcdob.FingerParams(
                   friction_force=0.0, stiction_force=0.4, reg_freq=12.0, reg_damping=0.8),
               pfcdob.FingerParams(reg_slew=0.3), pfcdob.FingerParams(reg_slew=2.0, reg_freq=0.0),
               pfcdob.FingerParams(reg_slew=5.0, stiction_force=0.6, reg_freq=12.0)]
    fingers = [pfcdob.BalloonFinger(p, seed=i, u_init=0.01 * i) for i, p in enumerate(params)]
    S, P = finger_kernel.block_arrays(np.stack([f.kernel_vectors[1] for f in fingers]))
    S[finger_kernel.X_U] = [0.01 * i for i in range(len(fingers))]
    S[finger_kernel.X_Z] = 0.0
    rng = np.random.default_rng(1)
    nd = {int(v) for v in P[finger_kernel.F_ND]}
    assert len(nd) > 2 and 0 in nd  # the non-uniform (gathering) delay path is exercised
    finger_kernel.finger_block_reset(S, P)
    quiet = np.array([f.true_force for f in fingers])
    np.testing.assert_array_equal(S[finger_kernel.X_FORCE], quiet)
    for _k in range(600):
        u = rng.uniform(-0.3, 0.25, len(fingers))
        z = rng.standard_normal(len(fingers))
        S[finger_kernel.X_U] = u
        S[finger_kernel.X_Z] = z
        finger_kernel.finger_block_step(S, P)
        for i, f in enumerate(fingers):
            s, p = f.kernel_vectors
            y = finger_kernel.finger_step(s, p, u[i], z[i])
            assert S[finger_kernel.X_Y, i] == y
            assert S[finger_kernel.X_FORCE, i] == s[finger_kernel.X_FORCE]


@pytest.mark.parametrize("loop", [{"reg_freq": 0.0}, {}, {"reg_freq": 12.0, "reg_damping": 0.8}])
def test_block_with_different_flow_limits_equals_single_fingers(loop):
    """Fingers differing only in ``reg_slew`` (0 among them) stepped as one block: every
    column equals the single finger exactly (the unlimited one runs the plain loop alone, the
    block the limited loop), and the limit binds on the limited ones (their outlet moves at
    the limit for many samples)."""
    slews = (0.0, 0.2, 0.5, 1.0, 3.0, 10.0)
    fingers = [pfcdob.BalloonFinger(seed=i, reg_slew=v, **loop) for i, v in enumerate(slews)]
    S, P = finger_kernel.block_arrays(np.stack([f.kernel_vectors[1] for f in fingers]))
    S[finger_kernel.X_U] = 0.0
    S[finger_kernel.X_Z] = 0.0
    finger_kernel.finger_block_reset(S, P)
    rng = np.random.default_rng(2)
    u = np.repeat(rng.uniform(-0.3, 0.2, 12), 100)  # 0.2 s holds of large command steps
    at_limit = np.zeros(len(slews), dtype=int)
    for uk in u:
        z = rng.standard_normal(len(fingers))
        before = S[finger_kernel.X_POUT].copy()
        S[finger_kernel.X_U] = uk
        S[finger_kernel.X_Z] = z
        finger_kernel.finger_block_step(S, P)
        moved = np.abs(S[finger_kernel.X_POUT] - before)
        at_limit += moved > 0.999 * np.array(slews) * 0.002
        for i, f in enumerate(fingers):
            s, p = f.kernel_vectors
            y = finger_kernel.finger_step(s, p, uk, z[i])
            assert S[finger_kernel.X_Y, i] == y
            np.testing.assert_array_equal(S[:, i], s[:S.shape[0]])
    # 0.2-3 MPa/s bind on these steps (10 MPa/s is above what the pilot and loop reach,
    # except briefly without the loop)
    assert np.all(at_limit[1:5] > 20)


def test_block_size_and_mixed_substeps_do_not_change_results():
    ctls, fingers = _scenarios(5)
    fingers[2] = pfcdob.BalloonFinger(fingers[2].params, seed=7, n_sub=4)
    ref = pfcdob.Step(2.0, t0=0.1)
    res = batch.run_batch(ctls, fingers, ref, 1.0, record=True, parallel=False)
    r = pfcdob.simulate(ctls[2], fingers[2], ref, 1.0)
    np.testing.assert_allclose(res.y[2], r.y, rtol=0, atol=1e-12)
    specs = [batch.FingerSpec.from_finger(f) for f in fingers]
    S = batch.stack_rows([batch.controller_vectors(c)[0] for c in ctls])
    P = batch.stack_rows([batch.controller_vectors(c)[1] for c in ctls])
    FP = np.stack([s.params for s in specs])
    Z = batch.draw_noise([s.seed for s in specs], res.n_steps + 1)
    rr = np.asarray(res.y[0]) * 0 + pfcdob.loop.reference_signal(ref, res.n_steps, 0.002)
    win = batch.metric_windows(rr, 0.002, None, 0.0, None)
    outs = [batch.run_vectors(S.copy(), P, FP, np.array([s.u_init for s in specs]), Z, rr, win,
                              block=blk)[0] for blk in (1, 2, 64)]
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[0], outs[2])
    np.testing.assert_array_equal(batch._block_starts(FP, 64), [0, 2, 3, 5])


def test_delay_ring_sized_for_delay_and_substeps_in_a_mixed_block():
    """Delays where ``n_delay + n_sub`` crosses a power of two (61 + 4 sub-steps needs 128 rows,
    not 64; no delay with 2 sub-steps needs 2 rows, not 1), among other delays in a block: the
    engine's own ring sizing must hold every pressure still to be read (traces equal to
    :func:`pfcdob.simulate`)."""
    cases = [(4, 0.0305), (4, 0.012), (4, 0.0), (2, 0.0), (2, 0.0)]  # two blocks (n_sub)
    fingers = [pfcdob.BalloonFinger(seed=20 + i, n_sub=ns, transport_delay=d,
                                    reg_slew=0.8 * (i % 2)) for i, (ns, d) in enumerate(cases)]
    assert [f.kernel_vectors[1][finger_kernel.F_ND] for f in fingers[:2]] == [61, 24]
    ctls = [pfcdob.PFCDOB(MODEL, 0.002, 0.1, dob=i % 2 == 0, u_min=f.u_min, u_max=f.u_max)
            for i, f in enumerate(fingers)]
    ref = pfcdob.Sinusoid(2.0, 1.0, 2.0)
    res = batch.run_batch(ctls, fingers, ref, 1.0, record=True, parallel=False)
    for i, (c, f) in enumerate(zip(ctls, fingers, strict=True)):
        r = pfcdob.simulate(c, f, ref, 1.0)
        np.testing.assert_allclose(res.y[i], r.y, rtol=0, atol=1e-12)


def test_engine_runs_the_single_loop_kernels_themselves():
    """One source of truth: the engine's inlined controller kernel is the very Python
    function PFCDOB.step runs (compiled once more, inline), not a copy; the finger is
    the block kernel BalloonFinger runs as a block of one."""

    assert batch._pfcdob1_inline.py_func is kernels.pfcdob1_core.py_func
    assert "finger_block_step" in finger_kernel.finger_step.py_func.__code__.co_names


def test_preview_traces_agree_with_simulate():
    """With a known reference the engine hands each controller ref[k:k+H], as simulate does
    with its own horizon (the longer slice reads the same samples)."""
    ctls, fingers = _scenarios()
    ref = pfcdob.Sinusoid(2.0, 1.0, 0.8)
    res = batch.run_batch(ctls, fingers, ref, 1.5, record=True, preview=True)
    held = batch.run_batch(ctls, fingers, ref, 1.5, record=True)
    assert np.max(np.abs(res.u - held.u)) > 1e-3  # premise: preview changes the input
    for i, (c, f) in enumerate(zip(ctls, fingers, strict=True)):
        r = pfcdob.simulate(c, f, ref, 1.5, preview=True)
        np.testing.assert_allclose(res.y[i], r.y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.u[i], r.u, rtol=0, atol=1e-12)

@pytest.mark.parametrize("dob", [True, False])
def test_design_vectors_closed_form_equals_the_general_design(dob):
    """The vectorised first-order closed form gives PFCDOB.kernel_vectors() row by row
    (the general design: ZOH by scipy, pinv of the basis responses, python-control's Q_d)."""
    rng = np.random.default_rng(11)
    n = 40
    models = [pfcdob.FOPDT(float(rng.uniform(5, 80)), float(rng.uniform(0.05, 1.5)),
                           0.002 * int(rng.integers(0, 60))) for _ in range(n)]
    tclrt = rng.choice([0.03, 0.1, 0.25], n)
    cutoff = rng.choice([2.0, pfcdob.PAPER_CUTOFF_HZ, 60.0], n)
    lo, hi = -rng.uniform(0.1, 0.5, n), rng.uniform(0.1, 0.3, n)
    rows = [pfcdob.PFCDOB(m, 0.002, float(tc), cutoff_hz=float(fc), dob=dob, u_min=float(a),
                          u_max=float(b), rate_limit=3.0).kernel_vectors()
            for m, tc, fc, a, b in zip(models, tclrt, cutoff, lo, hi, strict=True)]
    CS, CP = batch.design_vectors(models, 0.002, tclrt, cutoff if dob else None, lo, hi,
                                  rate_limit=3.0)
    CS0 = batch.stack_rows([r[0] for r in rows])
    CP0 = batch.stack_rows([r[1] for r in rows])
    assert CS.shape == CS0.shape and CP.shape == CP0.shape
    np.testing.assert_array_equal(CS, CS0)
    np.testing.assert_allclose(CP, CP0, rtol=1e-12, atol=1e-12)
    # the same from an (N, 3) array of (K, T, L)
    arr = np.array([(m.gain, m.time_constant, m.delay) for m in models])
    np.testing.assert_array_equal(
        batch.design_vectors(arr, 0.002, tclrt, cutoff if dob else None, lo, hi,
                             rate_limit=3.0)[1], CP)


def test_design_vectors_rejects_bad_arguments():
    m = [pfcdob.FOPDT(30.0, 0.4, 0.04)]
    with pytest.raises(ValueError, match="tclrt"):
        batch.design_vectors(m, 0.002, 0.001, 9.5)
    with pytest.raises(ValueError, match="cutoff_hz"):
        batch.design_vectors(m, 0.002, 0.1, 300.0)
    with pytest.raises(ValueError, match="u_min"):
        batch.design_vectors(m, 0.002, 0.1, 9.5, 1.0, 0.0)
    with pytest.raises(ValueError, match="models"):
        batch.design_vectors(np.array([[30.0, -0.4, 0.04]]), 0.002, 0.1, 9.5)


@pytest.mark.parametrize("scheduled", [False, True])
def test_one_design_with_per_finger_limits_equals_a_design_per_finger(scheduled):
    """run_batch(u_limits=...): one controller repeated, each scenario with its finger's
    own input limits, gives exactly the metrics of one design per finger (the limits
    enter only the kernel's clip), plain and scheduled over a model map (whose table
    rows carry the limits too)."""
    fingers = [pfcdob.BalloonFinger(pfcdob.FingerParams().sample(
        np.random.default_rng([4, i]), 0.2), seed=i) for i in range(6)]
    assert len({(f.u_min, f.u_max) for f in fingers}) == 6
    if scheduled:
        model = pfcdob.ModelMap([1.0, 2.0, 3.0], [pfcdob.FOPDT(40.0, 0.4, 0.05),
                                                  pfcdob.FOPDT(50.0, 0.35, 0.05),
                                                  pfcdob.FOPDT(60.0, 0.3, 0.05)])
    else:
        model = pfcdob.FOPDT(39.0, 0.34, 0.142)

    def design(f):
        return pfcdob.PFCDOB(model, 0.002, 0.1, u_min=f.u_min, u_max=f.u_max)

    each = batch.run_batch([design(f) for f in fingers], fingers, pfcdob.Step(2.0), 1.0,
                           parallel=False)
    one = design(fingers[0])
    shared = batch.run_batch([one] * len(fingers), fingers, pfcdob.Step(2.0), 1.0,
                             parallel=False, u_limits=[(f.u_min, f.u_max) for f in fingers])
    np.testing.assert_array_equal(shared.metrics, each.metrics)
    # the limits matter here (the step saturates the input): the first finger's limits
    # for all give other metrics
    first = batch.run_batch([one] * len(fingers), fingers, pfcdob.Step(2.0), 1.0,
                            parallel=False)
    assert not np.array_equal(first.metrics, each.metrics)
    with pytest.raises(ValueError, match="one \\(u_min, u_max\\) pair per scenario"):
        batch.run_batch([one] * 2, fingers[:2], 2.0, 0.1, u_limits=[(0.0, 1.0)])
