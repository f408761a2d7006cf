"""Where O3 begins and where the paper's DOB stops working, over the model's dead time.

    PYTHONPATH=src python tools/studies/o3_dob_boundary.py [--quick] [--dead-times 0.044,...]

A generalisation of one design model (the retired o3_vs_dob study) to dead times of 10-60 ms.
The design model is an FOPDT (K 39.1 N/MPa, T 0.344 s: the calibrated finger's
identified gain and time constant) with dead time L; the plant is a linear FOPDT that
differs from it in one way, swept on a grid:

- ``gain``: the plant's gain is k times the model's (k 0.30-4.00, steps of 0.05);
- ``delay``: the plant's dead time is L + dL (dL 0-80 ms, steps of 2 ms);
- ``lag``: the plant's time constant is the model's times c (c 0.10-1.00, steps of 0.05),
  a faster plant, hence more gain at high frequency.

For each plant, on a held 1 N step for 4 s: PFC alone at T_CLRT 0.10 and 0.05 s
(oscillatory by ``pfcdob.metrics.oscillation``, the calibration's definition), and PFC+DOB
at T_CLRT 0.10 s with the paper's Q (eq. 11 as printed, 60 rad/s): does it settle within
5 % by the end of the run, and sooner than PFC alone at 0.10 s (the paper: 1.0 -> 0.7 s)?
O3 holds where PFC alone is calm at 0.10 s and oscillatory at 0.05 s. Prints a Markdown
table: per dead time and family, the grid values where O3 holds, where PFC+DOB does not
settle, and where O3 holds together with PFC+DOB settling, and settling sooner (the
paper's combination). About 20 s on 2 cores (``--quick``: a coarser grid, 10 s;
``--dead-times``: the model dead times in s, default 0.01,0.02,0.03,0.044,0.06;
``--cutoff-hz F``: another Q, e.g. 4.775 for 30 rad/s).
"""

from __future__ import annotations

import argparse
import math
import warnings

import numpy as np

import pfcdob
from pfcdob.metrics import oscillation, settling_time

TS = 0.002
GAIN, TAU = 39.1, 0.344
DEAD_TIMES = (0.010, 0.020, 0.030, 0.044, 0.060)


def _plant(kind: str, v: float, L: float) -> pfcdob.FOPDT:
    if kind == "gain":
        return pfcdob.FOPDT(GAIN * v, TAU, L)
    if kind == "delay":
        return pfcdob.FOPDT(GAIN, TAU, L + v)
    return pfcdob.FOPDT(GAIN, TAU * v, L)


def judge(model: pfcdob.FOPDT, plant_model: pfcdob.FOPDT,
          cutoff_hz: float = pfcdob.PAPER_CUTOFF_HZ) -> tuple[bool, bool, bool]:
    """``(O3 holds, PFC+DOB settles, PFC+DOB settles sooner than PFC alone)`` on this plant."""
    plant = pfcdob.LTIPlant(plant_model, TS)
    osc, alone = [], math.nan
    for tc in (0.10, 0.05):
        r = pfcdob.simulate(pfcdob.PFCDOB(model, TS, tc, dob=False), plant, pfcdob.Step(1.0), 4.0)
        osc.append(oscillation(r.t, r.r, r.y).oscillatory)
        if tc == 0.10:
            alone = settling_time(r.t, r.r, r.y)
    ctl = pfcdob.PFCDOB(model, TS, 0.10, cutoff_hz=cutoff_hz)
    r = pfcdob.simulate(ctl, plant, pfcdob.Step(1.0), 4.0)
    st = settling_time(r.t, r.r, r.y) if np.all(np.isfinite(r.y)) else math.nan
    settles = math.isfinite(st)
    return (not osc[0]) and osc[1], settles, settles and (not math.isfinite(alone) or st < alone)


def _spans(values: np.ndarray, mask: np.ndarray, unit: str, scale: float) -> str:
    """Grid values where ``mask`` holds, as runs ``a-b``; "none" when empty."""
    if not mask.any():
        return "none"
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if start is not None and (not m or i == len(mask) - 1):
            end = i if m else i - 1
            a, b = values[start] * scale, values[end] * scale
            out.append(f"{a:g}{unit}" if start == end else f"{a:g}-{b:g}{unit}")
            start = None
    return ", ".join(out)


def grids(quick: bool) -> dict[str, tuple[np.ndarray, str, float]]:
    f = 2 if quick else 1
    return {
        "gain": (np.round(np.arange(0.30, 4.0001, 0.05 * f), 4), "x", 1.0),
        "delay": (np.round(np.arange(0.0, 0.0801, 0.002 * f), 4), " ms", 1000.0),
        "lag": (np.round(np.arange(0.10, 1.0001, 0.05 * f), 4), "x", 1.0),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a coarser grid")
    ap.add_argument("--cutoff-hz", type=float, default=pfcdob.PAPER_CUTOFF_HZ,
                    help="the Q filter's cutoff (default: eq. 11 as printed, 60 rad/s)")
    ap.add_argument("--dead-times", default=",".join(f"{v:g}" for v in DEAD_TIMES),
                    help="the model's dead times in s, comma-separated (default: %(default)s)")
    args = ap.parse_args(argv)
    try:
        dead_times = [float(v) for v in args.dead_times.split(",")]
    except ValueError:
        ap.error(f"--dead-times must be numbers in s, comma-separated, got {args.dead_times!r}")
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in dead_times):
        ap.error(f"--dead-times must be in [0, 1] s, got {args.dead_times!r}")
    if not (math.isfinite(args.cutoff_hz) and 0.0 < args.cutoff_hz < 0.5 / TS):
        ap.error(f"--cutoff-hz must be in (0, {0.5 / TS:g}) Hz, got {args.cutoff_hz!r}")
    warnings.simplefilter("ignore")
    print("| model dead time | plant vs model | O3 holds | PFC+DOB does not settle | O3 holds "
          "and PFC+DOB settles | O3 holds and PFC+DOB settles sooner than PFC |")
    print("|---|---|---|---|---|---|")
    for L in dead_times:
        model = pfcdob.FOPDT(GAIN, TAU, L)
        for kind, (values, unit, scale) in grids(args.quick).items():
            res = np.array([judge(model, _plant(kind, float(v), L), args.cutoff_hz)
                            for v in values])
            o3, works, faster = res[:, 0], res[:, 1], res[:, 2]
            label = {"gain": "gain k", "delay": "extra dead time", "lag": "time constant c"}
            print(f"| {1000 * L:.0f} ms | {label[kind]} | {_spans(values, o3, unit, scale)} | "
                  f"{_spans(values, ~works, unit, scale)} | "
                  f"{_spans(values, o3 & works, unit, scale)} | "
                  f"{_spans(values, o3 & faster, unit, scale)} |", flush=True)


if __name__ == "__main__":
    main()
