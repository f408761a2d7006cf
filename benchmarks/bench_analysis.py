"""Loop analysis against a simulation of the same loop, side by side in one run.

``analysis.loop(ctl, model)`` for PFC+DOB on the finger's model (K 52.82 N/MPa,
T 0.3852 s, L 0.068 s, ts 2 ms, T_CLRT 0.1 s, the paper's 60 rad/s Q) against one
``simulate`` of the same loop for 10 s (5000 samples) on that model as an LTI plant.
The goal: the analysis at most 2x the simulation. Each figure is the median of
``--repeat`` calls; ``--load N`` starts N CPU-bound processes beside the measurement.

Then the command ``pfcdob analyze --model M --tclrt 0.1 --force 1,2,3 --out DIR`` (the
virtual finger linearised at each force, PFC and PFC+DOB): its wall time as a fresh
process (median of ``--cli-repeat``), and in this process its two parts, the analysis
(the finger's linearisation at each force, the designs, their loops) and the page (the
figures).

    python benchmarks/bench_analysis.py [--repeat 7] [--cli-repeat 3] [--load 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pfcdob
from pfcdob import analysis

MODEL = pfcdob.FOPDT(52.82, 0.3852, 0.068)
TS = 0.002


def _median(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _cli(repeat: int) -> tuple[float, float, float]:
    """``(wall of the command as a process, its analysis, its page)`` in s (medians)."""
    from pfcdob.cli import analyze as cmd
    from pfcdob.modelio import save_model

    with tempfile.TemporaryDirectory() as d:
        save_model(Path(d) / "m.toml", MODEL)
        argv = ["analyze", "--model", str(Path(d) / "m.toml"), "--tclrt", "0.1", "--force",
                "1,2,3", "--out", str(Path(d) / "out"), "--overwrite"]
        code = "import sys; from pfcdob.cli import main; sys.exit(main())"
        env = {**os.environ, "MPLBACKEND": "Agg"}
        subprocess.run([sys.executable, "-c", code, *argv], check=True, env=env,
                       stdout=subprocess.DEVNULL)  # warm: the file cache
        wall = _median(lambda: subprocess.run([sys.executable, "-c", code, *argv], check=True,
                                              env=env, stdout=subprocess.DEVNULL), repeat)
        ns = argparse.Namespace(design=None, model=str(Path(d) / "m.toml"), tclrt=0.1,
                                cutoff_hz=None, ts=TS, plant=None, plant_model=None,
                                plant_frf=None, force="1,2,3", seed=0)
        summary = cmd.analyze(ns)
        cmd._html(summary, summary["_results"])
        t_an = _median(lambda: cmd.analyze(ns), repeat)
        t_page = _median(lambda: cmd._html(summary, summary["_results"]), repeat)
    return wall, t_an, t_page


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--cli-repeat", type=int, default=3)
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes beside it")
    args = ap.parse_args()
    ctl = pfcdob.PFCDOB(MODEL, TS, 0.1, u_min=-0.4, u_max=0.2)
    plant = pfcdob.LTIPlant(MODEL, TS)
    load = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.load)]
    try:
        analysis.loop(ctl, MODEL)  # warm: imports, numba
        pfcdob.simulate(ctl, plant, pfcdob.Step(2.0), duration=10.0)
        t_an = _median(lambda: analysis.loop(ctl, MODEL), args.repeat)
        t_sim = _median(lambda: pfcdob.simulate(ctl, plant, pfcdob.Step(2.0), duration=10.0),
                        args.repeat)
        cli = _cli(args.cli_repeat) if args.cli_repeat > 0 else None
    finally:
        for p in load:
            p.kill()
            p.wait()
    res = analysis.loop(ctl, MODEL)
    print(f"analysis.loop(PFC+DOB, finger model), 4000 frequencies: {1e3 * t_an:.1f} ms")
    print(f"simulate 10 s (5000 samples), same loop:               {1e3 * t_sim:.1f} ms")
    print(f"ratio analysis / simulate: {t_an / t_sim:.2f} (goal <= 2)"
          f"{'' if not args.load else f'  [{args.load} CPU-bound processes beside it]'}")
    print(f"(margins: GM {res.gain_margin_db:.2f} dB, PM {res.phase_margin_deg:.1f} deg, "
          f"Ms {res.ms:.2f})")
    if cli is not None:
        wall, t_an, t_page = cli
        print(f"pfcdob analyze --model M --tclrt 0.1 --force 1,2,3: {wall:.2f} s as a process; "
              f"in process, analysis {t_an:.2f} s, page {t_page:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
