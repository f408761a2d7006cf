"""The run's control channel (pfcdob.hw.control): the samples it publishes are the
run's own, every one in order; safe-stop is acknowledged after the safe command;
the socket is private; bad paths and commands are refused."""

from __future__ import annotations

import json
import socket
import stat
import threading
import time

import numpy as np
import pytest

import pfcdob
from pfcdob.hw import runner as rt
from pfcdob.hw.backends import VirtualBackend
from pfcdob.hw.control import ControlChannel, ControlChannelError

TS = 0.002


def _ctl():
    finger = pfcdob.BalloonFinger(seed=0)
    model = pfcdob.FOPDT(52.82, 0.385, 0.068)
    return (pfcdob.PFCDOB(model, TS, 0.1, cutoff_hz=2.0, u_min=finger.u_min,
                          u_max=finger.u_max), finger)


class Client:
    """A channel client reading JSON lines on a thread of its own."""

    def __init__(self, path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(str(path))
        self.messages: list[dict] = []
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.sock.makefile("rb"):
            self.messages.append(json.loads(line))

    def send(self, text: bytes):
        self.sock.sendall(text)

    def wait(self, kind, timeout=20.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.messages:
                if m["type"] == kind:
                    return m
            time.sleep(0.01)
        raise AssertionError(f"no {kind!r} message")


def _config(duration):
    return rt.RunConfig(ts=TS, duration=duration, u_min=-0.41, u_max=0.18)


def _run_in_thread(channel, duration, paced=True):
    ctl, finger = _ctl()
    out = {}

    def go():
        out["res"] = rt.run_realtime(ctl, VirtualBackend(finger), pfcdob.Step(2.0),
                                     _config(duration), paced=paced, baseline=False,
                                     control=channel)

    t = threading.Thread(target=go)
    return t, out


def test_published_samples_are_the_runs_own_every_one_in_order(tmp_path):
    path = tmp_path / "c.sock"
    ch = ControlChannel(path)
    ch.open()
    assert stat.S_IMODE(path.lstat().st_mode) == 0o600 and stat.S_ISSOCK(path.lstat().st_mode)
    client = Client(path)
    t, out = _run_in_thread(ch, 1.0)
    time.sleep(0.1)  # the client is connected before the first sample
    t.start()
    t.join(30)
    end = client.wait("end")
    res = out["res"].result
    samples = [m for m in client.messages if m["type"] == "samples"]
    assert client.messages[0]["type"] == "hello" and client.messages[0]["ts"] == TS
    k = np.concatenate([m["k0"] + np.arange(len(m["t"])) for m in samples])
    np.testing.assert_array_equal(k, np.arange(len(res.t)))  # none lost, none repeated
    # each at its own time (a run that skipped periods on a busy machine included)
    np.testing.assert_allclose([t for m in samples for t in m["t"]], res.t, atol=1e-6)
    for key, col in (("y", res.y), ("u", res.u), ("d_hat", res.d_hat), ("r", res.r)):
        got = np.array([np.nan if v is None else v for m in samples for v in m[key]])
        np.testing.assert_allclose(got, col, rtol=0, atol=1e-6)  # sent to 6 decimals, nan: null
    assert end["stop_reason"] == "completed" and end["samples"] == len(res.t)
    rep = out["res"].report
    assert end["held"] == 0 and end["faults"] == rep["faults"] == {}
    assert end["log"] is None  # run without a log
    assert not path.exists()  # removed when the run ends


def test_safe_stop_is_acknowledged_after_the_safe_command(tmp_path):
    path = tmp_path / "c.sock"
    ch = ControlChannel(path)
    ch.open()
    client = Client(path)
    t, out = _run_in_thread(ch, 30.0)
    t.start()
    client.wait("samples")
    client.send(b'{"cmd": "nonsense"}\nnot json\n')
    client.send(b'{"cmd": "safe')  # a command in two pieces
    time.sleep(0.1)
    client.send(b'_stop"}\n')
    ack = client.wait("ack", timeout=5.0)
    t.join(30)
    rep = out["res"].report
    assert ack["state"] == "safe" and ack["safe_command_written"] is True
    assert rep["stop_reason"] == ack["stop_reason"] == ("safe-stop requested on the control "
                                                         "channel")
    assert rep["samples"] < 30.0 / TS
    errors = [m for m in client.messages if m["type"] == "error"]
    assert len(errors) == 2 and "unknown command" in errors[0]["message"]
    assert rep["safe_command_written"] is True


def test_bad_paths_are_refused_and_a_stale_socket_is_replaced(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ControlChannelError, match="not a socket"):
        ControlChannel(f).open()
    with pytest.raises(ControlChannelError, match="too long"):
        ControlChannel(tmp_path / ("x" * 120)).open()
    with pytest.raises(ControlChannelError, match="No such file"):
        ControlChannel(tmp_path / "missing" / "c.sock").open()
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # a socket file no one listens on, as a crashed run leaves it
    ch = ControlChannel(stale)
    ch.open()
    with pytest.raises(ControlChannelError, match="another run is listening"):
        ControlChannel(stale).open()
    ch.close()
    assert not stale.exists()
    with pytest.raises(ValueError, match="interval"):
        ControlChannel(stale, interval=0)


def test_a_client_that_never_reads_does_not_hold_up_the_run(tmp_path):
    """Its socket fills (1.2 MB of samples against a 4 kB receive buffer); the channel
    never blocks on it, so the run completes (a blocking send would hang here)."""
    path = tmp_path / "c.sock"
    ch = ControlChannel(path, interval=0.001)
    ch.open()
    lazy = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lazy.connect(str(path))  # and never reads
    t, out = _run_in_thread(ch, 40.0, paced=False)
    t.start()
    t.join(60)
    assert out["res"].report["stop_reason"] == "completed"
    lazy.close()


def test_cli_run_control_refuses_a_bad_path(tmp_path, capsys):
    from pfcdob.cli import main

    f = tmp_path / "file"
    f.write_text("x")
    assert main(["run", "--plant", "virtual", "--duration", "0.5", "--log",
                 str(tmp_path / "r.csv"), "--control", str(f), "--no-status"]) == 2
    assert "not a socket" in capsys.readouterr().err
    assert not (tmp_path / "r.csv").exists()


def test_the_end_message_gives_the_held_samples_the_faults_and_the_log(tmp_path):
    """What the studio shows when a run ends: its stop reason, held samples, fault counts
    by kind and log path, the report's own numbers."""
    from pfcdob.hw.backends import FaultInjector, parse_fault

    path, log = tmp_path / "c.sock", tmp_path / "run.csv"
    ch = ControlChannel(path)
    ch.open()
    client = Client(path)
    ctl, finger = _ctl()
    backend = FaultInjector(VirtualBackend(finger), [parse_fault("timeout@0.3:3", TS)])
    res = rt.run_realtime(ctl, backend, pfcdob.Step(2.0), _config(0.6), paced=False,
                          baseline=False, control=ch, log=log)
    end = client.wait("end")
    rep = res.report
    assert end["faults"] == rep["faults"] == {"timeout": 3}
    assert end["held"] == int(np.count_nonzero(res.extra["action"] == "hold")) == 3
    assert end["log"] == str(log) and end["stop_reason"] == rep["stop_reason"] == "completed"


def test_a_run_that_skips_periods_publishes_each_sample_at_its_own_time(tmp_path):
    """A freeze makes the pacer skip periods 51 and 52 (tests/test_runner.py): the channel
    sends the samples run, each with its own t, y, u (it sent the grid's first n rows:
    NaN rows for the skipped periods, and the run's last samples never)."""
    from test_runner import FakeClock, Freezing

    path = tmp_path / "c.sock"
    ch = ControlChannel(path)
    ch.open()
    client = Client(path)
    ctl, finger = _ctl()
    clk = FakeClock()
    be = Freezing(VirtualBackend(finger), clk, {50: 0.0071})
    res = rt.run_realtime(ctl, be, pfcdob.Step(2.0), _config(0.4), baseline=False,
                          control=ch, clock=clk, sleep=clk.sleep)
    client.wait("end")
    assert res.report["timing"]["skipped"] == 2
    samples = [m for m in client.messages if m["type"] == "samples"]
    t = np.array([v for m in samples for v in m["t"]])
    y = np.array([v for m in samples for v in m["y"]], dtype=float)
    np.testing.assert_allclose(t, res.result.t, atol=1e-6)
    np.testing.assert_allclose(y, res.result.y, atol=1e-6)
    assert np.isfinite(y).all()


# -- a multi-channel run's channel ------------------------------------------------------

def _bank_run_in_thread(channel, backend, duration, **cfg):
    from pfcdob.hw.multichannel import run_bank_realtime

    model = pfcdob.FOPDT(52.8, 0.385, 0.068)
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(model, TS, 0.1, u_min=-0.3, u_max=0.054)]
                                 * backend.channels)
    out = {}

    def go():
        out["res"] = run_bank_realtime(bank, backend, [1.0, 1.5, 2.0], rt.RunConfig(
            ts=TS, duration=duration, u_min=-0.3, u_max=0.054, **cfg), control=channel)

    return threading.Thread(target=go), out


def test_a_hands_samples_are_published_per_channel_and_a_safe_stop_stops_every_one(tmp_path):
    """Independent truth: the run's own result (every sample of every channel, in order);
    a safe stop puts every channel safe and is acknowledged."""
    from pfcdob.hand import Hand
    from pfcdob.hw.multichannel import VirtualHandBackend

    path = tmp_path / "c.sock"
    ch = ControlChannel(path)
    ch.open()
    client = Client(path)
    be = VirtualHandBackend(Hand(3, seed=1))
    t, out = _bank_run_in_thread(ch, be, 30.0)
    time.sleep(0.1)  # connected before the first sample
    t.start()
    hello = client.wait("hello")
    while sum(len(m["t"]) for m in client.messages if m["type"] == "samples") < 300:
        time.sleep(0.01)
    client.send(b'{"cmd": "safe_stop"}\n')
    ack = client.wait("ack", timeout=5.0)
    t.join(30)
    end = client.wait("end")
    res = out["res"]
    assert hello["channels"] == 3 and ack["state"] == "safe"
    assert res.report["stop_reason"] == end["stop_reason"] == ack["stop_reason"]
    assert res.report["safe_command_written"] is True is ack["safe_command_written"]
    assert np.all(be.last_command == 0.0)  # the safe command on every channel of the hand
    samples = [m for m in client.messages if m["type"] == "samples"]
    k = np.concatenate([m["k0"] + np.arange(len(m["t"])) for m in samples])
    np.testing.assert_array_equal(k, np.arange(len(res.t)))  # none lost, none repeated
    np.testing.assert_allclose([v for m in samples for v in m["t"]], res.t, atol=1e-6)
    for key, col in (("y", res.y), ("u", res.u), ("r", res.r)):
        assert all(len(m[key]) == 3 for m in samples)  # a list per channel
        got = np.array([[np.nan if v is None else v for m in samples for v in m[key][c]]
                        for c in range(3)]).T
        np.testing.assert_allclose(got, col, rtol=0, atol=1e-6)  # sent to 6 decimals
    assert end["channels"] == 3 and end["stopped_by"] == []
    assert end["held_per_channel"] == [0, 0, 0] and end["faults_per_channel"] == [{}, {}, {}]


def test_a_hands_end_says_which_channel_stopped_it_and_each_ones_counts(tmp_path):
    from _flaky import Flaky
    from pfcdob.hand import Hand
    from pfcdob.hw.multichannel import VirtualHandBackend

    path = tmp_path / "c.sock"
    ch = ControlChannel(path)
    ch.open()
    client = Client(path)
    t, out = _bank_run_in_thread(ch, Flaky(VirtualHandBackend(Hand(3, seed=1)), 1, 300),
                                 10.0, hold_samples=4)  # channel 1 NaN from read 300 on
    time.sleep(0.1)
    t.start()
    t.join(30)
    end = client.wait("end")
    rep = out["res"].report
    assert end["stop_reason"] == rep["stop_reason"]
    assert end["stop_reason"].startswith("channel 1: fault: nonfinite (held 4 samples)")
    assert end["stopped_by"] == rep["stopped_by"] == [1]
    assert end["faults_per_channel"] == [{}, {"nonfinite": 5}, {}] == rep["faults"]
    assert end["faults"] == {"nonfinite": 5}
    # held: channel 1's four, then the safe sample of every channel
    held = out["res"].held.sum(axis=0).tolist()
    assert end["held_per_channel"] == held and held[1] == 5 and held[0] == held[2] == 1
    assert end["held"] == 5  # samples with a channel held: channel 1's four, the safe one
