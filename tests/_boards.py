"""Fake microcontroller boards on the master side of a pty, behind the serial line
protocol (one measurement line per command line): shared by the one-channel and the
multi-channel serial tests."""

from __future__ import annotations

import contextlib
import os
import select
import threading
from collections.abc import Iterator

from pfcdob.hw.backends import serial_checksum


def line(kind: str, seq: int, *nums: float) -> bytes:
    """One protocol line, its checksum appended."""
    payload = ",".join([kind, str(seq), *(repr(float(v)) for v in nums)])
    return f"{payload}*{serial_checksum(payload)}\n".encode()


class LineBoard(threading.Thread):
    """The board's loop: until the host's first command it streams its initial reading;
    then it answers each command line (kinds ``commands``; the last of them is the safe
    one, echoed back when ``echo_safe``) with one measurement. Subclasses give
    ``output()``, ``step(values)`` and ``send(reading)``.

    A streamed line can cross the host's first command, and the host would read it as
    the answer, one sample early. With ``repeat_initial`` every streamed line has the
    first one's seq, so the host drops the later ones as duplicates (the protocol's
    rule), as a test of lock-step equality from the first sample needs."""

    commands: tuple[bytes, ...] = (b"C,", b"S,")
    repeat_initial = False

    def __init__(self, fd: int, echo_safe: bool = True) -> None:
        super().__init__(daemon=True)
        self.fd, self.echo_safe = fd, echo_safe
        self.seq = 0
        self.received: list[bytes] = []
        self.stop_flag = threading.Event()
        self.started = False

    def run(self) -> None:
        buf = b""
        while not self.stop_flag.is_set():
            r, _, _ = select.select([self.fd], [], [], 0.01)
            if not r:
                if not self.started:  # stream the initial reading until the host talks
                    if self.repeat_initial:
                        self.seq = 0
                    self.send(self.output())
                continue
            try:
                buf += os.read(self.fd, 4096)
            except OSError:
                return
            while b"\n" in buf:
                text, buf = buf.split(b"\n", 1)
                self.received.append(text)
                if text.startswith(self.commands):
                    self.started = True
                    values = [float(v) for v in text.split(b"*")[0].split(b",")[2:]]
                    self.send(self.step(values))
                    if text.startswith(self.commands[-1]) and self.echo_safe:
                        os.write(self.fd, text + b"\n")


@contextlib.contextmanager
def on_a_pty(make: type[LineBoard], *args: object) -> Iterator[tuple[LineBoard, str]]:
    """``make(master_fd, *args)`` started on a raw pty; yields ``(board, slave path)``."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    board = make(master, *args)
    board.start()
    try:
        yield board, os.ttyname(slave)
    finally:
        board.stop_flag.set()
        board.join(2)
        os.close(slave)
        with contextlib.suppress(OSError):
            os.close(master)
