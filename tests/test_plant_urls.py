"""Plant URLs and bench files: backends without editing pfcdob (pfcdob.hw.registry,
pfcdob.hw.bench, pfcdob.cli._bench) and the example backend package."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import textwrap
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

import pfcdob
from pfcdob.cli import main
from pfcdob.hw import registry
from pfcdob.hw.backends import BackendError, VirtualBackend
from pfcdob.hw.bench import BenchFileError, Conversion, ConvertedBackend, load_bench
from pfcdob.hw.registry import PlantURLError, open_plant, parse_plant_url
from pfcdob.hw.runlog import read_log_header

ROOT = Path(__file__).resolve().parents[1]


# -- URLs -----------------------------------------------------------------------------------
@pytest.mark.parametrize("url, expect", [
    ("virtual", ("virtual", "", {})),
    ("udp://127.0.0.1:47900", ("udp", "//127.0.0.1:47900", {})),
    ("serial:/dev/ttyACM0?baudrate=230400", ("serial", "/dev/ttyACM0", {"baudrate": 230400})),
    ("python:my.mod:Rig?device=Dev1&gain=2.5&fast=true",
     ("python", "my.mod:Rig", {"device": "Dev1", "gain": 2.5, "fast": True})),
    ("mydaq:Dev1?rate=1e3&name=", ("mydaq", "Dev1", {"rate": 1000.0, "name": ""})),
    ("x:a?v=nan", ("x", "a", {"v": "nan"})),  # not a number: kept as the text
])
def test_urls_parse_to_scheme_address_and_typed_options(url, expect):
    assert parse_plant_url(url) == expect


@pytest.mark.parametrize("url, match", [
    ("", "empty"),
    ("?a=1", "expected SCHEME:ADDRESS"),
    ("virtual?a", "key=value"),
    ("virtual?a=1&a=2", "given twice"),
    ("virtual?1a=2", "identifier"),
    ("tcp://x", "no backend registered for 'tcp' (known: python, serial, udp, virtual"),
    ("python:nosuch_pfcdob_module:X", "cannot import 'nosuch_pfcdob_module'"),
    ("python:pfcdob:NoSuchThing", "has no 'NoSuchThing'"),
    ("python:pfcdob", "expected python:MODULE:CLASS"),
    ("udp://localhost", "expected udp://HOST:PORT"),
    ("udp://127.0.0.1:9?connect_timeout=0.05", "no answer from udp://127.0.0.1:9"),
    ("serial:", "expected serial:DEVICE"),
    ("serial:/dev/does-not-exist-pfcdob", "cannot open serial port"),
    ("virtual?bogus=1", "unexpected keyword argument 'bogus'"),
    ("virtual?ts=0.001", "the command's --ts"),
    ("python:pfcdob:FOPDT", "FOPDT"),  # not constructible from options
    ("python:pfcdob:PFC_DOB_NOT_A_THING", "has no"),
])
def test_every_bad_url_is_one_line_naming_it(url, match):
    with pytest.raises(PlantURLError) as exc:
        open_plant(url, ts=0.002, seed=0)
    msg = str(exc.value)
    assert match in msg and "\n" not in msg, msg


def test_the_builtin_backends_are_registered_as_entry_points():
    eps = {ep.name: ep.value for ep in metadata.entry_points(group=registry.ENTRY_POINT_GROUP)}
    assert eps["virtual"] == "pfcdob.hw.backends:VirtualBackend"
    assert eps["udp"] == "pfcdob.hw.backends:UDPBackend"
    assert eps["serial"] == "pfcdob.hw.backends:SerialBackend"


def _user_module(tmp_path: Path, monkeypatch, text: str, name: str = "pfcdob_user_rig") -> str:
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(text))
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(name, None)
    return name


RIG = """
    import pfcdob
    from pfcdob.hw.backends import VirtualBackend

    class Rig(VirtualBackend):
        '''A user's backend: the finger at its own sample time, with an option.'''
        def __init__(self, ts, seed=0, label="rig"):
            super().__init__(pfcdob.BalloonFinger(seed=seed, ts=ts))
            self.ts, self.label = ts, label

    class Bare:
        '''Has read but no write or close.'''
        def read(self, timeout):
            return 0.0

    class Boom:
        def __init__(self):
            raise RuntimeError("the vendor driver is not loaded")
"""


def test_a_users_class_gets_its_options_and_the_commands_ts(tmp_path, monkeypatch):
    mod = _user_module(tmp_path, monkeypatch, RIG)
    be = open_plant(f"python:{mod}:Rig?seed=4&label=left", ts=0.001, baudrate=9600)
    assert (be.ts, be.label) == (0.001, "left")  # baudrate: not in its signature, not given
    assert be.plant.ts == 0.001 and "seed=4" in repr(be.plant)
    with pytest.raises(PlantURLError, match="is not a backend: it has no write, close"):
        open_plant(f"python:{mod}:Bare", ts=0.002)
    with pytest.raises(PlantURLError, match="RuntimeError: the vendor driver is not loaded"):
        open_plant(f"python:{mod}:Boom", ts=0.002)


def test_an_installed_package_registers_a_scheme(tmp_path, monkeypatch):
    """An entry point of the group names a scheme (here added to what the metadata lists):
    ``rig:ADDRESS`` builds its class with the address first."""
    mod = _user_module(tmp_path, monkeypatch, RIG + """
    class Addressed(Rig):
        def __init__(self, address, ts):
            super().__init__(ts)
            self.address = address
    """)
    eps = {**registry.schemes(), "rig": metadata.EntryPoint(
        name="rig", value=f"{mod}:Addressed", group=registry.ENTRY_POINT_GROUP)}
    monkeypatch.setattr(registry, "schemes", lambda: eps)
    be = open_plant("rig:left-hand", ts=0.002)
    assert be.address == "left-hand"
    eps["broken"] = metadata.EntryPoint(name="broken", value="nosuch_pfcdob_pkg:X",
                                        group=registry.ENTRY_POINT_GROUP)
    with pytest.raises(PlantURLError, match="registered for 'broken' does not load"):
        open_plant("broken:x", ts=0.002)


def test_cli_runs_a_users_backend_and_refuses_it_without_limits(tmp_path, monkeypatch, capsys):
    mod = _user_module(tmp_path, monkeypatch, RIG)
    url = f"python:{mod}:Rig"
    rc = main(["run", "--plant", url, "--duration", "0.3", "--no-baseline", "--quiet"])
    assert rc == 2 and "--u-min and --u-max" in capsys.readouterr().err
    log = tmp_path / "r.csv"
    f = pfcdob.BalloonFinger()
    rc = main(["run", "--plant", url, "--u-min", repr(f.u_min), "--u-max", repr(f.u_max),
               "--gain", "38", "--time-constant", "0.42", "--delay", "0.044",
               "--duration", "0.3", "--no-baseline", "--quiet", "--no-status",
               "--log", str(log), "--reference", "0.5"])
    assert rc in (0, 1), capsys.readouterr()  # the verdict on 0.3 s is not the point here
    head = read_log_header(log)
    assert head["config"]["plant"] == url and head["config"]["backend"]["type"] == "virtual"


# -- bench files ----------------------------------------------------------------------------
BENCH = """
plant = "virtual"
u_min = -0.4
u_max = 0.18
safe_command = 0.01
ts = 0.002
hold_samples = 6

[sensor]
unit = "V"
scale = 5.0
offset = -2.5

[command]
unit = "V"
table = [[-0.5, 0.0], [0.0, 5.0], [0.5, 10.0]]
"""


def _bench(tmp_path: Path, text: str = BENCH, name: str = "bench.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_a_bench_file_reads_back_its_values(tmp_path):
    b = load_bench(_bench(tmp_path))
    assert (b.plant, b.u_min, b.u_max, b.safe_command, b.ts, b.hold_samples) == (
        "virtual", -0.4, 0.18, 0.01, 0.002, 6)
    assert b.sensor == Conversion("V", 5.0, -2.5)
    assert b.command.domain == (-0.5, 0.5)
    assert b.to_dict()["command"]["table"][1] == [0.0, 5.0]


def _edit(key: str, line: str) -> str:
    """BENCH with the line of ``key`` (top level, or first in a table) replaced."""
    out, done = [], False
    for ln in BENCH.splitlines():
        if not done and ln.split("=")[0].strip() == key:
            out.append(line)
            done = True
        else:
            out.append(ln)
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("text, match", [
    (BENCH + "colour = 1\n", "colour: unknown key"),
    (BENCH.replace("unit = \"V\"\nscale = 5.0", "unit = \"V\"\nscael = 5.0"),
     "sensor.scael: unknown key"),
    (_edit("plant", ""), "plant: missing"),
    (_edit("u_max", ""), "u_max: missing"),
    (_edit("u_min", "u_min = 0.3"), "u_min 0.3 must be below u_max 0.18"),
    (_edit("u_min", "u_min = nan"), "u_min: must be finite"),
    (_edit("u_min", "u_min = \"low\""), "u_min: must be a number"),
    (_edit("safe_command", "safe_command = 0.5"), "safe_command 0.5 is outside"),
    (_edit("ts", "ts = 0"), "ts: must be > 0"),
    (_edit("hold_samples", "hold_samples = 2.5"), "hold_samples: must be an integer"),
    (_edit("plant", "plant = 3"), "plant: must be a plant URL string"),
    (BENCH.replace("scale = 5.0", "scale = 0.0"), "sensor.scale: must not be 0"),
    (BENCH.replace("[0.0, 5.0]", "[-0.5, 5.0]"), "command.table[1]: x must increase"),
    (BENCH.replace("[0.5, 10.0]", "[0.5]"), "command.table[2]: must be an [x, y] pair"),
    (BENCH.replace("[[-0.5, 0.0], [0.0, 5.0], [0.5, 10.0]]", "[[-0.3, 1.0], [0.5, 9.0]]"),
     "command.table covers [-0.3, 0.5] MPa, not the limits"),
    (BENCH.replace("table = [[-0.5", "scale = 2.0\ntable = [[-0.5"), "not both"),
    (BENCH.replace("[command]", "command = 1\n[x]"), "unknown key"),
    ("plant = ", "not valid TOML"),
])
def test_every_bad_bench_file_is_one_line_naming_the_key(tmp_path, text, match, capsys):
    p = _bench(tmp_path, text)
    with pytest.raises(BenchFileError, match=match.replace("[", r"\[").replace("]", r"\]")):
        load_bench(p)
    rc = main(["check", "--bench", str(p), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and str(p) in err, err


def test_conversions_linear_and_tabulated_against_their_definition():
    lin = Conversion("V", scale=5.0, offset=-2.5)
    assert lin(0.5) == 0.0 and lin(0.7) == pytest.approx(1.0)
    tab = Conversion("V", table=((0.0, 0.0), (1.0, 10.0), (3.0, 14.0)))
    for x, y in ((0.0, 0.0), (0.5, 5.0), (1.0, 10.0), (2.0, 12.0), (3.0, 14.0)):
        assert tab(x) == pytest.approx(y, abs=1e-12)
    assert math.isnan(tab(-0.01)) and math.isnan(tab(3.01)) and math.isnan(tab(math.nan))


def test_a_converted_backend_speaks_newtons_and_mpa():
    """The finger behind a device that speaks volts (V = 0.5 + 0.2 F; u = (V - 5) / 10),
    seen through the inverse conversions, is the finger."""

    class Volts(VirtualBackend):
        def read(self, timeout=0.0):
            return 0.5 + 0.2 * super().read(timeout)

        def write(self, v, safe=False):
            super().write((v - 5.0) / 10.0, safe)

    a, b = pfcdob.BalloonFinger(seed=0), pfcdob.BalloonFinger(seed=0)
    conv = ConvertedBackend(Volts(a), Conversion("V", 5.0, -2.5),
                            Conversion("V", table=((-0.5, 0.0), (0.5, 10.0))))
    ref = VirtualBackend(b)
    for u in np.linspace(-0.2, 0.15, 200):
        conv.write(float(u))
        ref.write(float(u))
        assert conv.read(0.0) == pytest.approx(ref.read(0.0), abs=1e-9)
    assert conv.confirm_safe() is False and conv.events == ref.events  # delegated
    with pytest.raises(BackendError, match="outside the bench's command table: not sent"):
        conv.write(0.6)
    assert conv.last_command == pytest.approx(ref.last_command)  # the MPa that arrived


def test_cli_values_must_agree_with_the_bench_and_limits_may_only_narrow(tmp_path, capsys):
    p = str(_bench(tmp_path))
    for argv, match in ((["--u-max", "0.2"], "--u-max 0.2 widens the bench file's u_max 0.18"),
                        (["--u-min", "-0.5"], "--u-min -0.5 widens"),
                        (["--ts", "0.001"], "--ts 0.001 and the bench file's ts = 0.002"),
                        (["--plant", "udp://127.0.0.1:9"], "--plant udp://127.0.0.1:9 and the "
                         "bench file's plant = 'virtual'"),
                        (["--safe-command", "0"],
                         "--safe-command 0.0 and the bench file's safe_command = 0.01")):
        rc = main(["check", "--bench", p, "--no-progress", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and match in err, err


def test_check_with_a_bench_file_uses_its_values_and_reports_it(tmp_path, capsys, monkeypatch):
    """The bench's limits, safe command, ts and conversions reach the session (the pulse is
    a tenth of the room from the bench's safe command to its u_max, narrowed here)."""
    import pfcdob.hw.check as hc

    seen = {}
    real = hc.commission

    def spy(backend, ts, u_limits, **kw):
        seen.update(backend=backend, ts=ts, u_limits=u_limits, safe=kw["safe_command"])
        return real(backend, ts, u_limits, **{**kw, "loop_seconds": 0.2})

    monkeypatch.setattr(hc, "commission", spy)
    text = BENCH.replace("[sensor]\nunit = \"V\"\nscale = 5.0\noffset = -2.5\n", "").replace(
        "[command]\nunit = \"V\"\ntable = [[-0.5, 0.0], [0.0, 5.0], [0.5, 10.0]]\n", "")
    p = _bench(tmp_path, text)
    rc = main(["check", "--bench", str(p), "--u-max", "0.15", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert (seen["ts"], seen["u_limits"], seen["safe"]) == (0.002, (-0.4, 0.15), 0.01)
    assert d["details"]["pulse"]["height_mpa"] == pytest.approx((0.15 - 0.01) / 10)
    assert d["bench"]["source"] == str(p) and rc == 0, d["reasons"]


def test_run_and_tune_keep_the_bench_file_in_the_log_and_the_design(tmp_path, capsys):
    from pfcdob.modelio import Design, dumps_design, load_design

    p = _bench(tmp_path, BENCH.replace("[sensor]", "[x]").split("[x]")[0])
    log = tmp_path / "run.csv"
    rc = main(["run", "--bench", str(p), "--duration", "0.3", "--gain", "38",
               "--time-constant", "0.42", "--delay", "0.044", "--no-baseline", "--quiet",
               "--no-status", "--log", str(log), "--reference", "0.5"])
    assert rc in (0, 1), capsys.readouterr()
    cfg = read_log_header(log)["config"]
    assert cfg["bench"]["source"] == str(p) and cfg["bench"]["text"] == p.read_text()
    run = cfg["run"]
    assert run["u_min"] == -0.4 and run["safe_command"] == 0.01 and run["hold_samples"] == 6
    # the design file's [bench] record reads back equal, whatever the text holds
    text = p.read_text() + '# "quotes", \\ backslashes, tabs\t and ünïcode\n'
    d = Design(pfcdob.FOPDT(38, 0.42, 0.044), bench_source=str(p), bench_text=text)
    q = tmp_path / "design.toml"
    q.write_text(dumps_design(d))
    assert load_design(q) == d


# -- the example backend package ------------------------------------------------------------
@pytest.mark.slow
def test_the_example_backend_package_installs_and_passes_its_tests(tmp_path):
    """examples/backends/simdaq, built and installed (no network: no build isolation),
    registers ``simdaq:`` by its entry point, and its own tests pass against it."""
    src = tmp_path / "simdaq"
    shutil.copytree(ROOT / "examples" / "backends" / "simdaq", src)
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                        "--no-build-isolation", "--no-index", "--target", str(target), str(src)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import os

    # prepended: the pfcdob under test stays the one this suite imports
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(target), os.environ.get("PYTHONPATH", "")) if p)}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "tests"], cwd=src, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "4 passed" in r.stdout


class _VoltHand:
    """A stand-in for a two-channel DAQ: it reads volts (0.5 V per N, offset 1 V) and
    takes volts (40 V per MPa); what it was sent is kept."""

    channels = 2

    def __init__(self):
        self.sent, self.events = [], {}

    def read(self, timeout):
        return np.array([1.0 + 0.5 * 2.0, 1.0 + 0.5 * 3.0])  # 2 N and 3 N

    def write(self, u, safe=False):
        self.sent.append(np.asarray(u, dtype=float).copy())


def test_a_bench_converts_every_channel_of_a_multi_channel_backend():
    """The bench's conversions apply to each channel alike: N from volts per channel, and
    MPa to volts per channel; a command outside the table for one channel sends nothing
    (checked against the stand-in's own calibration)."""
    sensor = Conversion("V", scale=2.0, offset=-2.0)  # N = 2 V - 2
    command = Conversion("V", table=((-0.1, -4.0), (0.0, 0.0), (0.2, 8.0)))
    be = ConvertedBackend(_VoltHand(), sensor, command)
    np.testing.assert_allclose(be.read(0.0), [2.0, 3.0], rtol=0, atol=1e-12)
    be.write(np.array([0.05, -0.05]))
    np.testing.assert_allclose(be.backend.sent[-1], [2.0, -2.0], rtol=0, atol=1e-12)
    with pytest.raises(BackendError, match=r"command 0\.3 MPa is outside"):
        be.write(np.array([0.1, 0.3]))
    assert len(be.backend.sent) == 1  # nothing of the refused frame was sent
    assert be.channels == 2  # the rest is the backend's


def test_run_on_a_hand_takes_a_bench_file_and_logs_it(tmp_path, capsys):
    """``--bench`` on a multi-channel plant (refused before): its plant, limits, safe
    command and hold, and the file in the log header."""
    (tmp_path / "b.toml").write_text('plant = "virtual-hand:2"\nu_min = -0.3\nu_max = 0.15\n'
                                     "safe_command = 0.01\nhold_samples = 6\n"
                                     '[command]\nunit = "MPa"\ntable = [[-0.5, -0.5], '
                                     "[0.5, 0.5]]\n")
    rep, log = tmp_path / "r.json", tmp_path / "h.csv"
    assert main(["run", "--bench", str(tmp_path / "b.toml"), "--gain", "50",
                 "--time-constant", "0.4", "--delay", "0.07", "--duration", "0.4",
                 "--no-status", "--no-baseline", "--log", str(log), "--report",
                 str(rep)]) in (0, 1)
    capsys.readouterr()
    head = read_log_header(log)
    assert head["config"]["bench"]["plant"] == "virtual-hand:2"
    assert head["config"]["channels"] == 2
    cfg = head["config"]["run"]
    assert (cfg["u_min"], cfg["u_max"], cfg["safe_command"], cfg["hold_samples"]) == \
        (-0.3, 0.15, 0.01, 6)
    assert json.loads(rep.read_text())["safe_command"] == 0.01
    # the backend the run drove is the bench's, with its conversion
    assert head["config"]["backend"]["conversions"]["command"]["unit"] == "MPa"
