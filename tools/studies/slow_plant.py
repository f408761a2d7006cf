"""Which of the paper's observations does a plant slower or weaker than its model give?

    PYTHONPATH=src python tools/studies/slow_plant.py

The design model is an FOPDT (K 39.1 N/MPa, T 0.344 s, L 50 ms); the plant is a linear
FOPDT whose gain is k times the model's and whose time constant is c times the model's
(the low-frequency mismatch a step test at one operating point can leave at another).
Per plant, PFC alone at T_CLRT 0.10 s: settling of a held 1 N step (O1 asks about 1.0 s),
whether T_CLRT 0.05 s is oscillatory (O3 asks yes), and on the sinusoid 2 +- 1 N at
0.5 Hz with preview (the reproduction's): max error after the first period, lag, and
the max error once shifted by the lag (O4 asks 0.23 +- 0.04 N, lag >= 20 ms explaining
at least half). Then PFC+DOB with the paper's Q (60 rad/s) on the same runs, as a
check. Prints a Markdown table. About 10 s.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

import pfcdob
from pfcdob.metrics import oscillation, settling_time
from pfcdob.paper.calibration import MIN_LAG, O4_TARGET, O4_TOL, tracking_lag

TS = 0.002
MODEL = pfcdob.FOPDT(39.1, 0.344, 0.050)
SINE = pfcdob.Sinusoid(offset=2.0, amplitude=1.0, frequency=0.5)


def _sine(ctl: pfcdob.PFCDOB, plant: pfcdob.LTIPlant) -> tuple[float, float, float]:
    r = pfcdob.simulate(ctl, plant, SINE, 8.0, preview=True)
    keep = r.t >= 2.0
    if not np.all(np.isfinite(r.y[keep])):
        return math.nan, math.nan, math.nan
    lag, shifted = tracking_lag(r.r[keep], r.y[keep], TS, 0.5)
    return float(np.max(np.abs(r.r[keep] - r.y[keep]))), lag, shifted


def _settle(ctl: pfcdob.PFCDOB, plant: pfcdob.LTIPlant) -> float:
    r = pfcdob.simulate(ctl, plant, pfcdob.Step(1.0), 4.0)
    return settling_time(r.t, r.r, r.y) if np.all(np.isfinite(r.y)) else math.nan


def row(k: float, c: float) -> str:
    plant = pfcdob.LTIPlant(pfcdob.FOPDT(MODEL.gain * k, MODEL.time_constant * c,
                                         MODEL.delay), TS)
    st = _settle(pfcdob.PFCDOB(MODEL, TS, 0.10, dob=False), plant)
    r = pfcdob.simulate(pfcdob.PFCDOB(MODEL, TS, 0.05, dob=False), plant, pfcdob.Step(1.0), 4.0)
    osc = oscillation(r.t, r.r, r.y).oscillatory
    e, lag, sh = _sine(pfcdob.PFCDOB(MODEL, TS, 0.10, dob=False), plant)
    o4 = abs(e - O4_TARGET) <= O4_TOL and lag >= MIN_LAG and sh <= 0.5 * e
    st_d = _settle(pfcdob.PFCDOB(MODEL, TS, 0.10), plant)
    e_d, _, _ = _sine(pfcdob.PFCDOB(MODEL, TS, 0.10), plant)
    return (f"| {k:g} | {c:g} | {st:.2f} | {'yes' if osc else 'no'} | {e:.3f} | "
            f"{1000 * lag:.0f} | {sh:.3f} | {'met' if o4 else '-'} | {st_d:.2f} | {e_d:.3f} |")


def main() -> None:
    warnings.simplefilter("ignore")
    print("| gain k | time constant c | PFC settling (s) | PFC osc. at 0.05 s | PFC sine max "
          "error (N) | lag (ms) | shifted (N) | O4 | PFC+DOB settling (s) | PFC+DOB sine "
          "max error (N) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for k in (1.0, 0.7, 0.5):
        for c in (1.0, 1.5, 2.0, 3.0):
            print(row(k, c), flush=True)


if __name__ == "__main__":
    main()
