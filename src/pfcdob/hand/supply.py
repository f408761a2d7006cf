"""The shared supply of a hand: one reservoir that every finger's regulator fills from.

A hand's fingers are fed by one supply (docs/hand.md): a pump or a shop-air line,
through a supply regulator, into a manifold of volume ``volume`` from which each
finger's pressure regulator draws when it fills its tube and balloon. Its
pressure ``p_s`` (gauge, MPa) follows the flow demand:

* **refill** by the supply regulator towards ``p_set``: first order with time
  constant ``tau`` (exact over a sample), at most ``max_flow`` (the pump's or the
  line's capacity, in MPa L/s of pressure times volume: ``0.1013`` is one normal
  litre a second);
* **demand**: a finger whose regulator outlet rises by ``dp`` over a sample draws
  ``capacity * dp`` (its tube and balloon's effective volume, litres: volume plus
  compliance); exhausting vents to the atmosphere and draws nothing. A continuous
  bleed ``bleed`` per finger (the pilot of a bleed-type regulator) draws always.

What the supply does to a finger's regulator:

* **supply-pressure effect** ``droop``: an unbalanced poppet regulator's outlet
  rises by ``droop`` times a fall of its supply (``p_cmd + droop (p_set - p_s)``);
* **dropout**: the outlet cannot exceed the supply less the regulator's minimum
  differential ``dropout`` (``p_s - dropout``).

Both enter at the finger's input: a disturbance the DOB is built to reject.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from pfcdob.models import check_finite

__all__ = ["SupplyParams"]

#: each parameter: (unit, source, why)
SUPPLY_TABLE = {
    "p_set": ("MPa", "assumption", "a compact pump's regulator, set 0.12 MPa above the "
              "highest pressure the fingers use (p0 = 0.184 MPa, at zero force)"),
    "volume": ("L", "assumption", "a manifold without an accumulator (20 mL): smaller "
               "than one finger's capacity, so one finger's fill shows on the others"),
    "tau": ("s", "assumption", "the supply regulator's refill time constant"),
    "max_flow": ("MPa L/s", "assumption", "the pump's capacity, about 30 NL/min "
                 "(0.1013 MPa L/s is one normal litre a second)"),
    "capacity": ("L", "assumption", "a finger's tube (2 m of 4 mm bore, 25 mL) and balloon "
                 "(5 mL) with its compliance"),
    "droop": ("-", "assumption", "miniature regulators without supply compensation: the "
              "outlet rises by 10 % of a fall of the supply"),
    "dropout": ("MPa", "assumption", "the regulator's minimum inlet-outlet differential"),
    "bleed": ("MPa L/s", "assumption", "per finger, a bleed-type regulator's pilot; none "
              "by default"),
}


@dataclass(frozen=True)
class SupplyParams:
    """The shared supply's parameters (module docstring; docs/hand.md).

    Parameters
    ----------
    p_set : float
        Set pressure of the supply regulator, MPa (gauge), > 0.
    volume : float
        Manifold and reservoir volume, L, > 0.
    tau : float
        Refill time constant, s, > 0.
    max_flow : float
        Largest refill flow, MPa L/s, > 0 (``inf``: none).
    capacity : float
        Each finger's effective volume (tube, balloon, compliance), L, >= 0.
    droop : float
        Supply-pressure effect of the fingers' regulators, >= 0.
    dropout : float
        Minimum inlet-outlet differential of the fingers' regulators, MPa, >= 0.
    bleed : float
        Continuous consumption per finger, MPa L/s, >= 0.
    """

    p_set: float = 0.30
    volume: float = 0.02
    tau: float = 0.12
    max_flow: float = 0.05
    capacity: float = 0.03
    droop: float = 0.10
    dropout: float = 0.02
    bleed: float = 0.0

    def __post_init__(self) -> None:
        for name in ("p_set", "volume", "tau"):
            v = check_finite(name, getattr(self, name))
            if v <= 0.0:
                raise ValueError(f"{name} must be > 0, got {v!r}")
        mf = float(self.max_flow)
        if math.isnan(mf) or mf <= 0.0:
            raise ValueError(f"max_flow must be > 0 (inf: no limit), got {self.max_flow!r}")
        for name in ("capacity", "droop", "dropout", "bleed"):
            v = check_finite(name, getattr(self, name))
            if v < 0.0:
                raise ValueError(f"{name} must be >= 0, got {v!r}")

    def steady_pressure(self, n: int) -> float:
        """The supply pressure at rest with ``n`` fingers bleeding (no filling), MPa.

        The refill balances the bleed: ``p_set - p_s = tau n bleed / volume`` while that
        flow is within ``max_flow``; beyond it no rest exists and this raises.

        Parameters
        ----------
        n : int
            Number of fingers.

        Returns
        -------
        float
        """
        demand = n * self.bleed
        if demand > self.max_flow:
            raise ValueError(f"the bleed of {n} fingers ({demand:g} MPa L/s) exceeds the "
                             f"supply's max_flow {self.max_flow:g}: no steady pressure")
        return self.p_set - self.tau * demand / self.volume

    def to_dict(self) -> dict[str, float]:
        return asdict(self)
