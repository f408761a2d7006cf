"""A DAQ-like device API and its software stand-in.

A real DAQ library (NI-DAQmx, LabJack, Measurement Computing, ...) offers about this:
open a device by name, read the newest voltage of an analog input, write the voltage
of an analog output and read it back, close. :func:`open_device` returns such a
device; its only implementation here, :class:`SoftDevice`, is a software stand-in
wired to pfcdob's virtual balloon finger, so that the backend and its tests run
without hardware:

- analog output ``ao0`` drives a pressure regulator: 0-10 V for -0.5..+0.5 MPa of
  the finger's input (``u = (V - 5) / 10``);
- analog input ``ai0`` is a load-cell amplifier: 0.5 V at 0 N, 0.2 V per N
  (``V = 0.5 + 0.2 F``).

The stand-in runs in real time like a plant: every call first steps the finger once
per sample time elapsed since the last one, with the output voltage that was set.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

__all__ = ["AO_RANGE", "DeviceError", "SoftDevice", "open_device"]

#: the analog output's range, V
AO_RANGE = (0.0, 10.0)


class DeviceError(RuntimeError):
    """The device's own error (a vendor library raises its own kind)."""


class SoftDevice:
    """The stand-in device (module docstring).

    Parameters
    ----------
    plant : object, optional
        The plant behind the channels (default ``pfcdob.BalloonFinger(seed=0)``):
        ``ts``, ``output``, ``step(u)``.
    clock : callable
        Monotonic time in s (injected by tests).
    """

    def __init__(self, plant: Any = None, clock: Callable[[], float] = time.monotonic) -> None:
        if plant is None:
            import pfcdob

            plant = pfcdob.BalloonFinger(seed=0)
        self.plant, self.clock = plant, clock
        self.ao = {"ao0": 5.0}  # volts: 0 MPa
        self._t0, self._steps, self._open = clock(), 0, True

    def _advance(self) -> None:
        if not self._open:
            raise DeviceError("device is closed")
        due = int((self.clock() - self._t0) / self.plant.ts)
        u = (self.ao["ao0"] - 5.0) / 10.0
        while self._steps < due:
            self.plant.step(u)
            self._steps += 1

    def read_voltage(self, channel: str) -> float:
        """The newest sample of an analog input, V."""
        self._advance()
        if channel != "ai0":
            raise DeviceError(f"no analog input {channel!r}")
        return 0.5 + 0.2 * float(self.plant.output)

    def write_voltage(self, channel: str, volts: float) -> None:
        """Set an analog output, V (within :data:`AO_RANGE`)."""
        self._advance()
        if channel not in self.ao:
            raise DeviceError(f"no analog output {channel!r}")
        if not (math.isfinite(volts) and AO_RANGE[0] <= volts <= AO_RANGE[1]):
            raise DeviceError(f"{volts!r} V is outside the output range {AO_RANGE}")
        self.ao[channel] = float(volts)

    def read_output(self, channel: str) -> float:
        """The voltage an analog output is set to (read back), V."""
        if not self._open:
            raise DeviceError("device is closed")
        return self.ao[channel]

    def close(self) -> None:
        self._open = False


def open_device(name: str, **kw: Any) -> SoftDevice:
    """Open a device by name; ``"sim"`` is the stand-in (keywords: its own)."""
    if name != "sim":
        raise DeviceError(f"no device {name!r} (this example has only 'sim')")
    return SoftDevice(**kw)
