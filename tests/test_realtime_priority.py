"""``pfcdob run --realtime-priority N``: the paced loop under SCHED_FIFO, or one line why not.

The suite's own process is never moved to a real-time policy: the CLI is called with
``os.sched_setscheduler`` recorded, and once in a subprocess that asks the system."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from pfcdob import _priority
from pfcdob.cli import main

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_FIFO"),
                                reason="SCHED_FIFO is Linux's")

MODEL = ["--gain", "52.8", "--time-constant", "0.385", "--delay", "0.068"]


def _header(log):
    for line in log.read_text().splitlines():
        if line.startswith("# config: "):
            return json.loads(line.removeprefix("# config: "))
    raise AssertionError("no config line")


@pytest.fixture
def recorded(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda pid, policy, param: calls.append((pid, policy,
                                                                 param.sched_priority)))
    return calls


@pytest.mark.parametrize("plant", ["virtual", "virtual-hand:2"])
def test_the_run_asks_for_the_fifo_policy_and_the_log_says_so(recorded, tmp_path, plant):
    """Asked before anything moves, given back when the command ends (main() called in a
    program leaves its thread as it was), and recorded in the log header."""
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    log = tmp_path / "rt.csv"
    code = main(["run", "--plant", plant, *MODEL, "--duration", "0.2", "--no-baseline",
                 "--no-status", "--quiet", "--realtime-priority", "7", "--log", str(log)])
    assert code in (0, 1)
    assert recorded == [(0, os.SCHED_FIFO, 7), (0, *before)]
    assert _header(log)["scheduling"] == {"policy": "SCHED_FIFO", "priority": 7}
    plain = tmp_path / "plain.csv"
    assert main(["run", "--plant", plant, *MODEL, "--duration", "0.2", "--no-baseline",
                 "--no-status", "--quiet", "--log", str(plain)]) in (0, 1)
    assert len(recorded) == 2  # not asked without the option
    assert _header(plain)["scheduling"] == {"policy": "normal"}


def test_a_refused_priority_is_one_line_before_the_loop(monkeypatch, tmp_path, capsys):
    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    log = tmp_path / "rt.csv"
    assert main(["run", "--plant", "virtual", *MODEL, "--duration", "0.2", "--no-status",
                 "--realtime-priority", "20", "--log", str(log)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--realtime-priority 20: the system refused real-time priority 20" in err
    assert "rtprio limit" in err and "CAP_SYS_NICE" in err
    assert not log.exists()  # refused before the loop: nothing ran


@pytest.mark.parametrize("value", [0, 100, -3, True, 2.5, "5"])
def test_a_priority_outside_1_to_99_is_refused(value):
    with pytest.raises(ValueError, match="from 1 to 99"):
        _priority.realtime(value)


def test_in_a_subprocess_the_system_grants_it_or_the_run_says_why_not(tmp_path):
    """Whichever this machine does (root or an rtprio limit grants it): granted, the run's
    process is under SCHED_FIFO at that priority; refused, one line and exit 2."""
    log = tmp_path / "rt.csv"
    code = ("import os, sys; from pfcdob.cli import main; import pfcdob.hw.runner as R; "
            "orig = R.run_realtime\n"
            "def spy(*a, **k):\n"
            "    print('loop', os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)\n"
            "    return orig(*a, **k)\n"
            "R.run_realtime = spy\n"
            f"rc = main(['run', '--plant', 'virtual', *{MODEL!r}, '--duration', '0.2', "
            f"'--no-baseline', '--no-status', '--quiet', '--realtime-priority', '3', "
            f"'--log', {str(log)!r}])\n"
            "print('after', os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)\n"
            "sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    if p.returncode == 2:
        assert "the system refused real-time priority 3" in p.stderr, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1
        return
    assert p.returncode in (0, 1), p.stderr
    assert f"loop {os.SCHED_FIFO} 3" in p.stdout  # the paced loop ran under it
    assert f"after {os.SCHED_OTHER} 0" in p.stdout  # and the thread was given back
    assert _header(log)["scheduling"] == {"policy": "SCHED_FIFO", "priority": 3}
