"""The multi-channel real-time loop (pfcdob.hw.multichannel) against independent truth:
an uncoupled hand run in one loop is each finger run alone by the one-channel runner;
a fault on one channel holds that channel alone, and a persistent one puts every
channel safe and says which."""

from __future__ import annotations

import csv
import json
import re
import signal

import numpy as np
import pytest

import pfcdob
from _boards import LineBoard, line, on_a_pty
from _flaky import Flaky as _Flaky
from _unread import assert_refused_as_unread
from pfcdob.cli import main
from pfcdob.hand import Hand
from pfcdob.hw.backends import ReadTimeout, VirtualBackend
from pfcdob.hw.multichannel import VirtualHandBackend, bank_log_columns, run_bank_realtime
from pfcdob.hw.runner import RunConfig, run_realtime
from pfcdob.loop import Step

TS = 0.002
MODEL = pfcdob.FOPDT(52.8, 0.385, 0.068)


def _bank(n, dob=True):
    ctl = pfcdob.PFCDOB(MODEL, TS, 0.1, dob=dob, u_min=-0.3, u_max=0.054)
    return ctl, pfcdob.ControllerBank([ctl] * n)


def _config(**kw):
    kw = {"duration": 1.5, "u_min": -0.3, "u_max": 0.054, **kw}
    return RunConfig(**kw)


@pytest.mark.parametrize("dob", [True, False])
def test_an_uncoupled_hand_in_one_loop_is_each_finger_run_alone(dob, tmp_path):
    """Same kernels, same noise (finger i draws from seed + i), the same fault policy:
    each channel's measurement and command equal the one-channel runner's bit for bit
    (the bank runs each controller's own kernel; the hand's uncoupled fingers are
    BalloonFingers), so the comparison is exact."""
    hand = Hand(3, seed=5, coupled=False)
    ctl, bank = _bank(3, dob)
    refs = [Step(1.0, 0.2), Step(2.0, 0.4), Step(1.5, 0.0)]
    res = run_bank_realtime(bank, VirtualHandBackend(hand), refs, _config(), paced=False,
                            log=tmp_path / "hand.csv")
    assert res.report["stop_reason"] == "completed"
    for i, (p, seed) in enumerate(zip(hand.params, hand.seeds, strict=True)):
        one = run_realtime(ctl, VirtualBackend(pfcdob.BalloonFinger(p, seed=seed)), refs[i],
                           _config(), paced=False)
        assert np.array_equal(res.y[:, i], one.result.y)
        assert np.array_equal(res.u[:, i], one.result.u)
        assert res.report["verdict"]["channels"][i]["ok"] == one.report["verdict"]["ok"]
    rows = list(csv.reader(line for line in (tmp_path / "hand.csv").read_text().splitlines()
                           if not line.startswith("#")))
    assert tuple(rows[0]) == bank_log_columns(3)
    assert len(rows) - 1 == res.report["samples"] == 750
    assert float(rows[200][rows[0].index("y2")]) == res.y[199, 2]


def test_a_short_fault_on_one_channel_holds_that_channel_alone():
    _, bank = _bank(4)
    be = _Flaky(VirtualHandBackend(Hand(4, seed=1)), 2, 300, 5)
    res = run_bank_realtime(bank, be, 1.5, _config(hold_samples=10), paced=False)
    assert res.report["stop_reason"] == "completed"
    assert res.held[300:305, 2].all() and not res.held[:, [0, 1, 3]].any()
    assert np.all(res.u[300:305, 2] == res.u[299, 2])  # the last valid command, held
    assert np.isnan(res.y[300:305, 2]).all()
    assert res.report["faults"][2] == {"nonfinite": 5}
    assert res.report["faults"][0] == {}
    assert res.report["fault_events"] == [
        {"channel": 2, "k": 300, "t": 300 * TS, "fault": "nonfinite", "action": "hold"}]
    # the other channels were controlled through it: their commands moved
    assert np.ptp(res.u[300:305, 0]) > 0


@pytest.mark.parametrize("ch", [1, None])
def test_a_persistent_fault_puts_every_channel_safe_and_says_which(ch):
    _, bank = _bank(3)
    be = _Flaky(VirtualHandBackend(Hand(3, seed=1)), ch, 200, 1000)
    res = run_bank_realtime(bank, be, 1.5, _config(hold_samples=4, safe_command=-0.01),
                            paced=False)
    rep = res.report
    assert rep["samples"] == 205  # held 4, the fifth faulty sample goes safe
    assert np.all(res.u[-1] == -0.01)
    assert rep["safe_command_written"] is True
    if ch is None:
        assert rep["stop_reason"].startswith("every channel: fault: timeout (held 4 samples)")
        assert rep["stopped_by"] == [0, 1, 2]
    else:
        assert rep["stop_reason"].startswith("channel 1: fault: nonfinite (held 4 samples)")
        assert rep["stop_reason"].endswith("to every channel")
        assert rep["stopped_by"] == [1]
        assert np.all(res.u[200:204, 1] == res.u[199, 1])
        others = rep["verdict"]["channels"][0]["reasons"]
        assert others[0] == "stopped early: stopped with channel(s) 1"
    assert rep["verdict"]["ok"] is False


def test_a_run_refuses_a_backend_of_other_channels_and_wrong_references():
    _, bank = _bank(3)
    with pytest.raises(ValueError, match="backend has 2 channel"):
        run_bank_realtime(bank, VirtualHandBackend(Hand(2)), 1.0, _config(), paced=False)
    with pytest.raises(ValueError, match="one reference or 3"):
        run_bank_realtime(bank, VirtualHandBackend(Hand(3)), [1.0, 2.0], _config(),
                          paced=False)


def test_the_url_draws_the_hand_identify_channels_draws():
    """``virtual-hand:N`` with a seed is ``Hand(N, seed=seed)``: the hand that
    ``identify --virtual --channels N --seed S`` identifies."""
    be = VirtualHandBackend.from_url("3", seed=7)
    assert be.plant.params == Hand(3, seed=7).params
    assert be.channels == 3
    with pytest.raises(ValueError, match="from 1 to"):
        VirtualHandBackend.from_url("0")


# -- the command line -----------------------------------------------------------------
def test_cli_runs_a_virtual_hand_per_channel_and_reports_each(tmp_path, capsys):
    log, rep = tmp_path / "h.csv", tmp_path / "h.json"
    code = main(["run", "--plant", "virtual-hand:3", "--duration", "4", "--no-status",
                 "--reference", "step:1:0.5", "--reference", "step:2:0.5", "--reference",
                 "step:1.5:0.5", "--log", str(log), "--report", str(rep), "--quiet"])
    out = capsys.readouterr().out
    d = json.loads(rep.read_text())
    assert d["channels"] == 3 and len(d["verdict"]["channels"]) == 3
    assert code == (0 if d["verdict"]["ok"] else 1)
    for i in range(3):
        assert f"channel {i}: verdict:" in out
    # each channel settled at its own setpoint (the paper's design on each finger)
    for i, target in enumerate((1.0, 2.0, 1.5)):
        v = d["verdict"]["channels"][i]
        assert v["step"]["to"] == target and v["settled"], v
    # pfcdob plot reads the log per channel, with the run's own numbers
    assert main(["plot", str(log)]) == 0
    capsys.readouterr()
    m = json.loads((tmp_path / "h_metrics.json").read_text())
    assert m["channels"] == 3
    for i in range(3):
        assert m["per_channel"][i]["settling_time"] == d["verdict"]["channels"][i][
            "settling_time"]
        assert m["per_channel"][i]["overshoot_pct"] == d["verdict"]["channels"][i][
            "overshoot_pct"]


def test_the_live_status_of_a_hand_is_its_last_samples_arrays(tmp_path):
    """status(t, r, y, u, misses, held) from its own thread: the arrays of N are those the
    run logged at that sample (the loop stores them, the thread reads them). The backend
    waits at sample 100 until the status was shown once, so the check cannot miss it."""
    import threading

    _, bank = _bank(3)
    hand = Hand(3, seed=0)
    shown, seen = threading.Event(), []

    class Waits(VirtualHandBackend):
        k = 0

        def read(self, timeout=0.0):
            self.k += 1
            if self.k == 100:
                assert shown.wait(10)
            return super().read(timeout)

    def status(t, r, y, u, misses, held):
        seen.append((t, r.copy(), y.copy(), u.copy(), misses, held))
        shown.set()

    res = run_bank_realtime(bank, Waits(hand), [Step(1.0)] * 3, _config(), paced=False,
                            status=status, status_interval=0.001)
    assert seen
    for t, r, y, u, misses, held in seen:
        k = int(round(t / TS))
        assert k * TS == t and r.shape == y.shape == u.shape == (3,)
        assert np.array_equal(y, res.y[k]) and np.array_equal(u, res.u[k])
        assert np.all(r == 1.0) and misses >= 0 and held == 0
    with pytest.raises(ValueError, match="status_interval"):
        run_bank_realtime(bank, VirtualHandBackend(Hand(3, seed=0)), [Step(1.0)] * 3,
                          _config(), paced=False, status=status, status_interval=0.0)


def test_cli_status_line_on_a_hand(tmp_path, capsys):
    code = main(["run", "--plant", "virtual-hand:2", "--gain", "52.8", "--time-constant",
                 "0.385", "--delay", "0.068", "--duration", "1.5", "--status",
                 "--no-baseline", "--log", str(tmp_path / "s.csv")])
    err = capsys.readouterr().err
    assert code in (0, 1)
    assert re.search(r"\r  t +[0-9.]+ s  worst channel [01]: error [-+][0-9.]+ N  y +"
                     r"[-0-9.]+ +[-0-9.]+ N  misses \d+  held \d+", err), err


def test_a_hands_untrustworthy_step_tests_are_refused_unless_force_model(tmp_path, capsys):
    """A 0.002 MPa step per channel is too small for the fingers' noise (its fits fail
    their checks, as one finger's do): refused in one line naming the channel and
    --force-model; with --force-model the bank is designed from those fits, every
    channel's findings printed as warnings."""
    args = ["run", "--plant", "virtual-hand:3", "--step-amplitude", "0.002", "--duration",
            "0.2", "--no-baseline", "--no-status"]
    assert main([*args, "--log", str(tmp_path / "a.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "channel 0: identification not trustworthy" in err
    assert "--force-model" in err and not (tmp_path / "a.csv").exists()
    code = main([*args, "--force-model", "--log", str(tmp_path / "b.csv")])
    err = capsys.readouterr().err
    assert code in (0, 1) and (tmp_path / "b.csv").exists()
    for i in range(3):
        assert re.search(rf"warning: identification: channel {i}: step too small for the "
                         r"noise.*\(--force-model given\)", err), err


def test_plot_of_a_faulty_multi_channel_log_counts_each_channels_held_samples(tmp_path,
                                                                            capsys):
    _, bank = _bank(3)
    log = tmp_path / "f.csv"
    be = _Flaky(VirtualHandBackend(Hand(3, seed=1)), 1, 300, 7)
    res = run_bank_realtime(bank, be, 1.5, _config(duration=3.0), paced=False, log=log)
    assert main(["plot", str(log)]) == 0
    capsys.readouterr()
    m = json.loads((tmp_path / "f_metrics.json").read_text())
    held = [c["held_samples"] for c in m["per_channel"]]
    assert held == res.held.sum(axis=0).tolist() == [0, 7, 0]
    for i in range(3):
        v = res.report["verdict"]["channels"][i]
        assert m["per_channel"][i]["settling_time"] == v["settling_time"]


@pytest.mark.parametrize("argv, expect", [
    (["--plant", "virtual-hand:2", "--gain", "50", "--time-constant", "0.4", "--delay",
      "0.07", "--force-model"], "--force-model: no effect with a model given"),
    (["--plant", "virtual-hand:3", "--gain", "50", "--time-constant", "0.4", "--delay", "0.07",
      "--inject", "nan@0.5#3"], "--inject nan...#3: --plant virtual-hand:3 has channels 0 to 2"),
    (["--plant", "virtual-hand:3", "--inject", "timeout@0.5:3#1"],
     "a timeout is of the whole frame: it takes no channel"),
    (["--plant", "virtual", "--gain", "50", "--time-constant", "0.4", "--delay", "0.07",
      "--inject", "nan@0.5#0"], "--inject ...#CH: --plant virtual has one channel"),
    (["--plant", "virtual-hand:2", "--channels", "3"], "virtual-hand:2 has 2 channel(s), "
     "not 3"),
    (["--plant", "serial:/dev/pfcdob-none", "--channels", "2", "--u-min", "0", "--u-max",
      "0.1"], "cannot open serial port '/dev/pfcdob-none'"),  # a hand's port, looked for
    (["--plant", "virtual", "--channels", "2"], "--channels 2: --plant virtual has one"),
    (["--plant", "virtual", "--reference", "1", "--reference", "2"], "--reference given 2 "
     "times"),
    (["--plant", "virtual-hand:3", "--reference", "1", "--reference", "2"],
     "give one (for every channel) or 3"),
    (["--plant", "virtual-hand:0"], "from 1 to 256"),
    (["--plant", "virtual-hand:x"], "from 1 to 256"),
])
def test_cli_refuses_what_a_multi_channel_run_cannot_do_in_one_line(argv, expect, tmp_path,
                                                                    capsys):
    code = main(["run", "--duration", "1", "--no-status", "--log", str(tmp_path / "x.csv"),
                 *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and expect in err, err


@pytest.mark.parametrize("argv", [
    ["check", "--plant", "virtual-hand:2"],
    ["tune", "--plant", "virtual-hand:2", "--out", "{tmp}/t"],
    ["identify", "--plant", "virtual-hand:2"],
    ["identify", "--plant", "virtual-hand:2", "--staircase", "0.02"],
])
def test_one_channel_commands_refuse_a_multi_channel_plant_in_one_line(argv, tmp_path,
                                                                       capsys):
    """The refusal is open_backend's, the one door every command's --plant goes through."""
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "virtual-hand:2: a plant of 2 channels; this command takes one channel" in err, err


# -- the watchdogs of N channels in one call ------------------------------------------
def _scenario(rng, n, ts):
    """A setpoint with jumps and a sinusoid, a response that tracks, oscillates or runs
    away by turns, and bursts of held (NaN) samples: every kind of trip."""
    t = np.arange(n) * ts
    r = 1.0 + np.floor(t / rng.uniform(1.5, 4.0)) % 3 + 0.3 * np.sin(2 * np.pi * 0.7 * t)
    y = r - 0.05 * rng.standard_normal(n)
    for a, b, kind in ((int(n * 0.3), int(n * 0.45), "osc"), (int(n * 0.6), int(n * 0.7),
                                                               "lost")):
        if kind == "osc":
            y[a:b] = r[a:b] + rng.uniform(0.3, 1.0) * np.sign(np.sin(2 * np.pi * 6 * t[a:b]))
        else:
            y[a:b] = r[a:b] - rng.uniform(0.5, 2.0)
    held = np.zeros(n, dtype=bool)
    for _ in range(4):
        a = int(rng.integers(0, n - 400))
        held[a:a + int(rng.integers(50, 400))] = True
    y[held & (rng.random(n) < 0.5)] = np.nan
    return r, y, held


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_watchdog_bank_trips_as_each_channels_own_watchdog(seed):
    """Independent truth: one pfcdob.hw.watchdog.Watchdog per channel, fed the same
    samples. The bank does the same floating-point operations in the same order, so
    the trips (sample, kind, message with its figures) are identical."""
    from pfcdob.hw._watchbank import WatchdogBank
    from pfcdob.hw.watchdog import Watchdog, WatchdogConfig

    rng = np.random.default_rng(seed)
    n, n_ch, ts = 6000, 4, 0.002
    cfg = WatchdogConfig(window=0.5, grace=1.0)
    sig = [_scenario(rng, n, ts) for _ in range(n_ch)]
    R, Y, H = (np.stack([s[j] for s in sig], axis=1) for j in range(3))
    bank = WatchdogBank(ts, n_ch, cfg)
    ones = [Watchdog(ts, cfg) for _ in range(n_ch)]
    for k in range(n):
        bank.update(k, R[k], Y[k], H[k])
        for i, w in enumerate(ones):
            w.update(k, float(R[k, i]), float(Y[k, i]), bool(H[k, i]))
    kinds = set()
    for i, w in enumerate(ones):
        assert bank.events[i] == w.events
        kinds |= {e.kind for e in w.events}
    assert kinds == {"held", "tracking", "oscillation"}  # the scenario trips every kind


# -- the UDP protocol's version-2 frames ----------------------------------------------
def test_a_frame_round_trips_and_every_malformed_one_has_its_reason():
    from pfcdob.hw import wire

    vals = [1.0, -2.5, float("inf")]
    b = wire.encode_frame(wire.COMMAND, 7, 3, 1.25, vals, wire.FLAG_SAFE)
    assert len(b) == wire.frame_size(3) == 28 + 24
    p = wire.decode_frame(b, 3)
    assert (p.kind, p.seq, p.ack, p.time, p.value, p.flags) == (1, 7, 3, 1.25, tuple(vals), 2)
    bad = {
        "size": b[:-1],
        "magic": b"XX" + b[2:],
        "version": wire.encode(wire.COMMAND, 1, 0, 0.0, 1.0),  # a one-channel packet
        "channels": wire.encode_frame(wire.COMMAND, 1, 0, 0.0, [1.0, 2.0]),
        "crc": b[:-1] + bytes([b[-1] ^ 1]),
    }
    for reason, data in bad.items():
        with pytest.raises(wire.PacketError) as exc:
            wire.decode_frame(data, 3)
        assert exc.value.reason == reason, (reason, exc.value)
    with pytest.raises(ValueError, match="1 to 128"):
        wire.encode_frame(wire.COMMAND, 1, 0, 0.0, [])


def test_any_bytes_decode_to_a_frame_or_a_packet_error():
    """Fuzzed: no datagram makes the decoder raise anything else."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from pfcdob.hw import wire

    @settings(max_examples=300, deadline=None)
    @given(st.binary(max_size=80), st.integers(1, 6))
    def check(data, n):
        try:
            wire.decode_frame(data, n)
        except wire.PacketError:
            pass

    check()


@pytest.mark.parametrize("serve_plant", [["--free-run-after", "60", "--channels", "3"]],
                         indirect=True)
def test_a_hand_over_udp_is_the_in_process_hand_until_a_fault(serve_plant, machine_load):
    """Lock-step (the served hand steps once per command frame): until the first fault
    (a late frame on a busy machine) the samples are the in-process hand's, bit for bit;
    whatever the load, every fault is counted and the run ends safe on every channel."""
    from pfcdob.hw.backends import UDPBackend
    from pfcdob.hw.multichannel import virtual_hand

    proc, port = serve_plant
    _, bank = _bank(3)
    backend = UDPBackend.from_url(f"//127.0.0.1:{port}", reset=True, channels=3)
    assert backend.channels == 3 and backend.describe()["protocol_version"] == 2
    refs = [Step(1.0), Step(2.0), Step(1.5)]
    res = run_bank_realtime(bank, backend, refs, _config(duration=2.0))
    _, bank2 = _bank(3)
    ref = run_bank_realtime(bank2, VirtualHandBackend(virtual_hand(3)), refs,
                            _config(duration=2.0), paced=False)
    rep = res.report
    assert rep["stop_reason"] == "completed" or "fault: " in rep["stop_reason"], rep
    assert rep["safe_command_written"]
    faults = sum(sum(c.values()) for c in rep["faults"])
    # the samples in the order run: a skipped period sends no command, so the lock-step
    # hand does not step either, and the setpoints (steps at t = 0) are the same at every k
    first = int(np.flatnonzero(res.held.any(axis=1))[0]) if faults else len(res.t)
    np.testing.assert_array_equal(res.y[:first], ref.y[:first])
    np.testing.assert_array_equal(res.u[:first], ref.u[:first])
    if rep["stop_reason"] == "completed":
        assert rep["timing"]["n"] + rep["timing"]["skipped"] == 1000
    else:  # the fault policy as it promises: hold_samples held, then safe on every channel
        assert np.all(res.u[-1] == 0.0)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=5)
    assert "last command [0.0, 0.0, 0.0] MPa" in out


@pytest.mark.parametrize("serve_plant", [["--free-run-after", "60", "--channels", "2"]],
                         indirect=True)
def test_cli_runs_a_served_hand_over_udp_and_a_one_channel_client_is_told_why(serve_plant,
                                                                            tmp_path,
                                                                            capsys):
    _, port = serve_plant
    url = f"udp://127.0.0.1:{port}"
    common = ["run", "--plant", url, "--duration", "1", "--no-status", "--quiet",
              "--u-min", "-0.3", "--u-max", "0.05", "--gain", "52.8", "--time-constant",
              "0.4", "--delay", "0.07"]
    # a one-channel client: the server ignores its version-1 packets; the error says so
    assert main([*common, "--log", str(tmp_path / "a.csv")]) == 2
    err = capsys.readouterr().err
    assert "a server of N channels ignores it" in err and len(err.strip().splitlines()) == 1
    # a multi-channel plant needs its models: no step test on a real hand (yet)
    rc = main([*common[:-6], "--log", str(tmp_path / "b.csv"), "--channels", "2"])
    assert rc == 2 and "give the channels' models" in capsys.readouterr().err
    rep = tmp_path / "c.json"
    rc = main([*common, "--channels", "2", "--reset-plant", "--log", str(tmp_path / "c.csv"),
               "--report", str(rep), "--reference", "1", "--reference", "2"])
    d = json.loads(rep.read_text())
    assert d["channels"] == 2 and rc in (0, 1)
    assert "channel 1: verdict:" in capsys.readouterr().out
    assert d["safe_command_written"] is True


def test_cli_a_multi_channel_run_reports_its_start_up_time(tmp_path, capsys):
    """As the one-channel run (test_startup): the first paced sample's time after the
    process's launch, in the report and in its printed line."""
    rep = tmp_path / "s.json"
    main(["run", "--plant", "virtual-hand:2", "--duration", "0.2", "--no-status", "--quiet",
          "--gain", "52.8", "--time-constant", "0.4", "--delay", "0.07",
          "--log", str(tmp_path / "s.csv"), "--report", str(rep)])
    startup = json.loads(rep.read_text())["startup_s"]
    assert startup is not None and startup > 0
    assert f"first paced sample {startup:.3f} s after launch" in capsys.readouterr().out


def test_a_channels_verdict_judges_its_step_until_another_channel_steps():
    """What follows another channel's setpoint jump is the coupling (a disturbance), not
    this channel's step response: the step is judged before it, the largest deviation
    after it is reported as ``coupling_deviation``."""
    _, bank = _bank(3)
    refs = [Step(1.0, 0.0), Step(2.0, 2.5), Step(1.5, 5.0)]
    res = run_bank_realtime(bank, VirtualHandBackend(Hand(3, seed=2)), refs,
                            _config(duration=7.5), paced=False)
    v = res.report["verdict"]["channels"]
    assert [c["judged_until"] for c in v] == pytest.approx([2.498, 4.998, 7.498])
    assert v[0]["settled"] and v[1]["settled"]  # each judged over its own 2.5 s
    for i in (0, 1):  # the coupling: the largest deviation after the next finger's step
        y, r = res.y[int(round(v[i]["judged_until"] / TS)) + 1:, i], refs[i].amplitude
        assert v[i]["coupling_deviation"] == pytest.approx(float(np.max(np.abs(r - y))))
    assert v[2]["coupling_deviation"] is None


#: docs/hand.md's and README's example (staggered steps: a finger steps once the one
#: before has settled), run as written; its verdict must be ok
EXAMPLE = ["run", "--plant", "virtual-hand:4", "--model", "bank.toml", "--reference",
           "step:1", "--reference", "step:2:1", "--reference", "step:1.5:2", "--reference",
           "step:1:3", "--duration", "6"]


def test_the_documented_hand_example_runs_with_a_verdict_ok(tmp_path, capsys, monkeypatch):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    flat = " ".join(EXAMPLE)
    for doc in (root / "README.md", root / "docs" / "hand.md"):
        text = " ".join(doc.read_text().replace("\\\n", " ").split())
        assert flat.replace("run ", "pfcdob run ", 1) in text, doc
    monkeypatch.chdir(tmp_path)
    assert main(["identify", "--virtual", "--channels", "4", "--save", "bank.toml"]) == 0
    capsys.readouterr()
    rep = tmp_path / "r.json"
    assert main([*EXAMPLE, "--log", "h.csv", "--no-status", "--quiet", "--report",
                 str(rep)]) == 0, capsys.readouterr().out
    assert json.loads(rep.read_text())["verdict"]["ok"]
    readme = " ".join((root / "README.md").read_text().split())
    assert "pfcdob " + " ".join(FIRMWARE) in readme  # and its firmware, as written
    assert main(FIRMWARE) == 0
    assert "PFCDOB_BANK_CHANNELS 4" in (tmp_path / "fw" / "pfcdob_bank.h").read_text()


#: README's firmware of the documented hand (limits within every finger's range)
FIRMWARE = ["export-c", "--model", "bank.toml", "--tclrt", "0.1", "--u-min", "-0.41",
            "--u-max", "0.17", "--out", "fw/"]


# -- identify --channels on a plant --------------------------------------------------

class _Clock:
    """A clock that moves only when slept on (a paced test run at once)."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        self.now += 1e-6
        return self.now

    def sleep(self, s):
        self.now += s


def _paced_fits(hand):
    """``identify_channels`` on a paced plant (``PacedHand``): every channel at 0.02 MPa."""
    from pfcdob.hand.experiment import identify_channels

    fits = identify_channels(hand, 0.05, held=[0.02] * hand.n, rest=0.5, pulse=2.5)
    return fits, hand


@pytest.mark.parametrize("serve_plant", [["--free-run-after", "60", "--channels", "3"]],
                         indirect=True)
def test_a_hands_step_tests_over_udp_are_the_in_process_hands(serve_plant, machine_load):
    """Lock-step (the served hand steps once per command frame): with every sample read,
    the step tests over UDP fit the models and coupling the same procedure fits on the
    in-process hand, to the last bit. A sample a busy machine did not read in time is
    left out (at most 10 %); the fit then moves by about its own standard error, far
    under 1 % (each fit has about 2750 samples of a 2.4 N response in 0.01 N noise), and
    its dead time, estimated in whole samples, by at most one sample when a sample about
    the response's onset is the one missing. Beside busy processes the server's replies
    can miss their 0.6 ms more often than that (15 % of a channel's samples, seen in a
    loaded suite): more than 10 % unread is refused in one line with the count, as
    promised, and the refusal is checked against what the paced plant counted."""
    from pfcdob.hw.backends import UDPBackend
    from pfcdob.hw.multichannel import virtual_hand
    from pfcdob.hw.steptest import PacedHand

    _, port = serve_plant
    backend = UDPBackend.from_url(f"//127.0.0.1:{port}", reset=True, channels=3)
    paced = PacedHand(backend, TS)
    try:
        got, _ = _paced_fits(paced)
    except ValueError as exc:
        m = re.match(r"channel \d's step test: only (\d+) of 2750 samples read \(", str(exc))
        assert m and int(m.group(1)) < 0.9 * 2750, exc
        assert paced.unread > 0.1 * 2750  # the refusal counts the samples it missed
        return
    finally:
        backend.close()
    clk = _Clock()
    ref, _ = _paced_fits(PacedHand(VirtualHandBackend(virtual_hand(3)), TS, clock=clk,
                                   sleep=clk.sleep))
    for g, r in zip(got, ref, strict=True):
        if paced.unread == 0:
            assert g == r
        else:
            assert abs(g.model.delay - r.model.delay) <= TS * (1 + 1e-9)
            assert g.model.gain == pytest.approx(r.model.gain, rel=0.01)
            assert g.model.time_constant == pytest.approx(r.model.time_constant, rel=0.01)
    # the others held in contact: each pulse moves them (the shared supply), well above
    # the sensor's noise (0.01 N)
    assert all(abs(c["peak"]) > 0.02 for f in ref for c in f.coupling)


def test_a_paced_hand_that_does_not_come_to_rest_is_refused_naming_the_channel():
    from pfcdob.hw.steptest import PacedHand

    class Drifting(VirtualHandBackend):  # channel 1's force creeps up 0.5 N/s
        k = 0

        def read(self, timeout=0.0):
            self.k += 1
            y = super().read(timeout).copy()
            y[1] += 0.5 * self.k * TS
            return y

    clk = _Clock()
    h = Hand(2, seed=1)
    hand = PacedHand(Drifting(h), TS, rest_timeout=2.0, clock=clk, sleep=clk.sleep)
    with pytest.raises(ValueError, match=r"^channel 1: .*not at rest.*drifts \+0\.50\d N/s"):
        hand.reset(h.u_init)  # channel 0 rests there from the start


@pytest.mark.parametrize("serve_plant", [["--free-run-after", "60", "--channels", "2"]],
                         indirect=True)
def test_cli_identifies_a_served_hand_per_channel_and_run_takes_its_bank(serve_plant,
                                                                         tmp_path, capsys):
    _, port = serve_plant
    url = f"udp://127.0.0.1:{port}"
    bank = tmp_path / "bank.toml"
    assert main(["identify", "--plant", url, "--channels", "2", "--no-progress"]) == 2
    assert "--u-min and --u-max" in capsys.readouterr().err  # a real plant's limits
    rc = main(["identify", "--plant", url, "--channels", "2", "--u-min", "-0.3", "--u-max",
               "0.1", "--u0", "0.02", "--save", str(bank), "--no-progress"])
    out, err = capsys.readouterr()
    if rc == 2:  # a busy machine: the served hand missed over 10 % of its replies, refused
        assert_refused_as_unread(err, 2750)
        assert not bank.exists()
        return
    assert rc == 0, err
    assert f"step tests on {url} (2 channels)" in out and "model bank written" in out
    assert "channel 0: K = " in out and "channel 1: K = " in out
    from pfcdob.modelio import load_model_bank

    models, coupling = load_model_bank(bank)
    assert len(models) == 2 and all(40 < m.gain < 60 for m in models)
    assert [[c["channel"] for c in cs] for cs in coupling] == [[1], [0]]  # each the other's
    rc = main(["run", "--plant", url, "--channels", "2", "--model", str(bank), "--u-min",
               "-0.3", "--u-max", "0.05", "--duration", "1", "--no-status", "--quiet",
               "--log", str(tmp_path / "r.csv")])
    assert rc in (0, 1)  # it ran (a verdict), the bank accepted


# -- faults injected per channel -----------------------------------------------------

def test_an_injected_fault_replaces_its_channels_reading_alone():
    """Independent truth: the hand's own readings, read beside the injector's."""
    from pfcdob.hw.backends import FaultInjector, InjectedFault

    class Ramp(VirtualBackend):  # three channels reading k, 10 k, 100 k at read k
        def __init__(self):
            self.k, self.channels = -1, 3

        def read(self, timeout=0.0):
            self.k += 1
            return np.array([1.0, 10.0, 100.0]) * self.k

    inj = FaultInjector(Ramp(), [InjectedFault("nan", 2, 2, channel=1),
                                 InjectedFault("stuck", 3, 3, channel=0),
                                 InjectedFault("range", 3, 1),  # every channel, listed later
                                 InjectedFault("timeout", 7, 1)])
    got = []
    for _ in range(9):
        try:
            got.append(inj.read(0.0).tolist())
        except ReadTimeout:
            got.append("timeout")
    nan = float("nan")
    expect = [[0, 0, 0], [1, 10, 100], [2, nan, 200],
              [2, nan, 1e3],  # channel 0 stuck at its last good reading, 1 NaN (first listed)
              [2, 40, 400], [2, 50, 500], [6, 60, 600], "timeout", [8, 80, 800]]
    for g, e in zip(got, expect, strict=True):
        if e == "timeout":
            assert g == e
        else:
            np.testing.assert_array_equal(g, e)
    # a one-channel reading keeps its kinds, a whole-frame fault wins where it overlaps
    one = FaultInjector(VirtualBackend(pfcdob.BalloonFinger(seed=0)),
                        [InjectedFault("nan", 0, 2), InjectedFault("timeout", 1, 1)])
    assert np.isnan(one.read(0.0))
    with pytest.raises(ReadTimeout):
        one.read(0.0)
    with pytest.raises(ValueError, match="takes no channel"):
        InjectedFault("disconnect", 0, channel=1)
    with pytest.raises(ValueError, match="the backend has channels 0 to 2"):
        FaultInjector(Ramp(), [InjectedFault("nan", 0, channel=3)])
    with pytest.raises(ValueError, match="the backend has one channel"):
        FaultInjector(VirtualBackend(pfcdob.BalloonFinger(seed=0)),
                      [InjectedFault("nan", 0, channel=0)])
    with pytest.raises(ValueError, match="integer >= 0"):
        InjectedFault("nan", 0, channel=-1)


def test_cli_injects_a_fault_on_one_channel_of_a_hand(tmp_path, capsys):
    rep = tmp_path / "r.json"
    rc = main(["run", "--plant", "virtual-hand:3", "--gain", "52.8", "--time-constant",
               "0.385", "--delay", "0.068", "--duration", "1", "--no-status", "--quiet",
               "--inject", "nan@0.5:3#1", "--log", str(tmp_path / "r.csv"), "--report",
               str(rep)])
    d = json.loads(rep.read_text())
    assert rc in (0, 1) and d["stop_reason"] == "completed"
    assert d["faults"] == [{}, {"nonfinite": 3}, {}]
    # the injector counts reads: a period the loop skipped (a busy machine) has none
    (event,) = d["fault_events"]
    assert event["channel"] == 1 and event["k"] >= 250
    from pfcdob.hw.runner import read_log_header

    assert read_log_header(tmp_path / "r.csv")["config"]["backend"]["injected_faults"] == [
        {"kind": "nan", "start": 250, "samples": 3, "channel": 1}]  # the log says what it ran


# -- a hand on a serial line (protocol version 2) ------------------------------------

class HandBoard(LineBoard):
    """A fake board of N channels: the served hand (``virtual_hand(n)``) behind
    version-2 lines, one M2 line per C2/S2 line, the S2 line echoed; with garbage, a
    version-1 line and a line of N - 1 channels mixed in (``version=1``: a one-channel
    board, M lines of channel 0)."""

    commands = (b"C2,", b"S2,")
    repeat_initial = True  # lock-step from the first sample (_boards.LineBoard)

    def __init__(self, fd, n, version=2):
        from pfcdob.hw.multichannel import virtual_hand

        super().__init__(fd)
        self.n, self.version = n, version
        self.hand = virtual_hand(n)

    def output(self):
        return self.hand.output

    def step(self, values):
        return self.hand.step(np.array(values))

    def send(self, y):
        import os

        self.seq += 1
        if self.version == 1:
            data = line("M", self.seq, 0, y[0])
        else:
            data = line("M2", self.seq, 0, *y)
            if self.seq % 50 == 0:  # noise a host must skip: version 1, wrong N, garbage
                data = (line("M", self.seq, 0, 1.0) + b"\xff junk\n"
                        + line("M2", self.seq, 0, *y[:-1]) + data)
        os.write(self.fd, data)


@pytest.fixture
def hand_board(request):
    with on_a_pty(HandBoard, *getattr(request, "param", (3,))) as board_and_path:
        yield board_and_path


def test_a_hand_on_a_serial_line_is_the_in_process_hand_until_a_fault(hand_board,
                                                                       machine_load):
    """Lock-step (one M2 line per C2 line): until the first fault (a line late on a busy
    machine) the samples are the in-process hand's, bit for bit; the noise lines are
    counted and skipped; the run ends on the safe commands, echoed by the board."""
    from pfcdob.hw.backends import SerialBackend
    from pfcdob.hw.multichannel import virtual_hand

    board, path = hand_board
    backend = SerialBackend.from_url(path, channels=3)
    assert backend.channels == 3 and backend.describe()["protocol_version"] == 2
    refs = [Step(1.0), Step(2.0), Step(1.5)]
    _, bank = _bank(3)
    res = run_bank_realtime(bank, backend, refs, _config(duration=0.6, read_timeout=0.0019),
                            paced=False)
    _, bank2 = _bank(3)
    ref = run_bank_realtime(bank2, VirtualHandBackend(virtual_hand(3)), refs,
                            _config(duration=0.6), paced=False)
    rep = res.report
    assert rep["stop_reason"] == "completed" or "fault: " in rep["stop_reason"], rep
    faults = sum(sum(c.values()) for c in rep["faults"])
    first = int(np.flatnonzero(res.held.any(axis=1))[0]) if faults else len(res.t)
    np.testing.assert_array_equal(res.y[:first], ref.y[:first])
    np.testing.assert_array_equal(res.u[:first], ref.u[:first])
    ev = rep["backend_events"]
    n_noise = first // 50
    assert ev.get("unexpected_kind", 0) >= n_noise and ev.get("malformed", 0) >= 2 * n_noise
    assert rep["safe_command_written"] is True  # the board echoed the S2 line
    import time

    time.sleep(0.05)
    last = board.received[-1].decode()
    assert last.startswith("S2,") and [float(v) for v in last.split("*")[0].split(",")[2:]] \
        == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("hand_board", [(3, 1)], indirect=True)
def test_a_one_channel_board_asked_for_channels_is_told_in_one_line(hand_board, tmp_path,
                                                                     capsys):
    _, path = hand_board
    rc = main(["run", "--plant", f"serial:{path}", "--channels", "3", "--gain", "52.8",
               "--time-constant", "0.385", "--delay", "0.068", "--u-min", "-0.3", "--u-max",
               "0.05", "--duration", "0.2", "--no-status", "--log", str(tmp_path / "r.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "no measurement from" in err and "a one-channel board speaks version 1" in err


def test_cli_runs_a_hand_on_a_serial_line(hand_board, tmp_path, capsys):
    _, path = hand_board
    rep = tmp_path / "r.json"
    rc = main(["run", "--plant", f"serial:{path}?channels=3", "--gain", "52.8",
               "--time-constant", "0.385", "--delay", "0.068", "--u-min", "-0.3", "--u-max",
               "0.05", "--duration", "0.5", "--no-status", "--quiet", "--reference", "1",
               "--log", str(tmp_path / "r.csv"), "--report", str(rep)])
    d = json.loads(rep.read_text())
    assert rc in (0, 1) and d["channels"] == 3 and d["safe_command_written"] is True
    from pfcdob.hw.runner import read_log_header

    backend = read_log_header(tmp_path / "r.csv")["config"]["backend"]
    assert backend["protocol_version"] == 2 and backend["channels"] == 3


@pytest.mark.parametrize("scheduled", [False, True])
def test_cli_runs_a_hand_from_one_design_file_for_every_channel(scheduled, tmp_path, capsys):
    """Independent truth: that design's own controller (``Design.controller``), one per
    channel, fed the readings the run logged, gives the commands the run logged, to the
    last bit (the log keeps every float's repr)."""
    from pfcdob.hw.runner import read_log_header
    from pfcdob.modelio import Design, load_design, save_design
    from pfcdob.models import ModelMap

    model = (ModelMap([1.0, 2.0], [MODEL, pfcdob.FOPDT(45.0, 0.4, 0.068)]) if scheduled
             else MODEL)
    path = tmp_path / "d.toml"
    save_design(path, Design(model, TS, 0.12, dob=True, cutoff_hz=5.0, u_min=-0.3,
                             u_max=0.054, rate_limit=2.0,
                             schedule="measurement" if scheduled else "setpoint"))
    log = tmp_path / "r.csv"
    rc = main(["run", "--plant", "virtual-hand:3", "--design", str(path), "--duration", "0.3",
               "--no-status", "--log", str(log), "--reference", "1.5"])
    err = capsys.readouterr().err
    assert rc in (0, 1), err
    assert f"design file {path} (every channel)" in err
    header = read_log_header(log)
    assert header["config"]["design"] == str(path)
    assert header["config"]["tclrt"] == 0.12 and header["config"]["cutoff_hz"] == 5.0
    with log.open() as fh:
        rows = list(csv.DictReader(ln for ln in fh if not ln.startswith("#")))
    u = np.array([[float(r[f"u{i}"]) for i in range(3)] for r in rows])
    # the same design's controllers on the same hand, un-paced, fed the readings the run
    # logged: the commands are the run's, sample for sample
    d = load_design(path)
    bank = pfcdob.ControllerBank([d.controller() for _ in range(3)])
    y = np.array([[float(r[f"y{i}"]) for i in range(3)] for r in rows])
    bank.reset(u0=0.0, y0=y[0])  # the run's bumpless start (safe command 0)
    ref = np.array([bank.step(np.full(3, 1.5), row).copy() for row in y])
    np.testing.assert_array_equal(u, np.clip(ref, -0.3, 0.054))


@pytest.mark.parametrize("flags, baseline", [([], True), (["--no-baseline"], False)])
def test_a_hands_run_has_the_empty_loop_baseline_unless_no_baseline(flags, baseline, tmp_path,
                                                                    capsys):
    """As for one channel: the empty paced loop beside the run, in its own process, and
    the misses the loop added; --no-baseline leaves it out (it was refused)."""
    rep = tmp_path / "r.json"
    code = main(["run", "--plant", "virtual-hand:2", "--gain", "50", "--time-constant", "0.4",
                 "--delay", "0.07", "--duration", "0.6", "--reference", "step:1:0.1",
                 "--no-status", "--log", str(tmp_path / "h.csv"), "--report", str(rep),
                 *flags])
    out = capsys.readouterr().out
    assert code in (0, 1), out
    doc = json.loads(rep.read_text())
    if baseline:
        bl, tm = doc["baseline"], doc["timing"]
        # the empty loop's 0.6 s: every deadline waited for or skipped (a busy machine)
        assert bl is not None and bl["n"] > 0 and bl["n"] + bl["skipped"] == 300, bl
        assert doc["added_misses"] == tm["deadline_misses"] - bl["deadline_misses"]
        assert "empty loop" in out and "misses added by the controller" in out
    else:
        assert doc["baseline"] is None and "added_misses" not in doc
        assert "empty loop" not in out


@pytest.mark.parametrize("schedule", ["setpoint", "measurement"])
def test_cli_schedules_every_channel_over_one_model_map_file(schedule, tmp_path, capsys):
    """``--model MAP.toml --schedule S`` on a hand (refused before): every channel
    scheduled over the map. Independent truth: a scheduled ``PFCDOB`` per channel built
    from the map, fed the logged readings, gives the logged commands to the last bit."""
    from pfcdob.hw.runner import read_log_header
    from pfcdob.modelio import save_model_map
    from pfcdob.models import ModelMap

    mm = ModelMap([1.0, 2.0], [MODEL, pfcdob.FOPDT(45.0, 0.4, 0.068)])
    path, log = tmp_path / "map.toml", tmp_path / "r.csv"
    save_model_map(path, mm)
    rc = main(["run", "--plant", "virtual-hand:2", "--model", str(path), "--schedule",
               schedule, "--tclrt", "0.12", "--cutoff-hz", "5", "--u-min", "-0.3",
               "--u-max", "0.054", "--duration", "0.3", "--no-status", "--no-baseline",
               "--log", str(log), "--reference", "1.5"])
    err = capsys.readouterr().err
    assert rc in (0, 1), err
    assert f"scheduled on the {schedule} over 2 levels (model map file {path}" in err
    model = read_log_header(log)["model"]
    assert model["schedule"] == schedule and model["map"]["forces"] == [1.0, 2.0]
    with log.open() as fh:
        rows = list(csv.DictReader(ln for ln in fh if not ln.startswith("#")))
    u = np.array([[float(r[f"u{i}"]) for i in range(2)] for r in rows])
    y = np.array([[float(r[f"y{i}"]) for i in range(2)] for r in rows])
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(mm, TS, 0.12, cutoff_hz=5.0, u_min=-0.3,
                                                u_max=0.054, schedule=schedule)
                                  for _ in range(2)])
    bank.reset(u0=0.0, y0=y[0])
    ref = np.array([bank.step(np.full(2, 1.5), row).copy() for row in y])
    np.testing.assert_array_equal(u, np.clip(ref, -0.3, 0.054))


def test_cli_refuses_schedule_with_one_model_per_channel(tmp_path, capsys):
    rc = main(["run", "--plant", "virtual-hand:2", "--gain", "50", "--time-constant", "0.4",
               "--delay", "0.07", "--schedule", "measurement", "--duration", "0.3",
               "--no-status", "--log", str(tmp_path / "r.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--schedule: " in err and "nothing to schedule" in err, err
    assert "\n" not in err and not (tmp_path / "r.csv").exists()


@pytest.mark.parametrize("schedule", [False, True])
@pytest.mark.parametrize("kind, message", [
    ("missing", "no such model, model map or model bank file"),
    ("json", "not valid TOML"),
    ("design", "format: expected 'pfcdob-model', 'pfcdob-model-map' or "
               "'pfcdob-model-bank', got 'pfcdob-design'"),
    ("bank-of-3", "a bank of 3 channel(s); the plant has 2"),
])
def test_a_hands_model_file_is_read_once_by_its_format(tmp_path, capsys, kind, message,
                                                      schedule):
    """A hand's ``--model`` is a model, a map or a bank, read by one reader: a file that is
    none of them gets that reader's one line, with or without ``--schedule`` (a missing
    file gave "nothing to schedule" with it, "no such model bank file" without)."""
    from pfcdob.modelio import Design, save_design, save_model_bank

    path = tmp_path / "m.toml"
    if kind == "json":
        path.write_text('{"gain": 50}\n')
    elif kind == "design":
        save_design(path, Design(pfcdob.FOPDT(50.0, 0.4, 0.07)))
    elif kind == "bank-of-3":
        save_model_bank(path, [pfcdob.FOPDT(50.0, 0.4, 0.07)] * 3)
    argv = ["run", "--plant", "virtual-hand:2", "--model", str(path), "--duration", "0.3",
            "--no-status", "--log", str(tmp_path / "r.csv")]
    rc = main(argv + (["--schedule", "measurement"] if schedule else []))
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and "\n" not in err, err
    assert not (tmp_path / "r.csv").exists()
