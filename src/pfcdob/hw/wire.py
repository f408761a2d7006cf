"""The pfcdob UDP plant protocol (version 1): a small fixed-size binary packet.

Used between :class:`pfcdob.hw.backends.UDPBackend` (the controller side) and
:class:`pfcdob.hw.backends.PlantServer` (``pfcdob serve-plant``, or your own
plant-side program). Every datagram is exactly :data:`PACKET_SIZE` = 34 bytes,
little-endian:

======  ====  ========  =====================================================
offset  size  field     meaning
======  ====  ========  =====================================================
0       2     magic     ``b"PD"``
2       1     version   1
3       1     kind      1 COMMAND, 2 MEASUREMENT, 3 HELLO, 4 RESET
4       2     flags     bit 0 FREE_RUN (plant stepped without a new command),
                        bit 1 SAFE (the command is the safe command); others 0
6       4     seq       sender's sequence number, +1 per packet sent (uint32)
10      4     ack       COMMAND: seq of the newest measurement the controller
                        had; MEASUREMENT: seq of the newest command applied
14      8     time      sender's monotonic clock in s (float64)
22      8     value     COMMAND: u in MPa; MEASUREMENT: y in N (float64)
30      4     crc       CRC-32 (zlib) of bytes 0..29 (uint32)
======  ====  ========  =====================================================

**Version 2, N channels** (a hand): the same header up to ``time``, then

======  ====  ========  =====================================================
22      2     channels  N (uint16, 1 .. :data:`MAX_CHANNELS`)
24      8 N   values    COMMAND: u per channel, MPa; MEASUREMENT: y per channel, N
24+8N   4     crc       CRC-32 (zlib) of bytes 0 .. 23+8N
======  ====  ========  =====================================================

(:func:`encode_frame`, :func:`decode_frame`; :data:`frame_size` ``(N) = 28 + 8 N``
bytes). Both sides know N (``--channels``); a frame of another N is malformed
(``channels``). The one-channel packet above stays version 1.

Semantics: the controller sends HELLO once (the plant replies with a
MEASUREMENT of its current output, without stepping), then one COMMAND per
sample; the plant applies each COMMAND for one sample time and replies with the
MEASUREMENT taken at the end of it (ack = the command's seq). RESET asks a
simulated plant to return to its initial state (it replies like HELLO). A
value may be NaN or infinite on the wire: the controller side treats that as a
sensor fault, not as a malformed packet.

:func:`decode` raises :class:`PacketError` (with a short ``reason``: ``size``,
``magic``, ``version``, ``kind``, ``flags``, ``crc``) for anything else; it never
raises another exception for any input bytes.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "COMMAND",
    "FLAG_FREE_RUN",
    "FLAG_SAFE",
    "HELLO",
    "KINDS",
    "MAGIC",
    "MAX_CHANNELS",
    "MEASUREMENT",
    "PACKET_SIZE",
    "RESET",
    "VERSION",
    "VERSION_CHANNELS",
    "Packet",
    "PacketError",
    "decode",
    "decode_frame",
    "encode",
    "encode_frame",
    "frame_size",
]

MAGIC = b"PD"
VERSION = 1
COMMAND, MEASUREMENT, HELLO, RESET = 1, 2, 3, 4
KINDS = {COMMAND: "COMMAND", MEASUREMENT: "MEASUREMENT", HELLO: "HELLO", RESET: "RESET"}
FLAG_FREE_RUN = 1
FLAG_SAFE = 2
_KNOWN_FLAGS = FLAG_FREE_RUN | FLAG_SAFE

_BODY = struct.Struct("<2sBBHIIdd")
_CRC = struct.Struct("<I")
PACKET_SIZE = _BODY.size + _CRC.size  # 34
_U32 = 0xFFFFFFFF
#: the multi-channel frame's version, its header, and the most channels a frame carries
#: (28 + 8 x 128 = 1052 bytes: one datagram under an Ethernet MTU)
VERSION_CHANNELS = 2
_HEAD2 = struct.Struct("<2sBBHIIdH")
MAX_CHANNELS = 128


def frame_size(n: int) -> int:
    """Bytes of a version-2 frame of ``n`` channels: ``28 + 8 n``."""
    return _HEAD2.size + 8 * int(n) + _CRC.size


class PacketError(ValueError):
    """A datagram that is not a valid version-1 packet; ``reason`` says why.

    Parameters
    ----------
    reason : str
        Short machine-readable cause: ``size``, ``magic``, ``version``,
        ``kind``, ``flags`` or ``crc`` (backends count it as ``malformed_<reason>``).
    detail : str
        Human-readable detail, appended to the message.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class Packet:
    """One decoded packet (the table in the module docstring gives the layout).

    Parameters
    ----------
    kind : int
        :data:`COMMAND`, :data:`MEASUREMENT`, :data:`HELLO` or :data:`RESET`.
    seq : int
        Sender's sequence number (uint32).
    ack : int
        COMMAND: seq of the newest measurement the controller had;
        MEASUREMENT: seq of the newest command applied.
    time : float
        Sender's monotonic clock in s.
    value : float or tuple of float
        COMMAND: u in MPa; MEASUREMENT: y in N (may be NaN or infinite); a version-2
        frame's value is the tuple of its N channels' values.
    flags : int
        Bit set of :data:`FLAG_FREE_RUN` and :data:`FLAG_SAFE`.
    """

    kind: int
    seq: int
    ack: int
    time: float
    value: float | tuple[float, ...]
    flags: int = 0


def encode(kind: int, seq: int, ack: int, time: float, value: float, flags: int = 0) -> bytes:
    """Encode one packet; ``seq`` and ``ack`` wrap modulo 2**32.

    Parameters
    ----------
    kind : int
        :data:`COMMAND`, :data:`MEASUREMENT`, :data:`HELLO` or :data:`RESET`.
    seq, ack : int
        Sequence number and acknowledgement (see :class:`Packet`).
    time : float
        Sender's monotonic clock in s.
    value : float
        u in MPa (COMMAND) or y in N (MEASUREMENT); 0 for HELLO/RESET.
    flags : int
        :data:`FLAG_FREE_RUN` and/or :data:`FLAG_SAFE`, or 0.

    Returns
    -------
    bytes
        :data:`PACKET_SIZE` bytes, CRC included.

    Raises
    ------
    ValueError
        For an unknown ``kind`` or ``flags`` outside the defined bits.
    """
    _check_out(kind, flags)
    body = _BODY.pack(MAGIC, VERSION, kind, flags, seq & _U32, ack & _U32,
                      float(time), float(value))
    return body + _CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Packet:
    """Decode one datagram.

    Parameters
    ----------
    data : bytes
        The datagram as received (any bytes-like object).

    Returns
    -------
    Packet

    Raises
    ------
    PacketError
        If the datagram has the wrong size (truncated or oversized), magic,
        version, kind, flags or CRC.
    """
    n = len(data)
    if n != PACKET_SIZE:
        raise PacketError("size", f"{n} bytes, expected {PACKET_SIZE}")
    body = bytes(data[: _BODY.size])
    magic, version, kind, flags, seq, ack, t, value = _BODY.unpack(body)
    if magic != MAGIC:
        raise PacketError("magic", f"{magic!r}")
    if version != VERSION:
        raise PacketError("version", f"version {version}, this side speaks {VERSION}")
    _check_in(body, _CRC.unpack_from(data, _BODY.size)[0], kind, flags)
    return Packet(kind, seq, ack, t, value, flags)


def _check_in(body: bytes, crc: int, kind: int, flags: int) -> None:
    """A received packet's CRC, kind and flags (in that order), or its PacketError."""
    if crc != zlib.crc32(body):
        raise PacketError("crc", "checksum mismatch")
    if kind not in KINDS:
        raise PacketError("kind", f"unknown kind {kind}")
    if flags & ~_KNOWN_FLAGS:
        raise PacketError("flags", f"undefined flag bits {flags:#x}")


def _check_out(kind: int, flags: int) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    if flags & ~_KNOWN_FLAGS or flags < 0:
        raise ValueError(f"flags must use only bits {_KNOWN_FLAGS:#x}, got {flags!r}")


def encode_frame(kind: int, seq: int, ack: int, time: float, values: Sequence[float],
                 flags: int = 0) -> bytes:
    """Encode one version-2 frame of ``len(values)`` channels (module docstring).

    Parameters
    ----------
    kind, seq, ack, time, flags
        As :func:`encode`.
    values : sequence of float
        One value per channel (u in MPa, or y in N), 1 to :data:`MAX_CHANNELS`.

    Returns
    -------
    bytes
        :func:`frame_size` ``(len(values))`` bytes, CRC included.

    Raises
    ------
    ValueError
        For an unknown ``kind``, undefined ``flags`` or a number of values outside
        1 .. :data:`MAX_CHANNELS`.
    """
    _check_out(kind, flags)
    n = len(values)
    if not 1 <= n <= MAX_CHANNELS:
        raise ValueError(f"a frame carries 1 to {MAX_CHANNELS} channels, got {n}")
    body = _HEAD2.pack(MAGIC, VERSION_CHANNELS, kind, flags, seq & _U32, ack & _U32,
                       float(time), n) + struct.pack(f"<{n}d", *map(float, values))
    return body + _CRC.pack(zlib.crc32(body))


def decode_frame(data: bytes, channels: int) -> Packet:
    """Decode one version-2 frame of ``channels`` channels.

    Parameters
    ----------
    data : bytes
        The datagram as received.
    channels : int
        The number of channels both sides agreed on.

    Returns
    -------
    Packet
        Its ``value`` the tuple of the channels' values.

    Raises
    ------
    PacketError
        For the wrong size, magic, version, channel count, CRC, kind or flags (its
        ``reason``: ``size``, ``magic``, ``version``, ``channels``, ``crc``, ``kind``,
        ``flags``); never another exception, for any bytes.
    """
    n = len(data)
    want = frame_size(channels)
    if n < _HEAD2.size + _CRC.size:
        raise PacketError("size", f"{n} bytes, expected {want}")
    magic, version, kind, flags, seq, ack, t, count = _HEAD2.unpack_from(bytes(data[:24]))
    if magic != MAGIC:
        raise PacketError("magic", f"{magic!r}")
    if version != VERSION_CHANNELS:
        raise PacketError("version", f"version {version}, this side speaks "
                          f"{VERSION_CHANNELS} ({channels} channels)")
    if count != channels:
        raise PacketError("channels", f"{count} channels, expected {channels}")
    if n != want:
        raise PacketError("size", f"{n} bytes, expected {want}")
    body = bytes(data[: want - _CRC.size])
    _check_in(body, _CRC.unpack_from(data, want - _CRC.size)[0], kind, flags)
    values = struct.unpack_from(f"<{channels}d", body, _HEAD2.size)
    return Packet(kind, seq, ack, t, values, flags)
