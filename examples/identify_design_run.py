"""From a step test to a running controller, on the built-in virtual finger.

The workflow of a researcher with a new actuator: apply a pressure step, fit
an FOPDT model, design PFC and PFC+DOB from it, compare them on a step and
save a figure. Replace ``BalloonFinger`` with your own plant object (``ts``,
``output``, ``step(u)``, ``reset()``) to run it on yours.

    python examples/identify_design_run.py [OUT.png]
"""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import pfcdob


def main(out: str = "identify_design_run.png") -> dict[str, float]:
    plant = pfcdob.BalloonFinger(seed=1)

    # 1. step test and FOPDT fit (the controller only ever sees this model)
    data = pfcdob.step_test(plant, amplitude=0.05, duration=3.0, t_step=0.5)
    model, fit = pfcdob.identify_fopdt(data.t, data.u, data.y, report=True)
    model = fit.rounded_model(plant.ts)  # dead time in whole samples for the design
    print(fit.summary())

    # 2. design, with the regulator's limits as input limits
    limits = {"u_min": plant.u_min, "u_max": plant.u_max}
    controllers = {
        "PFC": pfcdob.PFCDOB(model, plant.ts, tclrt=0.1, dob=False, **limits),
        # the paper's Q: eq. (11) as printed, 60 rad/s (pfcdob.PAPER_CUTOFF_HZ, the default)
        "PFC+DOB": pfcdob.PFCDOB(model, plant.ts, tclrt=0.1, **limits),
    }

    # 3. closed loop on a 2 N step, metrics and a figure
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    settling = {}
    for name, ctl in controllers.items():
        res = pfcdob.simulate(ctl, plant, pfcdob.Step(2.0), duration=3.0, label=name)
        settling[name] = res.metrics()["settling_time"]
        ax.plot(res.t, res.y, label=f"{name}: settles in {settling[name]:.2f} s")
    ax.plot(res.t, res.r, "k--", lw=1, label="desired value")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("contact force [N]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"figure written to {out}")
    return settling


if __name__ == "__main__":
    main(*sys.argv[1:2])
