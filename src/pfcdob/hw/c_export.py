"""Export a designed PFC (+ DOB) as dependency-free C for a microcontroller.

:func:`export_c` writes ``pfcdob_ctl.h`` and ``pfcdob_ctl.c``: C99, no heap,
no library call at all in the step (no ``math.h``), one ``struct
pfcdob_state`` that the caller allocates, and the designed numbers as
constants under a provenance comment. The C API (other tools rely on these
names)::

    void   pfcdob_init(struct pfcdob_state *s);
    double pfcdob_step(struct pfcdob_state *s, double setpoint, double y);
    double pfcdob_step_preview(struct pfcdob_state *s, const double *preview, int n,
                               double y);
    void   pfcdob_reset(struct pfcdob_state *s);
    void   pfcdob_reset_at(struct pfcdob_state *s, double u0, double y0);

A controller scheduled over a model map (:class:`pfcdob.ModelMap`) carries
its table of designs as constants (``k_grid``, ``k_tab``: the coefficients
that vary over the operating force); each step interpolates them linearly at
the setpoint or the measurement, as :class:`pfcdob.PFCDOB` does, before the
same law runs; ``pfcdob_reset_at`` takes them at ``y0``.

``pfcdob_reset_at`` starts at a steady operating point (bumpless), as
:meth:`pfcdob.PFCDOB.reset` with ``u0`` and ``y0``: the observer at its steady
estimate ``y0/K - u0``, the model at rest with the input it would have seen,
the last command ``u0``. A non-finite ``u0`` or ``y0``, or ``u0`` beyond the
limits, resets to rest instead and sets ``fault = 1``.

With ``single_precision=True`` (``--float``) the same names take and return
``float`` and all arithmetic is single precision (for FPUs such as the
Cortex-M4F's).

The step is the per-sample law of :meth:`pfcdob.PFCDOB.step` (docs/embedded.md
lists it): the DOB estimate from u(k-1) and y(k), the PFC input from the
parallel model, the clip to the limits and the rate limit, the model fed the
clipped input plus the estimate. The terms that do not depend on the model
state are summed first, so that the chain state -> input -> state, which
sets the time per step, is a few operations long; a double export agrees with
``PFCDOB.step`` to rounding (the order of the sums differs, and the model
input ``B (u + d^)`` is evaluated as ``B d^ + B u``; over a 10 s loop on the
virtual finger the command differs by about 5e-14 of its range).

Fault handling: a non-finite setpoint or measurement (or a non-finite
preview entry that the law would use) makes the step return ``s->u``, the
last command it returned (0 after init or reset), set ``s->fault = 1`` and
change nothing else: the model, the histories and the outputs ``d_hat`` and
``prediction`` stay as they were, exactly as the Python controller, which
raises and leaves its state unchanged. ``fault`` stays 1 until
``pfcdob_init`` / ``pfcdob_reset`` (or the caller) clears it.

Every number comes from public attributes of the Python objects: the PFC's
``model`` (A, B, C, delay), ``gains`` (``vx``, ``k0``, ``error_gains``,
``prediction_error_gains``, ``setpoint_now_gain``, ``nu``, ``coincidence``),
limits and ``ts``; the DOB's ``model.tf_coefficients()``, ``q_coefficients``,
``delay_samples`` and ``relative_degree``, from which its filter follows as
:mod:`pfcdob.dob` derives it: the residual ``s(k) = D(z^-1) y(k) - N(z^-1)
u(k-d-r)`` filtered by ``Qn / (Qd N)``.

:class:`HostController` compiles an export on the host and drives it from
Python through ``ctypes`` with the controller protocol of
:func:`pfcdob.simulate` (``step``, ``reset``, ``d_hat``, ``prediction``), to
check it against :class:`pfcdob.PFCDOB` before flashing.
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CFLAGS",
    "FILES",
    "M4_FLAGS",
    "CExport",
    "HostController",
    "build_host_library",
    "export_c",
    "render_c",
    "target_size",
    "write_export",
]

#: the files :func:`export_c` writes
FILES = ("pfcdob_ctl.h", "pfcdob_ctl.c")

#: the host compiler flags the export is checked with (tests, HostController)
#: host and target flags. ``-ffp-contract=off``: no fused multiply-adds, so the same source
#: rounds the same on every IEEE machine (the Cortex-M4F under QEMU equals the host bit for
#: bit); ISO C mode (``-std=c99``) implies it in GCC, the flag says it for every compiler
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-ffp-contract=off")

#: arm-none-eabi-gcc flags for a Cortex-M4F (single-precision FPU, hard-float ABI)
M4_FLAGS = ("-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb")


@dataclass(frozen=True)
class _Law:
    """The numbers of the per-step law, read from the public attributes."""

    ts: float
    tclrt: float
    d: int
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    vx: np.ndarray
    k0: float
    eg: np.ndarray
    pe: np.ndarray
    cg0: float
    cg: np.ndarray
    cidx: tuple[int, ...]
    coincidence: tuple[int, ...]
    alpha: float
    n_basis: int
    error_degree: int
    u_min: float
    u_max: float
    rate_limit: float
    du: float
    preview_horizon: int
    # DOB (None without): D, N (z^-1 coefficients), filter numerator, denominator, u lag
    cutoff_hz: float | None
    dob: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int] | None
    # the coefficients scheduled over the operating force (None: a plain design)
    sched: _Schedule | None = None

    @property
    def order(self) -> int:
        return int(self.A.shape[0])

    @property
    def window(self) -> int:
        return len(self.eg)


#: the law's coefficients a schedule may vary (the DOB's last four: members of ``_Law.dob``)
_COEFS = ("A", "B", "C", "vx", "k0", "eg", "pe", "cg0", "cg", "D", "N", "fnum", "fden")
_DOB_COEFS = ("D", "N", "fnum", "fden")


@dataclass(frozen=True)
class _Schedule:
    """The coefficients that vary over a scheduled controller's table of designs.

    ``values[i]`` holds coefficient ``names[i]`` of every design, shape ``(G, *shape)``,
    at the forces ``grid`` (the table of :class:`pfcdob.PFCDOB`'s schedule).
    """

    grid: np.ndarray
    on_measurement: bool
    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    levels: tuple[float, ...]

    @property
    def width(self) -> int:
        """Reals per table row."""
        return int(sum(v[0].size for v in self.values))

    def table(self) -> np.ndarray:
        """The table, one row per design: the varying coefficients flattened in order."""
        return np.concatenate([v.reshape(len(self.grid), -1) for v in self.values], axis=1)


def _coef(law: _Law, name: str) -> np.ndarray:
    if name in _DOB_COEFS:
        assert law.dob is not None
        return np.atleast_1d(np.asarray(law.dob[_DOB_COEFS.index(name)], dtype=float))
    return np.atleast_1d(np.asarray(getattr(law, name), dtype=float))


def _scheduled_law(controller: Any) -> _Law:
    """The law of a controller scheduled over a model map: one design per table force."""
    grid = np.asarray(controller.schedule_forces, dtype=float)
    laws = [_law(controller.at(float(f))) for f in grid]
    base = laws[0]
    if base.order != 1 or base.window != 1:
        raise ValueError("a scheduled export needs a first-order design with error_degree 0")
    shape = ("d", "cidx", "u_min", "u_max", "du", "preview_horizon", "n_basis")
    for lw in laws[1:]:
        same = all(getattr(lw, k) == getattr(base, k) for k in shape)
        if (not same or (lw.dob is None) != (base.dob is None)
                or (lw.dob is not None and base.dob is not None and lw.dob[4] != base.dob[4])):
            raise ValueError("the scheduled designs differ in their structure (dead time, "
                             "coincidence points, limits): they cannot share one C law")
    names, values = [], []
    for name in _COEFS:
        if base.dob is None and name in _DOB_COEFS:
            continue
        v = np.stack([_coef(lw, name) for lw in laws])
        if v.shape[1:] != _coef(base, name).shape:
            raise ValueError(f"the scheduled designs' {name} differ in size")
        if not np.all(v == v[0]):
            names.append(name)
            values.append(v)
    if not names:
        return base
    sched = _Schedule(grid=grid, on_measurement=controller.schedule == "measurement",
                      names=tuple(names), values=tuple(values),
                      levels=tuple(float(f) for f in controller.model_map.forces))
    return replace(base, sched=sched)


def _law(controller: Any) -> _Law:
    from pfcdob.modelio import Design
    from pfcdob.pfc import PFC
    from pfcdob.pfc_dob import PFCDOB

    if isinstance(controller, Design):
        controller = controller.controller()
    if isinstance(controller, PFCDOB):
        if controller.model_map is not None:
            return _scheduled_law(controller)
        pfc, dob, cutoff = controller.pfc, controller.dob, controller.cutoff_hz
    elif isinstance(controller, PFC):
        pfc, dob, cutoff = controller, None, None
    else:
        raise TypeError(
            "controller must be a pfcdob.PFCDOB, a pfcdob.PFC or a pfcdob.modelio.Design, "
            f"got {type(controller).__name__}"
        )
    g = pfc.gains
    dm = pfc.model
    d = int(dm.delay)
    dob_law = None
    if dob is not None:
        num, den = dob.model.tf_coefficients()
        qnum, qden = (np.atleast_1d(np.asarray(v, dtype=float)) for v in dob.q_coefficients)
        if len(qnum) != 2 or len(qden) != 3:
            raise ValueError("unexpected ZOH discretisation of the Q filter (need 2nd order)")
        qnum, qden = qnum / qden[0], qden / qden[0]
        # filter Qn / (Qd N), normalised to a leading denominator coefficient of 1
        fden = np.convolve(qden, num)
        lag = int(dob.delay_samples) + int(dob.relative_degree) - 1
        dob_law = (np.asarray(den, dtype=float), np.asarray(num, dtype=float),
                   qnum / fden[0], fden[1:] / fden[0], lag)
    rate = float(pfc.rate_limit)
    law = _Law(
        ts=float(pfc.ts), tclrt=float(pfc.tclrt), d=d,
        A=np.asarray(dm.A, dtype=float), B=np.asarray(dm.B, dtype=float).reshape(-1),
        C=np.asarray(dm.C, dtype=float).reshape(-1), vx=np.asarray(g.vx, dtype=float),
        k0=float(g.k0), eg=np.atleast_1d(np.asarray(g.error_gains, dtype=float)),
        pe=np.atleast_1d(np.asarray(g.prediction_error_gains, dtype=float)),
        cg0=float(g.setpoint_now_gain), cg=np.asarray(g.nu, dtype=float),
        cidx=tuple(d + int(h) for h in g.coincidence), coincidence=tuple(g.coincidence),
        alpha=float(g.alpha), n_basis=int(g.n_basis), error_degree=int(pfc.error_degree),
        u_min=float(pfc.u_min), u_max=float(pfc.u_max), rate_limit=rate,
        du=rate * float(pfc.ts), preview_horizon=int(pfc.preview_horizon),
        cutoff_hz=None if dob is None else float(cutoff), dob=dob_law,
    )
    if law.pe.shape != law.eg.shape:
        raise ValueError("error and prediction-error gains must have the same length")
    for name in ("A", "B", "C", "vx", "eg", "pe", "cg"):
        if not np.all(np.isfinite(getattr(law, name))):
            raise ValueError(f"the design has non-finite {name}; it cannot be exported")
    return law


# ---------------------------------------------------------------------------
# C text
# ---------------------------------------------------------------------------
def _lit(v: float, single: bool) -> str:
    """A C literal that parses to exactly ``v`` (rounded to float first when ``single``)."""
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"cannot write the non-finite constant {v!r} to C")
    if single:
        big = float(np.finfo(np.float32).max)
        if abs(v) > big:
            raise ValueError(f"the constant {v!r} is beyond the float range (+-{big:.4g}): "
                             "export without --float, or in other units")
        if v != 0.0 and abs(v) < float(np.finfo(np.float32).smallest_subnormal):
            raise ValueError(f"the constant {v!r} underflows to 0 in float: export without "
                             "--float, or in other units")
    text = str(np.float32(v)) if single else repr(v)
    if not any(c in text for c in ".e"):
        text += ".0"
    return text + ("f" if single else "")


def _vec(values: Sequence[float], single: bool) -> str:
    return "{" + ", ".join(_lit(v, single) for v in values) + "}"


def _comment(text: str) -> str:
    return " ".join(str(text).replace("*/", "* /").split())


@dataclass(frozen=True)
class CExport:
    """The generated sources and what they contain.

    Attributes
    ----------
    header, source : str
        The text of ``pfcdob_ctl.h`` and ``pfcdob_ctl.c``.
    single_precision : bool
        ``float`` (True) or ``double``.
    flops : int
        Floating-point additions, subtractions and multiplications of one
        step with a held setpoint (including the two finiteness tests;
        comparisons not counted).
    state_reals, state_ints : int
        Members of ``struct pfcdob_state``: reals and ints (its size before
        padding).
    table_reals : int
        Constants of a scheduled controller's table (its forces and the
        varying coefficients of each design); 0 for a plain design.
    """

    header: str
    source: str
    single_precision: bool
    flops: int
    state_reals: int
    state_ints: int
    table_reals: int = 0

    def files(self) -> dict[str, str]:
        """``{file name: text}`` for :data:`FILES`."""
        return dict(zip(FILES, (self.header, self.source), strict=True))


def _flops(law: _Law) -> int:
    n, w = law.order, law.window
    f = 2 + 1  # finiteness tests, k0 * setpoint
    if law.dob is not None:
        D, N, _, fden, _ = law.dob
        f += (2 * len(D) - 1 + 2 * len(N)) + (3 + 2 * len(fden))  # residual, filter
        f += 1 + 2 * law.order  # u_pfc - d^, B d^ into the model
    f += 2 * (2 * n - 1) + 1 + 2 + 1 + 4 * (w - 1) + 1 + 1  # ym, acc, e, eg0 e, pe, hist, ...
    if math.isfinite(law.du):
        f += 2
    f += n * (1 + 2 * n) + (2 * n - 1)  # model update and its output
    if law.sched is not None:
        f += 3 + 3 * law.sched.width  # the interpolation weight, each coefficient
    return f


def render_c(
    controller: Any,
    *,
    single_precision: bool = False,
    provenance: Mapping[str, str] | None = None,
    date: str | None = None,
) -> CExport:
    """Generate the C sources of a designed controller (nothing is written).

    Parameters
    ----------
    controller : PFCDOB, PFC or pfcdob.modelio.Design
        The designed controller (a ``Design`` is built first). A ``PFC``, or a
        ``PFCDOB`` with ``dob=False``, gives plain PFC. A ``PFCDOB`` scheduled
        over a :class:`pfcdob.ModelMap` gives its table of designs
        (``schedule_forces``) and the linear interpolation between them, as
        the Python controller does (no libm: a search and ``a + w (b - a)``).
    single_precision : bool
        Generate ``float`` code (default ``double``).
    provenance : mapping of str to str, optional
        Extra ``key: value`` lines for the provenance comment (e.g. the model
        file). A ``Design`` adds its model line itself.
    date : str, optional
        Date in the provenance comment (default: today, ISO format).

    Returns
    -------
    CExport

    Raises
    ------
    TypeError
        For another controller type.
    ValueError
        For a design that cannot be written (non-finite gains).

    Examples
    --------
    >>> import pfcdob
    >>> ctl = pfcdob.PFCDOB(pfcdob.FOPDT(38.0, 0.42, 0.044), ts=0.002, tclrt=0.1)
    >>> ex = render_c(ctl, date="2026-01-01")
    >>> "double pfcdob_step(struct pfcdob_state *s, double setpoint, double y);" in ex.header
    True
    """
    from pfcdob.modelio import Design

    law = _law(controller)
    g = _Gen(law, bool(single_precision))
    info: dict[str, str] = {}
    if isinstance(controller, Design):
        info["model"] = controller.describe().split(";")[0]
    info.update({str(k): str(v) for k, v in (provenance or {}).items()})
    prov_block = _provenance_block(g, info, date)
    state_lines, n_reals, n_ints = _state_members(g)
    header = _render_header(g, prov_block, state_lines)
    source = "".join((_render_source_top(g, prov_block), _render_core(g),
                      _render_entry_points(g)))
    table = 0 if law.sched is None else len(law.sched.grid) * (1 + law.sched.width)
    return CExport(header=header, source=source, single_precision=g.single, flops=_flops(law),
                   state_reals=n_reals, state_ints=n_ints, table_reals=table)


@dataclass(frozen=True)
class _Gen:
    """What the pieces of the C text share: the law and the precision."""

    law: _Law
    single: bool

    @property
    def real(self) -> str:
        """The C type of the reals."""
        return "float" if self.single else "double"

    @property
    def zero(self) -> str:
        return self.lit(0.0)

    @property
    def has_dob(self) -> bool:
        return self.law.dob is not None

    @property
    def has_rate(self) -> bool:
        return math.isfinite(self.law.du)

    @property
    def has_min(self) -> bool:
        return math.isfinite(self.law.u_min)

    @property
    def has_max(self) -> bool:
        return math.isfinite(self.law.u_max)

    @property
    def has_lo(self) -> bool:
        """The clip has a lower bound (the limit or the rate limit)."""
        return self.has_rate or self.has_min

    @property
    def has_hi(self) -> bool:
        return self.has_rate or self.has_max

    @property
    def dob(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """The DOB's numbers (only with a DOB)."""
        assert self.law.dob is not None
        return self.law.dob

    @property
    def sched(self) -> _Schedule | None:
        """The schedule of a controller scheduled over a model map (None: plain)."""
        return self.law.sched

    @property
    def varying(self) -> tuple[str, ...]:
        """The coefficients interpolated each step (members of ``struct pfcdob_coef``)."""
        return () if self.law.sched is None else self.law.sched.names

    @property
    def derived(self) -> tuple[str, ...]:
        """The rest-state constants that follow the varying coefficients (``reset_at``)."""
        v = set(self.varying)
        out = []
        if v & {"A", "B"}:
            out.append("xss")
        if self.has_dob:
            out += [name for name, deps in (("Dsum", {"D"}), ("Nsum", {"N"}),
                                            ("Fdc", {"fnum", "fden"})) if v & deps]
        return tuple(out)

    def coefs(self, text: str) -> str:
        """``text`` with the varying coefficients ``k_X`` read from the interpolated ``p->X``."""
        if not self.varying:
            return text
        return re.sub(r"\bk_(" + "|".join(self.varying) + r")\b", r"p->\1", text)

    def lit(self, v: float) -> str:
        return _lit(v, self.single)

    def vec(self, v: Sequence[float]) -> str:
        return _vec(v, self.single)


def _provenance_block(g: _Gen, info: Mapping[str, str], date: str | None) -> str:
    """The provenance comment shared by both files (lines starting `` * ``)."""
    from pfcdob import __version__

    law = g.law
    lim = []
    lim.append(f"u >= {law.u_min!r}" if g.has_min else "no lower limit")
    lim.append(f"u <= {law.u_max!r}" if g.has_max else "no upper limit")
    lim.append(f"rate limit {law.rate_limit!r} units/s ({law.du!r} per sample)" if g.has_rate
               else "no rate limit")
    prov = [
        f"generated by pfcdob {__version__} (pfcdob.hw.c_export) on "
        f"{date or datetime.date.today().isoformat()}; regenerate rather than edit",
        "",
        *(f"{k}: {_comment(v)}" for k, v in info.items()),
        f"discrete model: order {law.order}, ZOH at Ts, dead time d = {law.d} samples",
        f"Ts: {law.ts!r} s",
        f"T_CLRT: {law.tclrt!r} s (alpha = {law.alpha!r})",
        f"coincidence points: {', '.join(map(str, law.coincidence))} samples; basis functions: "
        f"{law.n_basis}; model-error degree: {law.error_degree}",
        ("DOB: Q cutoff " + f"{law.cutoff_hz!r} Hz (2nd-order Butterworth, ZOH)") if g.has_dob
        else "DOB: none (plain PFC)",
        "limits: " + ", ".join(lim),
        f"precision: {g.real}",
    ]
    if g.sched is not None:
        sc = g.sched
        prov.insert(-2, f"scheduled on the {'measurement' if sc.on_measurement else 'setpoint'}"
                    f" over a model map of {len(sc.levels)} levels ("
                    + ", ".join(f"{f:.6g}" for f in sc.levels) + f" N): {len(sc.grid)} designs, "
                    f"{', '.join(sc.names)} interpolated linearly between them")
    return "\n".join((" * " + line).rstrip() for line in prov)


def _state_members(g: _Gen) -> tuple[list[str], int, int]:
    """The lines of ``struct pfcdob_state`` and its numbers of reals and ints."""
    R, n, d, W = g.real, g.law.order, g.law.d, g.law.window

    def field(decl: str, comment: str) -> str:
        return f"    {decl + ';':<20s} /* {comment} */"

    lines = [
        field(f"{R} u", "plant input returned by the last good step (0 at rest)"),
        field(f"{R} d_hat", "DOB estimate d^(k) of the last good step (0 without DOB)"),
        field(f"{R} prediction", "yp^(k+d), the Smith-type prediction of the last good step"),
        field("int fault", "1 after a non-finite input; cleared by init, reset or you"),
        "    /* internal state: do not write */",
        field(f"{R} x[{n}]", "parallel model state x(k)"),
        field(f"{R} ym[{d + 1}]", "ring of model outputs yM(k-d) .. yM(k)"),
        field("int iym", "index of yM(k) in ym"),
    ]
    n_reals, n_ints = 3 + n + d + 1, 2
    if W > 1:
        lines += [field(f"{R} eh[{W}]", "ring of past model errors e(k-1), ..."),
                  field("int ie", "index of e(k-1) in eh")]
        n_reals += W
        n_ints += 1
    if g.has_dob:
        D, N, _, fden, lag = g.dob
        nu = lag + len(N)
        lines += [
            field(f"{R} yh[{len(D)}]", "DOB: y(k), y(k-1), ..."),
            field(f"{R} uh[{nu}]", "DOB: ring of applied inputs u(k-1), u(k-2), ..."),
            field("int iu", "DOB: index of u(k-1) in uh"),
            field(f"{R} s1", "DOB: residual s(k-1)"),
            field(f"{R} dh[{len(fden)}]", "DOB: d^(k-1), d^(k-2), ..."),
        ]
        n_reals += len(D) + nu + 1 + len(fden)
        n_ints += 1
    return lines, n_reals, n_ints


def _limit_macros(g: _Gen) -> str:
    """The ``#define`` lines of the limits there are (each ending in a newline)."""
    law, lit = g.law, g.lit
    macros = []
    if g.has_min:
        macros.append(f"#define PFCDOB_U_MIN ({lit(law.u_min)})  /* lowest plant input */")
    if g.has_max:
        macros.append(f"#define PFCDOB_U_MAX ({lit(law.u_max)})  /* highest plant input */")
    if g.has_rate:
        macros.append(f"#define PFCDOB_RATE_LIMIT ({lit(law.rate_limit)})  "
                      "/* input units per s */")
    return "".join(m + "\n" for m in macros)


def _sched_macro(g: _Gen) -> str:
    """``PFCDOB_SCHEDULED`` (with a newline) for a scheduled controller, else nothing."""
    if g.sched is None:
        return ""
    on = "measurement y" if g.sched.on_measurement else "setpoint"
    return (f"#define PFCDOB_SCHEDULED 1  /* the coefficients follow the operating force "
            f"({on}) */\n")


def _hold_note(g: _Gen) -> str:
    """What the bumpless start promises of a scheduled controller between its designs."""
    if g.sched is None:
        return ""
    return ("\n * (between two designs of the table to about 1e-5 of u0: the interpolated "
            "coefficients\n * keep the rest only to second order in the table's step)")


def _render_header(g: _Gen, prov_block: str, state_lines: Sequence[str]) -> str:
    """``pfcdob_ctl.h``: the usage comment, the macros, the state and the prototypes."""
    R, law = g.real, g.law
    return f"""/*
 * pfcdob_ctl.h: PFC{'+DOB' if g.has_dob else ''} force controller, C99, no heap, no libm.
 *
{prov_block}
 *
 * Per sample k (every PFCDOB_TS s): read the measurement y(k), call
 * u = pfcdob_step(&s, setpoint, y), apply u until the next sample. u is the plant
 * input, already clipped to the limits; y and the setpoint are in the model's
 * output units. A non-finite setpoint or y returns the last command (s.u), sets
 * s.fault = 1 and changes nothing else (see docs/embedded.md).
 */
#ifndef PFCDOB_CTL_H
#define PFCDOB_CTL_H

#ifdef __cplusplus
extern "C" {{
#endif

typedef {R} pfcdob_real;

#define PFCDOB_TS ({g.lit(law.ts)})  /* sample time, s */
#define PFCDOB_SAMPLE_US {round(law.ts * 1e6)}L  /* sample time, us */
#define PFCDOB_DELAY {law.d}  /* model dead time, samples */
#define PFCDOB_ORDER {law.order}  /* model order */
#define PFCDOB_HAS_DOB {int(g.has_dob)}  /* 0: plain PFC */
#define PFCDOB_PREVIEW_LEN {law.preview_horizon}  /* preview entries the law uses at most */
{_sched_macro(g)}{_limit_macros(g)}
struct pfcdob_state {{
{chr(10).join(state_lines)}
}};

/* Zero the whole state (call once before the first step). */
void pfcdob_init(struct pfcdob_state *s);

/* One sample: measurement y(k) in, plant input u(k) out (clipped). The setpoint is
 * held constant over the prediction horizon. */
{R} pfcdob_step(struct pfcdob_state *s, {R} setpoint, {R} y);

/* As pfcdob_step with a known future setpoint: preview[i] is the setpoint at k+i,
 * i = 0 .. n-1 (n >= 1; held at preview[n-1] beyond; PFCDOB_PREVIEW_LEN entries
 * suffice). preview[0] is the setpoint now. */
{R} pfcdob_step_preview(struct pfcdob_state *s, const {R} *preview, int n, {R} y);

/* Return to rest (model and histories zero, last command 0, fault cleared). */
void pfcdob_reset(struct pfcdob_state *s);

/* Start at a steady operating point (bumpless): the plant held at input u0 with
 * measurement y0. pfcdob_step(&s, y0, y0) then returns u0{_hold_note(g)}. A non-finite u0
 * or y0, or u0 beyond the limits, resets to rest and sets s.fault = 1. */
void pfcdob_reset_at(struct pfcdob_state *s, {R} u0, {R} y0);

#ifdef __cplusplus
}}
#endif

#endif /* PFCDOB_CTL_H */
"""


def _constants(g: _Gen) -> list[str]:
    """The designed numbers as ``#define`` and ``static const`` lines."""
    R, law, lit, vec = g.real, g.law, g.lit, g.vec
    W = law.window
    A_rows = ", ".join(vec(row) for row in law.A)
    consts = [
        f"#define N_X {law.order}  /* model order */",
        f"#define N_YM {law.d + 1}  /* d + 1 */",
        f"#define N_H {len(law.cidx)}  /* coincidence points */",
        f"static const {R} k_A[N_X][N_X] = {{{A_rows}}};",
        f"static const {R} k_B[N_X] = {vec(law.B)};",
        f"static const {R} k_C[N_X] = {vec(law.C)};",
        f"static const {R} k_vx[N_X] = {vec(law.vx)};  /* gain on x(k) */",
        f"static const {R} k_k0 = {lit(law.k0)};  /* gain on the held setpoint */",
        f"static const {R} k_eg[{W}] = {vec(law.eg)};  /* gains on e(k), e(k-1), ... */",
        f"static const {R} k_pe[{W}] = {vec(law.pe)};  /* prediction: error at k+d */",
        f"static const {R} k_cg0 = {lit(law.cg0)};  /* preview: gain on c(k+d) */",
        f"static const {R} k_cg[N_H] = {vec(law.cg)};  /* preview: gains on c(k+d+h_j) */",
        f"static const int k_cidx[N_H] = {{{', '.join(map(str, law.cidx))}}};  /* d + h_j */",
    ]
    from pfcdob.pfc import steady_state

    xss = steady_state(law.A, law.B, 1.0)
    consts.append(f"static const {R} k_xss[N_X] = {vec(xss)};  /* rest state per unit input */")
    if W > 1:
        consts.insert(3, f"#define N_E {W}  /* model-error window */")
    if g.has_rate:
        consts.append(f"static const {R} k_du = {lit(law.du)};  /* rate limit per sample */")
    if g.has_dob:
        D, N, fnum, fden, lag = g.dob
        consts += [
            "/* DOB: residual s(k) = D(z^-1) y(k) - N(z^-1) u(k-d-r), d^ = Qn/(Qd N) s */",
            f"#define N_D {len(D)}",
            f"#define N_N {len(N)}",
            f"#define N_F {len(fden)}",
            f"#define U_LAG {lag}   /* d + r - 1: u(k-d-r) is U_LAG samples before u(k-1) */",
            f"#define N_U {lag + len(N)}",
            f"static const {R} k_D[N_D] = {vec(D)};",
            f"static const {R} k_N[N_N] = {vec(N)};",
            f"static const {R} k_fnum[2] = {vec(fnum)};",
            f"static const {R} k_fden[N_F] = {vec(fden)};",
            f"static const {R} k_Dsum = {lit(sum(D))};  /* D(1) */",
            f"static const {R} k_Nsum = {lit(sum(N))};  /* N(1) */",
            f"static const {R} k_Fdc = {lit(sum(fnum) / (1.0 + sum(fden)))};  "
            "/* Qn/(Qd N) at z = 1 */",
        ]
    if g.sched is not None:
        drop = set(g.varying) | set(g.derived)
        consts = [c for c in consts
                  if (m := re.match(r"static const \w+ k_(\w+)", c)) is None
                  or m.group(1) not in drop]
        consts.append(_schedule_block(g))
    return consts


def _schedule_block(g: _Gen) -> str:
    """The table of designs, ``struct pfcdob_coef`` and ``pfcdob_coef_at`` (interpolation)."""
    sc, R = g.sched, g.real
    assert sc is not None
    table = sc.table()
    rows = ",\n    ".join(g.vec(row) for row in table)
    members, assign, col = [], [], 0
    for name, v in zip(sc.names, sc.values, strict=True):
        shape = v.shape[1:]
        if name in ("k0", "cg0"):
            members.append(f"    {R} {name};")
            elems = [name]
        elif name == "A":
            members.append(f"    {R} A[{shape[0]}][{shape[1]}];")
            elems = [f"A[{i}][{j}]" for i in range(shape[0]) for j in range(shape[1])]
        else:
            members.append(f"    {R} {name}[{shape[0]}];")
            elems = [f"{name}[{i}]" for i in range(shape[0])]
        for e in elems:
            assign.append(f"    p->{e} = a[{col}] + w * (b[{col}] - a[{col}]);")
            col += 1
    on = "the measurement y(k)" if sc.on_measurement else "the setpoint"
    return f"""
/* -- the schedule: {len(sc.grid)} designs over the operating force ({on}) ----------- */
#define N_G {len(sc.grid)}  /* designs in the table */
#define N_COEF {table.shape[1]}  /* varying coefficients per design */
static const {R} k_grid[N_G] = {g.vec(sc.grid)};  /* their forces, increasing */
static const {R} k_tab[N_G][N_COEF] = {{
    {rows}}};

/* the coefficients at one operating force */
struct pfcdob_coef {{
{chr(10).join(members)}
}};

/* p = the table interpolated linearly at v (held at its ends): between the forces
 * grid[i] < v <= grid[i+1], w = (v - grid[i]) / (grid[i+1] - grid[i]) and each
 * coefficient a + w (b - a), a and b its values there */
static void pfcdob_coef_at(struct pfcdob_coef *p, {R} v)
{{
    const {R} *a = k_tab[0], *b = k_tab[0];
    {R} w = {g.zero};
    int lo = 0, hi = N_G - 1, mid;
    if (v >= k_grid[N_G - 1]) {{
        a = k_tab[N_G - 1];
        b = a;
    }} else if (v > k_grid[0]) {{
        while (hi - lo > 1) {{
            mid = (lo + hi) / 2;
            if (k_grid[mid] < v) lo = mid;
            else hi = mid;
        }}
        a = k_tab[lo];
        b = k_tab[hi];
        w = (v - k_grid[lo]) / (k_grid[hi] - k_grid[lo]);
    }}
{chr(10).join(assign)}
}}"""


def _render_source_top(g: _Gen, prov_block: str) -> str:
    """``pfcdob_ctl.c`` up to the step: comment, constants, the finiteness test."""
    return f"""/*
 * pfcdob_ctl.c: PFC{'+DOB' if g.has_dob else ''} force controller (see pfcdob_ctl.h).
 *
{prov_block}
 *
 * Compile as C99 or later, without -ffast-math (the finiteness test relies on
 * IEEE arithmetic). No heap, no library calls.
 */
#include "pfcdob_ctl.h"

/* -- designed constants ---------------------------------------------------------- */
{chr(10).join(_constants(g))}

/* x - x is 0 for finite x and NaN for NaN and +-inf (IEEE); no libm needed. */
static int is_finite_value({g.real} v)
{{
    return v - v == {g.zero};
}}

"""


#: step 1 of the core with a DOB: the estimate d^(k) from u(k-1) and y(k)
_DOB_BLOCK = """
    /* 1. disturbance observer: d^(k) from u(k-1) (= s->u) and y(k) */
    iu = s->iu + 1;
    if (iu == N_U) iu = 0;
    s->uh[iu] = s->u;
    s->iu = iu;
    for (i = N_D - 1; i > 0; --i) s->yh[i] = s->yh[i - 1];
    s->yh[0] = y;
    res = k_D[0] * s->yh[0];
    for (i = 1; i < N_D; ++i) res += k_D[i] * s->yh[i];
    for (i = 0; i < N_N; ++i) {
        j = iu - (U_LAG + i);
        if (j < 0) j += N_U;
        res -= k_N[i] * s->uh[j];
    }
    d_hat = k_fnum[0] * res + k_fnum[1] * s->s1;
    for (i = N_F - 1; i >= 0; --i) d_hat -= k_fden[i] * s->dh[i];  /* newest last */
    s->s1 = res;
    for (i = N_F - 1; i > 0; --i) s->dh[i] = s->dh[i - 1];
    s->dh[0] = d_hat;
"""

#: the past model errors' terms, with a model-error window over one sample
_ERR_HIST = """    j = s->ie;
    for (i = 1; i < N_E; ++i) {
        w += k_eg[i] * s->eh[j];
        pe += k_pe[i] * s->eh[j];
        if (--j < 0) j = N_E - 1;
    }
"""

#: e(k) into the ring of past model errors
_ERR_PUSH = """    j = s->ie + 1;
    if (j == N_E) j = 0;
    s->eh[j] = e;
    s->ie = j;
"""


def _clip_lines(g: _Gen) -> list[str]:
    """The C lines that clip ``u`` to the limits and the rate limit there are."""
    clip = []
    if g.has_rate:
        if g.has_min:
            clip += ["    lo = s->u - k_du;", "    if (PFCDOB_U_MIN > lo) lo = PFCDOB_U_MIN;"]
        else:
            clip += ["    lo = s->u - k_du;"]
        if g.has_max:
            clip += ["    hi = s->u + k_du;", "    if (PFCDOB_U_MAX < hi) hi = PFCDOB_U_MAX;"]
        else:
            clip += ["    hi = s->u + k_du;"]
    else:
        if g.has_min:
            clip.append("    lo = PFCDOB_U_MIN;")
        if g.has_max:
            clip.append("    hi = PFCDOB_U_MAX;")
    if g.has_lo and g.has_hi:
        clip += ["    if (u < lo) u = lo;", "    else if (u > hi) u = hi;"]
    elif g.has_lo:
        clip.append("    if (u < lo) u = lo;")
    elif g.has_hi:
        clip.append("    if (u > hi) u = hi;")
    return clip


def _core_declarations(g: _Gen) -> list[str]:
    """The local variables of ``pfcdob_core``."""
    R = g.real
    decl = [f"    {R} ym, w, e, pe, u, xn[N_X];"]
    if g.has_lo:
        decl.append(f"    {R} lo;")
    if g.has_hi:
        decl.append(f"    {R} hi;")
    decl.append("    int i, j;")
    if g.has_dob:
        decl += [f"    {R} res, d_hat;", "    int iu;"]
    return decl


def _render_core(g: _Gen) -> str:
    """``pfcdob_core``: one good sample (DOB, PFC, clip, model update)."""
    R, has_dob, W = g.real, g.has_dob, g.law.window
    if has_dob:
        model_input = "u + d^, as B d^ + B u (the\n     *    part that does not wait for u first)"
        dob_update = "        xn[i] += k_B[i] * d_hat;\n"
    else:
        model_input, dob_update = "u", ""
    coef = "const struct pfcdob_coef *p, " if g.sched is not None else ""
    return g.coefs(f"""/* One good sample, given the setpoint term of the law and y(k). */
static {R} pfcdob_core(struct pfcdob_state *s, {coef}{R} cterm, {R} y)
{{
{chr(10).join(_core_declarations(g))}
{"    (void)p;" + chr(10) if coef else ""}{_DOB_BLOCK if has_dob else ''}
    /* 2. PFC: u_pfc = eg . e + setpoint term + vx . x(k), e(k) = y(k) - yM(k-d); the
     *    terms that do not depend on x come first, to keep the chain x -> u -> x short */
    j = s->iym + 1;
    if (j == N_YM) j = 0;
    e = y - s->ym[j];
    w = k_eg[0] * e + cterm;
    pe = k_pe[0] * e;
{_ERR_HIST if W > 1 else ''}    ym = k_C[0] * s->x[0];
    for (i = 1; i < N_X; ++i) ym += k_C[i] * s->x[i];
    s->prediction = ym + pe;

    /* 3. plant input: u_pfc{' - d^' if has_dob else ''}, clipped (limits, rate limit) */
{'    w = w - d_hat;' + chr(10) if has_dob else ''}    u = k_vx[0] * s->x[0];
    for (i = 1; i < N_X; ++i) u += k_vx[i] * s->x[i];
    u = u + w;
{''.join(line + chr(10) for line in _clip_lines(g))}
    /* 4. advance the parallel model with the input it should see: {model_input} */
    for (i = 0; i < N_X; ++i) {{
        xn[i] = k_A[i][0] * s->x[0];
        for (j = 1; j < N_X; ++j) xn[i] += k_A[i][j] * s->x[j];
{dob_update}        xn[i] += k_B[i] * u;
    }}
    ym = k_C[0] * xn[0];
    s->x[0] = xn[0];
    for (i = 1; i < N_X; ++i) {{
        ym += k_C[i] * xn[i];
        s->x[i] = xn[i];
    }}
    j = s->iym + 1;
    if (j == N_YM) j = 0;
    s->ym[j] = ym;
    s->iym = j;
{_ERR_PUSH if W > 1 else ''}    s->u = u;
    s->d_hat = {'d_hat' if has_dob else g.zero};
    return u;
}}

""")


def _reset_lines(g: _Gen) -> list[str]:
    """The body of ``pfcdob_reset``: every state member to rest.

    The arrays are zeroed through a volatile pointer, so that no compiler turns the
    loops into a call to ``memset`` (gcc does at -O2): the export calls no library.
    """
    zero = g.zero

    def fill(arr: str, n: str) -> str:
        return f"    v = s->{arr};\n    for (i = 0; i < {n}; ++i) v[i] = {zero};"

    lines = [
        f"    s->u = {zero};", f"    s->d_hat = {zero};", f"    s->prediction = {zero};",
        "    s->fault = 0;", fill("x", "N_X"), fill("ym", "N_YM"), "    s->iym = 0;",
    ]
    if g.law.window > 1:
        lines += [fill("eh", "N_E"), "    s->ie = 0;"]
    if g.has_dob:
        lines += [fill("yh", "N_D"), fill("uh", "N_U"), "    s->iu = 0;",
                  f"    s->s1 = {zero};", fill("dh", "N_F")]
    return lines


def _render_entry_points(g: _Gen) -> str:
    """The public functions: the two steps (input checks), reset and init."""
    R = g.real
    decl, at, at_preview, p = "", "", "", ""
    if g.sched is not None:
        decl = "    struct pfcdob_coef cf;\n    const struct pfcdob_coef *p = &cf;\n"
        v = "y" if g.sched.on_measurement else "setpoint"
        at = f"    pfcdob_coef_at(&cf, {v});\n"
        at_preview = f"    pfcdob_coef_at(&cf, {'y' if v == 'y' else 'preview[0]'});\n"
        p = "p, "
    text = f"""{R} pfcdob_step(struct pfcdob_state *s, {R} setpoint, {R} y)
{{
{decl}    if (!(is_finite_value(setpoint) && is_finite_value(y))) {{
        s->fault = 1;
        return s->u;
    }}
{at}    return pfcdob_core(s, {p}k_k0 * setpoint, y);
}}

{R} pfcdob_step_preview(struct pfcdob_state *s, const {R} *preview, int n, {R} y)
{{
{decl}    {R} c, cterm;
    int j, last;
    if (preview == 0 || n < 1 || !(is_finite_value(preview[0]) && is_finite_value(y))) {{
        s->fault = 1;
        return s->u;
    }}
{at_preview}    last = n - 1;
    c = preview[PFCDOB_DELAY < last ? PFCDOB_DELAY : last];
    if (!is_finite_value(c)) {{
        s->fault = 1;
        return s->u;
    }}
    cterm = k_cg0 * c;
    for (j = 0; j < N_H; ++j) {{
        c = preview[k_cidx[j] < last ? k_cidx[j] : last];
        if (!is_finite_value(c)) {{
            s->fault = 1;
            return s->u;
        }}
        cterm += k_cg[j] * c;
    }}
    return pfcdob_core(s, {p}cterm, y);
}}

void pfcdob_reset(struct pfcdob_state *s)
{{
    volatile {R} *v;
    int i;
{chr(10).join(_reset_lines(g))}
}}

{_render_reset_at(g)}
void pfcdob_init(struct pfcdob_state *s)
{{
    pfcdob_reset(s);
}}
"""
    return g.coefs(text)


def _render_reset_at(g: _Gen) -> str:
    """``pfcdob_reset_at``: every state member at rest at (u0, y0)."""
    R = g.real
    checks = ["!(is_finite_value(u0) && is_finite_value(y0))"]
    if g.has_min:
        checks.append("u0 < PFCDOB_U_MIN")
    if g.has_max:
        checks.append("u0 > PFCDOB_U_MAX")
    dob = ""
    if g.has_dob:
        dob = """    res = k_Dsum * y0 - k_Nsum * u0;
    d = k_Fdc * res;
    for (i = 0; i < N_D; ++i) s->yh[i] = y0;
    for (i = 0; i < N_U; ++i) s->uh[i] = u0;
    s->s1 = res;
    for (i = 0; i < N_F; ++i) s->dh[i] = d;
"""
    err = ("    for (i = 0; i < N_E; ++i) s->eh[i] = y0 - ym;\n" if g.law.window > 1 else "")
    decl, at = "", ""
    if g.sched is not None:  # the coefficients at y0, the rest constants from them
        decl = "    struct pfcdob_coef cf;\n    const struct pfcdob_coef *p = &cf;\n"
        at = "    pfcdob_coef_at(&cf, y0);\n    (void)p;\n"
        one = g.lit(1.0)
        law = g.law
        for name in g.derived:
            if name == "xss":  # first order: B / (1 - A)
                decl += f"    {R} k_xss[1];\n"
                at += f"    k_xss[0] = k_B[0] / ({one} - k_A[0][0]);\n"
                continue
            decl += f"    {R} k_{name};\n"
            if name in ("Dsum", "Nsum"):
                arr, n = ("D", len(g.dob[0])) if name == "Dsum" else ("N", len(g.dob[1]))
                at += f"    k_{name} = {' + '.join(f'k_{arr}[{i}]' for i in range(n))};\n"
            else:
                num = " + ".join(f"k_fnum[{i}]" for i in range(len(g.dob[2])))
                den = " + ".join(f"k_fden[{i}]" for i in range(len(g.dob[3])))
                at += f"    k_Fdc = ({num}) / ({one} + {den});\n"
        assert law.order == 1
    return f"""void pfcdob_reset_at(struct pfcdob_state *s, {R} u0, {R} y0)
{{
{decl}    {R} d = {g.zero}, um, ym;
{f"    {R} res;" + chr(10) if g.has_dob else ""}    int i;
    pfcdob_reset(s);
    if ({" || ".join(checks)}) {{
        s->fault = 1;
        return;
    }}
{at}{dob}    um = u0 + d;
    ym = {g.zero};
    for (i = 0; i < N_X; ++i) {{
        s->x[i] = k_xss[i] * um;
        ym += k_C[i] * s->x[i];
    }}
    for (i = 0; i < N_YM; ++i) s->ym[i] = ym;
{err}    s->u = u0;
    s->d_hat = d;
    s->prediction = y0;
}}
"""


def export_c(
    controller: Any,
    out_dir: str | Path,
    *,
    single_precision: bool = False,
    provenance: Mapping[str, str] | None = None,
    date: str | None = None,
) -> list[Path]:
    """Write ``pfcdob_ctl.h`` and ``pfcdob_ctl.c`` for a designed controller into ``out_dir``.

    Parameters
    ----------
    controller : PFCDOB, PFC or pfcdob.modelio.Design
        See :func:`render_c`.
    out_dir : str or Path
        Output directory (created if missing, with its parents). Existing
        files of the same names are replaced.
    single_precision, provenance, date
        See :func:`render_c`.

    Returns
    -------
    list of Path
        The two files written.

    Raises
    ------
    ValueError
        If the design cannot be exported, or ``out_dir`` cannot be written
        (see :func:`write_export`).
    """
    ex = render_c(controller, single_precision=single_precision, provenance=provenance,
                  date=date)
    return write_export(ex, out_dir)


def write_export(export: Any, out_dir: str | Path) -> list[Path]:
    """Write the files of a :class:`CExport` (or a bank's) into ``out_dir``, all or nothing.

    The files are written to a temporary directory inside ``out_dir`` and
    moved in place; on failure nothing is left behind (a directory this call
    created is removed again) and ``ValueError`` names ``out_dir``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {str(out)!r} exists and is not a directory")
    created: list[Path] = []
    p = out
    while not p.exists() and p != p.parent:
        created.append(p)
        p = p.parent
    tmp: Path | None = None
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".pfcdob-export-", dir=out))
        files = export.files()
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        paths = []
        for name in files:
            os.replace(tmp / name, out / name)
            paths.append(out / name)
        tmp.rmdir()
    except OSError as exc:
        reason = exc.strerror or str(exc)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        for c in created:  # innermost first
            with contextlib.suppress(OSError):
                c.rmdir()
        raise ValueError(f"out_dir {str(out)!r} cannot be written: {reason}") from None
    return paths


# ---------------------------------------------------------------------------
# checking on the host
# ---------------------------------------------------------------------------
_HARNESS = r"""/* ctypes harness around one static controller state (pfcdob.hw.c_export) */
#include "pfcdob_ctl.h"

static struct pfcdob_state st;

int h_real_size(void) { return (int)sizeof(pfcdob_real); }
void h_init(void) { pfcdob_init(&st); }
void h_reset(void) { pfcdob_reset(&st); }
void h_reset_at(pfcdob_real u0, pfcdob_real y0) { pfcdob_reset_at(&st, u0, y0); }
pfcdob_real h_step(pfcdob_real sp, pfcdob_real y) { return pfcdob_step(&st, sp, y); }
pfcdob_real h_step_preview(const pfcdob_real *p, int n, pfcdob_real y)
{
    return pfcdob_step_preview(&st, p, n, y);
}
pfcdob_real h_u(void) { return st.u; }
pfcdob_real h_d_hat(void) { return st.d_hat; }
pfcdob_real h_prediction(void) { return st.prediction; }
int h_fault(void) { return st.fault; }
void h_clear_fault(void) { st.fault = 0; }
/* a tight loop: u[k] = pfcdob_step(sp[k], y[k]), k < n */
void h_run(long n, const pfcdob_real *sp, const pfcdob_real *y, pfcdob_real *u)
{
    long k;
    for (k = 0; k < n; ++k) u[k] = pfcdob_step(&st, sp[k], y[k]);
}
"""


def _which_cc(cc: str | None) -> str:
    name = cc or os.environ.get("CC") or "cc"
    path = shutil.which(name)
    if path is None:
        raise FileNotFoundError(f"C compiler {name!r} not found (set CC or pass cc=)")
    return path


def build_host_library(ctl_dir: str | Path, build_dir: str | Path | None = None, *,
                       cc: str | None = None, extra_flags: Sequence[str] = ()) -> Path:
    """Compile an export and a small ctypes harness into a shared library.

    Compiled with :data:`CFLAGS` (warnings are errors) plus ``-fPIC -shared``.

    Parameters
    ----------
    ctl_dir : str or Path
        Directory holding ``pfcdob_ctl.h`` and ``pfcdob_ctl.c``.
    build_dir : str or Path, optional
        Where to put the harness and the library (default ``ctl_dir``).
    cc : str, optional
        Compiler (default ``$CC`` or ``cc``).
    extra_flags : sequence of str
        Appended after :data:`CFLAGS` (e.g. ``("-O0",)`` or ``("-march=native",)``).

    Raises
    ------
    FileNotFoundError
        No compiler, or no export in ``ctl_dir``.
    RuntimeError
        The compiler failed (its output in the message).
    """
    ctl_dir = Path(ctl_dir)
    for name in FILES:
        if not (ctl_dir / name).is_file():
            raise FileNotFoundError(f"{ctl_dir / name}: no such file (run export_c first)")
    build = Path(build_dir) if build_dir is not None else ctl_dir
    build.mkdir(parents=True, exist_ok=True)
    harness = build / "pfcdob_harness.c"
    harness.write_text(_HARNESS, encoding="utf-8")
    lib = build / "libpfcdob_ctl.so"
    # -Bsymbolic: the harness calls pfcdob_step directly, not through the PLT, as firmware does
    bind = ["-Wl,-Bsymbolic"] if sys.platform.startswith("linux") else []
    cmd = [_which_cc(cc), *CFLAGS, *extra_flags, "-fPIC", "-shared", *bind, f"-I{ctl_dir}",
           str(harness), str(ctl_dir / "pfcdob_ctl.c"), "-o", str(lib)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stdout}{proc.stderr}")
    return lib


class HostController:
    """An exported controller compiled on the host, with the Python controller protocol.

    Parameters
    ----------
    library : str or Path
        A library from :func:`build_host_library`.
    ts, delay_samples, preview_horizon : optional
        Copied to attributes for :func:`pfcdob.simulate` (take them from the
        designed controller).

    Notes
    -----
    Unlike :meth:`pfcdob.PFCDOB.step`, :meth:`step` does not raise on a
    non-finite input: it returns what the C code returns (the held command)
    and :attr:`fault` becomes True. Each instance loads its own copy of the
    library (one static state per copy).
    """

    def __init__(self, library: str | Path, *, ts: float | None = None,
                 delay_samples: int = 0, preview_horizon: int = 1) -> None:
        src = Path(library)
        # a private copy, so that two instances do not share the harness's static state
        self._dir = tempfile.TemporaryDirectory(prefix="pfcdob-host-")
        path = Path(self._dir.name) / src.name
        shutil.copyfile(src, path)
        lib = ctypes.CDLL(str(path))
        self._lib = lib
        lib.h_real_size.restype = ctypes.c_int
        size = lib.h_real_size()
        self.single_precision = size == 4
        real = ctypes.c_float if self.single_precision else ctypes.c_double
        self._real = real
        self._np_real = np.float32 if self.single_precision else np.float64
        lib.h_reset_at.argtypes = [real, real]
        lib.h_reset_at.restype = None
        lib.h_step.argtypes = [real, real]
        lib.h_step.restype = real
        lib.h_step_preview.argtypes = [ctypes.POINTER(real), ctypes.c_int, real]
        lib.h_step_preview.restype = real
        for name in ("h_u", "h_d_hat", "h_prediction"):
            getattr(lib, name).restype = real
        lib.h_fault.restype = ctypes.c_int
        lib.h_run.argtypes = [ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        lib.h_run.restype = None
        if ts is not None:
            self.ts = float(ts)
        self.delay_samples = int(delay_samples)
        self.preview_horizon = int(preview_horizon)
        self._step = lib.h_step
        lib.h_init()

    def reset(self, u0: float | None = None, y0: float | None = None) -> None:
        """``pfcdob_reset``, or ``pfcdob_reset_at(u0, y0)`` when ``u0`` or ``y0`` is given.

        The C function takes both: a missing one is 0 here (unlike
        :meth:`pfcdob.PFCDOB.reset`, whose ``y0`` defaults to ``K u0``).
        """
        if u0 is None and y0 is None:
            self._lib.h_reset()
        else:
            self._lib.h_reset_at(0.0 if u0 is None else u0, 0.0 if y0 is None else y0)

    def step(self, setpoint: float, y: float, preview: Sequence[float] | None = None) -> float:
        """``pfcdob_step`` (or ``pfcdob_step_preview`` with ``preview``)."""
        if preview is None:
            return float(self._step(setpoint, y))
        n = len(preview)
        arr = (self._real * n)(*preview)
        return float(self._lib.h_step_preview(arr, n, y))

    @property
    def dtype(self) -> type:
        """The numpy type of the C reals (``float32`` or ``float64``)."""
        return self._np_real

    def run(self, setpoints: np.ndarray, ys: np.ndarray,
            out: np.ndarray | None = None) -> np.ndarray:
        """``out[k] = pfcdob_step(setpoints[k], ys[k])`` for all k, in one C loop.

        Arrays of :attr:`dtype` (contiguous) are used as they are; others are
        converted first. Returns ``out`` (of :attr:`dtype`).
        """
        sp = np.ascontiguousarray(setpoints, dtype=self._np_real)
        y = np.ascontiguousarray(ys, dtype=self._np_real)
        if sp.shape != y.shape or sp.ndim != 1:
            raise ValueError("setpoints and ys must be 1-D arrays of the same length")
        if out is None:
            out = np.empty_like(sp)
        elif out.dtype != self._np_real or out.shape != sp.shape or not out.flags.c_contiguous:
            raise ValueError(f"out must be a contiguous {self._np_real.__name__} array of "
                             f"length {len(sp)}")
        self._lib.h_run(len(sp), sp.ctypes.data, y.ctypes.data, out.ctypes.data)
        return out

    @property
    def u(self) -> float:
        return float(self._lib.h_u())

    @property
    def d_hat(self) -> float:
        return float(self._lib.h_d_hat())

    @property
    def prediction(self) -> float:
        return float(self._lib.h_prediction())

    @property
    def model_output(self) -> float:
        """Not exposed by the C state: ``nan`` (the Controller protocol's member)."""
        return math.nan

    @property
    def fault(self) -> bool:
        return bool(self._lib.h_fault())

    def clear_fault(self) -> None:
        self._lib.h_clear_fault()


def target_size(ctl_dir: str | Path, build_dir: str | Path, *, cc: str = "arm-none-eabi-gcc",
                flags: Sequence[str] = M4_FLAGS, size: str = "arm-none-eabi-size"
                ) -> dict[str, int]:
    """Flash, RAM and stack of an export on a target, in bytes (cross-compiler required).

    Compiles ``pfcdob_ctl.c`` with :data:`CFLAGS` and ``flags`` (default
    Cortex-M4F) and reads the sizes with ``size``.

    Returns
    -------
    dict
        ``text`` (code and constants: flash), ``data`` and ``bss`` of the
        object (0: the controller has no state of its own), ``state``
        (``sizeof(struct pfcdob_state)``: the caller's RAM) and ``stack``
        (stack of ``pfcdob_step`` plus ``pfcdob_core``, from ``-fstack-usage``;
        an upper bound when the core is inlined).

    Raises
    ------
    FileNotFoundError
        No cross-compiler or ``size`` tool.
    RuntimeError
        A tool failed.
    """
    ctl_dir, build = Path(ctl_dir), Path(build_dir)
    build.mkdir(parents=True, exist_ok=True)
    tools = [shutil.which(cc), shutil.which(size)]
    if None in tools:
        raise FileNotFoundError(f"{cc} or {size} not found")
    probe = build / "pfcdob_state_size.c"
    probe.write_text('#include "pfcdob_ctl.h"\nstruct pfcdob_state pfcdob_state_probe;\n',
                     encoding="utf-8")

    def run(cmd: list[str]) -> str:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=build)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stdout}{proc.stderr}")
        return proc.stdout

    objs = {}
    for name, src in (("ctl", ctl_dir / "pfcdob_ctl.c"), ("probe", probe)):
        obj = build / f"{name}.o"
        run([str(tools[0]), *CFLAGS, *flags, "-fstack-usage", f"-I{ctl_dir}", "-c",
             str(src.resolve()), "-o", str(obj)])
        line = run([str(tools[1]), str(obj)]).splitlines()[1].split()
        objs[name] = [int(v) for v in line[:3]]
    stack = 0
    su = build / "ctl.su"
    if su.is_file():
        for line in su.read_text().splitlines():
            parts = line.split("\t")
            if len(parts) >= 2 and parts[0].rsplit(":", 1)[-1] in ("pfcdob_step", "pfcdob_core"):
                stack += int(parts[1])
    text, data, bss = objs["ctl"]
    return {"text": text, "data": data, "bss": bss, "state": objs["probe"][2], "stack": stack}
