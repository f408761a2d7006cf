"""Backends: UDP against ``pfcdob serve-plant`` on loopback, bad packets, serial on a pty.

Only 127.0.0.1 is used; every server, thread and subprocess is stopped by its test.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import pfcdob
from _boards import LineBoard, line, on_a_pty
from pfcdob.hw import runner as rt
from pfcdob.hw import wire as proto
from pfcdob.hw.backends import (
    BackendError,
    PlantServer,
    ReadTimeout,
    SerialBackend,
    UDPBackend,
    VirtualBackend,
    serial_checksum,
)

TS = 0.002
# the model the virtual finger identifies to (its own step test, as reproduce does it)
MODEL = pfcdob.fit_fopdt(
    *pfcdob.step_test(pfcdob.BalloonFinger(seed=0), 0.05)).rounded_model(0.002)
FINGER = pfcdob.BalloonFinger(seed=0)


def controller(dob: bool = True) -> pfcdob.PFCDOB:
    return pfcdob.PFCDOB(MODEL, 0.002, 0.1, dob=dob, u_min=FINGER.u_min, u_max=FINGER.u_max)


def config(**kw) -> rt.RunConfig:
    base = {"ts": 0.002, "duration": 1.0, "u_min": FINGER.u_min, "u_max": FINGER.u_max,
            "hold_samples": 10}
    base.update(kw)
    return rt.RunConfig(**base)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from pfcdob.cli import main; "
            "sys.exit(main(sys.argv[1:]))", *args]


@pytest.fixture
def server():
    srv = PlantServer(pfcdob.BalloonFinger(seed=0))
    srv.start_thread()
    try:
        yield srv
    finally:
        srv.stop()


# -- UDP ---------------------------------------------------------------------
# lock-step: the served finger steps once per command, never on its own, so a late
# command on a busy machine does not let the plant run on (what the comparison below needs)
@pytest.mark.parametrize("serve_plant", [["--free-run-after", "60"]], indirect=True)
def test_udp_loop_against_serve_plant_matches_the_simulation(serve_plant, machine_load):
    proc, port = serve_plant
    backend = UDPBackend("127.0.0.1", port, reset=True)
    res = rt.run_realtime(controller(), backend, pfcdob.Step(2.0), config(duration=3.0))
    sim = pfcdob.simulate(controller(), pfcdob.BalloonFinger(seed=0), pfcdob.Step(2.0), 3.0)
    rep = res.report
    # completed, or (the server starved past hold_samples on a busy machine) stopped by
    # the fault policy as it promises: after exactly hold_samples held samples, then safe
    assert rep["stop_reason"] == "completed" or rep["stop_reason"].startswith("fault: "), rep
    assert rep["safe_command_written"]
    tm = rep["timing"]
    for key in ("period_mean", "period_jitter_std", "period_jitter_max", "lateness_p50",
                "lateness_p99", "lateness_max", "compute_p50", "compute_p99", "compute_max",
                "deadline_misses", "skipped"):
        assert key in tm and tm[key] is not None
    # what the runner promises whatever the machine's load: every period run or counted
    # as skipped, every sample it ran logged at its own time, every fault counted and
    # flagged on its sample, a held sample holds the last command
    fault, action = res.extra["fault"], res.extra["action"]
    assert tm["n"] == len(res.result) == len(fault) == rep["samples"] > 0
    if rep["stop_reason"] == "completed":
        assert tm["n"] + tm["skipped"] == 1500
    else:
        assert list(action[-11:]) == ["hold"] * 10 + ["safe"]
    assert int(np.count_nonzero(fault != "")) == sum(rep["faults"].values())
    held = np.flatnonzero(action == "hold")
    assert set(held) <= set(np.flatnonzero(fault != ""))
    assert np.all(res.result.u[held] == res.result.u[np.maximum(held - 1, 0)])
    assert np.all(np.isfinite(res.result.u))
    # lock-step (the served finger steps once per command, and RESET restarts it as built):
    # until the first fault the samples run are the simulation itself, bit for bit; a
    # skipped period sends no command, so it does not break this (the Step setpoint is
    # the same at every k > 0)
    first = int(np.flatnonzero(fault != "")[0]) if rep["faults"] else len(fault)
    np.testing.assert_array_equal(res.result.y[:first], sim.y[:first])
    np.testing.assert_array_equal(res.result.u[:first], sim.u[:first])
    # the server applied the safe command last
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=5)
    assert "last command 0.0 MPa" in out


def _fake_server():
    """A bare UDP socket that answers the backend's HELLO once (in a thread)."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(2.0)
    peer: dict[str, tuple] = {}

    def answer():
        data, addr = srv.recvfrom(2048)
        peer["addr"] = addr
        hello = proto.decode(data)
        srv.sendto(proto.encode(proto.MEASUREMENT, 1, hello.seq, 0.0, 0.5), addr)

    th = threading.Thread(target=answer, daemon=True)
    th.start()
    return srv, th, peer


def test_udp_bad_packets_are_counted_and_ignored():
    srv, th, peer = _fake_server()
    try:
        b = UDPBackend("127.0.0.1", srv.getsockname()[1])
        th.join(2)
        assert b.read(0.01) == 0.5
        addr = peer["addr"]

        def meas(seq, value, ack=None):
            return proto.encode(proto.MEASUREMENT, seq, b._seq if ack is None else ack, 0.0,
                                value)

        good = meas(2, 1.25)
        for data in (good[:-3],                      # truncated
                     good + b"x" * 100,              # oversized
                     b"\x00" * proto.PACKET_SIZE,    # garbage
                     good[:20] + b"\xff" + good[21:],  # corrupted (crc)
                     proto.encode(proto.COMMAND, 9, 0, 0.0, 9.0),  # wrong direction
                     good):
            srv.sendto(data, addr)
        assert b.read(0.5) == 1.25
        srv.sendto(good, addr)       # duplicated
        srv.sendto(meas(5, 3.0), addr)
        srv.sendto(meas(4, 2.0), addr)  # reordered (older than 5)
        time.sleep(0.05)
        assert b.read(0.5) == 3.0
        with pytest.raises(ReadTimeout):
            b.read(0.005)            # nothing fresh: a missed packet
        ev = b.events
        assert ev["truncated"] == 1 and ev["oversized"] == 1
        assert ev["malformed_magic"] == 1 and ev["malformed_crc"] == 1
        assert ev["unexpected_kind"] == 1 and ev["duplicate"] == 1
        assert ev["reordered"] == 1 and ev["lost"] == 2  # seq 3 never came; 4 came late
        foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        foreign.sendto(meas(6, 7.0), ("127.0.0.1", b.sock.getsockname()[1]))
        foreign.close()
        time.sleep(0.05)
        with pytest.raises(ReadTimeout):
            b.read(0.005)
        assert b.events["foreign"] == 1
        b.close()
        with pytest.raises(BackendError):
            b.read(0.001)
    finally:
        srv.close()


def test_udp_backend_without_a_server_is_a_clear_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(BackendError, match="no answer"):
        UDPBackend("127.0.0.1", port, connect_timeout=0.1)
    with pytest.raises(ValueError, match="port"):
        UDPBackend("127.0.0.1", 0)


def _recv_ack(sock, ack, limit=200):
    """Receive measurements until one acknowledges ``ack`` (bounded by count and timeout)."""
    for _ in range(limit):
        p = proto.decode(sock.recv(2048))
        if p.ack >= ack:
            return p.ack
    raise AssertionError(f"no packet acknowledged {ack}")


def test_plant_server_survives_garbage_and_replays(server):
    host, port = server.address
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(2.0)
    try:
        for data in (b"", b"hello", b"\x00" * 34, b"x" * 5000,
                     proto.encode(proto.MEASUREMENT, 1, 0, 0.0, 0.0)):
            s.sendto(data, (host, port))
        s.sendto(proto.encode(proto.HELLO, 1, 0, 0.0, 0.0), (host, port))
        p = proto.decode(s.recv(2048))
        assert p.kind == proto.MEASUREMENT and p.ack == 1
        cmd = proto.encode(proto.COMMAND, 2, p.seq, 0.0, 0.05)
        s.sendto(cmd, (host, port))
        # the server also sends measurements on its own when commands are late (a
        # loaded machine): wait for the one that acknowledges this command
        assert _recv_ack(s, 2) == 2
        s.sendto(cmd, (host, port))                                        # duplicate
        s.sendto(proto.encode(proto.COMMAND, 3, 0, 0.0, math.nan), (host, port))  # NaN
        assert _recv_ack(s, 3) == 3
        ev = server.events
        assert ev["truncated"] == 2 and ev["malformed_magic"] == 1 and ev["oversized"] == 1
        assert ev["unexpected_kind"] == 1 and ev["duplicate"] == 1
        assert ev["nonfinite_command"] == 1
        assert server.commands[-2:] == [0.05, 0.05]  # NaN never reaches the plant
    finally:
        s.close()


def test_udp_server_gone_midrun_times_out_holds_then_goes_safe(server, tmp_path):
    backend = UDPBackend("127.0.0.1", server.address[1])

    def progress(k):
        if k == 200:
            server.stop()

    res = rt.run_realtime(controller(), backend, 2.0,
                          config(hold_samples=5, read_timeout=0.0019), paced=False,
                          progress=progress, log=tmp_path / "gone.csv")
    rep = res.report
    assert rep["stop_reason"].startswith("fault: timeout")
    actions = list(res.extra["action"])
    assert actions[-6:] == ["hold"] * 5 + ["safe"]
    assert rep["faults"]["timeout"] >= 6
    log = pfcdob.ClosedLoopResult.from_csv(tmp_path / "gone.csv")
    assert len(log) == len(actions)


def test_cli_run_sigterm_sends_the_safe_command_over_udp(server, tmp_path):
    port = server.address[1]
    proc = subprocess.Popen(_cli("run", "--plant", f"udp://127.0.0.1:{port}", "--duration",
                                 "30", "--no-baseline", "--gain", "38.05", "--time-constant",
                                 "0.4233", "--delay", "0.044", "--safe-command", "-0.05",
                                 "--u-min=-0.41", "--u-max", "0.18",
                                 "--log", str(tmp_path / "t.csv")),
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        # the child's start-up on a fresh or busy machine: a generous wait, left when met
        t_end = time.monotonic() + 120
        while server.events["commands"] < 200 and time.monotonic() < t_end \
                and proc.poll() is None:
            time.sleep(0.02)
        assert server.events["commands"] >= 200
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert "stop: SIGTERM" in out
    t_end = time.monotonic() + 5  # the server thread takes the last datagram when it runs
    while server.last_command != -0.05 and time.monotonic() < t_end:
        time.sleep(0.01)
    assert server.last_command == -0.05 and server.last_flags & proto.FLAG_SAFE
    assert rt.read_log_header(tmp_path / "t.csv")["report"]["stop_reason"] == "SIGTERM"


def test_cli_unknown_plant_and_udp_without_server(capsys):
    from pfcdob.cli import main

    assert main(["run", "--plant", "tcp://x"]) == 2
    assert "--plant" in capsys.readouterr().err


# -- serial ------------------------------------------------------------------
_line = line


class Board(LineBoard):
    """A fake microcontroller: the virtual finger behind the serial line protocol, one
    M line per C line, with garbage mixed in (its streamed initial lines repeat one seq:
    ``LineBoard.repeat_initial``, as the lock-step comparison needs)."""

    repeat_initial = True

    def __init__(self, fd: int, garbage: bool = True, echo_safe: bool = True) -> None:
        super().__init__(fd, echo_safe)  # acknowledge an S line by sending it back
        self.finger = pfcdob.BalloonFinger(seed=0)
        self.garbage = garbage

    def output(self) -> float:
        return self.finger.output

    def step(self, values: list[float]) -> float:
        return self.finger.step(values[0])

    def send(self, y: float) -> None:
        self.seq += 1
        data = _line("M", self.seq, 0, y)
        if self.garbage and self.seq % 50 == 0:
            data = (b"\xff\xfe garbage\n" + b"M,1,2,3*00\n" + b"Z" * 100 + b"\n"
                    + _line("M", self.seq - 2, 0, 99.0) + data)
        os.write(self.fd, data)


@pytest.fixture
def pty_board():
    with on_a_pty(Board) as board_and_path:
        yield board_and_path


def test_serial_backend_on_a_pty_matches_the_simulation(pty_board, machine_load):
    board, path = pty_board
    backend = SerialBackend(path)
    res = rt.run_realtime(controller(), backend, 2.0,
                          config(duration=0.6, read_timeout=0.0019), paced=False)
    sim = pfcdob.simulate(controller(), pfcdob.BalloonFinger(seed=0), 2.0, 0.6)
    rep = res.report
    # completed, or (a board thread starved past hold_samples on a busy machine) stopped by
    # the fault policy as it promises: after exactly hold_samples held samples, then safe
    assert rep["stop_reason"] == "completed" or rep["stop_reason"].startswith("fault: "), rep
    ev = rep["backend_events"]
    n_garbage = len(res.result) // 50
    assert ev["malformed"] >= n_garbage and ev["checksum"] >= n_garbage
    assert ev.get("oversized", 0) >= n_garbage and ev.get("reordered", 0) >= n_garbage
    # what the runner promises whatever the machine's load: every sample logged, every
    # fault counted and flagged on its sample, a held sample holds the last command, and
    # until the first fault the loop is the simulation itself (lock-step: one M per C)
    fault = res.extra["fault"]
    n = 300 if rep["stop_reason"] == "completed" else len(fault)
    assert len(res.result.t) == len(fault) == n
    if rep["stop_reason"] != "completed":
        assert list(res.extra["action"][-11:]) == ["hold"] * 10 + ["safe"]
    assert int(np.count_nonzero(fault != "")) == sum(rep["faults"].values())
    held = np.flatnonzero(res.extra["action"] == "hold")
    assert set(held) <= set(np.flatnonzero(fault != ""))
    assert np.all(res.result.u[held] == res.result.u[np.maximum(held - 1, 0)])
    assert np.all(np.isfinite(res.result.u))
    first = int(np.flatnonzero(fault != "")[0]) if rep["faults"] else n
    np.testing.assert_array_equal(res.result.y[:first], sim.y[:first])
    np.testing.assert_array_equal(res.result.u[:first], sim.u[:first])
    assert rep["safe_command_written"]  # the board echoed the S line
    time.sleep(0.05)
    last = board.received[-1].decode()
    assert last.startswith("S,") and float(last.split("*")[0].split(",")[2]) == 0.0
    assert serial_checksum(last.split("*")[0]) == last.split("*")[1]


def test_serial_disconnect_goes_safe_and_reports_it(pty_board, machine_load):
    board, path = pty_board
    backend = SerialBackend(path)

    def progress(k):
        if k == 100:
            board.stop_flag.set()
            board.join(2)
            os.close(board.fd)  # unplugged

    res = rt.run_realtime(controller(), backend, 2.0,
                          config(hold_samples=3, read_timeout=0.0019), paced=False,
                          progress=progress)
    rep = res.report
    assert rep["stop_reason"].startswith("fault: ")
    assert set(rep["faults"]) <= {"disconnected", "timeout"}
    assert list(res.extra["action"][-4:]) == ["hold"] * 3 + ["safe"]
    # the promise: safe within hold_samples + 1 samples of the unplugging after sample
    # 100 (101 samples, 3 held, the safe one), or sooner when the board was already late
    # before it on a busy machine (its reads time out after 1.9 ms: a bad run that began
    # before the unplugging ends the run earlier, as it must)
    assert len(res.result) <= 101 + 4
    bad_run_start = len(res.result) - 4
    assert all(f for f in res.extra["fault"][bad_run_start:]), res.extra["fault"][-6:]


def test_serial_loop_url_without_a_board_is_a_clear_error():
    with pytest.raises(BackendError, match="no measurement"):
        SerialBackend("loop://", connect_timeout=0.05)
    with pytest.raises(BackendError, match="cannot open"):
        SerialBackend("/dev/does-not-exist-pfcdob")


def test_virtual_backend_after_close():
    b = VirtualBackend()
    b.close()
    with pytest.raises(BackendError):
        b.read(0.0)


def test_serial_safe_command_is_unconfirmed_without_the_board_echo(pty_board):
    board, path = pty_board
    board.echo_safe = False
    res = rt.run_realtime(controller(), SerialBackend(path), 2.0,
                          config(duration=0.1, read_timeout=0.0019), paced=False)
    assert any(line.startswith(b"S,") for line in board.received)  # it was sent...
    assert res.report["safe_command_written"] is False  # ...but nobody acknowledged it
    assert any("did not acknowledge" in w for w in res.report["warnings"])


def test_udp_safe_command_needs_the_plant_servers_ack():
    srv = PlantServer(pfcdob.BalloonFinger(seed=0))
    srv.start_thread()
    backend = UDPBackend("127.0.0.1", srv.address[1])
    try:
        backend.write(0.0, True)
        assert backend.confirm_safe(0.5)  # the live server acknowledged the SAFE packet
        srv.stop()  # the plant dies
        time.sleep(0.05)
        backend.write(0.0, True)
        assert not backend.confirm_safe(0.05)
        backend.write(0.01)  # the last command is not the safe one: nothing to confirm
        assert not backend.confirm_safe(0.0)
    finally:
        srv.stop()
        backend.close()


def test_udp_run_after_the_plant_died_reports_the_safe_command_unacknowledged():
    srv = PlantServer(pfcdob.BalloonFinger(seed=0))
    srv.start_thread()
    backend = UDPBackend("127.0.0.1", srv.address[1])
    srv.stop()
    time.sleep(0.05)
    res = rt.run_realtime(controller(), backend, 2.0, config(duration=0.2, read_timeout=0.001),
                          paced=False)
    rep = res.report
    assert rep["stop_reason"].startswith("fault: timeout")
    assert rep["safe_command_written"] is False
    assert "safe command written: False" in rt.format_report(rep)


def test_serial_over_a_socket_url_drains_every_line_that_arrived(monkeypatch):
    """pyserial's socket:// ports report in_waiting as 0 or 1 (a select, not a count):
    reading only in_waiting bytes drained one byte per poll and held most samples. A port
    that behaves so, with 301 lines waiting: one poll takes them all."""
    import serial

    class SocketLikePort:
        def __init__(self, data: bytes) -> None:
            self.data = bytearray(data)

        @property
        def in_waiting(self) -> int:
            return 1 if self.data else 0  # what a socket:// URL answers

        def read(self, n: int) -> bytes:  # timeout 0: what is there, up to n
            out = bytes(self.data[:n])
            del self.data[:n]
            return out

        def write(self, b: bytes) -> int:
            return len(b)

        def close(self) -> None:
            pass

    lines = b"".join(_line("M", i, 0, 0.01 * i) for i in range(301))
    port = SocketLikePort(lines)
    monkeypatch.setattr(serial, "serial_for_url", lambda *a, **k: port)
    b = SerialBackend("socket://board:4000", connect_timeout=1.0)
    assert not port.data  # every line read by the first poll (the connect's)
    assert b.read(0.0) == pytest.approx(3.0)  # the newest, seq 300
    assert b.events["superseded"] == 300
