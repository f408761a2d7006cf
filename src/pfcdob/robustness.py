"""Robustness of the disturbance observer on a real (or virtual) plant.

The DOB's inner loop closes ``1 + Q_d z^-(d+r-1) Delta`` with ``Delta`` the
relative error between the plant and the nominal model with its dead time,
``P = Pn z^-d (1 + Delta)``; by the small-gain theorem it is stable if
``max_w |Q_d(e^{jw ts}) Delta(e^{jw ts})| < 1`` (docs/algorithms.md §4.3).

:func:`frequency_response` measures the plant's sampled frequency response by
sine tests about an operating point (a least-squares fit of the steady-state
response, the first period discarded), so ``Delta`` is measured, not assumed;
:func:`q_delta` combines it with a nominal model and a Q cutoff, and
:func:`choose_cutoff` picks the largest cutoff whose measured ``max |Q_d Delta|``
stays within a margin (the rule of ``pfcdob tune`` and ``cutoff_hz="auto"``;
docs/tuning.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pfcdob._qfilter import BUTTERWORTH_DAMPING, PAPER_CUTOFF_HZ, q_discrete_coefficients
from pfcdob.models import DiscreteModel, check_finite, check_positive, discretize

__all__ = [
    "DEFAULT_CUTOFFS",
    "DEFAULT_MARGIN",
    "CutoffChoice",
    "choose_cutoff",
    "discrete_response",
    "frequency_response",
    "q_delta",
]

#: Candidate Q cutoffs in Hz tried by :func:`choose_cutoff` by default: a 1-2-3-5 series
#: from 0.5 to 60 Hz with the paper's two readings of eq. (11), 60 rad/s and 60 Hz.
DEFAULT_CUTOFFS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0, PAPER_CUTOFF_HZ, 12.0, 15.0, 20.0,
                   30.0, 45.0, 60.0)
#: The default bound on the measured ``max |Q_d Delta|`` (small gain needs < 1).
DEFAULT_MARGIN = 0.5


def frequency_response(
    make_plant: Callable[[], Any],
    freqs_hz: Sequence[float],
    *,
    u0: float,
    amplitude: float,
    settle: float = 2.0,
    periods: int = 4,
    min_duration: float = 1.0,
    transient: float = 1.5,
) -> np.ndarray:
    """Sampled frequency response of a plant about the input ``u0``, by sine tests.

    Parameters
    ----------
    make_plant : callable
        Returns a fresh plant (plant protocol: ``ts``, ``step(u)``); use a
        noise-free one for a clean measurement.
    freqs_hz : sequence of float
        Test frequencies in Hz, each in ``(0, 1/(2 ts))``.
    u0, amplitude : float
        Operating point and sine amplitude (> 0) in input units, MPa for the
        finger (small for a small-signal response of a nonlinear plant).
    settle : float
        Time in s held at ``u0`` before each test (the plant reaches the
        operating point), >= 0.
    periods : int
        Whole periods of the sine fitted, >= 1 (the fit window is stretched to
        ``min_duration`` if shorter).
    min_duration : float
        Shortest fit window in s, whatever ``periods`` gives: at high
        frequencies a few periods would be too few samples for a clean fit.
    transient : float
        Time in s after the sine starts that is discarded before the fit (the
        start-up transient), at least one period whichever is longer.

    Returns
    -------
    numpy.ndarray of complex
        ``G(f) = (a + j b) / amplitude`` where the response to
        ``amplitude sin(2 pi f t)`` is ``a sin + b cos`` (plus a constant and a
        drift fitted away). The sample convention is the plant's: ``u(k)`` acts
        over one sample and the measurement after it is ``y(k+1)``, so the one
        sample of the hold is part of ``G``.

    Raises
    ------
    ValueError
        For a non-finite ``u0``, ``amplitude <= 0``, ``settle < 0``, ``periods``
        not an integer >= 1, or a frequency not in ``(0, 1/(2 ts))``.
    """
    u0 = check_finite("u0", u0)
    amplitude = check_positive("amplitude", amplitude)
    settle = check_finite("settle", settle)
    if settle < 0:
        raise ValueError(f"settle must be >= 0, got {settle!r}")
    if int(periods) != periods or periods < 1:
        raise ValueError(f"periods must be an integer >= 1, got {periods!r}")
    from pfcdob._fused import drive  # compiled for the virtual finger

    out = np.empty(len(freqs_hz), dtype=complex)
    for i, f in enumerate(freqs_hz):
        plant = make_plant()
        ts = float(plant.ts)
        f = check_positive("frequency", f)
        if f >= 0.5 / ts:
            raise ValueError(f"frequency {f!r} Hz is not below the Nyquist frequency")
        drive(plant, np.full(int(round(settle / ts)), u0))
        fit_time = max(periods / f, min_duration)
        n_skip = int(math.ceil(max(1.0 / f, transient) / ts))
        n = n_skip + int(math.ceil(fit_time / ts))
        k = np.arange(n)
        w = 2.0 * math.pi * f * ts
        u = u0 + amplitude * np.sin(w * k)
        # u(k) applied over [k, k+1): the measurement after it is y(k+1)
        y, _ = drive(plant, u)
        kk = k[n_skip:] + 1.0
        yy = y[n_skip:]
        X = np.column_stack([np.sin(w * kk), np.cos(w * kk), np.ones_like(kk),
                             (kk - kk.mean()) / len(kk)])
        coef = np.linalg.lstsq(X, yy, rcond=None)[0]
        out[i] = (coef[0] + 1j * coef[1]) / amplitude
    return out


def discrete_response(model: Any, ts: float, freqs_hz: Sequence[float],
                      delay: float | None = None) -> np.ndarray:
    """``C (zI - A)^-1 B z^-d`` of the ZOH model at ``z = exp(j 2 pi f ts)``.

    Parameters
    ----------
    model : FOPDT, control.TransferFunction, control.StateSpace or DiscreteModel
        The model; continuous ones are discretised by ZOH at ``ts``, a
        ``DiscreteModel`` is used as it is (its own ``ts`` and delay).
    ts : float
        Sample time in s, > 0 (ignored for a ``DiscreteModel``).
    freqs_hz : sequence of float
        Frequencies in Hz.
    delay : float, optional
        Input delay in s, as in :func:`~pfcdob.models.discretize` (default: the
        FOPDT's, or 0); rounded to whole samples ``d``.

    Returns
    -------
    numpy.ndarray of complex
        The discrete frequency response, delay included, one value per frequency;
        comparable with :func:`frequency_response`.
    """
    dm = model if isinstance(model, DiscreteModel) else discretize(model, ts, delay)
    n = dm.order

    out = np.empty(len(freqs_hz), dtype=complex)
    for i, f in enumerate(freqs_hz):
        z = np.exp(1j * 2.0 * math.pi * f * dm.ts)
        out[i] = dm.C @ np.linalg.solve(z * np.eye(n) - dm.A, dm.B) * z ** (-dm.delay)
    return out


def q_delta(
    measured: np.ndarray,
    model: Any,
    ts: float,
    freqs_hz: Sequence[float],
    cutoff_hz: float,
    damping: float = BUTTERWORTH_DAMPING,
) -> np.ndarray:
    """``|Q_d Delta|`` at each frequency, ``Delta = measured / (Pn_d z^-d) - 1``.

    The DOB's inner loop is stable (small gain) if every value is below 1.

    Parameters
    ----------
    measured : numpy.ndarray of complex
        The plant's sampled frequency response at ``freqs_hz``, e.g. from
        :func:`frequency_response`.
    model : FOPDT, control.TransferFunction, control.StateSpace or DiscreteModel
        The nominal model ``Pn`` with its dead time (the FOPDT's delay, rounded
        to whole samples of ``ts``).
    ts : float
        Sample time in s, > 0.
    freqs_hz : sequence of float
        Frequencies in Hz, the same as those of ``measured``.
    cutoff_hz : float
        Cutoff of the observer's Q filter in Hz.
    damping : float
        Damping ratio of the 2nd-order Q filter (default Butterworth, ~0.707).

    Returns
    -------
    numpy.ndarray of float
        ``|Q_d(e^{jw ts}) Delta(e^{jw ts})|``, one value per frequency.
    """
    pn = discrete_response(model, ts, freqs_hz)
    qnum, qden = q_discrete_coefficients(float(cutoff_hz), float(damping), float(ts))
    z = np.exp(1j * 2.0 * np.pi * np.asarray(freqs_hz, dtype=float) * ts)
    q = np.polyval(qnum, z) / np.polyval(qden, z)
    return np.abs(q * (np.asarray(measured) / pn - 1.0))


@dataclass(frozen=True)
class CutoffChoice:
    """What :func:`choose_cutoff` found: the chosen cutoff and every candidate's figure.

    Parameters
    ----------
    cutoff_hz : float
        The largest candidate whose ``max |Q_d Delta|`` is at most ``margin``.
    candidates : numpy.ndarray
        The candidate cutoffs in Hz, ascending.
    max_q_delta : numpy.ndarray
        Per candidate, the largest ``|Q_d Delta|`` over every frequency and
        operating point.
    per_point : numpy.ndarray
        Shape (operating points, candidates): the same per operating point.
    margin : float
        The bound used.
    """

    cutoff_hz: float
    candidates: np.ndarray
    max_q_delta: np.ndarray
    per_point: np.ndarray
    margin: float


def choose_cutoff(
    freq_response: tuple[Any, Any],
    model: Any,
    ts: float,
    *,
    candidates: Sequence[float] = DEFAULT_CUTOFFS,
    margin: float = DEFAULT_MARGIN,
    damping: float = BUTTERWORTH_DAMPING,
) -> CutoffChoice:
    """The largest Q cutoff whose measured ``max |Q_d Delta|`` stays within ``margin``.

    The rule (docs/tuning.md): for every candidate cutoff, ``|Q_d Delta|``
    (:func:`q_delta`) at every measured frequency and operating point; the
    chosen cutoff is the largest candidate whose maximum is ``<= margin``.
    Small gain asks for < 1; a margin below it leaves room for what the
    measurement missed (frequencies between the measured ones, other
    operating points, drift).

    Parameters
    ----------
    freq_response : tuple (freqs_hz, G)
        Measured sampled frequency response: ``freqs_hz`` (n,) in Hz, below
        ``1/(2 ts)``, and ``G`` (n,) for one operating point or (points, n) for
        several, complex (as :func:`frequency_response` returns it).
    model : FOPDT, control.TransferFunction, control.StateSpace or DiscreteModel
        The nominal model with its dead time.
    ts : float
        Sample time in s.
    candidates : sequence of float
        Candidate cutoffs in Hz, each in ``(0, 1/(2 ts))`` (default
        :data:`DEFAULT_CUTOFFS`, those below the Nyquist frequency).
    margin : float
        Bound on ``max |Q_d Delta|``, > 0 (default 0.5).
    damping : float
        Damping ratio of the Q filter.

    Returns
    -------
    CutoffChoice

    Raises
    ------
    ValueError
        For ``margin <= 0``, no operating point or frequency, mismatched
        shapes, non-finite values, a frequency or candidate not in ``(0, 1/(2
        ts))``, or when no candidate passes (the message gives the smallest
        candidate's figure).
    """
    ts = check_positive("ts", ts)
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin > 0):
        raise ValueError(f"margin must be > 0, got {margin!r}")
    try:
        freqs, G = freq_response
    except (TypeError, ValueError):
        raise ValueError("freq_response must be a pair (freqs_hz, G)") from None
    freqs = np.asarray(freqs, dtype=float).reshape(-1)
    G = np.atleast_2d(np.asarray(G, dtype=complex))
    if freqs.size == 0 or G.size == 0:
        raise ValueError("freq_response has no frequency or no operating point")
    if G.ndim != 2 or G.shape[1] != freqs.size:
        raise ValueError(f"freq_response: G has shape {G.shape}, expected ({freqs.size},) or "
                         f"(points, {freqs.size})")
    nyq = 0.5 / ts
    if not (np.all(np.isfinite(freqs)) and np.all(np.isfinite(G))):
        raise ValueError("freq_response must be finite")
    if np.any(freqs <= 0) or np.any(freqs >= nyq):
        raise ValueError(f"freq_response: frequencies must be in (0, {nyq:g}) Hz")
    if candidates is DEFAULT_CUTOFFS:
        candidates = [c for c in DEFAULT_CUTOFFS if c < nyq]
    cand = np.sort(np.asarray(candidates, dtype=float).reshape(-1))
    if cand.size == 0:
        raise ValueError("candidates must not be empty")
    if not np.all(np.isfinite(cand)) or cand[0] <= 0 or cand[-1] >= nyq:
        raise ValueError(f"candidates must be in (0, {nyq:g}) Hz, got {cand.tolist()!r}")
    per_point = np.array([[float(np.max(q_delta(g, model, ts, freqs, c, damping)))
                           for c in cand] for g in G])
    worst = per_point.max(axis=0)
    ok = np.flatnonzero(worst <= margin)
    if ok.size == 0:
        raise ValueError(
            f"no candidate cutoff keeps the measured max |Q_d Delta| <= margin {margin:g}: "
            f"the smallest, {cand[0]:g} Hz, gives {worst[0]:.3g} (is the model's gain or "
            "delay far off at one operating point?)")
    return CutoffChoice(cutoff_hz=float(cand[ok[-1]]), candidates=cand, max_q_delta=worst,
                        per_point=per_point, margin=float(margin))
