"""Compile every numba kernel once, into the on-disk cache: ``python -m pfcdob._warmup``.

The kernels compile at their first call and are cached (``cache=True``); the
first run on a fresh install would otherwise pay for it (about 14 s on a
2-core machine). ``make venv`` (and so ``make demo`` and ``make test``) runs
this right after installing, so that the first ``pfcdob reproduce`` is as fast
as the second. It calls each kernel with the argument types the package uses.
"""

from __future__ import annotations

import time


def warm_up() -> float:
    """Compile (or load) every kernel; returns the seconds taken."""
    import numpy as np

    from pfcdob import batch
    from pfcdob._fused import drive
    from pfcdob.dob import DisturbanceObserver
    from pfcdob.finger import BalloonFinger
    from pfcdob.loop import simulate
    from pfcdob.models import FOPDT, ModelMap
    from pfcdob.pfc import PFC
    from pfcdob.pfc_dob import PFCDOB

    t0 = time.perf_counter()
    m = FOPDT(30.0, 0.15, 0.02)
    for dob in (True, False):
        c = PFCDOB(m, 0.002, 0.1, dob=dob, u_min=-0.4, u_max=0.2)
        c.step(1.0, 0.0)
        c.step(1.0, 0.0, np.ones(c.preview_horizon))
    s = PFCDOB(ModelMap([1.0, 2.0], [m, FOPDT(25.0, 0.2, 0.02)]), 0.002, 0.1)
    s.reset(u0=0.01, y0=1.0)
    s.step(1.0, 1.0)
    s.step(1.0, 1.0, np.ones(s.preview_horizon))
    p = PFC(m, 0.002, 0.1)
    p.step(1.0, 0.0)
    p.step(1.0, 0.0, np.ones(p.preview_horizon))
    p.compute(1.0, 0.0)
    p.update(0.0)
    DisturbanceObserver(m, 0.002, 9.5).step(0.0, 0.0)
    f = BalloonFinger(seed=0)
    f.step(0.01)
    f.reset()
    simulate(PFCDOB(m, 0.002, 0.1), f, 1.0, 0.01)  # the compiled loop (pfcdob._fused)
    drive(f, np.full(2, 0.01))  # and the finger driven open loop
    from pfcdob.bank import ControllerBank
    from pfcdob.hand import Hand

    Hand(2, seed=0).step(np.full(2, 0.01))  # the hand's sample (fingers and supply)
    Hand(2, seed=0, coupled=False).step(np.full(2, 0.01))
    ControllerBank([PFCDOB(m, 0.002, 0.1), s]).step(np.ones(2), np.zeros(2))
    from pfcdob._watch_kernel import watch_update

    w, n = 4, 2  # the multi-channel loop's watchdogs (pfcdob.hw._watchbank), 2 channels
    watch_update(np.zeros((n, 3)), np.zeros((n, 10), dtype=np.int64), np.zeros((w, n)),
                 np.zeros((w, n), dtype=np.int64), np.zeros((w + 1, n), dtype=np.int64),
                 np.zeros((w + 1, n)), np.zeros((2 * w + 2, n), dtype=np.int64),
                 np.zeros((2 * w + 2, n), dtype=np.int64), np.zeros((n, 3), dtype=np.bool_),
                 np.zeros((n, 3), dtype=np.bool_), np.zeros((n, 5)), np.zeros(9), 0, 0,
                 np.ones(n), np.zeros(n), np.zeros(n, dtype=np.bool_))
    batch.compile_engine()
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"pfcdob: kernels compiled and cached in {warm_up():.1f} s")
