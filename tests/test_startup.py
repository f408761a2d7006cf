"""A fast start: what ``import pfcdob`` and the CLI leave unloaded, and the pieces that
replaced the heavy imports checked against the libraries they stand in for."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import control
import numpy as np
import pytest
from scipy import signal

import pfcdob
from pfcdob.dob import q_discrete_coefficients
from pfcdob.models import is_control_lti, ss2tf, zoh

SRC = Path(pfcdob.__file__).parent.parent
HEAVY = ("control", "matplotlib", "scipy.stats", "scipy.signal", "osqp", "dask", "rich")


def _loaded_after(code: str) -> dict[str, bool]:
    probe = (f"{code}\nimport json, sys\n"
             f"print(json.dumps({{m: m in sys.modules for m in {[*HEAVY, 'numba']!r}}}))")
    env = {**os.environ, "PYTHONPATH": str(SRC), "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                         text=True, check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_pfcdob_and_a_whole_simulation_leave_the_heavy_modules_unloaded():
    loaded = _loaded_after(
        "import pfcdob\n"
        "from pfcdob import *\n"
        "m = pfcdob.FOPDT(30.0, 0.15, 0.02)\n"
        "ctl = pfcdob.PFCDOB(m, 0.002, 0.1)\n"
        "res = pfcdob.simulate(ctl, pfcdob.BalloonFinger(), 2.0, 0.2)\n"
        "res.metrics()\n"
        "d = pfcdob.step_test(pfcdob.BalloonFinger(), 0.05)\n"
        "pfcdob.fit_fopdt(d.t, d.u, d.y)\n")
    assert loaded["numba"]  # the premise: the compiled controller and finger did run
    assert not any(loaded[m] for m in HEAVY), loaded


def test_a_c_export_of_a_scheduled_bank_leaves_the_heavy_modules_unloaded():
    """The C export reads the Q filter's numbers (DisturbanceObserver.q_coefficients), not
    a python-control object: importing python-control took 3.5 s of a 5.8 s export."""
    loaded = _loaded_after(
        "import pfcdob\nfrom pfcdob.hw.c_bank import render_bank_c\n"
        "m = pfcdob.FOPDT(52.8, 0.385, 0.068)\n"
        "mm = pfcdob.ModelMap([1.0, 3.0], [m, pfcdob.FOPDT(45.0, 0.3, 0.068)])\n"
        "ex = render_bank_c([pfcdob.PFCDOB(mm, 0.002, 0.1), pfcdob.PFCDOB(m, 0.002, 0.1)])\n"
        "assert 'pfcdob_bank_step' in ex.files()['pfcdob_bank.c']\n")
    assert not any(loaded[m] for m in HEAVY), loaded


def test_a_loop_analysis_on_an_fopdt_leaves_the_heavy_modules_unloaded():
    """The loop's numbers (stability, margins, peaks) are computed from plain arrays: only
    the LTI objects a user asks for (``res.L``, ``res.closed``, ...) import python-control,
    which took about 2-3 s of a 5 s ``pfcdob analyze``."""
    loaded = _loaded_after(
        "import pfcdob\nfrom pfcdob.analysis import loop\n"
        "m = pfcdob.FOPDT(52.8, 0.385, 0.068)\n"
        "for ctl in (pfcdob.PFC(m, 0.002, 0.1), pfcdob.PFCDOB(m, 0.002, 0.1)):\n"
        "    res = loop(ctl, pfcdob.FOPDT(45.0, 0.3, 0.07))\n"
        "    assert res.stable and res.gain_margin_db > 0\n"
        "    res.response([1.0, 2.0])\n")
    assert not any(loaded[m] for m in HEAVY), loaded


def test_the_q_coefficients_are_those_of_python_controls_q_discrete():
    m = pfcdob.FOPDT(52.8, 0.385, 0.068)
    for ts, cutoff in ((0.002, 9.549), (0.001, 3.0), (0.004, 40.0)):
        dob = pfcdob.PFCDOB(m, ts, 0.1, cutoff_hz=cutoff).dob
        q = dob.q_discrete
        num, den = dob.q_coefficients
        assert np.array_equal(num, np.asarray(q.num[0][0], dtype=float))
        assert np.array_equal(den, np.asarray(q.den[0][0], dtype=float))
        num[0] = 99.0  # a copy: the observer's own numbers stay
        assert dob.q_coefficients[0][0] != 99.0


def test_import_pfcdob_alone_loads_nothing_but_the_package():
    loaded = _loaded_after("import pfcdob")
    assert not any(loaded.values()), loaded


def test_cli_help_imports_no_command_dependencies():
    loaded = _loaded_after(
        "import contextlib, io\nfrom pfcdob.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n")
    assert not any(loaded.values()), loaded  # numba included


def test_lazy_names_are_the_real_objects():
    from pfcdob.pfc_dob import PFCDOB

    assert pfcdob.PFCDOB is PFCDOB and "PFCDOB" in dir(pfcdob)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        pfcdob.nope  # noqa: B018


def test_python_control_objects_are_detected_without_importing_control():
    G = control.tf([30.0], [0.15, 1.0])
    assert is_control_lti(G) and is_control_lti(control.ss(G))
    assert not is_control_lti(pfcdob.FOPDT(30.0, 0.15, 0.0)) and not is_control_lti(np.eye(2))
    dm = pfcdob.discretize(G, 0.002)
    ref = control.c2d(G, 0.002, "zoh")
    np.testing.assert_allclose(dm.tf_coefficients()[0], ref.num[0][0] / ref.den[0][0][0],
                               rtol=1e-12)


def test_zoh_and_ss2tf_equal_scipy_and_python_control():
    A = np.array([[0.0, 1.0], [-400.0, -12.0]])
    B = np.array([0.0, 2.0])
    C = np.array([300.0, 5.0])
    Ad, Bd = zoh(A, B, 0.002)
    ref = signal.cont2discrete((A, B.reshape(-1, 1), C.reshape(1, -1), np.zeros((1, 1))),
                               0.002, method="zoh")
    np.testing.assert_allclose(Ad, ref[0], rtol=1e-13)
    np.testing.assert_allclose(Bd, ref[1].ravel(), rtol=1e-13)
    num, den = ss2tf(Ad, Bd, C)
    n2, d2 = signal.ss2tf(Ad, Bd.reshape(-1, 1), C.reshape(1, -1), np.zeros((1, 1)))
    np.testing.assert_allclose(den, d2 / d2[0], rtol=1e-13)
    np.testing.assert_allclose(num, np.trim_zeros(n2.ravel() / d2[0], "f"), rtol=1e-10)


@pytest.mark.parametrize("cutoff,ts", [(9.549, 0.002), (60.0, 0.002), (1.0, 0.0005)])
def test_q_discretisation_equals_python_control(cutoff, ts):
    qd = control.c2d(pfcdob.q_filter(cutoff), ts, "zoh")
    qnum, qden = q_discrete_coefficients(cutoff, 0.707, ts)
    d0 = qd.den[0][0][0]
    np.testing.assert_allclose(qnum, np.trim_zeros(qd.num[0][0] / d0, "f"), rtol=1e-9)
    np.testing.assert_allclose(qden, qd.den[0][0] / d0, rtol=1e-12)


def test_sweep_help_names_the_real_ranges():
    from pfcdob.cli.sweep import RANGE_NAMES
    from pfcdob.sweep import SweepRanges

    assert RANGE_NAMES == tuple(f.name for f in fields(SweepRanges))


def test_run_report_gives_the_start_up_time(tmp_path, capsys):
    """The start-up is the first paced sample's time after the process's launch: in-process
    (a test worker launched long before), it lies between the launch-to-call and the
    launch-to-return times measured here, whatever the machine's speed (the launch time
    has /proc's 10 ms resolution: 0.02 s of slack)."""
    import time

    from pfcdob.cli import launch_time, main

    rep = tmp_path / "rep.json"
    launched = launch_time()
    before = time.time()
    assert main(["run", "--gain", "30", "--time-constant", "0.15", "--delay", "0.02",
                 "--duration", "0.1", "--no-baseline", "--log", str(tmp_path / "r.csv"),
                 "--report", str(rep), "--quiet"]) == 0
    after = time.time()
    out = capsys.readouterr().out
    startup = json.loads(rep.read_text())["startup_s"]
    assert before - launched - 0.02 <= startup <= after - launched + 0.02
    assert f"first paced sample {startup:.3f} s after launch" in out


_OVERLOADS = """
import gc, json, sys
from numba.core.dispatcher import Dispatcher
if sys.argv[1:] == ["warm-up"]:
    from pfcdob._warmup import warm_up
    warm_up()
    rc = 0
else:
    from pfcdob.cli import main
    rc = main(sys.argv[1:])
seen = set()
for d in gc.get_objects():
    if isinstance(d, Dispatcher):
        f = d.py_func
        if getattr(f, "__module__", "").startswith("pfcdob"):
            seen.update(f"{f.__module__}.{f.__qualname__}{tuple(sig)}" for sig in d.overloads)
print("OVERLOADS", json.dumps(sorted(seen)))
sys.exit(rc)
"""


@pytest.mark.slow
def test_the_install_time_warm_up_leaves_nothing_to_compile_in_the_first_run(tmp_path):
    """make venv's ``python -m pfcdob._warmup`` gives every kernel, at every argument type,
    that the first reproduce calls: without it, every command compiles the kernels it calls.

    A numba kernel compiles for its argument types at the first call in a process, or loads
    that one specialisation from the on-disk cache, where the warm-up put it: what a
    process holds afterwards (each dispatcher's ``overloads``) is the set it compiled or
    loaded. The warm-up's set must hold the first run's, kernel and types alike. (Compiling
    both into an empty cache and counting the compiles shows the same, for 30 s of CPU.)
    """
    import os
    import subprocess
    import sys

    env = {**os.environ, "MPLBACKEND": "Agg"}

    def overloads(*argv: str) -> set[str]:
        proc = subprocess.run([sys.executable, "-c", _OVERLOADS, *argv],
                              env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("OVERLOADS"))
        return set(json.loads(line.split(" ", 1)[1]))

    # the warm-up first, as make venv: what it compiles is in the cache for the run (a
    # kernel compiled rather than loaded also lists the kernels it calls)
    warm = overloads("warm-up")
    first_run = overloads("reproduce", "--quick", "--population", "10", "--out",
                          str(tmp_path / "out"))
    # the premise: the listing sees the kernels a run calls (the closed loop's among them)
    assert any("_fused.finger_loop(" in k for k in first_run), first_run
    assert first_run - warm == set()


def _blas_threads(code: str, env: dict | None = None) -> str:
    import os
    import subprocess
    import sys

    pre = ("from threadpoolctl import threadpool_info\n"
           "b = lambda: [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']\n")
    full = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    proc = subprocess.run([sys.executable, "-c", pre + code], capture_output=True, text=True,
                          env={**full, **(env or {})}, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


def test_a_command_runs_on_one_blas_thread_unless_the_user_chose():
    """The CLI limits BLAS to one thread for a command (set before numpy loads, or by
    threadpoolctl once it is loaded, and restored after); a user's own count stands; the
    library on import changes nothing."""
    import os

    n = os.cpu_count() or 1
    if n < 2:  # pragma: no cover - a one-core machine: BLAS has one thread anyway
        pytest.skip("one core")
    before_numpy = ("import pfcdob.cli as c\nwith c._one_blas_thread():\n"
                    "    import numpy\n    print(b())\n")
    assert _blas_threads(before_numpy) == ["[1]"]
    loaded = ("import numpy, pfcdob.cli as c\nprint(b())\nwith c._one_blas_thread():\n"
              "    print(b())\nprint(b())\n")
    first, inside, after = _blas_threads(loaded)
    assert inside == "[1]" and first == after != "[1]"
    assert _blas_threads(before_numpy, {"OPENBLAS_NUM_THREADS": "2"}) == ["[2]"]
    # a BLAS first loaded during the command (scipy's own OpenBLAS, another library than
    # numpy's: what a command's scipy.linalg loads) is limited too; it was left at one
    # thread a core, and reproduce took 1.7x its CPU time beside two busy processes
    # (benchmarks/bench_reproduce_load.py)
    late = ("import numpy, pfcdob.cli as c\nwith c._one_blas_thread():\n"
            "    import scipy.linalg\n    print(max(b()), len(b()))\n")
    most, libs = _blas_threads(late)
    assert most == "1" and int(libs) >= 1, (most, libs)
    lib = "import numpy\nx = b()\nimport pfcdob\npfcdob.FOPDT(1.0, 1.0, 0.0)\nprint(x == b())\n"
    assert _blas_threads(lib) == ["True"]


def test_the_parallel_warm_up_compiles_every_part_once(monkeypatch, capsys):
    """``python -m pfcdob._warmup`` (make venv) compiles the parts of :func:`warm_up` in two
    processes, stage by stage: together every part, each once, here and in the child."""
    from pfcdob import _warmup

    assert sorted(p for stage in _warmup.STAGES for half in stage for p in half) == sorted(
        _warmup.PARTS)
    here, spawned = [], []

    class Child:
        def __init__(self, argv):
            assert argv[1:4] == ["-m", "pfcdob._warmup", "--part"]
            spawned.extend(argv[4:])

        def wait(self):
            return 0

    monkeypatch.setattr(_warmup, "PARTS", {p: (lambda p=p: here.append(p))
                                           for p in _warmup.PARTS})
    monkeypatch.setattr(_warmup, "_cores", lambda: 2)
    monkeypatch.setattr(_warmup.subprocess, "Popen", Child)
    assert _warmup._main([]) == 0
    assert sorted(here + spawned) == sorted(_warmup.PARTS) and here and spawned
    assert "kernels compiled and cached" in capsys.readouterr().out
    # one core: every part here; a failed child: its part here too
    here.clear()
    monkeypatch.setattr(_warmup, "_cores", lambda: 1)
    _warmup.warm_up_parallel()
    assert here == list(_warmup.PARTS)
    here.clear(), spawned.clear()
    monkeypatch.setattr(_warmup, "_cores", lambda: 2)
    monkeypatch.setattr(Child, "wait", lambda self: 1)
    _warmup.warm_up_parallel()
    assert sorted(here) == sorted(_warmup.PARTS)
    assert _warmup._main(["--part", "nothing"]) == 2
