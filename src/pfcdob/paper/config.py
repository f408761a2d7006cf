"""What defines a reproduction run: :class:`ExperimentConfig` and its TOML file."""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from pfcdob.dob import PAPER_CUTOFF_HZ
from pfcdob.finger import BalloonFinger, FingerParams
from pfcdob.loop import Sinusoid
from pfcdob.paper.constants import STEP_EXPERIMENTS
from pfcdob.paper.experiment_plant import EXPERIMENT_PLANT, PlantVariation

__all__ = ["MAX_RUN_SAMPLES", "ExperimentConfig", "load_config"]

#: the longest run (samples) a reproduction makes: 2000 s at 2 ms. Longer ones would run
#: for hours in the Python loop and hold gigabytes of signals, so they are refused up front.
MAX_RUN_SAMPLES = 1_000_000
#: the shortest run (samples) with metrics to compute
MIN_RUN_SAMPLES = 10


@dataclass
class ExperimentConfig:
    """Everything that defines a reproduction run (all overridable from TOML).

    Times in s, forces in N, pressures in MPa.

    Parameters
    ----------
    ts : float
        Sample time.
    tclrt : float
        PFC's T_CLRT (the paper: 0.10 s).
    cutoff_hz : float
        DOB Q cutoff in Hz (default :data:`pfcdob.PAPER_CUTOFF_HZ`).
    seed : int
        The finger's noise seed.
    noise : float, optional
        Sensor noise std in N (``None``: the finger's default).
    steps : tuple of float
        The three step references (N).
    step_duration : float
        Length of each step run.
    sinusoid_offset, sinusoid_amplitude, sinusoid_frequency : float
        The sinusoid (N, N, Hz): the paper gives none, declared choices.
    sinusoid_periods : float
        Length of the sinusoid run in periods.
    preview : bool, optional
        Force setpoint preview on (True) or off (False) everywhere; ``None``
        (default): held for the steps, previewed for the sinusoid.
    identification_amplitude, identification_duration, identification_t_step : float
        The identification step test: input step (MPa), record length, step time.
    experiments : tuple of str
        Which of ``step_1, step_2, step_3, sinusoid`` to run.
    dob, pid : bool
        Run PFC+DOB and the PI baseline too.
    n_basis : int
        PFC basis functions.
    coincidence : tuple of int, optional
        PFC coincidence points (default: eq. 3).
    cutoff_sensitivity : tuple of float
        Q cutoffs of the supplementary sensitivity runs (Hz).
    observations : bool
        Also evaluate the PFC-alone observations O1-O4 the finger was
        calibrated on (:mod:`pfcdob.paper.calibration`; extra PFC runs at
        T_CLRT 0.05 and 0.03 s).
    population : int
        Fingers in the plant-variation population (0: no variation study;
        :mod:`pfcdob.paper.variation`).
    plant : dict
        Overrides of :class:`pfcdob.FingerParams`.
    model : dict, optional
        ``gain, time_constant, delay``: design from this model instead of identifying one.
    experiment_plant : dict, optional
        The plant the experiments run on, as it has varied since the step test:
        ``{name: ["scale" | "add", value]}``
        (:class:`pfcdob.paper.variation.PlantVariation`, bounds enforced).
        ``None`` (default): the shipped
        :data:`pfcdob.paper.variation.EXPERIMENT_PLANT`; ``{}``: no variation,
        the experiments run on the nominal finger.
    """

    ts: float = 0.002
    tclrt: float = 0.1
    cutoff_hz: float = PAPER_CUTOFF_HZ
    seed: int = 0
    noise: float | None = None  # sensor noise std [N]; None: the finger's default
    steps: tuple[float, ...] = (1.0, 2.0, 3.0)
    step_duration: float = 3.0
    sinusoid_offset: float = 2.0
    sinusoid_amplitude: float = 1.0
    sinusoid_frequency: float = 0.5
    sinusoid_periods: float = 4.0
    preview: bool | None = None  # None: held for steps, previewed for the sinusoid
    identification_amplitude: float = 0.05
    identification_duration: float = 3.0
    identification_t_step: float = 0.5
    experiments: tuple[str, ...] = (*STEP_EXPERIMENTS, "sinusoid")
    dob: bool = True
    pid: bool = True
    n_basis: int = 1
    coincidence: tuple[int, ...] | None = None
    cutoff_sensitivity: tuple[float, ...] = (1.0, 2.0, 5.0, PAPER_CUTOFF_HZ, 20.0, 60.0)
    observations: bool = True
    population: int = 1000
    plant: dict[str, float] = field(default_factory=dict)
    model: dict[str, float] | None = None  # skip identification: use this FOPDT
    experiment_plant: dict[str, Any] | None = None  # None: the shipped EXPERIMENT_PLANT

    def __post_init__(self) -> None:
        self._check_types()
        unknown = [e for e in self.experiments if e not in (*STEP_EXPERIMENTS, "sinusoid")]
        if unknown:
            raise ValueError(
                f"unknown experiment(s) {', '.join(unknown)}; choose from "
                f"{', '.join((*STEP_EXPERIMENTS, 'sinusoid'))}"
            )
        if len(self.steps) != 3:
            raise ValueError(f"steps must list three step sizes (step_1..3), got {self.steps}")
        for name in ("ts", "tclrt", "cutoff_hz", "step_duration", "sinusoid_frequency",
                     "sinusoid_periods", "identification_duration"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0, got {v!r}")
        for name in ("sinusoid_offset", "sinusoid_amplitude", "identification_amplitude",
                     "identification_t_step"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.identification_amplitude == 0:
            raise ValueError("identification_amplitude must not be 0 (the step test needs a step)")
        if not 0 <= self.identification_t_step < self.identification_duration:
            raise ValueError(f"identification_t_step must be in [0, identification_duration = "
                             f"{self.identification_duration:g}) s, got "
                             f"{self.identification_t_step!r}")
        if self.sinusoid_amplitude < 0:
            raise ValueError(f"sinusoid_amplitude must be >= 0, got {self.sinusoid_amplitude!r}")
        for fc in self.cutoff_sensitivity:
            if not (isinstance(fc, int | float) and 0 < fc < 0.5 / self.ts):
                raise ValueError(
                    f"cutoff_sensitivity values must be in (0, 1/(2 ts)) Hz, got {fc!r}"
                )
        if (isinstance(self.population, bool) or not isinstance(self.population, int)
                or not 0 <= self.population <= 100_000):
            raise ValueError(f"population must be an integer in [0, 100000], got "
                             f"{self.population!r}")
        if self.noise is not None and not (math.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"noise must be >= 0, got {self.noise!r}")
        known = {f.name for f in fields(FingerParams)}
        bad = sorted(set(self.plant) - known)
        if bad:
            raise ValueError(f"unknown plant parameter(s): {', '.join(bad)}")
        if self.model is not None:
            bad = sorted(set(self.model) - {"gain", "time_constant", "delay"})
            if bad:
                raise ValueError(f"unknown model field(s): {', '.join(bad)}")
            missing = [k for k in ("gain", "time_constant", "delay") if k not in self.model]
            if missing:
                raise ValueError(f"model must give gain, time_constant and delay; missing: "
                                 f"{', '.join(missing)}")
            for k, v in self.model.items():
                if not _is_number(v):
                    raise ValueError(f"model {k} must be a number, got {v!r}")
        if self.experiment_plant is not None and not isinstance(self.experiment_plant, dict):
            raise ValueError(f"experiment_plant must be a table of name = [\"scale\" | "
                             f"\"add\", value], got {self.experiment_plant!r}")
        self.variation()  # bounds and names, one line naming the change at fault
        self._check_bounds()

    def variation(self) -> PlantVariation:
        """The experiment plant's :class:`pfcdob.paper.experiment_plant.PlantVariation`."""
        if self.experiment_plant is None:
            return EXPERIMENT_PLANT
        return PlantVariation(self.experiment_plant)

    def _check_types(self) -> None:
        for name in ("dob", "pid", "observations"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.preview is not None and not isinstance(self.preview, bool):
            raise ValueError(f"preview must be true, false or unset, got {self.preview!r}")
        for name in ("seed", "n_basis"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        for name in ("ts", "tclrt", "cutoff_hz", "step_duration", "sinusoid_offset",
                     "sinusoid_amplitude", "sinusoid_frequency", "sinusoid_periods",
                     "identification_amplitude", "identification_duration",
                     "identification_t_step"):
            if not _is_number(getattr(self, name)):
                raise ValueError(f"{name} must be a number, got {getattr(self, name)!r}")
        if self.noise is not None and not _is_number(self.noise):
            raise ValueError(f"noise must be a number, got {self.noise!r}")
        lists = {"experiments": str, "steps": float, "cutoff_sensitivity": float}
        if self.coincidence is not None:
            lists["coincidence"] = int
        for name, kind in lists.items():
            v = getattr(self, name)
            if not isinstance(v, tuple | list):
                raise ValueError(f"{name} must be a list, got {v!r}")
            ok = {str: lambda x: isinstance(x, str), float: _is_number,
                  int: lambda x: isinstance(x, int) and not isinstance(x, bool)}[kind]
            if not all(ok(x) for x in v):
                what = {str: "names", float: "numbers", int: "integers"}[kind]
                raise ValueError(f"{name} must be a list of {what}, got {v!r}")
        for k, v in self.plant.items():
            if not _is_number(v):
                raise ValueError(f"plant {k} must be a number, got {v!r}")

    def _check_bounds(self) -> None:
        """Refuse, up front, runs too long to finish (the limit is :data:`MAX_RUN_SAMPLES`)."""
        from pfcdob.pfc import MAX_HORIZON_SAMPLES

        if self.tclrt / self.ts > MAX_HORIZON_SAMPLES:
            raise ValueError(f"tclrt / ts = {self.tclrt:g} s / {self.ts:g} s = "
                             f"{self.tclrt / self.ts:.3g} samples of prediction horizon, above "
                             f"the limit of {MAX_HORIZON_SAMPLES:,}: use a smaller tclrt")
        lengths = {"step_duration": self.step_duration,
                   "identification_duration": self.identification_duration,
                   "sinusoid_periods / sinusoid_frequency":
                       self.sinusoid_periods / self.sinusoid_frequency}
        for name, seconds in lengths.items():
            n = seconds / self.ts
            if n < MIN_RUN_SAMPLES:
                raise ValueError(
                    f"{name} / ts = {seconds:g} s / {self.ts:g} s = {n:.3g} samples per run, "
                    f"below the minimum of {MIN_RUN_SAMPLES} samples"
                )
            if n > MAX_RUN_SAMPLES:
                raise ValueError(
                    f"{name} / ts = {seconds:g} s / {self.ts:g} s = {n:.3g} samples per run, "
                    f"above the limit of {MAX_RUN_SAMPLES:,} samples: use a larger ts or "
                    "shorter runs"
                )

    def quick_overrides(self) -> dict[str, tuple[float, float]]:
        """What :meth:`quick` changes: ``{field: (this value, the quick value)}``."""
        q = self.quick()
        return {n: (getattr(self, n), getattr(q, n)) for n in ("step_duration", "sinusoid_periods")
                if getattr(self, n) != getattr(q, n)}

    def quick(self) -> ExperimentConfig:
        """A short run (for tests and a first look): shorter records, same design."""
        return replace(self, step_duration=1.5, sinusoid_periods=2.0,
                       population=min(self.population, 100))

    def nominal_params(self) -> FingerParams:
        """The nominal finger (the step test's): the defaults with ``plant`` and ``noise``."""
        overrides = dict(self.plant)
        if self.noise is not None:
            overrides["noise_std"] = self.noise
        overrides.setdefault("ts", self.ts)
        return FingerParams(**overrides)

    def make_plant(self) -> BalloonFinger:
        """The nominal finger, on which the identification step test runs."""
        return BalloonFinger(self.nominal_params(), seed=self.seed)

    def make_experiment_plant(self) -> BalloonFinger:
        """The finger the experiments run on: the nominal one with :meth:`variation`."""
        return BalloonFinger(self.variation().apply(self.nominal_params()), seed=self.seed)

    def preview_for(self, experiment: str) -> bool:
        """Whether PFC sees the future setpoint in ``experiment``.

        A step command arrives unannounced (held setpoint); the sinusoid is a
        planned trajectory whose future values eq. (2)'s ``c(k+d+i)`` uses.
        ``preview`` True or False forces one choice for every experiment.

        Parameters
        ----------
        experiment : str
            ``step_1``, ``step_2``, ``step_3`` or ``sinusoid``.
        """
        if self.preview is not None:
            return bool(self.preview)
        return experiment == "sinusoid"

    def sinusoid(self) -> Sinusoid:
        return Sinusoid(self.sinusoid_offset, self.sinusoid_amplitude, self.sinusoid_frequency)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["experiment_plant"] = {k: list(v) for k, v in self.variation().changes.items()}
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


#: the TOML type of each key that is not a plain number (numbers: int or float)
_TOML_KINDS = {"quick": "bool", "dob": "bool", "pid": "bool", "preview": "bool",
               "observations": "bool", "seed": "int", "n_basis": "int",
               "experiments": "list of names", "steps": "list of numbers",
               "coincidence": "list of integers", "cutoff_sensitivity": "list of numbers"}


def _check_toml(section: str, key: str, v: Any, path: Path) -> None:
    """Refuse a TOML value of the wrong type, naming the file, section and key."""
    kind = _TOML_KINDS.get(key, "number")
    where = f"{path}: [{section}] {key}"
    if kind == "bool" and not isinstance(v, bool):
        raise ValueError(f"{where} must be true or false, got {v!r}")
    if kind == "int" and (isinstance(v, bool) or not isinstance(v, int)):
        raise ValueError(f"{where} must be an integer, got {v!r}")
    if kind == "number" and not _is_number(v):
        raise ValueError(f"{where} must be a number, got {v!r}")
    if kind.startswith("list"):
        item = {"list of names": lambda x: isinstance(x, str),
                "list of numbers": _is_number,
                "list of integers": lambda x: isinstance(x, int) and not isinstance(x, bool)}
        if not isinstance(v, list) or not all(item[kind](x) for x in v):
            raise ValueError(f"{where} must be a {kind} ([...]), got {v!r}")


_TOML_SECTIONS = {
    "run": {"ts", "seed", "noise", "quick", "experiments", "observations", "population"},
    "controller": {"tclrt", "cutoff_hz", "dob", "pid", "n_basis", "coincidence", "preview",
                   "cutoff_sensitivity"},
    "references": {"steps", "step_duration", "sinusoid_offset", "sinusoid_amplitude",
                   "sinusoid_frequency", "sinusoid_periods"},
    "identification": {"amplitude", "duration", "t_step"},
    "plant": None,  # FingerParams fields, checked by ExperimentConfig
    "model": None,
    "experiment_plant": None,  # name = ["scale" | "add", value], checked by PlantVariation
}


def load_config(path: str | Path, base: ExperimentConfig | None = None) -> tuple[
    ExperimentConfig, bool
]:
    """Read an experiment description from TOML; returns ``(config, quick)``.

    Sections: ``[run]`` (ts, seed, noise, quick, experiments), ``[controller]``
    (tclrt, cutoff_hz, dob, pid, n_basis, coincidence, preview),
    ``[references]`` (steps, step_duration, sinusoid_*), ``[identification]``
    (amplitude, duration, t_step), ``[plant]`` (any BalloonFinger parameter),
    ``[model]`` (gain, time_constant, delay: use this model instead of
    identifying one), ``[experiment_plant]`` (``name = ["scale" | "add",
    value]``: the plant the experiments run on; an empty table: none).
    Unknown sections or fields raise ``ValueError`` naming them.

    Parameters
    ----------
    path : str or Path
        The TOML file.
    base : ExperimentConfig, optional
        Defaults for what the file does not set.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {path} is not valid TOML: {exc}") from None
    kw: dict[str, Any] = {}
    quick = False
    for section, body in data.items():
        if section not in _TOML_SECTIONS:
            raise ValueError(f"unknown config section [{section}] in {path}")
        if not isinstance(body, dict):
            raise ValueError(f"config entry {section!r} must be a [section]")
        allowed = _TOML_SECTIONS[section]
        if allowed is not None:
            bad = sorted(set(body) - allowed)
            if bad:
                raise ValueError(f"unknown field(s) in [{section}]: {', '.join(bad)}")
        if section != "experiment_plant":
            for k, v in body.items():
                _check_toml(section, k, v, path)
        if section == "experiment_plant":
            kw["experiment_plant"] = dict(body)
        elif section == "plant":
            kw["plant"] = {k: float(v) if isinstance(v, int) else v for k, v in body.items()}
        elif section == "model":
            missing = [k for k in ("gain", "time_constant", "delay") if k not in body]
            if missing:
                raise ValueError(f"{path}: [model] must give gain, time_constant and delay; "
                                 f"missing: {', '.join(missing)}")
            kw["model"] = dict(body)
        elif section == "identification":
            kw.update({f"identification_{k}": v for k, v in body.items()})
        else:
            for k, v in body.items():
                if k == "quick":
                    quick = bool(v)
                elif k in ("steps", "experiments", "coincidence", "cutoff_sensitivity"):
                    kw[k] = tuple(v)
                else:
                    kw[k] = v
    try:
        cfg = replace(base or ExperimentConfig(), **kw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return cfg, quick
