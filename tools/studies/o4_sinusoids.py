"""How much does O4 depend on the declared sinusoid (offset, amplitude, frequency)?

    PYTHONPATH=src python tools/studies/o4_sinusoids.py [--frequencies 0.1,0.2,...]

The paper gives no offset, amplitude or frequency for its sinusoid: they are calibration
choices. This scans them on the shipped finger, PFC alone exactly as the calibration
judges O4 (``pfcdob.paper.calibration``: the model from the nominal finger's step test,
the runs on the experiment plant,
T_CLRT 0.10 s, preview of the known trajectory, 4 periods, the first one skipped; max
error, cross-correlation lag up to a quarter period, and the max error once shifted by
that lag). O4 asks 0.23 +- 0.04 N, a lag of at least 20 ms, and the shifted error at most
half the error. Prints every sinusoid whose max error is within O4's band, and the one
whose error the lag explains best. About 16 s (``--frequencies``: the frequencies in Hz
scanned, default 0.1,0.2,0.3,0.5,0.6,0.7,1; the slowest take the longest).
"""

from __future__ import annotations

import argparse
import itertools
import math
import warnings

import numpy as np

import pfcdob
from pfcdob.identify import fit_fopdt, step_test
from pfcdob.metrics import tracking_metrics
from pfcdob.paper.calibration import MIN_LAG, O4_TARGET, O4_TOL, TCLRTS, tracking_lag
from pfcdob.paper.config import ExperimentConfig

OFFSETS = (1.5, 2.0, 2.5, 3.0)
AMPLITUDES = (0.25, 0.5, 1.0, 1.5)
FREQUENCIES = (0.1, 0.2, 0.3, 0.5, 0.6, 0.7, 1.0)
PERIODS = 4.0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frequencies", default=",".join(f"{v:g}" for v in FREQUENCIES),
                    help="the sinusoids' frequencies in Hz, comma-separated "
                    "(default: %(default)s)")
    args = ap.parse_args(argv)
    try:
        freqs = [float(v) for v in args.frequencies.split(",")]
    except ValueError:
        ap.error(f"--frequencies must be numbers in Hz, comma-separated, got "
                 f"{args.frequencies!r}")
    if not all(math.isfinite(v) and 0.0 < v <= 10.0 for v in freqs):
        ap.error(f"--frequencies must be in (0, 10] Hz, got {args.frequencies!r}")
    warnings.simplefilter("ignore")
    cfg = ExperimentConfig()
    nominal = cfg.make_plant()
    finger = cfg.make_experiment_plant()
    data = step_test(nominal, cfg.identification_amplitude,
                     duration=cfg.identification_duration, t_step=cfg.identification_t_step)
    fit = fit_fopdt(data.t, data.u, data.y, u_limits=(nominal.u_min, nominal.u_max))
    model = fit.rounded_model(cfg.ts)
    rows = []
    for off, amp, f in itertools.product(OFFSETS, AMPLITUDES, freqs):
        if off - amp < 0.2 or off + amp > 5.0:  # keep contact and stay below the finger's max
            continue
        ctl = pfcdob.PFCDOB(model, cfg.ts, TCLRTS[0], dob=False, u_min=finger.u_min,
                            u_max=finger.u_max)
        period = 1.0 / f
        res = pfcdob.simulate(ctl, finger, pfcdob.Sinusoid(off, amp, f), PERIODS * period,
                              preview=True)
        err = tracking_metrics(res.t, res.r, res.y, skip=period)["max_error"]
        keep = res.t >= res.t[0] + period - 1e-12
        lag, shifted = tracking_lag(res.r[keep], res.y[keep], cfg.ts, 0.25 * period)
        rows.append((off, amp, f, err, lag, shifted))
    n_met = sum(abs(e - O4_TARGET) <= O4_TOL and lg >= MIN_LAG and s <= 0.5 * e
                for *_x, e, lg, s in rows)
    print(f"shipped finger on its experiment plant, model K {model.gain:.2f}, "
          f"T {model.time_constant:.3f} s, "
          f"L {model.delay:.3f} s; {len(rows)} sinusoids, O4 met on {n_met}")
    print("| offset (N) | amplitude (N) | frequency (Hz) | max error (N) | lag (ms) | "
          "shifted (N) | O4 |")
    print("|---|---|---|---|---|---|---|")
    for off, amp, f, err, lag, sh in rows:
        if abs(err - O4_TARGET) <= O4_TOL:
            ok = lag >= MIN_LAG and sh <= 0.5 * err
            print(f"| {off:g} | {amp:g} | {f:g} | {err:.3f} | {1000 * lag:.0f} | {sh:.3f} | "
                  f"{'met' if ok else '-'} |")
    best = min(rows, key=lambda r: r[5] / r[3] if r[3] > 0 else np.inf)
    off, amp, f, err, lag, sh = best
    print(f"\nlag explains the most at {off:g} +- {amp:g} N, {f:g} Hz: max error {err:.3f} N, "
          f"lag {1000 * lag:.0f} ms, shifted {sh:.3f} N ({100 * sh / err:.0f} % remains)")


if __name__ == "__main__":
    main()
