"""The compiled closed loop (pfcdob._fused) against the Python loop of simulate: bit for bit.

The claim is identity, not closeness: both run the same compiled kernels on the same
vectors in the same order (the fused loop calls :func:`pfcdob._kernels.pfcdob1_step` and
:func:`pfcdob._finger_kernel.finger_step` where the Python loop calls them through the
controller's and the finger's ``step``), so every recorded sample, and the state each
leaves behind, must be equal, not within a tolerance. The Python loop is the reference:
``simulate`` with a ``callback`` never takes the fused path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pfcdob
from pfcdob import _fused
from pfcdob.tuning import _SafePlant

MODEL = pfcdob.FOPDT(52.8, 0.385, 0.068)
SIGNALS = ("t", "r", "y", "u", "d_hat", "prediction", "model_output")


def _state(ctl, plant):
    f = plant.plant if isinstance(plant, _SafePlant) else plant
    out = [ctl._impl.s.copy(), f._s.copy(), f._z.copy(), f._zi, f.output, ctl.u, ctl.d_hat,
           ctl.prediction, ctl.model_output, f._rng.bit_generator.state["state"]["state"]]
    if isinstance(plant, _SafePlant):
        out += [plant.samples, plant.missing, plant.output]
    return out


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def _runs(make, reference, durations, preview, fused, monkeypatch):
    """``durations`` back to back (``reset=False`` after the first); the results and the
    state after each. Fused: every sample of each run went through the fused loop."""
    ctl, plant = make()
    out, stops = [], []
    real = _fused.run

    def spy(*a):
        k, y = real(*a)
        stops.append(k)
        return k, y

    monkeypatch.setattr(_fused, "run", spy)
    for i, dur in enumerate(durations):
        kw = {} if fused else {"callback": lambda k: None}  # a callback: the Python loop
        res = pfcdob.simulate(ctl, plant, reference, dur, preview=preview, reset=i == 0, **kw)
        out.append(([getattr(res, s) for s in SIGNALS], _state(ctl, plant)))
    assert stops == ([round(d / 0.002) for d in durations] if fused else [])
    return out


def _finger(**kw):
    return lambda: pfcdob.BalloonFinger(seed=3, **kw)


CASES = {
    "PFC+DOB": (lambda f: pfcdob.PFCDOB(MODEL, 0.002, 0.1, cutoff_hz=4.0, u_min=f.u_min,
                                        u_max=f.u_max), _finger()),
    "PFC alone": (lambda f: pfcdob.PFCDOB(MODEL, 0.002, 0.05, dob=False, u_min=f.u_min,
                                          u_max=f.u_max), _finger()),
    "rate limit, paper's Q": (lambda f: pfcdob.PFCDOB(MODEL, 0.002, 0.2, u_min=f.u_min,
                                                      u_max=f.u_max, rate_limit=1e-4),
                              _finger()),
    "a drawn finger": (lambda f: pfcdob.PFCDOB(MODEL, 0.002, 0.1, cutoff_hz=3.0),
                       lambda: pfcdob.BalloonFinger(
                           pfcdob.FingerParams().sample(np.random.default_rng(7), 0.2),
                           seed=11)),
}


@pytest.mark.parametrize("preview", [False, True])
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("reference", [pfcdob.Step(2.0), pfcdob.Sinusoid(1.5, 0.75, 0.5)],
                         ids=["step", "sinusoid"])
def test_the_fused_loop_is_the_python_loop_bit_for_bit(case, reference, preview, monkeypatch):
    """Three runs back to back (2.9 s crosses the finger's 1024-sample noise blocks twice,
    and the later runs start from where the earlier left both): every signal and state."""
    ctl_of, finger_of = CASES[case]

    def make():
        f = finger_of()
        return ctl_of(f), f

    got = _runs(make, reference, (2.9, 0.37, 1.1), preview, fused=True,
                 monkeypatch=monkeypatch)
    want = _runs(make, reference, (2.9, 0.37, 1.1), preview, fused=False,
                  monkeypatch=monkeypatch)
    for (gs, gst), (ws, wst) in zip(got, want, strict=True):
        for name, g, w in zip(SIGNALS, gs, ws, strict=True):
            assert _same(g, w), name
        for i, (g, w) in enumerate(zip(gst, wst, strict=True)):
            assert _same(g, w), i


def test_the_tuners_safe_plant_clips_and_counts_as_its_step_does(monkeypatch):
    """Limits narrower than the controller's: clipped before the finger, the samples counted."""
    def make():
        f = pfcdob.BalloonFinger(seed=5)
        return (pfcdob.PFCDOB(MODEL, 0.002, 0.05, cutoff_hz=4.0, u_min=f.u_min, u_max=f.u_max),
                _SafePlant(f, 0.0, 0.04))

    got = _runs(make, pfcdob.Step(2.5), (2.5, 0.5), False, fused=True, monkeypatch=monkeypatch)
    want = _runs(make, pfcdob.Step(2.5), (2.5, 0.5), False, fused=False,
                 monkeypatch=monkeypatch)
    assert np.max(want[0][0][3]) > 0.04  # the premise: the controller asks beyond the limit
    for (gs, gst), (ws, wst) in zip(got, want, strict=True):
        assert all(_same(g, w) for g, w in zip(gs, ws, strict=True))
        assert all(_same(g, w) for g, w in zip(gst, wst, strict=True))
    assert got[-1][1][-3] == round(3.0 / 0.002)  # samples: the plant time spent


def test_what_it_does_not_know_runs_the_python_loop():
    """A scheduled design, a subclass of the finger, a plant without the hook: not fused
    (k = 0), and a fused pair stops where the Python loop must take over."""
    f = pfcdob.BalloonFinger(seed=0)
    sched = pfcdob.PFCDOB(pfcdob.ModelMap([1.0, 2.0], [MODEL, pfcdob.FOPDT(40.0, 0.3, 0.068)]),
                          0.002, 0.1)
    assert sched._fused_vectors() is None

    class Mine(pfcdob.BalloonFinger):
        pass

    assert Mine(seed=0)._fused_finger() is None
    assert _SafePlant(Mine(seed=0), 0.0, 0.1)._fused_finger() is None
    plain = pfcdob.PFCDOB(MODEL, 0.002, 0.1)
    assert plain._fused_vectors() is not None and f._fused_finger() is not None
    # a step wrapped on the instance (to count or record the samples) is called each sample
    seen = []
    step = f.step
    f.step = lambda u: seen.append(u) or step(u)
    pfcdob.simulate(plain, f, 1.0, 0.1)
    assert len(seen) == 50 and f._fused_finger() is None
    calls = []
    ctl_step = plain.step
    plain.step = lambda *a: calls.append(a) or ctl_step(*a)
    assert plain._fused_vectors() is None
    pfcdob.simulate(plain, pfcdob.BalloonFinger(seed=0), 1.0, 0.1)
    assert len(calls) == 50


@pytest.mark.parametrize("poison", ["measurement", "controller state"])
def test_where_the_python_loop_raises_the_fused_one_raises_the_same(poison):
    """A non-finite measurement before a sample (the controller refuses it) and a
    non-finite input after one (the finger refuses it): the fused loop hands the sample
    back, and the same error comes out of the same call, the state left the same."""
    from pfcdob import _kernels

    def attempt(fused):
        f = pfcdob.BalloonFinger(seed=0)
        c = pfcdob.PFCDOB(MODEL, 0.002, 0.1, cutoff_hz=4.0, u_min=f.u_min, u_max=f.u_max)
        pfcdob.simulate(c, f, pfcdob.Step(1.0), 0.2)
        if poison == "measurement":
            f._y = math.nan
        else:
            c._impl.s[_kernels.S_X] = math.nan  # the PFC's model state: u = nan
        kw = {} if fused else {"callback": lambda k: None}
        with pytest.raises(ValueError) as info:
            pfcdob.simulate(c, f, pfcdob.Step(1.0), 0.2, reset=False, **kw)
        return str(info.value), _state(c, f)

    (msg, got), (want_msg, want) = attempt(True), attempt(False)
    assert msg == want_msg and ("finite" in msg)
    assert all(_same(g, w) for g, w in zip(got, want, strict=True))


def _python_drive(plant, u, true_force):
    y = np.array([plant.step(float(v)) for v in u]) if not true_force else None
    if true_force:
        ys, ts = [], []
        for v in u:
            ys.append(plant.step(float(v)))
            ts.append(plant.true_force)
        return np.array(ys), np.array(ts)
    return y, None


@pytest.mark.parametrize("safe", [False, True])
def test_driving_the_finger_open_loop_is_its_step_bit_for_bit(safe):
    """:func:`pfcdob._fused.drive` (the step tests, the sine tests, the tuner's holds): a
    sine and steps over 2.5 blocks of noise, twice in a row, through the finger or the
    tuner's safe plant clipping it: measurements, noise-free forces, the state after."""
    rng = np.random.default_rng(2)
    u = np.concatenate([0.05 + 0.04 * np.sin(np.arange(1500) * 0.02),
                        np.repeat(rng.uniform(-0.1, 0.15, 12), 100)])

    def make():
        f = pfcdob.BalloonFinger(seed=9)
        return _SafePlant(f, -0.05, 0.1) if safe else f

    def state(p):
        f = p.plant if safe else p
        out = [f._s.copy(), f._z.copy(), f._zi, f.output]
        return out + ([p.samples, p.missing, p.output] if safe else [])

    got, want = make(), make()
    for part in (u[:1700], u[1700:]):
        gy, gt = _fused.drive(got, part, true_force=not safe)
        wy, wt = _python_drive(want, part, true_force=not safe)
        assert np.array_equal(gy, wy) and (gt is None) == safe
        assert safe or np.array_equal(gt, wt)
        assert all(_same(a, b) for a, b in zip(state(got), state(want), strict=True))


def test_a_non_finite_input_in_a_drive_raises_as_the_step_does():
    f, g = pfcdob.BalloonFinger(seed=0), pfcdob.BalloonFinger(seed=0)
    u = np.array([0.01, 0.02, math.nan, 0.03])
    with pytest.raises(ValueError) as got:
        _fused.drive(f, u)
    with pytest.raises(ValueError) as want:
        _python_drive(g, u, False)
    assert str(got.value) == str(want.value)
    assert np.array_equal(f._s, g._s) and f._zi == g._zi
