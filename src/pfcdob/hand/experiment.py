"""The coupling experiment on a virtual hand: what one finger's move does to the others.

:func:`identify_channels` runs one step test per channel (a pulse, the others held)
and fits each FOPDT, with the coupling it shows on every other channel;
:func:`coupling_experiment` designs PFC and PFC+DOB per channel from those models
(the paper's T_CLRT and Q) and runs, on the coupled hand and on the same hand
uncoupled, each finger in turn stepping 1 -> 3 -> 1 N while the others hold 1 N,
and a grasp (every finger 0 -> 2 N together). What the DOB does to the held fingers
is measured, never tuned (docs/hand.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pfcdob._validate import per_channel
from pfcdob.dob import PAPER_CUTOFF_HZ
from pfcdob.hand.hand import Hand
from pfcdob.hand.supply import SupplyParams
from pfcdob.models import FOPDT

__all__ = ["ChannelFit", "HandExperiment", "coupling_experiment", "identify_channels"]

#: the paper's design: T_CLRT (s) and the Q cutoff (Hz, eq. 11 as printed, 60 rad/s)
PAPER_TCLRT = 0.1
#: the held force, the step's top and the grasp's force (N)
HOLD, TOP, GRASP = 1.0, 3.0, 2.0
#: one finger's event: up at 0, back at UP, the next finger at UP + BACK (s)
UP, BACK = 2.0, 2.0
#: the grasp's length (s)
GRASP_SECONDS = 4.0


@dataclass(frozen=True)
class ChannelFit:
    """One channel's step test: its FOPDT and what it did to the other channels.

    Attributes
    ----------
    channel : int
    model : FOPDT
        The channel's identified model (rounded to the sample time).
    coupling : list of dict
        Per other channel: ``channel``, ``peak`` (the largest deviation of its
        smoothed force from where it rested, N, signed), ``time`` (s after the
        pulse began).
    warnings : list of str
        The fit's findings (:meth:`pfcdob.identify.FOPDTFit.check`): empty unless the
        checks were not strict (``identify_channels(strict=False)``).
    """

    channel: int
    model: FOPDT
    coupling: list[dict[str, float]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    """Centred moving mean over ``k`` samples (the noise off a deviation's peak)."""
    return np.convolve(y, np.ones(k) / k, mode="same")


def identify_channels(hand: Hand, amplitude: float = 0.05, *, held: Any = None,
                      start: float | None = None, rest: float = 0.5,
                      pulse: float = 2.5, strict: bool = True) -> list[ChannelFit]:
    """One step test per channel (a pulse of ``amplitude`` MPa from rest, the others held).

    Each channel in turn: the hand at rest with the others at ``held`` and this
    channel at ``start``, ``rest`` s, the channel's input up by ``amplitude`` for
    ``pulse`` s and back for ``pulse`` s. The channel's FOPDT is fitted to the whole
    pulse (:func:`pfcdob.identify.fit_fopdt`, its checks strict); every other
    channel's deviation from its rest is the coupling (a pulse, because a finger's
    force rises as its balloon vents: the supply is loaded when it fills again, on
    the way back; and the others held in contact, since a finger at zero force
    lifts off rather than showing a change).

    Parameters
    ----------
    hand : Hand or pfcdob.hw.steptest.PacedHand
        The hand (left at rest at ``held``), or a multi-channel plant paced in real
        time (its ``reset`` waits for rest; samples it could not read are left out
        of the fits, at most 10 %; it is left holding ``held``, which it needs given).
    amplitude : float
        The pulse in MPa (> 0: the force rises).
    held : float or array_like, optional
        The inputs the other channels hold (MPa); default the hand's resting inputs.
    start : float, optional
        The stepped channel's input before its pulse (MPa); default its ``held``.
    rest, pulse : float
        Seconds held before the pulse, and the pulse's up and back halves.
    strict : bool
        Raise :class:`pfcdob.identify.IdentificationError` when a channel's fit fails
        its checks (default); False keeps the fit and its findings
        (``ChannelFit.warnings``).

    Returns
    -------
    list of ChannelFit
    """
    from pfcdob.identify import UNREAD_WHY, UntrustworthyFit, _say_resumed, fit_fopdt

    ts = hand.ts
    if held is None and not hasattr(hand, "u_init"):
        raise ValueError("held: give the inputs the other channels hold (a paced plant has "
                         "no resting inputs of its own)")
    held = hand.u_init if held is None else per_channel(held, hand.n, "held", what="finger")
    n_rest, n_half = int(round(rest / ts)), int(round(pulse / ts))
    n = n_rest + 2 * n_half
    t = np.arange(n) * ts
    smooth = max(1, int(round(0.05 / ts)))
    out = []
    for j in range(hand.n):
        base = held.copy()
        if start is not None:
            base[j] = start
        hand.reset(u_init=base)
        u = np.tile(base, (n, 1))
        u[n_rest:n_rest + n_half, j] += amplitude
        y = np.empty((n, hand.n))
        y0 = hand.output
        resumed = getattr(hand, "resumed", 0)  # a paced plant's pauses (a stalled caller)
        for k in range(n):
            y[k] = y0  # y(t_k), measured before u(t_k) acts (as identify.step_test)
            y0 = hand.step(u[k])
        _say_resumed(hand, resumed, f"channel {j}'s step test")
        good = np.isfinite(y).all(axis=1)  # a paced plant's unread samples: left out
        if good.sum() < 0.9 * n:
            raise ValueError(f"channel {j}'s step test: only {int(good.sum())} of {n} "
                             f"samples read {UNREAD_WHY}")
        fit = fit_fopdt(t[good], u[good, j], y[good, j])
        try:
            findings = fit.check(strict=strict)
        except UntrustworthyFit as exc:
            raise UntrustworthyFit(f"channel {j}: {exc}") from None
        coupling = []
        before, after = good[:n_rest], good[n_rest:]
        for i in range(hand.n):
            if i != j:
                dev = _smooth(y[n_rest:, i][after] - np.mean(y[:n_rest, i][before]), smooth)
                at = int(np.argmax(np.abs(dev)))
                coupling.append({"channel": i, "peak": float(dev[at]),
                                 "time": int(np.flatnonzero(after)[at]) * ts})
        out.append(ChannelFit(j, fit.rounded_model(ts), coupling, list(findings)))
    if isinstance(hand, Hand):
        hand.reset(u_init=held)
    else:  # a paced plant: left holding them (the caller writes its safe command next)
        hand.step(held)
    return out


def staircase_channels(hand: Hand, levels: Any, *, held: Any = None, hold: float = 3.0,
                       t_first: float = 0.5,
                       each: Callable[[int, Any], Any] | None = None) -> list[Any]:
    """One staircase per channel (:func:`pfcdob.staircase.staircase_test`), the others held.

    Each channel in turn: the hand at rest with the others at ``held`` and this channel
    at input 0, ``t_first`` s, then up and back down the ``levels`` (``hold`` s each).
    Its own input and force are recorded; :func:`pfcdob.staircase.identify_staircase`
    makes a channel's map of its record.

    Parameters
    ----------
    hand : Hand or pfcdob.hw.steptest.PacedHand
        As :func:`identify_channels` (a paced plant's unread samples are left out of the
        records, at most 10 %; it is left holding ``held``).
    levels : sequence of float
        The input levels in MPa, strictly increasing, above 0, within the hand's limits
        when it has them (:func:`pfcdob.staircase.check_levels`).
    held : float or array_like, optional
        The inputs the other channels hold (MPa); default the hand's resting inputs.
    hold, t_first : float
        Seconds at each level, and at rest before the first step.
    each : callable, optional
        ``each(j, record)``, called with channel ``j``'s record as soon as it is taken,
        before the next channel moves (e.g. to fit it: an exception it raises stops the
        experiment there, with the plant where that channel's staircase left it: the
        caller's cleanup writes its safe command).

    Returns
    -------
    list of pfcdob.identify.StepTestData
        One record per channel.
    """
    from pfcdob.identify import UNREAD_WHY, StepTestData, _say_resumed
    from pfcdob.staircase import check_levels, staircase_signal

    ts = hand.ts
    if held is None and not hasattr(hand, "u_init"):
        raise ValueError("held: give the inputs the other channels hold (a paced plant has "
                         "no resting inputs of its own)")
    held = hand.u_init if held is None else per_channel(held, hand.n, "held", what="finger")
    lo, hi = getattr(hand, "u_min", None), getattr(hand, "u_max", None)  # every finger's
    lv = check_levels(levels, (None if lo is None else float(np.max(lo)),
                               None if hi is None else float(np.min(hi))))
    sig = staircase_signal(lv, ts, hold=hold, t_first=t_first)
    n = sig.size
    t = np.arange(n) * ts
    out = []
    for j in range(hand.n):
        base = held.copy()
        base[j] = 0.0
        hand.reset(u_init=base)
        u = np.tile(base, (n, 1))
        u[:, j] = sig
        y = np.empty(n)
        y0 = hand.output
        resumed = getattr(hand, "resumed", 0)
        for k in range(n):
            y[k] = y0[j]  # y(t_k), measured before u(t_k) acts (as identify.record_input)
            y0 = hand.step(u[k])
        _say_resumed(hand, resumed, f"channel {j}'s staircase")
        good = np.isfinite(y)
        if good.sum() < 0.9 * n:
            raise ValueError(f"channel {j}'s staircase: only {int(good.sum())} of {n} "
                             f"samples read {UNREAD_WHY}")
        out.append(StepTestData(t[good], sig[good], y[good], ts))
        if each is not None:
            each(j, out[-1])
    if isinstance(hand, Hand):
        hand.reset(u_init=held)
    else:
        hand.step(held)
    return out


@dataclass
class HandExperiment:
    """What :func:`coupling_experiment` measured (``to_dict`` is hand.json)."""

    channels: int
    ts: float
    supply: SupplyParams
    fits: list[ChannelFit]
    coupled: dict[str, Any]
    uncoupled: dict[str, Any]
    traces: dict[str, dict[str, np.ndarray]] = field(repr=False, default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"channels": self.channels,
                "coupling": self.coupled["coupling"], "grasp": self.coupled["grasp"],
                "supply": {**self.supply.to_dict(),
                           "min_pressure": self.coupled["supply_min"]},
                "uncoupled": {"coupling": self.uncoupled["coupling"],
                              "grasp": self.uncoupled["grasp"]},
                "models": [{"channel": f.channel, "gain": f.model.gain,
                            "time_constant": f.model.time_constant, "delay": f.model.delay,
                            "coupling": f.coupling} for f in self.fits],
                "design": {"tclrt": PAPER_TCLRT, "cutoff_hz": PAPER_CUTOFF_HZ,
                           "hold_n": HOLD, "top_n": TOP, "grasp_n": GRASP}}


def _bank(fits: list[ChannelFit], hand: Hand, dob: bool) -> Any:
    from pfcdob.bank import ControllerBank
    from pfcdob.pfc_dob import PFCDOB

    return ControllerBank([
        PFCDOB(f.model, hand.ts, PAPER_TCLRT, dob=dob, cutoff_hz=PAPER_CUTOFF_HZ,
               u_min=float(hand.u_min[f.channel]), u_max=float(hand.u_max[f.channel]))
        for f in fits])


def _run(hand: Hand, bank: Any, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed loop over the setpoints ``r`` (samples x N): true forces, inputs, supply."""
    forces = np.empty_like(r)
    inputs = np.empty_like(r)
    supply = np.empty(r.shape[0])
    y = hand.output
    for k in range(r.shape[0]):
        u = bank.step(r[k], y)
        y = hand.step(u)
        forces[k], inputs[k], supply[k] = hand.true_force, u, hand.supply_pressure
    return forces, inputs, supply


def _events(n: int, ts: float) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    """The setpoints of the finger-in-turn steps and each event's (channel, start, end)."""
    m_up, m_back = int(round(UP / ts)), int(round(BACK / ts))
    lead = m_back
    r = np.full((lead + n * (m_up + m_back), n), HOLD)
    events = []
    for j in range(n):
        a = lead + j * (m_up + m_back)
        r[a:a + m_up, j] = TOP
        events.append((j, a, a + m_up + m_back))
    return r, events


def _measure(hand: Hand, fits: list[ChannelFit], start: np.ndarray) -> dict[str, Any]:
    """Both controllers on ``hand``: the held fingers' deviations and the grasp."""
    from pfcdob.metrics import settling_time

    n, ts = hand.n, hand.ts
    r, events = _events(n, ts)
    out: dict[str, Any] = {"coupling": {}, "grasp": {}, "supply_min": math.inf}
    traces: dict[str, np.ndarray] = {}
    for name, dob in (("pfc", False), ("pfc_dob", True)):
        hand.reset(u_init=start)
        bank = _bank(fits, hand, dob)
        bank.reset(u0=start, y0=np.full(n, HOLD))
        forces, _, supply = _run(hand, bank, r)
        peak, rms = np.zeros(n), np.zeros(n)
        for j, a, b in events:
            dev = forces[a:b] - HOLD
            for i in range(n):
                if i != j:
                    peak[i] = max(peak[i], float(np.max(np.abs(dev[:, i]))))
                    rms[i] = max(rms[i], float(np.sqrt(np.mean(dev[:, i] ** 2))))
        out["coupling"][name] = {"max_deviation": peak.tolist(), "rms_deviation": rms.tolist()}
        out["supply_min"] = min(out["supply_min"], float(np.min(supply)))
        traces[name] = forces
        traces[f"{name}_supply"] = supply
        # the grasp: every finger from rest at zero force to GRASP together
        hand.reset(u_init=0.0)
        bank.reset()
        g = np.full((int(round(GRASP_SECONDS / ts)), n), GRASP)
        gf, _, gs = _run(hand, bank, g)
        out["supply_min"] = min(out["supply_min"], float(np.min(gs)))
        tg = np.arange(g.shape[0]) * ts
        out["grasp"][name] = {"settling_time": [
            settling_time(tg, np.r_[0.0, g[1:, i]], gf[:, i]) for i in range(n)]}
        traces[f"{name}_grasp"] = gf
    out["traces"] = traces
    return out


def coupling_experiment(channels: int = 4, *, seed: int = 0, spread: float = 0.1,
                        supply: SupplyParams | None = None) -> HandExperiment:
    """Identify, design and run the coupling experiment on a virtual hand (module doc).

    Parameters
    ----------
    channels : int
        Fingers (>= 2: a coupling needs another finger).
    seed : int
        Seed of the fingers' parameters and noise.
    spread : float
        Relative spread of the fingers' parameters about the calibrated finger.
    supply : SupplyParams, optional
        The shared supply (default :class:`SupplyParams()`).

    Returns
    -------
    HandExperiment
    """
    from pfcdob.finger import BalloonFinger

    if isinstance(channels, bool) or not isinstance(channels, int) or channels < 2:
        raise ValueError(f"channels must be an integer >= 2, got {channels!r}")
    supply = SupplyParams() if supply is None else supply
    hand = Hand(channels, seed=seed, spread=spread, supply=supply)
    start = np.array([BalloonFinger(replace(p, noise_std=0.0)).equilibrium_input(HOLD)
                      for p in hand.params])
    # the paper's identification (from zero force) per channel, the others held at 1 N
    fits = identify_channels(hand, held=start, start=0.0)
    twin = Hand(channels, params=hand.params, seed=seed, supply=supply, coupled=False)
    coupled, uncoupled = _measure(hand, fits, start), _measure(twin, fits, start)
    traces = {"coupled": coupled.pop("traces"), "uncoupled": uncoupled.pop("traces")}
    return HandExperiment(channels, hand.ts, supply, fits, coupled, uncoupled, traces)
