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
import socket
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
        self.workdir: Path | None = None

    # -- attaching ------------------------------------------------------------------

    def attach(self, path: str) -> dict[str, Any]:
        """Connect to the channel at ``path``; returns the runner's hello message."""
        if not isinstance(path, str) or not path:
            raise LiveError("attach needs the run's --control path")
        self.detach()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.settimeout(2.0)
            s.connect(path)
            f = s.makefile("rb")
            hello = json.loads(f.readline() or b"null")
        except (OSError, ValueError) as exc:
            s.close()
            raise LiveError(f"cannot attach to {path}: "
                            f"{getattr(exc, 'strerror', None) or exc}") from None
        if not isinstance(hello, dict) or hello.get("type") != "hello":
            s.close()
            raise LiveError(f"{path} is not a pfcdob run's control channel")
        s.settimeout(None)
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
                with self._lock:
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
            self.last_ack = None
            try:
                s.sendall(b'{"cmd": "safe_stop"}\n')
            except OSError as exc:
                raise LiveError(f"the run's channel is closed ({exc.strerror or exc})") from None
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
              reference: str = "2.0") -> dict[str, Any]:
        """Start ``pfcdob run`` with the design against ``plant`` and attach to it.

        Parameters
        ----------
        design_toml : str
            The design file's text (``Studio.design_toml``).
        plant : str
            ``virtual``, ``udp://HOST:PORT`` or ``serial:DEVICE`` (``pfcdob run --plant``).
        duration : float
            Run length in s.
        reference : str
            ``pfcdob run --reference``.
        """
        if not isinstance(plant, str) or not (plant == "virtual" or plant.startswith(
                ("udp://", "serial:"))):
            raise LiveError(f"plant must be virtual, udp://HOST:PORT or serial:DEVICE, "
                            f"got {plant!r}")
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
        out = open(work / "run.out", "wb")
        self.process = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
        out.close()
        self.workdir = work
        end = time.monotonic() + START_TIMEOUT
        while not ctl.exists():
            if self.process.poll() is not None or time.monotonic() > end:
                text = (work / "run.out").read_text(errors="replace").strip().splitlines()
                raise LiveError("the run did not start: " + (text[-1] if text else
                                                             "no output"))
            time.sleep(0.05)
        hello = self.attach(str(ctl))
        return {"pid": self.process.pid, "control": str(ctl), "log": str(work / "run.csv"),
                "hello": hello}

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

    def close(self) -> None:
        """Detach; a run started here and still running is safe-stopped first.

        A run the studio only attached to goes on (it is not the studio's).
        """
        if self.process is not None and self.process.poll() is None:
            with contextlib.suppress(LiveError):
                self.safe_stop()
        self.detach()
