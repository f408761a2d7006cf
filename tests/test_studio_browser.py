"""pfcdob studio in a real browser: Playwright driving the system Chromium.

The studio runs as a user starts it (``pfcdob studio --port 0`` in a process of
its own); the page is driven through its labelled inputs. Screenshots go to
``$PFCDOB_SCREENSHOTS`` when set (``make screenshots`` writes docs/img/).
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

sync_api = pytest.importorskip("playwright.sync_api")

import pfcdob  # noqa: E402
from pfcdob import metrics as _metrics  # noqa: E402
from pfcdob.paper.config import ExperimentConfig  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
CLI = [sys.executable, "-c", "import sys; from pfcdob.cli import main; sys.exit(main())"]
#: the latency budget of one design change, median of 20 (ms)
LATENCY_BUDGET_MS = 150.0


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI"):
        pytest.fail("chromium is required in CI (.ci/run installs it)")
    pytest.skip("chromium not installed")


def _start_studio(*extra: str) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen([*CLI, "studio", "--port", "0", *extra], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    end = time.monotonic() + 120
    while time.monotonic() < end:
        line = p.stdout.readline()
        if line.startswith("studio: "):
            return p, line.split(" ", 1)[1].strip()
        if not line and p.poll() is not None:
            break
    p.kill()
    pytest.fail("pfcdob studio did not print its URL")


@pytest.fixture(scope="module")
def server():
    p, url = _start_studio()
    yield url
    p.terminate()
    p.wait(10)


@pytest.fixture(scope="module")
def browser():
    exe = _chromium()
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def page(browser, server):
    ctx = browser.new_context(viewport={"width": 1400, "height": 1100}, accept_downloads=True)
    pg = ctx.new_page()
    pg.console_errors = []
    pg.requests = []
    pg.on("console", lambda m: m.type == "error" and pg.console_errors.append(m.text))
    pg.on("pageerror", lambda e: pg.console_errors.append(str(e)))
    pg.on("request", lambda r: pg.requests.append(r.url))
    pg.goto(server)
    pg.wait_for_selector("body[data-ready='1']", timeout=60_000)
    yield pg
    ctx.close()


def _shot(pg, name: str) -> None:
    out = os.environ.get("PFCDOB_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        pg.screenshot(path=str(Path(out) / name), full_page=True)


def _updates(pg) -> int:
    return int(pg.evaluate("document.body.dataset.updates || '0'"))


def _change(pg, label: str, value: float) -> None:
    n = _updates(pg)
    pg.get_by_label(label, exact=True).fill(f"{value:g}")
    pg.wait_for_function(f"Number(document.body.dataset.updates) > {n}", timeout=30_000)
    pg.wait_for_function("!document.getElementById('error').textContent")


def test_page_loads_without_errors_or_outside_requests(page, server):
    origin = server.split("/")[2]
    assert page.console_errors == []
    outside = [u for u in page.requests if u.split("/")[2] != origin
               and not u.startswith(("data:", "blob:"))]
    assert outside == [], outside
    assert page.get_by_label("T_CLRT [s]", exact=True).is_visible()
    assert page.get_by_label("Q cutoff [Hz]", exact=True).is_visible()
    assert page.get_by_role("table", name="metrics").is_visible()
    _shot(page, "studio-design.png")


def _truth(request: dict, exp: str) -> dict:
    """PFC+DOB on the experiment plant by pfcdob.simulate, as the page's design."""
    cfg = ExperimentConfig()
    d, m = request["design"], pfcdob.FOPDT(**request["model"]).rounded(cfg.ts)
    ctl = pfcdob.PFCDOB(m, cfg.ts, d["tclrt"], cutoff_hz=d["cutoff_hz"], u_min=d["u_min"],
                        u_max=d["u_max"])
    i = int(exp.split("_")[1]) - 1
    res = pfcdob.simulate(ctl, cfg.make_experiment_plant(), pfcdob.Step(cfg.steps[i]),
                          cfg.step_duration)
    return _metrics.step_metrics(res.t, res.r, res.y)


def test_changing_tclrt_updates_the_plot_and_the_table_to_simulate(page):
    before = page.evaluate("studio.plots['plot-step_2'].data[2].slice(0, 400)")
    _change(page, "T_CLRT [s]", 0.15)
    after = page.evaluate("studio.plots['plot-step_2'].data[2].slice(0, 400)")
    assert before != after  # the plot has new data
    request = page.evaluate("studio.lastResult.request")
    assert request["design"]["tclrt"] == 0.15
    truth = _truth(request, "step_2")
    table = page.get_by_role("table", name="metrics")
    for key in ("settling_time", "overshoot_pct", "iae"):
        cell = table.locator(f"tr[data-experiment='step_2'][data-controller='pfc_dob'] "
                             f"td[data-key='{key}']")
        assert float(cell.get_attribute("data-value")) == pytest.approx(
            truth[key], rel=1e-9, abs=1e-12), key


def test_latency_of_a_design_change_median_of_20(page, tmp_path):
    start = len(page.evaluate("studio.latencies"))
    for i in range(20):
        _change(page, "T_CLRT [s]", 0.08 + 0.005 * i)
    lat = page.evaluate("studio.latencies")[start:]
    # every change redrew the page once; how fast is a figure (printed, and kept for
    # docs/studio.md by `make screenshots`), not a pass mark: on a busy machine it is
    # the machine's (the 150 ms budget is checked by benchmarks/bench_studio_stack.py)
    assert len(lat) == 20 and all(v > 0 for v in lat)
    med = statistics.median(lat)
    print(f"studio latency: median {med:.1f} ms of 20 changes (max {max(lat):.1f} ms; "
          f"budget {LATENCY_BUDGET_MS:g} ms)")
    out = os.environ.get("PFCDOB_SCREENSHOTS")
    if out:
        (Path(out) / "studio-latency.json").write_text(json.dumps(
            {"median_ms": med, "max_ms": max(lat), "samples_ms": lat}, indent=1))


def test_exports_equal_the_cli(page, tmp_path):
    from pfcdob.modelio import load_design

    _change(page, "Q cutoff [Hz]", 2.0)
    with page.expect_download() as d:
        page.get_by_role("button", name="design.toml").click()
    d.value.save_as(tmp_path / "design.toml")
    design = load_design(tmp_path / "design.toml")
    req = page.evaluate("studio.lastResult.request")
    assert (design.tclrt, design.cutoff_hz) == (req["design"]["tclrt"], 2.0)
    with page.expect_download() as z:
        page.get_by_role("button", name="C sources (zip)").click()
    z.value.save_as(tmp_path / "c.zip")
    subprocess.run([*CLI, "export-c", "--design", "design.toml", "--out", "c"],
                   cwd=tmp_path, check=True, capture_output=True)
    import zipfile

    with zipfile.ZipFile(tmp_path / "c.zip") as zf:
        for name in ("pfcdob_ctl.c", "pfcdob_ctl.h"):
            assert zf.read(name).decode() == (tmp_path / "c" / name).read_text(), name
    with page.expect_download() as f:
        page.get_by_role("button", name="figures (PNG)").click()
    f.value.save_as(tmp_path / "fig.png")
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_live_view_shows_a_run_and_safe_stop_brings_it_to_safe(page, tmp_path):
    sock, log = tmp_path / "ctl.sock", tmp_path / "run.csv"
    run = subprocess.Popen([*CLI, "run", "--plant", "virtual", "--duration", "30", "--log",
                            str(log), "--control", str(sock), "--no-status"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # the run's own readiness signal: the line it prints as its paced loop begins (its
        # step test comes first, and takes longer on a busy machine)
        for line in run.stdout:
            if line.startswith("running "):
                break
        else:
            raise AssertionError("the run ended before its loop began")
        assert sock.exists()
        page.get_by_role("tab", name="Live").click()
        assert page.get_by_role("button", name="Safe stop").is_disabled()  # nothing attached
        page.get_by_label("control socket (pfcdob run --control PATH)").fill(str(sock))
        page.get_by_role("button", name="Attach").click()
        try:  # this run's samples (a page opened after another run may replay that one's)
            page.wait_for_function(
                f"document.getElementById('live-info').textContent.includes('run pid "
                f"{run.pid},') && studio.liveSamples > 200", timeout=60_000)
        except sync_api.TimeoutError:
            pytest.fail(f"no samples shown: {page.evaluate('studio.liveSamples')} samples, "
                        f"{page.locator('#live-info').inner_text()!r}, run alive: "
                        f"{run.poll() is None}")
        f0 = page.evaluate("studio.liveFrames")
        time.sleep(2.0)
        fps = (page.evaluate("studio.liveFrames") - f0) / 2.0
        print(f"live view: {fps:.0f} frames per second")
        out = os.environ.get("PFCDOB_SCREENSHOTS")
        if out:
            (Path(out) / "studio-live.json").write_text(json.dumps({"fps": fps}) + "\n")
        # the view redraws while samples arrive (its rate is a figure, printed and kept
        # for docs/studio.md by `make screenshots`, not a pass mark on a busy machine)
        assert fps > 0
        _shot(page, "studio-live.png")
        page.get_by_role("button", name="Safe stop").click()
        try:
            page.wait_for_function("document.body.dataset.ack === 'safe'", timeout=15_000)
        except sync_api.TimeoutError:
            pytest.fail(f"no acknowledgement: {page.locator('#ack').inner_text()!r}, "
                        f"{page.locator('#live-info').inner_text()!r}")
        assert "safe command 0 written: true" in page.locator("#ack").inner_text()
        out, _ = run.communicate(timeout=60)
        # the end: the run's own stop reason, its held and fault counts and its log
        page.wait_for_function("document.body.dataset.ended !== undefined", timeout=15_000)
        end = page.locator("#live-end").inner_text()
        assert "run ended: safe-stop requested on the control channel" in end, end
        assert " held, faults: none" in end and f"log {log}" in end, end
        assert page.get_by_role("button", name="Safe stop").is_disabled()
    finally:
        if run.poll() is None:
            run.kill()
    # before Start the page says what Start will use, and a real plant needs its limits
    page.get_by_label("plant (virtual, udp://HOST:PORT, serial:DEVICE, python:MODULE:CLASS)"
                      ).fill("udp://127.0.0.1:9")
    summary = page.locator("#start-summary").inner_text()
    assert "on udp://127.0.0.1:9" in summary and "MISSING" in summary, summary
    assert "T_CLRT" in summary and "model K" in summary
    page.get_by_role("button", name="Start run").click()
    page.wait_for_function("document.getElementById('live-info').textContent"
                           ".includes('input limits')", timeout=10_000)
    # the next run starts with no acknowledgement of the last one on the page
    page.get_by_label("plant (virtual, udp://HOST:PORT, serial:DEVICE, python:MODULE:CLASS)"
                      ).fill("virtual")
    assert "the virtual finger's own" in page.locator("#start-summary").inner_text()
    page.get_by_label("duration [s]").fill("2")
    page.get_by_role("button", name="Start run").click()
    page.wait_for_function("document.body.dataset.ack === undefined && "
                           "!document.getElementById('safe-stop').disabled", timeout=60_000)
    assert page.locator("#ack").inner_text() == ""
    # a safe-stopped run did not complete: its verdict fails, and says why
    assert run.returncode == 1, out
    assert "verdict: failed (stopped early: safe-stop requested on the control channel" in out
    report = json.loads(log.read_text().splitlines()[-1].removeprefix("# report: "))
    assert report["stop_reason"] == "safe-stop requested on the control channel"
    assert report["safe_command_written"] is True
    assert report["samples"] < 30 / 0.002
    # the one refused Start (no limits for a real plant) is the page's only failed request
    assert page.console_errors == [
        "Failed to load resource: the server responded with a status of 400 (Bad Request)"]


def test_live_view_of_a_hand_shows_each_channel_and_which_one_stopped_the_run(page, tmp_path):
    """A 3-channel run on the virtual hand whose channel 1 reads NaN from 8 s on: the page
    picks the channel it draws, and at the end says each channel's counts and which
    channel stopped the run (the run's own stop reason)."""
    import threading

    from _flaky import Flaky
    from pfcdob.hand import Hand
    from pfcdob.hw.control import ControlChannel
    from pfcdob.hw.multichannel import VirtualHandBackend, run_bank_realtime
    from pfcdob.hw.runner import RunConfig

    model = pfcdob.FOPDT(52.8, 0.385, 0.068)
    bank = pfcdob.ControllerBank([pfcdob.PFCDOB(model, 0.002, 0.1, u_min=-0.3, u_max=0.054)]
                                 * 3)
    sock = tmp_path / "hand.sock"
    channel = ControlChannel(sock)
    channel.open()
    out = {}
    run = threading.Thread(target=lambda: out.update(res=run_bank_realtime(
        bank, Flaky(VirtualHandBackend(Hand(3, seed=1)), 1, 4000), [1.0, 1.5, 2.0],
        RunConfig(duration=30.0, u_min=-0.3, u_max=0.054, hold_samples=4),
        control=channel)), daemon=True)
    run.start()
    page.get_by_role("tab", name="Live").click()
    page.get_by_label("control socket (pfcdob run --control PATH)").fill(str(sock))
    page.get_by_role("button", name="Attach").click()
    # this run's hello, then its samples (the page's stream may first replay the run the
    # studio watched before: a loaded proof run read that one's "1000 samples" here)
    page.wait_for_function("document.getElementById('live-info').textContent.includes("
                           "'3 channels') && studio.liveSamples > 200", timeout=60_000)
    assert "3 channels" in page.locator("#live-info").inner_text()
    picker = page.get_by_label("channel shown")
    assert picker.locator("option").all_inner_texts() == ["channel 0", "channel 1",
                                                           "channel 2"]
    picker.select_option("2")
    assert page.locator("#live-caption").inner_text().startswith("channel 2 of 3: ")
    # the plot draws channel 2's setpoint (2 N), not channel 0's
    page.wait_for_function("studio.plots['plot-live'].data[1].at(-1) === 2", timeout=10_000)
    _shot(page, "studio-live-hand.png")
    run.join(60)
    page.wait_for_function("document.body.dataset.ended !== undefined", timeout=15_000)
    rep = out["res"].report
    end = page.locator("#live-end").inner_text()
    assert end.startswith(f"run ended: {rep['stop_reason']};"), end
    assert rep["stop_reason"].startswith("channel 1: fault: nonfinite (held 4 samples)")
    per = page.locator("#live-channels").inner_text()
    assert per == ("channel 0: 1 held, faults: none; "
                   "channel 1: 5 held, faults: nonfinite x5 (stopped the run); "
                   "channel 2: 1 held, faults: none"), per
    assert page.evaluate("document.body.dataset.stoppedBy") == "1"
    assert page.get_by_role("button", name="Safe stop").is_disabled()
    # Start on the in-process hand needs no limits: the fingers' own
    page.get_by_label("plant (virtual, udp://HOST:PORT, serial:DEVICE, python:MODULE:CLASS)"
                      ).fill("virtual-hand:3")
    assert "input limits the virtual hand's own" in page.locator("#start-summary").inner_text()
    assert page.console_errors == []


def test_with_a_token_a_request_without_it_is_403(browser):
    import urllib.error
    import urllib.request

    p, url = _start_studio("--token", "t0ken")
    try:
        assert url.endswith("/?token=t0ken")
        base = url.split("?")[0]
        for path in ("", "api/defaults", "static/studio.js"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(base + path, timeout=10)
            assert e.value.code == 403
        req = urllib.request.Request(base + "api/simulate", data=b'{"design": {}}',
                                     method="POST")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=10)
        assert e.value.code == 403
        ctx = browser.new_context()
        pg = ctx.new_page()
        pg.goto(url)  # with the token: the page, its assets and its API calls work
        pg.wait_for_selector("body[data-ready='1']", timeout=60_000)
        assert pg.get_by_role("table", name="metrics").locator("tbody tr").count() == 12
        ctx.close()
    finally:
        p.terminate()
        p.wait(10)
