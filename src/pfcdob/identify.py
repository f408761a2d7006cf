"""Step-response identification of a first-order-plus-dead-time model, with quality checks.

The paper's procedure: apply a pressure step, record the contact force, and fit
``G(s) = K exp(-L s) / (T s + 1)`` by curve fitting. :func:`fit_fopdt` does
this with ``scipy.optimize.least_squares`` on the sampled response, with the
delay ``L`` a continuous parameter and the initial output level a free
parameter, then checks the record and the fit and reports what it finds
(``FitResult.warnings``; ``docs/algorithms.md``, "Identification", lists the
checks and their limits). :func:`step_test` runs the step experiment on any
plant that follows the plant protocol (``ts``, ``output``, ``step(u)``,
``reset()``), including :class:`pfcdob.BalloonFinger`.

Sampling convention: ``u[k]`` is the input applied from ``t[k]`` until
``t[k+1]`` (zero-order hold) and ``y[k]`` is the measurement at ``t[k]``,
taken before ``u[k]`` acts. The fitted model is the FOPDT simulated against
the whole recorded input,

    y(t_k) = y0 + K * sum_j du_j * (1 - exp(-(t_k - t_j - L)/T))  for t_k > t_j + L

where ``du_j`` is the change of ``u`` at sample ``j``: a single step, a
pulse, a staircase or any piecewise-constant input; sampling need not be
uniform. The sum is evaluated in O(samples + changes) by a recursion over the
changes: with ``tau_j = t_j + L`` and ``E_J = sum_{j<=J} du_j
exp(-(tau_J - tau_j)/T)`` (``E_J = E_{J-1} exp(-(tau_J - tau_{J-1})/T) +
du_J``), a sample whose last active change is ``J`` has ``y = y0 + K (S_J -
E_J exp(-(t_k - tau_J)/T))``, ``S_J`` the input change so far. Every
exponent is <= 0, so long records cannot overflow.

A record that does not start at rest gets an initial transient,
``a exp(-(t - t_i)/T)`` for ``t > t_i`` (``a`` before), the free response of
the same first-order model to an input change made before the record: made at
least ``L`` before the first sample it decays from the first sample on
(``t_i = t_0``); made ``s < L`` before, its response starts at ``t_i = t_0 +
L - s``. So ``t_i = t_0 + lambda L`` with ``lambda`` in ``[0, 1]``, and ``a``
and ``lambda`` are fitted with the rest.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob.models import FOPDT, check_finite, check_positive

__all__ = [
    "UNREAD_WHY",
    "FitResult",
    "IdentificationError",
    "StepTestData",
    "UntrustworthyFit",
    "fit_fopdt",
    "identify_fopdt",
    "record_input",
    "step_test",
]

#: why a paced record misses samples, said with the count when too many are missing
UNREAD_WHY = ("(the others were not read in time, or a late wake skipped their deadlines: "
              "a busy machine or a slow link)")

#: a pause of the caller between two steps of a paced record longer than this (s)
#: resumes its deadlines (:class:`pfcdob.hw.steptest.PacedPlant`); a shorter one is
#: lateness, whose skipped deadlines are unread samples
RESUME_AFTER = 0.05


#: Fewest samples accepted by :func:`fit_fopdt`.
MIN_SAMPLES = 10
#: Most input changes accepted (the fit superposes one step per change).
MAX_INPUT_CHANGES = 500

# -- limits of the checks (docs/algorithms.md, "Identification") -------------------------------
#: Fewest samples before the first input change for the at-rest check.
MIN_PRE_SAMPLES = 20
#: Largest drift of the output over the pre-step window (straight-line fit), in noise sigmas.
REST_DRIFT_LIMIT = 3.0
#: Largest spread of the pre-step output about that line, in noise sigmas.
REST_SPREAD_LIMIT = 1.5
#: Largest residual RMS, in noise sigmas.
RESIDUAL_RMS_LIMIT = 2.0
#: Largest lag-1 autocorrelation of the residuals (0.5: the correlated part equals the noise).
RESIDUAL_R1_LIMIT = 0.5
#: The residual checks fire only if the part of the residual the noise does not explain is
#: at least this fraction of the response amplitude (so that a good sensor does not turn the
#: virtual finger's 0.4 % model-structure error into a finding).
RESIDUAL_PRACTICAL = 0.02
#: A residual further than this many noise sigmas from the median of its 5-sample
#: neighbourhood is an isolated outlier (a spike, not a model error).
OUTLIER_LIMIT = 6.0
#: Smallest response amplitude, in noise sigmas.
SNR_LIMIT = 20.0
#: The longest constant-input stretch after the first step must last ``4 T + L``.
SETTLE_TIME_CONSTANTS = 4.0
#: An extreme value of ``y`` held by at least this many samples (20 ms at 2 ms; 5 arise by
#: chance at the quantised tail of the noise, e.g. 5 against 2 on a plateau) ...
CLIP_MIN_SAMPLES = 10
#: ... and by more than this many times the samples just inside it is a flat top (clipping).
CLIP_RATIO = 2.0


class IdentificationError(ValueError):
    """The data cannot be used for identification (the message says why)."""


class UntrustworthyFit(IdentificationError):
    """A fit was made but fails its checks (:meth:`FOPDTFit.check` with ``strict``): a
    caller may still design from it, knowingly (``--force-model``)."""


# ---------------------------------------------------------------------------
# data checks
# ---------------------------------------------------------------------------
def _as_vector(name: str, v: Any) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise IdentificationError(f"{name} must be a sequence of numbers") from None
    if a.ndim != 1:
        raise IdentificationError(f"{name} must be one-dimensional, got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        i = int(bad[0])
        raise IdentificationError(
            f"{name} has {bad.size} non-finite sample(s) (NaN or inf), first at index {i}"
        )
    return a


def _moving_mean(y: np.ndarray, k: int) -> np.ndarray:
    if k <= 1 or y.size < k:
        return y
    c = np.concatenate([[0.0], np.cumsum(y)])
    return (c[k:] - c[:-k]) / k


def check_data(t: Any, u: Any, y: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate step-test data and return it as float arrays.

    Raises
    ------
    IdentificationError
        For unequal lengths, too few samples, non-finite values, a time
        vector that is not strictly increasing, an input with no step or an
        output with no response.
    """
    t, u, y = _as_vector("t", t), _as_vector("u", u), _as_vector("y", y)
    if not (t.size == u.size == y.size):
        raise IdentificationError(
            f"t, u and y must have the same length, got {t.size}, {u.size} and {y.size}"
        )
    if t.size < MIN_SAMPLES:
        raise IdentificationError(f"too few samples: {t.size} (need at least {MIN_SAMPLES})")
    dt = np.diff(t)
    if np.any(dt <= 0.0):
        i = int(np.flatnonzero(dt <= 0.0)[0]) + 1
        what = "duplicated" if dt[i - 1] == 0.0 else "decreasing"
        raise IdentificationError(
            f"t must be strictly increasing: {what} time at index {i} (t={t[i]:g})"
        )
    changes = np.flatnonzero(np.diff(u) != 0.0) + 1
    scale = max(1.0, float(np.max(np.abs(u))))
    if changes.size == 0 or float(np.ptp(u)) <= 1e-12 * scale:
        raise IdentificationError("u has no step: the input is constant")
    if changes.size > MAX_INPUT_CHANGES:
        raise IdentificationError(
            f"u changes at {changes.size} samples; a step test needs a piecewise-constant "
            f"input (at most {MAX_INPUT_CHANGES} changes)"
        )
    first = int(changes[0])
    if t.size - first < 3:
        raise IdentificationError(
            "the input step comes too late: fewer than 3 samples after it"
        )
    # response: the largest excursion of the (lightly smoothed) output after the first
    # change from its level before it, against the noise (a pulse returns to its start)
    y0 = float(np.median(y[:first]))
    sigma = _noise_sigma(y)
    k = max(1, min(25, (t.size - first) // 20))
    change = float(np.max(np.abs(_moving_mean(y[first:], k) - y0)))
    yscale = max(float(np.max(np.abs(y))), 1e-300)
    if change <= max(4.0 * sigma, 1e-9 * yscale) or float(np.ptp(y[first:])) == 0.0:
        raise IdentificationError(
            f"y shows no response to the input step (output change {change:.3g}, "
            f"noise level {sigma:.3g})"
        )
    return t, u, y


def _noise_sigma(y: np.ndarray, keep: np.ndarray | None = None) -> float:
    """Robust noise level from the non-zero first differences, in units of y.

    ``keep`` (boolean, per sample) restricts it to differences of kept samples
    (e.g. without a clipped flat top, whose zero differences would hide the
    noise).

    Zero differences are left out: a sample read twice (a late loop reading a
    sample-and-hold input again within one of its periods) repeats its
    predecessor exactly, its zero difference says nothing about the noise, and
    the difference after it is again one between two independent samples. A
    busy PC gave 29 % zero differences where the quantiser alone explains 11 %,
    and the median of all differences then halved the noise level. Where the
    record is not quantised, the scale is the MAD of the non-zero differences;
    where it is (a step ``q`` of the order of the noise), some zeros are the
    quantiser's, and the scale is the maximum-likelihood fit of the non-zero
    differences' distribution on the lattice of ``q`` (:func:`_lattice_sigma`),
    which repeated samples leave unchanged.
    """
    d = np.diff(y)
    if keep is not None:
        d = d[keep[1:] & keep[:-1]]
    d = d[d != 0.0]
    if d.size < 2:
        return 0.0
    # the scale of one difference (of two samples, so sqrt(2) sigma), by its MAD
    scale = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    q = _quantum(y)
    if q == 0.0 or scale > LATTICE_NEGLIGIBLE * q:
        return scale / math.sqrt(2.0)
    return _lattice_sigma(d / q, max(scale, q) / q) * q


#: where a difference's scale exceeds this many quantisation steps, the quantiser's
#: zero differences are under 1.5 % of them (``P(0) ~ q / (2 sqrt(pi) sigma)``) and leaving
#: them out raises the MAD by under 1 %: the lattice fit is not needed
LATTICE_NEGLIGIBLE = 20.0


def _lattice_sigma(k: np.ndarray, scale: float) -> float:
    """Noise level, in quantisation steps, from non-zero differences ``k`` of quantised samples.

    Model: two samples ``x + n`` (``n`` normal, standard deviation sigma) quantised
    to the lattice of step 1 at an offset that the moving signal makes uniform;
    their difference is ``j`` with probability ``(Lambda * f)(j)``, the
    triangle kernel ``Lambda`` (the two rounding errors' difference) convolved
    with the normal density ``f`` of standard deviation ``tau = sqrt(2) sigma``,
    in closed form ``F(j + 1) - 2 F(j) + F(j - 1)`` with
    ``F(x) = x Phi(x / tau) + tau phi(x / tau)`` (the normal CDF's integral).
    The fit maximises the likelihood of the observed ``|j|`` given ``0 < |j| <= J``:
    zeros are left out (a repeated sample is one), and ``J``, six times the
    differences' robust scale, keeps the few differences of a fast transient out.
    """
    from scipy.optimize import minimize_scalar
    from scipy.special import ndtr

    limit = max(3.0, math.ceil(6.0 * scale))
    j = np.abs(np.rint(k))
    j = j[j <= limit]
    values, counts = np.unique(j, return_counts=True)
    lattice = np.arange(1.0, limit + 1.0)

    def ramp(x: np.ndarray, tau: float) -> np.ndarray:
        z = x / tau
        return x * ndtr(z) + tau * np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)

    def p(x: np.ndarray, tau: float) -> np.ndarray:
        return ramp(x + 1.0, tau) - 2.0 * ramp(x, tau) + ramp(x - 1.0, tau)

    def nll(log_tau: float) -> float:
        tau = math.exp(log_tau)
        total = float(np.sum(p(lattice, tau)))
        return -(float(counts @ np.log(np.maximum(p(values, tau), 1e-300)))
                 - float(counts.sum()) * math.log(total))

    best = minimize_scalar(nll, bounds=(math.log(0.05), math.log(10.0 * limit)),
                           method="bounded", options={"xatol": 1e-6})
    return math.exp(float(best.x)) / math.sqrt(2.0)


def _quantum(y: np.ndarray) -> float:
    """The record's quantisation step (median gap between its distinct values), or 0."""
    levels = np.unique(y)
    if levels.size < 2 or levels.size > 0.5 * y.size:
        return 0.0
    return float(np.median(np.diff(levels)))


def _limits(name: str, lim: Any) -> tuple[float, float]:
    if lim is None:
        return -math.inf, math.inf
    try:
        lo, hi = lim
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high), got {lim!r}") from None
    try:
        lo = -math.inf if lo is None else float(lo)
        hi = math.inf if hi is None else float(hi)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers or None, got {lim!r}") from None
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ValueError(f"{name} must be (low, high) with low < high, got {lim!r}")
    return lo, hi


def _longest_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return int(np.max(edges[1::2] - edges[::2]))


# ---------------------------------------------------------------------------
# the model and its Jacobian
# ---------------------------------------------------------------------------
# parameter vector: theta[_K], theta[_LOGT], ... (the last two only with an initial transient)
_K, _LOGT, _L, _Y0, _A, _LAM = range(6)
_NAMES = ("gain", "time_constant", "delay", "offset", "initial_amplitude", "initial_start")


def _response(theta: np.ndarray, t: np.ndarray, tj: np.ndarray, duj: np.ndarray,
              t0: float = 0.0, jac: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """The FOPDT (plus initial transient if ``theta`` has 6 entries) at ``t``; Jacobian.

    ``tj``, ``duj``: times and sizes of the input changes. The transient
    starts at ``t0 + lambda L`` (``t0``: the record's first sample);
    derivatives are with respect to ``theta`` (``log T``, not ``T``).
    """
    K, logT, L, y0 = (float(v) for v in theta[:4])
    T = math.exp(logT)
    tau = tj + L
    m = tau.size
    E = np.empty(m)  # E_J = sum_{j<=J} du_j exp(-(tau_J - tau_j)/T)
    F = np.empty(m)  # F_J = sum_{j<=J} du_j exp(-(tau_J - tau_j)/T) (tau_J - tau_j)
    e = f = 0.0
    for i in range(m):
        if i:
            gap = float(tau[i] - tau[i - 1])
            w = math.exp(-gap / T)
            f = w * (f + gap * e)
            e *= w
        e += float(duj[i])
        E[i] = e
        F[i] = f
    last = np.searchsorted(tau, t, side="left") - 1  # last change with tau_j < t_k
    act = last >= 0
    jc = np.maximum(last, 0)
    since = np.where(act, t - tau[jc], 0.0)
    decay = np.where(act, np.exp(-since / T), 0.0)
    g = E[jc] * decay
    unit = np.where(act, np.cumsum(duj)[jc], 0.0) - g  # response to u for K = 1
    yhat = y0 + K * unit
    transient = theta.size > 4
    if transient:
        a, lam = float(theta[_A]), float(theta[_LAM])
        ti = t0 + lam * L
        s = np.maximum(t - ti, 0.0)
        v = np.exp(-s / T)
        yhat = yhat + a * v
    if not jac:
        return yhat, None
    J = np.empty((t.size, theta.size))
    J[:, _K] = unit
    J[:, _LOGT] = -K * decay * (F[jc] + since * E[jc]) / T
    J[:, _L] = -K * g / T
    J[:, _Y0] = 1.0
    if transient:
        after = (t > ti).astype(float)
        J[:, _LOGT] += a * v * s / T
        J[:, _L] += a * v * after * lam / T
        J[:, _A] = v
        J[:, _LAM] = a * v * after * L / T
    return yhat, J


def _two_point_guess(t: np.ndarray, y: np.ndarray, t_step: float, y0: float,
                     y_end: float) -> tuple[float, float]:
    """Smith's 28.3 % / 63.2 % method on a lightly smoothed response: (T, L)."""
    span = float(t[-1] - t_step)
    k = max(1, min(25, t.size // 50))
    ys = np.convolve(y, np.ones(k) / k, mode="same") if k > 1 else y
    r = (ys - y0) / (y_end - y0) if y_end != y0 else np.zeros_like(ys)
    after = t > t_step

    def first_cross(level: float) -> float:
        idx = np.flatnonzero(after & (r >= level))
        return float(t[idx[0]]) if idx.size else float(t[-1])

    t28, t63 = first_cross(0.283), first_cross(0.632)
    T = 1.5 * (t63 - t28)
    dt_min = float(np.min(np.diff(t)))
    T = min(max(T, dt_min), span)
    L = min(max(t63 - t_step - T, 0.0), 0.9 * span)
    return T, L


def _grid_starts(t: np.ndarray, y: np.ndarray, tj: np.ndarray, duj: np.ndarray,
                 transient: bool, span: float, dt_min: float,
                 n_best: int = 3) -> list[np.ndarray]:
    """Starting points from a (T, L[, lambda]) grid, the linear parameters by least squares.

    The model is linear in ``K``, ``y0`` and ``a``: for each grid point these
    are solved exactly (variable projection), on at most 4000 evenly strided
    samples. This finds the basin of a pulse, a staircase or a record that
    does not start at rest, where two-point rules have nothing to read.
    """
    stride = max(1, t.size // 4000)
    ts_, ys_ = t[::stride], y[::stride]
    Ts = np.geomspace(max(dt_min, 1e-3 * span), 2.0 * span, 16)
    Ls = np.concatenate([[0.0], np.geomspace(dt_min, 0.6 * span, 14)])
    lams = (0.0, 0.5, 1.0) if transient else (None,)
    found: list[tuple[float, np.ndarray]] = []
    for T in Ts:
        for L in Ls:
            for lam in lams:
                unit = _response(np.array([1.0, math.log(T), L, 0.0]), ts_, tj, duj)[0]
                cols = [unit, np.ones_like(unit)]
                if transient:
                    cols.append(np.exp(-np.maximum(ts_ - ts_[0] - lam * L, 0.0) / T))
                A = np.column_stack(cols)
                coef, *_ = np.linalg.lstsq(A, ys_, rcond=None)
                r = A @ coef - ys_
                cost = float(r @ r)
                if math.isfinite(cost) and coef[0] != 0.0:
                    x = np.array([coef[0], math.log(T), L, coef[1]]
                                 + ([coef[2], lam] if transient else []))
                    found.append((cost, x))
    found.sort(key=lambda c: c[0])
    return [x for _, x in found[:n_best]]


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FitResult:
    """An FOPDT fit and its quality.

    Made by :func:`fit_fopdt`; the fields are read-only.

    Parameters
    ----------
    model : FOPDT
        The identified model (delay continuous, in s).
    offset : float
        Fitted output level ``y0`` the response starts from (output units):
        the level at rest before the first step, or, with an initial
        transient, the level that transient decays to.
    stderr : dict
        Standard errors of ``gain``, ``time_constant``, ``delay`` and
        ``offset`` (and of ``initial_amplitude`` and ``initial_start`` when an
        initial transient was fitted) from the Jacobian at the solution.
    residual_rms : float
        RMS of ``y - fit`` (output units).
    r2 : float
        Coefficient of determination of the fit.
    t, u, y : numpy.ndarray
        The data that were fitted.
    t_step : float
        Time of the first input change, s.
    step_amplitude : float
        Net input change over the record (the first change for a pulse).
    nfev : int
        Residual evaluations of the best least-squares solution.
    initial_transient : dict or None
        ``{"amplitude": a, "start": t_i}`` when the record did not start at
        rest and an initial transient ``a exp(-(t - t_i)/T)`` was fitted.
    warnings : list of str
        Findings that make the model doubtful, one line each with its numbers
        (see :meth:`check`); empty when every check passed.
    notes : list of str
        Facts about the fit worth knowing that are not faults (e.g. several
        input steps fitted together).
    checks : dict
        The numbers the checks computed (noise level, drift, residual ratios,
        SNR, ...), also when they pass.

    Attributes
    ----------
    gain, time_constant, delay : float
        Those of ``model`` (output per input unit, s, s).
    n_samples : int
        Samples fitted.
    ok : bool
        True when ``warnings`` is empty.
    residuals : numpy.ndarray
        ``y - predict()``.
    """

    model: FOPDT
    offset: float
    stderr: dict[str, float]
    residual_rms: float
    r2: float
    t: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    t_step: float = 0.0
    step_amplitude: float = 0.0
    nfev: int = 0
    initial_transient: dict[str, float] | None = None
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    checks: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def gain(self) -> float:
        return self.model.gain

    @property
    def time_constant(self) -> float:
        return self.model.time_constant

    @property
    def delay(self) -> float:
        return self.model.delay

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def ok(self) -> bool:
        """True when no check found a problem (``warnings`` is empty)."""
        return not self.warnings

    def check(self, strict: bool = True) -> list[str]:
        """The findings; with ``strict``, raise if there are any.

        Parameters
        ----------
        strict : bool
            Raise on any finding (default) instead of only returning them.

        Returns
        -------
        list of str
            ``warnings`` (empty if the fit passed every check).

        Raises
        ------
        IdentificationError
            With ``strict=True`` and at least one finding: one line listing them.
        """
        if strict and self.warnings:
            n = len(self.warnings)
            raise UntrustworthyFit(
                f"identification not trustworthy ({n} finding{'s' if n > 1 else ''}): "
                + "; ".join(self.warnings)
            )
        return list(self.warnings)

    def _theta(self) -> np.ndarray:
        theta = [self.gain, math.log(self.time_constant), self.delay, self.offset]
        if self.initial_transient is not None:
            L = self.delay
            lam = (self.initial_transient["start"] - float(self.t[0])) / L if L > 0 else 0.0
            theta += [self.initial_transient["amplitude"], lam]
        return np.array(theta)

    def predict(self, t: np.ndarray | None = None, u: np.ndarray | None = None) -> np.ndarray:
        """The fitted response at times ``t`` to input ``u`` (defaults: the data).

        A fitted initial transient is included, in the record's time (it
        starts at ``initial_transient["start"]``).

        Parameters
        ----------
        t : array_like, optional
            Times in s, increasing, on the record's clock (default: the data's).
        u : array_like, optional
            Input at those times, ``u[k]`` held from ``t[k]`` (same length as
            ``t``; default: the data's). Only its changes act: while it stays
            at ``u[0]`` the output is at the offset (plus any initial transient).

        Returns
        -------
        numpy.ndarray
            The model output at ``t`` (output units), including the offset.
        """
        t = self.t if t is None else np.asarray(t, dtype=float)
        u = self.u if u is None else np.asarray(u, dtype=float)
        tj, duj = _changes(t, u)
        return _response(self._theta(), t, tj, duj, float(self.t[0]))[0]

    @property
    def residuals(self) -> np.ndarray:
        return self.y - self.predict()

    def rounded_model(self, ts: float) -> FOPDT:
        """The model with its delay rounded to whole samples of ``ts`` (for design).

        Parameters
        ----------
        ts : float
            Sample time in s, > 0.

        Returns
        -------
        FOPDT
            See :meth:`pfcdob.FOPDT.rounded`.
        """
        return self.model.rounded(ts)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python summary (JSON-serialisable)."""
        return {
            "model": self.model.to_dict(),
            "stderr": {k: _json_number(v) for k, v in self.stderr.items()},
            "offset": self.offset,
            "residual_rms": self.residual_rms,
            "r2": self.r2,
            "n_samples": self.n_samples,
            "t_step": self.t_step,
            "step_amplitude": self.step_amplitude,
            "initial_transient": (None if self.initial_transient is None
                                  else dict(self.initial_transient)),
            "warnings": list(self.warnings),
            "notes": list(self.notes),
            "checks": dict(self.checks),
        }

    def summary(self, ts: float | None = None) -> str:
        """Human-readable lines: model, standard errors, fit quality, notes and findings.

        Parameters
        ----------
        ts : float, optional
            Sample time in s; when given (and non-zero), the delay is also
            given in samples.

        Returns
        -------
        str
            Lines separated by newlines (no trailing newline).
        """
        se = self.stderr
        m = self.model
        lines = [
            "FOPDT model  G(s) = K exp(-L s) / (T s + 1)",
            f"  K = {m.gain:.6g}  +- {se['gain']:.2g}   (output per input unit)",
            f"  T = {m.time_constant:.6g}  +- {se['time_constant']:.2g}  s",
            f"  L = {m.delay:.6g}  +- {se['delay']:.2g}  s",
        ]
        if ts:
            lines.append(f"  delay = {m.delay / ts:.2f} samples at Ts = {ts:g} s")
        if self.initial_transient is None:
            lines.append(f"  initial level y0 = {self.offset:.6g}  +- {se['offset']:.2g}")
        else:
            it = self.initial_transient
            lines += [
                f"  level y0 = {self.offset:.6g}  +- {se['offset']:.2g}, approached by",
                f"  an initial transient {it['amplitude']:.4g} exp(-(t - {it['start']:.4g} s)/T)"
                f" (not at rest at the start)",
            ]
        lines.append(
            f"fit: residual RMS = {self.residual_rms:.4g}, R^2 = {self.r2:.6f}, "
            f"{self.n_samples} samples, step {self.step_amplitude:.4g} at t = {self.t_step:.4g} s"
        )
        c = self.checks
        if "noise" in c:
            lines.append(
                f"checks: noise {c['noise']:.3g}, residual RMS {c['residual_ratio']:.3g}x noise, "
                f"lag-1 autocorrelation {c['residual_r1']:.3g}, SNR {c['snr']:.3g}"
            )
        lines += [f"note: {n}" for n in self.notes]
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def plot(self, ax: Any = None) -> Any:
        """Plot data, fit and residuals; return the matplotlib Figure.

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Draw data and fit on it (no residual panel). Default: a new figure
            with the fit above and the residuals below.

        Returns
        -------
        matplotlib.figure.Figure
            The figure drawn on (``ax.figure`` when ``ax`` is given).
        """
        import matplotlib.pyplot as plt

        fit = self.predict()
        if ax is None:
            fig, (ax, axr) = plt.subplots(
                2, 1, sharex=True, figsize=(7, 5), gridspec_kw={"height_ratios": [3, 1]}
            )
        else:
            fig, axr = ax.figure, None
        ax.plot(self.t, self.y, ".", ms=2, color="0.5", label="data")
        m = self.model
        ax.plot(self.t, fit, "-", color="C0", lw=1.5,
                label=f"fit: K={m.gain:.4g}, T={m.time_constant:.4g} s, L={m.delay:.4g} s")
        ax.axvline(self.t_step, color="0.7", ls=":", lw=1)
        ax.set_ylabel("output y")
        title = f"FOPDT step-response fit (R$^2$ = {self.r2:.4f})"
        if self.warnings:
            title += f", {len(self.warnings)} warning(s)"
        ax.set_title(title)
        ax.legend(loc="best", fontsize=8)
        if axr is not None:
            axr.plot(self.t, self.y - fit, ".", ms=2, color="C3")
            axr.axhline(0.0, color="0.5", lw=0.8)
            axr.set_ylabel("residual")
            axr.set_xlabel("t [s]")
            fig.tight_layout()
        else:
            ax.set_xlabel("t [s]")
        return fig


def _json_number(v: Any) -> int | float | None:
    """A plain Python number (numpy scalars and non-finite values: int, float or None)."""
    if isinstance(v, bool | int | np.integer):
        return int(v)
    v = float(v)
    return v if math.isfinite(v) else None


def _changes(t: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.flatnonzero(np.diff(u) != 0.0) + 1
    return t[idx], u[idx] - u[idx - 1]


# ---------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------
def fit_fopdt(t: Any, u: Any, y: Any, *, loss: str = "linear",
              u_limits: tuple[float | None, float | None] | None = None,
              y_limits: tuple[float | None, float | None] | None = None,
              initial_transient: bool | None = None, strict: bool = False) -> FitResult:
    """Fit ``K exp(-L s)/(T s + 1)`` to a sampled step response by least squares, and check it.

    The FOPDT is simulated against the whole recorded input (a step, a pulse,
    a staircase: any piecewise-constant ``u``), so every change is used.
    The record and the fit are then checked (output at rest before the first
    step, residual RMS against the noise level, residual whiteness, flat tops
    or known limits reached, record length after the step, signal-to-noise
    ratio); each finding is a one-line entry of ``FitResult.warnings`` with
    its numbers. ``docs/algorithms.md`` ("Identification") lists the checks
    and their limits.

    Parameters
    ----------
    t : array_like
        Sample times in s, strictly increasing (need not start at 0 or be
        uniform).
    u : array_like
        Input applied from ``t[k]`` to ``t[k+1]`` (piecewise constant; at
        least one step). For the finger: MPa.
    y : array_like
        Output measured at ``t[k]`` (for the finger: N). Its initial level is
        fitted, so it need not start at 0.
    loss : str
        ``scipy.optimize.least_squares`` loss; ``"soft_l1"`` resists outliers.
    u_limits, y_limits : (low, high), optional
        Known actuator limits of ``u`` and saturation limits of ``y`` (either
        end may be ``None``). Recorded inputs beyond ``u_limits`` (the plant
        received less than recorded) and outputs at or beyond ``y_limits``
        are findings. Flat tops at the record's own extremes are looked for
        regardless.
    initial_transient : bool or None
        Fit an initial transient ``a exp(-(t - t_i)/T)`` (the free response to
        an input change made before the record): ``None`` (default) when the
        output is not at rest before the first step, ``True`` always,
        ``False`` never.
    strict : bool
        Raise :class:`IdentificationError` instead of returning a fit with
        warnings (see :meth:`FitResult.check`).

    Returns
    -------
    FitResult
        With ``.model`` (an :class:`FOPDT`), standard errors, residual RMS,
        R^2, ``.warnings``, ``.notes``, ``.checks`` and ``.plot()``.

    Raises
    ------
    IdentificationError
        (a ``ValueError``) for unusable data: see :func:`check_data`; if the
        fit gives non-finite values; with ``strict=True``, for any finding.
    ValueError
        For malformed ``u_limits``/``y_limits`` or ``initial_transient``.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(0, 2, 0.002)
    >>> u = np.where(t >= 0.2, 1.0, 0.0)
    >>> y = FOPDT(30.0, 0.15, 0.021).step_response(t, 1.0, t0=0.2)
    >>> r = fit_fopdt(t, u, y)
    >>> round(r.gain, 3), round(r.time_constant, 4), round(r.delay, 4), r.warnings
    (30.0, 0.15, 0.021, [])
    """
    t, u, y = check_data(t, u, y)
    u_lo, u_hi = _limits("u_limits", u_limits)
    y_lo, y_hi = _limits("y_limits", y_limits)
    if initial_transient not in (None, True, False):
        raise ValueError(f"initial_transient must be None, True or False, "
                         f"got {initial_transient!r}")
    tj, duj = _changes(t, u)
    t_step = float(tj[0])
    first = int(np.searchsorted(t, t_step))
    span = float(t[-1] - t_step)
    dt_min = float(np.min(np.diff(t)))

    # -- before the fit: noise level, flat tops, rest ------------------------------------
    tops = _flat_candidates(y)
    keep = np.ones(y.size, dtype=bool)
    for c in tops:
        keep &= ~c["mask"]
    q = _quantum(y)
    yscale = max(float(np.max(np.abs(y))), 1e-300)
    noise = max(_noise_sigma(y, keep), q / math.sqrt(12.0), 1e-12 * yscale)
    rest = _rest_stats(t[:first], y[:first], noise)
    not_at_rest = rest is not None and (rest["drift"] > REST_DRIFT_LIMIT * noise
                                       or rest["spread"] > REST_SPREAD_LIMIT * noise)
    transient = not_at_rest if initial_transient is None else bool(initial_transient)

    # -- the fit ------------------------------------------------------------------------
    best = _solve(t, y, tj, duj, first, transient, span, dt_min, loss)
    theta = best.x.copy()
    K, T, L, off = theta[_K], math.exp(theta[_LOGT]), theta[_L], theta[_Y0]
    if not all(math.isfinite(v) for v in theta) or K == 0.0:
        raise IdentificationError("the fit did not converge to finite parameters")
    yhat, J = _response(theta, t, tj, duj, float(t[0]), jac=True)
    assert J is not None
    res = y - yhat
    n = t.size
    ssr = float(res @ res)
    sst = float(np.sum((y - np.mean(y)) ** 2))
    r2 = 1.0 - ssr / sst if sst > 0 else float("nan")
    J[:, _LOGT] /= T  # d/dT = d/dlogT / T
    if transient:
        J[:, _LAM] /= L if L > 0 else math.inf  # d/dt_i = d/dlambda / L
    se = _standard_errors(J, ssr / max(n - theta.size, 1))
    stderr = {name: float(v) for name, v in zip(_NAMES, se, strict=False)}
    model = FOPDT(gain=float(K), time_constant=T, delay=float(L))
    it = None
    if transient:
        it = {"amplitude": float(theta[_A]), "start": float(t[0] + theta[_LAM] * L)}
    du_total = float(u[-1] - u[first - 1])
    if du_total == 0.0:  # e.g. a pulse: report the first change
        du_total = float(duj[0])

    # -- after the fit: the checks --------------------------------------------------------
    unit = _response(np.array([1.0, theta[_LOGT], L, 0.0]), t, tj, duj)[0]
    amplitude = float(np.max(np.abs(K * unit)))
    rms = math.sqrt(ssr / n)
    checks: dict[str, Any] = {"noise": noise, "quantum": q, "amplitude": amplitude}
    notes: list[str] = []
    warnings = _rest_findings(rest, first, noise, not_at_rest, transient, checks)
    warnings += _clip_findings(t, u, y, tops, keep, res, t_step + L, q, noise,
                               (u_lo, u_hi), (y_lo, y_hi), checks)
    warnings += _residual_findings(t, res, noise, amplitude, loss, checks, notes)
    warnings += _design_findings(tj, float(t[-1]), T, L, amplitude, noise, checks)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if dt > SLOW_SAMPLE_TIME:
        warnings.append(
            f"time unit: the samples are {dt:.4g} s apart (T = {T:.4g} s): a force loop samples "
            f"in milliseconds; is the time column in seconds (not ms)?")
    if tj.size > 1:
        shown = ", ".join(f"{v:.4g}" for v in tj[:5]) + (", ..." if tj.size > 5 else "")
        notes.append(f"the input changes {tj.size} times (t = {shown} s): all fitted "
                     "together, the model simulated against the whole input")

    fit = FitResult(
        model=model, offset=float(off), stderr=stderr, residual_rms=rms, r2=r2,
        t=t, u=u, y=y, t_step=t_step, step_amplitude=du_total, nfev=int(best.nfev),
        initial_transient=it, warnings=warnings, notes=notes,
        checks={k: _json_number(v) for k, v in checks.items()},
    )
    if strict:
        fit.check(strict=True)
    return fit


def _solve(t: np.ndarray, y: np.ndarray, tj: np.ndarray, duj: np.ndarray, first: int,
           transient: bool, span: float, dt_min: float, loss: str, n_refine: int = 3) -> Any:
    """Least squares from the ``n_refine`` best of several starts; the solution of least cost.

    The starts: Smith's two-point rule with four delays (a clean single step)
    and the best points of a (T, L) grid (:func:`_grid_starts`).
    """
    y0 = float(np.mean(y[:first]))
    n_end = max(3, (t.size - first) // 10)
    y_end = float(np.mean(y[-n_end:]))
    du_total = float(np.sum(duj))
    if du_total == 0.0:  # e.g. a pulse: use the first change
        du_total = float(duj[0])
    K0 = (y_end - y0) / du_total
    T0, L0 = _two_point_guess(t, y, float(tj[0]), y0, y_end)
    lo = [-np.inf, math.log(dt_min * 1e-3), 0.0, -np.inf]
    hi = [np.inf, math.log(1e3 * span), span, np.inf]
    if transient:
        lo += [-np.inf, 0.0]
        hi += [np.inf, 1.0]
    lo_, hi_ = np.array(lo), np.array(hi)
    t0 = float(t[0])

    def fun(theta: np.ndarray) -> np.ndarray:
        return _response(theta, t, tj, duj, t0)[0] - y

    def jac(theta: np.ndarray) -> np.ndarray:
        return _response(theta, t, tj, duj, t0, jac=True)[1]

    starts = []
    if K0 != 0.0 and math.isfinite(K0):
        for Ls in sorted({L0, 0.5 * L0, min(1.5 * L0 + dt_min, 0.9 * span), 0.0}):
            x = [K0, math.log(T0), min(max(Ls, 0.0), span), y0]
            starts.append(np.array(x + ([0.0, 1.0] if transient else [])))
    starts += _grid_starts(t, y, tj, duj, transient, span, dt_min)
    starts = [np.clip(x0, lo_ + 1e-12, hi_ - 1e-12) for x0 in starts]
    cost = [float(np.sum(fun(x0) ** 2)) for x0 in starts]
    from scipy.optimize import least_squares  # 0.3 s to import: only when fitting

    best = None
    for i in np.argsort(cost)[:n_refine]:
        x0 = starts[i]
        sol = least_squares(fun, x0, jac=jac, bounds=(lo_, hi_), loss=loss,
                            x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=400)
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        raise IdentificationError("the fit found no starting point")
    return best


def _standard_errors(J: np.ndarray, s2: float) -> np.ndarray:
    """Parameter standard errors ``sqrt(diag(s2 (J'J)^-1))``; inf where not determined."""
    se = np.full(J.shape[1], np.inf)
    used = np.flatnonzero(np.any(J != 0.0, axis=0) & np.all(np.isfinite(J), axis=0))
    try:
        Ju = J[:, used]
        cov = s2 * np.linalg.inv(Ju.T @ Ju)
        se[used] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        pass
    return se


# ---------------------------------------------------------------------------
# the checks (each returns its findings and records its numbers in ``checks``)
# ---------------------------------------------------------------------------
def _rest_findings(rest: dict[str, float] | None, first: int, noise: float, not_at_rest: bool,
                   transient: bool, checks: dict[str, Any]) -> list[str]:
    checks["pre_samples"] = first
    if rest is None:
        return [f"only {first} samples before the first step (need {MIN_PRE_SAMPLES}): "
                "cannot check that the output starts at rest"]
    checks.update(pre_drift=rest["drift"], pre_spread=rest["spread"], pre_slope=rest["slope"])
    if not not_at_rest:
        return []
    how = ("an initial transient was fitted" if transient else
           "no initial transient fitted (initial_transient=False)")
    return [
        f"output not at rest before the step: it drifts {rest['drift']:.3g} over the "
        f"{rest['duration']:.3g} s before it ({rest['drift'] / noise:.3g}x the noise level "
        f"{noise:.3g}, limit {REST_DRIFT_LIMIT:g}x) and spreads {rest['spread']:.3g} about "
        f"that line ({rest['spread'] / noise:.3g}x, limit {REST_SPREAD_LIMIT:g}x); {how}"
    ]


def _clip_findings(t: np.ndarray, u: np.ndarray, y: np.ndarray, tops: list[dict[str, Any]],
                   keep: np.ndarray, res: np.ndarray, t_response: float, q: float,
                   noise: float, u_lim: tuple[float, float], y_lim: tuple[float, float],
                   checks: dict[str, Any]) -> list[str]:
    out = []
    # flat tops: only once the response has begun (a noise-free record is flat at rest), and
    # only where the rest of the record is noisy enough for equal samples to be unusual
    yscale = max(float(np.max(np.abs(y))), 1e-300)
    clip_noise = math.sqrt(float(np.mean(res[keep] ** 2))) if keep.any() else 0.0
    responding = t > t_response
    for c in tops:
        mask = c["mask"] & responding
        count = int(mask.sum())
        inside = _count_inside(y[responding], c["level"], c["side"], max(q, noise / 2.0))
        checks[f"flat_{c['side']}"] = count
        if (clip_noise >= max(q / 2.0, 1e-9 * yscale) and count >= CLIP_MIN_SAMPLES
                and count > CLIP_RATIO * inside):
            out.append(
                f"output clipped? y sits at its {c['side']} {c['level']:.6g} in {count} "
                f"samples ({100 * count / y.size:.3g} % of the record, longest run "
                f"{_longest_run(mask)}) against {inside} just inside it (limit {CLIP_RATIO:g}x)"
            )
    for side, bad, lim in (("upper", u > u_lim[1], u_lim[1]), ("lower", u < u_lim[0], u_lim[0])):
        if bad.any():
            k0 = int(np.flatnonzero(bad)[0])
            worst = float(np.max(u[bad]) if side == "upper" else np.min(u[bad]))
            out.append(
                f"input beyond the actuator's {side} limit {lim:.6g}: u reaches {worst:.6g} "
                f"in {int(bad.sum())} samples (from t = {t[k0]:.4g} s), so the plant received "
                "less than recorded"
            )
    for side, bad, lim in (("upper", y >= y_lim[1], y_lim[1]),
                           ("lower", y <= y_lim[0], y_lim[0])):
        if bad.any():
            k0 = int(np.flatnonzero(bad)[0])
            out.append(
                f"output at or beyond its {side} limit {lim:.6g} in {int(bad.sum())} samples "
                f"(from t = {t[k0]:.4g} s): clipped output?"
            )
    return out


def _residual_findings(t: np.ndarray, res: np.ndarray, noise: float, amplitude: float,
                       loss: str, checks: dict[str, Any], notes: list[str]) -> list[str]:
    """Isolated outliers; residual RMS against the noise, and whiteness (lag-1 autocorrelation).

    With white noise of variance ``s^2`` plus a slow model error of variance
    ``e^2``, the residuals have ``rms^2 = s^2 + e^2`` and lag-1
    autocorrelation ``r1 = e^2 / (s^2 + e^2)``: ``sqrt(rms^2 - s^2)`` and
    ``sqrt(r1) rms`` both estimate ``e``, the part of the response the model
    misses. A finding needs the statistic beyond its limit *and* ``e`` above
    ``RESIDUAL_PRACTICAL`` of the response amplitude. Both are computed
    without isolated outliers (spikes), which are reported on their own: a
    finding with the default least-squares loss (they pull the fit), a note
    with a robust one.
    """
    out = []
    pad = np.concatenate([res[:1], res[:1], res, res[-1:], res[-1:]])
    local = np.median(np.lib.stride_tricks.sliding_window_view(pad, 5), axis=1)
    spike = np.abs(res - local) > OUTLIER_LIMIT * noise
    n_spikes = int(spike.sum())
    checks["outliers"] = n_spikes
    if n_spikes:
        k = int(np.argmax(np.where(spike, np.abs(res), 0.0)))
        what = (f"{n_spikes} isolated outlier{'s' if n_spikes > 1 else ''} in y (residual more "
                f"than {OUTLIER_LIMIT:g}x the noise level {noise:.3g} from its neighbours), the "
                f"largest {res[k]:.3g} at t = {t[k]:.4g} s")
        if loss == "linear":
            out.append(f"{what}: they pull a least-squares fit (loss='soft_l1' resists them)")
        else:
            notes.append(f"{what}: down-weighted by loss={loss!r}")
        res = res[~spike]
    rms = math.sqrt(float(np.mean(res * res)))
    ratio = rms / noise
    excess = math.sqrt(max(rms * rms - noise * noise, 0.0))
    r = res - np.mean(res)
    rr = float(r @ r)
    r1 = float(r[:-1] @ r[1:]) / rr if rr > 0 else 0.0
    correlated = math.sqrt(max(r1, 0.0)) * rms
    practical = RESIDUAL_PRACTICAL * amplitude
    checks.update(residual_ratio=ratio, residual_excess=excess, residual_r1=r1,
                  residual_correlated=correlated)
    if ratio > RESIDUAL_RMS_LIMIT and excess > practical:
        out.append(
            f"residual RMS {rms:.3g} is {ratio:.3g}x the noise level {noise:.3g} (limit "
            f"{RESIDUAL_RMS_LIMIT:g}x): the model misses {excess:.3g} of the response, "
            f"{100 * excess / amplitude:.2g} % of its amplitude {amplitude:.3g} (limit "
            f"{100 * RESIDUAL_PRACTICAL:g} %)"
        )
    if r1 > RESIDUAL_R1_LIMIT and correlated > practical:
        out.append(
            f"residuals not white: lag-1 autocorrelation {r1:.3g} (limit "
            f"{RESIDUAL_R1_LIMIT:g}), their correlated part {correlated:.3g} is "
            f"{100 * correlated / amplitude:.2g} % of the response amplitude {amplitude:.3g} "
            f"(limit {100 * RESIDUAL_PRACTICAL:g} %)"
        )
    return out


#: a sample interval above this (s) suggests a time column not in seconds
SLOW_SAMPLE_TIME = 0.25


def _design_findings(tj: np.ndarray, t_end: float, T: float, L: float, amplitude: float,
                     noise: float, checks: dict[str, Any]) -> list[str]:
    """Signal-to-noise ratio and record length after the step."""
    out = []
    snr = amplitude / noise
    stretch = np.diff(np.concatenate([tj, [t_end]]))
    i_long = int(np.argmax(stretch))
    need = SETTLE_TIME_CONSTANTS * T + L
    checks.update(snr=snr, settle_available=float(stretch[i_long]), settle_needed=need)
    if snr < SNR_LIMIT:
        out.append(
            f"step too small for the noise: response amplitude {amplitude:.3g} is "
            f"{snr:.3g}x the noise level {noise:.3g} (limit {SNR_LIMIT:g}x)"
        )
    if stretch[i_long] < need:
        where = (f"the record ends {stretch[i_long]:.3g} s after the step" if tj.size == 1 else
                 f"the longest constant-input stretch after the first step lasts "
                 f"{stretch[i_long]:.3g} s (from t = {tj[i_long]:.4g} s)")
        out.append(
            f"record too short: {where}, less than {SETTLE_TIME_CONSTANTS:g} T + L = "
            f"{need:.3g} s (T = {T:.3g} s, L = {L:.3g} s): the final level is extrapolated"
        )
    return out


def _flat_candidates(y: np.ndarray) -> list[dict[str, Any]]:
    """The record's maximum and minimum when at least ``CLIP_MIN_SAMPLES`` samples hold them."""
    out = []
    for side, level in (("maximum", float(np.max(y))), ("minimum", float(np.min(y)))):
        mask = np.abs(y - level) <= 1e-12 * max(abs(level), 1e-300)
        count = int(mask.sum())
        if count >= CLIP_MIN_SAMPLES:
            out.append({"side": side, "level": level, "mask": mask})
    return out


def _count_inside(y: np.ndarray, level: float, side: str, band: float) -> int:
    """Samples within one ``band`` just inside an extreme level (the next quantum, if any)."""
    if side == "maximum":
        sel = (y >= level - 1.5 * band) & (y <= level - 0.5 * band)
    else:
        sel = (y <= level + 1.5 * band) & (y >= level + 0.5 * band)
    return int(sel.sum())


def _rest_stats(t: np.ndarray, y: np.ndarray, noise: float) -> dict[str, float] | None:
    """Straight line through the pre-step window: slope, drift over it and spread about it."""
    if t.size < MIN_PRE_SAMPLES:
        return None
    tc = t - np.mean(t)
    slope = float(tc @ (y - np.mean(y)) / (tc @ tc))
    line = np.mean(y) + slope * tc
    duration = float(t[-1] - t[0])
    return {"slope": slope, "drift": abs(slope) * duration, "duration": duration,
            "spread": float(np.sqrt(np.mean((y - line) ** 2)))}


def identify_fopdt(t: Any, u: Any, y: Any, *, report: bool = False, loss: str = "linear",
                   u_limits: tuple[float | None, float | None] | None = None,
                   y_limits: tuple[float | None, float | None] | None = None,
                   initial_transient: bool | None = None,
                   strict: bool = False) -> FOPDT | tuple[FOPDT, FitResult]:
    """Identify an FOPDT model from step-test data.

    Returns the :class:`FOPDT`, or ``(FOPDT, FitResult)`` with
    ``report=True``. See :func:`fit_fopdt` for the arguments, the checks and
    the errors; with ``report=False`` the findings are only visible with
    ``strict=True`` (which raises on them).

    Parameters
    ----------
    t, u, y : array_like
        Sample times (s), input held from ``t[k]`` and output measured at
        ``t[k]``: see :func:`fit_fopdt`.
    report : bool
        Also return the :class:`FitResult`.
    loss, u_limits, y_limits, initial_transient, strict
        As for :func:`fit_fopdt`.

    Returns
    -------
    FOPDT or tuple of (FOPDT, FitResult)
        The model (delay continuous, in s), with its fit when ``report=True``.

    Raises
    ------
    IdentificationError
        For unusable data, or with ``strict=True`` for any finding.
    ValueError
        For malformed limits or ``initial_transient``.
    """
    r = fit_fopdt(t, u, y, loss=loss, u_limits=u_limits, y_limits=y_limits,
                  initial_transient=initial_transient, strict=strict)
    return (r.model, r) if report else r.model


# ---------------------------------------------------------------------------
# the experiment
# ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class StepTestData:
    """Recorded step test: ``t`` (s), ``u`` (input), ``y`` (measurement).

    ``y_true`` holds the plant's noise-free output when the plant exposes
    ``true_force`` (the virtual finger), else ``None``. Unpacks as
    ``t, u, y = data``.

    Parameters
    ----------
    t : numpy.ndarray
        Sample times ``k ts`` in s, from 0.
    u : numpy.ndarray
        Input applied from ``t[k]`` until ``t[k+1]`` (plant input units; MPa
        for the finger).
    y : numpy.ndarray
        Measurement at ``t[k]``, taken before ``u[k]`` acts (plant output
        units; N for the finger).
    ts : float
        Sample time in s.
    y_true : numpy.ndarray, optional
        Noise-free output at ``t[k]`` (the plant's ``true_force``), or None.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    ts: float
    y_true: np.ndarray | None = None

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.t, self.u, self.y))

    def __len__(self) -> int:
        return int(self.t.size)

    def to_csv(self, path: str | Path) -> None:
        """Write columns ``t,u,y`` (and ``y_true`` if known) with a header row.

        Values are written with ``repr`` (they read back exactly).

        Parameters
        ----------
        path : str or Path
            The CSV file, replaced if it exists.

        Raises
        ------
        OSError
            If the file cannot be written.
        """
        from pfcdob._jsonio import atomic_open

        with atomic_open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            cols = ["t", "u", "y"] + (["y_true"] if self.y_true is not None else [])
            w.writerow(cols)
            arrs = [self.t, self.u, self.y] + ([self.y_true] if self.y_true is not None else [])
            for row in zip(*arrs, strict=True):
                w.writerow([repr(float(v)) for v in row])


def _say_resumed(plant: Any, before: int, what: str = "identification step test") -> None:
    """A warning when the record ``what`` resumed after a pause between two of its
    samples (the machine stalled the caller: the record is stretched there, by the
    pause); ``before``: the plant's ``resumed`` when the record began."""
    n = getattr(plant, "resumed", 0) - before
    if n:
        import warnings

        warnings.warn(f"{what}: {n} pause(s) of over "
                      f"{RESUME_AFTER * 1e3:g} ms between two samples (a busy machine); "
                      "the record resumed after each, so it is stretched there: repeat "
                      "the test if the fit looks wrong", UserWarning, stacklevel=3)


def _samples_read(data: StepTestData, what: str) -> StepTestData:
    """The samples of a paced record that could be read (NaN: not read); ValueError if
    fewer than 90 % were."""
    good = np.isfinite(data.y)
    n = len(data)
    if good.sum() < 0.9 * n:
        raise ValueError(f"{what}: only {int(good.sum())} of {n} samples read {UNREAD_WHY}")
    return StepTestData(t=data.t[good], u=data.u[good], y=data.y[good], ts=data.ts)


def step_test(
    plant: Any, amplitude: float = 0.05, *, duration: float = 3.0, t_step: float = 0.5,
    u0: float = 0.0, settle: float = 0.0, reset: bool = True,
) -> StepTestData:
    """Run the paper's step test on a plant and record it.

    The plant is reset (unless ``reset=False``), held at ``u0`` for
    ``settle`` seconds (not recorded), then recorded for ``duration``
    seconds with the input stepping from ``u0`` to ``u0 + amplitude`` at
    ``t_step``. ``y[k]`` is the measurement at ``t[k] = k ts``, ``u[k]`` the
    input applied from then on.

    Parameters
    ----------
    plant : object
        Follows the plant protocol: ``ts``, ``output``, ``step(u)``, ``reset()``.
    amplitude : float
        Step size in input units. The default 0.05 MPa takes the virtual finger
        from 0 to about 2 N, the middle of the paper's 1-3 N range (the
        paper does not state its step size: an assumption).
    duration, t_step, settle : float
        Recorded length, step time and unrecorded pre-hold, in s.
    u0 : float
        Input before the step.
    reset : bool
        Call ``plant.reset()`` first (default). ``False`` continues from the
        plant's present state (e.g. a real plant already brought to rest).

    Returns
    -------
    StepTestData
        ``round(duration / ts) + 1`` samples; ``y_true`` when the plant has
        ``true_force``.

    Raises
    ------
    ValueError
        For a zero or non-finite amplitude, ``duration <= 0``, ``t_step`` outside
        ``[0, duration)``, or a plant without ``ts``/``step``.
    """
    amplitude = check_finite("amplitude", amplitude)
    if amplitude == 0.0:
        raise ValueError("amplitude must be non-zero")
    duration = check_positive("duration", duration)
    t_step = check_finite("t_step", t_step)
    if not 0.0 <= t_step < duration:
        raise ValueError(f"t_step must be in [0, duration={duration:g}), got {t_step!r}")
    u0 = check_finite("u0", u0)
    settle = check_finite("settle", settle)
    if settle < 0.0:
        raise ValueError(f"settle must be >= 0, got {settle!r}")
    if not hasattr(plant, "step") or not hasattr(plant, "ts"):
        raise ValueError("plant must have a ts attribute and a step(u) method")
    ts = check_positive("plant.ts", plant.ts)
    from pfcdob.loop import run_samples

    n = run_samples(duration, ts) + 1  # refuses a record beyond the memory budget
    if settle > 0:
        run_samples(settle, ts)
    if reset:
        plant.reset()
    from pfcdob._fused import drive

    drive(plant, np.full(int(round(settle / ts)), u0))
    t = np.arange(n) * ts
    return record_input(plant, np.where(t >= t_step - 1e-9 * ts, u0 + amplitude, u0), ts)


def record_input(plant: Any, u: np.ndarray, ts: float) -> StepTestData:
    """Apply ``u[k]`` from ``t[k] = k ts`` to a plant at its present state and record it.

    Parameters
    ----------
    plant : object
        Follows the plant protocol; ``y[0]`` is its ``output`` now.
    u : numpy.ndarray
        The input, one value per sample.
    ts : float
        Sample time in s.

    Returns
    -------
    StepTestData
        ``y_true`` too when the plant has ``true_force``.
    """
    n = len(u)
    y = np.empty(n)
    has_true = hasattr(plant, "true_force")
    y_true = np.empty(n) if has_true else None
    y[0] = float(plant.output)
    if y_true is not None:
        y_true[0] = float(plant.true_force)
    from pfcdob._fused import drive  # compiled for the virtual finger

    ys, ts_true = drive(plant, np.asarray(u, dtype=float)[:n - 1], true_force=has_true)
    y[1:] = ys
    if y_true is not None:
        y_true[1:] = ts_true
    return StepTestData(t=np.arange(n) * ts, u=u, y=y, ts=ts, y_true=y_true)
