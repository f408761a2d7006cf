"""Staircase identification: one FOPDT per operating level, and the map over the force.

A staircase step test holds the input at each of a few levels in turn, up and
then down (``0 -> l1 -> ... -> ln -> ... -> l1 -> 0``), long enough for the
output to settle at each. Every step is then fitted alone by
:func:`pfcdob.fit_fopdt` (with its checks): the record from a little before the
step to the next one, the input taken relative to its level before the step.
A step's operating force is the middle of the settled forces before and after
it, so its K is the secant gain there. Up and down steps between the same two
levels give the hysteresis; their average is the map's point
(:class:`pfcdob.ModelMap`). See docs/identification.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pfcdob.identify import (
    FitResult,
    IdentificationError,
    StepTestData,
    fit_fopdt,
    record_input,
)
from pfcdob.models import FOPDT, ModelMap, check_finite, check_positive

__all__ = ["StaircaseLevel", "StaircaseResult", "StaticMap", "check_levels",
           "identify_staircase", "staircase_inputs", "staircase_signal", "staircase_test",
           "static_map",
           "static_map_test"]

#: seconds of each level's record before its step that its fit uses
PRE_STEP = 0.3
#: fraction of a hold, at its end, averaged for the settled force
SETTLED_FRACTION = 0.2


def check_levels(levels: Sequence[float], u_limits: tuple[float | None, float | None]
                 | None = None) -> tuple[float, ...]:
    """The staircase's input levels, checked: finite, strictly increasing, within limits.

    Parameters
    ----------
    levels : sequence of float
        The levels in input units (MPa for the finger), from the lowest.
    u_limits : (low, high), optional
        The actuator's limits (either may be None).

    Returns
    -------
    tuple of float

    Raises
    ------
    ValueError
        One line naming the first bad level.
    """
    try:
        lv = tuple(float(v) for v in levels)
    except (TypeError, ValueError):
        raise ValueError(f"levels must be numbers, got {levels!r}") from None
    if not lv:
        raise ValueError("give at least one level")
    for i, v in enumerate(lv):
        if not math.isfinite(v):
            raise ValueError(f"level {i + 1} is not finite ({v!r})")
    for i in range(1, len(lv)):
        if lv[i] <= lv[i - 1]:
            raise ValueError(f"levels must be strictly increasing (the staircase goes up "
                             f"through them, then down): level {i + 1} ({lv[i]:g}) <= level "
                             f"{i} ({lv[i - 1]:g})")
    if lv[0] <= 0:
        raise ValueError(f"levels must be above the rest input 0, got {lv[0]:g}")
    lo, hi = u_limits or (None, None)
    for i, v in enumerate(lv):
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ValueError(f"level {i + 1} ({v:g}) is outside the actuator's limits "
                             f"[{lo if lo is not None else '-inf'}, "
                             f"{hi if hi is not None else 'inf'}]")
    return lv


def staircase_inputs(levels: Sequence[float], down: bool = True) -> list[float]:
    """The inputs held in turn: ``l1 ... ln`` then (``down``) ``l(n-1) ... l1, 0``.

    Parameters
    ----------
    levels : sequence of float
        Checked levels (:func:`check_levels`).
    down : bool
        Come back down through the levels to rest.
    """
    up = [float(v) for v in levels]
    return up + ([*up[-2::-1], 0.0] if down else [])


def staircase_test(plant: Any, levels: Sequence[float], *, hold: float = 3.0,
                   t_first: float = 0.5, down: bool = True, reset: bool = True
                   ) -> StepTestData:
    """Run the staircase on a plant and record it (from rest at input 0).

    Parameters
    ----------
    plant : object
        Follows the plant protocol (``ts``, ``output``, ``step(u)``, ``reset()``);
        its ``u_min``/``u_max``, when it has them, bound the levels.
    levels : sequence of float
        Input levels, strictly increasing, above 0 (:func:`check_levels`).
    hold : float
        Seconds at each level (> 0): long enough for the output to settle.
    t_first : float
        Seconds at rest before the first step.
    down : bool
        Come back down (the hysteresis needs it).
    reset : bool
        Reset the plant first.

    Returns
    -------
    StepTestData
    """
    lv = check_levels(levels, (getattr(plant, "u_min", None), getattr(plant, "u_max", None)))
    ts = check_positive("plant.ts", plant.ts)
    u = staircase_signal(lv, ts, hold=hold, t_first=t_first, down=down)
    if reset:
        plant.reset()
    return record_input(plant, u, ts)


def staircase_signal(levels: Sequence[float], ts: float, *, hold: float = 3.0,
                     t_first: float = 0.5, down: bool = True) -> np.ndarray:
    """The staircase's input, one value per sample of ``ts`` (:func:`staircase_test`'s).

    0 for ``t_first`` s, then each of :func:`staircase_inputs` for ``hold`` s.

    Returns
    -------
    numpy.ndarray
    """
    hold = check_positive("hold", hold)
    t_first = check_positive("t_first", t_first)
    ts = check_positive("ts", ts)
    from pfcdob.loop import run_samples

    seq = staircase_inputs(levels, down)
    n_first, n_hold = int(round(t_first / ts)), int(round(hold / ts))
    n = run_samples(t_first + hold * len(seq), ts) + 1
    u = np.zeros(n)
    for i, v in enumerate(seq):
        u[n_first + i * n_hold:] = v
    return u


@dataclass(frozen=True)
class StaircaseLevel:
    """One step of the staircase and its fit.

    Parameters
    ----------
    u_from, u : float
        The input before and after the step.
    force_from, force_to : float
        The settled output before and after (the mean of the last 20 % of each hold).
    fit : FitResult
        The step's FOPDT fit (its model, standard errors, checks).
    t0 : float
        The record's time at the start of the fitted window (the fit's own ``t``
        starts at 0 there).
    """

    u_from: float
    u: float
    force_from: float
    force_to: float
    fit: FitResult = field(repr=False)
    t0: float = 0.0

    @property
    def direction(self) -> str:
        """``"up"`` or ``"down"``."""
        return "up" if self.u > self.u_from else "down"

    @property
    def force(self) -> float:
        """The operating force: the middle of the forces before and after the step."""
        return 0.5 * (self.force_from + self.force_to)

    @property
    def model(self) -> FOPDT:
        """The fitted FOPDT (its delay not rounded)."""
        return self.fit.model

    def to_dict(self) -> dict[str, Any]:
        """The JSON of ``identify --staircase``: u, force, gain, time_constant, delay, ..."""
        m = self.model
        return {"u": self.u, "u_from": self.u_from, "direction": self.direction,
                "force": self.force, "force_from": self.force_from, "force_to": self.force_to,
                "gain": m.gain, "time_constant": m.time_constant, "delay": m.delay,
                "stderr": dict(self.fit.stderr), "r2": self.fit.r2,
                "residual_rms": self.fit.residual_rms, "warnings": list(self.fit.warnings)}


@dataclass(frozen=True)
class StaircaseResult:
    """The staircase's steps, fitted; the map and the hysteresis (see the module docstring).

    Parameters
    ----------
    levels : tuple of StaircaseLevel
        Every step, in the order of the record.
    """

    levels: tuple[StaircaseLevel, ...]

    @property
    def warnings(self) -> list[str]:
        """Every step's findings, each prefixed with its step."""
        return [f"step {i + 1} ({lv.u_from:g} -> {lv.u:g}): {w}"
                for i, lv in enumerate(self.levels) for w in lv.fit.warnings]

    def pairs(self) -> list[tuple[StaircaseLevel, StaircaseLevel | None]]:
        """Each up step with the down step between the same two inputs (or None)."""
        downs = {(lv.u, lv.u_from): lv for lv in self.levels if lv.direction == "down"}
        return [(lv, downs.get((lv.u_from, lv.u))) for lv in self.levels
                if lv.direction == "up"]

    def hysteresis(self) -> list[dict[str, float]]:
        """Per up/down pair: the settled force at the upper input going up and coming down,
        and the two fits' gains and time constants."""
        out = []
        for up, dn in self.pairs():
            if dn is None:
                continue
            out.append({"u": up.u, "force_up": up.force_to, "force_down": dn.force_from,
                        "force_difference": dn.force_from - up.force_to,
                        "gain_up": up.model.gain, "gain_down": dn.model.gain,
                        "time_constant_up": up.model.time_constant,
                        "time_constant_down": dn.model.time_constant})
        return out

    def model_map(self) -> ModelMap:
        """The map: one point per up step (averaged with its down step when there is one)."""
        pts = []
        for up, dn in self.pairs():
            group = [up] if dn is None else [up, dn]
            force = float(np.mean([g.force for g in group]))
            model = FOPDT(*(float(np.mean([getattr(g.model, k) for g in group]))
                            for k in ("gain", "time_constant", "delay")))
            pts.append((force, model))
        if not pts:
            raise IdentificationError("the staircase has no up step to map")
        pts.sort(key=lambda p: p[0])
        return ModelMap([p[0] for p in pts], [p[1] for p in pts])

    def plot(self, t: Any, u: Any, y: Any) -> Any:
        """The record with every step's fit, the input, and the map; a matplotlib Figure.

        Parameters
        ----------
        t, u, y : array_like
            The record the result was identified from.

        Returns
        -------
        matplotlib.figure.Figure
            Top: the force and each step's fitted response (up steps solid, down
            dashed); middle: the input; bottom: K, T and L of every step over its
            operating force (up and down marked), the map's points joined.
        """
        import matplotlib.pyplot as plt

        t, u, y = (np.asarray(a, dtype=float) for a in (t, u, y))
        fig = plt.figure(figsize=(9, 7.5))
        gs = fig.add_gridspec(3, 3, height_ratios=[2.2, 1.0, 1.6])
        ax = fig.add_subplot(gs[0, :])
        axu = fig.add_subplot(gs[1, :], sharex=ax)
        ax.plot(t, y, ".", ms=1.5, color="0.55", label="measured force")
        for i, lv in enumerate(self.levels):
            style = "-" if lv.direction == "up" else "--"
            ax.plot(lv.t0 + lv.fit.t, lv.fit.predict(), style, lw=1.3, color=f"C{i % 10}",
                    label=f"step {i + 1} fit" if i < 10 else None)
        ax.set_ylabel("force [N]")
        ax.set_title(f"staircase: {len(self.levels)} steps, each fitted by an FOPDT")
        ax.legend(fontsize=7, ncol=4, loc="best")
        axu.step(t, u, where="post", color="k", lw=1)
        axu.set_ylabel("input u [MPa]")
        axu.set_xlabel("t [s]")
        mm = self.model_map()
        for j, (key, label) in enumerate((("gain", "K [N/MPa]"), ("time_constant", "T [s]"),
                                          ("delay", "L [s]"))):
            a = fig.add_subplot(gs[2, j])
            for d, mark in (("up", "^"), ("down", "v")):
                pts = [(lv.force, getattr(lv.model, key)) for lv in self.levels
                       if lv.direction == d]
                if pts:
                    a.plot(*zip(*pts, strict=True), mark, label=d)
            a.plot(mm.forces, [getattr(m, key) for m in mm.models], "k-", lw=0.8, label="map")
            a.set_xlabel("operating force [N]")
            a.set_ylabel(label)
            a.grid(True, alpha=0.3)
            if j == 0:
                a.legend(fontsize=7)
        fig.tight_layout()
        return fig

    def to_dict(self) -> dict[str, Any]:
        """``{"levels": [...], "hysteresis": [...], "map": {...}}``."""
        return {"levels": [lv.to_dict() for lv in self.levels],
                "hysteresis": self.hysteresis(), "map": self.model_map().to_dict()}


def _changes(u: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.diff(u) != 0.0) + 1


def identify_staircase(t: Any, u: Any, y: Any, *, pre: float = PRE_STEP,
                       strict: bool = False) -> StaircaseResult:
    """Fit an FOPDT to every step of a recorded staircase.

    Parameters
    ----------
    t, u, y : array_like
        The record (as :func:`pfcdob.fit_fopdt` takes it): ``u`` piecewise
        constant with at least one change, each level held until the next.
    pre : float
        Seconds before each step included in its fit (the output at rest there).
    strict : bool
        Raise on any finding of any step's fit.

    Returns
    -------
    StaircaseResult

    Raises
    ------
    IdentificationError
        For a record without a step, a hold too short to settle (the fit's
        "record too short" finding: raised whether or not ``strict``), or, with
        ``strict``, any finding; one line.
    """
    t, u, y = (np.asarray(a, dtype=float).reshape(-1) for a in (t, u, y))
    if not (t.shape == u.shape == y.shape) or t.size < 3:
        raise IdentificationError("t, u and y must be 1-D arrays of the same length (>= 3)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise IdentificationError("the record has non-finite values")
    pre = check_finite("pre", pre)
    ch = _changes(u)
    if ch.size == 0:
        raise IdentificationError("the input never changes: no step to fit")
    bounds = [0, *ch.tolist(), t.size]
    levels = []
    for j, k in enumerate(ch.tolist()):
        start, end = bounds[j], bounds[j + 2]
        prev_len = k - start
        tail = max(1, int(SETTLED_FRACTION * prev_len))
        f_from = float(np.mean(y[k - tail:k]))
        this_len = end - k
        f_to = float(np.mean(y[end - max(1, int(SETTLED_FRACTION * this_len)):end]))
        k0 = max(start, int(np.searchsorted(t, t[k] - pre)))
        seg = slice(k0, end)
        fit = fit_fopdt(t[seg] - t[k0], u[seg] - u[k - 1], y[seg], initial_transient=False)
        short = [w for w in fit.warnings if w.startswith("record too short")]
        if short:
            need = fit.checks.get("settle_needed", math.nan)
            raise IdentificationError(
                f"step {j + 1} ({u[k - 1]:g} -> {u[k]:g}): the hold of {t[end - 1] - t[k]:.3g} "
                f"s is too short to settle (4 T + L = {need:.3g} s): hold each level longer")
        levels.append(StaircaseLevel(float(u[k - 1]), float(u[k]), f_from, f_to, fit,
                                     float(t[k0])))
    res = StaircaseResult(tuple(levels))
    if strict and res.warnings:
        raise IdentificationError(f"staircase not trustworthy: {'; '.join(res.warnings)}")
    return res


# -- the static map: a slow ramp up and down ---------------------------------------------


def static_map_test(plant: Any, u_top: float, *, ramp_time: float = 30.0,
                    t_first: float = 0.5, reset: bool = True) -> StepTestData:
    """A slow ramp of the input from 0 to ``u_top`` and back, recorded (from rest).

    Parameters
    ----------
    plant : object
        Follows the plant protocol; its ``u_min``/``u_max`` bound ``u_top``.
    u_top : float
        The ramp's top (input units), above 0.
    ramp_time : float
        Seconds up, and as many down (> 0): slow against the plant's T + L.
    t_first : float
        Seconds at rest first.
    reset : bool
        Reset the plant first.

    Returns
    -------
    StepTestData
    """
    (u_top,) = check_levels([u_top], (getattr(plant, "u_min", None),
                                      getattr(plant, "u_max", None)))
    ramp_time = check_positive("ramp_time", ramp_time)
    t_first = check_positive("t_first", t_first)
    ts = check_positive("plant.ts", plant.ts)
    from pfcdob.loop import run_samples

    n = run_samples(t_first + 2 * ramp_time, ts) + 1
    t = np.arange(n) * ts
    u = u_top * np.clip(1.0 - np.abs(t - t_first - ramp_time) / ramp_time, 0.0, None)
    u[t < t_first] = 0.0
    if reset:
        plant.reset()
    return record_input(plant, u, ts)


@dataclass(frozen=True)
class StaticMap:
    """The static force-input characteristic from a ramp up and down, binned.

    Parameters
    ----------
    u : numpy.ndarray
        The bins' centres (input units).
    force_up, force_down : numpy.ndarray
        The mean force in each bin going up and coming down (nan: no sample).
    lag : float
        The delay (s) by which the force was aligned with the input.
    """

    u: np.ndarray
    force_up: np.ndarray
    force_down: np.ndarray
    lag: float

    @property
    def hysteresis(self) -> np.ndarray:
        """``force_down - force_up`` per bin."""
        return self.force_down - self.force_up

    def characteristic(self) -> tuple[np.ndarray, np.ndarray]:
        """The curve between the branches: ``(u, force)`` per bin, for input linearisation.

        The mean of the force going up and coming down (the one branch where
        the other has no sample; bins with neither are left out). See
        :class:`pfcdob.InputLinearized`.
        """
        f = np.where(np.isnan(self.force_up), self.force_down,
                     np.where(np.isnan(self.force_down), self.force_up,
                              0.5 * (self.force_up + self.force_down)))
        keep = np.isfinite(f)
        return self.u[keep].copy(), f[keep]

    def to_dict(self) -> dict[str, Any]:
        """``{"u", "force_up", "force_down", "hysteresis", "max_hysteresis", "lag"}``."""
        def js(a: np.ndarray) -> list[float | None]:
            return [None if not math.isfinite(v) else float(v) for v in a]

        h = self.hysteresis
        return {"u": js(self.u), "force_up": js(self.force_up),
                "force_down": js(self.force_down), "hysteresis": js(h),
                "max_hysteresis": float(np.nanmax(np.abs(h))) if np.isfinite(h).any()
                else None, "lag": self.lag}


def static_map(t: Any, u: Any, y: Any, *, bins: int = 16, lag: float = 0.0) -> StaticMap:
    """Bin a ramp's record into the static characteristic, going up and coming down.

    A ramp at rate r shows a first-order plant's force late by about K r (T + L):
    give ``lag`` = T + L (of the identified model) to align the force with the
    input that caused it; the hysteresis that remains is the plant's.

    Parameters
    ----------
    t, u, y : array_like
        The record (:func:`static_map_test`): ``u`` rises to its peak, then falls.
    bins : int
        Bins over ``[0, max(u)]`` (>= 2).
    lag : float
        Seconds the force is shifted back by, >= 0.

    Returns
    -------
    StaticMap
    """
    t, u, y = (np.asarray(a, dtype=float).reshape(-1) for a in (t, u, y))
    if not (t.shape == u.shape == y.shape) or t.size < 10:
        raise IdentificationError("t, u and y must be 1-D arrays of the same length (>= 10)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise IdentificationError("the record has non-finite values")
    lag = check_finite("lag", lag)
    if lag < 0:
        raise ValueError(f"lag must be >= 0 s, got {lag!r}")
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 2:
        raise ValueError(f"bins must be an integer >= 2, got {bins!r}")
    top = float(np.max(u))
    if top <= 0:
        raise IdentificationError("the input never rises above 0: no ramp")
    k_peak = int(np.argmax(u))
    u_cause = np.interp(t - lag, t, u)  # the input the force at t answers
    edges = np.linspace(0.0, top, bins + 1)
    rising = np.arange(t.size) <= k_peak
    up, down = np.full(bins, math.nan), np.full(bins, math.nan)
    for out, mask in ((up, rising & (t - lag >= t[0])), (down, ~rising)):
        idx = np.clip(np.digitize(u_cause[mask], edges) - 1, 0, bins - 1)
        ys = y[mask]
        for b in range(bins):
            sel = ys[idx == b]
            if sel.size:
                out[b] = float(np.mean(sel))
    return StaticMap(0.5 * (edges[:-1] + edges[1:]), up, down, lag)
