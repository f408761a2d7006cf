"""I/O backends for the real-time runner: one small interface, several transports.

A backend connects :func:`pfcdob.hw.runner.run_realtime` to a plant. It has three
methods and one attribute (see :class:`Backend`):

- ``read(timeout) -> y``: the newest measurement in N, waiting at most
  ``timeout`` s for a *fresh* one (one not returned before). Raises
  :class:`ReadTimeout` if none arrives in time and :class:`BackendError` if the
  device is gone. It may return NaN/inf or any number: range and sanity checks
  are the runner's job.
- ``write(u, safe=False)``: send the plant input in MPa (already clipped to
  the actuator limits by the runner); ``safe=True`` marks the safe command.
  Raises :class:`BackendError` if it cannot be delivered.
- ``close()``: release the device (idempotent).
- ``sync()`` (optional): discard input that piled up before the run; the
  runner calls it just before the first sample.
- ``events``: a dict of counters of bad input the backend discarded
  (malformed, duplicated, reordered... packets or lines), and of what it noticed
  (stale acknowledgements, a plant's free runs). The runner copies it into its report.

Backends here: :class:`VirtualBackend` (the in-process
:class:`pfcdob.BalloonFinger`), :class:`UDPBackend` (protocol in
:mod:`pfcdob.hw.wire`; the plant side is :class:`PlantServer`, ``pfcdob
serve-plant``), :class:`SerialBackend` (a line protocol for a microcontroller
board, see :data:`SERIAL_PROTOCOL`), and :class:`FaultInjector`, a wrapper that
injects sensor and link faults into any backend. ``docs/hardware.md`` explains
how to add one (e.g. for a vendor DAQ library).
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from pfcdob.hw import wire as proto

__all__ = [
    "SERIAL_PROTOCOL",
    "Backend",
    "BackendError",
    "FaultInjector",
    "InjectedFault",
    "PlantServer",
    "ReadTimeout",
    "SerialBackend",
    "SerialHandBackend",
    "UDPBackend",
    "UDPHandBackend",
    "VirtualBackend",
    "backend_events",
    "parse_fault",
    "read_answer",
    "release",
    "serial_checksum",
]


class BackendError(RuntimeError):
    """The plant cannot be reached (disconnected device, socket error...)."""


class ReadTimeout(BackendError):
    """No fresh measurement arrived within the read timeout (a missed sample)."""


@runtime_checkable
class Backend(Protocol):
    """The interface every backend implements (see the module docstring).

    Attributes
    ----------
    events : collections.Counter
        Bad input the backend discarded, by kind (bad packets, stale samples...).
    """

    events: Counter

    def read(self, timeout: float) -> float:
        """The newest measurement, waiting at most ``timeout`` s (:class:`ReadTimeout`)."""
        ...

    def write(self, u: float, safe: bool = False) -> None:
        """Send the command ``u``; ``safe`` marks the safe command."""
        ...

    def sync(self) -> None:
        """Drop input that piled up before the run (called once before the first sample)."""
        ...

    def describe(self) -> dict[str, Any]:
        """What this backend is connected to (recorded in the run log)."""
        ...

    def close(self) -> None:
        """Release the connection."""
        ...


def sync_backend(backend: Any) -> None:
    """``backend.sync()`` if it has one (optional: nothing piles up in most backends)."""
    sync = getattr(backend, "sync", None)
    if callable(sync):
        sync()


def backend_events(backend: Any, before: Counter | None = None) -> Counter:
    """The backend's bad-input counts (its ``events``, if any), or those since ``before``
    (the kinds that grew only).

    Parameters
    ----------
    backend : Backend
        Any backend (one without ``events`` has none).
    before : collections.Counter, optional
        Counts taken earlier (the run's start).
    """
    now = Counter(getattr(backend, "events", {}) or {})
    if before is None:
        return now
    return Counter({k: v - before.get(k, 0) for k, v in now.items() if v - before.get(k, 0)})


def read_answer(backend: Any, timeout: float) -> Any:
    """The measurement that answers the command just written, or :class:`ReadTimeout`.

    ``backend.read`` returns the newest measurement; over UDP one that does not yet
    acknowledge the last command is still returned when the time is up (counted as
    ``stale_ack``), which is right for a control loop (the newest is the best there is)
    but not for a paced record: on a lock-step plant (one step per command) it is an
    earlier sample, and after a burst of owed commands several samples earlier. A record
    (the step tests, the round trips) reads through here, and such a measurement is a
    sample not read.

    Parameters
    ----------
    backend : Backend
        Any backend; one that does not count ``stale_ack`` is read as it is.
    timeout : float
        Seconds to wait (``backend.read``'s).

    Raises
    ------
    ReadTimeout
        If no measurement answers the last command within ``timeout``.
    BackendError
        From ``backend.read``.
    """
    events = getattr(backend, "events", None)
    before = events.get("stale_ack", 0) if events is not None else 0
    y = backend.read(timeout)
    if events is not None and events.get("stale_ack", 0) != before:
        raise ReadTimeout(f"no measurement answered the last command within "
                          f"{timeout * 1e3:.3g} ms")
    return y


def describe_backend(backend: Any) -> dict[str, Any]:
    """``backend.describe()`` if it has one, else its type's name (for the log header)."""
    describe = getattr(backend, "describe", None)
    return dict(describe()) if callable(describe) else {"type": type(backend).__name__}


# ---------------------------------------------------------------------------
# in-process virtual finger
# ---------------------------------------------------------------------------
class VirtualBackend:
    """The in-process plant (default :class:`pfcdob.BalloonFinger`).

    ``write(u)`` applies ``u`` for one sample time (steps the plant);
    ``read`` returns its output. Paced by the runner, this is the virtual
    finger in real time; un-paced, it is :func:`pfcdob.simulate`.

    Parameters
    ----------
    plant : object, optional
        Plant protocol object (``ts``, ``output``, ``step(u)``, ``reset()``);
        default ``BalloonFinger(seed=0)``.
    """

    def __init__(self, plant: Any = None) -> None:
        if plant is None:
            from pfcdob.finger import BalloonFinger

            plant = BalloonFinger(seed=0)
        self.plant = plant
        self.events: Counter = Counter()
        self.last_command: float | None = None
        self._safe_applied = False
        self._closed = False

    @classmethod
    def from_url(cls, address: str = "", *, ts: float = 0.002, seed: int = 0
                 ) -> VirtualBackend:
        """``virtual``: a fresh :class:`pfcdob.BalloonFinger` (``seed``, ``ts``).

        Parameters
        ----------
        address : str
            Empty (``virtual`` names the one finger).
        ts : float
            The finger's sample time, s.
        seed : int
            Its noise seed.
        """
        if address:
            raise ValueError(f"virtual takes no address, got {address!r}")
        from pfcdob.finger import BalloonFinger

        return cls(BalloonFinger(seed=int(seed), ts=float(ts)))

    def read(self, timeout: float = 0.0) -> float:
        """The plant's latest measurement; never waits.

        Parameters
        ----------
        timeout : float
            Ignored: the in-process plant always has a measurement, so this
            backend never raises :class:`ReadTimeout`.

        Returns
        -------
        float
            ``plant.output`` (N for the finger).

        Raises
        ------
        BackendError
            If the backend is closed.
        """
        if self._closed:
            raise BackendError("virtual plant is closed")
        return float(self.plant.output)

    def write(self, u: float, safe: bool = False) -> None:
        """Apply ``u`` for one sample time: step the plant once.

        Parameters
        ----------
        u : float
            Plant input in MPa (already clipped by the runner); kept in
            ``last_command``.
        safe : bool
            Marks the safe command; the virtual plant treats it like any other.

        Raises
        ------
        BackendError
            If the backend is closed (the plant's own errors propagate).
        """
        if self._closed:
            raise BackendError("virtual plant is closed")
        self._safe_applied = False
        self.last_command = u
        self.plant.step(u)
        self._safe_applied = safe

    def confirm_safe(self, timeout: float = 0.0) -> bool:
        """Whether the last command written was the safe one and the plant applied it.

        Parameters
        ----------
        timeout : float
            Ignored: the in-process plant applies a command in ``write``.
        """
        return self._safe_applied and not self._closed

    def sync(self) -> None:
        """Nothing piles up in process."""

    def close(self) -> None:
        """Mark the backend closed: later reads and writes raise :class:`BackendError`."""
        self._closed = True

    def describe(self) -> dict[str, Any]:
        """``{"type": "virtual", "plant": repr(plant)}``."""
        return {"type": "virtual", "plant": repr(self.plant)}


# ---------------------------------------------------------------------------
# UDP
# ---------------------------------------------------------------------------
_RECV_BUF = 2048  # larger than any valid packet: bigger datagrams count as oversized


def _classify(events: Counter, data: bytes, channels: int | None = None
              ) -> proto.Packet | None:
    """The packet (version 1), or the frame of ``channels`` channels (version 2), of a
    datagram; None, with the event counted, for anything else."""
    size = proto.PACKET_SIZE if channels is None else proto.frame_size(channels)
    if len(data) > size:
        events["oversized"] += 1
        return None
    try:
        return proto.decode(data) if channels is None else proto.decode_frame(data, channels)
    except proto.PacketError as exc:
        events["truncated" if exc.reason == "size" else f"malformed_{exc.reason}"] += 1
        return None


class UDPBackend:
    """Controller side of the UDP plant protocol (:mod:`pfcdob.hw.wire`).

    Parameters
    ----------
    host, port : str, int
        The plant server.
    connect_timeout : float
        Seconds to wait for the answer to HELLO (sent up to 5 times, each
        waiting a fifth of it).
    reset : bool
        Send RESET instead of HELLO (a simulated plant returns to its initial state).
    clock : callable
        Monotonic clock in s (for packet timestamps and timeouts).

    Raises
    ------
    ValueError
        For a port outside 1..65535.
    BackendError
        If the host cannot be resolved or the server does not answer in time.

    Notes
    -----
    Bad input, each counted in ``events`` and otherwise ignored:
    ``truncated``/``oversized``/``malformed_*`` datagrams, ``foreign`` datagrams
    (not from the server's address), ``unexpected_kind``, ``duplicate`` (a seq
    already seen), ``reordered`` (older than the newest seen), ``superseded``
    (a valid measurement replaced by a newer one before it was used), ``lost``
    (gaps in the server's seq), ``free_run`` (not bad input: a measurement of a step
    the plant took without a new command), ``stale_ack`` (the newest measurement does not
    yet answer the newest command when the read timeout expires: it is still
    used). :meth:`read` raises :class:`ReadTimeout` if no fresh measurement
    arrives.
    """

    def __init__(self, host: str, port: int, *, connect_timeout: float = 1.0,
                 reset: bool = False, clock: Callable[[], float] = time.perf_counter) -> None:
        if not 0 < int(port) < 65536:
            raise ValueError(f"port must be in 1..65535, got {port!r}")
        self.events: Counter = Counter()
        self._clock = clock
        try:
            infos = socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise BackendError(f"cannot resolve {host!r}: {exc}") from None
        self.server = infos[0][4]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0" if self.server[0] != "127.0.0.1" else "127.0.0.1", 0))
        self.sock.setblocking(False)
        self._channels: int | None = getattr(self, "_channels", None)  # None: version 1
        self._seq = 0           # last command seq sent
        self._safe_seq: int | None = None  # seq of the safe command, if it was the last sent
        self._last_rx = -1      # newest measurement seq accepted
        self._seen: deque[int] = deque(maxlen=64)
        self._pending: proto.Packet | None = None  # fresh, not yet returned
        self._closed = False
        kind = proto.RESET if reset else proto.HELLO
        for _ in range(5):
            self._send(kind, 0.0)
            try:
                self._pending = self._wait(connect_timeout / 5, need_ack=True)
                break
            except ReadTimeout:
                continue
        else:
            self.sock.close()
            n = getattr(self, "_channels", None)
            hint = ("protocol 1, one channel: a server of N channels ignores it; pfcdob "
                    "run --channels N speaks to one" if n is None else
                    f"protocol 2, {n} channels: a server of another count ignores it")
            raise BackendError(f"no answer from udp://{host}:{port} within "
                               f"{connect_timeout:g} s (this side speaks {hint})")

    @classmethod
    def from_url(cls, address: str, *, reset: bool = False, connect_timeout: float = 1.0,
                 channels: int | None = None) -> UDPBackend:
        """``udp://HOST:PORT``: the address ``//HOST:PORT``.

        Parameters
        ----------
        address : str
            ``//HOST:PORT``.
        reset : bool
            Ask the server to reset its plant (``pfcdob serve-plant``).
        connect_timeout : float
            Longest wait for the server's answer, s.
        channels : int, optional
            A plant of this many channels, spoken to in version-2 frames
            (:class:`UDPHandBackend`; ``--channels``, or ``?channels=N``); default one
            channel, version 1.
        """
        host, _, port = address.removeprefix("//").rpartition(":")
        if not address.startswith("//") or not host or not port.isdigit():
            raise ValueError("expected udp://HOST:PORT")
        if channels is not None:
            return UDPHandBackend(host, int(port), channels, reset=bool(reset),
                                  connect_timeout=float(connect_timeout))
        return cls(host, int(port), reset=bool(reset), connect_timeout=float(connect_timeout))

    def _send(self, kind: int, value: Any, flags: int = 0) -> None:
        self._seq += 1
        ack, now = max(self._last_rx, 0), self._clock()
        if self._channels is None:
            pkt = proto.encode(kind, self._seq, ack, now, value, flags)
        else:
            values = np.broadcast_to(np.asarray(value, dtype=float), (self._channels,))
            pkt = proto.encode_frame(kind, self._seq, ack, now, values.tolist(), flags)
        try:
            self.sock.sendto(pkt, self.server)
        except OSError as exc:
            raise BackendError(f"udp send failed: {exc}") from None

    def _drain(self) -> None:
        ev = self.events
        while True:
            try:
                data, addr = self.sock.recvfrom(_RECV_BUF)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ECONNREFUSED reported late
                ev["socket_error"] += 1
                if isinstance(exc, ConnectionError):
                    continue
                raise BackendError(f"udp receive failed: {exc}") from None
            if addr != self.server:
                ev["foreign"] += 1
                continue
            pkt = _classify(ev, data, self._channels)
            if pkt is None:
                continue
            if pkt.kind != proto.MEASUREMENT:
                ev["unexpected_kind"] += 1
                continue
            s = pkt.seq
            if s in self._seen:
                ev["duplicate"] += 1
                continue
            if s < self._last_rx:
                ev["reordered"] += 1
                self._seen.append(s)
                continue
            if self._last_rx >= 0 and s > self._last_rx + 1:
                ev["lost"] += s - self._last_rx - 1
            if pkt.flags & proto.FLAG_FREE_RUN:
                ev["free_run"] += 1  # the plant stepped without a new command
            self._seen.append(s)
            self._last_rx = s
            if self._pending is not None:
                ev["superseded"] += 1
            self._pending = pkt

    def _wait(self, timeout: float, need_ack: bool) -> proto.Packet:
        deadline = self._clock() + timeout
        while True:
            self._drain()
            p = self._pending
            if p is not None and (not need_ack or p.ack >= self._seq):
                return p
            remaining = deadline - self._clock()
            if remaining <= 0:
                if p is not None:
                    self.events["stale_ack"] += 1
                    return p
                raise ReadTimeout(f"no measurement within {timeout * 1e3:.3g} ms")
            select.select([self.sock], [], [], remaining)

    def sync(self) -> None:
        """Drop measurements received so far and ask for a fresh one (HELLO)."""
        self._drain()
        self._pending = None
        self._send(proto.HELLO, 0.0)
        try:
            self._pending = self._wait(0.2, need_ack=True)
        except ReadTimeout:
            pass  # the first read will time out and report it

    def read(self, timeout: float) -> float:
        """The newest fresh measurement, waiting for one that answers the last command.

        Parameters
        ----------
        timeout : float
            Seconds to wait, on ``clock``. A measurement that does not yet
            acknowledge the last command is used when the time is up (counted
            as ``stale_ack``).

        Returns
        -------
        float
            The measured force in N (the packet is kept in ``last_packet``).

        Raises
        ------
        ReadTimeout
            If no fresh measurement arrives within ``timeout``.
        BackendError
            If the backend is closed or the socket fails.
        """
        if self._closed:
            raise BackendError("udp backend is closed")
        p = self._wait(timeout, need_ack=True)
        self._pending = None
        self.last_packet = p
        return p.value

    def write(self, u: float, safe: bool = False) -> None:
        """Send a COMMAND packet (next sequence number).

        Parameters
        ----------
        u : float
            Plant input in MPa (already clipped by the runner).
        safe : bool
            Set the packet's SAFE flag (the safe command).

        Raises
        ------
        BackendError
            If the backend is closed or the datagram cannot be sent.
        """
        if self._closed:
            raise BackendError("udp backend is closed")
        self._send(proto.COMMAND, u, proto.FLAG_SAFE if safe else 0)
        self._safe_seq = self._seq if safe else None

    def confirm_safe(self, timeout: float) -> bool:
        """Whether the plant acknowledged the last command, the safe one, within ``timeout`` s.

        The plant server answers each COMMAND with a MEASUREMENT whose ``ack`` is
        the command's seq; nothing else counts (a dead server: False).

        Parameters
        ----------
        timeout : float
            Longest wait, s, on ``clock``.
        """
        if self._closed or self._safe_seq is None:
            return False

        def acked() -> bool:
            p = self._pending
            return p is not None and p.ack >= self._safe_seq

        return _poll_until(acked, self._drain, self._clock, timeout,
                           lambda left: select.select([self.sock], [], [], left))

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self._closed:
            self._closed = True
            self.sock.close()

    def describe(self) -> dict[str, Any]:
        """The server's address and the protocol version."""
        return {"type": "udp", "server": f"{self.server[0]}:{self.server[1]}",
                "protocol_version": proto.VERSION}


class UDPHandBackend(UDPBackend):
    """Controller side of the UDP protocol's version-2 frames: N channels per datagram.

    As :class:`UDPBackend` (the same sequencing, events and safe acknowledgement), with
    ``read`` returning the N measurements and ``write`` taking N commands (docs/hand.md).

    Parameters
    ----------
    host, port : str, int
        The plant server (``pfcdob serve-plant --channels N``).
    channels : int
        The plant's channels, 1 to :data:`pfcdob.hw.wire.MAX_CHANNELS`.
    connect_timeout, reset, clock
        As :class:`UDPBackend`.
    """

    def __init__(self, host: str, port: int, channels: int, *, connect_timeout: float = 1.0,
                 reset: bool = False, clock: Callable[[], float] = time.perf_counter) -> None:
        if isinstance(channels, bool) or not isinstance(channels, int | np.integer) \
                or not 1 <= channels <= proto.MAX_CHANNELS:
            raise ValueError(f"channels must be an integer from 1 to {proto.MAX_CHANNELS}, "
                             f"got {channels!r}")
        self._channels = int(channels)
        super().__init__(host, port, connect_timeout=connect_timeout, reset=reset,
                         clock=clock)

    @property
    def channels(self) -> int:
        """Number of channels."""
        return int(self._channels)

    def read(self, timeout: float) -> np.ndarray:  # type: ignore[override]
        """The newest fresh frame's N measurements (as :meth:`UDPBackend.read`).

        Parameters
        ----------
        timeout : float
            Seconds to wait for a frame that answers the last command.
        """
        return np.array(super().read(timeout), dtype=float)

    def write(self, u: Any, safe: bool = False) -> None:
        """Send a COMMAND frame of N commands.

        Parameters
        ----------
        u : float or array_like
            The N commands in MPa (a scalar: the same for all).
        safe : bool
            Set the frame's SAFE flag (the safe command).
        """
        super().write(u, safe)

    def describe(self) -> dict[str, Any]:
        """The server's address, the protocol version (2) and the channels."""
        return {"type": "udp", "server": f"{self.server[0]}:{self.server[1]}",
                "protocol_version": proto.VERSION_CHANNELS, "channels": self.channels}


class PlantServer:
    """A plant (default: the virtual finger) served over UDP in real time.

    Each COMMAND is applied for one sample time: the plant is stepped and the
    new measurement is sent back at once (so a paced controller drives it
    sample by sample, exactly like :func:`pfcdob.simulate`). If no command
    arrives for ``free_run_after`` s, the plant keeps running in real time with
    the last command held, one step per ``ts``, sending each measurement with
    the FREE_RUN flag: a stalled controller does not freeze the physics.

    Parameters
    ----------
    plant : object, optional
        Plant protocol object (``ts``, ``output``, ``step``, ``reset``);
        default ``BalloonFinger(seed=0)``.
    host, port : str, int
        Address to bind (port 0: any free port, see :attr:`address`).
    free_run_after : float, optional
        Seconds without a command after which the plant free-runs, > 0;
        default ``2.5 ts``.
    max_log : int
        Most commands kept in :attr:`commands` (default one million, about
        33 min at 2 ms); later commands are still applied, not recorded.
    clock : callable
        Monotonic clock in s: packet timestamps, the free-run timer and
        :meth:`serve`'s ``duration`` (default ``time.perf_counter``).
    channels : int, optional
        A plant of this many channels (a :class:`pfcdob.Hand`: ``step`` takes and
        ``output`` gives N values), served in the protocol's version-2 frames; default
        one channel, version 1.

    Raises
    ------
    ValueError
        If ``free_run_after`` is not > 0.
    OSError
        If the address cannot be bound.

    Attributes
    ----------
    events : Counter
        Bad datagrams ignored (as :class:`UDPBackend`), and ``commands``,
        ``free_run_steps``, ``resets``.
    commands : list of float
        Every command applied, in order (for tests; capped at ``max_log``).
    """

    def __init__(self, plant: Any = None, host: str = "127.0.0.1", port: int = 0, *,
                 free_run_after: float | None = None, max_log: int = 1_000_000,
                 clock: Callable[[], float] = time.perf_counter,
                 channels: int | None = None) -> None:
        if plant is None:
            from pfcdob.finger import BalloonFinger

            plant = BalloonFinger(seed=0)
        self.plant = plant
        #: None: one channel, version-1 packets; N: a plant of N channels (a Hand), frames
        self.channels = None if channels is None else int(channels)
        zero = 0.0 if channels is None else np.zeros(self.channels)
        # warm up (compiled kernels compile or load at their first call), then restart
        plant.step(zero)
        plant.reset()
        self.ts = float(plant.ts)
        self.free_run_after = 2.5 * self.ts if free_run_after is None else float(free_run_after)
        if not self.free_run_after > 0:
            raise ValueError(f"free_run_after must be > 0, got {free_run_after!r}")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, int(port)))
        self.sock.setblocking(False)
        self.events: Counter = Counter()
        self.commands: list[Any] = []
        self.last_command: Any = zero
        self.last_flags = 0
        self._max_log = max_log
        self._clock = clock
        self._seq = 0
        self._ack = 0
        self._client: tuple[str, int] | None = None
        self._last_cmd_seq = -1
        self.stop_event = threading.Event()

    @property
    def address(self) -> tuple[str, int]:
        """The ``(host, port)`` the server is bound to (the actual port when 0 was asked)."""
        return self.sock.getsockname()

    def _reply(self, flags: int = 0) -> None:
        if self._client is None:
            return
        self._seq += 1
        if self.channels is None:
            pkt = proto.encode(proto.MEASUREMENT, self._seq, self._ack, self._clock(),
                               float(self.plant.output), flags)
        else:
            pkt = proto.encode_frame(proto.MEASUREMENT, self._seq, self._ack, self._clock(),
                                     self.plant.output.tolist(), flags)
        try:
            self.sock.sendto(pkt, self._client)
        except OSError:
            self.events["send_error"] += 1

    def _apply(self, u: Any) -> None:
        if self.channels is not None:
            u = np.array(u, dtype=float)
            bad = ~np.isfinite(u)
            if bad.any():  # never feed NaN to the plant: those channels hold
                self.events["nonfinite_command"] += 1
                u[bad] = self.last_command[bad]
        elif not math.isfinite(u):
            self.events["nonfinite_command"] += 1
            u = self.last_command  # never feed NaN to the plant; hold
        self.last_command = u
        self.plant.step(u)
        if len(self.commands) < self._max_log:
            self.commands.append(u)

    def _handle(self, data: bytes, addr: tuple[str, int]) -> bool:
        pkt = _classify(self.events, data, self.channels)
        if pkt is None:
            return False
        if pkt.kind == proto.COMMAND:
            if pkt.seq <= self._last_cmd_seq and addr == self._client:
                self.events["duplicate" if pkt.seq == self._last_cmd_seq else "reordered"] += 1
                return False
            self._client = addr
            self._last_cmd_seq = pkt.seq
            self._ack = pkt.seq
            self.last_flags = pkt.flags
            self.events["commands"] += 1
            self._apply(pkt.value)
            self._reply()
            return True
        if pkt.kind in (proto.HELLO, proto.RESET):
            self._client = addr
            self._last_cmd_seq = pkt.seq  # new session: seq numbering restarts
            self._ack = pkt.seq
            if pkt.kind == proto.RESET:
                self.plant.reset()
                self.last_command = 0.0 if self.channels is None else np.zeros(self.channels)
                self.events["resets"] += 1
            self._reply()
            return False
        self.events["unexpected_kind"] += 1
        return False

    def serve(self, duration: float | None = None) -> Counter:
        """Serve until :attr:`stop_event` is set (or ``duration`` s).

        Parameters
        ----------
        duration : float, optional
            Seconds to serve, on ``clock``; None: until :attr:`stop_event` is set.
            The stop event is checked at least every 50 ms.

        Returns
        -------
        collections.Counter
            :attr:`events`.
        """
        clock = self._clock
        t_end = math.inf if duration is None else clock() + duration
        next_free = clock() + self.free_run_after
        while not self.stop_event.is_set():
            now = clock()
            if now >= t_end:
                break
            timeout = max(0.0, min(next_free, t_end) - now)
            r, _, _ = select.select([self.sock], [], [], min(timeout, 0.05))
            if r:
                while True:
                    try:
                        data, addr = self.sock.recvfrom(_RECV_BUF)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        self.events["socket_error"] += 1
                        break
                    if self._handle(data, addr):
                        next_free = clock() + self.free_run_after
            elif clock() >= next_free:
                self.events["free_run_steps"] += 1
                self._apply(self.last_command)
                self._reply(proto.FLAG_FREE_RUN)
                next_free += self.ts
                if clock() - next_free > 1.0:  # long stall of this process: re-anchor
                    next_free = clock() + self.ts
        return self.events

    def start_thread(self) -> threading.Thread:
        """Serve in a daemon thread (for tests); stop with :meth:`stop`."""
        th = threading.Thread(target=self.serve, name="pfcdob-plant-server", daemon=True)
        th.start()
        self._thread = th
        return th

    def stop(self) -> None:
        """Stop serving, join :meth:`start_thread`'s thread (at most 2 s), close the socket."""
        self.stop_event.set()
        th = getattr(self, "_thread", None)
        if th is not None:
            th.join(timeout=2.0)
        self.sock.close()


# ---------------------------------------------------------------------------
# serial line protocol
# ---------------------------------------------------------------------------
SERIAL_PROTOCOL = """\
pfcdob serial line protocol, version 1 (ASCII, one message per line, '\\n' ends a line)

board -> host   M,<seq>,<t_us>,<force_N>*HH
host  -> board  C,<seq>,<u_MPa>*HH        (plant input u = p0 - p)
host  -> board  S,<seq>,<u_MPa>*HH        (the safe command: latch it until reset)

seq: unsigned decimal counter, +1 per message; t_us: the board's microsecond
clock; numbers as decimal floats; HH: two upper-case hex digits, the XOR of all
bytes between the start of the line and '*' (as NMEA). Lines longer than 64
bytes are invalid. The board samples the sensor and sends an M line each
sample period (free-running, or once per C line) and applies each C/S line at
once; it should also apply the safe command by itself when no C line arrives
for a few sample periods (its own watchdog).

Version 2, a board of N channels (a hand): the same rules, with N values a line

board -> host   M2,<seq>,<t_us>,<force_0_N>,...,<force_N-1_N>*HH
host  -> board  C2,<seq>,<u_0_MPa>,...,<u_N-1_MPa>*HH
host  -> board  S2,<seq>,<u_0_MPa>,...,<u_N-1_MPa>*HH   (the safe commands, latched)

Lines up to 32 + 16 N bytes. A line of the other version, or of another N, is not
a measurement (counted as unexpected_kind or malformed, and ignored).
"""
#: bytes asked of the port per poll (all that is there, up to this)
_READ_CHUNK = 4096
_MAX_LINE = 64


def serial_checksum(payload: str) -> str:
    """Two hex digits: the XOR of the bytes of ``payload`` (the text before ``*``).

    Parameters
    ----------
    payload : str
        The line from its start up to, not including, ``*``; non-ASCII
        characters count as ``?``.

    Returns
    -------
    str
        Two upper-case hex digits, e.g. ``"4A"``.
    """
    x = 0
    for b in payload.encode("ascii", "replace"):
        x ^= b
    return f"{x:02X}"


def _parse_line(line: bytes) -> tuple[str, int, list[float]] | str:
    """A valid line as (kind, seq, numbers), or an error reason string."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        return "malformed"
    if "*" not in text:
        return "malformed"
    payload, _, hh = text.rpartition("*")
    if hh.upper() != serial_checksum(payload):
        return "checksum"
    parts = payload.split(",")
    try:
        seq = int(parts[1])
        nums = [float(v) for v in parts[2:]]
    except (IndexError, ValueError):
        return "malformed"
    return parts[0], seq, nums


class SerialBackend:
    """A microcontroller board on a serial port (:data:`SERIAL_PROTOCOL`).

    Parameters
    ----------
    port : str
        Device (``/dev/ttyACM0``, ``COM3``) or a pyserial URL (``loop://``).
    baudrate : int
        Ignored by USB-CDC boards; matters on a real UART.
    connect_timeout : float
        Seconds to wait for the first M line.
    clock : callable
        Monotonic clock in s for the connect and read timeouts (default
        ``time.perf_counter``); the polling sleeps are real (0.2 ms).

    Raises
    ------
    BackendError
        If pyserial is missing, the port cannot be opened or no M line arrives
        within ``connect_timeout``.

    Notes
    -----
    Bad input, counted in ``events`` and ignored: ``malformed`` and
    ``checksum`` lines, ``oversized`` lines (> 64 bytes), ``unexpected_kind``,
    ``duplicate``/``reordered`` seq. A read or write error (unplugged
    board) raises :class:`BackendError`.
    """

    def __init__(self, port: str, baudrate: int = 115200, *, connect_timeout: float = 1.0,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        try:
            import serial
        except ImportError:  # pragma: no cover
            raise BackendError("the serial backend needs pyserial: pip install pyserial") from None
        self._serial_mod = serial
        try:
            self.dev = serial.serial_for_url(port, baudrate=baudrate, timeout=0,
                                             write_timeout=0.01)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise BackendError(f"cannot open serial port {port!r}: {exc}") from None
        self.port = port
        self.events: Counter = Counter()
        self._max_line = _MAX_LINE
        self._clock = clock
        self._buf = bytearray()
        self._safe_seq: int | None = None  # seq of the S line, if it was the last sent
        self._safe_echo = -1  # newest seq of an S line the board echoed
        self._seq = 0
        self._last_rx = -1
        self._pending: float | None = None
        self._closed = False
        self._connect(port, connect_timeout)

    def _connect(self, port: str, connect_timeout: float) -> None:
        try:
            self._pending = self._wait(connect_timeout)
        except ReadTimeout:
            self.dev.close()
            raise BackendError(f"no measurement from {port!r} within {connect_timeout:g} s"
                               f"{self._no_answer_hint()}") from None

    def _no_answer_hint(self) -> str:
        if self.events.get("unexpected_kind") or self.events.get("oversized"):
            return (" (it sends lines of another kind or too long: a board of N channels "
                    "speaks version 2, M2 lines; give --channels N)")
        return ""

    @classmethod
    def from_url(cls, address: str, *, baudrate: int = 115200, connect_timeout: float = 1.0,
                 channels: int | None = None) -> SerialBackend:
        """``serial:DEVICE``: a device path or a pyserial URL (``socket://H:P``).

        Parameters
        ----------
        address : str
            The device.
        baudrate : int
            Line speed, baud.
        connect_timeout : float
            Longest wait for the board's first measurement, s.
        channels : int, optional
            A board of this many channels, spoken to in version-2 lines
            (:class:`SerialHandBackend`; ``--channels``, or ``?channels=N``); default
            one channel, version 1.
        """
        if not address:
            raise ValueError("expected serial:DEVICE")
        if channels is not None:
            return SerialHandBackend(address, channels, int(baudrate),
                                     connect_timeout=float(connect_timeout))
        return cls(address, int(baudrate), connect_timeout=float(connect_timeout))

    def _drain(self) -> None:
        """Parse every whole line that has arrived (non-blocking)."""
        try:
            # read all that is there (timeout 0: never waits); not just in_waiting bytes,
            # which on socket:// URLs is 0 or 1 and would drain one byte per poll
            data = b""
            while True:
                chunk = self.dev.read(max(self.dev.in_waiting, _READ_CHUNK))
                data += chunk
                if len(chunk) < _READ_CHUNK:
                    break
        except (self._serial_mod.SerialException, OSError) as exc:
            raise BackendError(f"serial read failed (disconnected?): {exc}") from None
        if not data:
            return
        self._buf += data
        ev = self.events
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > self._max_line:
                    ev["oversized"] += 1
                    self._buf.clear()
                return
            line = bytes(self._buf[:i])
            del self._buf[: i + 1]
            if not line.strip():
                continue
            if len(line) > self._max_line:
                ev["oversized"] += 1
                continue
            parsed = _parse_line(line)
            if isinstance(parsed, str):
                ev[parsed] += 1
                continue
            kind, seq, nums = parsed
            m, s, n = self._kinds
            if kind == s and len(nums) == n:  # the board's echo of a safe command
                self._safe_echo = max(self._safe_echo, seq)
                continue
            if kind != m or len(nums) != n + 1:
                ev["unexpected_kind" if kind != m else "malformed"] += 1
                continue
            if seq == self._last_rx:
                ev["duplicate"] += 1
                continue
            if seq < self._last_rx:
                ev["reordered"] += 1
                continue
            if self._last_rx >= 0 and seq > self._last_rx + 1:
                ev["lost"] += seq - self._last_rx - 1
            self._last_rx = seq
            if self._pending is not None:
                ev["superseded"] += 1
            self._pending = self._value(nums[1:])

    #: the measurement and safe-echo kinds, and the values a command carries
    _kinds = ("M", "S", 1)

    def _value(self, forces: list[float]) -> Any:
        return forces[0]

    def _payload(self, u: Any, safe: bool) -> str:
        return f"{'S' if safe else 'C'},{self._seq},{u:.6f}"

    def _wait(self, timeout: float) -> float:
        deadline = self._clock() + timeout
        while True:
            self._drain()
            if self._pending is not None:
                return self._pending
            if self._clock() >= deadline:
                raise ReadTimeout(f"no measurement line within {timeout * 1e3:.3g} ms")
            time.sleep(min(0.0002, max(0.0, deadline - self._clock())))

    def sync(self) -> None:
        """Parse and drop the lines received so far, keeping the newest reading."""
        self._drain()

    def read(self, timeout: float) -> float:
        """The newest fresh M line's force, waiting at most ``timeout`` s.

        Parameters
        ----------
        timeout : float
            Seconds to wait, on ``clock``.

        Returns
        -------
        float
            The measured force in N.

        Raises
        ------
        ReadTimeout
            If no new M line arrives in time.
        BackendError
            If the backend is closed or the port fails (unplugged board).
        """
        if self._closed:
            raise BackendError("serial backend is closed")
        y = self._wait(timeout)
        self._pending = None
        return y

    def write(self, u: float, safe: bool = False) -> None:
        """Send a C line (``S`` if ``safe``) with ``u`` to 6 decimals.

        Parameters
        ----------
        u : float
            Plant input in MPa (already clipped by the runner).
        safe : bool
            Send the safe command (S line), which the board latches until reset.

        Raises
        ------
        BackendError
            If the backend is closed or the write fails (10 ms write timeout).
        """
        if self._closed:
            raise BackendError("serial backend is closed")
        self._seq += 1
        payload = self._payload(u, safe)
        line = f"{payload}*{serial_checksum(payload)}\n".encode("ascii")
        try:
            self.dev.write(line)
        except (self._serial_mod.SerialException, OSError) as exc:
            raise BackendError(f"serial write failed (disconnected?): {exc}") from None
        self._safe_seq = self._seq if safe else None

    def confirm_safe(self, timeout: float) -> bool:
        """Whether the board echoed the last line, the S line, within ``timeout`` s.

        The board acknowledges a safe command by sending the same S line back
        (docs/hardware.md); a board that does not is reported as unconfirmed.

        Parameters
        ----------
        timeout : float
            Longest wait, s, on ``clock``.
        """
        if self._closed or self._safe_seq is None:
            return False
        return _poll_until(lambda: self._safe_echo >= self._safe_seq, self._drain, self._clock,
                           timeout, lambda left: time.sleep(min(left, 0.0002)))

    def close(self) -> None:
        """Close the port (idempotent; a failure to close is counted as ``close_error``)."""
        if not self._closed:
            self._closed = True
            try:
                self.dev.close()
            except Exception:  # closing a vanished device must not mask the report
                self.events["close_error"] += 1

    def describe(self) -> dict[str, Any]:
        """The port and the protocol version."""
        return {"type": "serial", "port": self.port, "protocol_version": 1}


class SerialHandBackend(SerialBackend):
    """A board of N channels on a serial port: version-2 lines (:data:`SERIAL_PROTOCOL`).

    As :class:`SerialBackend` (the same sequencing, events and safe echo), with ``read``
    returning the N measurements and ``write`` taking N commands (docs/hand.md).

    Parameters
    ----------
    port : str
        Device or pyserial URL.
    channels : int
        The board's channels, 1 to :data:`pfcdob.hw.wire.MAX_CHANNELS`.
    baudrate, connect_timeout, clock
        As :class:`SerialBackend`.
    """

    def __init__(self, port: str, channels: int, baudrate: int = 115200, *,
                 connect_timeout: float = 1.0,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        if isinstance(channels, bool) or not isinstance(channels, int | np.integer) \
                or not 1 <= channels <= proto.MAX_CHANNELS:
            raise ValueError(f"channels must be an integer from 1 to {proto.MAX_CHANNELS}, "
                             f"got {channels!r}")
        self._n = int(channels)
        self._kinds = ("M2", "S2", self._n)
        super().__init__(port, baudrate, connect_timeout=connect_timeout, clock=clock)

    def _connect(self, port: str, connect_timeout: float) -> None:
        self._max_line = 32 + 16 * self._n
        super()._connect(port, connect_timeout)

    def _no_answer_hint(self) -> str:
        ev = self.events
        if ev.get("unexpected_kind") or ev.get("malformed"):
            return (f" of {self._n} channels (it sends lines of another version or of "
                    "another number of channels: a one-channel board speaks version 1, "
                    "M lines)")
        return ""

    @property
    def channels(self) -> int:
        """Number of channels."""
        return self._n

    def _value(self, forces: list[float]) -> Any:
        return np.array(forces, dtype=float)

    def _payload(self, u: Any, safe: bool) -> str:
        values = np.broadcast_to(np.asarray(u, dtype=float), (self._n,))
        return (f"{'S2' if safe else 'C2'},{self._seq},"
                + ",".join(f"{v:.6f}" for v in values.tolist()))

    def read(self, timeout: float) -> np.ndarray:  # type: ignore[override]
        """The newest fresh M2 line's N forces (as :meth:`SerialBackend.read`).

        Parameters
        ----------
        timeout : float
            Seconds to wait, on ``clock``.
        """
        return np.array(super().read(timeout), dtype=float)

    def write(self, u: Any, safe: bool = False) -> None:  # type: ignore[override]
        """Send a C2 line (``S2`` if ``safe``) with the N commands to 6 decimals.

        Parameters
        ----------
        u : float or array_like
            The N commands in MPa (a scalar: the same for all).
        safe : bool
            The safe commands (latched by the board until reset).
        """
        super().write(u, safe)

    def describe(self) -> dict[str, Any]:
        """The port, the protocol version (2) and the channels."""
        return {"type": "serial", "port": self.port, "protocol_version": 2,
                "channels": self._n}


# ---------------------------------------------------------------------------
# fault injection
# ---------------------------------------------------------------------------
FAULT_KINDS = ("nan", "inf", "range", "timeout", "stuck", "disconnect")
#: the kinds that are of a whole read (every channel of a frame), not of one reading
WHOLE_FRAME = ("timeout", "disconnect")


@dataclass(frozen=True)
class InjectedFault:
    """Fault ``kind`` on reads ``start`` .. ``start + samples - 1`` (sample indices).

    Parameters
    ----------
    kind : str
        ``nan``/``inf`` (non-finite reading), ``range`` (reading 1e3 N),
        ``timeout`` (no fresh sample), ``stuck`` (the last good reading
        repeated), ``disconnect`` (the device is gone: reads and writes fail).
    start : int
        Index of the first faulty read (reads count from 0), >= 0.
    samples : int
        Number of faulty reads, >= 1 (default: practically forever).
    channel : int, optional
        On a multi-channel backend, the one channel whose reading is replaced
        (``nan``, ``inf``, ``range``, ``stuck``); None: every channel. A ``timeout`` or
        a ``disconnect`` is of the whole frame and takes no channel.

    Raises
    ------
    ValueError
        For an unknown kind, ``start < 0``, ``samples < 1``, a negative channel or a
        channel given to a whole-frame fault.
    """

    kind: str
    start: int
    samples: int = 1_000_000_000
    channel: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, "
                             f"got {self.kind!r}")
        if self.start < 0 or self.samples < 1:
            raise ValueError("fault start must be >= 0 and samples >= 1")
        if self.channel is not None:
            if isinstance(self.channel, bool) or int(self.channel) != self.channel \
                    or self.channel < 0:
                raise ValueError(f"fault channel must be an integer >= 0, got "
                                 f"{self.channel!r}")
            if self.kind in WHOLE_FRAME:
                raise ValueError(f"a {self.kind} is of the whole frame: it takes no channel")


def parse_fault(text: str, ts: float) -> InjectedFault:
    """``KIND@T[:N][#CH]``: fault from time T (s) for N samples (default: forever), on
    channel CH of a multi-channel plant (default: every channel).

    Parameters
    ----------
    text : str
        The specification, e.g. ``"timeout@1.5:3"`` (three missed samples from
        1.5 s) or ``"nan@2#1"`` (channel 1 reads NaN from 2 s on); KIND is one of
        :class:`InjectedFault`'s kinds.
    ts : float
        Sample time in s: the fault starts at read ``round(T / ts)``.

    Returns
    -------
    InjectedFault

    Raises
    ------
    ValueError
        If the text does not parse or names an unknown kind.
    """
    try:
        spec, hash_, ch = text.partition("#")
        kind, _, rest = spec.partition("@")
        t, _, n = rest.partition(":")
        start = int(round(float(t) / ts))
        return InjectedFault(kind.strip(), start, int(n) if n else 1_000_000_000,
                             int(ch) if hash_ else None)
    except (ValueError, OverflowError) as exc:
        raise ValueError(f"bad fault {text!r} (expected KIND@T[:N][#CH], KIND one of "
                         f"{', '.join(FAULT_KINDS)}): {exc}") from None


class FaultInjector:
    """Wrap a backend and inject faults (for tests and demonstrations).

    Reads are counted from 0; a fault's ``start``/``samples`` are in those
    read indices. Writes go through except during a ``disconnect``. Other
    attributes are those of the wrapped backend.

    Parameters
    ----------
    backend : Backend
        The backend wrapped; it keeps counting ``events``.
    faults : sequence of InjectedFault
        The faults. Where they overlap, an active timeout or disconnect wins (it is of
        the whole read); else, on each channel, the first listed that covers it.
    """

    def __init__(self, backend: Backend, faults: Sequence[InjectedFault]) -> None:
        n = getattr(backend, "channels", None)
        for f in faults:
            if f.channel is not None and (n is None or f.channel >= n):
                raise ValueError(f"a {f.kind} fault on channel {f.channel}: the backend has "
                                 + ("one channel" if n is None else f"channels 0 to {n - 1}"))
        self.backend = backend
        self.faults = list(faults)
        self.k = -1
        self._last = math.nan

    @property
    def events(self) -> Counter:
        """The wrapped backend's ``events``."""
        return getattr(self.backend, "events", Counter())

    def _active(self) -> str | None:
        """The active fault's kind: a whole-frame one (timeout, disconnect) if any is
        active, else the first listed."""
        active = [f.kind for f in self.faults if f.start <= self.k < f.start + f.samples]
        return next((k for k in active if k in WHOLE_FRAME), active[0] if active else None)

    def _channels(self, y: Any) -> np.ndarray:
        """A multi-channel reading with the active faults of each channel applied (the
        first listed of those covering a channel wins there)."""
        y = np.array(y, dtype=float)
        done = np.zeros(y.shape, dtype=bool)
        for f in self.faults:
            if not f.start <= self.k < f.start + f.samples or f.kind in WHOLE_FRAME:
                continue
            at = np.ones(y.shape, dtype=bool) if f.channel is None else \
                (np.arange(y.size) == f.channel)
            at &= ~done
            value = self._last if f.kind == "stuck" else \
                {"nan": math.nan, "inf": math.inf, "range": 1e3}[f.kind]
            y[at] = np.broadcast_to(value, y.shape)[at]
            done |= at
        self._last = np.where(done, self._last, y)  # each channel's last good reading
        return y

    def read(self, timeout: float) -> float:
        """The wrapped backend's reading, replaced by the active fault's.

        Parameters
        ----------
        timeout : float
            Passed to the wrapped backend's ``read`` (in s); it is read during
            every fault except ``disconnect``.

        Returns
        -------
        float
            The reading in N, or NaN, inf, 1e3 or the last good reading (NaN
            if none) during a ``nan``, ``inf``, ``range`` or ``stuck`` fault.

        Raises
        ------
        ReadTimeout
            During a ``timeout`` fault (or from the wrapped backend).
        BackendError
            During a ``disconnect`` fault (or from the wrapped backend).
        """
        self.k += 1
        kind = self._active()
        if kind == "disconnect":
            raise BackendError("injected: device disconnected")
        y = self.backend.read(timeout)
        if np.ndim(y):  # N channels: each channel's faults on its own reading
            if kind == "timeout":
                raise ReadTimeout("injected: no fresh sample")
            return self._channels(y)
        if kind is None:
            self._last = y
            return y
        if kind == "timeout":
            raise ReadTimeout("injected: no fresh sample")
        return {"nan": math.nan, "inf": math.inf, "range": 1e3, "stuck": self._last}[kind]

    def write(self, u: float, safe: bool = False) -> None:
        """Pass the command to the wrapped backend, unless disconnected.

        Parameters
        ----------
        u : float
            Plant input in MPa.
        safe : bool
            Marks the safe command.

        Raises
        ------
        BackendError
            During a ``disconnect`` fault (at the current read index), or from
            the wrapped backend.
        """
        if self._active() == "disconnect":
            raise BackendError("injected: device disconnected")
        self.backend.write(u, safe)

    def close(self) -> None:
        """Close the wrapped backend."""
        self.backend.close()

    def sync(self) -> None:
        """Sync the wrapped backend."""
        sync_backend(self.backend)

    def describe(self) -> dict[str, Any]:
        """The wrapped backend's description plus the injected faults."""
        return {**describe_backend(self.backend),
                "injected_faults": [f.__dict__ for f in self.faults]}

    def __getattr__(self, name: str) -> Any:
        return getattr(self.backend, name)


def _poll_until(done: Callable[[], bool], drain: Callable[[], None],
                clock: Callable[[], float], timeout: float,
                wait: Callable[[float], Any]) -> bool:
    """Drain input and test ``done()`` until it holds (True) or ``timeout`` s pass (False).

    A backend error while draining (the plant is gone) is False. ``wait(left)``
    blocks for at most ``left`` s between tries.
    """
    deadline = clock() + timeout
    while True:
        try:
            drain()
        except BackendError:
            return False
        if done():
            return True
        left = deadline - clock()
        if left <= 0:
            return False
        wait(left)


def release(backend: Backend, safe_command: float | None = None) -> None:
    """Best effort at the end of a command: write ``safe_command`` (if given), then close.

    Errors are swallowed: this runs in ``finally`` blocks, where the command's
    own outcome (or exception) is what the user must see.

    Parameters
    ----------
    backend : Backend
        The connection to release.
    safe_command : float, optional
        Written (flagged safe) before closing.
    """
    if safe_command is not None:
        try:
            backend.write(safe_command, True)
        except Exception:
            pass
    try:
        backend.close()
    except Exception:
        pass
