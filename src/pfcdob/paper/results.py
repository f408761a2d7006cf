"""What a reproduction produced, as handed to the report."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pfcdob.identify import FitResult
from pfcdob.loop import ClosedLoopResult
from pfcdob.models import FOPDT
from pfcdob.paper.config import ExperimentConfig

__all__ = ["ReproduceResult"]


@dataclass
class ReproduceResult:
    """What a reproduction produced: model, fit, runs, metrics, file paths, wall time.

    Parameters
    ----------
    config : ExperimentConfig
        What was run.
    model : FOPDT
        The design model (delay rounded to samples).
    fit : FitResult, optional
        The identification fit (``None`` when a model was given).
    runs : dict
        ``runs[experiment][controller]``: :class:`pfcdob.ClosedLoopResult`.
    metrics : dict
        The ``metrics.json`` content (with the design summary under ``design``).
    out : pathlib.Path
        The output directory.
    wall_time : float
        Seconds the reproduction took.
    files : list of pathlib.Path
        Every file written.
    robustness : dict, optional
        The measured ``max |Q_d Delta|`` analysis with its curves.
    step_tests : dict
        The step tests: ``"nominal"`` (the identification's) and, when the
        plant has varied, ``"experiment"`` (the experiment plant's, same
        input); each a :class:`pfcdob.ClosedLoopResult` whose
        ``model_output`` is the identified model's response.
    """

    config: ExperimentConfig
    model: FOPDT
    fit: FitResult | None
    runs: dict[str, dict[str, ClosedLoopResult]]
    metrics: dict[str, Any]
    out: Path
    wall_time: float = 0.0
    files: list[Path] = field(default_factory=list)
    robustness: dict[str, Any] | None = None
    step_tests: dict[str, ClosedLoopResult] = field(default_factory=dict)
