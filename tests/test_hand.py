"""The virtual hand and the controller bank against independent truth: N uncoupled
fingers are N BalloonFingers; the bank is each controller stepped alone; the supply
settles where its own balance puts it."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pfcdob
from pfcdob.hand import Hand, SupplyParams

TS = 0.002


def _inputs(rng, n, k):
    return rng.uniform(-0.05, 0.12, size=(k, n))


# -- the hand -----------------------------------------------------------------------------
@pytest.mark.parametrize("spread", [0.0, 0.2])
def test_an_uncoupled_hand_is_n_balloon_fingers(spread):
    """Bit for bit (the same kernel, the block of N columns, each finger's own noise):
    far within the 1e-12 asked, and through a noise block's end (1024 samples)."""
    hand = Hand(5, spread=spread, seed=11, coupled=False)
    fingers = [pfcdob.BalloonFinger(p, seed=s) for p, s in zip(hand.params, hand.seeds,
                                                                 strict=True)]
    rng = np.random.default_rng(0)
    worst = 0.0
    for u in _inputs(rng, 5, 2500):
        y = hand.step(u)
        y1 = np.array([f.step(v) for f, v in zip(fingers, u, strict=True)])
        worst = max(worst, float(np.max(np.abs(y - y1))))
    assert worst == 0.0
    hand.reset()
    for f in fingers:
        f.reset()
    assert np.array_equal(hand.output, [f.output for f in fingers])


def test_a_coupled_hand_at_rest_with_a_full_supply_is_the_uncoupled_one():
    """Holding still, nothing fills: no supply draw, no sag, the same fingers."""
    a, b = Hand(3, seed=2), Hand(3, seed=2, coupled=False)
    for _ in range(600):
        assert np.array_equal(a.step(0.0), b.step(0.0))
    assert a.supply_pressure == a.supply.p_set


def _held_deviation(supply, n=4):
    """Finger 0 from 1 N to 3 N and back; the others held at 1 N (open loop, noise-free):
    the largest change of a held finger's force, coupled against uncoupled."""
    f = pfcdob.BalloonFinger(noise_std=0.0)
    u1, u3 = f.equilibrium_input(1.0), f.equilibrium_input(3.0)
    kw = dict(spread=0.0, seed=0, supply=supply, u_init=u1,
              params=pfcdob.FingerParams(noise_std=0.0))
    hc, hu = Hand(n, **kw), Hand(n, coupled=False, **kw)
    dev, p_min = 0.0, math.inf
    for k in range(3000):
        u = np.full(n, u1)
        if 250 <= k < 1250:
            u[0] = u3
        hc.step(u)
        hu.step(u)
        dev = max(dev, float(np.max(np.abs(hc.true_force[1:] - hu.true_force[1:]))))
        p_min = min(p_min, hc.supply_pressure)
    return dev, p_min


def test_a_finger_that_fills_sags_the_supply_and_moves_the_others():
    """The finger's force falls as its balloon fills (u = p0 - p): going back from 3 N to
    1 N draws from the supply, which sags into the held fingers' dropout; their force
    moves by well over the sensor noise (0.01 N). A stiff supply (high, large, no
    supply-pressure effect) does not move them: the coupling is the supply's."""
    dev, p_min = _held_deviation(SupplyParams())
    assert dev > 5 * pfcdob.FingerParams().noise_std  # visible: five noise deviations
    assert p_min < SupplyParams().p_set - 0.02
    stiff, p_stiff = _held_deviation(SupplyParams(p_set=0.6, volume=2.0, droop=0.0))
    assert stiff < 1e-9 and p_stiff > 0.6 - 1e-3
    # docs/hand.md: an accumulator ten times the manifold leaves it under the noise
    big, _ = _held_deviation(SupplyParams(volume=0.2))
    assert big < pfcdob.FingerParams().noise_std


@pytest.mark.parametrize("n, bleed", [(1, 0.001), (4, 0.002), (16, 0.001)])
def test_the_supply_settles_where_refill_balances_the_bleed(n, bleed):
    """With every finger bleeding ``bleed`` and none filling, the supply's pressure obeys
    V dp/dt = (p_set - p) V / tau - n bleed: a first-order approach to
    p_set - tau n bleed / V, with time constant tau, solved here in closed form and
    compared with the kernel (which integrates it exactly for a demand held over a
    sample: rounding only, ~1e-16 per sample over 2000 samples)."""
    sp = SupplyParams(bleed=bleed, max_flow=1.0, droop=0.0, dropout=0.0)
    hand = Hand(n, seed=0, supply=sp, u_init=pfcdob.FingerParams().p0)  # exhausted: no draw
    rest = sp.p_set - sp.tau * n * bleed / sp.volume
    assert hand.supply_pressure == pytest.approx(rest, abs=1e-15)  # it starts at rest
    hand._sup[0] = sp.p_set  # from full: the approach to the rest
    t = np.arange(1, 2001) * TS
    p = np.array([(hand.step(hand.u_max), hand.supply_pressure)[1] for _ in t])
    exact = rest + (sp.p_set - rest) * np.exp(-t / sp.tau)
    np.testing.assert_allclose(p, exact, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="exceeds the supply's max_flow"):
        SupplyParams(bleed=1.0, max_flow=0.5).steady_pressure(1)


def test_a_saturated_refill_rises_at_the_pumps_capacity():
    """Far below its set pressure the refill is its capacity: dp/dt = max_flow / V, a
    straight line (the fingers exhausted, u = p0: nothing drawn); then, once the
    first-order refill asks less than max_flow, the exponential approach."""
    sp = SupplyParams(max_flow=0.005, volume=0.05, droop=0.0, dropout=0.0)
    hand = Hand(2, seed=0, supply=sp, u_init=pfcdob.FingerParams().p0)
    hand._sup[0] = 0.05
    u = hand.u_max
    p = np.array([(hand.step(u), hand.supply_pressure)[1] for _ in range(500)])
    k = np.arange(1, 501)
    line = 0.05 + k * TS * sp.max_flow / sp.volume
    knee = (sp.p_set - p) * sp.volume / sp.tau > sp.max_flow  # still saturated before
    assert knee[:300].all()  # premise: 1 s of the line
    np.testing.assert_allclose(p[:300], line[:300], rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="no steady pressure"):
        Hand(2, seed=0, supply=SupplyParams(bleed=0.01, max_flow=0.005))


@pytest.mark.parametrize("bad, match", [
    (dict(n=0), "n must be an integer"), (dict(n=2.5), "n must be an integer"),
    (dict(n=3, params=[pfcdob.FingerParams()] * 2), "disagree"),
    (dict(params=[pfcdob.FingerParams(), pfcdob.FingerParams(ts=0.001)]), "same ts"),
    (dict(supply="air"), "SupplyParams"), (dict(spread=math.nan), "spread"),
    (dict(u_init=[0.0, 0.1]), "one value per finger"),
])
def test_bad_hands_are_one_clear_error(bad, match):
    with pytest.raises((TypeError, ValueError), match=match):
        Hand(**{"n": 4, **bad}) if "n" not in bad and "params" not in bad else Hand(**bad)


@pytest.mark.parametrize("field, value", [("p_set", 0.0), ("volume", -1.0), ("tau", math.inf),
                                          ("max_flow", math.nan), ("droop", -0.1),
                                          ("capacity", math.nan)])
def test_bad_supplies_are_one_clear_error(field, value):
    with pytest.raises(ValueError, match=field):
        SupplyParams(**{field: value})


def test_a_bad_input_changes_nothing():
    hand = Hand(3, seed=1)
    before = hand.output
    for u in ([0.0, math.nan, 0.0], [0.0, 0.0], "x"):
        with pytest.raises(ValueError):
            hand.step(u)
    assert np.array_equal(hand.output, before) and hand._zi == 1


# -- the controller bank -----------------------------------------------------------------
def test_the_bank_is_each_controller_stepped_alone(bank_designs):
    """PFC alone, PFC+DOB, scheduled on the setpoint and on the measurement, a rate
    limit: the same kernels in the same order, so the same numbers bit for bit (the
    1e-12 asked), u, d^ and the prediction, and the controllers given are untouched."""
    ctls = bank_designs()
    bank = pfcdob.ControllerBank(ctls)
    alone = bank_designs()
    rng = np.random.default_rng(3)
    for _ in range(3000):
        r, y = rng.uniform(0.0, 3.0, 5), rng.uniform(0.0, 3.0, 5)
        u = bank.step(r, y)
        u1 = np.array([c.step(a, b) for c, a, b in zip(alone, r, y, strict=True)])
        assert np.array_equal(u, u1)
        assert np.array_equal(bank.d_hat, [c.d_hat for c in alone])
        assert np.array_equal(bank.prediction, [c.prediction for c in alone])
    assert all(c.u == 0.0 for c in ctls)  # the bank kept copies


def test_the_bank_starts_bumpless_per_channel(bank_designs):
    ctls = bank_designs()
    bank = pfcdob.ControllerBank(ctls)
    u0 = np.array([0.01, 0.02, 0.03, 0.015, 0.0])
    y0 = np.array([0.6, 1.1, 1.4, 0.9, 0.0])
    bank.reset(u0=u0, y0=y0)
    alone = bank_designs()
    for c, a, b in zip(alone, u0, y0, strict=True):
        c.reset(u0=a, y0=b)
    np.testing.assert_array_equal(bank.step(y0, y0), [c.step(b, b) for c, b in
                                                      zip(alone, y0, strict=True)])
    plain = [0, 1, 4]  # unscheduled: holding the point moves nothing (PFCDOB.reset)
    np.testing.assert_allclose(bank.u[plain], u0[plain], atol=1e-12)


@pytest.mark.parametrize("n, coupled", [(16, False), (4, True)])
def test_a_bank_closes_the_loop_on_a_hand(n, coupled):
    """N channels on an N-finger hand, all from rest at once (a grasp), reach their
    setpoints within 5 s: the loop end to end, on the default supply for four fingers
    (sixteen would need a larger one: their capacity is 24x its volume)."""
    f = pfcdob.BalloonFinger()
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1, u_min=f.u_min, u_max=f.u_max)
                                  for _ in range(n)])
    hand = Hand(n, seed=0, spread=0.1, coupled=coupled)
    r = np.linspace(0.5, 3.0, n)
    y = hand.output
    for _ in range(2500):
        y = hand.step(bank.step(r, y))
    # the friction band (+-0.08 N sliding) and the noise: within 0.1 N of the setpoint
    np.testing.assert_allclose(hand.true_force, r, atol=0.1)


def test_bad_banks_and_samples_are_one_clear_error():
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    with pytest.raises(ValueError, match="at least one"):
        pfcdob.ControllerBank([])
    with pytest.raises(TypeError, match="channel"):
        pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1), pfcdob.PIDController(1.0, 1.0, 0.0,
                                                                                TS)])
    with pytest.raises(ValueError, match="same ts"):
        pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1), pfcdob.PFCDOB(m, 0.001, 0.1)])
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1) for _ in range(3)])
    bank.step([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    state = bank._CS.copy()
    for r, y, match in (([1.0, math.nan, 1.0], [0.0] * 3, "r must be finite.*channel 1"),
                        ([1.0] * 3, [0.0, 0.0, math.inf], "y must be finite.*channel 2"),
                        ([1.0] * 2, [0.0] * 3, "one value per channel")):
        with pytest.raises(ValueError, match=match):
            bank.step(np.array(r), np.array(y))
    assert np.array_equal(bank._CS, state)  # no channel's state changed


def _readonly(a):
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@pytest.mark.parametrize("kind", [
    lambda v: list(v), lambda v: tuple(v), lambda v: np.asarray(v, dtype=np.float32),
    lambda v: np.asarray(v, dtype=np.int64),  # (the values are whole numbers)
    lambda v: np.asarray(v, dtype=">f8"), _readonly,
    lambda v: np.repeat(np.asarray(v, dtype=float), 2)[::2],  # a strided view
    lambda v: np.column_stack((v, v)).astype(float)[:, 0],  # a column of a table
], ids=["list", "tuple", "float32", "int64", "big-endian", "read-only", "strided",
        "column"])
def test_every_kind_of_array_steps_the_bank_as_its_float64_copy(kind):
    """The bank's kernel takes contiguous writeable float64 arrays directly (its one
    compiled signature); every other array-like is converted first: the same inputs,
    bit for bit, as the float64 copy of the same values."""
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    rng = np.random.default_rng(4)
    a = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1) for _ in range(3)])
    b = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1) for _ in range(3)])
    for _ in range(20):
        r, y = np.rint(rng.uniform(0.0, 3.0, 3)), np.rint(rng.uniform(0.0, 3.0, 3))
        active = rng.random(3) < 0.7
        ua = a.step(kind(r), kind(y), list(active))
        ub = b.step(np.array(kind(r), dtype=float), np.array(kind(y), dtype=float), active)
        assert np.array_equal(ua, ub) and np.array_equal(a.d_hat, b.d_hat)


def test_a_scalar_is_the_same_value_for_every_channel_and_bad_arrays_are_one_error():
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    y = np.array([0.0, 0.5, 1.0])
    want = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1) for _ in range(3)]).step(
        np.full(3, 1.5), y)
    for r in (1.5, np.float64(1.5), np.array(1.5), np.broadcast_to(1.5, (3,)), [1.5] * 3):
        bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1) for _ in range(3)])
        assert np.array_equal(bank.step(r, y), want), r
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(m, TS, 0.1) for _ in range(3)])
    state = bank._CS.copy()
    for r, active, match in (([], None, r"r must have one value per channel \(3\)"),
                             ([[]], None, "r must have one value per channel"),
                             (np.ones(4), None, "r must have one value per channel"),
                             ("1,2,3", None, "r must be real numbers"),
                             (np.ones(3), np.ones(3), "active must be 3 booleans"),
                             (np.ones(3), [1, 1, 1], "active must be 3 booleans"),
                             (np.ones(3), np.ones(2, bool), "active must be 3 booleans")):
        with pytest.raises(ValueError, match=match):
            bank.step(r, y, active)
    assert np.array_equal(bank._CS, state)  # no channel's state changed


# -- the coupling experiment ---------------------------------------------------------------
def test_the_coupling_experiment_writes_its_contract(tmp_path, capsys):
    """pfcdob hand: hand.json's keys (one value per finger), the coupled hand's held
    fingers moved by more than the uncoupled one's with either controller, and the
    identified models near the calibrated finger's (52.8 N/MPa, 0.385 s, 0.068 s; the
    fingers are drawn within 10 %)."""
    import json

    from pfcdob.cli import main

    assert main(["hand", "--channels", "3", "--out", str(tmp_path)]) == 0
    d = json.loads((tmp_path / "hand.json").read_text())
    assert d["channels"] == 3
    for block in (d, d["uncoupled"]):
        for name in ("pfc", "pfc_dob"):
            assert len(block["coupling"][name]["max_deviation"]) == 3
            assert len(block["coupling"][name]["rms_deviation"]) == 3
            assert len(block["grasp"][name]["settling_time"]) == 3
    for name in ("pfc", "pfc_dob"):
        assert min(d["coupling"][name]["max_deviation"]) > \
            max(d["uncoupled"]["coupling"][name]["max_deviation"])
    assert d["supply"]["min_pressure"] < d["supply"]["p_set"]
    for m in d["models"]:
        assert m["gain"] == pytest.approx(52.8, rel=0.25)
        assert m["time_constant"] == pytest.approx(0.385, rel=0.25)
        assert len(m["coupling"]) == 2
    page = (tmp_path / "hand.html").read_text()
    assert "data:image/png;base64," in page and "http" not in page.replace("http-equiv", "")
    assert "held fingers' largest deviation" in capsys.readouterr().out
    assert main(["hand", "--channels", "3", "--out", str(tmp_path)]) == 2  # no --overwrite


@pytest.mark.parametrize("argv, match", [(["--channels", "1"], "--channels must be from 2"),
                                         (["--channels", "40"], "--channels must be from 2"),
                                         (["--spread", "1.5"], "--spread must be in")])
def test_bad_hand_options_are_one_line(argv, match, tmp_path, capsys):
    from pfcdob.cli import main

    assert main(["hand", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err


# -- identify --channels and the model bank --------------------------------------------------
def test_identify_channels_writes_a_model_bank_that_reads_back(tmp_path, capsys):
    """identify --virtual --channels 3: one model per finger near the calibrated finger's,
    each pulse's coupling on the others (more than five noise deviations: a supply sag),
    and the bank file reads back to the same numbers."""
    import json

    from pfcdob.cli import main
    from pfcdob.modelio import load_model_bank

    bank = tmp_path / "bank.toml"
    # the default length is one that works (the one-channel default, 3 s, is too short
    # for a pulse's halves): 5.5 s, as given
    assert main(["identify", "--virtual", "--channels", "3", "--save", str(bank),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert main(["identify", "--virtual", "--channels", "3", "--duration", "5.5",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == out
    models, coupling = load_model_bank(bank)
    assert len(models) == 3 and len(out["channels"]) == 3
    for m, c, row in zip(models, coupling, out["channels"], strict=True):
        assert (m.gain, m.time_constant, m.delay) == (row["gain"], row["time_constant"],
                                                      row["delay"])
        assert m.gain == pytest.approx(52.8, rel=0.25)
        assert c == row["coupling"] and len(c) == 2
        assert all(abs(e["peak"]) > 5 * 0.01 for e in c)


@pytest.mark.parametrize("text, match", [
    ('format = "pfcdob-model"\nversion = 1\n', "format"),
    ('format = "pfcdob-model-bank"\nversion = 1\n', "channel: missing"),
    ('format = "pfcdob-model-bank"\nversion = 1\n[[channel]]\ngain = 1.0\n'
     'time_constant = 0.1\n', "channel\\[0\\].delay: missing"),
    ('format = "pfcdob-model-bank"\nversion = 1\n[[channel]]\ngain = 1.0\n'
     'time_constant = 0.1\ndelay = 0.0\ncolour = 1\n', "channel\\[0\\].colour: unknown"),
    ('format = "pfcdob-model-bank"\nversion = 1\n[[channel]]\ngain = 1.0\n'
     'time_constant = -0.1\ndelay = 0.0\n', "channel\\[0\\]"),
    ('format = "pfcdob-model-bank"\nversion = 1\n[[channel]]\ngain = 1.0\n'
     'time_constant = 0.1\ndelay = 0.0\n[[channel.coupling]]\nchannel = 0\npeak = 0.1\n'
     'time = 1.0\n', "must be another channel"),
    ('format = "pfcdob-model-bank"\nversion = 1\nextra = 2\n', "extra: unknown"),
])
def test_a_bad_model_bank_is_one_clear_error(tmp_path, text, match):
    from pfcdob.modelio import ModelFileError, load_model_bank

    p = tmp_path / "b.toml"
    p.write_text(text)
    with pytest.raises(ModelFileError, match=match):
        load_model_bank(p)


@pytest.mark.parametrize("argv, match", [
    (["--virtual", "--channels", "1"], "--channels must be from 2"),
    (["--virtual", "--channels", "3", "--plot", "x.png"], "--plot: no effect with --channels"),
    (["--virtual", "--channels", "3", "--ts", "0.001"], "--ts: no effect with --channels"),
    (["--plant", "udp://127.0.0.1:9", "--u-min", "-0.1", "--u-max", "0.1", "--channels", "3",
      "--plot", "x.png"], "--plot: no effect with --channels"),
    (["data.csv", "--channels", "3"], "--channels: no effect with a step test from DATA.csv"),
    (["--virtual", "--staircase", "--channels", "2"],
     "give the input levels"),
    (["--virtual", "--staircase", "0.02,0.04", "--channels", "2", "--plot", "x.png"],
     "--plot: no effect with --channels"),
])
def test_identify_channels_refusals_are_one_line(argv, match, capsys, tmp_path, monkeypatch):
    from pfcdob.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["identify", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err, err
