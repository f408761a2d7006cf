"""Would one multisine per force measure what tune's sine tests measure, on the finger?

tune measures the plant's frequency response at each operating force with one sine per
frequency (``SineTest``: 16 frequencies 0.5-200 Hz, 49 s of plant time per force). One
multisine of the same 16 frequencies (Schroeder phases, least-squares fit of every
component over one window) would take 9 s. This script measures both on the virtual
finger about 1 N, noise-free and with its sensor noise, and prints, per frequency, the
multisine's error against the sines (magnitude, %; phase, degrees), for two amplitude
rules: the multisine's peak equal to the sine's amplitude, and each component at the
sine's amplitude.

    python benchmarks/multisine_vs_sines.py [--force 1] [--fit 8]

The finger is not linear at these amplitudes (its friction and the regulator), so a
multisine, whose input spreads over a range of amplitudes, need not give the response
that one sine of one amplitude gives.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from pfcdob._fused import drive
from pfcdob.finger import BalloonFinger
from pfcdob.robustness import frequency_response
from pfcdob.tuning import SineTest

TS = 0.002


def _settled_force(u: float) -> float:
    p = BalloonFinger(seed=0, noise_std=0.0)
    y, _ = drive(p, np.full(3000, u))
    return float(y[-500:].mean())


def _input_for(force: float) -> float:
    lo, hi = BalloonFinger().params.p0 - 0.6, BalloonFinger().params.p0
    for _ in range(40):  # the static map rises with the input: bisection
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _settled_force(mid) < force else (lo, mid)
    return 0.5 * (lo + hi)


def _multisine(plant: BalloonFinger, freqs: np.ndarray, u0: float, a: float, skip: float,
               fit: float) -> np.ndarray:
    n = len(freqs)
    phase = -math.pi * np.arange(n) * (np.arange(n) + 1) / n  # Schroeder: a low crest
    w = 2 * math.pi * freqs * TS
    k = np.arange(int(round((skip + fit) / TS)))
    y, _ = drive(plant, u0 + a * np.sin(np.outer(k, w) + phase).sum(axis=1))
    i = int(round(skip / TS))
    kk, yy = k[i:] + 1.0, y[i:]  # u(k) acts over one sample: y(k+1), as frequency_response
    X = np.column_stack([np.sin(np.outer(kk, w) + phase), np.cos(np.outer(kk, w) + phase),
                         np.ones_like(kk), (kk - kk.mean()) / len(kk)])
    c = np.linalg.lstsq(X, yy, rcond=None)[0]
    return (c[:n] + 1j * c[n:2 * n]) / a


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--force", type=float, default=1.0)
    ap.add_argument("--fit", type=float, default=8.0, help="multisine fit window [s]")
    args = ap.parse_args()
    sine = SineTest()
    freqs = sine.usable(TS)
    u0 = _input_for(args.force)
    print(f"operating point {args.force:g} N at u0 = {u0:.5f} MPa; sines: "
          f"{sine.duration(TS):.1f} s of plant time, multisine: {1 + args.fit:.1f} s")
    for noise in (0.0, BalloonFinger().params.noise_std):
        def fresh(noise=noise) -> BalloonFinger:
            p = BalloonFinger(seed=0, noise_std=noise)
            drive(p, np.full(1500, u0))
            return p

        g_sine = frequency_response(fresh, freqs, u0=u0, amplitude=sine.amplitude,
                                    settle=sine.settle, periods=sine.periods,
                                    min_duration=sine.min_duration, transient=sine.transient)
        for rule, a in (("peak = the sine's amplitude", sine.amplitude / math.sqrt(len(freqs) / 2)),
                        ("each component at the sine's amplitude", sine.amplitude)):
            g = _multisine(fresh(), freqs, u0, a, 1.0, args.fit)
            print(f"\nsensor noise {noise:g} N; multisine {rule}")
            print(f"{'f Hz':>8} {'|G| sines':>10} {'|err| %':>8} {'phase deg':>10}")
            for f, gs, gm in zip(freqs, g_sine, g, strict=True):
                if abs(gs) < 0.05:  # under the sensor's noise: no figure to compare
                    continue
                print(f"{f:8.2f} {abs(gs):10.3f} {100 * abs(gm - gs) / abs(gs):8.1f} "
                      f"{math.degrees(np.angle(gm / gs)):10.1f}")


if __name__ == "__main__":
    main()
