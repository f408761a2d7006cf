"""Tests of the C export (pfcdob.hw.c_export, ``pfcdob export-c``, examples/embedded).

The exported C is checked against :class:`pfcdob.PFCDOB` sample for sample: on the
host (a shared library driven through ctypes in a closed loop with the virtual
finger) and on a Cortex-M4F under QEMU (golden vectors from the host loop).
Tests that need a tool (cc, make, arm-none-eabi-gcc, qemu-system-arm) skip with
the reason when it is missing.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import control
import numpy as np
import pytest

import pfcdob
from _rounding import controller_bounds, integrator_bound
from pfcdob.cli import main
from pfcdob.hw import c_export as ce
from pfcdob.modelio import Design, save_design, save_model

TS = 0.002
TCLRT = 0.1
CUTOFF = 60.0 / (2.0 * math.pi)  # the paper's eq. 11 as printed: 60 rad/s
MODEL = pfcdob.FOPDT(38.0, 0.42, 0.044).rounded(TS)
RATE = 2.0  # MPa/s: 0.004 MPa per sample, active on the 1 N and 5 N steps
N = 5000  # 10 s
EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "embedded"



def _newlib(arm: str | None) -> bool:
    """Whether the cross-compiler finds newlib's libc.a (it prints the bare name if not)."""
    if arm is None:
        return False
    out = subprocess.run([arm, *ce.M4_FLAGS, "-print-file-name=libc.a"], capture_output=True,
                         text=True).stdout.strip()
    return out != "libc.a"


CC = shutil.which("cc")
ARM = shutil.which("arm-none-eabi-gcc")
QEMU = shutil.which("qemu-system-arm")
needs_cc = pytest.mark.skipif(CC is None, reason="no host C compiler (cc) on PATH")
needs_arm = pytest.mark.skipif(
    ARM is None or shutil.which("arm-none-eabi-size") is None or not _newlib(ARM),
    reason="no arm-none-eabi-gcc/size or newlib "
    "(Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi)")
needs_qemu = pytest.mark.skipif(QEMU is None,
                                reason="no qemu-system-arm (Debian: qemu-system-arm)")
needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="no make on PATH")

# bad samples: measurement NaN / -inf, setpoint +inf / NaN
BAD_Y = {1000: math.nan, 1001: math.nan, 4500: -math.inf}
BAD_SP = {2500: math.inf, 4000: math.nan}


def finger_design(dob: bool = True, **kw) -> pfcdob.PFCDOB:
    """The reproduction's design: FOPDT(38, 0.42, 0.044), T_CLRT 0.1 s, 60 rad/s, finger limits."""
    f = pfcdob.BalloonFinger()
    return pfcdob.PFCDOB(MODEL, TS, TCLRT, cutoff_hz=CUTOFF, dob=dob, u_min=f.u_min,
                         u_max=f.u_max, rate_limit=RATE, **kw)


def setpoints(n: int = N) -> np.ndarray:
    t = np.arange(n) * TS
    return np.select([t < 0.2, t < 3.0, t < 6.0], [0.0, 1.0, 5.0], 0.5)


#: the host builds the C tests run: the default, unoptimised, and this CPU's instructions
OPT_FLAGS = {"-O2": (), "-O0": ("-O0",), "-O2-native": ("-march=native",)}


def build(ctl, tmp: Path, name: str, single: bool = False,
          flags: tuple[str, ...] = ()) -> ce.HostController:
    out = tmp / name
    ce.export_c(ctl, out, single_precision=single, date="2026-01-01")
    lib = ce.build_host_library(out, extra_flags=flags)
    return ce.HostController(lib, ts=ctl.ts, delay_samples=ctl.delay_samples,
                             preview_horizon=ctl.preview_horizon)


def replay(ctl, sp, ys, preview=None) -> dict[str, np.ndarray]:
    """``ctl.step`` on a recorded (setpoint, y) sequence; a ValueError holds the last command.

    A preview window with a non-finite entry is held too, without calling ``ctl.step``
    (the Python controller checks only the setpoint and y).
    """
    ctl.reset()
    u = np.empty(len(sp))
    dh = np.empty(len(sp))
    pred = np.empty(len(sp))
    last, last_dh, last_pred = 0.0, 0.0, 0.0
    for k in range(len(sp)):
        try:
            if preview is None:
                last = ctl.step(sp[k], ys[k])
            elif np.all(np.isfinite(preview[k])):
                last = ctl.step(sp[k], ys[k], preview[k])
            else:
                raise ValueError("non-finite preview")
            last_dh, last_pred = getattr(ctl, "d_hat", 0.0), ctl.prediction
        except ValueError:
            pass
        u[k], dh[k], pred[k] = last, last_dh, last_pred
    return {"u": u, "d_hat": dh, "prediction": pred}


def finger_loop(h: ce.HostController, r: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """10 s closed loop: the C controller (through ctypes) drives the virtual finger
    (setpoints ``r``, default :func:`setpoints`), with the bad samples."""
    finger = pfcdob.BalloonFinger(seed=0)
    r = setpoints() if r is None else r
    sp, ys, u, dh, pred, fault = (np.empty(N) for _ in range(6))
    h.reset()
    y = finger.output
    for k in range(N):
        spk = BAD_SP.get(k, r[k])
        yk = BAD_Y.get(k, y)
        u[k] = h.step(spk, yk)
        sp[k], ys[k], dh[k], pred[k], fault[k] = spk, yk, h.d_hat, h.prediction, h.fault
        h.clear_fault()
        y = finger.step(u[k])
    return {"sp": sp, "y": ys, "u": u, "d_hat": dh, "prediction": pred, "fault": fault}


@pytest.fixture(scope="module")
def loops(tmp_path_factory):
    """Both precisions of the reproduction's design in closed loop, and PFCDOB on the same data."""
    if CC is None:
        pytest.skip("no host C compiler (cc) on PATH")
    tmp = tmp_path_factory.mktemp("loops")
    out = {}
    for single in (False, True):
        ctl = finger_design()
        h = build(ctl, tmp, "float" if single else "double", single)
        c = finger_loop(h)
        py = replay(ctl, c["sp"], c["y"])
        out[single] = {"c": c, "py": py, "dir": tmp / ("float" if single else "double"),
                       "ctl": ctl, "bounds": None if single else bounds_of(ctl, c, py)}
    return out


def assert_within_rounding(c: dict, py: dict, bounds: dict, keys=("u", "d_hat", "prediction")):
    """``|C - Python| <= bound`` sample by sample, the bound from tests/_rounding.py.

    The bound is the worst case (every rounding the same way, kept by the integrator);
    it is also checked to be small: below what any design error does (a wrong gain, tap
    or ring index moves u by 1e-3 MPa or more on these runs, the float export's rounded
    constants by 1e-5), so the comparison still means "the same computation"."""
    for key in keys:
        err = np.abs(np.asarray(c[key], dtype=float) - np.asarray(py[key], dtype=float))
        b = bounds[key]
        assert b.max() <= 1e-4 * max(1.0, float(np.max(np.abs(py[key])))), (key, b.max())
        worst = int(np.argmax(err - b))
        assert np.all(err <= b), (f"{key}: |C - Python| = {err[worst]:.3g} > its rounding "
                                  f"bound {b[worst]:.3g} at sample {worst}")


def bounds_of(ctl, c: dict, py: dict) -> dict:
    return controller_bounds(ctl, c["sp"], c["y"], py["u"], py["d_hat"])


# -- the generated text -------------------------------------------------------------------


def test_header_has_the_api_and_the_provenance():
    design = Design(MODEL, ts=TS, tclrt=TCLRT, cutoff_hz=CUTOFF, u_min=-0.39, u_max=0.2)
    ex = ce.render_c(design, date="2026-01-01")
    h = ex.header
    for proto in ("void pfcdob_init(struct pfcdob_state *s);",
                  "double pfcdob_step(struct pfcdob_state *s, double setpoint, double y);",
                  "void pfcdob_reset(struct pfcdob_state *s);",
                  "double pfcdob_step_preview(struct pfcdob_state *s, const double *preview, "
                  "int n, double y);"):
        assert proto in h
    assert re.search(r"^\s+int fault;", h, re.M)
    for text in ("FOPDT K=38.0, T=0.42 s, L=0.044 s", "Ts: 0.002 s", "T_CLRT: 0.1 s",
                 f"Q cutoff {CUTOFF!r} Hz", f"pfcdob {pfcdob.__version__}", "2026-01-01",
                 "dead time d = 22 samples", "coincidence points: 16, 25, 50"):
        assert text in h and text in ex.source
    # nothing but the header is included: no libm, no libc
    assert re.findall(r"#include\s*\S+", ex.source) == ['#include "pfcdob_ctl.h"']
    assert "#include" not in h
    fl = ce.render_c(design, single_precision=True).header
    assert "float pfcdob_step(struct pfcdob_state *s, float setpoint, float y);" in fl
    assert "double" not in fl.split("*/", 1)[1]  # past the provenance comment


def test_constants_are_the_designs_numbers_exactly():
    ctl = finger_design()
    src = ce.render_c(ctl).source
    g = ctl.pfc.gains

    def const(name):
        m = re.search(rf"{name}(?:\[[^\]]*\])* = \{{*([^;}}]*)", src)
        return [float(v) for v in m.group(1).split(",")]

    assert const("k_k0") == [g.k0]
    assert const("k_vx") == list(g.vx)
    assert const("k_A") == [ctl.pfc.model.A[0, 0]]
    assert const("k_B") == list(ctl.pfc.model.B)
    assert const("k_cg") == list(g.nu)
    assert const("k_du") == [RATE * TS]
    num, den = ctl.dob.model.tf_coefficients()
    assert const("k_D") == list(den) and const("k_N") == list(num)
    assert f"#define PFCDOB_U_MAX ({ctl.u_max!r})" in ce.render_c(ctl).header


def test_flop_count_by_hand():
    # FOPDT PFC+DOB with a rate limit, held setpoint: 2 finiteness tests (v - v), k0 c;
    # DOB residual D0 y + D1 y1 - N0 u (5), filter f0 s + f1 s1 - c1 d1 - c2 d2 (7);
    # PFC y - yM, eg e + cterm, pe e, C x, ym + pe (6), - d^ (1), vx x + w (2);
    # u_last -+ du (2); model A x + B d^ + B u (5), C x (1)
    assert ce.render_c(finger_design()).flops == 2 + 1 + 5 + 7 + 6 + 1 + 2 + 2 + 5 + 1
    # without the DOB: no observer, no d^ terms
    assert ce.render_c(finger_design(dob=False)).flops == 2 + 1 + 6 + 2 + 2 + 3 + 1


def test_pfc_alone_is_plain_pfc_and_bad_types_raise():
    f = pfcdob.BalloonFinger()
    pfc = pfcdob.PFC(MODEL, TS, TCLRT, u_min=f.u_min, u_max=f.u_max, rate_limit=RATE)
    a = ce.render_c(pfc, date="2026-01-01").files()
    b = ce.render_c(finger_design(dob=False), date="2026-01-01").files()
    assert a == b and "#define PFCDOB_HAS_DOB 0" in a["pfcdob_ctl.h"]
    with pytest.raises(TypeError, match="PFCDOB"):
        ce.render_c(pfcdob.FOPDT(1.0, 1.0))


# -- host: compile, no external symbols ---------------------------------------------------


@needs_cc
@pytest.mark.parametrize("single", [False, True])
@pytest.mark.parametrize("dob", [True, False])
def test_compiles_warning_free_with_no_external_symbols(tmp_path, single, dob):
    out = tmp_path / "ctl"
    ce.export_c(finger_design(dob=dob), out, single_precision=single)
    obj = tmp_path / "ctl.o"
    proc = subprocess.run([CC, *ce.CFLAGS, "-c", str(out / "pfcdob_ctl.c"), "-o", str(obj)],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no nm")
    undefined = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True).stdout
    assert undefined.strip() == ""  # no libm, no malloc, no libc at all
    defined = subprocess.run([nm, "-g", str(obj)], capture_output=True, text=True).stdout
    assert sorted(re.findall(r" T (\w+)", defined)) == [
        "pfcdob_init", "pfcdob_reset", "pfcdob_reset_at", "pfcdob_step",
        "pfcdob_step_preview"]


@needs_arm
@pytest.mark.parametrize("dob", [True, False])
def test_cortex_m4_object_calls_no_library(tmp_path, dob):
    """arm-none-eabi-gcc -O2 for the M4F: float calls nothing (no memset from the reset
    loops); double calls only the compiler's software double (__aeabi_d*, libgcc)."""
    nm = shutil.which("arm-none-eabi-nm")
    if nm is None:
        pytest.skip("no arm-none-eabi-nm")
    for single in (True, False):
        out = tmp_path / f"{int(single)}"
        ce.export_c(finger_design(dob=dob), out, single_precision=single)
        obj = out / "m4.o"
        proc = subprocess.run([ARM, *ce.CFLAGS, *ce.M4_FLAGS, "-c", str(out / "pfcdob_ctl.c"),
                               "-o", str(obj)], capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        undefined = subprocess.run([nm, "-u", str(obj)], capture_output=True,
                                   text=True).stdout.split()
        names = [w for w in undefined if w != "U"]
        if single:
            assert names == [], names
        else:
            assert names and all(n.startswith("__aeabi_d") for n in names), names


def test_float_export_refuses_constants_beyond_the_float_range(tmp_path, capsys):
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    with pytest.raises(ValueError, match="beyond the float range"):
        ce.render_c(pfcdob.PFCDOB(m, TS, 0.1, u_min=-1e39, u_max=0.2), single_precision=True)
    ce.render_c(pfcdob.PFCDOB(m, TS, 0.1, u_min=-1e39, u_max=0.2))  # double: fine
    model = tmp_path / "m.toml"
    pfcdob.modelio.save_model(model, m)
    rc = main(["export-c", "--model", str(model), "--tclrt", "0.1", "--u-min=-1e39",
               "--u-max", "0.2", "--float", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "beyond the float range" in err and "\n" not in err
    assert not (tmp_path / "o").exists()


# -- host: the closed loop on the virtual finger ------------------------------------------


def test_loop_premises(loops):
    """The 10 s run saturates, hits the rate limit and contains the bad samples."""
    for single, tol in ((False, 1e-12), (True, 2e-7)):
        c = loops[single]["c"]
        u, ctl = c["u"], loops[single]["ctl"]
        at_max = np.abs(u - ctl.u_max) <= tol * 10
        rate_bound = np.abs(np.abs(np.diff(u)) - RATE * TS) <= 1e-6
        assert at_max.sum() >= 50, at_max.sum()
        assert rate_bound.sum() >= 50, rate_bound.sum()
        bad = sorted({*BAD_Y, *BAD_SP})
        assert sorted(np.flatnonzero(c["fault"])) == bad
        for k in bad:  # the last command is held, never NaN
            assert u[k] == u[k - 1]
        assert np.all(np.isfinite(u))


def test_double_matches_pfcdob_step_sample_by_sample(loops):
    c, py = loops[False]["c"], loops[False]["py"]
    assert_within_rounding(c, py, loops[False]["bounds"])


@needs_cc
@pytest.mark.parametrize("opt", list(OPT_FLAGS))
@pytest.mark.parametrize("dob", [True, False], ids=["pfc_dob", "pfc"])
def test_double_matches_at_every_optimisation(tmp_path, opt, dob):
    """-O0, -O2 and -O2 -march=native (FMA where the CPU has it: contraction is off)."""
    ctl = finger_design(dob=dob)
    c = finger_loop(build(ctl, tmp_path, "o", flags=OPT_FLAGS[opt]))
    py = replay(ctl, c["sp"], c["y"])
    assert_within_rounding(c, py, bounds_of(ctl, c, py))


def test_float_matches_pfcdob_step_to_1e_4(loops):
    # not a rounding claim but the export's specification: single precision rounds the
    # design's constants themselves (6e-8 relative), so the float controller is a slightly
    # other controller; 1e-4 MPa is 0.02 % of the finger's 0.6 MPa input range, below a
    # regulator's resolution
    c, py = loops[True]["c"], loops[True]["py"]
    err = np.max(np.abs(c["u"] - py["u"]))
    assert err <= 1e-4, err
    assert err > 0.0  # it is single precision


@needs_cc
def test_general_model_with_preview_matches(tmp_path):
    """A 2nd-order model (PFC+DOB, and PFC with two basis functions and an error ramp), preview."""
    sys2 = control.tf([38.0], [0.42, 1.0]) * control.tf([1.0], [0.03, 1.0])
    true = control.tf([42.0], [0.4, 1.0]) * control.tf([1.0], [0.025, 1.0])
    n = 3000
    t = np.arange(n + 200) * TS
    ref = 2.0 + np.sin(2.0 * np.pi * 0.5 * t)
    for i, kw in enumerate((dict(dob=True), dict(dob=False, n_basis=2, error_degree=2),
                            dict(dob=True, error_degree=1))):
        ctl = pfcdob.PFCDOB(sys2, TS, TCLRT, delay=0.02, cutoff_hz=CUTOFF, u_min=-0.2,
                            u_max=0.15, rate_limit=3.0, **kw)
        h = build(ctl, tmp_path, f"g{i}")
        plant = pfcdob.LTIPlant(true, TS, delay=0.02, noise_std=0.01, seed=1)
        y = plant.output
        ys, us, pv = [], [], []
        for k in range(n):
            window = ref[k:k + ctl.preview_horizon]
            if k == 1500:
                window = window.copy()
                window[ctl.delay_samples + 16] = math.nan  # a used entry: fault, held
            uk = h.step(ref[k], y, window)
            assert h.fault == (k == 1500)
            h.clear_fault()
            ys.append(y)
            us.append(uk)
            pv.append(window)
            y = plant.step(uk)
        py = replay(ctl, ref[:n], ys, pv)
        b = integrator_bound(ctl, max(np.max(np.abs(ys)), 3.0), n)
        assert_within_rounding({"u": us}, py, {"u": b}, keys=("u",))
        assert np.sum(np.asarray(us) == 0.15) > 10  # saturated


@needs_cc
def test_reset_at_matches_the_python_bumpless_start(tmp_path):
    """pfcdob_reset_at against PFCDOB.reset(u0=, y0=) on every model shape, then stepping."""
    sys2 = control.tf([38.0], [0.42, 1.0]) * control.tf([1.0], [0.03, 1.0])
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    rng = np.random.default_rng(3)
    ys = 2.0 + rng.normal(0.0, 0.02, 400)
    for i, (model, kw) in enumerate(((m, dict(dob=True)), (m, dict(dob=False)),
                                     (sys2, dict(dob=True, delay=0.02)),
                                     (sys2, dict(dob=False, delay=0.02, error_degree=1)))):
        ctl = pfcdob.PFCDOB(model, TS, TCLRT, cutoff_hz=3.0, u_min=-0.2, u_max=0.15, **kw)
        for single in (False, True):
            h = build(ctl, tmp_path, f"r{i}{int(single)}", single)
            h.reset(0.05, 2.0)
            ctl.reset(u0=0.05, y0=2.0)
            tol = 1e-5 if single else 1e-12
            assert h.d_hat == pytest.approx(ctl.d_hat, abs=tol)
            assert h.u == pytest.approx(0.05, abs=tol)
            assert h.prediction == pytest.approx(2.0, abs=tol * 10)
            assert h.step(2.0, 2.0) == pytest.approx(0.05, abs=tol)  # holds: no bump
            h.reset(0.05, 2.0)
            ctl.reset(u0=0.05, y0=2.0)
            got = [h.step(2.0, y) for y in ys]
            want = [ctl.step(2.0, y) for y in ys]
            if single:  # the float export's specification (see the float loop test)
                np.testing.assert_allclose(got, want, atol=3e-4)
            else:
                b = integrator_bound(ctl, max(np.max(np.abs(ys)), 2.0), len(ys))
                assert_within_rounding({"u": got}, {"u": want}, {"u": b}, keys=("u",))
            for bad in ((math.nan, 2.0), (0.05, math.inf), (0.5, 2.0)):  # 0.5 > u_max
                h.clear_fault()
                h.reset(*bad)
                assert h.fault and h.u == 0.0 and h.d_hat == 0.0


@needs_cc
def test_unlimited_design_matches(tmp_path):
    ctl = pfcdob.PFCDOB(MODEL, TS, TCLRT, cutoff_hz=CUTOFF)
    h = build(ctl, tmp_path, "free")
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(45.0, 0.5, 0.044), TS, disturbance=0.01)
    res = pfcdob.simulate(h, plant, pfcdob.Step(2.0, t0=0.1), duration=4.0)
    ref = pfcdob.simulate(ctl, plant, pfcdob.Step(2.0, t0=0.1), duration=4.0)
    # the same plant: the C run's y equals the Python run's up to the u differences, which
    # the plant's own gain carries; the bound is taken open loop on the recorded (r, y)
    assert np.max(np.abs(res.y - ref.y)) <= 45.0 * np.max(np.abs(res.u - ref.u)) + 1e-15
    b = controller_bounds(ctl, res.r, res.y, ref.u, ref.d_hat)
    py = replay(ctl, res.r, res.y)
    assert_within_rounding({"u": res.u, "d_hat": res.d_hat}, py, b, keys=("u", "d_hat"))
    assert abs(res.y[-1] - 2.0) < 1e-3


@needs_cc
@pytest.mark.parametrize("delay", [0.0, 0.002])
def test_short_delays_match(tmp_path, delay):
    """Rings of one and two entries (d = 0, 1)."""
    ctl = pfcdob.PFCDOB(pfcdob.FOPDT(10.0, 0.1, delay), TS, 0.05, cutoff_hz=20.0, u_min=-0.5,
                        u_max=0.5)
    h = build(ctl, tmp_path, "short")
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(12.0, 0.12, delay), TS, noise_std=0.01, seed=2,
                            disturbance=0.02)
    res = pfcdob.simulate(h, plant, pfcdob.Step(1.0), duration=2.0)
    py = replay(ctl, res.r, res.y)  # the C run's own measurements
    b = controller_bounds(ctl, res.r, res.y, py["u"], py["d_hat"])
    assert_within_rounding({"u": res.u}, py, b, keys=("u",))


@needs_cc
def test_fault_holds_and_leaves_the_state_alone(tmp_path):
    ctl = finger_design()
    h = build(ctl, tmp_path, "fault")
    assert h.step(math.nan, 0.0) == 0.0 and h.fault  # at rest: the command is 0
    h.reset()
    assert not h.fault
    clean = build(ctl, tmp_path, "clean")
    rng = np.random.default_rng(3)
    ys = 1.0 + 0.05 * rng.standard_normal(400)
    for k, y in enumerate(ys):
        u = h.step(2.0, y)
        if k == 200:
            d_hat, pred = h.d_hat, h.prediction
            assert h.step(2.0, math.inf) == u  # held ...
            assert (h.d_hat, h.prediction, h.u) == (d_hat, pred, u)  # ... nothing else moves
        assert u == clean.step(2.0, y)  # the bad sample did not disturb later ones
    assert h.fault  # sticky until reset or cleared
    # preview: n < 1 is a fault; a non-finite entry beyond the used ones is not
    h.clear_fault()
    u_last = h.u
    assert h.step(2.0, 1.0, []) == u_last and h.fault
    h.clear_fault()
    far = [2.0] * (ctl.preview_horizon + 5) + [math.nan]
    h.step(2.0, 1.0, far)
    assert not h.fault


@needs_cc
def test_host_demo_matches_simulate(tmp_path):
    """examples/embedded/host/main.c: C controller and C plant against simulate() + LTIPlant."""
    if shutil.which("make") is None:
        pytest.skip("no make on PATH")
    ctl = finger_design()
    ce.export_c(ctl, tmp_path / "ctl")
    proc = subprocess.run(["make", "-s", "-C", str(EXAMPLES), f"CTL={tmp_path / 'ctl'}",
                           f"OUT={tmp_path / 'b'}", "host"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    data = np.genfromtxt(tmp_path / "b" / "demo.csv", delimiter=",", names=True)
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(45.6, 0.42, 0.044), TS,
                            disturbance=lambda t: 0.01 if t >= 5.0 else 0.0)
    res = pfcdob.simulate(ctl, plant, pfcdob.Step(2.0, t0=0.5), duration=10.0)
    np.testing.assert_array_equal(data["r"], res.r)
    # the C controller against Python on the C run's own measurements, to its rounding
    # bound; the two closed loops then differ by what the plant (gain 45.6) makes of it
    py = replay(ctl, data["r"], data["y"])
    b = controller_bounds(ctl, data["r"], data["y"], py["u"], py["d_hat"])
    assert_within_rounding({"u": data["u"]}, py, b, keys=("u",))
    du = np.max(np.abs(data["u"] - res.u))
    assert np.max(np.abs(data["y"] - res.y)) <= 46.0 * du + 1e-12 * np.max(np.abs(res.y))
    assert du <= 10 * b["u"].max()  # the feedback through the plant adds little
    assert abs(data["y"][-1] - 2.0) < 1e-3  # the DOB removed the disturbance


# -- target: Cortex-M4F under QEMU --------------------------------------------------------

_GOLDEN_MAIN = r"""
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "pfcdob_ctl.h"
#include "vectors.h"

extern void initialise_monitor_handles(void);
static struct pfcdob_state st;
static char outbuf[8192];

static double from_bits(uint64_t b) { double v; memcpy(&v, &b, sizeof v); return v; }

int main(void)
{
    long k;
    initialise_monitor_handles();
    setvbuf(stdout, outbuf, _IOFBF, sizeof outbuf);
    pfcdob_init(&st);
    for (k = 0; k < N_SAMPLES; ++k) {
        pfcdob_real u = pfcdob_step(&st, (pfcdob_real)from_bits(sp_bits[k]),
                                    (pfcdob_real)from_bits(y_bits[k]));
#if REAL_BYTES == 4
        uint32_t b;
        memcpy(&b, &u, 4);
        printf("%08lx %d\n", (unsigned long)b, st.fault);
#else
        uint64_t b;
        memcpy(&b, &u, 8);
        printf("%08lx%08lx %d\n", (unsigned long)(b >> 32), (unsigned long)(b & 0xffffffffu),
               st.fault);
#endif
        st.fault = 0;
    }
    printf("done\n");
    fflush(stdout);
    exit(0);
}
"""


def _bits(v: float) -> str:
    return f"0x{np.float64(v).view(np.uint64):016x}ULL"


def _run_qemu(loop: dict, tmp: Path, single: bool) -> np.ndarray:
    ctl_dir = loop["dir"]
    c = loop["c"]
    (tmp / "vectors.h").write_text(
        f"#define N_SAMPLES {len(c['sp'])}\n"
        f"static const uint64_t sp_bits[] = {{{', '.join(map(_bits, c['sp']))}}};\n"
        f"static const uint64_t y_bits[] = {{{', '.join(map(_bits, c['y']))}}};\n")
    (tmp / "golden.c").write_text(_GOLDEN_MAIN)
    elf = tmp / "golden.elf"
    cmd = [ARM, *ce.M4_FLAGS, *ce.CFLAGS, f"-DREAL_BYTES={4 if single else 8}",
           f"-I{ctl_dir}", f"-I{tmp}", str(tmp / "golden.c"), str(EXAMPLES / "cortex_m" /
                                                                 "startup.c"),
           str(ctl_dir / "pfcdob_ctl.c"), "-T", str(EXAMPLES / "cortex_m" / "mps2_an386.ld"),
           "-nostartfiles", "--specs=nano.specs", "--specs=rdimon.specs", "-o", str(elf)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run(
        [QEMU, "-M", "mps2-an386", "-nographic", "-monitor", "none", "-serial", "none",
         "-semihosting-config", "enable=on,target=native", "-kernel", str(elf)],
        capture_output=True, text=True, timeout=50)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[-1] == "done" and len(lines) == len(c["sp"]) + 1
    words = [ln.split() for ln in lines[:-1]]
    dtype = np.uint32 if single else np.uint64
    bits = np.array([int(w[0], 16) for w in words], dtype=dtype)
    u = bits.view(np.float32 if single else np.float64).astype(float)
    fault = np.array([int(w[1]) for w in words])
    assert sorted(np.flatnonzero(fault)) == sorted({*BAD_Y, *BAD_SP})
    return u


@needs_arm
@needs_qemu
@pytest.mark.parametrize("single", [True, False], ids=["float", "double"])
def test_cortex_m4_under_qemu_matches(loops, tmp_path, single):
    loop = loops[single]
    u = _run_qemu(loop, tmp_path, single)
    py = loop["py"]["u"]
    if single:
        assert np.max(np.abs(u - py)) <= 1e-4
    else:  # soft-float double on the M4: IEEE, so the same as the host to rounding
        assert_within_rounding({"u": u}, loop["py"], loop["bounds"], keys=("u",))
    # the same C on two IEEE machines, contraction off (-ffp-contract=off): identical
    np.testing.assert_array_equal(u, loop["c"]["u"])


@needs_arm
def test_cortex_m4_size(loops, tmp_path):
    sizes = {}
    for single in (True, False):
        sizes[single] = ce.target_size(loops[single]["dir"], tmp_path / str(single))
        s = sizes[single]
        assert s["data"] == 0 and s["bss"] == 0  # all state is the caller's
        assert 0 < s["text"] < 4096
    assert sizes[True]["state"] < sizes[False]["state"]
    print(f"\nCortex-M4F controller size: float {sizes[True]}, double {sizes[False]}")


@needs_arm
@needs_make
def test_cortex_m_skeleton_builds(tmp_path):
    for single in (True, False):
        ce.export_c(finger_design(), tmp_path / "ctl", single_precision=single)
        proc = subprocess.run(["make", "-s", "-C", str(EXAMPLES), f"CTL={tmp_path / 'ctl'}",
                               f"OUT={tmp_path / str(single)}", "cortex-m"],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert (tmp_path / str(single) / "fw.elf").is_file()


def test_arduino_sketch_uses_the_api():
    ino = (EXAMPLES / "arduino" / "pfcdob_finger" / "pfcdob_finger.ino").read_text()
    for name in ("pfcdob_init(&ctl)", "pfcdob_step(&ctl, setpoint, y)", "ctl.fault",
                 "PFCDOB_SAMPLE_US", '#include "pfcdob_ctl.h"'):
        assert name in ino


# -- the command line ---------------------------------------------------------------------


def _cli(capsys, *argv):
    rc = main(["export-c", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_design_file_and_model_file_agree(tmp_path, capsys):
    f = pfcdob.BalloonFinger()
    design = Design(MODEL, ts=TS, tclrt=TCLRT, cutoff_hz=CUTOFF, u_min=f.u_min, u_max=f.u_max,
                    rate_limit=RATE)
    save_design(tmp_path / "d.toml", design)
    save_model(tmp_path / "m.toml", MODEL)
    rc, out, err = _cli(capsys, "--design", str(tmp_path / "d.toml"), "--out",
                        str(tmp_path / "a"))
    assert rc == 0 and err == ""
    assert "32 flops per step" in out
    rc, out, err = _cli(capsys, "--model", str(tmp_path / "m.toml"), "--tclrt", "0.1",
                        "--cutoff-hz", repr(CUTOFF), "--u-min", repr(f.u_min), "--u-max",
                        repr(f.u_max), "--rate-limit", "2", "--out", str(tmp_path / "b"),
                        "--save-design", str(tmp_path / "b" / "design.toml"))
    assert rc == 0, err

    def body(p):  # the constants and code, not the provenance comment
        return p.read_text().split("*/", 1)[1]

    for name in ce.FILES:
        assert body(tmp_path / "a" / name) == body(tmp_path / "b" / name)
        assert body(tmp_path / "a" / name) == ce.render_c(finger_design()).files()[name] \
            .split("*/", 1)[1]
    assert (tmp_path / "b" / "design.toml").read_text() == (tmp_path / "d.toml").read_text()


def test_cli_float_and_no_dob(tmp_path, capsys):
    save_model(tmp_path / "m.toml", MODEL)
    rc, out, _ = _cli(capsys, "--model", str(tmp_path / "m.toml"), "--tclrt", "0.1",
                      "--no-dob", "--float", "--u-min", "-0.3", "--u-max", "0.2",
                      "--out", str(tmp_path / "o"))
    assert rc == 0 and "float" in out
    h = (tmp_path / "o" / "pfcdob_ctl.h").read_text()
    assert "#define PFCDOB_HAS_DOB 0" in h and "float pfcdob_step(" in h
    assert "DOB: none (plain PFC)" in h


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("tclrt = 0.1  # s\n", ""), "design.tclrt: missing"),
    (lambda s: s.replace("tclrt = 0.1", "tclrt = nan"), "design.tclrt: must be finite"),
    (lambda s: s.replace("u_max = 0.2", "u_max = inf"), "limits.u_max: must be finite"),
    (lambda s: s.replace("gain = 38.0", "gain = nan"), "model.gain: must be finite"),
    (lambda s: s.replace("time_constant = 0.42", "time_constant = -0.42"),
     r"model.time_constant: must be > 0 \(<= 0 is an unstable"),
    (lambda s: s.replace("dob = true\n", ""), "design.dob: missing"),
    (lambda s: s.replace("[design]", "[desing]"), "desing: unknown field"),
    (lambda s: s.replace("cutoff_hz = ", "cutoff = "), "design.cutoff: unknown field"),
    (lambda s: s.replace("cutoff_hz = 9.549296585513721", "cutoff_hz = 400.0"),
     "cutoff_hz .* must be below the Nyquist"),
    (lambda s: s.replace("tclrt = 0.1", "tclrt = 0.001"), r"tclrt .* must be > ts"),
])
def test_cli_bad_design_file_one_line_exit_2_no_files(tmp_path, capsys, edit, message):
    save_design(tmp_path / "d.toml", Design(MODEL, ts=TS, tclrt=TCLRT, cutoff_hz=CUTOFF,
                                            u_min=-0.3, u_max=0.2))
    p = tmp_path / "d.toml"
    p.write_text(edit(p.read_text()))
    out = tmp_path / "out"
    rc, stdout, err = _cli(capsys, "--design", str(p), "--out", str(out))
    assert rc == 2 and stdout == ""
    assert err.count("\n") == 1 and re.search(message, err), err
    assert not out.exists()


def test_cli_unwritable_out_leaves_nothing(tmp_path, capsys):
    save_model(tmp_path / "m.toml", MODEL)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out in (blocker, blocker / "sub" / "dir"):
        rc, _, err = _cli(capsys, "--model", str(tmp_path / "m.toml"), "--tclrt", "0.1",
                          "--out", str(out))
        assert rc == 2 and err.count("\n") == 1
        assert "cannot be written" in err or "not a directory" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "m.toml"]


def test_cli_argument_errors(tmp_path, capsys):
    save_model(tmp_path / "m.toml", MODEL)
    save_design(tmp_path / "d.toml", Design(MODEL))
    cases = [
        (["--model", str(tmp_path / "m.toml"), "--out", "o"], "--tclrt is required"),
        (["--model", str(tmp_path / "m.toml"), "--tclrt", "nan", "--out", "o"],
         "argument --tclrt: must be a finite number"),
        (["--model", str(tmp_path / "m.toml"), "--tclrt", "0.1", "--u-min", "1", "--u-max",
          "0", "--out", "o"], "u_min"),
        (["--design", str(tmp_path / "d.toml"), "--tclrt", "0.2", "--out", "o"],
         "--tclrt: no effect with --design"),
        (["--model", str(tmp_path / "missing.toml"), "--tclrt", "0.1", "--out", "o"],
         "no such model, model map or model bank file"),
    ]
    for argv, message in cases:
        rc, _, err = _cli(capsys, *argv)
        assert rc == 2 and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_export_c_api_errors(tmp_path):
    blocker = tmp_path / "f"
    blocker.write_text("")
    with pytest.raises(ValueError, match="out_dir"):
        ce.export_c(finger_design(), blocker)
    with pytest.raises(ValueError, match="out_dir"):
        ce.export_c(finger_design(), blocker / "x")
    assert [p.name for p in tmp_path.iterdir()] == ["f"]


# -- a controller scheduled over a model map ----------------------------------------------

#: a map like the finger's staircase (docs/identification.md), its top below the 5 N step
MAP = pfcdob.ModelMap([1.0, 2.0, 3.5], [pfcdob.FOPDT(55.8, 0.33, 0.064),
                                        pfcdob.FOPDT(51.2, 0.385, 0.068),
                                        pfcdob.FOPDT(44.6, 0.45, 0.072)])


def scheduled_design(schedule: str = "setpoint", dob: bool = True) -> pfcdob.PFCDOB:
    f = pfcdob.BalloonFinger()
    return pfcdob.PFCDOB(MAP, TS, TCLRT, cutoff_hz=CUTOFF, dob=dob, u_min=f.u_min,
                         u_max=f.u_max, rate_limit=RATE, schedule=schedule)


def sweep_setpoints(n: int = N) -> np.ndarray:
    """Steps below, inside and above the map, and a sine across its levels."""
    t = np.arange(n) * TS
    return np.select([t < 0.2, t < 2.0, t < 3.0, t < 7.0, t < 8.5],
                     [0.0, 1.0, 5.0, 2.2 + 1.3 * np.sin(2.0 * np.pi * 0.5 * (t - 3.0)), 2.7],
                     0.5)


@pytest.fixture(scope="module")
def sched_loops(tmp_path_factory):
    """Both schedules and precisions in closed loop on the finger, and PFCDOB on the data."""
    if CC is None:
        pytest.skip("no host C compiler (cc) on PATH")
    tmp = tmp_path_factory.mktemp("sched")
    out = {}
    for schedule in ("setpoint", "measurement"):
        for single in (False, True):
            ctl = scheduled_design(schedule)
            name = f"{schedule}-{'float' if single else 'double'}"
            h = build(ctl, tmp, name, single)
            c = finger_loop(h, sweep_setpoints())
            py = replay(ctl, c["sp"], c["y"])
            out[(schedule, single)] = {"c": c, "py": py, "dir": tmp / name, "ctl": ctl,
                                       "bounds": None if single else bounds_of(ctl, c, py)}
    return out


def test_scheduled_table_is_the_designs_at_their_forces():
    """k_grid is the controller's table of forces; each row holds the design there."""
    ctl = scheduled_design("measurement")
    ex = ce.render_c(ctl, date="2026-01-01")
    src = ex.source
    grid = re.search(r"k_grid\[N_G\] = \{([^}]*)\}", src).group(1)
    assert [float(v) for v in grid.split(",")] == list(ctl.schedule_forces)
    assert "#define PFCDOB_SCHEDULED 1" in ex.header
    assert "scheduled on the measurement over a model map of 3 levels (1, 2, 3.5 N)" in src
    body = re.search(r"k_tab\[N_G\]\[N_COEF\] = \{(.*?)\};", src, re.S).group(1)
    rows = [[float(v) for v in r.split(",")] for r in re.findall(r"\{([^{}]*)\}", body)]
    assert len(rows) == len(ctl.schedule_forces) == 2 * 32 + 1
    law = ce._law(ctl)
    names = law.sched.names
    assert {"A", "B", "k0", "vx", "cg0", "cg", "N", "fnum"} <= set(names)
    assert "C" not in names and "pe" not in names  # the same for every design: constants
    col = 0
    for name in names[:names.index("k0")]:
        col += law.sched.values[names.index(name)][0].size
    for i in (0, 17, 32, 64):  # a level, between, a level, the top
        at = ctl.at(float(ctl.schedule_forces[i]))
        assert rows[i][col] == at.pfc.gains.k0
    assert ex.table_reals == len(rows) * (1 + len(rows[0]))


@pytest.mark.parametrize("schedule", ["setpoint", "measurement"])
def test_scheduled_loop_premises(sched_loops, schedule):
    """The scheduling variable runs through most intervals of the table, and beyond both ends."""
    loop = sched_loops[(schedule, False)]
    c, grid = loop["c"], loop["ctl"].schedule_forces
    v = c["y"] if schedule == "measurement" else c["sp"]
    v = v[np.isfinite(v)]
    inside = np.searchsorted(grid, v[(v > grid[0]) & (v < grid[-1])])
    assert len(np.unique(inside)) >= 40, len(np.unique(inside))
    assert np.any(v < grid[0]) and np.any(v > grid[-1])
    assert sorted(np.flatnonzero(c["fault"])) == sorted({*BAD_Y, *BAD_SP})
    assert np.sum(np.abs(c["u"] - loop["ctl"].u_max) < 1e-9) >= 20  # saturated on the 5 N step


@pytest.mark.parametrize("schedule", ["setpoint", "measurement"])
def test_scheduled_double_matches_pfcdob_step_sample_by_sample(sched_loops, schedule):
    loop = sched_loops[(schedule, False)]
    c, py = loop["c"], loop["py"]
    assert_within_rounding(c, py, loop["bounds"])
    # and it is not the plain controller at the nominal model
    plain = replay(scheduled_design(schedule).at(2.0), c["sp"], c["y"])
    assert np.max(np.abs(plain["u"] - py["u"])) > 1e-3


@pytest.mark.parametrize("schedule", ["setpoint", "measurement"])
def test_scheduled_float_matches_to_1e_4(sched_loops, schedule):
    loop = sched_loops[(schedule, True)]
    err = np.max(np.abs(loop["c"]["u"] - loop["py"]["u"]))
    assert 0.0 < err <= 1e-4, err


@needs_cc
@pytest.mark.parametrize("schedule", ["setpoint", "measurement"])
def test_scheduled_reset_at_and_preview_match(tmp_path, schedule):
    """pfcdob_reset_at inside an interval of the table, then a previewed sine, as Python."""
    ctl = scheduled_design(schedule)
    for single in (False, True):
        h = build(ctl, tmp_path, f"{schedule}{int(single)}", single)
        tol = 1e-5 if single else 1e-12
        u0, y0 = 0.021, 2.3  # between two designs of the table
        h.reset(u0, y0)
        ctl.reset(u0=u0, y0=y0)
        assert h.d_hat == pytest.approx(ctl.d_hat, abs=tol)
        # holds (between two designs, the interpolated coefficients keep the rest only to
        # second order in the table's step: 2e-5 of u0 here, as in Python)
        held = ctl.step(y0, y0)
        assert h.step(y0, y0) == pytest.approx(held, abs=tol)
        assert held == pytest.approx(u0, rel=1e-4)
        t = np.arange(1500 + ctl.preview_horizon) * TS
        ref = 2.3 + 0.8 * np.sin(2.0 * np.pi * 0.7 * t)
        plant = pfcdob.LTIPlant(pfcdob.FOPDT(50.0, 0.4, 0.068), TS, noise_std=0.005, seed=4)
        y, got, want = y0, [], []
        seen = []
        for k in range(1500):
            window = ref[k:k + ctl.preview_horizon]
            seen.append(y)
            got.append(h.step(ref[k], y, window))
            want.append(ctl.step(ref[k], y, window))
            y = plant.step(want[-1]) + y0
        if single:  # the float export's specification (see the float loop test)
            np.testing.assert_allclose(got, want, atol=1e-4)
        else:  # reset(u0, y0) is the state after a long rest there: 3000 samples of it
            n0 = 3000
            ys_rec = np.concatenate([np.full(n0, y0), np.asarray(seen)])
            H = ctl.preview_horizon
            rs = np.concatenate([np.full(n0, y0), ref[H - 1:H - 1 + 1500]])
            b = controller_bounds(ctl, rs, ys_rec, np.zeros(rs.size), np.zeros(rs.size),
                                  preview=True)
            assert_within_rounding({"u": got}, {"u": want}, {"u": b["u"][n0:]}, keys=("u",))
        for bad in ((math.nan, 2.0), (0.05, math.inf), (0.5, 2.0)):  # 0.5 > u_max
            h.clear_fault()
            h.reset(*bad)
            assert h.fault and h.u == 0.0 and h.d_hat == 0.0


@needs_cc
@pytest.mark.parametrize("single", [False, True])
@pytest.mark.parametrize("dob", [True, False])
def test_scheduled_compiles_warning_free_with_no_external_symbols(tmp_path, single, dob):
    out = tmp_path / "ctl"
    ce.export_c(scheduled_design(dob=dob), out, single_precision=single)
    obj = tmp_path / "ctl.o"
    proc = subprocess.run([CC, *ce.CFLAGS, "-c", str(out / "pfcdob_ctl.c"), "-o", str(obj)],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no nm")
    assert subprocess.run([nm, "-u", str(obj)], capture_output=True,
                          text=True).stdout.strip() == ""


@needs_arm
@needs_qemu
@pytest.mark.parametrize("single", [True, False], ids=["float", "double"])
def test_scheduled_cortex_m4_under_qemu_matches(sched_loops, tmp_path, single):
    loop = sched_loops[("measurement", single)]
    u = _run_qemu(loop, tmp_path, single)
    py = loop["py"]["u"]
    if single:
        assert np.max(np.abs(u - py)) <= 1e-4
    else:
        assert_within_rounding({"u": u}, loop["py"], loop["bounds"], keys=("u",))
    np.testing.assert_array_equal(u, loop["c"]["u"])  # the same C on two IEEE machines


@needs_arm
def test_scheduled_cortex_m4_size(sched_loops, tmp_path):
    for single in (True, False):
        loop = sched_loops[("measurement", single)]
        s = ce.target_size(loop["dir"], tmp_path / str(single))
        assert s["data"] == 0 and s["bss"] == 0
        ex = ce.render_c(loop["ctl"], single_precision=single)
        table = ex.table_reals * (4 if single else 8)
        assert table < s["text"] < table + 8192  # the table is most of the flash
        print(f"\nscheduled Cortex-M4F size ({'float' if single else 'double'}): {s}")


def test_cli_exports_a_map_and_a_scheduled_design(tmp_path, capsys):
    from pfcdob.modelio import load_design, save_model_map

    f = pfcdob.BalloonFinger()
    save_model_map(tmp_path / "map.toml", MAP)
    rc, out, err = _cli(capsys, "--model", str(tmp_path / "map.toml"), "--schedule",
                        "measurement", "--tclrt", "0.1", "--cutoff-hz", repr(CUTOFF),
                        "--u-min", repr(f.u_min), "--u-max", repr(f.u_max), "--rate-limit",
                        "2", "--out", str(tmp_path / "a"), "--save-design",
                        str(tmp_path / "d.toml"))
    assert rc == 0, err
    assert "scheduled: a table of" in out and "at the measurement each step" in out
    d = load_design(tmp_path / "d.toml")
    assert d.model == MAP and d.schedule == "measurement" and d.scheduled
    rc, out, err = _cli(capsys, "--design", str(tmp_path / "d.toml"), "--out",
                        str(tmp_path / "b"))
    assert rc == 0, err
    want = ce.render_c(scheduled_design("measurement")).files()
    for name in ce.FILES:
        for got in (tmp_path / "a" / name, tmp_path / "b" / name):
            assert got.read_text().split("*/", 1)[1] == want[name].split("*/", 1)[1]
    save_model(tmp_path / "m.toml", MODEL)
    rc, _, err = _cli(capsys, "--model", str(tmp_path / "m.toml"), "--schedule", "setpoint",
                      "--tclrt", "0.1", "--out", str(tmp_path / "c"))
    assert rc == 2 and "holds one model, not a model map" in err and err.count("\n") == 1
    rc, _, err = _cli(capsys, "--design", str(tmp_path / "d.toml"), "--schedule", "setpoint",
                      "--out", str(tmp_path / "c"))
    assert rc == 2 and "--schedule: no effect with --design" in err
