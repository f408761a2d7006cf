"""Baseline controllers for comparison: a SIMC-tuned PI(D) built on ``simple-pid``."""

from __future__ import annotations

import math
from collections.abc import Sequence

import simple_pid

from pfcdob import _validate
from pfcdob.models import FOPDT, check_finite, check_positive

__all__ = ["PIDController", "simc_pi"]


def simc_pi(model: FOPDT, tau_c: float | None = None) -> tuple[float, float]:
    """SIMC PI tuning (Skogestad 2003) for ``K e^{-Ls}/(T s + 1)``.

    ``Kc = T / (K (tau_c + L))``, ``Ti = min(T, 4 (tau_c + L))``.

    Parameters
    ----------
    model : FOPDT
        The plant model: gain ``K``, time constant ``T`` (s), delay ``L`` (s).
    tau_c : float, optional
        Desired closed-loop time constant in s, > 0. Default ``L`` ("tight"
        control), or ``T/10`` for a model without dead time.

    Returns
    -------
    kc : float
        Proportional gain, in input per output units (MPa/N for the finger).
    ti : float
        Integral time in s (integral gain ``kc/ti``).

    Raises
    ------
    TypeError
        If ``model`` is not an ``FOPDT``.
    ValueError
        If ``tau_c`` is not finite and > 0.
    """
    if not isinstance(model, FOPDT):
        raise TypeError("simc_pi needs a pfcdob.FOPDT model")
    if tau_c is None:
        tau_c = model.delay if model.delay > 0 else model.time_constant / 10.0
    tau_c = check_positive("tau_c", tau_c)
    kc = model.time_constant / (model.gain * (tau_c + model.delay))
    ti = min(model.time_constant, 4.0 * (tau_c + model.delay))
    return kc, ti


class PIDController:
    """A PID controller on ``simple_pid.PID`` with the pfcdob controller protocol.

    Parameters
    ----------
    kp, ki, kd : float
        Gains (``ki`` in 1/s units of kp, ``kd`` in s units of kp).
    ts : float
        Sample time in s; passed to simple-pid as ``dt`` each step (no clock).
    u_min, u_max : float, optional
        Output limits (simple-pid's anti-windup clamps the integral).

    Examples
    --------
    >>> import pfcdob
    >>> pid = pfcdob.PIDController.from_fopdt(pfcdob.FOPDT(30.0, 0.15, 0.02), ts=0.002)
    >>> pid.step(1.0, 0.0) > 0
    True
    """

    def __init__(
        self,
        kp: float,
        ki: float = 0.0,
        kd: float = 0.0,
        ts: float = 0.002,
        *,
        u_min: float | None = None,
        u_max: float | None = None,
    ) -> None:
        self.kp = check_finite("kp", kp)
        self.ki = check_finite("ki", ki)
        self.kd = check_finite("kd", kd)
        self.ts = check_positive("ts", ts)
        self.u_min, self.u_max = _validate.limits(u_min, u_max)
        self.delay_samples = 0
        self.preview_horizon = 1
        self.d_hat = 0.0
        self.prediction = math.nan  # PI makes no prediction
        self.model_output = math.nan  # and has no model
        self.reset()

    @classmethod
    def from_fopdt(
        cls, model: FOPDT, ts: float = 0.002, tau_c: float | None = None, *,
        u_min: float | None = None, u_max: float | None = None,
    ) -> PIDController:
        """A SIMC-tuned PI controller for an FOPDT model (see :func:`simc_pi`).

        Parameters
        ----------
        model : FOPDT
            The identified model.
        ts : float
            Sample time in s.
        tau_c : float, optional
            SIMC closed-loop time constant in s (default: the model's delay).
        u_min, u_max : float, optional
            Output limits.
        """
        kc, ti = simc_pi(model, tau_c)
        return cls(kc, kc / ti, 0.0, ts, u_min=u_min, u_max=u_max)

    def reset(self) -> None:
        """Start again: a fresh simple-pid controller (integral cleared), ``u`` = 0."""
        lo = None if self.u_min == -math.inf else self.u_min
        hi = None if self.u_max == math.inf else self.u_max
        self._pid = simple_pid.PID(
            self.kp, self.ki, self.kd, setpoint=0.0, sample_time=None, output_limits=(lo, hi)
        )
        self.u = 0.0

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None = None) -> float:
        """Measurement ``y(k)`` in, input ``u(k)`` out (one PID update with ``dt = ts``).

        Parameters
        ----------
        setpoint : float
            Reference ``r(k)`` in output units (N).
        y : float
            Measurement ``y(k)`` in output units (N).
        preview : sequence of float, optional
            Future references; ignored (``preview_horizon`` is 1), accepted for
            the controller protocol.

        Returns
        -------
        float
            ``u(k)`` in input units (MPa), within ``[u_min, u_max]``.

        Raises
        ------
        TypeError, ValueError
            If ``setpoint`` or ``y`` is not a finite number.
        """
        setpoint, y = _validate.check_sample(setpoint, y)
        pid = self._pid
        pid.setpoint = setpoint
        u = pid(y, dt=self.ts)
        self.u = u
        return u

    def __repr__(self) -> str:
        return (
            f"PIDController(kp={self.kp!r}, ki={self.ki!r}, kd={self.kd!r}, ts={self.ts!r}, "
            f"u_min={self.u_min!r}, u_max={self.u_max!r})"
        )
