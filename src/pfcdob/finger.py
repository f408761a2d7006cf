"""The virtual balloon finger: a nonlinear simulator of the paper's 1-link finger.

The built-in plant (docs/finger.md). It stands in for the hardware of
Nagase et al.: a silicone balloon with a tendon wrapped around it extends a
1-link finger against a flexing tension spring; the fingertip presses on a
fixed plate and the contact force is measured. The controller must never be
handed this object's internals: it only sees a model identified from the
finger's own step test (:func:`pfcdob.identify.step_test`), as on hardware.

Signal chain, per internal sub-step ``dt = ts / n_sub``:

1. **Regulator.** Command ``p_cmd = p0 - u`` clipped to ``[0, p_max]`` (the
   regulator cannot go below atmospheric or above its rating); first-order
   lag ``tau_reg`` (the pilot valve), then the regulator's own pressure loop,
   second order with natural frequency ``reg_freq`` and damping
   ``reg_damping`` (``p'' + 2 zeta w p' + w^2 p = w^2 p_lag``, ``w = 2 pi
   reg_freq``; ``reg_freq = 0`` leaves it out), give the outlet pressure.
   An underdamped pressure loop adds phase lag near its resonance far beyond
   the dead time that a step test attributes to it (``2 zeta / w``).
   Optional flow limit (``reg_slew`` > 0, in MPa/s): the regulator fills and
   exhausts the tube + balloon volume ``V`` at its limited flow ``Q_max``
   (choked: ``dp/dt <= p_atm Q_max / V``), so the outlet pressure changes by
   at most ``reg_slew dt`` per sub-step and the loop's rate state is held
   within ``+-reg_slew``; the loop continues from the limited outlet. Without
   the loop (``reg_freq = 0``) the limit acts on the pilot-lagged pressure
   directly. A rate limit slows large pressure changes more than small ones
   (the limited part of the change grows with its size).
2. **Tube.** Pure transport delay ``transport_delay`` (rounded to sub-steps)
   gives the balloon pressure ``p``.
3. **Balloon static map.** Above the rubber's threshold pressure the tendon
   force grows with stiffening, ``F_bal(p) = k1 q + k2 q^2`` with the
   over-threshold pressure ``q = s softplus((p - p_th)/s)``.
4. **Balloon dynamics (paper eq. 7).** A fast mode with pressure-dependent
   time constant ``tau_bal(p) = tau_lo + (tau_hi - tau_lo) exp(-q/q_tau)``
   (the balloon is most compliant, hence slowest, just above threshold) and a
   slow viscoelastic creep mode (fraction ``creep_fraction`` of the force,
   time constant ``tau_creep``). In the paper's notation, for the fast mode
   ``dF1/dt + a(p) F1 = b(p) p1`` with ``a(p) = 1/tau_bal(p)`` and
   ``b(p) = a(p) (F0 - F_bal(p)) / p1`` (finite, see :meth:`eq7_coefficients`).
5. **Tendon friction.** A Dahl-type hysteresis: the friction force ``F_f``
   takes a fraction ``friction_rate`` of each change of the balloon force,
   saturating at ``+-friction_force``; the pulley sees ``F = F_raw - F_f``.
   Optional static friction (``stiction_force`` > 0, the breakaway force,
   ``>= friction_force``): a stuck tendon holds, friction taking the whole
   change of the balloon force, until ``|F_f|`` would exceed the breakaway
   force; then it slips, friction drops to the sliding level
   ``+-friction_force`` (the pulley force jumps by the difference) and the
   Dahl law applies while the force keeps changing in the slip's direction.
   When the change reverses, the tendon stops and sticks again. Stick-slip
   of this kind is a hysteresis with a jump, a source of hunting under
   feedback.
6. **Moment balance (paper eq. 6).** ``F1 = F0 - F`` with ``F0`` the spring
   force at the contact angle; in contact ``r F1 = l F_cont``. Contact is
   unilateral: if ``F1 < 0`` the finger lifts off (``F_cont = 0``) and
   extends quasi-statically until the spring balances the tendon,
   ``delta_theta = -F1 / (k_spring r)``, limited by the joint range.
7. **Sensor.** Gaussian noise ``noise_std`` and ADC quantisation
   ``adc_step`` (seeded; :meth:`BalloonFinger.reset` re-seeds). The
   standard-normal samples come from ``numpy.random.Generator(PCG64(seed))``,
   one for the measurement at reset and one per step, so the batch engine
   (:mod:`pfcdob.batch`) reproduces a single finger's noise exactly.

The per-sample equations live in one compiled kernel,
:func:`pfcdob._finger_kernel.finger_step`, shared by this class and the batch
engine.

Plant protocol (used by :func:`pfcdob.simulate` and the step test): ``ts``,
``output``, ``step(u) -> y`` and ``reset()``. The input ``u`` is the paper's
``p1 = p0 - p`` in MPa (docs/algorithms.md §1): ``u = 0`` is zero contact force,
raising ``u`` lowers the pressure and raises the force. Its physical range is
``[u_min, u_max] = [p0 - p_max, p0]``; values outside are clipped by the
regulator, exactly as a real regulator saturates.

Every parameter, its value and its source (paper or assumption, and why) is
listed in :data:`PARAMETER_TABLE`; :func:`format_parameter_table` renders it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from pfcdob import _finger_kernel as _fk
from pfcdob.models import MAX_DELAY_SAMPLES, check_finite, check_positive

_finger_step = _fk.finger_step

#: Normal samples drawn per block from the noise generator (the sequence does not
#: depend on the block size: ``Generator.standard_normal`` blocks concatenate).
NOISE_BLOCK = 1024

__all__ = [
    "PARAMETER_TABLE",
    "BalloonFinger",
    "FingerParams",
    "format_parameter_table",
]


@dataclass(frozen=True)
class FingerParams:
    """Physical parameters of the virtual balloon finger (SI-ish units as named).

    Every field is documented in :data:`PARAMETER_TABLE` with its unit and
    source. Construct with keyword overrides, e.g.
    ``FingerParams(tau_creep=1.0)``; invalid values raise ``ValueError``
    naming the field.

    Parameters
    ----------
    pulley_radius : float
        Pulley radius ``r`` in m (paper, eq. 6). > 0.
    finger_length : float
        Finger length ``l`` in m, joint to contact point (paper, eq. 6). > 0.
    spring_rate : float
        Rate of the flexion (tension) spring in N/m (paper). > 0.
    spring_preload : float
        Initial force of that spring in N (paper). >= 0.
    joint_range_deg : float
        Joint range in deg (paper). > 0.
    contact_angle_deg : float
        Angle in deg, from full flexion, at which the fingertip meets the plate;
        sets ``F0`` and the largest contact force (assumption, calibrated).
        In ``(0, joint_range_deg)``.
    p_max : float
        Upper end of the regulator's range in MPa (paper). > 0.
    tau_reg : float
        Time constant in s of the regulator's pilot-valve lag (assumption,
        calibrated). > 0.
    reg_freq : float
        Natural frequency in Hz of the regulator's pressure loop (assumption,
        calibrated); 0 leaves the loop out. >= 0.
    reg_damping : float
        Damping ratio of that loop, dimensionless (assumption, calibrated). > 0.
    reg_slew : float
        Largest rate of change of the regulator's outlet pressure in MPa/s
        (its flow capacity into the tube + balloon volume; assumption); 0 (the
        default): unlimited. >= 0.
    transport_delay : float
        Tube transport delay in s, rounded to sub-steps (assumption,
        calibrated). >= 0.
    p_threshold : float
        Threshold pressure ``p_th`` in MPa above which the balloon pulls the
        tendon (assumption). >= 0.
    p_smooth : float
        Width ``s`` in MPa of the softplus knee at the threshold (assumption). > 0.
    force_k1 : float
        Linear coefficient of the static map ``F_bal = k1 q + k2 q^2`` in N/MPa
        (an effective area; assumption, calibrated). > 0.
    force_k2 : float
        Quadratic (stiffening) coefficient of that map in N/MPa^2 (assumption,
        calibrated). >= 0.
    tau_bal_lo : float
        Time constant in s of the fast balloon mode far above threshold
        (assumption, calibrated). > 0.
    tau_bal_hi : float
        The same just above threshold (``q = 0``), in s (assumption,
        calibrated). > 0.
    q_tau : float
        Over-threshold pressure scale in MPa over which the time constant
        moves from ``tau_bal_hi`` to ``tau_bal_lo`` (assumption). > 0.
    creep_fraction : float
        Fraction of the balloon force carried by the slow creep mode,
        dimensionless (assumption, calibrated). In [0, 1).
    tau_creep : float
        Time constant of the creep mode in s (assumption). > 0.
    friction_force : float
        Saturation of the tendon's Dahl friction in N, on the tendon
        (assumption, calibrated). >= 0.
    friction_rate : float
        Fraction of each change of the balloon force taken up by friction
        before it saturates, dimensionless (assumption). In [0, 1].
    stiction_force : float
        Breakaway (static) friction force in N, on the tendon (assumption);
        0 (the default): no static friction, the Dahl law alone. Otherwise
        ``>= friction_force``.
    noise_std : float
        Standard deviation of the sensor noise in N (assumption). >= 0.
    adc_step : float
        Quantisation step of the force measurement in N (assumption); 0: none.
        >= 0.
    ts : float
        Sample time in s (paper). > 0.
    n_sub : int
        Internal integration sub-steps per sample (assumption). >= 1.

    Raises
    ------
    ValueError
        For a non-finite or out-of-range field, ``contact_angle_deg >=
        joint_range_deg``, or a ``p_max`` at which the balloon cannot overcome
        the spring (no ``p0`` exists).

    Notes
    -----
    The default value of each field, its source and the reason for it are in
    :data:`PARAMETER_TABLE` (rendered in docs/finger.md).

    Examples
    --------
    >>> p = FingerParams()
    >>> round(p.p0, 4)
    0.1838
    >>> round(p.max_force, 2)
    5.72
    """

    # geometry and spring (paper)
    pulley_radius: float = 0.011
    finger_length: float = 0.030
    spring_rate: float = 1000.0
    spring_preload: float = 5.3
    joint_range_deg: float = 90.0
    contact_angle_deg: float = 53.6228
    # regulator and tube
    p_max: float = 0.6
    tau_reg: float = 0.0278827
    reg_freq: float = 13.9487
    reg_damping: float = 0.900091
    reg_slew: float = 0.0
    transport_delay: float = 0.0216525
    # balloon
    p_threshold: float = 0.05
    p_smooth: float = 0.01
    force_k1: float = 64.4701
    force_k2: float = 389.1
    tau_bal_lo: float = 0.448546
    tau_bal_hi: float = 0.242941
    q_tau: float = 0.10
    creep_fraction: float = 0.0641482
    tau_creep: float = 2.0
    # tendon friction
    friction_force: float = 0.0805125
    friction_rate: float = 0.5
    stiction_force: float = 0.0
    # sensor
    noise_std: float = 0.01
    adc_step: float = 20.0 / 4096.0
    # sampling
    ts: float = 0.002
    n_sub: int = 10

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "n_sub":
                continue
            object.__setattr__(self, f.name, check_finite(f.name, getattr(self, f.name)))
        positive = (
            "pulley_radius", "finger_length", "spring_rate", "joint_range_deg",
            "contact_angle_deg", "p_max", "tau_reg", "reg_damping", "p_smooth", "force_k1",
            "tau_bal_lo", "tau_bal_hi", "q_tau", "tau_creep", "ts",
        )
        for name in positive:
            check_positive(name, getattr(self, name))
        nonneg = (
            "spring_preload", "reg_freq", "reg_slew", "transport_delay", "p_threshold",
            "force_k2", "friction_force", "stiction_force", "noise_std", "adc_step",
        )
        for name in nonneg:
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.creep_fraction < 1.0:
            raise ValueError(f"creep_fraction must be in [0, 1), got {self.creep_fraction!r}")
        if not 0.0 <= self.friction_rate <= 1.0:
            raise ValueError(f"friction_rate must be in [0, 1], got {self.friction_rate!r}")
        if 0.0 < self.stiction_force < self.friction_force:
            raise ValueError(
                f"stiction_force must be 0 or >= friction_force ({self.friction_force!r}), "
                f"got {self.stiction_force!r}"
            )
        if self.contact_angle_deg >= self.joint_range_deg:
            raise ValueError(
                f"contact_angle_deg must be < joint_range_deg ({self.joint_range_deg!r}), "
                f"got {self.contact_angle_deg!r}"
            )
        n_sub = self.n_sub
        if isinstance(n_sub, bool) or not isinstance(n_sub, int | np.integer) or n_sub < 1:
            raise ValueError(f"n_sub must be an integer >= 1, got {n_sub!r}")
        object.__setattr__(self, "n_sub", int(n_sub))
        substeps = self.transport_delay / (self.ts / self.n_sub)
        if substeps > MAX_DELAY_SAMPLES:  # the tube's delay line, one entry a sub-step
            raise ValueError(
                f"transport_delay {self.transport_delay:g} s is {substeps:.3g} sub-steps of "
                f"ts/n_sub = {self.ts / self.n_sub:g} s, above the limit of "
                f"{MAX_DELAY_SAMPLES:,} (the delay line's memory budget): a larger ts")
        if self.balloon_force(self.p_max) <= self.spring_force_at_contact:
            raise ValueError(
                "p_max is too low: the balloon force at p_max "
                f"({self.balloon_force(self.p_max):.3g} N) does not exceed the spring force at "
                f"contact ({self.spring_force_at_contact:.3g} N), so no p0 exists"
            )

    # -- derived quantities ------------------------------------------------
    @property
    def spring_force_at_contact(self) -> float:
        """``F0`` in N: spring force at the contact angle (preload + rate * r * angle)."""
        return self.spring_preload + self.spring_rate * self.pulley_radius * math.radians(
            self.contact_angle_deg
        )

    @property
    def lever_ratio(self) -> float:
        """``r / l``: contact force per net tendon force at the pulley (paper eq. 6)."""
        return self.pulley_radius / self.finger_length

    @property
    def max_force(self) -> float:
        """Largest contact force in N (balloon force zero, ``u`` at ``u_max``)."""
        return self.lever_ratio * (self.spring_force_at_contact - self.balloon_force(0.0))

    def over_threshold(self, p: float) -> float:
        """``q = s softplus((p - p_th)/s)`` in MPa: the smoothed pressure above threshold.

        Parameters
        ----------
        p : float
            Balloon pressure in MPa (gauge).

        Returns
        -------
        float
            ``q`` in MPa, >= 0 and smooth in ``p``; about ``p - p_th`` well
            above the threshold, about 0 well below.
        """
        s = self.p_smooth
        x = (p - self.p_threshold) / s
        if x > 35.0:
            return s * x
        return s * math.log1p(math.exp(x))

    def balloon_force(self, p: float) -> float:
        """Static tendon force of the balloon in N at pressure ``p`` (MPa).

        Parameters
        ----------
        p : float
            Balloon pressure in MPa (gauge).

        Returns
        -------
        float
            ``F_bal(p) = k1 q + k2 q^2`` in N, with ``q`` from :meth:`over_threshold`.
        """
        q = self.over_threshold(p)
        return self.force_k1 * q + self.force_k2 * q * q

    def tau_balloon(self, p: float) -> float:
        """Time constant of the fast balloon mode in s at pressure ``p`` (MPa).

        Parameters
        ----------
        p : float
            Balloon pressure in MPa (gauge).

        Returns
        -------
        float
            ``tau_bal(p) = tau_lo + (tau_hi - tau_lo) exp(-q/q_tau)`` in s:
            ``tau_bal_hi`` at threshold, tending to ``tau_bal_lo`` far above it.
        """
        q = self.over_threshold(p)
        return self.tau_bal_lo + (self.tau_bal_hi - self.tau_bal_lo) * math.exp(-q / self.q_tau)

    @property
    def p0(self) -> float:
        """Pressure in MPa at which the contact force is zero (``F_bal(p0) = F0``)."""
        f0 = self.spring_force_at_contact
        k1, k2, s = self.force_k1, self.force_k2, self.p_smooth
        q = f0 / k1 if k2 == 0.0 else (-k1 + math.sqrt(k1 * k1 + 4.0 * k2 * f0)) / (2.0 * k2)
        # invert q = s log(1 + exp(x)):  x = log(expm1(q/s))
        y = q / s
        x = y + math.log(-math.expm1(-y)) if y > 1.0 else math.log(math.expm1(y))
        return self.p_threshold + s * x

    def sample(
        self, rng: np.random.Generator | int | None, spread: float = 0.2,
        *, include_paper: bool = False,
    ) -> FingerParams:
        """A randomly perturbed copy for Monte-Carlo studies.

        Each parameter whose source is an assumption (and, with
        ``include_paper=True``, each measured paper value too) is multiplied
        by an independent factor uniform in ``[1 - spread, 1 + spread]``;
        ``creep_fraction`` and ``friction_rate`` are clipped to their valid
        ranges. Sampling settings (``ts``, ``n_sub``) are never perturbed.

        Parameters
        ----------
        rng : numpy.random.Generator, int or None
            Random generator or seed.
        spread : float
            Relative half-width of the uniform factors, in [0, 1).
        include_paper : bool
            Also perturb the values taken from the paper (geometry, spring).
        """
        spread = check_finite("spread", spread)
        if not 0.0 <= spread < 1.0:
            raise ValueError(f"spread must be in [0, 1), got {spread!r}")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        for _ in range(100):
            changes: dict[str, float] = {}
            for name, row in PARAMETER_TABLE.items():
                is_paper = row["source"] == "paper"
                if (name in ("ts", "n_sub") or name in _DRAWN_LAST
                        or (is_paper and not include_paper)):
                    continue
                changes[name] = getattr(self, name) * float(gen.uniform(1 - spread, 1 + spread))
            for name in _DRAWN_LAST:  # after the others, and only when in use: the draws of
                if getattr(self, name) != 0.0:  # a finger without it stay as they were
                    changes[name] = getattr(self, name) * float(
                        gen.uniform(1 - spread, 1 + spread))
            changes["creep_fraction"] = min(changes.get("creep_fraction", self.creep_fraction), 0.9)
            changes["friction_rate"] = min(changes.get("friction_rate", self.friction_rate), 1.0)
            if changes.get("stiction_force", 0.0) > 0.0:  # breakaway >= sliding
                changes["stiction_force"] = max(
                    changes["stiction_force"],
                    changes.get("friction_force", self.friction_force))
            if "contact_angle_deg" in changes:
                jr = changes.get("joint_range_deg", self.joint_range_deg)
                changes["contact_angle_deg"] = min(changes["contact_angle_deg"], 0.95 * jr)
            try:
                return replace(self, **changes)
            except ValueError:  # e.g. p_max too low for the drawn spring: draw again
                continue
        raise ValueError("could not draw a valid parameter set; reduce spread")  # pragma: no cover

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


#: Every parameter: unit, source ("paper" or "assumption") and the reason.
PARAMETER_TABLE: dict[str, dict[str, str]] = {
    "pulley_radius": {"unit": "m", "source": "paper",
                      "why": "pulley radius r = 11 mm (eq. 6)"},
    "finger_length": {"unit": "m", "source": "paper",
                      "why": "finger length l = 30 mm (eq. 6)"},
    "spring_rate": {"unit": "N/m", "source": "paper",
                    "why": "flexion spring 1.0 N/mm"},
    "spring_preload": {"unit": "N", "source": "paper",
                       "why": "spring initial force 5.3 N"},
    "joint_range_deg": {"unit": "deg", "source": "paper", "why": "joint range 90 deg"},
    "contact_angle_deg": {"unit": "deg", "source": "assumption (calibrated)",
        "why": ("plate position in the 90 deg range; F0 = 5.3 N + 1.0 N/mm * r * angle and the "
                "largest contact force (r/l) F0 cover the 1-3 N steps. Calibrated in 35-65 deg "
                "(first guess 45 deg)")},
    "p_max": {"unit": "MPa", "source": "paper",
              "why": "electro-pneumatic regulator range, about 0.5-0.6 MPa"},
    "tau_reg": {"unit": "s", "source": "assumption (calibrated)",
        "why": ("pilot valve lag of the regulator, ms to tens of ms; calibrated in 1-30 ms (first"
                " guess 10 ms)")},
    "reg_freq": {"unit": "Hz", "source": "assumption (calibrated)",
        "why": ("natural frequency of the regulator's pressure loop loaded by the tube and "
                "balloon; calibrated in 2-15 Hz (first guess 10 Hz)")},
    "reg_damping": {"unit": "-", "source": "assumption (calibrated)",
        "why": ("damping ratio of that loop; calibrated in 0.15-1.0 (first guess 0.7)")},
    "reg_slew": {"unit": "MPa/s", "source": "assumption",
        "why": ("largest rate of change of the outlet pressure (the regulator's flow into tube +"
                " balloon); 0: unlimited. Choked flow: dp/dt = 0.1 MPa * Q / V; small"
                " electro-pneumatic regulators deliver a few to tens of L/min (ANR) into about"
                " 5-20 mL (balloon 17.8 x 5.8 x 25 mm, about 2 mL, plus 1-3 m of 2.5 mm bore"
                " tube): about 0.2-10 MPa/s")},
    "transport_delay": {"unit": "s", "source": "assumption (calibrated)",
        "why": ("tube of ~1-3 m at the speed of sound plus valve dead time; calibrated in 5-30 ms"
                " (first guess 15 ms)")},
    "p_threshold": {"unit": "MPa", "source": "assumption",
                    "why": "a 1.6 mm silicone wall needs a few tens of kPa before the "
                           "balloon expands against the tendon"},
    "p_smooth": {"unit": "MPa", "source": "assumption",
                 "why": "width of the threshold knee (rubber does not switch sharply)"},
    "force_k1": {"unit": "N/MPa", "source": "assumption (calibrated)",
        "why": ("effective area, 40-100 mm^2 of the inner projected area 17.8 mm x 25 mm = 445 "
                "mm^2; calibrated (first guess 60 mm^2)")},
    "force_k2": {"unit": "N/MPa^2", "source": "assumption (calibrated)",
        "why": ("stiffening: the wrap area grows as the oval rounds; calibrated in 20-400 "
                "N/MPa^2 (first guess 200)")},
    "tau_bal_lo": {"unit": "s", "source": "assumption (calibrated)",
        "why": ("fill/exhaust time constant of balloon + tube through the regulator's limited "
                "flow, far above threshold; calibrated in 0.1-0.5 s (first guess 0.25 s)")},
    "tau_bal_hi": {"unit": "s", "source": "assumption (calibrated)",
        "why": ("the same just above threshold (eq. 7's pressure-dependent a(p)); calibrated in "
                "0.1-0.8 s (first guess 0.4 s). The search made it faster than tau_bal_lo, the "
                "reverse of the first guess (most compliant, hence slowest, near threshold)")},
    "q_tau": {"unit": "MPa", "source": "assumption",
              "why": "pressure scale over which the compliance falls"},
    "creep_fraction": {"unit": "-", "source": "assumption (calibrated)",
        "why": ("silicone rubber creeps by 5-25 % within seconds; calibrated (first guess 12 %)")},
    "tau_creep": {"unit": "s", "source": "assumption",
                  "why": "viscoelastic relaxation time of silicone, seconds; kept slower "
                         "than the pneumatics so creep is a distinct slow mode (first "
                         "guess 0.6 s, set to 2 s with the balloon calibration)"},
    "friction_force": {"unit": "N", "source": "assumption (calibrated)",
        "why": ("tendon-balloon friction on the nylon sheet, 0.01-0.3 N on the tendon (up to "
                "0.11 N at the tip); calibrated (first guess 0.1 N)")},
    "friction_rate": {"unit": "-", "source": "assumption",
                      "why": "Dahl-model stickiness: the fraction of a force change "
                             "absorbed by friction before it saturates"},
    "stiction_force": {"unit": "N", "source": "assumption",
        "why": ("breakaway force of the tendon on the nylon sheet (static friction); 0: none."
                " Static friction of polymer on polymer exceeds the sliding one by 10-100 %, so"
                " a physical value is 0 or 1-2 x friction_force (about 0.3-0.6 N)")},
    "noise_std": {"unit": "N", "source": "assumption",
                  "why": "load-cell noise, sigma about 0.01 N"},
    "adc_step": {"unit": "N", "source": "assumption",
                 "why": "12-bit ADC over a +-10 N load-cell range: 20/4096 N"},
    "ts": {"unit": "s", "source": "paper", "why": "control sample time 2 ms"},
    "n_sub": {"unit": "-", "source": "assumption",
              "why": "internal sub-steps per sample (0.2 ms): integration error "
                     "well below the noise"},
}


def format_parameter_table(params: FingerParams | None = None) -> str:
    """The parameter table as Markdown (name, value, unit, source, why).

    Parameters
    ----------
    params : FingerParams, optional
        The values to list (default: the nominal ``FingerParams()``); units,
        sources and reasons come from :data:`PARAMETER_TABLE`.

    Returns
    -------
    str
        A Markdown table, one row per field, followed by a line of derived
        quantities (``F0``, ``r/l``, ``p0``, the input range, the largest
        contact force).
    """
    params = FingerParams() if params is None else params
    lines = ["| parameter | value | unit | source | why |", "|---|---|---|---|---|"]
    for name, row in PARAMETER_TABLE.items():
        value = getattr(params, name)
        lines.append(f"| `{name}` | {value:.6g} | {row['unit']} | {row['source']} | {row['why']} |")
    lines.append("")
    lines.append(
        f"Derived: F0 = {params.spring_force_at_contact:.4g} N, r/l = {params.lever_ratio:.4g}, "
        f"p0 = {params.p0:.4g} MPa, u range [{params.p0 - params.p_max:.4g}, "
        f"{params.p0:.4g}] MPa, max contact force {params.max_force:.4g} N."
    )
    return "\n".join(lines)


#: Optional mechanisms added after the first population studies: :meth:`FingerParams.sample`
#: draws them after every other parameter and only when they are in use (non-zero), so
#: that a finger without them is drawn exactly as before they existed.
_DRAWN_LAST = ("reg_slew",)


def _seed_int(seed: int | None) -> int:
    if seed is None:
        return int(np.random.SeedSequence().generate_state(1)[0])
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 or None, got {seed!r}")
    return int(seed)


class BalloonFinger:
    """The virtual balloon finger (a nonlinear plant; see the module docstring).

    Parameters
    ----------
    params : FingerParams, optional
        Physical parameters; defaults to the nominal set.
    seed : int or None
        Seed of the sensor noise. ``None`` draws a seed once; :meth:`reset`
        always restores the same noise sequence.
    u_init : float
        Input in MPa at which the finger starts in equilibrium (default 0:
        pressure p0, zero contact force).
    **overrides
        Any field of :class:`FingerParams` (e.g. ``tau_creep=1.0``,
        ``noise_std=0.0``, ``ts=0.001``); unknown names raise ``TypeError``.

    Attributes
    ----------
    ts : float
        Sample time in s.
    output : float
        Latest measurement in N (noisy, quantised).
    u_min, u_max : float
        Physical input range ``p0 - p_max`` and ``p0`` in MPa.

    Examples
    --------
    >>> finger = BalloonFinger(seed=0)
    >>> round(finger.true_force, 6)
    0.0
    >>> for _ in range(1000):
    ...     y = finger.step(0.05)
    >>> 2.0 < finger.true_force < 3.0
    True
    """

    def __init__(
        self, params: FingerParams | None = None, *, seed: int | None = 0,
        u_init: float = 0.0, **overrides: Any,
    ) -> None:
        params = FingerParams() if params is None else params
        if not isinstance(params, FingerParams):
            raise TypeError(f"params must be a FingerParams, got {type(params).__name__}")
        if overrides:
            known = {f.name for f in fields(FingerParams)}
            unknown = sorted(set(overrides) - known)
            if unknown:
                raise TypeError(f"unknown finger parameter(s): {', '.join(unknown)}")
            params = replace(params, **overrides)
        self._params = params
        self._seed = _seed_int(seed)
        self._u_init = check_finite("u_init", u_init)
        self._p0 = params.p0
        self._f0 = params.spring_force_at_contact
        self._ratio = params.lever_ratio
        self._contact_rad = math.radians(params.contact_angle_deg)
        self._kp = _fk.finger_params(params)
        self._s = _fk.finger_state(self._kp)
        self.reset()

    # -- protocol ------------------------------------------------------------
    @property
    def ts(self) -> float:
        """Sample time in s."""
        return self._params.ts

    @property
    def output(self) -> float:
        """The latest measurement in N."""
        return self._y

    def reset(self) -> None:
        """Restore the initial equilibrium (at ``u_init``) and re-seed the noise."""
        self._rng = np.random.Generator(np.random.PCG64(self._seed))
        self._z = self._rng.standard_normal(NOISE_BLOCK)
        self._zi = 1
        self._y = float(_fk.finger_reset(self._s, self._kp, self._u_init, self._z[0]))

    def step(self, u: float) -> float:
        """Apply ``u`` (MPa, ``p1 = p0 - p``) for one sample time and return the measurement.

        Parameters
        ----------
        u : float
            Input in MPa, the paper's ``p1 = p0 - p``, held over the sample
            (zero-order hold). Values outside ``[u_min, u_max]`` are clipped by
            the regulator, not rejected.

        Returns
        -------
        float
            The measurement in N at the end of the sample (noisy,
            quantised); also :attr:`output`.

        Raises
        ------
        ValueError
            If ``u`` is not a finite real number (the state is left unchanged).
        """
        try:
            u = float(u)
        except (TypeError, ValueError):
            raise ValueError(f"u must be a real number, got {u!r}") from None
        if not math.isfinite(u):
            raise ValueError(f"u must be finite, got {u!r}")
        if self._zi == NOISE_BLOCK:
            self._refill_noise()
        zi = self._zi
        self._zi = zi + 1
        y = _finger_step(self._s, self._kp, u, self._z[zi])
        self._y = y
        return y

    def _fused_finger(self) -> tuple[BalloonFinger, float, float, bool, None] | None:
        """This finger for :mod:`pfcdob._fused` (no input limits but the regulator's, a
        non-finite measurement not held), or None for a subclass or a finger whose
        ``step`` was replaced on the instance (a wrapper that counts or records)."""
        if type(self) is BalloonFinger and "step" not in self.__dict__:
            return self, -math.inf, math.inf, False, None
        return None

    def _refill_noise(self) -> None:
        """The next block of noise samples, as :meth:`step` draws it at a block's end."""
        self._rng.standard_normal(NOISE_BLOCK, out=self._z)
        self._zi = 0

    # -- analysis access ---------------------------------------------------------
    @property
    def params(self) -> FingerParams:
        """The physical parameters (frozen)."""
        return self._params

    @property
    def u_init(self) -> float:
        """The input the finger rests at after :meth:`reset` (MPa)."""
        return self._u_init

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def p0(self) -> float:
        """Pressure in MPa at which the contact force is zero."""
        return self._p0

    @property
    def u_min(self) -> float:
        """Lowest useful input ``p0 - p_max`` in MPa (largest pressure, finger lifted)."""
        return self._p0 - self._params.p_max

    @property
    def u_max(self) -> float:
        """Highest useful input ``p0`` in MPa (zero pressure, largest force)."""
        return self._p0

    @property
    def time(self) -> float:
        """Simulated time since reset in s."""
        return self._s[_fk.X_STEPS] * self._params.ts

    @property
    def true_force(self) -> float:
        """Noise-free contact force ``F_cont`` in N (always >= 0)."""
        return float(self._s[_fk.X_FORCE])

    @property
    def in_contact(self) -> bool:
        return bool(self._s[_fk.X_F1] >= 0.0)

    @property
    def angle_deg(self) -> float:
        """Joint angle in deg from full flexion (the contact angle while in contact)."""
        return math.degrees(self._contact_rad + float(self._s[_fk.X_EXT]))

    @property
    def state(self) -> dict[str, float]:
        """All internal states (pressures in MPa, forces in N, angle in deg)."""
        s = self._s.tolist()
        return {
            "time": self.time,
            "pressure_command": s[_fk.X_PCMD],
            "regulator_pressure": s[_fk.X_PREG],
            "regulator_outlet": s[_fk.X_POUT],
            "balloon_pressure": s[_fk.X_PBAL],
            "balloon_force_fast": s[_fk.X_FFAST],
            "balloon_force_creep": s[_fk.X_FCREEP],
            "friction_force": s[_fk.X_FFRIC],
            "tendon_force": s[_fk.X_FRAW] - s[_fk.X_FFRIC],
            "F0": self._f0,
            "F1": s[_fk.X_F1],
            "contact_force": s[_fk.X_FORCE],
            "angle_deg": self.angle_deg,
        }

    def equilibrium_input(self, force: float) -> float:
        """The constant input (MPa) at which the finger rests at ``force`` N (bisection).

        Parameters
        ----------
        force : float
            The contact force in N, within the finger's range at rest.

        Returns
        -------
        float
            The input in MPa (to about 1e-15 of the input range).

        Raises
        ------
        ValueError
            If ``force`` is not within the finger's range at rest.
        """
        force = check_finite("force", force)

        def at(u: float) -> float:
            return BalloonFinger(self.params, seed=self._seed, u_init=u).true_force

        lo, hi = self.u_min, self.u_max
        f_lo, f_hi = at(lo), at(hi)
        if not f_lo <= force <= f_hi:
            raise ValueError(f"force {force:g} N is outside the finger's range at rest "
                             f"[{f_lo:.4g}, {f_hi:.4g}] N")
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if at(mid) < force:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def linearize(self, force: float, *, step: float = 0.01, duration: float = 4.0) -> Any:
        """The finger's small-signal FOPDT model at an operating force.

        From rest at the input that holds ``force`` (:meth:`equilibrium_input`), a
        step of the input that moves the force by ``step`` of it, recorded on the
        noise-free force (``true_force``: no sensor noise, no quantisation) and
        fitted by :func:`pfcdob.identify.fit_fopdt`. The gain depends on the
        force and on the step's size: a 1 % step is small enough for the
        finger's friction to hold part of it back (docs/analysis.md gives the
        gains with and without friction).

        Parameters
        ----------
        force : float
            The operating force in N.
        step : float
            The step's size as a fraction of ``force`` (small: the response stays
            linear), > 0.
        duration : float
            Record length in s (the step at 0.5 s).

        Returns
        -------
        FOPDT
        """
        from pfcdob.identify import fit_fopdt, step_test
        from pfcdob.models import FOPDT

        step = check_finite("step", step)
        if not 0 < step < 0.5:
            raise ValueError(f"step must be in (0, 0.5), got {step!r}")
        u0 = self.equilibrium_input(force)
        probe = BalloonFinger(self.params, seed=self._seed, u_init=u0)
        f0 = probe.true_force
        du = step * max(force, 0.05)
        # the input step that moves the force by du: the local slope of the static map
        slope = (BalloonFinger(self.params, seed=self._seed, u_init=u0 + 1e-4).true_force
                 - f0) / 1e-4
        if not slope > 0:
            raise ValueError(f"the finger does not respond at {force:g} N (no contact?)")
        data = step_test(probe, du / slope, duration=duration, t_step=0.5, u0=u0,
                         reset=False)
        fit = fit_fopdt(data.t, data.u, data.y_true)
        return FOPDT(fit.gain, fit.time_constant, fit.delay)

    @property
    def kernel_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """``(state, params)`` arrays of :mod:`pfcdob._finger_kernel` (live views, not copies)."""
        return self._s, self._kp

    def static_force(self, u: float) -> float:
        """Steady-state true contact force in N at constant ``u`` (MPa), without friction.

        Parameters
        ----------
        u : float
            Constant input in MPa (clipped to the regulator's range as in :meth:`step`).

        Returns
        -------
        float
            ``(r/l) max(0, F0 - F_bal(p))`` in N with ``p = p0 - u`` clipped to
            ``[0, p_max]``: creep settled, no friction, no noise.

        Raises
        ------
        ValueError
            If ``u`` is not finite.
        """
        u = check_finite("u", u)
        pc = min(max(self._p0 - u, 0.0), self._params.p_max)
        return max(0.0, self._ratio * (self._f0 - self._params.balloon_force(pc)))

    def eq7_coefficients(self, p: float) -> tuple[float, float]:
        """``(a(p), b(p))`` of the paper's eq. 7 for the fast balloon mode.

        ``a = 1/tau_bal(p)`` in 1/s and ``b = a (F0 - F_bal(p)) / (p0 - p)`` in
        N/(MPa s), so that the static solution of ``dF1/dt + a F1 = b p1`` is
        the static map. At ``p = p0`` the limit ``b = a dF_bal/dp`` is used.

        Parameters
        ----------
        p : float
            Balloon pressure in MPa (gauge).

        Returns
        -------
        tuple of float
            ``(a, b)``: ``a`` in 1/s and ``b`` in N/(MPa s).

        Raises
        ------
        ValueError
            If ``p`` is not finite.
        """
        p = check_finite("p", p)
        par = self._params
        a = 1.0 / par.tau_balloon(p)
        p1 = self._p0 - p
        if abs(p1) < 1e-9:
            h = 1e-6
            slope = (par.balloon_force(p + h) - par.balloon_force(p - h)) / (2 * h)
            return a, a * slope
        return a, a * (self._f0 - par.balloon_force(p)) / p1

    def __repr__(self) -> str:
        defaults = FingerParams()
        changed = {k: v for k, v in self._params.to_dict().items() if v != getattr(defaults, k)}
        extra = "".join(f", {k}={v!r}" for k, v in changed.items())
        return f"BalloonFinger(seed={self._seed!r}, u_init={self._u_init!r}{extra})"

