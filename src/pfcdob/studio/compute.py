"""What the studio computes: a design's experiments, its population, its exports.

:class:`Studio` holds the defaults (the model, the design, the experiment
settings of :class:`pfcdob.paper.config.ExperimentConfig`) and caches what does
not depend on the design (the plants, the PI runs, the plants' frequency
responses). Every request body is checked by :meth:`Studio.parse`; a bad one
raises :class:`StudioError` with a one-line reason (the server's 400).

The runs: PFC and PFC+DOB on the batch engine (the same numbers as
:func:`pfcdob.simulate`, to the last bit, on a virtual finger), PI by
``simulate``; on a model plant (an FOPDT with a mismatch) all three by
``simulate``. Metrics are those of ``metrics.json``: the steps'
:func:`pfcdob.metrics.step_metrics`, the sinusoid's
:func:`pfcdob.metrics.tracking_metrics` after its first period; ``input_std``
is the input's standard deviation over a step's last quarter (as tune's
verification).
"""

from __future__ import annotations

import dataclasses
import io
import math
import threading
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

from pfcdob import metrics as _metrics
from pfcdob.batch import run_batch
from pfcdob.loop import Step, simulate
from pfcdob.models import FOPDT
from pfcdob.paper.config import ExperimentConfig
from pfcdob.paper.constants import STEP_EXPERIMENTS

__all__ = ["EXPERIMENTS", "Request", "Studio", "StudioError"]

EXPERIMENTS = (*STEP_EXPERIMENTS, "sinusoid")
DESIGN_KEYS = ("tclrt", "cutoff_hz", "dob", "u_min", "u_max")
MODEL_KEYS = ("gain", "time_constant", "delay")
MISMATCH_KEYS = ("gain_factor", "time_constant_factor", "delay_add")
BODY_KEYS = ("design", "model", "plant", "experiments")
#: the step metrics shown (metrics.json's names)
STEP_KEYS = ("settling_time", "settling_time_2pct", "overshoot_pct", "iae",
             "steady_state_error", "rise_time")
#: points per trace sent to the page (the metrics use every sample)
TRACE_POINTS = 600
#: frequencies of the |Q_d Delta| curve, Hz
Q_FREQS = np.geomspace(0.1, 240.0, 160)
#: operating forces of the |Q_d Delta| curve on a finger, N
Q_FORCES = (1.0, 2.0, 3.0)
MAX_POPULATION = 2000


class StudioError(ValueError):
    """A request the studio cannot serve; the message is one line for the page."""


@dataclass(frozen=True)
class Request:
    """A checked request: the design, the model, the plant and the experiments."""

    tclrt: float
    cutoff_hz: float
    dob: bool
    u_min: float
    u_max: float
    model: FOPDT
    plant: str | tuple[float, float, float]
    experiments: tuple[str, ...]

    def plant_key(self) -> Any:
        return self.plant


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise StudioError(f"{where} must be a finite number, got {_short(v)}")
    try:
        x = float(v)
    except OverflowError:  # an int beyond any float
        x = math.inf
    if not math.isfinite(x):
        raise StudioError(f"{where} must be a finite number, got {_short(v)}")
    return x


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _table(where: str, v: Any, keys: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise StudioError(f"{where} must be an object with keys {', '.join(keys)}")
    unknown = sorted(set(v) - set(keys))
    if unknown:
        raise StudioError(f"{where}: unknown key {unknown[0]!r} (expected {', '.join(keys)})")
    return v


class Studio:
    """The studio's state: defaults and caches (see the module docstring).

    Parameters
    ----------
    model : FOPDT
        The default design model.
    cfg : ExperimentConfig, optional
        Experiment settings and the default T_CLRT and cutoff (default: the
        reproduction's).
    dob : bool
        Whether the default design uses the DOB.
    u_min, u_max : float, optional
        Default input limits (default: the virtual finger's).
    source : str
        Where the model came from (shown on the page).
    """

    def __init__(self, model: FOPDT, cfg: ExperimentConfig | None = None, *, dob: bool = True,
                 u_min: float | None = None, u_max: float | None = None,
                 source: str = "") -> None:
        self.cfg = cfg or ExperimentConfig()
        self.model = model
        self.source = source
        nominal = self.cfg.make_plant()
        self.u_min = nominal.u_min if u_min is None else float(u_min)
        self.u_max = nominal.u_max if u_max is None else float(u_max)
        self.dob = bool(dob)
        self._fingers: dict[str, Any] = {}
        self._pid: dict[Any, Any] = {}
        self._response: dict[Any, list[np.ndarray]] = {}
        self._qd: dict[Any, dict[str, Any]] = {}
        #: the plants and caches are shared: one computation at a time (two tabs, scripts)
        self.lock = threading.Lock()

    def warm_up(self) -> None:
        """Compute the default design once: the kernels compiled or loaded, the plants'
        responses cached, so that the page's first update is as fast as the others."""
        d = self.defaults()
        self.simulate({"design": d["design"]})

    # -- the defaults and the checks --------------------------------------------------

    def defaults(self) -> dict[str, Any]:
        """What the page starts from (design, model, plant, experiments, limits of inputs)."""
        from pfcdob.dob import PAPER_CUTOFF_HZ

        c = self.cfg
        return {"design": {"tclrt": c.tclrt, "cutoff_hz": c.cutoff_hz, "dob": self.dob,
                           "u_min": self.u_min, "u_max": self.u_max},
                "model": self.model.to_dict() | {"source": self.source},
                "plant": "experiment", "experiments": list(EXPERIMENTS),
                "paper_cutoff_hz": PAPER_CUTOFF_HZ, "nyquist_hz": 0.5 / c.ts, "ts": c.ts,
                "steps": list(c.steps),
                "sinusoid": {"offset": c.sinusoid_offset, "amplitude": c.sinusoid_amplitude,
                             "frequency": c.sinusoid_frequency}}

    def parse(self, body: Any) -> Request:
        """Check a request body (``POST /api/simulate``'s layout); raise StudioError."""
        body = _table("the request", body, BODY_KEYS)
        if "design" not in body:
            raise StudioError("the request needs a 'design' object")
        d = _table("design", body["design"], DESIGN_KEYS)
        tclrt = _number("design.tclrt", d.get("tclrt", self.cfg.tclrt))
        cutoff = _number("design.cutoff_hz", d.get("cutoff_hz", self.cfg.cutoff_hz))
        u_min = _number("design.u_min", d.get("u_min", self.u_min))
        u_max = _number("design.u_max", d.get("u_max", self.u_max))
        dob = d.get("dob", self.dob)
        if not isinstance(dob, bool):
            raise StudioError(f"design.dob must be true or false, got {dob!r}")
        nyq = 0.5 / self.cfg.ts
        if tclrt <= 0:
            raise StudioError(f"design.tclrt must be > 0 s, got {tclrt!r}")
        if not 0 < cutoff < nyq:
            raise StudioError(f"design.cutoff_hz must be > 0 and below Nyquist ({nyq:g} Hz), "
                              f"got {cutoff!r}")
        if not u_min < u_max:
            raise StudioError(f"design.u_min ({u_min!r}) must be below design.u_max "
                              f"({u_max!r})")
        req = Request(tclrt, cutoff, dob, u_min, u_max, self._model(body.get("model")),
                      self._plant(body.get("plant", "experiment")),
                      self._experiments(body.get("experiments", list(EXPERIMENTS))))
        try:  # the dead times in whole samples, within the delay line's limit
            req.model.rounded(self.cfg.ts)
            if not isinstance(req.plant, str):
                self.plant_model(req).rounded(self.cfg.ts)
        except ValueError as exc:
            raise StudioError(f"model: {exc}") from None
        return req

    def _model(self, m: Any) -> FOPDT:
        if m is None:
            return self.model
        m = _table("model", m, MODEL_KEYS)
        base = self.model.to_dict()
        vals = {k: _number(f"model.{k}", m.get(k, base[k])) for k in MODEL_KEYS}
        try:
            return FOPDT(**vals)
        except ValueError as exc:
            raise StudioError(f"model: {exc}") from None

    def _plant(self, p: Any) -> str | tuple[float, float, float]:
        if p in ("nominal", "experiment"):
            return p
        if isinstance(p, str):
            raise StudioError(f"plant must be 'nominal', 'experiment' or an object with "
                              f"{', '.join(MISMATCH_KEYS)}, got {p!r}")
        p = _table("plant", p, MISMATCH_KEYS)
        gf = _number("plant.gain_factor", p.get("gain_factor", 1.0))
        tf = _number("plant.time_constant_factor", p.get("time_constant_factor", 1.0))
        da = _number("plant.delay_add", p.get("delay_add", 0.0))
        if gf <= 0 or tf <= 0:
            raise StudioError("plant.gain_factor and plant.time_constant_factor must be > 0")
        return (gf, tf, da)

    def _experiments(self, e: Any) -> tuple[str, ...]:
        if not isinstance(e, list) or not e:
            raise StudioError(f"experiments must be a non-empty list of {', '.join(EXPERIMENTS)}")
        for x in e:
            if x not in EXPERIMENTS:
                raise StudioError(f"experiments: unknown experiment {x!r} (expected "
                                  f"{', '.join(EXPERIMENTS)})")
        return tuple(dict.fromkeys(e))

    # -- the plants and controllers ---------------------------------------------------

    def finger(self, which: str) -> Any:
        """The nominal finger or the experiment plant (cached)."""
        if which not in self._fingers:
            cfg = self.cfg
            self._fingers[which] = (cfg.make_plant() if which == "nominal"
                                    else cfg.make_experiment_plant())
        return self._fingers[which]

    def plant_model(self, req: Request) -> FOPDT:
        """The model plant of a mismatch: the design model with the factors applied."""
        gf, tf, da = req.plant  # type: ignore[misc]
        m = req.model
        try:
            return FOPDT(m.gain * gf, m.time_constant * tf, m.delay + da)
        except ValueError as exc:
            raise StudioError(f"plant: {exc}") from None

    def controllers(self, req: Request) -> dict[str, Any]:
        """PFC, PFC+DOB (the request's design) and the PI baseline (SIMC on the model)."""
        from pfcdob.baselines import PIDController
        from pfcdob.pfc_dob import PFCDOB

        cfg = self.cfg
        m = req.model.rounded(cfg.ts)
        kw = dict(u_min=req.u_min, u_max=req.u_max, n_basis=cfg.n_basis,
                  coincidence=None if cfg.coincidence is None else list(cfg.coincidence))
        try:
            return {"pfc": PFCDOB(m, cfg.ts, req.tclrt, dob=False, **kw),
                    "pfc_dob": PFCDOB(m, cfg.ts, req.tclrt, dob=True,
                                      cutoff_hz=req.cutoff_hz, **kw),
                    "pid": PIDController.from_fopdt(m, cfg.ts, u_min=req.u_min,
                                                    u_max=req.u_max)}
        except ValueError as exc:
            raise StudioError(f"design: {exc}") from None

    def plan(self, exp: str) -> tuple[Any, float, bool]:
        """``(reference, duration, preview)`` of an experiment (the reproduction's)."""
        cfg = self.cfg
        if exp == "sinusoid":
            return (cfg.sinusoid(), cfg.sinusoid_periods / cfg.sinusoid_frequency,
                    cfg.preview_for(exp))
        i = STEP_EXPERIMENTS.index(exp)
        return Step(cfg.steps[i]), cfg.step_duration, cfg.preview_for(exp)

    # -- the computations ------------------------------------------------------------

    def runs(self, req: Request) -> dict[str, dict[str, dict[str, np.ndarray]]]:
        """``runs[experiment][controller] = {"t", "r", "y", "u", "d_hat"}``."""
        ctls = self.controllers(req)
        out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
        for exp in req.experiments:
            ref, duration, preview = self.plan(exp)
            if isinstance(req.plant, str):
                out[exp] = self._finger_runs(req, exp, ctls, ref, duration, preview)
            else:
                from pfcdob.plants import LTIPlant

                plant = LTIPlant(self.plant_model(req), self.cfg.ts)
                out[exp] = {name: _trace(simulate(c, plant, ref, duration,
                                                  preview=preview and name != "pid"))
                            for name, c in ctls.items()}
        return out

    def _finger_runs(self, req: Request, exp: str, ctls: dict[str, Any], ref: Any,
                     duration: float, preview: bool) -> dict[str, dict[str, np.ndarray]]:
        finger = self.finger(req.plant)  # type: ignore[arg-type]
        b = run_batch([ctls["pfc"], ctls["pfc_dob"]], finger, ref, duration, record=True,
                      parallel=False, preview=preview)
        n = b.n_steps
        t = np.arange(n) * self.cfg.ts
        from pfcdob.loop import reference_signal

        r = reference_signal(ref, n, self.cfg.ts)
        res = {name: {"t": t, "r": r, "y": b.y[i], "u": b.u[i], "d_hat": b.d_hat[i]}
               for i, name in enumerate(("pfc", "pfc_dob"))}
        key = (exp, req.plant, req.model, req.u_min, req.u_max)
        if key not in self._pid:
            if len(self._pid) >= 64:
                self._pid.clear()
            self._pid[key] = _trace(simulate(ctls["pid"], finger, ref, duration))
        res["pid"] = self._pid[key]
        return res

    def metrics(self, runs: dict[str, dict[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
        """metrics.json's numbers of each run (see the module docstring)."""
        out: dict[str, Any] = {}
        skip = 1.0 / self.cfg.sinusoid_frequency
        for exp, per in runs.items():
            out[exp] = {}
            for name, tr in per.items():
                t, r, y, u = tr["t"], tr["r"], tr["y"], tr["u"]
                if exp == "sinusoid":
                    m = _metrics.tracking_metrics(t, r, y, skip=skip)
                else:
                    sm = _metrics.step_metrics(t, r, y)
                    m = {k: sm[k] for k in STEP_KEYS}
                    m["input_std"] = float(np.std(u[len(u) - len(u) // 4:]))
                out[exp][name] = {k: _finite(v) for k, v in m.items()}
        return out

    def q_delta(self, req: Request) -> dict[str, Any]:
        """|Q_d Delta| of the request's design on its plant (per force on a finger)."""
        key = (req.plant_key(), req.model, req.cutoff_hz)
        if key not in self._qd:
            if len(self._qd) > 64:
                self._qd.clear()
            self._qd[key] = self._q_delta(req)
        return self._qd[key]

    def _q_delta(self, req: Request) -> dict[str, Any]:
        from pfcdob.robustness import discrete_response, q_delta

        ts = self.cfg.ts
        model = req.model.rounded(ts)
        if req.plant_key() not in self._response:
            if len(self._response) >= 64:
                self._response.clear()
            if isinstance(req.plant, str):
                f = self.finger(req.plant)
                lins = [f.linearize(force) for force in Q_FORCES]
            else:
                lins = [self.plant_model(req)]
            self._response[req.plant_key()] = [
                discrete_response(p.rounded(ts), ts, Q_FREQS) for p in lins]
        labels = ([f"{f:g} N" for f in Q_FORCES] if isinstance(req.plant, str)
                  else ["model plant"])
        meas = self._response[req.plant_key()]
        n = len(Q_FREQS)  # every curve in one call: the model's response is computed once
        qd = q_delta(np.concatenate(meas), model, ts, np.tile(Q_FREQS, len(meas)),
                     req.cutoff_hz)
        curves = {lab: qd[i * n:(i + 1) * n].tolist() for i, lab in enumerate(labels)}
        worst = max(curves, key=lambda lab: max(curves[lab]))
        plant = (f"the {req.plant} finger's small-signal model" if isinstance(req.plant, str)
                 else "the model plant (your model with the mismatch)")
        i = int(np.argmax(curves[worst]))
        # what the number is: which plant, at which force and frequency, for which cutoff
        return {"freq_hz": Q_FREQS.tolist(), "curves": curves,
                "peak": max(curves[worst]), "peak_curve": worst,
                "peak_hz": float(Q_FREQS[i]), "cutoff_hz": req.cutoff_hz,
                "describes": f"max |Q_d Δ| {max(curves[worst]):.2f} on {plant}"
                + (f" at {worst}" if isinstance(req.plant, str) else "")
                + f" ({float(Q_FREQS[i]):.3g} Hz), Q cutoff {req.cutoff_hz:.4g} Hz, against "
                "the design's model"}

    def simulate(self, body: Any) -> dict[str, Any]:
        """``POST /api/simulate``: metrics, traces (decimated) and |Q_d Delta|."""
        req = self.parse(body)
        with self.lock:
            return self._simulate(req)

    def _simulate(self, req: Request) -> dict[str, Any]:
        runs = self.runs(req)
        return {"metrics": self.metrics(runs), "traces": _traces(runs),
                "q_delta": self.q_delta(req),
                "request": {"design": {"tclrt": req.tclrt, "cutoff_hz": req.cutoff_hz,
                                       "dob": req.dob, "u_min": req.u_min,
                                       "u_max": req.u_max},
                            "model": req.model.to_dict(),
                            "plant": req.plant if isinstance(req.plant, str) else
                            dict(zip(MISMATCH_KEYS, req.plant, strict=True))}}

    def population(self, body: Any, n: int = 200, seed: int = 0) -> dict[str, Any]:
        """PFC and PFC+DOB on ``n`` fingers drawn about the request's finger.

        The 2 N step's settling time and the sinusoid's max error per finger
        (:func:`pfcdob.paper.variation.population`), as arrays and percentiles.
        """
        from pfcdob.paper import variation

        req = self.parse(body)
        if not isinstance(req.plant, str):
            raise StudioError("the population is drawn about a finger: choose the nominal "
                              "finger or the experiment plant")
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_POPULATION:
            raise StudioError(f"population size must be an integer in 1..{MAX_POPULATION}, "
                              f"got {n!r}")
        cfg = dataclasses.replace(self.cfg, tclrt=req.tclrt, cutoff_hz=req.cutoff_hz)
        with self.lock:
            params = self.finger(req.plant).params
            summary, table = variation.population(cfg, req.model.rounded(cfg.ts), params, n,
                                                  seed=seed)
        cols = ("pfc_settling_time", "pfc_dob_settling_time", "pfc_sinusoid_max_error",
                "pfc_dob_sinusoid_max_error")
        return {"n": n, "summary": _jsonable(summary),
                "fingers": {c: [_finite(v) for v in table[c]] for c in cols}}

    # -- the exports ------------------------------------------------------------------

    def design(self, body: Any) -> Any:
        """The request's :class:`pfcdob.modelio.Design`."""
        from pfcdob.modelio import Design

        req = self.parse(body)
        try:
            return Design(req.model, ts=self.cfg.ts, tclrt=req.tclrt, dob=req.dob,
                          cutoff_hz=req.cutoff_hz, u_min=req.u_min, u_max=req.u_max)
        except (TypeError, ValueError) as exc:
            raise StudioError(f"design: {exc}") from None

    def design_toml(self, body: Any) -> str:
        """The design file ``tune`` writes and ``run --design`` reads."""
        from pfcdob.modelio import dumps_design

        return dumps_design(self.design(body))

    def c_zip(self, body: Any, date: str | None = None) -> bytes:
        """The two files of ``pfcdob export-c --design design.toml`` as a zip."""
        from pfcdob.hw.c_export import FILES, render_c

        design = self.design(body)
        try:
            ex = render_c(design.controller(), date=date,
                          provenance={"design file": "design.toml",
                                      "model": design.describe().split(";")[0]})
        except ValueError as exc:
            raise StudioError(f"export: {exc}") from None
        buf = io.BytesIO()
        files = ex.files()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for name in FILES:
                z.writestr(name, files[name])
        return buf.getvalue()


def _trace(res: Any) -> dict[str, np.ndarray]:
    return {"t": res.t, "r": res.r, "y": res.y, "u": res.u, "d_hat": res.d_hat}


def _traces(runs: dict[str, dict[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
    """Every run's t, r and each controller's y, u, d^, decimated to TRACE_POINTS."""
    out: dict[str, Any] = {}
    for exp, per in runs.items():
        first = next(iter(per.values()))
        stride = max(1, math.ceil(len(first["t"]) / TRACE_POINTS))
        sl = slice(None, None, stride)
        out[exp] = {"t": _list(first["t"][sl]), "r": _list(first["r"][sl]), "stride": stride,
                    **{name: {k: _list(tr[k][sl]) for k in ("y", "u", "d_hat")}
                       for name, tr in per.items()}}
    return out


def _list(a: np.ndarray) -> list[float | None]:
    out = np.round(np.asarray(a, dtype=float), 6)
    bad = ~np.isfinite(out)
    if not bad.any():
        return out.tolist()
    return [None if b else v for v, b in zip(out.tolist(), bad.tolist(), strict=True)]


def _finite(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, float | np.floating):
        return _finite(v)
    if isinstance(v, np.integer):
        return int(v)
    return str(v)
