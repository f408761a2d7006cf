"""pfcdob backend for a DAQ's analog channels (an example to copy).

``--plant simdaq:DEVICE?ai=ai0&ao=ao0`` opens the DAQ device ``DEVICE`` (here only
the stand-in ``sim``) and reads the force sensor's voltage on ``ai``, writes the
regulator's command voltage on ``ao``. The backend speaks volts: the bench file's
``[sensor]`` and ``[command]`` conversions turn them into N and MPa (see bench.toml),
so use it with ``--bench``.

The backend protocol (pfcdob's docs/hardware.md, "Adding a backend"): ``read``,
``write``, ``close``, and optionally ``confirm_safe``, ``describe``, ``events``.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from pfcdob.hw.backends import BackendError
from pfcdob_simdaq.device import DeviceError, open_device

__all__ = ["SimDAQBackend"]


class SimDAQBackend:
    """A DAQ device's analog input (force, V) and output (command, V) as a backend.

    Parameters
    ----------
    address : str
        The device name (``sim``: the software stand-in).
    ai, ao : str
        The analog input of the force sensor and the analog output of the regulator.
    device : object, optional
        An opened device (tests); default ``open_device(address)``.
    """

    def __init__(self, address: str = "sim", *, ai: str = "ai0", ao: str = "ao0",
                 device: Any = None) -> None:
        try:
            self.device = open_device(address) if device is None else device
        except DeviceError as exc:
            raise BackendError(str(exc)) from None
        self.address, self.ai, self.ao = address, ai, ao
        self.events: Counter = Counter()
        self._safe: float | None = None

    def read(self, timeout: float) -> float:
        """The newest force-sensor voltage (a DAQ always has one: never waits)."""
        try:
            return self.device.read_voltage(self.ai)
        except DeviceError as exc:
            raise BackendError(str(exc)) from None

    def write(self, u: float, safe: bool = False) -> None:
        """Set the regulator's command voltage ``u`` (V)."""
        try:
            self.device.write_voltage(self.ao, u)
        except DeviceError as exc:
            raise BackendError(str(exc)) from None
        self._safe = float(u) if safe else None

    def confirm_safe(self, timeout: float = 0.0) -> bool:
        """The output read back is the safe command just written."""
        try:
            return self._safe is not None and self.device.read_output(self.ao) == self._safe
        except DeviceError:
            return False

    def close(self) -> None:
        self.device.close()

    def describe(self) -> dict[str, Any]:
        return {"type": "simdaq", "device": self.address, "ai": self.ai, "ao": self.ao,
                "units": "V"}
