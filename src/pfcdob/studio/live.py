"""The studio's Live view: attach to a ``pfcdob run --control`` channel, or start a run.

:class:`Live` holds one attachment: a thread reads the channel's JSON lines
(:mod:`pfcdob.hw.control`) into a numbered message list that the page's event
stream reads from; :meth:`Live.safe_stop` sends the command and waits for the
runner's acknowledgement. :meth:`Live.start` starts ``pfcdob run`` in a process
of its own (the real-time loop never shares the server's process) with a
design, a plant and a control socket in a fresh private directory.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

__all__ = ["Live", "LiveError"]

#: messages kept for the page's event streams (about 50 s of 20-per-second batches)
KEEP = 1000
#: seconds to wait for a started run's control socket, and for a safe-stop's ack
START_TIMEOUT = 30.0
ACK_TIMEOUT = 5.0
#: longest line read from a channel (the hello)
MAX_LINE = 1 << 16


class LiveError(ValueError):
    """A live request that cannot be served (one line for the page)."""


class Live:
    """One attachment to a run's control channel (see the module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._messages: deque[tuple[int, dict[str, Any]]] = deque(maxlen=KEEP)
        self._seq = 0
        self._ack = threading.Condition(self._lock)
        self.hello: dict[str, Any] | None = None
        self.last_ack: dict[str, Any] | None = None
        self.ended: dict[str, Any] | None = None
        self.path: str | None = None
        self.process: subprocess.Popen | None = None
        self._stopping: subprocess.Popen | None = None  # the run a close() stopped
        self.workdir: Path | None = None
        self.started_path: str | None = None
        self._attach_lock = threading.Lock()
        self._start_lock = threading.Lock()

    # -- attaching ------------------------------------------------------------------

    def attach(self, path: str, timeout: float = 10.0) -> dict[str, Any]:
        """Connect to the channel at ``path``; returns the runner's hello message.

        Parameters
        ----------
        path : str
            The run's ``--control`` path: a Unix socket owned by this user.
        timeout : float
            Seconds to wait for the hello (a run answers once its paced loop has begun;
            a step test before it, on a busy PC, can take seconds).
        """
        if not isinstance(path, str) or not path or "\0" in path:
            raise LiveError("attach needs the run's --control path")
        try:
            st = os.lstat(path)
        except OSError:
            raise LiveError(f"cannot attach to {path}: no such socket") from None
        if not stat.S_ISSOCK(st.st_mode) or st.st_uid != os.getuid():
            raise LiveError(f"cannot attach to {path}: not a control socket of this user's")
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.settimeout(timeout)
            s.connect(path)
            f = s.makefile("rb")
            hello = json.loads(f.readline(MAX_LINE) or b"null")
        except (OSError, ValueError) as exc:
            s.close()
            raise LiveError(f"cannot attach to {path}: "
                            f"{getattr(exc, 'strerror', None) or exc}") from None
        if not isinstance(hello, dict) or hello.get("type") != "hello":
            s.close()
            raise LiveError(f"{path} is not a pfcdob run's control channel")
        s.settimeout(None)
        with self._attach_lock:
            self.detach()
            with self._lock:
                self._sock, self.path, self.hello = s, path, hello
                self.last_ack = self.ended = None
                self._push(hello)
            self._thread = threading.Thread(target=self._reader, args=(s, f), daemon=True,
                                            name="pfcdob-studio-live")
            self._thread.start()
        return hello

    def detach(self) -> None:
        """Close the attachment (the run goes on)."""
        with self._lock:
            s, self._sock = self._sock, None
        if s is not None:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def _reader(self, s: socket.socket, f: Any) -> None:
        try:
            for line in f:
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                if not isinstance(msg, dict):
                    continue
                with self._lock:
                    if self._sock is not s:  # detached: a newer attachment's state is not ours
                        return
                    if msg.get("type") == "ack":
                        self.last_ack = msg
                        self._ack.notify_all()
                    elif msg.get("type") == "end":
                        self.ended = msg
                    self._push(msg)
        except (OSError, ValueError):
            pass
        with self._lock:
            if self.ended is None and self._sock is s:
                self.ended = {"type": "end", "stop_reason": "channel closed"}
                self._push(self.ended)
            self._ack.notify_all()

    def _push(self, msg: dict[str, Any]) -> None:
        self._seq += 1
        self._messages.append((self._seq, msg))

    def messages_after(self, seq: int) -> tuple[int, list[dict[str, Any]]]:
        """The messages numbered above ``seq``, and the newest number.

        Parameters
        ----------
        seq : int
            The last number the caller has seen (0: from the oldest kept).
        """
        with self._lock:
            new = [m for s, m in self._messages if s > seq]
            return self._seq, new

    # -- commands -------------------------------------------------------------------

    def safe_stop(self, timeout: float = ACK_TIMEOUT) -> dict[str, Any]:
        """Command the runner's safe state; returns its acknowledgement.

        Parameters
        ----------
        timeout : float
            Seconds to wait for the acknowledgement.
        """
        with self._lock:
            s = self._sock
            if s is None:
                raise LiveError("not attached to a run")
            if self.ended is not None:  # the run's own reason, not the closed channel's
                raise LiveError(f"the run has ended: {self.ended.get('stop_reason')}")
            self.last_ack = None
        try:  # outside the lock: the event streams go on reading meanwhile
            s.sendall(b'{"cmd": "safe_stop"}\n')  # 21 bytes: the socket buffer takes them
        except OSError as exc:
            raise LiveError(f"the run's channel is closed ({exc.strerror or exc})") from None
        with self._lock:
            end = time.monotonic() + timeout
            while self.last_ack is None and self.ended is None:
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._ack.wait(left)
            if self.last_ack is None:
                raise LiveError("the runner did not acknowledge the safe stop"
                                + (" (the run had ended)" if self.ended else ""))
            return self.last_ack

    def start(self, design_toml: str, plant: str, duration: float,
              reference: str = "2.0",
              u_limits: tuple[float, float] | None = None) -> dict[str, Any]:
        """Start ``pfcdob run`` with the design against ``plant`` and attach to it.

        Parameters
        ----------
        design_toml : str
            The design file's text (``Studio.design_toml``).
        plant : str
            A plant URL (``pfcdob run --plant``: :mod:`pfcdob.hw.registry`).
        duration : float
            Run length in s.
        reference : str
            ``pfcdob run --reference``.
        u_limits : (float, float), optional
            The plant's input limits in MPa (``--u-min/--u-max``): required on any plant
            but the in-process virtual finger and hand (``virtual-hand:N``: the design
            for every finger), whose own they are.
        """
        from pfcdob.hw.registry import PlantURLError, load_backend_class, parse_plant_url

        try:  # the backend must exist; opening it is the run's
            scheme, address, _ = parse_plant_url(plant)
            load_backend_class(scheme, address, plant)
        except PlantURLError as exc:
            raise LiveError(str(exc)) from None
        from pfcdob.cli.run import in_process, in_process_hand

        if u_limits is None and not (in_process(plant) or in_process_hand(plant)):
            raise LiveError(f"plant {plant}: give the plant's input limits u_min and u_max "
                            "(MPa): there is no default for a real plant")
        if u_limits is not None:
            lo, hi = (float(v) for v in u_limits)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise LiveError(f"u_min {lo:g} must be below u_max {hi:g} (finite, MPa)")
            u_limits = (lo, hi)
        if not self._start_lock.acquire(blocking=False):
            raise LiveError("a run is being started")
        try:
            return self._start(design_toml, plant, duration, reference, u_limits)
        finally:
            self._start_lock.release()

    def _start(self, design_toml: str, plant: str, duration: float, reference: str,
               u_limits: tuple[float, float] | None = None) -> dict[str, Any]:
        if self.process is not None and self.process.poll() is None:
            raise LiveError("a run started here is still running: safe-stop it first")
        work = Path(tempfile.mkdtemp(prefix="pfcdob-studio-run-"))
        (work / "design.toml").write_text(design_toml, encoding="utf-8")
        ctl = work / "control.sock"
        cmd = [sys.executable, "-c", "import sys; from pfcdob.cli import main; "
               "sys.exit(main())", "run", "--design", str(work / "design.toml"),
               "--plant", plant, "--duration", repr(float(duration)), "--reference",
               reference, "--log", str(work / "run.csv"), "--control", str(ctl),
               "--no-status"]
        if u_limits is not None:  # the plant's, over the design file's
            cmd += [f"--u-min={u_limits[0]!r}", f"--u-max={u_limits[1]!r}"]
        out = open(work / "run.out", "wb")
        self._stopping = None
        self.process = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
        out.close()
        self.workdir = work
        end = time.monotonic() + START_TIMEOUT
        while not ctl.exists():
            if self.process.poll() is not None or time.monotonic() > end:
                self._stop_process()
                text = (work / "run.out").read_text(errors="replace").strip().splitlines()
                raise LiveError("the run did not start: " + (text[-1] if text else
                                                             "no output"))
            time.sleep(0.05)
        try:  # the run says hello once its loop starts (after its design and calibration)
            hello = self.attach(str(ctl), timeout=max(1.0, end - time.monotonic()))
        except LiveError:
            self._stop_process()
            raise
        self.started_path = str(ctl)
        return {"pid": self.process.pid, "control": str(ctl), "log": str(work / "run.csv"),
                "hello": hello}

    @property
    def run_live(self) -> bool:
        """A run is live that the studio watches: attached and not ended, or a run it
        started still running."""
        with self._lock:
            watching = self._sock is not None and self.ended is None
        p = self.process
        return watching or (p is not None and p.poll() is None)

    def status(self) -> dict[str, Any]:
        """Attached or not, the hello, the last acknowledgement, the end, the started run."""
        with self._lock:
            st: dict[str, Any] = {"attached": self._sock is not None, "path": self.path,
                                  "hello": self.hello, "ack": self.last_ack,
                                  "ended": self.ended}
        if self.process is not None:
            st["process"] = {"pid": self.process.pid, "returncode": self.process.poll(),
                             "log": str(self.workdir / "run.csv") if self.workdir else None}
        return st

    def _stop_process(self) -> None:
        """Interrupt the started run (it writes its safe command on SIGINT), then wait."""
        p = self.process
        if p is None or p.poll() is not None:
            return
        with contextlib.suppress(OSError):
            p.send_signal(signal.SIGINT)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)

    def close(self) -> None:
        """Detach; a run started here and still running is stopped on its safe command.

        A run the studio only attached to goes on (it is not the studio's). A second
        close (the server's shutdown, then the command's) waits for the run stopped
        by the first to end on its own: no second signal, which would land in the
        run's report writing.
        """
        if self._stopping is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._stopping.wait(15)
            self.detach()
            return
        if self.process is not None and self.process.poll() is None:
            self._stopping = self.process
            stopped = False
            if self.path is not None and self.path == self.started_path:
                try:
                    stopped = self.safe_stop().get("state") == "safe"
                except LiveError:
                    stopped = False
            if not stopped:
                self._stop_process()
        self.detach()
