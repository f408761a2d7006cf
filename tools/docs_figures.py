"""Measured figures of README.md and docs/, written by a program so they cannot go stale.

Every block between ``<!-- figures:NAME -->`` and ``<!-- /figures:NAME -->`` in
README.md and docs/*.md is the output of the function ``NAME`` below, run on
the virtual finger (seeded: the same numbers on every machine).

    PYTHONPATH=src python tools/docs_figures.py           # rewrite the blocks
    PYTHONPATH=src python tools/docs_figures.py --check   # exit 1 if a block is stale

tests/test_docs_figures.py runs the check, so a change of the code that moves a
figure fails the tests until this tool is run again.
"""

from __future__ import annotations

import argparse
import functools
import math
import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FILES = ("README.md", *(f"docs/{p.name}" for p in sorted((ROOT / "docs").glob("*.md"))))
BLOCK = re.compile(r"(<!-- figures:(\w+) -->\n)(.*?)(<!-- /figures:\2 -->)", re.S)


@functools.cache
def _tune():
    """``pfcdob tune --plant virtual --force 1,2`` as the CLI runs it (seed 0, 20 fingers)."""
    from pfcdob.finger import BalloonFinger
    from pfcdob.tuning import tune

    finger = BalloonFinger(seed=0)
    pop = [BalloonFinger(finger.params.sample(np.random.default_rng([0, i]), 0.2), seed=1 + i)
           for i in range(20)]
    return tune(finger, [1.0, 2.0], population=pop)


def _q(res, hz: float) -> float:
    c = res.cutoff
    return float(c.max_q_delta[np.argmin(np.abs(c.candidates - hz))])


def tune_readme() -> str:
    """The tune paragraph's figures in README.md."""
    res = _tune()
    v = res.chosen
    rule = res.cutoff_hz
    return (
        f"On the virtual finger at 1 and 2 N the |Q_d Δ| rule picks {rule:g} Hz (max "
        f"|Q_d Δ| {_q(res, rule):.3f}; the paper's 9.55 Hz gives {_q(res, 9.549):.2f} and "
        f"60 Hz {_q(res, 60.0):.2f}) and the T_CLRT rule {res.tclrt:g} s "
        f"({res.tclrt_note}). Verified in closed loop ({len(res.verdicts)} candidates, on "
        f"the finger and 20 fingers drawn about it), tune recommends **{v.candidate.label}**: "
        f"a step settles in {v.settling_time:.2f} s on average with {v.overshoot_pct:.1f} % "
        f"overshoot, the sinusoid's RMS error is {v.sine_rms:.3f} N, the input's std "
        f"{v.input_std:.2g} MPa, and {100 * v.population_failed:.0f} % of the population's "
        "runs fail.\n"
    )


def tune_plant_time() -> str:
    """docs/tuning.md, "Plant time": the plan and the plant time spent, phase by phase."""
    pt = _tune().plant_time
    return (f"On the virtual finger at `--force 1,2` with the defaults: planned at most "
            f"{pt['planned']:.0f} s, spent {pt['total']:.0f} s (step test {pt['step']:.0f}, "
            f"operating points and sine tests {pt['sines']:.0f}, T_CLRT trials "
            f"{pt['tclrt']:.0f}, verification {pt['verify']:.0f} s).\n")


def tune_doc() -> str:
    """docs/tuning.md, "On the virtual finger": the rules' figures and every verdict."""
    res = _tune()
    c = res.cutoff
    m = res.model
    cand = ", ".join(f"{q:.3f} ({fc:g} Hz)" for fc, q in zip(c.candidates, c.max_q_delta,
                                                            strict=True))
    osc = [t for t in res.trials if t.oscillatory]
    lines = [
        f"`pfcdob tune --plant virtual --force 1,2 --out DIR`: model K {m.gain:.3g} N/MPa, "
        f"T {m.time_constant:.3g} s, L {m.delay:.3g} s; worst `max |Q_d Δ|` per candidate "
        f"{cand}: the rule's **cutoff {res.cutoff_hz:g} Hz**. T_CLRT trials (PFC alone, "
        f"{len(res.trials)} steps): "
        + (f"{len(osc)} oscillatory" if osc else "none oscillatory")
        + f", the rule's **T_CLRT {res.tclrt:g} s** ({res.tclrt_note}).",
        "",
        f"Verification ({res.verification_note}):",
        "",
        "| candidate | verified | settling [s] | overshoot % | sinusoid RMS [N] | "
        "input std [MPa] | population failed | cost |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v in res.verdicts:
        mark = " **(design)**" if v is res.chosen else ""
        cost = "" if math.isnan(v.cost) else f"{v.cost:.2f}"
        figures = (f"{v.settling_time:.3f} | {v.overshoot_pct:.1f} | {v.sine_rms:.3f} | "
                   f"{v.input_std:.2g} | {100 * v.population_failed:.0f} %" if v.runs
                   else " | ".join(["not run"] * 5))
        lines.append(f"| {v.candidate.label}{mark} | {'yes' if v.verified else 'no'} | "
                     f"{figures} | {cost} |")
    rejected = [v for v in res.verdicts if not v.verified]
    if rejected:
        lines += ["", "Not verified: " + "; ".join(f"{v.candidate.label}: {', '.join(v.reasons)}"
                                                  for v in rejected) + "."]
    return "\n".join(lines) + "\n"


@functools.cache
def _hand():
    """``pfcdob hand --channels 4`` (seed 0, spread 0.1) as the CLI runs it."""
    from pfcdob.hand.experiment import coupling_experiment

    return coupling_experiment(4)


def supply_table() -> str:
    """docs/hand.md: the supply's parameters, their values and their stories."""
    from pfcdob.hand.supply import SUPPLY_TABLE, SupplyParams

    sp = SupplyParams()
    rows = ["| parameter | value | unit | source | why |", "|---|---|---|---|---|"]
    rows += [f"| `{k}` | {getattr(sp, k):g} | {u} | {src} | {why} |"
             for k, (u, src, why) in SUPPLY_TABLE.items()]
    return "\n".join(rows) + "\n"


def hand_coupling() -> str:
    """docs/hand.md: the coupling experiment's figures (``pfcdob hand --channels 4``)."""
    x = _hand()
    d = x.to_dict()
    lines = ["| hand | controller | held fingers' largest deviation [N] (mean of the four) | "
             "grasp settling, slowest finger [s] |", "|---|---|---|---|"]
    for where, block in (("coupled", d), ("uncoupled", d["uncoupled"])):
        for name, label in (("pfc", "PFC"), ("pfc_dob", "PFC+DOB")):
            dev = block["coupling"][name]["max_deviation"]
            st = block["grasp"][name]["settling_time"]
            lines.append(f"| {where} | {label} | {max(dev):.3f} ({sum(dev) / len(dev):.3f}) | "
                         f"{max(st):.3f} |")
    c = d["coupling"]
    ratio = (sum(c["pfc_dob"]["max_deviation"]) / sum(c["pfc"]["max_deviation"]))
    peaks = [x["peak"] for m in d["models"] for x in m["coupling"]]
    lines += ["", f"The supply's lowest pressure over the experiment: "
              f"{d['supply']['min_pressure']:.3f} MPa (set {d['supply']['p_set']:g}). "
              f"With the DOB the held fingers' largest deviation is {100 * ratio:.0f} % of "
              f"PFC's. Each finger's step test (a 0.05 MPa pulse from zero force, the others "
              f"held at 1 N) moved the others by {min(peaks):+.3f} to {max(peaks):+.3f} N "
              "(smoothed over 50 ms; the sensor noise is 0.01 N). Holding 1 N before the "
              "first step, the supply stood at "
              + " and ".join(f"{1000 * (d['supply']['p_set'] - np.mean(s[:900])):.1f} kPa "
                             f"under its set pressure with {label}"
                             for label, s in (("PFC", x.traces["coupled"]["pfc_supply"]),
                                              ("PFC+DOB",
                                               x.traces["coupled"]["pfc_dob_supply"])))
              + " (the input's chatter: every upward wiggle of an outlet draws air)."]
    return "\n".join(lines) + "\n"


def finger_table() -> str:
    """docs/finger.md: the shipped finger's parameter table and derived figures."""
    from pfcdob.finger import format_parameter_table

    return format_parameter_table().rstrip("\n") + "\n"


def dob_amplifies() -> str:
    """docs/algorithms.md: where |1 - Q e^{-jwL}| first exceeds 1 with the paper's Q."""
    from pfcdob.sweep import nominal_model

    def first(L: float) -> float:
        f = np.linspace(0.01, 50.0, 500001)
        s = 2j * np.pi * f
        wc = 60.0
        q = wc * wc / (s * s + 2.0 * 0.7071067811865476 * wc * s + wc * wc)
        return float(f[np.argmax(np.abs(1.0 - q * np.exp(-s * L)) > 1.0)])

    L = nominal_model(0.002)[2]
    return (f"it exceeds 1 from {first(0.01):.1f} Hz at L = 10 ms, {first(0.044):.1f} Hz at "
            f"44 ms and {first(L):.1f} Hz at {1e3 * L:.0f} ms (the calibrated finger's "
            "identified delay),\n")


def identification_transient() -> str:
    """docs/algorithms.md: the initial-transient fit on a finger not at rest."""
    from pfcdob.finger import BalloonFinger
    from pfcdob.identify import fit_fopdt, step_test

    d = step_test(BalloonFinger(seed=3), 0.02, u0=0.02, t_step=0.5, settle=0.0)
    with_t = fit_fopdt(d.t, d.u, d.y)
    without = fit_fopdt(d.t, d.u, d.y, initial_transient=False)
    r = step_test(BalloonFinger(seed=3), 0.02, u0=0.02, t_step=0.5, settle=5.0)
    rest = fit_fopdt(r.t, r.u, r.y)
    flag = ("which the residual checks flag" if without.warnings else
            "which no check flags")
    return (f"it gives K = {with_t.gain:.1f} N/MPa against {rest.gain:.1f} from rest "
            f"({100 * (with_t.gain / rest.gain - 1):+.0f} %); without it K = "
            f"{without.gain:.1f}, L = {1e3 * without.delay:.0f} ms (R^2 = "
            f"{without.to_dict()['r2']:.3f}), {flag}.\n")


def identification_residuals() -> str:
    """docs/algorithms.md: the residual statistics of the shipped finger's step tests."""
    from pfcdob.finger import BalloonFinger, FingerParams
    from pfcdob.identify import fit_fopdt, step_test

    def fit(finger: BalloonFinger):
        d = step_test(finger, 0.05)
        return fit_fopdt(d.t, d.u, d.y)

    f0 = fit(BalloonFinger(seed=0))
    c = f0.checks
    quiet = fit(BalloonFinger(seed=0, noise_std=0.001, adc_step=0.000488281))
    q = quiet.checks
    seeds = sum(bool(fit(BalloonFinger(seed=i)).warnings) for i in range(3))
    mc = sum(bool(fit(BalloonFinger(FingerParams().sample(np.random.default_rng(i), 0.2),
                                    seed=i)).warnings) for i in range(12))
    return (f"The nominal finger's default step test (0.05 MPa, 3 s) has `rms/sigma` = "
            f"{c['residual_ratio']:.2f}, `r1` = {c['residual_r1']:.2f} and `e` = "
            f"{100 * c['residual_excess'] / c['amplitude']:.1f} % of its "
            f"{c['amplitude']:.1f} N response: {'a finding' if f0.warnings else 'no finding'} "
            f"(seeds 0-2: {seeds} with findings; 12 fingers drawn about it: {mc}). A sensor "
            f"10x less noisy (and a 10x finer ADC) exposes the "
            f"{100 * q['residual_excess'] / q['amplitude']:.1f} % structure error as "
            f"`rms/sigma` = {q['residual_ratio']:.1f} and `r1` = {q['residual_r1']:.2f}, "
            + ("which the 2 % gate keeps from becoming a finding.\n" if not quiet.warnings
               else "a finding.\n"))


def strict_amplitude() -> str:
    """docs/algorithms.md: a step test beyond the regulator's range."""
    from pfcdob.finger import BalloonFinger
    from pfcdob.identify import fit_fopdt, step_test
    from pfcdob.sweep import nominal_model

    f = BalloonFinger(seed=0)
    d = step_test(f, 5.0)
    fit = fit_fopdt(d.t, d.u, d.y, u_limits=(f.u_min, f.u_max))
    return (f"(5 MPa is beyond the regulator's {f.u_max:.3f} MPa: K = {fit.gain:.2f} N/MPa "
            f"instead of about {nominal_model(0.002)[0]:.0f}).\n")


@functools.cache
def _reproduce() -> dict:
    """metrics.json of the default ``pfcdob reproduce`` (no figures)."""
    import tempfile

    from pfcdob.paper.config import ExperimentConfig
    from pfcdob.paper.experiments import run_reproduce

    with tempfile.TemporaryDirectory() as d:
        return run_reproduce(ExperimentConfig(), d, figures=False).metrics


def finger_o3() -> str:
    """docs/finger.md: the O3 bullet, from the reproduction's O3 readings."""
    o3 = _reproduce()["o3"]
    rows = o3["tclrt"]
    tcs = sorted(rows, key=float)
    osc = [tc for tc in tcs if any(r["oscillatory"] for r in rows[tc])]
    ripple = max(r["ripple"] for tc in tcs for r in rows[tc]) / o3["noise_std"]
    std = {tc: float(np.mean([r["input_std"] for r in rows[tc]])) for tc in tcs}
    held = ("holds in neither reading" if not (o3["deterministic"] or o3["noise"]) else
            "holds in the " + " and ".join(k for k in ("deterministic", "noise") if o3[k])
            + " reading")
    return (f"- **O3 {held}.** "
            + (f"No step is oscillatory at any T_CLRT down to {float(tcs[0]):g} s"
               if not osc else f"Steps oscillate at T_CLRT {', '.join(osc)} s")
            + f", and the force ripple stays within {ripple:.1f}x the sensor noise: the "
            f"input's standard deviation grows as T_CLRT falls (about "
            f"{std[tcs[0]] / std[tcs[-1]]:.1f}x from {float(tcs[-1]):g} to {float(tcs[0]):g} "
            "s), but the balloon's fill time filters it before it reaches the force. The "
            "report shows both readings.\n")


def finger_dob() -> str:
    """docs/finger.md: the PFC+DOB bullet, from the reproduction's metrics."""
    m = _reproduce()
    st = m["step"]
    ov = {c: [st[k][c]["overshoot_pct"] for k in st] for c in ("pfc", "pfc_dob")}
    settle = {c: [st[k][c]["settling_time"] for k in st] for c in ("pfc", "pfc_dob")}
    every = all(v is not None and math.isfinite(v) for v in settle["pfc_dob"])
    sooner = np.mean(settle["pfc_dob"]) < np.mean(settle["pfc"]) if every else False
    sin = m["sinusoid"]["pfc_dob"]["max_error"] / m["sinusoid"]["pfc"]["max_error"]
    ref = float(m["step_references"][m["prediction_experiment"].split("_")[-1]]) \
        if m.get("prediction_experiment") else 2.0
    o2 = {c: 100 * abs(m["prediction"][c]["model_output_final_error"]) / ref
          for c in ("pfc", "pfc_dob")}
    return (
        "- **PFC+DOB (a prediction, measured, not tuned).** With the paper's Q (60 rad/s) "
        f"PFC+DOB {'settles on every step' if every else 'does not settle on every step'}"
        + (", sooner than PFC alone" if sooner else "")
        + f" (mean {np.mean(settle['pfc_dob']):.2f} s against {np.mean(settle['pfc']):.2f} "
        f"s; the paper's 0.7 s): it overshoots more ({min(ov['pfc_dob']):.0f}-"
        f"{max(ov['pfc_dob']):.0f} % against {min(ov['pfc']):.0f}-{max(ov['pfc']):.0f} %), "
        f"and the ±5 % band waits for the overshoot to decay. Its sinusoid error is "
        f"{100 * sin:.0f} % of PFC's (the paper: \"over 40 %\" less), and its model output "
        f"coincides with the measurement (O2's error falls from {o2['pfc']:.1f} % to "
        f"{o2['pfc_dob']:.2f} % of the step). The report gives every number beside the "
        "paper's, and the fraction of a population of 1000 fingers about the experiment "
        "plant on which the DOB helps.\n")


class Unavailable(Exception):
    """A block whose tool is not installed here (it is left as it is, and said so)."""


def _arm_version() -> str:
    import subprocess

    return subprocess.run(["arm-none-eabi-gcc", "-dumpversion"], capture_output=True,
                          text=True, check=True).stdout.strip()


#: blocks whose figures depend on a tool's version: checked only with the version they name
VERSIONED = {"embedded_sizes": lambda: f"arm-none-eabi-gcc {_arm_version()},",
             "embedded_instructions": lambda: f"arm-none-eabi-gcc {_arm_version()}, `-O2`, "
             f"float; qemu-system-arm {_qemu_version()}",
             "readme_c_size": lambda: f"arm-none-eabi-gcc {_arm_version()}:"}


#: the timing harness of :func:`_m4_instructions`: SysTick on the processor clock around
#: STEPS calls of STEP, around the same loop without it, and around 40 000 nops
_M4_MAIN = r"""
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include HEADER
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
extern void initialise_monitor_handles(void);
static volatile REAL sink;
static STATE s;
static uint32_t now(void) { return SYST_CVR; }
static uint32_t since(uint32_t t0) { return (t0 - SYST_CVR) & 0xFFFFFFu; }
static void __attribute__((noinline)) nops(void) { __asm volatile(".rept 4000\n nop\n .endr"); }
int main(void)
{
    long k; int i; uint32_t t, empty, full, n_nops;
    REAL r[CHANNELS], y[CHANNELS], u[CHANNELS];
    initialise_monitor_handles();
    INIT;
    for (i = 0; i < CHANNELS; ++i) { r[i] = (REAL)1.5; y[i] = (REAL)0.2 * (REAL)i; u[i] = 0; }
    SYST_RVR = 0xFFFFFFu; SYST_CVR = 0; SYST_CSR = 5u;
    while (SYST_CVR == 0) {}
    t = now();
    for (k = 0; k < STEPS; ++k) { y[0] += (REAL)0.001; sink = u[0]; }
    empty = since(t);
    t = now();
    for (k = 0; k < STEPS; ++k) { y[0] += (REAL)0.001; STEP; sink = u[0]; }
    full = since(t);
    t = now();
    for (i = 0; i < 10; ++i) nops();
    n_nops = since(t);
    printf("%lu %lu %lu\n", (unsigned long)empty, (unsigned long)full, (unsigned long)n_nops);
    fflush(stdout);
    exit(0);
}
"""


def _qemu_version() -> str:
    import subprocess

    if not shutil.which("qemu-system-arm"):
        raise Unavailable("qemu-system-arm (Debian: qemu-system-arm)")
    out = subprocess.run(["qemu-system-arm", "--version"], capture_output=True, text=True,
                         check=True).stdout
    return out.split("version", 1)[1].split()[0]


def _m4_instructions(files: dict[str, str], bank: int | None, single: bool,
                     steps: int = 2000) -> float:
    """Instructions executed by one step of an export on the Cortex-M4F, measured under
    ``qemu-system-arm -icount shift=0`` (the virtual clock advances one ns per
    instruction, so SysTick, on the 25 MHz processor clock, ticks once per 40
    instructions executed): the ticks of ``steps`` steps less those
    of the same loop without the step, in instructions per tick as 40 000 nops measure
    them (ten calls of a block of 4000)."""
    import shutil
    import subprocess
    import tempfile

    from pfcdob.hw import c_export as ce

    if not (shutil.which("arm-none-eabi-gcc") and shutil.which("qemu-system-arm")):
        raise Unavailable("arm-none-eabi-gcc and qemu-system-arm (Debian: gcc-arm-none-eabi,"
                          " qemu-system-arm)")
    real = "float" if single else "double"
    if bank is None:
        defs = {"HEADER": '"pfcdob_ctl.h"', "STATE": "struct pfcdob_state", "CHANNELS": "1",
                "INIT": "pfcdob_init(&s)", "STEP": "u[0] = pfcdob_step(&s, r[0], y[0])"}
    else:
        defs = {"HEADER": '"pfcdob_bank.h"', "STATE": "struct pfcdob_bank",
                "CHANNELS": str(bank), "INIT": "pfcdob_bank_init(&s)",
                "STEP": "pfcdob_bank_step(&s, r, y, u)"}
    examples = ROOT / "examples" / "embedded" / "cortex_m"
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for name, text in files.items():
            (d / name).write_text(text)
        (d / "main.c").write_text("".join(
            f"#define {k} {v}\n" for k, v in {**defs, "REAL": real,
                                                "STEPS": str(steps)}.items()) + _M4_MAIN)
        elf = d / "t.elf"
        srcs = [str(d / n) for n in files if n.endswith(".c")]
        build = subprocess.run(["arm-none-eabi-gcc", *ce.M4_FLAGS, *ce.CFLAGS, f"-I{d}",
                                str(d / "main.c"), str(examples / "startup.c"), *srcs, "-T",
                                str(examples / "mps2_an386.ld"), "-nostartfiles",
                                "--specs=nano.specs", "--specs=rdimon.specs", "-o", str(elf)],
                               capture_output=True, text=True)
        if build.returncode:
            raise RuntimeError(build.stderr)
        out = subprocess.run(["qemu-system-arm", "-M", "mps2-an386", "-nographic", "-monitor",
                              "none", "-serial", "none", "-icount", "shift=0",
                              "-semihosting-config", "enable=on,target=native", "-kernel",
                              str(elf)], capture_output=True, text=True, timeout=120,
                             check=True).stdout
    empty, full, nops = (int(v) for v in out.split())
    return (full - empty) * (40000 / nops) / steps


def embedded_instructions() -> str:
    """docs/embedded.md: instructions per step on the Cortex-M4F, one channel and banks."""
    from pfcdob.finger import BalloonFinger
    from pfcdob.hw import c_export as ce
    from pfcdob.hw.c_bank import render_bank_c
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.sweep import nominal_model

    f = BalloonFinger()
    m = FOPDT(*nominal_model(0.002)).rounded(0.002)

    def ctl(dob: bool = True) -> PFCDOB:
        return PFCDOB(m, 0.002, 0.1, cutoff_hz=60.0 / (2.0 * math.pi), dob=dob,
                      u_min=f.u_min, u_max=f.u_max)

    rows = []
    for label, dob in (("PFC+DOB, float, `pfcdob_step`", True), ("PFC, float", False)):
        ex = ce.render_c(ctl(dob), single_precision=True, date="2026-01-01")
        n = _m4_instructions(ex.files(), None, True)
        rows.append(f"| {label} | 1 | {n:.0f} | {n:.0f} |")
    for channels in (1, 4, 16):
        ex = render_bank_c([ctl() for _ in range(channels)], single_precision=True,
                           date="2026-01-01")
        n = _m4_instructions(ex.files(), channels, True)
        rows.append(f"| PFC+DOB, float, `pfcdob_bank_step` | {channels} | {n:.0f} | "
                    f"{n / channels:.0f} |")
    return (f"Instructions executed per step on the Cortex-M4F (arm-none-eabi-gcc "
            f"{_arm_version()}, `-O2`, float; qemu-system-arm {_qemu_version()} "
            "`-icount shift=0`, the reproduction's design as above): measured by "
            "`tools/docs_figures.py`, which times 2000 steps with SysTick (in instructions "
            "under `-icount`, calibrated on 40 000 nops) less the same loop without the "
            "step.\n\n"
            "| export | channels | instructions per step | per channel |\n|---|---|---|---|\n"
            + "\n".join(rows) + "\n")


def readme_c_size() -> str:
    """README.md's C export paragraph: flash and RAM of the PFC+DOB float row of
    :func:`embedded_sizes` (the same table)."""
    row = _c_rows()["PFC+DOB, float"]
    return (f"takes {row['text']} B of flash and {row['state']} B of RAM in single "
            f"precision (PFC+DOB on the reproduction's design, arm-none-eabi-gcc "
            f"{_arm_version()}: docs/embedded.md)\n")


@functools.cache
def _c_rows() -> dict[str, dict[str, int]]:
    """``arm-none-eabi-size`` figures of the unscheduled exports, by row label."""
    import shutil
    import tempfile

    from pfcdob.finger import BalloonFinger
    from pfcdob.hw import c_export as ce
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.sweep import nominal_model

    if not (shutil.which("arm-none-eabi-gcc") and shutil.which("arm-none-eabi-size")):
        raise Unavailable("arm-none-eabi-gcc (Debian: gcc-arm-none-eabi)")
    f = BalloonFinger()
    m = FOPDT(*nominal_model(0.002)).rounded(0.002)
    rows = {}
    with tempfile.TemporaryDirectory() as d:
        for label, dob, single in (("PFC+DOB, float", True, True), ("PFC, float", False, True),
                                   ("PFC+DOB, double", True, False)):
            ctl = PFCDOB(m, 0.002, 0.1, cutoff_hz=60.0 / (2.0 * math.pi), dob=dob,
                         u_min=f.u_min, u_max=f.u_max)
            out = Path(d) / label.replace(", ", "_").replace("+", "")
            ce.export_c(ctl, out, single_precision=single, date="2026-01-01")
            rows[label] = ce.target_size(out, out / "size")
    return rows


def embedded_sizes() -> str:
    """docs/embedded.md: flash, RAM and stack on a Cortex-M4F of the reproduction's design."""
    import shutil
    import tempfile

    from pfcdob.finger import BalloonFinger
    from pfcdob.hw import c_export as ce
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.sweep import nominal_model

    if not (shutil.which("arm-none-eabi-gcc") and shutil.which("arm-none-eabi-size")):
        raise Unavailable("arm-none-eabi-gcc (Debian: gcc-arm-none-eabi)")
    version = _arm_version()
    f = BalloonFinger()
    m = FOPDT(*nominal_model(0.002)).rounded(0.002)
    rows = []
    for label, sz in _c_rows().items():
        flash = f"{sz['text']} B" + ("" if "float" in label else
                                     " + about 2 KB of libgcc's software double")
        rows.append(f"| {label} | {flash} | {sz['state']} B | {sz['stack']} B |")
    with tempfile.TemporaryDirectory() as d:
        mm, levels = _finger_map()
        for single in (True, False):
            ctl = PFCDOB(mm, 0.002, 0.1, cutoff_hz=60.0 / (2.0 * math.pi), u_min=f.u_min,
                         u_max=f.u_max)
            out = Path(d) / f"sched{int(single)}"
            ex = ce.render_c(ctl, single_precision=single, date="2026-01-01")
            ce.write_export(ex, out)
            sz = ce.target_size(out, out / "size")
            table = ex.table_reals * (4 if single else 8)
            flash = f"{sz['text']} B (the table {table} B)" + (
                "" if single else " + libgcc's software double")
            rows.append(f"| PFC+DOB scheduled over the {levels}-level map, "
                        f"{'float' if single else 'double'} | {flash} | {sz['state']} B | "
                        f"{sz['stack']} B |")
    return (f"Size on a Cortex-M4F (arm-none-eabi-gcc {version}, `-O2`, `arm-none-eabi-size`; "
            "the reproduction's design: "
            f"FOPDT with a {m.delay_samples(0.002)}-sample delay, DOB at 60 rad/s, input "
            "limits; `python benchmarks/bench_c.py` prints the same; the scheduled rows: "
            "the map of the nominal finger's staircase, `pfcdob identify --virtual "
            "--staircase 0.02,0.04,0.06,0.08`, its table of designs 32 per interval):\n\n"
            "| export | flash (code + constants) | RAM (`struct pfcdob_state`) | stack of the "
            "step |\n|---|---|---|---|\n" + "\n".join(rows) + "\n")


def analysis_margins() -> str:
    """docs/analysis.md: the loop margins of the shipped designs on the identified model."""
    from pfcdob.analysis import loop
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.sweep import nominal_model

    m = FOPDT(*nominal_model(0.002)).rounded(0.002)
    rows = []
    for label, kw in (("PFC, T_CLRT 0.1 s", {"dob": False}),
                      ("PFC+DOB, T_CLRT 0.1 s, Q 9.549 Hz (eq. 11 as printed)",
                       {"cutoff_hz": 9.549}),
                      ("PFC+DOB, T_CLRT 0.1 s, Q 60 Hz", {"cutoff_hz": 60.0}),
                      ("PFC+DOB, T_CLRT 0.1 s, Q 2 Hz", {"cutoff_hz": 2.0})):
        a = loop(PFCDOB(m, 0.002, 0.1, **kw), m).to_dict()

        def f(v: float | None, fmt: str) -> str:
            return "none" if v is None else format(v, fmt)

        rows.append(f"| {label} | {'yes' if a['stable'] else 'no'} | "
                    f"{f(a['gain_margin_db'], '.1f')} | {f(a['phase_margin_deg'], '.1f')} | "
                    f"{f(a['delay_margin_ms'], '.0f')} | {a['ms']:.2f} | {a['mt']:.2f} | "
                    f"{a['disk_margin']:.2f} |")
    return (f"On the identified model (K {m.gain:.3g} N/MPa, T {m.time_constant:.3g} s, "
            f"L {1e3 * m.delay:.0f} ms):\n\n"
            "| design | stable | GM [dB] | PM [deg] | delay margin [ms] | Ms | Mt | disk "
            "margin |\n|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")


def small_signal_gain() -> str:
    """docs/analysis.md: linearize's gain with and without friction, beside the staircase."""
    import dataclasses

    from pfcdob.finger import BalloonFinger, FingerParams
    from pfcdob.staircase import identify_staircase, staircase_test

    p = FingerParams()
    forces = (1.0, 2.0, 3.0)
    rows = []
    for label, params in (("`linearize(F)` (1 % steps), the shipped finger", p),
                          ("`linearize(F)` (1 % steps), `friction_force = 0`",
                           dataclasses.replace(p, friction_force=0.0))):
        f = BalloonFinger(params, seed=0)
        rows.append(f"| {label} | " + " | ".join(f"{f.linearize(F).gain:.1f}"
                                                   for F in forces) + " |")
    f = BalloonFinger(seed=0)
    d = staircase_test(f, (0.02, 0.04, 0.06, 0.08), hold=3.0)
    mm = identify_staircase(d.t, d.u, d.y).model_map()
    rows.append("| the staircase's map (0.02 MPa steps, up and down, `pfcdob identify "
                "--staircase`) | " + " | ".join(f"{mm.at(F).gain:.1f}" for F in forces) + " |")
    return ("| gain K [N/MPa] at | 1 N | 2 N | 3 N |\n|---|---|---|---|\n"
            + "\n".join(rows) + "\n")


@functools.cache
def _finger_map():
    """The nominal finger's staircase map (as identify --staircase, and reproduce, get it)."""
    from pfcdob.paper.config import ExperimentConfig
    from pfcdob.paper.experiments import STAIRCASE_HOLD, STAIRCASE_LEVELS
    from pfcdob.staircase import identify_staircase, staircase_test

    d = staircase_test(ExperimentConfig().make_plant(), STAIRCASE_LEVELS, hold=STAIRCASE_HOLD)
    mm = identify_staircase(d.t, d.u, d.y).model_map()
    return mm, len(mm.forces)


def _finger_curve():
    """The nominal finger's static characteristic from its ramp (aligned by T + L)."""
    from pfcdob.models import FOPDT
    from pfcdob.paper.config import ExperimentConfig
    from pfcdob.staircase import static_map, static_map_test
    from pfcdob.sweep import nominal_model

    cfg = ExperimentConfig()
    model = FOPDT(*nominal_model(cfg.ts))
    nominal = cfg.make_plant()
    d = static_map_test(nominal, 0.98 * nominal.u_max)
    sm = static_map(d.t, d.u, d.y, lag=model.time_constant + model.delay)
    return cfg, model, sm


def input_linearization() -> str:
    """docs/identification.md: PFC(+DOB) behind the inverse static curve, beside the plain,
    on the experiment plant, the nominal finger and the finger made a Hammerstein plant."""
    import dataclasses

    from pfcdob import metrics
    from pfcdob.finger import BalloonFinger
    from pfcdob.linearization import InputLinearized
    from pfcdob.loop import simulate
    from pfcdob.paper.experiments import _plan
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.staircase import static_map, static_map_test

    cfg, model, sm = _finger_curve()
    plan = _plan(cfg)
    T = model.time_constant
    hammer = dataclasses.replace(cfg.nominal_params(), creep_fraction=0.0, tau_bal_lo=T,
                                 tau_bal_hi=T)
    rows = []
    for where, plant, curve in (
            ("experiment plant", cfg.make_experiment_plant(), sm),
            ("nominal finger", cfg.make_plant(), sm),
            (f"finger without creep, tau_bal = {T:.3g} s", BalloonFinger(hammer, seed=cfg.seed),
             None)):
        if curve is None:  # its own ramp
            d = static_map_test(plant, 0.98 * plant.u_max)
            curve = static_map(d.t, d.u, d.y, lag=model.time_constant + model.delay)
        u, f = curve.characteristic()
        lim = dict(u_min=plant.u_min, u_max=plant.u_max)
        for dob in (False, True):
            kw = dict(cutoff_hz=cfg.cutoff_hz) if dob else {}
            name = "PFC+DOB" if dob else "PFC"
            for label, ctl in (
                    ("one FOPDT", PFCDOB(model, cfg.ts, cfg.tclrt, dob=dob, **lim, **kw)),
                    ("inverse curve", InputLinearized.design(
                        u, f, model, cfg.ts, cfg.tclrt, dob=dob, **lim, **kw))):
                settle, over, sin = [], [], None
                for exp, ref, duration in plan:
                    r = simulate(ctl, plant, ref, duration, preview=cfg.preview_for(exp))
                    if exp == "sinusoid":
                        sin = metrics.tracking_metrics(r.t, r.r, r.y,
                                                       skip=1.0 / cfg.sinusoid_frequency)
                        continue
                    m = metrics.step_metrics(r.t, r.r, r.y)
                    settle.append(f"{m['settling_time']:.2f}")
                    over.append(f"{m['overshoot_pct']:.1f}")
                rows.append(f"| {where} | {name} | {label} | {' / '.join(settle)} s | "
                            f"{' / '.join(over)} % | {sin['max_error']:.3f} N |")
    fp = cfg.nominal_params()
    p0 = fp.p0  # u = p0 - p: u = 0 is zero force, u_max the largest pressure drop
    nominal = cfg.make_plant()
    tau0, tau1 = fp.tau_balloon(p0), fp.tau_balloon(p0 - nominal.u_max)
    return ("| plant | controller | model | settling 1 / 2 / 3 N | overshoot 1 / 2 / 3 N | "
            "sinusoid max error |\n|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
            f"The nominal finger's balloon time constant (`FingerParams.tau_balloon`) is "
            f"{tau0:.3f} s at zero force (u = 0) and {tau1:.3f} s at u_max; "
            f"{100 * fp.creep_fraction:.1f} % of its force creeps with a {fp.tau_creep:g} s "
            "time constant. The last rows' finger has no creep and the model's time constant "
            "at every pressure; its rows use the curve of its own ramp.\n")


def margins_worked() -> str:
    """docs/algorithms.md §4.4: the loop margins at 2 N on the finger's small-signal model."""
    from pfcdob.analysis import loop
    from pfcdob.finger import BalloonFinger
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB
    from pfcdob.sweep import nominal_model

    m = FOPDT(*nominal_model(0.002)).rounded(0.002)
    plant = BalloonFinger(seed=0).linearize(2.0)
    rows = []
    for label, kw in (("PFC alone", {"dob": False}), ("PFC+DOB, Q 2 Hz", {"cutoff_hz": 2.0}),
                      ("PFC+DOB, Q 9.549 Hz (60 rad/s)", {"cutoff_hz": 9.549}),
                      ("PFC+DOB, Q 60 Hz", {"cutoff_hz": 60.0})):
        a = loop(PFCDOB(m, 0.002, 0.1, **kw), plant).to_dict()
        gm = "inf" if a["gain_margin_db"] is None else f"{a['gain_margin_db']:.1f}"
        pm = "none" if a["phase_margin_deg"] is None else f"{a['phase_margin_deg']:.1f}"
        dm = "none" if a["delay_margin_ms"] is None else f"{a['delay_margin_ms']:.0f}"
        rows.append(f"| {label} | {'yes' if a['stable'] else 'no'} | {gm} | {pm} | {dm} | "
                    f"{a['ms']:.2f} | {a['disk_margin']:.2f} |")
    return (f"Model K {m.gain:.3g} N/MPa; plant at 2 N: K {plant.gain:.3g} N/MPa, T "
            f"{plant.time_constant:.3g} s, L {1e3 * plant.delay:.0f} ms; T_CLRT 0.1 s.\n\n"
            "| design | stable | GM [dB] | PM [deg] | delay margin [ms] | Ms | disk margin |"
            "\n|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")


GENERATORS: dict[str, Callable[[], str]] = {
    "margins_worked": margins_worked,
    "small_signal_gain": small_signal_gain,
    "input_linearization": input_linearization,
    "analysis_margins": analysis_margins,
    "embedded_sizes": embedded_sizes,
    "embedded_instructions": embedded_instructions,
    "finger_o3": finger_o3,
    "finger_dob": finger_dob,
    "dob_amplifies": dob_amplifies,
    "identification_transient": identification_transient,
    "identification_residuals": identification_residuals,
    "strict_amplitude": strict_amplitude,
    "tune_readme": tune_readme,
    "tune_doc": tune_doc,
    "tune_plant_time": tune_plant_time,
    "readme_c_size": readme_c_size,
    "finger_table": finger_table,
    "supply_table": supply_table,
    "hand_coupling": hand_coupling,
}


SKIPPED: list[str] = []


def render(text: str, check: bool = False, only: set[str] | None = None) -> str:
    """``text`` with every figures block regenerated (blocks whose tool is missing kept;
    with ``check``, also versioned blocks written with another version of their tool;
    with ``only``, the blocks of those names alone)."""
    def fill(m: re.Match[str]) -> str:
        name = m.group(2)
        if name not in GENERATORS:
            raise SystemExit(f"unknown figures block {name!r}")
        if only is not None and name not in only:
            return m.group(0)
        try:
            if check and name in VERSIONED:
                if not shutil.which("arm-none-eabi-gcc"):
                    raise Unavailable("arm-none-eabi-gcc (Debian: gcc-arm-none-eabi)")
                if VERSIONED[name]() not in m.group(3):
                    raise Unavailable(f"{VERSIONED[name]().rstrip(',')} (written with another)")
            return m.group(1) + GENERATORS[name]() + m.group(4)
        except Unavailable as exc:
            SKIPPED.append(f"{name} (needs {exc})")
            return m.group(0)

    return BLOCK.sub(fill, text)


def main(argv: list[str] | None = None) -> int:
    """Rewrite (or with ``--check``, check) the figures blocks; the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a block is stale")
    ap.add_argument("--only", default=None,
                    help="comma-separated block names: regenerate (or check) those alone")
    args = ap.parse_args(argv)
    SKIPPED.clear()
    only = None if args.only is None else set(args.only.split(","))
    if only is not None and not only <= set(GENERATORS):
        raise SystemExit(f"unknown figures block(s): {', '.join(sorted(only - set(GENERATORS)))}")
    stale = []
    for rel in FILES:
        path = ROOT / rel
        text = path.read_text(encoding="utf-8")
        if not BLOCK.search(text):
            continue
        new = render(text, check=args.check, only=only)
        if new != text:
            stale.append(rel)
            if not args.check:
                path.write_text(new, encoding="utf-8")
    if args.check and stale:
        print(f"stale figures in {', '.join(stale)}: run tools/docs_figures.py", file=sys.stderr)
        return 1
    print(("stale: " if args.check else "updated: ") + (", ".join(stale) or "none"))
    if SKIPPED:
        print("not generated here: " + ", ".join(SKIPPED), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
