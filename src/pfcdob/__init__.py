"""pfcdob: Predictive Functional Control with a Disturbance Observer.

Force control of soft pneumatic actuators after Nagase, Satoh, Saga and
Suzumori, "Predictive Functional Control with Disturbance Observer for
Tendon-Driven Balloon Actuator".

The public names load on first use (PEP 562), so ``import pfcdob`` and the
``pfcdob`` command start in a fraction of a second; numba loads with the first
controller or finger, python-control, matplotlib, scipy.stats, osqp, dask and
rich only when a feature needs them (tests/test_startup.py holds this).
"""

from __future__ import annotations

import os as _os
import signal as _signal
import sys as _sys


def _interrupted_at_start(signum: int, frame: object) -> None:
    """SIGINT before the ``pfcdob`` command's main() runs: nothing started, nothing to undo."""
    try:
        _sys.stdout.flush()
    except Exception:  # a closed pipe: nothing more to say
        pass
    _os.write(2, b"pfcdob: interrupted\n")
    _os._exit(130)


def _is_the_command() -> bool:
    """This process is the ``pfcdob`` console script itself (not a worker it spawned: a
    spawned process inherits ``sys.argv``, but its interpreter's own command line differs)."""
    argv = getattr(_sys, "orig_argv", _sys.argv)
    return any(_os.path.basename(a).removesuffix(".exe") == "pfcdob" for a in argv[:2])


# the command line tool (the console script named pfcdob): Ctrl-C during its imports is one
# line and status 130, like Ctrl-C later (pfcdob.cli.main installs its own handler)
if _is_the_command() and _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    try:
        _signal.signal(_signal.SIGINT, _interrupted_at_start)
    except ValueError:  # not the main thread
        pass

import importlib  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

#: public name -> the module that defines it
_SOURCES = {
    "metrics": "pfcdob.metrics",
    "PIDController": "pfcdob.baselines",
    "simc_pi": "pfcdob.baselines",
    "PAPER_CUTOFF_HZ": "pfcdob.dob",
    "DisturbanceObserver": "pfcdob.dob",
    "dob_robustness": "pfcdob.dob",
    "q_filter": "pfcdob.dob",
    "BalloonFinger": "pfcdob.finger",
    "ControllerBank": "pfcdob.bank",
    "Hand": "pfcdob.hand",
    "SupplyParams": "pfcdob.hand",
    "InputLinearized": "pfcdob.linearization",
    "FingerParams": "pfcdob.finger",
    "Pacer": "pfcdob.hw.runner",
    "RunConfig": "pfcdob.hw.runner",
    "RunResult": "pfcdob.hw.runner",
    "run_realtime": "pfcdob.hw.runner",
    "FitResult": "pfcdob.identify",
    "StepTestData": "pfcdob.identify",
    "fit_fopdt": "pfcdob.identify",
    "identify_fopdt": "pfcdob.identify",
    "identify_staircase": "pfcdob.staircase",
    "staircase_test": "pfcdob.staircase",
    "step_test": "pfcdob.identify",
    "ClosedLoopResult": "pfcdob.loop",
    "Sinusoid": "pfcdob.loop",
    "Step": "pfcdob.loop",
    "simulate": "pfcdob.loop",
    "FOPDT": "pfcdob.models",
    "DiscreteModel": "pfcdob.models",
    "ModelMap": "pfcdob.models",
    "discretize": "pfcdob.models",
    "PFC": "pfcdob.pfc",
    "PFCGains": "pfcdob.pfc",
    "default_coincidence_points": "pfcdob.pfc",
    "PFCDOB": "pfcdob.pfc_dob",
    "LTIPlant": "pfcdob.plants",
    "Controller": "pfcdob.protocols",
    "Plant": "pfcdob.protocols",
    "TuneResult": "pfcdob.tuning",
    "tune": "pfcdob.tuning",
}

__all__ = [
    "FOPDT",
    "PAPER_CUTOFF_HZ",
    "PFC",
    "PFCDOB",
    "BalloonFinger",
    "ClosedLoopResult",
    "Controller",
    "ControllerBank",
    "DiscreteModel",
    "DisturbanceObserver",
    "FingerParams",
    "FitResult",
    "Hand",
    "InputLinearized",
    "LTIPlant",
    "ModelMap",
    "PFCGains",
    "PIDController",
    "Pacer",
    "Plant",
    "RunConfig",
    "RunResult",
    "Sinusoid",
    "Step",
    "StepTestData",
    "SupplyParams",
    "TuneResult",
    "default_coincidence_points",
    "discretize",
    "dob_robustness",
    "fit_fopdt",
    "identify_fopdt",
    "identify_staircase",
    "metrics",
    "q_filter",
    "run_realtime",
    "simc_pi",
    "simulate",
    "staircase_test",
    "step_test",
    "tune",
]

__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    try:
        source = _SOURCES[name]
    except KeyError:
        raise AttributeError(f"module 'pfcdob' has no attribute {name!r}") from None
    module = importlib.import_module(source)
    value = module if name == "metrics" else getattr(module, name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_SOURCES))


if TYPE_CHECKING:  # what type checkers and IDEs see: the eager imports
    from pfcdob import metrics
    from pfcdob.baselines import PIDController, simc_pi
    from pfcdob.dob import PAPER_CUTOFF_HZ, DisturbanceObserver, dob_robustness, q_filter
    from pfcdob.finger import BalloonFinger, FingerParams
    from pfcdob.hw.runner import Pacer, RunConfig, RunResult, run_realtime
    from pfcdob.identify import FitResult, StepTestData, fit_fopdt, identify_fopdt, step_test
    from pfcdob.linearization import InputLinearized
    from pfcdob.loop import ClosedLoopResult, Sinusoid, Step, simulate
    from pfcdob.models import FOPDT, DiscreteModel, ModelMap, discretize
    from pfcdob.pfc import PFC, PFCGains, default_coincidence_points
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.plants import LTIPlant
    from pfcdob.protocols import Controller, Plant
    from pfcdob.staircase import identify_staircase, staircase_test
