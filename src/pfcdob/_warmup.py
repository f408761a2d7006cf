"""Compile every numba kernel once, into the on-disk cache: ``python -m pfcdob._warmup``.

The kernels compile at their first call and are cached (``cache=True``); the
first run on a fresh install would otherwise pay for it (14-34 s on a
2-core machine, as its speed goes; two processes compile it in about 3/4 of that:
``warm_up_parallel``). ``make venv`` (and so ``make demo`` and ``make test``) runs
this right after installing, so that the first ``pfcdob reproduce`` is as fast
as the second. It calls each kernel with the argument types the package uses.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

_M = (30.0, 0.15, 0.02)  # gain, time constant, delay of the kernels' test model


def _finger() -> None:
    """The finger's sample."""
    from pfcdob.finger import BalloonFinger

    f = BalloonFinger(seed=0)
    f.step(0.01)
    f.reset()


def _controllers() -> None:
    """PFC, PFC+DOB (plain, scheduled, with preview), the DOB, the bank and the
    multi-channel loop's watchdogs."""
    import numpy as np

    from pfcdob.bank import ControllerBank
    from pfcdob.dob import DisturbanceObserver
    from pfcdob.models import FOPDT, ModelMap
    from pfcdob.pfc import PFC
    from pfcdob.pfc_dob import PFCDOB

    m = FOPDT(*_M)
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
    ControllerBank([PFCDOB(m, 0.002, 0.1), s]).step(np.ones(2), np.zeros(2))
    from pfcdob._watch_kernel import watch_update

    w, n = 4, 2  # the multi-channel loop's watchdogs (pfcdob.hw._watchbank), 2 channels
    watch_update(np.zeros((n, 3)), np.zeros((n, 10), dtype=np.int64), np.zeros((w, n)),
                 np.zeros((w, n), dtype=np.int64), np.zeros((w + 1, n), dtype=np.int64),
                 np.zeros((w + 1, n)), np.zeros((2 * w + 2, n), dtype=np.int64),
                 np.zeros((2 * w + 2, n), dtype=np.int64), np.zeros((n, 3), dtype=np.bool_),
                 np.zeros((n, 3), dtype=np.bool_), np.zeros((n, 5)), np.zeros(9), 0, 0,
                 np.ones(n), np.zeros(n), np.zeros(n, dtype=np.bool_))


def _loops() -> None:
    """The compiled closed loop and the finger driven open loop (pfcdob._fused)."""
    import numpy as np

    from pfcdob._fused import drive
    from pfcdob.finger import BalloonFinger
    from pfcdob.loop import simulate
    from pfcdob.models import FOPDT
    from pfcdob.pfc_dob import PFCDOB

    f = BalloonFinger(seed=0)
    simulate(PFCDOB(FOPDT(*_M), 0.002, 0.1), f, 1.0, 0.01)
    drive(f, np.full(2, 0.01))


def _hand() -> None:
    """The hand's sample (fingers and supply), coupled and not."""
    import numpy as np

    from pfcdob.hand import Hand

    Hand(2, seed=0).step(np.full(2, 0.01))
    Hand(2, seed=0, coupled=False).step(np.full(2, 0.01))


def _engine_parallel() -> None:
    """The batch engine over the cores."""
    from pfcdob import batch

    batch.compile_engine(parallel=(True,))


def _engine_serial() -> None:
    """The batch engine on one core."""
    from pfcdob import batch

    batch.compile_engine(parallel=(False,))


#: the warm-up's parts, in order: a later part calls kernels of the earlier ones
PARTS = {"finger": _finger, "controllers": _controllers, "loops": _loops, "hand": _hand,
         "engine-parallel": _engine_parallel, "engine-serial": _engine_serial}
#: the parts two processes compile at once, stage by stage: each stage's kernels are
#: in the cache before the next stage calls them (each about half the compile time)
STAGES = ((("finger",), ("controllers",)),
          (("engine-parallel",), ("engine-serial", "loops", "hand")))


def warm_up(parts: list[str] | None = None) -> float:
    """Compile (or load) every kernel in this process; returns the seconds taken.

    Parameters
    ----------
    parts : list of str, optional
        Names in :data:`PARTS` (default all).
    """
    t0 = time.perf_counter()
    for name in PARTS if parts is None else parts:
        PARTS[name]()
    return time.perf_counter() - t0


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def warm_up_parallel() -> float:
    """:func:`warm_up` in two processes when there are two cores (numba compiles on one
    thread): :data:`STAGES`, this process compiling one half of each stage while a
    second compiles the other; returns the seconds taken.

    The processes write different entries of the on-disk cache; a kernel both compile
    (one the other's part calls) is written whole by either, as numba writes each entry
    to a temporary file and renames it. Numba does not lock a function's index, so two
    processes adding *different* signatures of one function at once could lose one of
    them (compiled again at its first use): the parts of a stage that share a function
    compile it at the same signatures (keep it so when moving a part). If the second
    process fails, its part is compiled here, where its error shows.
    """
    t0 = time.perf_counter()
    if _cores() < 2:
        warm_up()
        return time.perf_counter() - t0
    for mine, theirs in STAGES:
        child = subprocess.Popen([sys.executable, "-m", "pfcdob._warmup", "--part", *theirs])
        try:
            warm_up(list(mine))
        finally:
            rc = child.wait()
        if rc != 0:
            warm_up(list(theirs))
    return time.perf_counter() - t0


def _main(argv: list[str]) -> int:
    if argv[:1] == ["--part"] and len(argv) >= 2 and set(argv[1:]) <= set(PARTS):
        warm_up(argv[1:])
        return 0
    if argv:
        print(f"usage: python -m pfcdob._warmup [--part PART...] (parts: {', '.join(PARTS)})",
              file=sys.stderr)
        return 2
    print(f"pfcdob: kernels compiled and cached in {warm_up_parallel():.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
