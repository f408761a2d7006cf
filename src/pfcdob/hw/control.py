"""A run's local control channel: publish its samples, take a safe-stop command.

``pfcdob run --control PATH`` opens a Unix stream socket at PATH (mode 0600:
the user's own processes only). Every connected client receives JSON lines:

- ``{"type": "hello", "ts", "n_samples", "safe_command", "pid"}`` on connecting;
- ``{"type": "samples", "k0", "t", "r", "y", "u", "d_hat"}`` about every
  ``interval`` s with the samples run since the last message (``k0`` is the
  first one's number among the samples run; each at its own time ``t``: a period the
  loop skipped has no sample);
- ``{"type": "ack", "cmd": "safe_stop", "state": "safe", "safe_command",
  "safe_command_written", "stop_reason"}`` as soon as the loop has written the
  safe command after a ``safe_stop``; ``state`` is ``"safe"`` when the plant
  confirmed it, ``"unconfirmed"`` when it did not (the run's end writes it
  again), ``"stopped"`` when the run had already ended another way;
- ``{"type": "end", "stop_reason", "samples", "held", "faults", "log"}`` when the run
  ends (the held samples, the fault counts by kind, the log's path).

A multi-channel run (:func:`pfcdob.hw.multichannel.run_bank_realtime`) says
``"channels": N`` in its hello; its samples' ``r``, ``y``, ``u`` and ``d_hat`` are each
a list of N lists (channel by channel; ``t`` is one list), and its ``end`` adds
``channels``, ``held_per_channel``, ``faults_per_channel`` and ``stopped_by`` (the
channels whose fault or watchdog stopped the run; empty for the end, a signal or a
safe stop).

A client sends one command per line: ``{"cmd": "safe_stop"}``; anything else
gets ``{"type": "error", "message"}``.

The loop is not touched by any of this: it records its samples as always, and
checks one attribute per sample (``stop_request``). The channel's own thread
reads the recorded samples and sends them; a client that does not keep up
(its socket buffer full) is dropped, never waited for.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["ControlChannel", "ControlChannelError"]

#: longest command line a client may send (bytes)
MAX_LINE = 4096


class ControlChannelError(OSError):
    """The channel's socket cannot be opened (the message is one line)."""


class ControlChannel:
    """The control channel of one run (see the module docstring).

    Parameters
    ----------
    path : str or Path
        Where the Unix socket is created. An existing socket there that no one
        listens on (left by a crashed run) is replaced; anything else is refused.
    interval : float
        Seconds between sample messages (default 0.025: 40 per second).
    """

    def __init__(self, path: str | Path, interval: float = 0.025) -> None:
        if not (math.isfinite(interval) and interval > 0):
            raise ValueError(f"interval must be > 0 s, got {interval!r}")
        self.path = Path(path)
        self.interval = float(interval)
        self._sock: socket.socket | None = None
        self._clients: list[socket.socket] = []
        self._buffers: dict[socket.socket, bytes] = {}
        self._inbox: dict[socket.socket, bytes] = {}
        self._run: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sent = 0
        self._acks: list[socket.socket] = []
        self.stats = {"clients": 0, "dropped_clients": 0, "messages": 0, "commands": 0}

    # -- lifecycle ------------------------------------------------------------------

    def open(self) -> None:
        """Create the socket (mode 0600); raise ControlChannelError if it cannot be."""
        p = self.path
        if len(os.fsencode(p)) > 100:
            raise ControlChannelError(f"--control {p}: the path is too long for a Unix "
                                      "socket (at most 100 bytes)")
        if p.exists() or p.is_symlink():
            if not stat.S_ISSOCK(p.lstat().st_mode):
                raise ControlChannelError(f"--control {p}: exists and is not a socket")
            if _listening(p):
                raise ControlChannelError(f"--control {p}: another run is listening there")
            try:
                p.unlink()
            except OSError as exc:
                raise ControlChannelError(f"--control {p}: cannot replace the old socket: "
                                          f"{exc.strerror or exc}") from None
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            sock.bind(str(p))
        except OSError as exc:
            sock.close()
            raise ControlChannelError(f"--control {p}: {exc.strerror or exc}") from None
        finally:
            os.umask(old)
        os.chmod(p, 0o600)
        sock.listen(4)
        sock.setblocking(False)
        self._sock = sock

    def start(self, run: Any) -> None:
        """Serve ``run`` (a runner's ``_Run``) from a thread of the channel's own."""
        if self._sock is None:
            self.open()
        self._run = run
        self._thread = threading.Thread(target=self._main, name="pfcdob-control", daemon=True)
        self._thread.start()

    def close(self, stop_reason: str = "") -> None:
        """Send the last samples and ``end``, close every client and remove the socket.

        Parameters
        ----------
        stop_reason : str
            The run's stop reason, sent in the ``end`` message. A second call does nothing.
        """
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._run is not None:
            with contextlib.suppress(Exception):
                self._publish()
                self._answer_acks()
                run = self._run
                log = getattr(getattr(run, "runlog", None), "path", None)
                counts = (run.end_message() if hasattr(run, "end_message") else
                          {"held": int(sum(getattr(run, "held_flags", ()))),
                           "faults": dict(getattr(run.policy, "counts", {}))
                           if hasattr(run, "policy") else {}})
                self._broadcast({"type": "end", "stop_reason": stop_reason,
                                 "samples": self._done(), **counts,
                                 "log": None if log is None else str(log)})
                self._flush_all(timeout=0.5)
        for c in self._clients:
            with contextlib.suppress(OSError):
                c.close()
        self._clients.clear()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            with contextlib.suppress(OSError):
                self.path.unlink()

    # -- the thread -----------------------------------------------------------------

    def _main(self) -> None:
        next_pub = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_pub - time.monotonic())
            socks = [self._sock, *self._clients] if self._sock is not None else []
            want_w = [c for c in self._clients if self._buffers.get(c)]
            try:
                rd, wr, _ = select.select(socks, want_w, [], min(timeout, self.interval))
            except (OSError, ValueError):  # a socket closed under us: do not spin on it
                rd, wr = [], []
                time.sleep(self.interval)
            for s in rd:
                if s is self._sock:
                    self._accept()
                else:
                    self._read(s)
            for c in wr:
                self._flush(c)
            self._answer_acks()
            if time.monotonic() >= next_pub:
                next_pub += self.interval
                with contextlib.suppress(Exception):  # the channel must never stop the run
                    self._publish()

    def _accept(self) -> None:
        try:
            c, _ = self._sock.accept()  # type: ignore[union-attr]
        except OSError:
            return
        c.setblocking(False)
        self._clients.append(c)
        self._buffers[c] = b""
        self.stats["clients"] += 1
        run = self._run
        hello = {"type": "hello", "ts": run.config.ts, "n_samples": run.config.n_samples,
                 "safe_command": run.config.safe_command, "pid": os.getpid()}
        if hasattr(run, "n_ch"):  # a multi-channel run
            hello["channels"] = int(run.n_ch)
        self._send(c, hello)

    def _read(self, c: socket.socket) -> None:
        try:
            data = c.recv(MAX_LINE)
        except OSError:
            data = b""
        if not data:
            self._drop(c, counted=False)
            return
        buf = self._inbox.get(c, b"") + data
        *lines, rest = buf.split(b"\n")  # a command may come in pieces
        if len(rest) > MAX_LINE:
            rest = b""
            self._send(c, {"type": "error", "message": "command line too long"})
        self._inbox[c] = rest
        for line in lines:
            if line.strip():
                self._command(c, line)

    def _command(self, c: socket.socket, line: bytes) -> None:
        self.stats["commands"] += 1
        try:
            msg = json.loads(line)
        except ValueError:
            msg = None
        if not isinstance(msg, dict) or msg.get("cmd") != "safe_stop":
            self._send(c, {"type": "error", "message": "unknown command; expected "
                                                       '{"cmd": "safe_stop"}'})
            return
        self._run.request_stop("safe-stop requested on the control channel")
        self._acks.append(c)

    def _answer_acks(self) -> None:
        run = self._run
        if not self._acks or not (run.safe_reached.is_set() or run.stopped.is_set()):
            return
        # "safe": the safe command was written and the plant confirmed it; "unconfirmed":
        # written, not confirmed (the report says more); "stopped": the run ended otherwise
        state = ("safe" if run.safe_written else "unconfirmed" if run.safe_tried
                 else "stopped")
        ack = {"type": "ack", "cmd": "safe_stop", "state": state,
               "safe_command": run.config.safe_command,
               "safe_command_written": run.safe_written, "stop_reason": run.stop_reason}
        for c in self._acks:
            if c in self._clients:
                self._send(c, ack)
        self._acks.clear()

    def _done(self) -> int:
        """Samples the loop has run (its ``ks`` grows first, then its timing)."""
        return min(len(self._run.deadlines), len(getattr(self._run, "ks", self._run.deadlines)))

    def _publish(self) -> None:
        run = self._run
        k1 = self._done()
        k0 = self._sent
        if k1 <= k0 or not self._clients:
            self._sent = max(k0, k1) if not self._clients else k0
            return
        # the j-th sample run is at grid index ks[j] (a skipped period has no sample)
        grid = list(run.ks[k0:k1]) if hasattr(run, "ks") else list(range(k0, k1))
        if hasattr(run, "samples_message"):  # a multi-channel run: a list per channel
            msg = {"type": "samples", "k0": k0, **run.samples_message(grid)}
        else:
            rows = [run.rec.row(k) for k in grid]
            ts = run.config.ts
            msg = {"type": "samples", "k0": k0, "t": [round(k * ts, 6) for k in grid],
                   "r": [_num(run.r_all[k]) for k in grid],
                   "y": [_num(r[0]) for r in rows], "u": [_num(r[1]) for r in rows],
                   "d_hat": [_num(r[2]) for r in rows]}
        self._sent = k1
        self._broadcast(msg)

    # -- sending --------------------------------------------------------------------

    def _broadcast(self, msg: dict[str, Any]) -> None:
        for c in list(self._clients):
            self._send(c, msg)

    def _send(self, c: socket.socket, msg: dict[str, Any]) -> None:
        data = (json.dumps(msg, separators=(",", ":")) + "\n").encode()
        buf = self._buffers.get(c, b"") + data
        if len(buf) > 4 << 20:  # a client 4 MB behind is not reading: drop it
            self._drop(c)
            return
        self._buffers[c] = buf
        self.stats["messages"] += 1
        self._flush(c)

    def _flush(self, c: socket.socket) -> None:
        buf = self._buffers.get(c, b"")
        if not buf:
            return
        try:
            n = c.send(buf)
        except BlockingIOError:
            return
        except OSError:
            self._drop(c, counted=False)
            return
        self._buffers[c] = buf[n:]

    def _flush_all(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while any(self._buffers.get(c) for c in self._clients) and time.monotonic() < end:
            for c in list(self._clients):
                self._flush(c)
            time.sleep(0.005)

    def _drop(self, c: socket.socket, counted: bool = True) -> None:
        if c in self._clients:
            self._clients.remove(c)
            if counted:
                self.stats["dropped_clients"] += 1
        self._buffers.pop(c, None)
        self._inbox.pop(c, None)
        with contextlib.suppress(OSError):
            c.close()


def _num(v: float) -> float | None:
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


def _listening(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.settimeout(0.2)
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()
