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
        lines.append(f"| {v.candidate.label}{mark} | {'yes' if v.verified else 'no'} | "
                     f"{v.settling_time:.3f} | {v.overshoot_pct:.1f} | {v.sine_rms:.3f} | "
                     f"{v.input_std:.2g} | {100 * v.population_failed:.0f} % | {cost} |")
    return "\n".join(lines) + "\n"


GENERATORS: dict[str, Callable[[], str]] = {"tune_readme": tune_readme, "tune_doc": tune_doc}


def render(text: str) -> str:
    """``text`` with every figures block regenerated."""
    def fill(m: re.Match[str]) -> str:
        name = m.group(2)
        if name not in GENERATORS:
            raise SystemExit(f"unknown figures block {name!r}")
        return m.group(1) + GENERATORS[name]() + m.group(4)

    return BLOCK.sub(fill, text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a block is stale")
    args = ap.parse_args()
    stale = []
    for rel in FILES:
        path = ROOT / rel
        text = path.read_text(encoding="utf-8")
        if not BLOCK.search(text):
            continue
        new = render(text)
        if new != text:
            stale.append(rel)
            if not args.check:
                path.write_text(new, encoding="utf-8")
    if args.check and stale:
        print(f"stale figures in {', '.join(stale)}: run tools/docs_figures.py", file=sys.stderr)
        return 1
    print(("stale: " if args.check else "updated: ") + (", ".join(stale) or "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
