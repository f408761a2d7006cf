"""The bank's C (pfcdob.hw.c_bank): each channel is its design's single export, bit for
bit; the single export is checked against PFCDOB.step in test_c_export.py. Compiled
warning-free, calling no library, on the host and for the Cortex-M4F."""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess

import numpy as np
import pytest

import pfcdob
from pfcdob.hw import c_export as ce
from pfcdob.hw.c_bank import render_bank_c

TS = 0.002
CC = shutil.which("cc") or shutil.which("gcc")
ARM = shutil.which("arm-none-eabi-gcc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler")


_HARNESS = r"""
#include "pfcdob_bank.h"
static struct pfcdob_bank b;
void h_init(void) { pfcdob_bank_init(&b); }
void h_reset_at(const pfcdob_bank_real *u0, const pfcdob_bank_real *y0)
{ pfcdob_bank_reset_at(&b, u0, y0); }
void h_run(long n, const pfcdob_bank_real *r, const pfcdob_bank_real *y, pfcdob_bank_real *u)
{
    long k;
    for (k = 0; k < n; k++)
        pfcdob_bank_step(&b, r + k * PFCDOB_BANK_CHANNELS, y + k * PFCDOB_BANK_CHANNELS,
                         u + k * PFCDOB_BANK_CHANNELS);
}
"""


def _build_bank(tmp_path, ctls, single):
    ex = render_bank_c(ctls, single_precision=single, date="2026-01-01")
    d = tmp_path / "bank"
    d.mkdir()
    for name, text in ex.files().items():
        (d / name).write_text(text)
    return _compile_bank(d, ex.files()), ex


def _compile_bank(d, names):
    """The bank's sources in ``d`` and the harness, as a shared library."""
    (d / "h.c").write_text(_HARNESS)
    lib = d / "libbank.so"
    srcs = [str(d / n) for n in names if n.endswith(".c")]
    proc = subprocess.run([CC, *ce.CFLAGS, "-fPIC", "-shared", f"-I{d}", str(d / "h.c"),
                           *srcs, "-o", str(lib)], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    return ctypes.CDLL(str(lib))


@needs_cc
@pytest.mark.parametrize("single", [False, True])
def test_each_channel_of_the_bank_is_its_single_export_bit_for_bit(tmp_path, single,
                                                                  bank_designs):
    """The same statements under prefixed names, compiled with the same flags: the bank's
    u[k] equals the single export of design k at every sample (random setpoints and
    measurements, 2000 samples, from a bumpless start)."""
    ctls = bank_designs()
    lib, _ = _build_bank(tmp_path, ctls, single)
    real = np.float32 if single else np.float64
    n, m = 2000, len(ctls)
    rng = np.random.default_rng(5)
    r = rng.uniform(0.0, 3.0, (n, m)).astype(real)
    y = rng.uniform(0.0, 3.0, (n, m)).astype(real)
    u0 = np.array([0.01, 0.02, 0.03, 0.015, 0.0], dtype=real)
    y0 = np.array([0.6, 1.1, 1.4, 0.9, 0.0], dtype=real)
    ptr = ctypes.c_void_p
    lib.h_init()
    lib.h_reset_at(ptr(u0.ctypes.data), ptr(y0.ctypes.data))
    u = np.zeros((n, m), dtype=real)
    lib.h_run(ctypes.c_long(n), ptr(r.ctypes.data), ptr(y.ctypes.data), ptr(u.ctypes.data))
    for k, c in enumerate(ctls):
        one = tmp_path / f"one{k}"
        ce.export_c(c, one, single_precision=single)
        host = ce.HostController(ce.build_host_library(one))
        host.reset(float(u0[k]), float(y0[k]))
        want = np.array([host.step(float(a), float(b)) for a, b in zip(r[:, k], y[:, k],
                                                                        strict=True)])
        assert np.array_equal(u[:, k].astype(float), want.astype(float)), k


@needs_cc
def test_the_bank_compiles_warning_free_and_calls_no_library(tmp_path, bank_designs):
    ex = render_bank_c(bank_designs(), date="2026-01-01")
    d = tmp_path / "b"
    d.mkdir()
    for name, text in ex.files().items():
        (d / name).write_text(text)
    nm = shutil.which("nm")
    for src in [n for n in ex.files() if n.endswith(".c")]:
        obj = d / (src + ".o")
        proc = subprocess.run([CC, *ce.CFLAGS, f"-I{d}", "-c", str(d / src), "-o", str(obj)],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        if nm and src != "pfcdob_bank.c":  # the bank calls its channels, nothing else
            assert subprocess.run([nm, "-u", str(obj)], capture_output=True,
                                  text=True).stdout.strip() == ""
    if nm:
        undefined = subprocess.run([nm, "-u", str(d / "pfcdob_bank.c.o")], capture_output=True,
                                   text=True).stdout
        assert set(re.findall(r"U (\w+)", undefined)) <= {
            f"pfcdob_c{k}_{f}" for k in range(5) for f in ("init", "step", "reset_at")}


@pytest.mark.skipif(ARM is None, reason="no arm-none-eabi-gcc")
def test_the_float_bank_for_the_cortex_m4_calls_no_library(tmp_path, bank_designs):
    ex = render_bank_c(bank_designs(), single_precision=True, date="2026-01-01")
    d = tmp_path / "m4"
    d.mkdir()
    for name, text in ex.files().items():
        (d / name).write_text(text)
    objs = []
    for src in [n for n in ex.files() if n.endswith(".c")]:
        obj = d / (src + ".o")
        proc = subprocess.run([ARM, *ce.CFLAGS, *ce.M4_FLAGS, f"-I{d}", "-c", str(d / src),
                               "-o", str(obj)], capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        objs.append(obj)
    nm = shutil.which("arm-none-eabi-nm")
    if nm:
        own = {f"pfcdob_c{k}_{f}" for k in range(5) for f in ("init", "step", "reset_at")}
        for obj in objs:
            names = set(re.findall(r"U (\w+)", subprocess.run(
                [nm, "-u", str(obj)], capture_output=True, text=True).stdout))
            assert names <= own, names


def test_bad_banks_are_one_clear_error():
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    with pytest.raises(ValueError, match="1 to 64"):
        render_bank_c([])
    with pytest.raises(ValueError, match="same ts"):
        render_bank_c([pfcdob.PFCDOB(m, TS, 0.1), pfcdob.PFCDOB(m, 0.001, 0.1)])


def test_export_c_writes_a_bank_from_design_files_or_one_design_repeated(tmp_path, capsys):
    from pfcdob.cli import main
    from pfcdob.modelio import Design, save_design

    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    save_design(a, Design(m, tclrt=0.1, dob=True, u_min=-0.4, u_max=0.18))
    save_design(b, Design(pfcdob.FOPDT(50.0, 0.4, 0.07), tclrt=0.08, dob=False, u_min=-0.4,
                          u_max=0.18))
    assert main(["export-c", "--bank", str(a), str(b), "--out", str(tmp_path / "o")]) == 0
    names = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert names == ["pfcdob_bank.c", "pfcdob_bank.h", "pfcdob_c0_ctl.c", "pfcdob_c0_ctl.h",
                     "pfcdob_c1_ctl.c", "pfcdob_c1_ctl.h"]
    want = render_bank_c([Design.controller(d) for d in (
        pfcdob.modelio.load_design(a), pfcdob.modelio.load_design(b))])
    got = (tmp_path / "o" / "pfcdob_c1_ctl.c").read_text()
    body = lambda t: t.split("*/", 1)[1]  # noqa: E731 - past the dated provenance comment
    assert body(got) == body(want.files()["pfcdob_c1_ctl.c"])
    assert main(["export-c", "--design", str(a), "--channels", "3", "--float", "--out",
                 str(tmp_path / "o3")]) == 0
    assert "PFCDOB_BANK_CHANNELS 3" in (tmp_path / "o3" / "pfcdob_bank.h").read_text()
    capsys.readouterr()
    for argv, match in (
            (["--bank", str(a), "--tclrt", "0.2"], "--tclrt: no effect with --bank"),
            (["--bank", str(a), "--channels", "2"], "--channels: no effect with --bank"),
            (["--design", str(a), "--channels", "0"], "--channels must be from 1 to 64"),
            (["--bank", str(a), str(tmp_path / "missing.toml")], "missing.toml")):
        assert main(["export-c", *argv, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert match in err and "\n" not in err, err
    # an existing bank is replaced only with --overwrite
    assert main(["export-c", "--bank", str(a), str(b), "--out", str(tmp_path / "o")]) == 2
    assert main(["export-c", "--bank", str(a), str(b), "--out", str(tmp_path / "o"),
                 "--overwrite"]) == 0


@needs_cc
def test_export_c_from_a_model_bank_designs_each_channel_from_its_own_model(tmp_path, capsys):
    """``--model BANK`` (identify --channels --save, with or without maps): channel k's C
    is the single export of the design on channel k's own model or map (the test builds
    each from the models it wrote), bit for bit over 1000 random samples from a bumpless
    start, with the shared design options; the bank's own options are refused."""
    from pfcdob.cli import main
    from pfcdob.modelio import save_model_bank
    from pfcdob.models import ModelMap

    a, b = pfcdob.FOPDT(52.8, 0.385, 0.068), pfcdob.FOPDT(45.0, 0.3, 0.07)
    models = [a, ModelMap([1.0, 3.0], [a, b]), pfcdob.FOPDT(50.0, 0.42, 0.06)]
    bank = tmp_path / "maps.toml"
    save_model_bank(bank, models)
    out = tmp_path / "o"
    assert main(["export-c", "--model", str(bank), "--tclrt", "0.08", "--u-min", "-0.4",
                 "--u-max", "0.18", "--schedule", "measurement", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "channel 1: model map of 2 levels" in said and "scheduled on the measurement" in said
    names = sorted(p.name for p in out.iterdir())
    assert "pfcdob_c2_ctl.c" in names and "pfcdob_c3_ctl.c" not in names
    assert "channel(s) 0, 2 hold one model (not scheduled)" in said
    for k, model in enumerate(("FOPDT K=52.8,", "model map of 2 levels", "FOPDT K=50.0,")):
        head = (out / f"pfcdob_c{k}_ctl.c").read_text().split("*/", 1)[0]
        assert f"model bank: {bank}" in head and f"model: {model}" in head, head
    lib = _compile_bank(out, names)
    n, m = 1000, len(models)
    rng = np.random.default_rng(7)
    r, y = rng.uniform(0.0, 3.0, (n, m)), rng.uniform(0.0, 3.0, (n, m))
    u0, y0 = np.array([0.01, 0.02, 0.0]), np.array([0.6, 1.1, 0.0])
    ptr = ctypes.c_void_p
    lib.h_init()
    lib.h_reset_at(ptr(u0.ctypes.data), ptr(y0.ctypes.data))
    u = np.zeros((n, m))
    lib.h_run(ctypes.c_long(n), ptr(r.ctypes.data), ptr(y.ctypes.data), ptr(u.ctypes.data))
    for k, model in enumerate(models):
        one = tmp_path / f"one{k}"
        ce.export_c(pfcdob.PFCDOB(model, TS, 0.08, u_min=-0.4, u_max=0.18,
                                  schedule="measurement"), one)
        host = ce.HostController(ce.build_host_library(one))
        host.reset(float(u0[k]), float(y0[k]))
        want = [host.step(float(p), float(q)) for p, q in zip(r[:, k], y[:, k], strict=True)]
        assert np.array_equal(u[:, k], want), k
    plain = tmp_path / "bank.toml"
    save_model_bank(plain, [a, b])
    for argv, match in (
            (["--model", str(bank), "--tclrt", "0.1", "--channels", "3"],
             "--channels: .* model bank of 3 channel"),
            (["--model", str(bank), "--tclrt", "0.1", "--save-design", str(tmp_path / "d.toml")],
             "--save-design: .* a design per channel"),
            (["--model", str(plain), "--tclrt", "0.1", "--schedule", "setpoint"],
             "--schedule: .* no model map"),
            (["--model", str(plain)], "--tclrt is required"),
            (["--model", str(plain), "--tclrt", "0.1", "--cutoff-hz", "-1"], "^channel 0: ")):
        assert main(["export-c", *argv, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert re.search(match, err.removeprefix("pfcdob export-c: error: ")) and \
            "\n" not in err, err
    assert not (tmp_path / "x").exists() and not (tmp_path / "d.toml").exists()


_QEMU_MAIN = r"""
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "pfcdob_bank.h"
#include "vectors.h"

extern void initialise_monitor_handles(void);
static struct pfcdob_bank b;
static char outbuf[8192];

int main(void)
{
    long k;
    int i;
    pfcdob_bank_real r[PFCDOB_BANK_CHANNELS], y[PFCDOB_BANK_CHANNELS], u[PFCDOB_BANK_CHANNELS];
    initialise_monitor_handles();
    setvbuf(stdout, outbuf, _IOFBF, sizeof outbuf);
    pfcdob_bank_init(&b);
    for (k = 0; k < N_SAMPLES; ++k) {
        for (i = 0; i < PFCDOB_BANK_CHANNELS; ++i) {
            r[i] = r_in[k * PFCDOB_BANK_CHANNELS + i];
            y[i] = y_in[k * PFCDOB_BANK_CHANNELS + i];
        }
        pfcdob_bank_step(&b, r, y, u);
        for (i = 0; i < PFCDOB_BANK_CHANNELS; ++i) {
            uint32_t w;
            memcpy(&w, &u[i], 4);
            printf("%08lx%c", (unsigned long)w, i + 1 < PFCDOB_BANK_CHANNELS ? ' ' : '\n');
        }
    }
    printf("done\n");
    fflush(stdout);
    exit(0);
}
"""


@pytest.mark.skipif(ARM is None or shutil.which("qemu-system-arm") is None,
                    reason="no arm-none-eabi-gcc or qemu-system-arm")
def test_the_float_bank_under_qemu_on_the_m4f_equals_the_host(tmp_path, bank_designs):
    """The float bank cross-compiled for the Cortex-M4F and run under qemu-system-arm
    (mps2-an386, semihosting) gives the host's inputs bit for bit: the same C on two IEEE
    machines with contraction off (as one channel's export, test_c_export.py)."""
    from pathlib import Path

    examples = Path(__file__).resolve().parents[1] / "examples" / "embedded" / "cortex_m"
    ctls = bank_designs()
    m, n = len(ctls), 300
    rng = np.random.default_rng(9)
    r = rng.uniform(0.0, 3.0, (n, m)).astype(np.float32)
    y = rng.uniform(0.0, 3.0, (n, m)).astype(np.float32)
    lib, ex = _build_bank(tmp_path, ctls, True)
    ptr = ctypes.c_void_p
    lib.h_init()
    host = np.zeros((n, m), dtype=np.float32)
    lib.h_run(ctypes.c_long(n), ptr(r.ctypes.data), ptr(y.ctypes.data), ptr(host.ctypes.data))
    d = tmp_path / "m4"
    d.mkdir()
    for name, text in ex.files().items():
        (d / name).write_text(text)

    def arr(a):
        return ", ".join(f"{float(v).hex()}f" for v in a.ravel())  # exact (C99 hex)
    (d / "vectors.h").write_text(f"#define N_SAMPLES {n}\nstatic const float r_in[] = "
                                 f"{{{arr(r)}}};\nstatic const float y_in[] = {{{arr(y)}}};\n")
    (d / "main.c").write_text(_QEMU_MAIN)
    elf = d / "bank.elf"
    srcs = [str(d / s) for s in ex.files() if s.endswith(".c")]
    proc = subprocess.run([ARM, *ce.M4_FLAGS, *ce.CFLAGS, f"-I{d}", str(d / "main.c"),
                           str(examples / "startup.c"), *srcs, "-T",
                           str(examples / "mps2_an386.ld"), "-nostartfiles",
                           "--specs=nano.specs", "--specs=rdimon.specs", "-o", str(elf)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    run = subprocess.run([shutil.which("qemu-system-arm"), "-M", "mps2-an386", "-nographic",
                          "-monitor", "none", "-serial", "none", "-semihosting-config",
                          "enable=on,target=native", "-kernel", str(elf)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[-1] == "done" and len(lines) == n + 1
    bits = np.array([[int(w, 16) for w in ln.split()] for ln in lines[:-1]], dtype=np.uint32)
    np.testing.assert_array_equal(bits.view(np.float32), host)
