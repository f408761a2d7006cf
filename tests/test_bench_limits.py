"""A real bench's input limits are its own: required on every plant but the virtual finger,
taken from the finger object there, never a hard-coded constant; a run cut short fails."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import pfcdob
from pfcdob.cli import main

SRC = Path(__file__).resolve().parents[1] / "src" / "pfcdob"

#: every command that moves a plant given by --plant, with what it needs besides
MOVERS = {
    "run": ["run", "--duration", "1", "--gain", "50", "--time-constant", "0.4",
            "--delay", "0.06"],
    "tune": ["tune", "--force", "2"],
}
PLANTS = ["udp://127.0.0.1:9", "serial:/dev/null"]


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("command", list(MOVERS))
@pytest.mark.parametrize("given", [[], ["--u-min=-0.3"], ["--u-max", "0.2"]],
                         ids=["none", "min-only", "max-only"])
def test_a_real_plant_needs_both_limits(capsys, tmp_path, command, plant, given):
    argv = [*MOVERS[command], "--plant", plant, *given]
    if command == "tune":
        argv += ["--out", str(tmp_path / "t")]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err, err
    missing = [o for o in ("--u-min", "--u-max") if not any(g.startswith(o) for g in given)]
    assert all(o in err for o in missing) and "no default" in err
    assert not (tmp_path / "t").exists()


def test_offline_tuning_needs_the_limits_too(tmp_path, capsys):
    t = np.arange(2000) * 0.002
    u = np.where(t > 0.5, 0.05, 0.0)
    rec = pfcdob.LTIPlant(pfcdob.FOPDT(50.0, 0.4, 0.06), 0.002)
    y = [rec.step(v) for v in u]
    step = tmp_path / "step.csv"
    rows = "".join(f"{float(a)!r},{float(b)!r},{float(c)!r}\n"
                   for a, b, c in zip(t, u, y, strict=True))
    step.write_text("t,u,y\n" + rows)
    freq = tmp_path / "fr.csv"
    freq.write_text("force,freq_hz,re,im\n2,1,10,-5\n2,2,5,-8\n2,5,1,-3\n")
    rc = main(["tune", "--step-csv", str(step), "--freq-csv", str(freq), "--out",
               str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--u-min and --u-max" in err and "offline" in err, err


def test_the_virtual_finger_takes_its_limits_from_the_finger_object():
    from argparse import Namespace

    from pfcdob.cli.run import plant_limits

    f = pfcdob.BalloonFinger()
    assert plant_limits(Namespace(u_min=None, u_max=None, plant="virtual"), f) == (
        f.u_min, f.u_max)
    assert plant_limits(Namespace(u_min=-0.1, u_max=None, plant="virtual"), f) == (
        -0.1, f.u_max)


def test_no_hard_coded_finger_limits_in_the_source():
    """The finger's range lives in one place, FingerParams (p0 and p_max): no copy of it,
    by name or by value, anywhere else in the package."""
    f = pfcdob.BalloonFinger()
    values = {f"{v:.4f}"[:7] for v in (f.u_min, f.u_max)}  # e.g. -0.4162, 0.1838
    stale = {"-0.3963", "0.2036"}  # the range before the calibration, once copied in
    for path in SRC.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        assert "_FINGER_U_M" not in text, path
        if path.name == "finger.py":
            continue
        for v in values | stale:
            assert not re.search(re.escape(v) + r"\d", text), (path, v)
