"""The closed loop: one sample's logic, the simulation runner and its result object.

:class:`LoopRecorder` is the logic of one closed-loop sample (control, clip,
record, align the prediction), written once: :func:`simulate` runs it against
a :class:`~pfcdob.protocols.Plant`, the real-time runner
(:func:`pfcdob.run_realtime`) against a backend, and the batch engine
(:mod:`pfcdob.batch`) runs the same kernels in compiled form. A run is a
:class:`ClosedLoopResult` with the named signals :data:`SIGNALS`.

Timing per sample k: read y(k), compute u(k), apply it until k+1
(``plant.step(u)`` returns y(k+1)). The controller and plant follow
:mod:`pfcdob.protocols`.
"""

from __future__ import annotations

import csv
import math
import numbers
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pfcdob import metrics as _metrics
from pfcdob.protocols import Controller, Plant

__all__ = [
    "SIGNALS",
    "ClosedLoopResult",
    "LoopRecorder",
    "Sinusoid",
    "Step",
    "reference_signal",
    "simulate",
]

#: the signals of a run, in the column order of its CSV
SIGNALS = ("t", "r", "y", "u", "d_hat", "prediction", "model_output")
_OPTIONAL_COLUMNS = ("model_output",)


@dataclass(frozen=True)
class Step:
    """A step reference: ``initial`` before ``t0``, ``amplitude`` from ``t0`` (s) on.

    Parameters
    ----------
    amplitude : float
        The setpoint from ``t0`` on (N).
    t0 : float
        Step time in s.
    initial : float
        The setpoint before ``t0`` (N).
    """

    amplitude: float
    t0: float = 0.0
    initial: float = 0.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.where(t >= self.t0 - 1e-12, self.amplitude, self.initial)


@dataclass(frozen=True)
class Sinusoid:
    """``offset + amplitude sin(2 pi frequency t)`` (t in s, frequency in Hz).

    Parameters
    ----------
    offset, amplitude : float
        Mean and amplitude of the setpoint (N).
    frequency : float
        Frequency in Hz.
    """

    offset: float = 2.0
    amplitude: float = 1.0
    frequency: float = 0.5

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return self.offset + self.amplitude * np.sin(2.0 * math.pi * self.frequency * t)

    @property
    def period(self) -> float:
        return 1.0 / self.frequency


def reference_signal(reference: Any, n: int, ts: float) -> np.ndarray:
    """Sample a reference (number, array, callable of t, :class:`Step`...) at k ts, k < n.

    Parameters
    ----------
    reference : float, array_like or callable
        A constant, samples (held at the last value beyond their end) or a
        function of the time array (such as :class:`Step`, :class:`Sinusoid`).
    n : int
        Number of samples.
    ts : float
        Sample time in s.

    Returns
    -------
    numpy.ndarray
        ``r[k]`` for ``k < n``.

    Raises
    ------
    ValueError
        For an empty array, a callable returning the wrong length, or
        non-finite values.
    """
    t = np.arange(n) * ts
    if isinstance(reference, bool):
        raise TypeError(f"reference must be a number, samples or a function of t, got "
                        f"{reference!r}")
    if isinstance(reference, numbers.Real):  # int, float, numpy, Decimal, Fraction
        r = np.full(n, float(reference))
    elif callable(reference):
        r = np.asarray(reference(t), dtype=float).reshape(-1)
        if r.size == 1:
            r = np.full(n, float(r[0]))
        if r.size != n:
            raise ValueError("reference callable must return one value per time sample")
    else:
        try:
            arr = np.asarray(reference, dtype=float)
        except (TypeError, ValueError):
            raise TypeError("reference must be a number, a 1-D array of samples or a "
                            f"function of t, got {type(reference).__name__}") from None
        if arr.ndim > 1 and max(arr.shape) != arr.size:
            raise ValueError(f"reference array must be 1-D (one setpoint per sample), got "
                             f"shape {arr.shape}")
        r = arr.reshape(-1)
        if r.size < n:
            # hold the last value
            if r.size == 0:
                raise ValueError("reference array is empty")
            r = np.concatenate([r, np.full(n - r.size, r[-1])])
        r = r[:n]
    if not np.all(np.isfinite(r)):
        raise ValueError("reference contains non-finite values")
    return r


@dataclass
class ClosedLoopResult:
    """A closed-loop run: named signals, metrics, plot, CSV.

    ``prediction[k]`` is the controller's prediction of y(k) made d samples
    earlier (``nan`` for the first d samples or if the controller makes none);
    ``model_output[k]`` is the internal model's own output aligned with the
    measurement, yM(k-d) (``nan`` if the controller has no model); ``d_hat``
    is the DOB estimate (0 without a DOB). Unpacks like a tuple:
    ``t, r, y, u, d_hat, prediction, model_output = result``.

    Parameters
    ----------
    t : numpy.ndarray
        Time in s from the run's start.
    r, y : numpy.ndarray
        Setpoint and measured output (N).
    u, d_hat : numpy.ndarray
        Plant input and the DOB's estimate (MPa).
    prediction, model_output : numpy.ndarray
        The prediction of y made d samples earlier and the internal model's
        output yM(k-d), both aligned with ``y`` (N).
    ts : float
        Sample time in s.
    label : str
        Name of the run.
    info : dict
        Extra facts (``delay_samples``).
    """

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d_hat: np.ndarray
    prediction: np.ndarray
    model_output: np.ndarray
    ts: float
    label: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter([getattr(self, s) for s in SIGNALS])

    def __len__(self) -> int:
        return len(self.t)

    def metrics(self, kind: str | None = None, skip: float | None = None,
                valid: Any = None) -> dict[str, Any]:
        """Metrics of docs/algorithms.md §7.

        Parameters
        ----------
        kind : {"step", "tracking", None}
            ``"step"`` (settling, overshoot, IAE, ...), ``"tracking"`` (max/RMS
            error after ``skip`` s) or ``None``: step metrics if ``r`` has a
            single jump or is constant, tracking metrics otherwise.
        skip : float, optional
            Tracking metrics ignore the first ``skip`` s (default 0).
        valid : array_like of bool, optional
            The samples step metrics count (default: finite ``y``): a run's held and
            faulty samples are left out, as its verdict leaves them out.

        Returns
        -------
        dict
            The metrics, always with ``prediction_rms_error``.
        """
        if kind is None:
            jumps = np.count_nonzero(np.abs(np.diff(self.r)) > 0)
            kind = "step" if jumps <= 1 else "tracking"
        if kind == "step":
            out: dict[str, Any] = _metrics.step_metrics(self.t, self.r, self.y, valid=valid)
        elif kind == "tracking":
            out = _metrics.tracking_metrics(
                self.t, self.r, self.y, skip=0.0 if skip is None else skip
            )
        else:
            raise ValueError(f"kind must be 'step', 'tracking' or None, got {kind!r}")
        out["prediction_rms_error"] = _metrics.prediction_error(self.y, self.prediction)[
            "rms_error"
        ]
        return out

    def to_array(self) -> np.ndarray:
        return np.column_stack([getattr(self, s) for s in SIGNALS])

    def to_csv(self, path: str | Path) -> Path:
        """Write :data:`SIGNALS` as columns (header line, full precision); atomic.

        Parameters
        ----------
        path : str or Path
            The CSV file (its folder is created).

        Returns
        -------
        pathlib.Path
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        from pfcdob._jsonio import atomic_open

        with atomic_open(path, "w", newline="") as fh:  # never a half-written file
            w = csv.writer(fh)
            w.writerow(SIGNALS)
            for row in self.to_array().tolist():
                w.writerow([repr(v) for v in row])
        return path

    @classmethod
    def from_csv(cls, path: str | Path, label: str = "") -> ClosedLoopResult:
        """Read a file written by :meth:`to_csv` (or a run log with those columns).

        By the rules of every CSV pfcdob reads (:mod:`pfcdob._csvio`): ``#``
        lines are skipped, empty fields read as ``nan``; a file without the
        ``model_output`` column (written before it existed) reads it as ``nan``.
        A malformed last line (a log cut by a crash) is dropped with a warning;
        a malformed line elsewhere, or time that does not increase (two runs in
        one file), raises ``ValueError`` naming its line.
        """
        from pfcdob._csvio import read_columns

        tab = read_columns(path, [s for s in SIGNALS if s not in _OPTIONAL_COLUMNS],
                           optional=_OPTIONAL_COLUMNS, empty_is_nan=True, finite=False,
                           increasing="t", drop_cut_last=True, min_rows=0)
        cols = tab.columns
        arr = dict(cols)
        for s in SIGNALS:
            if s not in arr:
                arr[s] = np.full(len(arr["t"]), math.nan)
        ts = float(np.median(np.diff(arr["t"]))) if len(arr["t"]) > 1 else math.nan
        return cls(**arr, ts=ts, label=label)

    def plot(self, ax: Any = None, signals: tuple[str, ...] = ("r", "y"), **kwargs: Any) -> Any:
        """Plot signals against time on ``ax`` (created if None); returns the axes.

        Parameters
        ----------
        ax : matplotlib.axes.Axes, optional
            Where to draw.
        signals : tuple of str
            Names from :data:`SIGNALS` (the setpoint is drawn dashed).
        **kwargs
            Line style for the non-setpoint curves (matplotlib).
        """
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6, 3.5))
        names = {"r": "desired value", "y": "measured force", "u": "input u", "d_hat": "d^",
                 "prediction": "model prediction", "model_output": "model output"}
        for s in signals:
            lab = names.get(s, s)
            if self.label and s != "r":  # whose signal it is, each still named
                lab = f"{lab} ({self.label})"
            style = {"linestyle": "--", "color": "k"} if s == "r" else {}
            style.update(kwargs if s != "r" else {})
            ax.plot(self.t, getattr(self, s), label=lab, **style)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("force [N]")
        ax.grid(True, alpha=0.3)
        ax.legend()
        return ax


class LoopRecorder:
    """The logic of one closed-loop sample, written once: control, clip, record, align.

    Parameters
    ----------
    controller : Controller
        Follows :class:`pfcdob.protocols.Controller`.
    n : int
        Number of samples to record.
    u_min, u_max : float
        Every command is clipped to these (a last line of defence: the
        controller has its own limits).

    Notes
    -----
    :meth:`control` steps the controller for sample k and records ``y``,
    ``u``, ``d_hat``, ``model_output`` at k and the prediction of y(k+d) at
    k+d, so that ``prediction[k]`` is the value made d samples earlier.
    :meth:`hold` records a sample on which the controller was not stepped (a
    faulty measurement): its ``d_hat``, ``model_output`` and the prediction
    it would have made are ``nan``.
    """

    def __init__(self, controller: Controller, n: int, u_min: float = -math.inf,
                 u_max: float = math.inf) -> None:
        self.controller = controller
        self.n = int(n)
        self.d = int(controller.delay_samples)
        self.u_min, self.u_max = u_min, u_max
        self.y = np.full(n, math.nan)
        self.u = np.full(n, math.nan)
        self.d_hat = np.zeros(n)
        self.prediction = np.full(n, math.nan)
        self.model_output = np.full(n, math.nan)

    def control(self, k: int, setpoint: float, y: float,
                preview: Sequence[float] | None = None) -> float:
        """Sample k: the controller's (clipped) input for ``setpoint`` and measurement ``y``.

        Parameters
        ----------
        k : int
            Sample index.
        setpoint, y : float
            The setpoint and the measurement y(k) (N).
        preview : sequence of float, optional
            Future setpoints, ``preview[i]`` at k+i.
        """
        ctl = self.controller
        u = ctl.step(setpoint, y) if preview is None else ctl.step(setpoint, y, preview)
        u = self.u_min if u < self.u_min else (self.u_max if u > self.u_max else u)
        self.y[k] = y
        self.u[k] = u
        self.d_hat[k] = ctl.d_hat
        self.model_output[k] = ctl.model_output
        if k + self.d < self.n:
            self.prediction[k + self.d] = ctl.prediction
        return u

    def hold(self, k: int, y: float, u: float) -> None:
        """Sample k without control: record the reading and the command written.

        Parameters
        ----------
        k : int
            Sample index.
        y : float
            The (faulty) reading, possibly ``nan``.
        u : float
            The command written instead (held or safe).
        """
        self.y[k] = y
        self.u[k] = u
        self.d_hat[k] = math.nan
        if k + self.d < self.n:
            self.prediction[k + self.d] = math.nan

    def row(self, k: int) -> tuple[float, float, float, float, float]:
        """``(y, u, d_hat, prediction, model_output)`` recorded for sample k.

        Parameters
        ----------
        k : int
            Sample index.
        """
        return (float(self.y[k]), float(self.u[k]), float(self.d_hat[k]),
                float(self.prediction[k]), float(self.model_output[k]))

    def result(self, r: np.ndarray, ts: float, samples: int | None = None, label: str = "",
               index: np.ndarray | None = None) -> ClosedLoopResult:
        """The recorded run: its first ``samples`` samples (default all), or the samples ``index``.

        Parameters
        ----------
        r : array_like
            The setpoint samples (at least ``samples`` of them, or up to ``max(index)``).
        ts : float
            Sample time in s.
        samples : int, optional
            How many samples were run.
        label : str
            Name of the run.
        index : array_like of int, optional
            The sample indices that were run, increasing (a real-time run that skipped
            periods): the result has one row per index, at ``t = index * ts``.
        """
        if index is None:
            m = self.n if samples is None else int(samples)
            sel: slice | np.ndarray = slice(0, m)
            t = np.arange(m) * ts
        else:
            sel = np.asarray(index, dtype=np.intp)
            t = sel * ts
        return ClosedLoopResult(
            t=t, r=np.asarray(r, dtype=float)[sel], y=self.y[sel].copy(),
            u=self.u[sel].copy(), d_hat=self.d_hat[sel].copy(),
            prediction=self.prediction[sel].copy(), model_output=self.model_output[sel].copy(),
            ts=ts, label=label, info={"delay_samples": self.d},
        )


#: the most samples one run records (``simulate``, ``run_realtime``): about 0.6 GB of signals
MAX_SAMPLES = 10_000_000


def run_samples(duration: float, ts: float) -> int:
    """``round(duration / ts)``, checked: ``duration`` > 0 s and at most :data:`MAX_SAMPLES`.

    Parameters
    ----------
    duration : float
        Length of the run in s.
    ts : float
        Sample time in s.

    Raises
    ------
    ValueError
        Naming ``duration`` and the limit.
    """
    if isinstance(duration, str | bytes | bool) or not isinstance(duration, int | float):
        raise ValueError(f"duration must be a number of seconds, got {duration!r}")
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be > 0, got {duration!r}")
    n = int(round(duration / ts))
    if n > MAX_SAMPLES:
        raise ValueError(f"duration / ts = {duration:g} s / {ts:g} s = {n:,} samples, above the "
                         f"limit of {MAX_SAMPLES:,} samples per run")
    return n


def simulate(
    controller: Controller,
    plant: Plant,
    reference: Any,
    duration: float,
    *,
    preview: bool = False,
    reset: bool = True,
    label: str = "",
    callback: Callable[[int], None] | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` against ``plant`` for ``duration`` s.

    Parameters
    ----------
    controller : Controller
        Follows :class:`pfcdob.protocols.Controller`.
    plant : Plant
        Follows :class:`pfcdob.protocols.Plant`.
    reference : float, array, callable of t, Step or Sinusoid
        The setpoint; sampled at ``k ts``.
    duration : float
        Length in s; ``round(duration/ts)`` samples.
    preview : bool
        Pass the future setpoint to the controller (known references only).
    reset : bool
        Reset controller and plant first (default).
    label : str
        Name of the run (legends, CSV readers).
    callback : callable, optional
        ``callback(k)`` after each sample (progress bars).

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    ValueError
        If the controller's ``ts`` differs from the plant's, or ``duration`` is not
        a number > 0 or gives more than :data:`MAX_SAMPLES` samples.
    """
    for obj, what, needs in ((controller, "controller", ("ts", "step", "reset")),
                             (plant, "plant", ("ts", "step", "reset", "output"))):
        missing = [a for a in needs if not hasattr(obj, a)]
        if missing:
            raise TypeError(f"{what} must have {', '.join(needs)} (a pfcdob {what}), got "
                            f"{type(obj).__name__} without {', '.join(missing)}")
    ts = float(plant.ts)
    if abs(controller.ts - ts) > 1e-12:
        raise ValueError(f"controller ts ({controller.ts!r}) differs from plant ts ({ts!r})")
    n = run_samples(duration, ts)
    horizon = int(controller.preview_horizon) if preview else 1
    r_ext = reference_signal(reference, n + horizon, ts)
    if reset:
        controller.reset()
        plant.reset()
    rec = LoopRecorder(controller, n)
    yk = float(plant.output)
    control = rec.control
    pstep = plant.step
    k0 = 0
    if callback is None and hasattr(controller, "_fused_vectors") \
            and hasattr(plant, "_fused_finger"):
        from pfcdob import _fused  # the same kernels from one compiled loop

        k0, yk = _fused.run(controller, plant, rec, r_ext, n, horizon if preview else 0, yk)
    r_list = r_ext.tolist() if k0 < n else []  # the Python loop's setpoints, if it runs
    for k in range(k0, n):
        # a view of the (already validated) reference: the controller converts nothing
        uk = control(k, r_list[k], yk, r_ext[k : k + horizon] if preview else None)
        yk = pstep(uk)
        if callback is not None:
            callback(k)
    return rec.result(r_ext, ts, label=label)
