"""The studio's computations and JSON API (pfcdob.studio): numbers against simulate(),
the checks on bad input, the token and Origin guards, the exports against the CLI."""

from __future__ import annotations

import io
import math
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("starlette")
from starlette.testclient import TestClient

import pfcdob
from pfcdob import metrics as _metrics
from pfcdob.paper.config import ExperimentConfig
from pfcdob.studio.app import create_app
from pfcdob.studio.compute import Studio

MODEL = pfcdob.FOPDT(52.82, 0.385, 0.068)


@pytest.fixture(scope="module")
def studio():
    return Studio(MODEL)


@pytest.fixture(scope="module")
def client(studio):
    return TestClient(create_app(studio))


def _simulate_truth(design, plant, exp):
    """The same experiment by pfcdob.simulate and pfcdob.metrics, independently."""
    cfg = ExperimentConfig()
    i = ("step_1", "step_2", "step_3").index(exp) if exp != "sinusoid" else None
    ref = cfg.sinusoid() if i is None else pfcdob.Step(cfg.steps[i])
    dur = cfg.sinusoid_periods / cfg.sinusoid_frequency if i is None else cfg.step_duration
    m = MODEL.rounded(cfg.ts)
    kw = dict(u_min=design["u_min"], u_max=design["u_max"])
    ctls = {"pfc": pfcdob.PFCDOB(m, cfg.ts, design["tclrt"], dob=False, **kw),
            "pfc_dob": pfcdob.PFCDOB(m, cfg.ts, design["tclrt"], cutoff_hz=design["cutoff_hz"],
                                     **kw),
            "pid": pfcdob.PIDController.from_fopdt(m, cfg.ts, **kw)}
    out = {}
    for name, c in ctls.items():
        res = pfcdob.simulate(c, plant, ref, dur, preview=(i is None and name != "pid"))
        if i is None:
            out[name] = _metrics.tracking_metrics(res.t, res.r, res.y,
                                                  skip=1.0 / cfg.sinusoid_frequency)
        else:
            out[name] = _metrics.step_metrics(res.t, res.r, res.y)
            out[name]["input_std"] = float(np.std(res.u[len(res.u) - len(res.u) // 4:]))
    return out


@pytest.mark.parametrize("plant", ["experiment", "nominal", "mismatch"])
def test_simulate_equals_pfcdob_simulate(client, studio, plant):
    design = {"tclrt": 0.12, "cutoff_hz": 3.0, "dob": True, "u_min": studio.u_min,
              "u_max": studio.u_max}
    body = {"design": design,
            "plant": {"gain_factor": 0.7, "time_constant_factor": 1.3, "delay_add": 0.01}
            if plant == "mismatch" else plant}
    r = client.post("/api/simulate", json=body)
    assert r.status_code == 200, r.text
    got = r.json()
    if plant == "mismatch":
        truth_plant = pfcdob.LTIPlant(pfcdob.FOPDT(52.82 * 0.7, 0.385 * 1.3, 0.078), 0.002)
    else:
        cfg = ExperimentConfig()
        truth_plant = cfg.make_plant() if plant == "nominal" else cfg.make_experiment_plant()
    for exp in ("step_2", "sinusoid"):
        truth = _simulate_truth(design, truth_plant, exp)
        for name in ("pfc", "pfc_dob", "pid"):
            for k, v in got["metrics"][exp][name].items():
                assert v == pytest.approx(truth[name][k], rel=1e-9, abs=1e-9), (exp, name, k)
    assert set(got["traces"]["step_1"]) >= {"t", "r", "pfc", "pfc_dob", "pid"}
    qd = got["q_delta"]
    assert qd["peak"] == max(max(c) for c in qd["curves"].values()) > 0
    # the number says what it is: the plant, the force, the frequency, the cutoff
    assert qd["peak"] == max(qd["curves"][qd["peak_curve"]]) and qd["cutoff_hz"] == 3.0
    assert f"max |Q_d Δ| {qd['peak']:.2f} on " in qd["describes"]
    assert "Q cutoff 3 Hz" in qd["describes"] and "Hz)" in qd["describes"]
    if plant == "mismatch":
        assert "the model plant" in qd["describes"]
    else:
        assert f"the {plant} finger's small-signal model at {qd['peak_curve']}" \
            in qd["describes"] and qd["peak_curve"].endswith(" N")


def test_q_delta_curve_is_the_observers_inner_loop_on_the_linearised_finger(client, studio):
    """The page's |Q_d Delta| at 2 N is the observer's inner loop F_u z^-1 + F_y P built by
    pfcdob.analysis from the controller's own coefficients (not the rule's formula the
    studio itself uses) on the finger's small-signal model there."""
    from pfcdob.analysis import loop

    got = client.post("/api/simulate", json={"design": {"cutoff_hz": 2.0},
                                             "plant": "nominal",
                                             "experiments": ["step_1"]}).json()["q_delta"]
    f = np.asarray(got["freq_hz"])
    lin = ExperimentConfig().make_plant().linearize(2.0)
    inner = loop(pfcdob.PFCDOB(MODEL.rounded(0.002), 0.002, 0.1, cutoff_hz=2.0), lin).inner
    truth = np.abs(np.squeeze(inner(np.exp(2j * np.pi * f * 0.002))))
    np.testing.assert_allclose(got["curves"]["2 N"], truth, rtol=1e-7)


@pytest.mark.parametrize("body, reason", [
    ({"design": {"tclrt": "x"}}, "design.tclrt must be a finite number"),
    ({"design": {"tclrt": -0.1}}, "design.tclrt must be > 0"),
    ({"design": {"cutoff_hz": 250.0}}, "below Nyquist (250 Hz)"),
    ({"design": {"tclrt": 0.1, "gain": 3}}, "design: unknown key 'gain'"),
    ({"design": {}, "plants": "x"}, "unknown key 'plants'"),
    ({}, "needs a 'design' object"),
    ({"design": {}, "plant": "moon"}, "plant must be 'nominal', 'experiment'"),
    ({"design": {}, "plant": {"gain_factor": 0}}, "must be > 0"),
    ({"design": {}, "experiments": ["step_9"]}, "unknown experiment 'step_9'"),
    ({"design": {"u_min": 1.0, "u_max": 0.5}}, "must be below design.u_max"),
    ({"design": {"dob": 1}}, "design.dob must be true or false"),
    ({"design": {}, "model": {"delay": -1.0}}, "model:"),
    # physical ranges, said in the value's terms (not an overflow deep inside)
    ({"design": {"tclrt": 1e308}}, "the prediction horizon is inf samples"),
    ({"design": {}, "model": {"gain": 1e308}}, "gain 1e+308 (output units per input unit"),
    ({"design": {}, "model": {"time_constant": 1e-300}},
     "time constant 1e-300 s is below the sample time's resolution"),
    ([1, 2], "the request must be an object"),
])
def test_bad_input_is_a_400_with_one_line(client, body, reason):
    r = client.post("/api/simulate", json=body)
    assert r.status_code == 400
    msg = r.json()["error"]
    assert reason in msg and "\n" not in msg and "Traceback" not in msg


def test_non_json_and_non_finite_json_are_400(client):
    for raw in (b"{", b'{"design": {"tclrt": NaN}}', b'{"design": {"tclrt": Infinity}}'):
        r = client.post("/api/simulate", content=raw,
                        headers={"Content-Type": "application/json"})
        assert r.status_code == 400 and "\n" not in r.json()["error"]


def test_exports_equal_the_cli(client, tmp_path, monkeypatch):
    from pfcdob.cli import main
    from pfcdob.modelio import load_design

    body = {"design": {"tclrt": 0.1, "cutoff_hz": 2.0, "dob": True, "u_min": -0.4,
                       "u_max": 0.18}}
    toml = client.post("/api/export/design", json=body)
    assert toml.status_code == 200
    (tmp_path / "design.toml").write_bytes(toml.content)
    d = load_design(tmp_path / "design.toml")
    assert (d.tclrt, d.cutoff_hz, d.dob, d.u_min, d.u_max) == (0.1, 2.0, True, -0.4, 0.18)
    assert d.model == MODEL
    z = client.post("/api/export/c", json=body)
    assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
    monkeypatch.chdir(tmp_path)
    assert main(["export-c", "--design", "design.toml", "--out", "c"]) == 0
    with zipfile.ZipFile(io.BytesIO(z.content)) as zf:
        assert sorted(zf.namelist()) == ["pfcdob_ctl.c", "pfcdob_ctl.h"]
        for name in zf.namelist():
            assert zf.read(name).decode() == (tmp_path / "c" / name).read_text(), name


def test_population_runs_200_fingers_pfc_against_pfc_dob(client):
    r = client.post("/api/population?n=200", json={"design": {"tclrt": 0.1, "cutoff_hz": 2.0}})
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["n"] == 200
    for k in ("pfc_settling_time", "pfc_dob_settling_time", "pfc_sinusoid_max_error",
              "pfc_dob_sinusoid_max_error"):
        assert len(got["fingers"][k]) == 200
    med = np.nanmedian([math.nan if v is None else v for v in got["fingers"]["pfc_settling_time"]])
    assert got["summary"]["pfc"]["settling_time"]["p50"] == pytest.approx(med)
    bad = client.post("/api/population?n=200", json={"design": {}, "plant": {}})
    assert bad.status_code == 400 and "drawn about a finger" in bad.json()["error"]
    assert client.post("/api/population?n=0", json={"design": {}}).status_code == 400


def test_token_is_required_everywhere_when_set(studio):
    c = TestClient(create_app(studio, token="s3cret"))
    for method, path in (("get", "/"), ("get", "/api/defaults"), ("get", "/static/studio.js"),
                         ("post", "/api/simulate"), ("get", "/api/live/stream"),
                         ("post", "/api/live/safe-stop")):
        assert getattr(c, method)(path).status_code == 403, path
    assert c.get("/api/defaults", headers={"X-Studio-Token": "wrong"}).status_code == 403
    assert c.get("/api/defaults", headers={"X-Studio-Token": "s3cret"}).status_code == 200
    page = c.get("/?token=s3cret")  # the page sets a cookie: its own requests carry it
    assert page.status_code == 200 and "pfcdob_studio_token" in page.headers["set-cookie"]
    assert c.get("/api/defaults").status_code == 200


def test_host_header_is_checked_and_commands_refuse_a_foreign_origin(studio):
    c = TestClient(create_app(studio, hosts={"testserver"}))
    assert c.get("/api/defaults").status_code == 200
    assert c.get("/api/defaults", headers={"Host": "evil.example:80"}).status_code == 403
    r = c.post("/api/live/safe-stop", json={}, headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "another origin" in r.json()["error"]
    r = c.post("/api/live/safe-stop", json={}, headers={"Origin": "http://testserver"})
    assert r.status_code == 400 and "not attached" in r.json()["error"]


def test_live_start_refuses_bad_input(client):
    for body, reason in (({"plant": "tcp://x"}, "no backend registered for 'tcp'"),
                         ({"plant": "udp://127.0.0.1:9"}, "give the plant's input limits"),
                         ({"plant": "virtual", "u_min": 0.0}, "give both u_min and u_max"),
                         ({"plant": "virtual", "u_min": "a", "u_max": 1},
                          "must be numbers"),
                         ({"plant": "virtual", "u_min": 0.2, "u_max": 0.1},
                          "u_min 0.2 must be below u_max 0.1"),
                         ({"duration": -1}, "duration must be"),
                         ({"plant": "virtual", "x": 1}, "unknown key 'x'"),
                         ({"design": {"tclrt": 0}}, "design.tclrt must be > 0")):
        r = client.post("/api/live/start", json=body)
        assert r.status_code == 400 and reason in r.json()["error"], r.text
    r = client.post("/api/live/attach", json={"path": "/nonexistent/ctl.sock"})
    assert r.status_code == 400 and "cannot attach" in r.json()["error"]


def test_cli_studio_refuses_a_public_host_port_and_missing_files(capsys):
    from pfcdob.cli import main

    assert main(["studio", "--port", "70000"]) == 2
    assert "--port must be in" in capsys.readouterr().err
    assert main(["studio", "--model", "/nonexistent.toml", "--port", "0"]) == 2


def test_live_start_runs_the_design_in_its_own_process_and_safe_stops(studio):
    import json
    import time

    from pfcdob.studio.live import Live

    live = Live()
    c = TestClient(create_app(studio, live=live))
    assert not live.run_live
    r = c.post("/api/live/start", json={"design": {"tclrt": 0.1, "cutoff_hz": 2.0},
                                         "plant": "virtual", "duration": 30})
    assert r.status_code == 200, r.text
    started = r.json()
    assert live.run_live  # the studio's computations now run below it
    assert started["pid"] != __import__("os").getpid() and started["hello"]["ts"] == 0.002
    if sys.platform.startswith("linux"):  # the run is not background work: normal priority
        assert os.getpriority(os.PRIO_PROCESS, started["pid"]) == os.getpriority(
            os.PRIO_PROCESS, 0)
    end = time.monotonic() + 30
    n = 0
    while n < 500 and time.monotonic() < end:
        _, msgs = live.messages_after(0)
        n = sum(len(m["t"]) for m in msgs if m["type"] == "samples")
        time.sleep(0.05)
    assert n >= 500
    assert c.post("/api/live/start", json={}).status_code == 400  # one run at a time
    ack = c.post("/api/live/safe-stop", json={}).json()["ack"]
    assert ack["state"] == "safe" and ack["safe_command_written"] is True
    assert live.process.wait(30) == 1  # a safe-stopped run did not complete: verdict failed
    assert not live.run_live
    log = Path(started["log"])
    report = json.loads(log.read_text().splitlines()[-1].removeprefix("# report: "))
    assert report["stop_reason"] == "safe-stop requested on the control channel"
    head = log.read_text().splitlines()[:3]
    assert any('"cutoff_hz": 2.0' in h for h in head)  # the studio's design ran
    live.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a per-thread nice value "
                    "is Linux's (elsewhere the computations run at the normal priority)")
def test_the_computations_run_below_the_priority_of_a_run_beside_them(studio, monkeypatch):
    """While a run the studio watches is live, simulate and population run on a thread
    whose nice value is 10 above the studio's (the threads it starts inherit it); with no
    run live, at the studio's own priority (a busy PC's other programs do not starve
    them). A run that Start spawns keeps the studio's own
    (test_live_start_runs_the_design_in_its_own_process_and_safe_stops)."""
    import threading

    from pfcdob import _priority
    from pfcdob.studio.live import Live

    def where(*a, **k):
        tid = threading.get_native_id()
        seen = {}
        t = threading.Thread(target=lambda: seen.update(
            nice=os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))
        t.start()
        t.join()
        return {"nice": os.getpriority(os.PRIO_PROCESS, tid), "child": seen["nice"],
                "main": threading.main_thread().native_id == tid}

    live = Live()
    c = TestClient(create_app(studio, live=live))
    base = os.getpriority(os.PRIO_PROCESS, 0)
    low = min(19, base + _priority.BACKGROUND_NICE)
    for name in ("simulate", "population"):
        monkeypatch.setattr(studio, name, where)
        for running, nice in ((False, base), (True, low)):
            monkeypatch.setattr(Live, "run_live", property(lambda self, r=running: r))
            got = c.post(f"/api/{name}", json={}).json()
            assert got == {"nice": nice, "child": nice, "main": False}, (name, running)
    assert os.getpriority(os.PRIO_PROCESS, 0) == base  # the caller's thread is unchanged


def test_the_docs_quote_the_recorded_browser_measurements():
    """docs/studio.md's latency and frame rate are those `make screenshots` recorded (the
    figures as measured; the latency budget is benchmarks/bench_studio_stack.py's, not a
    property of a recorded file)."""
    import json
    import re

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "studio.md").read_text()
    lat = json.loads((root / "docs" / "img" / "studio-latency.json").read_text())
    m = re.search(r"median (\d+) ms,\s+max (\d+) ms over 20 changes", doc)
    assert m and (int(m[1]), int(m[2])) == (round(lat["median_ms"]), round(lat["max_ms"]))
    assert len(lat["samples_ms"]) == 20 and lat["median_ms"] > 0
    fps = json.loads((root / "docs" / "img" / "studio-live.json").read_text())["fps"]
    m = re.search(r"at (\d+) frames a\s+second", doc)
    assert m and int(m[1]) == round(fps) and fps >= 20


def test_overflowing_nested_and_out_of_range_input_is_a_400(client):
    for body, reason in (({"design": {"tclrt": 10 ** 400}}, "finite number"),
                         ({"design": {}, "model": {"delay": 5000.0}}, "model:"),
                         ({"design": {}, "plant": {"delay_add": 5000.0}}, "model:")):
        r = client.post("/api/simulate", json=body)
        assert r.status_code == 400 and reason in r.json()["error"], r.text
    deep = b"[" * 100_000 + b"]" * 100_000
    r = client.post("/api/simulate", content=deep, headers={"Content-Type": "application/json"})
    assert r.status_code == 400
    r = client.post("/api/simulate", content=b"x" * (2 << 20))
    assert r.status_code == 400 and "too large" in r.json()["error"]


def test_every_post_refuses_a_foreign_origin(client):
    for path in ("/api/simulate", "/api/population", "/api/export/c", "/api/live/start"):
        r = client.post(path, json={"design": {}}, headers={"Origin": "http://evil.example"})
        assert r.status_code == 403, path
    r = client.post("/api/simulate", json={"design": {}, "experiments": ["step_1"]},
                    headers={"Origin": "http://testserver"})
    assert r.status_code == 200


def test_attach_refuses_what_is_not_a_control_socket(client, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = client.post("/api/live/attach", json={"path": str(f)})
    assert r.status_code == 400 and "not a control socket" in r.json()["error"]


@pytest.mark.slow
def test_stopping_the_studio_stops_a_run_it_started(tmp_path, machine_load):
    """SIGINT to ``pfcdob studio`` (Ctrl-C) with an open event stream and a run it
    started: the server ends and the run ends on its safe command."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    import urllib.request

    cli = [sys.executable, "-c", "import sys; from pfcdob.cli import main; sys.exit(main())"]
    p = subprocess.Popen([*cli, "studio", "--port", "0"], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        url = ""
        while not url:
            line = p.stdout.readline()
            assert line, "the studio did not start"
            if line.startswith("studio: "):
                url = line.split(" ", 1)[1].strip()
        req = urllib.request.Request(url + "api/live/start", method="POST", data=json.dumps(
            {"design": {"cutoff_hz": 2.0}, "duration": 60}).encode())
        started = json.loads(urllib.request.urlopen(req, timeout=60).read())
        stream = urllib.request.urlopen(url + "api/live/stream", timeout=30)  # kept open
        assert stream.readline()
        p.send_signal(signal.SIGINT)
        p.wait(30)
        end = time.monotonic() + 30
        while time.monotonic() < end:
            try:
                os.kill(started["pid"], 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            raise AssertionError("the started run is still running")
        report = json.loads(Path(started["log"]).read_text().splitlines()[-1]
                            .removeprefix("# report: "))
        assert report["stop_reason"] in ("safe-stop requested on the control channel",
                                         "SIGINT")
        assert report["safe_command_written"] is True
    finally:
        if p.poll() is None:
            p.kill()


def test_ctrl_c_with_an_event_stream_open_is_one_line(tmp_path):
    """SIGINT to ``pfcdob studio`` while a Live event stream is open: the streams end first,
    so the server stops at once with one line (no uvicorn ERROR, no traceback), 130."""
    import signal
    import subprocess
    import sys
    import urllib.request

    cli = [sys.executable, "-c", "import sys; from pfcdob.cli import main; sys.exit(main())"]
    p = subprocess.Popen([*cli, "studio", "--port", "0"], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        seen, url = [], ""
        while not url:
            line = p.stdout.readline()
            assert line, "the studio did not start: " + "".join(seen)
            seen.append(line)
            if line.startswith("studio: "):
                url = line.split(" ", 1)[1].strip()
        seen.append(p.stdout.readline())  # the model line
        # open once urlopen returns: the headers came, the stream's handler runs
        stream = urllib.request.urlopen(url + "api/live/stream", timeout=30)
        p.send_signal(signal.SIGINT)
        rc = p.wait(30)
        rest = p.stdout.read()
        stream.close()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stdout.close()
    assert rc == 130, rest
    assert rest.strip() == "pfcdob studio: interrupted", rest


def test_live_start_runs_a_virtual_hand_with_the_design_for_every_finger(studio):
    """Start on ``virtual-hand:N`` needs no limits (the fingers' own, as ``virtual``): the
    run's hello and samples are of N channels, its end counts each channel's."""
    import time

    from pfcdob.studio.live import Live

    live = Live()
    c = TestClient(create_app(studio, live=live))
    r = c.post("/api/live/start", json={"plant": "virtual-hand:2", "duration": 1,
                                         "reference": "1.5"})
    assert r.status_code == 200, r.text
    assert r.json()["hello"]["channels"] == 2
    end = time.monotonic() + 30
    while live.ended is None and time.monotonic() < end:
        time.sleep(0.05)
    _, msgs = live.messages_after(0)
    samples = [m for m in msgs if m["type"] == "samples"]
    assert samples and all(len(m["y"]) == 2 for m in samples)
    assert live.ended["channels"] == 2 and len(live.ended["held_per_channel"]) == 2
    assert live.process.wait(30) in (0, 1)  # it ran to its verdict
    live.close()
