"""Input linearisation through the static characteristic (a Hammerstein plant).

A balloon's force answers its pressure through a static curve ``F = f(u)``
(it stiffens, then flattens near the top) followed by the dynamics, a
first-order lag with dead time of unit static gain. Seen from the *static
force* ``v = f(u)`` the plant is then linear, ``y = H(s) v`` with ``H(0) = 1``.
:class:`InputLinearized` puts the inverse curve after a controller designed on
``H``: the controller commands the static force it wants, and the plant gets
``u = f^-1(v)``. The controller sees a near-linear plant over the whole range;
what remains of the mismatch (the curve's error, its hysteresis, the
dynamics' change with the pressure) is left to the DOB.

The curve comes from :func:`pfcdob.staircase.static_map` (a slow ramp up and
down: ``pfcdob identify --static-map``); its up and down branches are
averaged (:meth:`pfcdob.staircase.StaticMap.characteristic`). Between its
points the curve is linear; beyond its ends it goes on with the end segments'
slopes. See docs/identification.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pfcdob.models import FOPDT, check_finite

__all__ = ["InputLinearized"]


class InputLinearized:
    """A controller of the static force, applied through the inverse static characteristic.

    Parameters
    ----------
    controller : Controller
        Designed on the plant seen from the static force ``v`` (N for the
        finger): its model's input is ``v``, its static gain about 1, its
        input limits ``force_at(u_min)`` and ``force_at(u_max)``
        (:meth:`design` builds such a PFC+DOB).
    u, force : array_like
        Points of the static characteristic ``force = f(u)``: at least two,
        ``u`` strictly increasing and ``force`` strictly increasing (so that
        the curve has an inverse).
    u_min, u_max : float, optional
        The plant-input limits: the input is clipped to them after the
        inverse (default: none).

    Notes
    -----
    :attr:`u` is the plant input (MPa); :attr:`v` the static force the
    controller commanded; :attr:`d_hat`, :attr:`prediction` and
    :attr:`model_output` are the controller's, in force units (the
    observer's estimate is a static force, not a pressure).

    Examples
    --------
    >>> import pfcdob
    >>> lin = InputLinearized.design([0.0, 0.1, 0.2], [0.0, 5.0, 6.0],
    ...                              pfcdob.FOPDT(50.0, 0.4, 0.06), ts=0.002, tclrt=0.1,
    ...                              u_min=0.0, u_max=0.2)
    >>> round(lin.input_for(5.5), 12)
    0.15
    """

    def __init__(self, controller: Any, u: Sequence[float], force: Sequence[float], *,
                 u_min: float | None = None, u_max: float | None = None) -> None:
        self._u, self._f = _characteristic(u, force)
        self.controller = controller
        self.u_min = -math.inf if u_min is None else check_finite("u_min", u_min)
        self.u_max = math.inf if u_max is None else check_finite("u_max", u_max)
        if self.u_min > self.u_max:
            raise ValueError(f"u_min ({self.u_min!r}) must be <= u_max ({self.u_max!r})")
        self.ts = float(controller.ts)
        self.delay_samples = int(getattr(controller, "delay_samples", 0))
        self.preview_horizon = int(getattr(controller, "preview_horizon", 1))
        self.u = 0.0
        self.v = 0.0

    @classmethod
    def design(cls, u: Sequence[float], force: Sequence[float], model: FOPDT, ts: float,
               tclrt: float, *, u_min: float, u_max: float, **kwargs: Any) -> InputLinearized:
        """PFC (+ DOB) on the unit-gain dynamics of ``model``, behind the inverse curve.

        Parameters
        ----------
        u, force : array_like
            The static characteristic (see the class).
        model : FOPDT
            The identified model: its time constant and dead time (its gain is
            the curve's business).
        ts, tclrt : float
            Sample time and T_CLRT (s).
        u_min, u_max : float
            The plant-input limits (MPa), mapped through the curve to the
            controller's limits. Beyond the curve's points the limit is
            carried along the end slope: below the contact (the finger's
            vacuum side) that is a force the plant cannot produce, which lets
            the controller release as hard as the plain design does.
        **kwargs
            Passed to :class:`pfcdob.PFCDOB` (``cutoff_hz``, ``dob``, ...);
            not ``u_min``/``u_max``/``rate_limit`` (the rate of a pressure is not a
            rate of the static force).

        Returns
        -------
        InputLinearized
        """
        from pfcdob.pfc_dob import PFCDOB

        if not isinstance(model, FOPDT):
            raise TypeError(f"model must be a pfcdob.FOPDT, got {type(model).__name__}")
        if "rate_limit" in kwargs:
            raise ValueError("rate_limit is not available with input linearisation (the "
                             "controller commands a static force, not a pressure)")
        pts = _characteristic(u, force)
        lo, hi = (float(_forward(pts, check_finite(n, v))) for n, v in
                  (("u_min", u_min), ("u_max", u_max)))
        inner = PFCDOB(FOPDT(1.0, model.time_constant, model.delay), ts, tclrt, u_min=lo,
                       u_max=hi, **kwargs)
        return cls(inner, pts[0], pts[1], u_min=u_min, u_max=u_max)

    def force_at(self, u: float) -> float:
        """The static force of an input (the curve, extended at its ends).

        Parameters
        ----------
        u : float
            The plant input (MPa).
        """
        return float(_forward((self._u, self._f), u))

    def input_for(self, force: float) -> float:
        """The input whose static force is ``force`` (the inverse curve), not clipped.

        Parameters
        ----------
        force : float
            The static force (N).
        """
        return float(_forward((self._f, self._u), force))

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None = None) -> float:
        """Measurement y(k) in, plant input u(k) = f^-1(v(k)) out (clipped to the limits).

        Parameters
        ----------
        setpoint : float
            The setpoint c(k) (N).
        y : float
            The measurement y(k) (N).
        preview : sequence of float, optional
            Future setpoints, as :meth:`pfcdob.PFCDOB.step` takes them.

        Raises
        ------
        TypeError, ValueError
            As the controller does for a bad setpoint or measurement.
        """
        v = self.controller.step(setpoint, y, preview)
        self.v = float(v)
        self.u = min(max(self.input_for(self.v), self.u_min), self.u_max)
        return self.u

    def reset(self, u0: float = 0.0, y0: float | None = None) -> None:
        """Return to rest, or start at a steady operating point (bumpless).

        Parameters
        ----------
        u0 : float
            The input the plant has been held at; the controller starts at the
            static force ``force_at(u0)``.
        y0 : float, optional
            The measurement there (default that static force). ``reset()`` is
            the rest at ``u = 0`` with ``y = 0``: ``step(0, 0)`` then returns
            0 even where the curve does not pass through the origin.
        """
        if u0 == 0.0 and y0 is None:  # at rest: u = 0, y = 0, whatever the curve gives at 0
            v0 = self.force_at(0.0)
            if self.u_min <= 0.0 <= self.u_max:
                self.controller.reset(u0=v0, y0=0.0)
            else:
                self.controller.reset()
            self.u, self.v = 0.0, v0
            return
        u0 = check_finite("u0", u0)
        if not self.u_min <= u0 <= self.u_max:
            raise ValueError(f"u0 = {u0!r} is beyond the limits [{self.u_min!r}, "
                             f"{self.u_max!r}]")
        v0 = self.force_at(u0)
        self.controller.reset(u0=v0, y0=v0 if y0 is None else y0)
        self.u, self.v = u0, v0

    @property
    def d_hat(self) -> float:
        """The controller's disturbance estimate (a static force, N)."""
        return float(self.controller.d_hat)

    @property
    def prediction(self) -> float:
        return float(self.controller.prediction)

    @property
    def model_output(self) -> float:
        return float(self.controller.model_output)

    def __repr__(self) -> str:
        return (f"InputLinearized({self.controller!r}, {len(self._u)} points, "
                f"u in [{self._u[0]:.4g}, {self._u[-1]:.4g}])")


def _characteristic(u: Sequence[float], force: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The curve's points, checked: finite, >= 2, both strictly increasing."""
    u_arr = np.asarray(u, dtype=float).reshape(-1)
    f_arr = np.asarray(force, dtype=float).reshape(-1)
    if u_arr.shape != f_arr.shape or u_arr.size < 2:
        raise ValueError("u and force must be sequences of the same length, at least 2 points")
    if not (np.all(np.isfinite(u_arr)) and np.all(np.isfinite(f_arr))):
        raise ValueError("the static characteristic has non-finite points")
    for name, a in (("u", u_arr), ("force", f_arr)):
        bad = np.flatnonzero(np.diff(a) <= 0)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"the static characteristic's {name} must increase strictly "
                             f"(point {i + 1}: {a[i + 1]!r} after {a[i]!r}); a curve that "
                             "does not rise has no inverse")
    return u_arr, f_arr


def _forward(pts: tuple[np.ndarray, np.ndarray], x: float) -> float:
    """Piecewise-linear ``pts[1]`` of ``pts[0]`` at ``x``, extended with the end slopes."""
    xs, ys = pts
    if x < xs[0]:
        return float(ys[0] + (x - xs[0]) * (ys[1] - ys[0]) / (xs[1] - xs[0]))
    if x > xs[-1]:
        return float(ys[-1] + (x - xs[-1]) * (ys[-1] - ys[-2]) / (xs[-1] - xs[-2]))
    return float(np.interp(x, xs, ys))
