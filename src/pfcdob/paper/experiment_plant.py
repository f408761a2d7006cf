"""The experiment plant: the finger as it has varied since its step test (declared).

:class:`PlantVariation` names the physical parameters that changed (scaled
x0.6-x1.7, or shifted: transport delay +0-30 ms, contact angle +-10 deg), each
with a physical story (:data:`STORIES`); :data:`EXPERIMENT_PLANT` is the
shipped one, chosen by the calibration (:mod:`pfcdob.paper.calibration`,
docs/finger.md). Re-exported by :mod:`pfcdob.paper.variation`.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from pfcdob.finger import FingerParams

__all__ = ["EXPERIMENT_PLANT", "LIMITS", "STORIES", "PlantVariation"]

#: The declared bounds of a variation: ``"scale"`` factors for any named
#: parameter, ``"add"`` shifts only for the parameters listed, in their units.
LIMITS: dict[str, Any] = {
    "scale": (0.6, 1.7),
    "add": {"transport_delay": (0.0, 0.030), "contact_angle_deg": (-10.0, 10.0)},
}

#: The physical story of each parameter a variation may change (docs/finger.md).
STORIES: dict[str, str] = {
    "tau_bal_lo": "the balloon fills and exhausts more slowly than at the step test: a "
                  "lower supply pressure behind the regulator, or silicone stiffened by "
                  "cold or ageing, so the same flow moves the wall less quickly",
    "tau_bal_hi": "the same fill time just above the threshold pressure (it moves with "
                  "tau_bal_lo: one cause)",
    "force_k1": "the balloon's effective area has changed: rubber ageing or a tendon "
                "that has slipped on the balloon since the step test",
    "force_k2": "the stiffening of the wrap moves with the effective area (one cause)",
    "transport_delay": "a longer or re-routed tube between regulator and balloon since "
                       "the step test (about 3 ms per metre at the speed of sound)",
    "contact_angle_deg": "the plate has been moved along the finger's joint range",
    "friction_force": "tendon friction has grown: a worn nylon sheet or a dry tendon",
    "creep_fraction": "the silicone creeps more: warmer or aged rubber",
    "tau_reg": "a slower pilot valve in the regulator (contamination, lower supply)",
    "reg_freq": "the regulator's pressure loop is loaded by a larger volume (a longer "
                "tube)",
    "reg_damping": "the regulator's pressure loop is damped differently (a longer tube)",
}


class PlantVariation:
    """The experiment plant: named finger parameters scaled or shifted from nominal.

    Parameters
    ----------
    changes : mapping
        ``{name: ("scale" | "add", value)}`` with ``name`` a
        :class:`pfcdob.FingerParams` field that has a story in
        :data:`STORIES`. Scale factors must lie in ``LIMITS["scale"]``
        (x0.6-x1.7); shifts are allowed only for the parameters of
        ``LIMITS["add"]`` (transport delay +0-30 ms, contact angle +-10 deg).
        Empty: the plant has not varied.

    Raises
    ------
    ValueError
        One line naming the change at fault: an unknown parameter, a kind
        other than ``scale``/``add``, a non-finite value or one beyond the
        declared bounds.

    Examples
    --------
    >>> v = PlantVariation({"transport_delay": ("add", 0.01)})
    >>> from pfcdob.finger import FingerParams
    >>> round(v.apply(FingerParams(transport_delay=0.02)).transport_delay, 3)
    0.03
    >>> PlantVariation({"transport_delay": ("add", 0.05)})
    Traceback (most recent call last):
    ...
    ValueError: experiment_plant: transport_delay add 0.05 is outside the declared 0-0.03
    """

    def __init__(self, changes: dict[str, Any] | None = None) -> None:
        checked: dict[str, tuple[str, float]] = {}
        for name, spec in (changes or {}).items():
            if name not in STORIES:
                raise ValueError(f"experiment_plant: {name!r} is not a parameter a variation "
                                 f"may change (choose from {', '.join(sorted(STORIES))})")
            if (not isinstance(spec, tuple | list) or len(spec) != 2
                    or spec[0] not in ("scale", "add")):
                raise ValueError(f"experiment_plant: {name} must be [\"scale\" | \"add\", "
                                 f"value], got {spec!r}")
            how, v = spec
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"experiment_plant: {name} {how} must be a finite number, "
                                 f"got {v!r}")
            if how == "scale":
                lo, hi = LIMITS["scale"]
            elif name in LIMITS["add"]:
                lo, hi = LIMITS["add"][name]
            else:
                raise ValueError(f"experiment_plant: {name} may only be scaled (shifts are "
                                 f"declared for {', '.join(LIMITS['add'])})")
            if not lo <= v <= hi:
                raise ValueError(f"experiment_plant: {name} {how} {v:g} is outside the "
                                 f"declared {lo:g}-{hi:g}")
            checked[name] = (how, float(v))
        self._changes = checked

    @property
    def changes(self) -> dict[str, tuple[str, float]]:
        """``{name: (kind, value)}`` (a copy)."""
        return dict(self._changes)

    def __bool__(self) -> bool:
        return bool(self._changes)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PlantVariation) and self._changes == other._changes

    def __hash__(self) -> int:
        return hash(tuple(sorted(self._changes.items())))

    def __repr__(self) -> str:
        return f"PlantVariation({self._changes!r})"

    def apply(self, params: FingerParams) -> FingerParams:
        """``params`` as varied (a new :class:`pfcdob.FingerParams`; ``params`` unchanged)."""
        kw = {}
        for name, (how, v) in self._changes.items():
            x = getattr(params, name)
            kw[name] = x * v if how == "scale" else x + v
        return replace(params, **kw) if kw else params

    def size(self) -> float:
        """The variation's size: per change ``|ln factor| / ln 1.7`` or shift over its bound.

        A change at the edge of its declared bound counts 1; no change counts 0.
        Parameters that move together (``tau_bal_lo`` with ``tau_bal_hi``,
        ``force_k1`` with ``force_k2``) count once, by the larger.
        """
        sizes: dict[str, float] = {}
        for name, (how, v) in self._changes.items():
            if how == "scale":
                s = abs(math.log(v)) / math.log(LIMITS["scale"][1])
            else:
                lo, hi = LIMITS["add"][name]
                s = abs(v) / max(abs(lo), abs(hi))
            group = _GROUPS.get(name, name)
            sizes[group] = max(sizes.get(group, 0.0), s)
        return float(sum(sizes.values()))

    def to_dict(self) -> dict[str, Any]:
        """metrics.json's ``experiment_plant``: ``{"changes", "story"}``; ``{}`` if none."""
        if not self._changes:
            return {}
        return {"changes": {k: [h, v] for k, (h, v) in self._changes.items()},
                "story": {k: STORIES[k] for k in self._changes}}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> PlantVariation:
        """The inverse of :meth:`to_dict` (also accepts the bare ``changes`` mapping)."""
        if not d:
            return cls({})
        if not isinstance(d, dict):
            raise ValueError(f"experiment_plant must be a table, got {d!r}")
        return cls(d.get("changes", d) if "changes" in d else d)


#: parameters that vary together: one physical cause, counted once in :meth:`PlantVariation.size`
_GROUPS = {"tau_bal_hi": "tau_bal_lo", "force_k2": "force_k1"}

#: The shipped experiment plant (the calibration's choice; docs/calibration.md).
EXPERIMENT_PLANT = PlantVariation({"tau_bal_lo": ("scale", 1.47918),
                                   "tau_bal_hi": ("scale", 1.47918)})

