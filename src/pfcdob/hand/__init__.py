"""A hand: many balloon fingers, one supply, and a bank of controllers (docs/hand.md).

:class:`Hand` steps N virtual fingers (:class:`pfcdob.BalloonFinger`'s kernel) fed by
one supply (:class:`SupplyParams`) whose pressure sags as fingers fill, a
disturbance at every other finger's input; :class:`pfcdob.ControllerBank` steps N
controllers in one compiled call.
"""

from pfcdob.hand.hand import MAX_CHANNELS, Hand
from pfcdob.hand.supply import SupplyParams

__all__ = ["MAX_CHANNELS", "Hand", "SupplyParams"]
