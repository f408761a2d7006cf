"""Tests of the example backend against its software stand-in device.

Run after ``pip install -e .``: the entry point must be installed for ``simdaq:`` to
resolve. The truth: the stand-in's wiring (module pfcdob_simdaq.device) and the
virtual finger behind it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pfcdob_simdaq import SimDAQBackend
from pfcdob_simdaq.device import SoftDevice

import pfcdob
from pfcdob.cli import main
from pfcdob.hw.backends import BackendError
from pfcdob.hw.registry import open_plant, schemes

HERE = Path(__file__).resolve().parents[1]
BENCH = HERE / "bench.toml"


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_stand_in_is_wired_as_documented():
    f, clock = pfcdob.BalloonFinger(seed=0), Clock()
    dev = SoftDevice(f, clock=clock)
    be = SimDAQBackend("sim", device=dev)
    assert be.read(0.0) == pytest.approx(0.5 + 0.2 * f.output)
    be.write(7.0)  # 7 V: +0.2 MPa
    clock.now = 0.5  # 250 samples of 2 ms
    v = be.read(0.0)
    ref = pfcdob.BalloonFinger(seed=0)
    for _ in range(250):
        ref.step(0.2)
    assert v == pytest.approx(0.5 + 0.2 * ref.output, abs=1e-12)
    with pytest.raises(BackendError, match="output range"):
        be.write(10.5)
    be.write(5.0, safe=True)
    assert be.confirm_safe()
    be.close()
    with pytest.raises(BackendError, match="closed"):
        be.read(0.0)


def test_the_scheme_is_registered_by_the_installed_entry_point():
    assert schemes()["simdaq"].value == "pfcdob_simdaq:SimDAQBackend"
    be = open_plant("simdaq:sim?ai=ai0&ao=ao0", ts=0.002)
    assert isinstance(be, SimDAQBackend) and be.ai == "ai0"
    be.close()


def test_check_through_the_bench_file_sees_the_finger(capsys):
    """Commissioning through the DAQ's volts and the bench's conversions: the finger's
    own sign and size of gain (the static map's secant over the pulse, less what its
    friction holds back: tests/test_check.py of pfcdob gives the bounds)."""
    rc = main(["check", "--bench", str(BENCH), "--loop-seconds", "1", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 0 and d["verdict"] == "ok", d["reasons"]
    f = pfcdob.BalloonFinger(seed=0)
    pulse = d["details"]["pulse"]["height_mpa"]
    secant = (f.static_force(pulse) - f.static_force(0.0)) / pulse
    assert 0.5 * secant < d["gain"] < 1.1 * secant
    assert d["bench"]["plant"] == "simdaq:sim?ai=ai0&ao=ao0"


def test_run_through_the_bench_file_logs_newtons(tmp_path, capsys):
    """The closed loop through the DAQ's volts: the log in newtons, tracking the setpoint.

    The model is given (the virtual finger's, as ``pfcdob identify --virtual`` fits it):
    a step test first would be a real-time identification on the stand-in's wall clock,
    which on a busy machine may be refused as not at rest (its repeated samples); that
    is the step test's subject, not this one's."""
    log = tmp_path / "run.csv"
    rc = main(["run", "--bench", str(BENCH), "--duration", "1.5", "--reference", "1.0",
               "--gain", "52.8", "--time-constant", "0.385", "--delay", "0.068",
               "--log", str(log), "--no-baseline", "--quiet", "--no-status"])
    cap = capsys.readouterr()
    assert rc == 0, cap.out + cap.err
    res = pfcdob.ClosedLoopResult.from_csv(log)
    tail = res.y[-100:]
    assert np.all(np.isfinite(tail)) and abs(np.mean(tail) - 1.0) < 0.1
    from pfcdob.hw.runlog import read_log_header

    assert read_log_header(log)["config"]["bench"]["source"] == str(BENCH)
