"""Does watching a run disturb it? ``pfcdob run --plant virtual`` timed three ways.

1. no control channel;
2. ``--control PATH``, nobody attached;
3. ``--control PATH`` with a plain socket client reading every message (the
   channel's own cost);
4. ``--control PATH`` with the studio's Live view attached: ``pfcdob studio`` in its
   own process and a headless Chromium page (Playwright) drawing the samples;
5. ``--control PATH`` with the Live view attached, then the page's Design view
   recomputing without pause (a T_CLRT change, the experiments and the 200-finger
   population, over and over) while the run is live: the studio's computations at
   their background priority (``pfcdob._priority``, nice +10, as while a run it watches
   is live);
6. the same with the computations at the normal priority (``BACKGROUND_NICE = 0``);
7. to 9. conditions 1, 4 and 5 with the run under ``--realtime-priority 10``
   (SCHED_FIFO; where the system refuses it, those rows say so).

Each run's report gives its deadline misses and lateness percentiles (the
runner's own timing, ``pfcdob.hw.runner``). The conditions alternate, so all
see the same machine load.

    python benchmarks/bench_live.py [--duration 20] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = [sys.executable, "-c", "import sys; from pfcdob.cli import main; sys.exit(main())"]


def _reader(sock: Path) -> None:
    """Read the channel to its end (in a thread)."""
    import socket

    while not sock.exists():
        time.sleep(0.02)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(sock))
    with s.makefile("rb") as f:
        for _ in f:
            pass


RT = ["--realtime-priority", "10"]


def run(work: Path, name: str, duration: float, control: bool, page: object = None,
        client: bool = False, extra: tuple[str, ...] = ()) -> dict:
    sock = work / f"{name}.sock"
    cmd = [*CLI, "run", "--plant", "virtual", "--duration", str(duration), "--log",
           str(work / f"{name}.csv"), "--report", str(work / f"{name}.json"), "--no-status",
           "--quiet", "--overwrite", *extra]
    if control:
        cmd += ["--control", str(sock)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    frames = None
    if client:
        import threading

        threading.Thread(target=_reader, args=(sock,), daemon=True).start()
    if page is not None:
        while not sock.exists():
            time.sleep(0.02)
            if p.poll() is not None:
                return {"refused": True}
        page.get_by_label("control socket (pfcdob run --control PATH)").fill(str(sock))
        page.get_by_role("button", name="Attach").click()
        page.wait_for_function("studio.liveSamples > 0", timeout=30_000)
        f0, t0 = page.evaluate("studio.liveFrames"), time.monotonic()
    if p.wait() == 2:
        return {"refused": True}
    if page is not None:
        frames = (page.evaluate("studio.liveFrames") - f0) / (time.monotonic() - t0)
    rep = json.loads((work / f"{name}.json").read_text())
    tm = rep["timing"]
    return {"misses": tm["deadline_misses"], "p99_ms": 1e3 * tm["lateness_p99"],
            "max_ms": 1e3 * tm["lateness_max"], "fps": frames}


def run_beside_design(work: Path, name: str, duration: float, page: object,
                      extra: tuple[str, ...] = ()) -> dict:
    """A run the page's Live view attaches to, then the Design view recomputing
    (population on), again and again, until the run ends; ``fps``: the page's
    recomputations per second."""
    sock = work / f"{name}.sock"
    cmd = [*CLI, "run", "--plant", "virtual", "--duration", str(duration), "--log",
           str(work / f"{name}.csv"), "--report", str(work / f"{name}.json"), "--no-status",
           "--quiet", "--overwrite", "--control", str(sock), *extra]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not sock.exists():
        time.sleep(0.02)
        if p.poll() is not None:
            return {"refused": True}
    page.get_by_role("tab", name="Live").click()
    page.get_by_label("control socket (pfcdob run --control PATH)").fill(str(sock))
    page.get_by_role("button", name="Attach").click()
    page.wait_for_function("studio.liveSamples > 0", timeout=30_000)
    page.get_by_role("tab", name="Design").click()
    box = page.get_by_label("population: 200 fingers about the plant")
    if not box.is_checked():
        box.check()
    n0, t0, i = page.evaluate("studio.populations || 0"), time.monotonic(), 0
    while p.poll() is None:
        done = page.evaluate("studio.populations || 0")
        page.get_by_label("T_CLRT [s]", exact=True).fill(f"{0.08 + 0.01 * (i % 10):g}")
        i += 1
        page.wait_for_function(f"(studio.populations || 0) > {done}", timeout=120_000)
    rate = (page.evaluate("studio.populations || 0") - n0) / (time.monotonic() - t0)
    rep = json.loads((work / f"{name}.json").read_text())
    tm = rep["timing"]
    return {"misses": tm["deadline_misses"], "p99_ms": 1e3 * tm["lateness_p99"],
            "max_ms": 1e3 * tm["lateness_max"], "fps": rate}


def _start_studio(*prelude: str) -> tuple[subprocess.Popen, str]:
    code = "; ".join([*prelude, "import sys", "from pfcdob.cli import main",
                      "sys.exit(main())"])
    studio = subprocess.Popen([sys.executable, "-c", code, "studio", "--port", "0"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while True:
        line = studio.stdout.readline()
        if line.startswith("studio: "):
            return studio, line.split(" ", 1)[1].strip()
        if not line:
            sys.exit("pfcdob studio did not start")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    work = Path(tempfile.mkdtemp(prefix="bench-live-"))
    studio, url = _start_studio()
    normal, url_normal = _start_studio("import pfcdob._priority as p",
                                       "p.BACKGROUND_NICE = 0")
    rows: dict[str, list[dict]] = {"no channel": [], "channel, nobody attached": [],
                                   "channel, a socket client": [],
                                   "channel, Live view attached": [],
                                   "Design view recomputing, nice +10": [],
                                   "Design view recomputing, nice 0": [],
                                   "no channel, realtime 10": [],
                                   "Live view attached, realtime 10": [],
                                   "Design view recomputing, realtime 10": []}
    try:
        with sync_playwright() as pw:
            exe = shutil.which("chromium") or shutil.which("chromium-browser")
            b = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
            pg = b.new_page(viewport={"width": 1400, "height": 1000})
            pg.goto(url)
            pg.wait_for_selector("body[data-ready='1']", timeout=60_000)
            pg.get_by_role("tab", name="Live").click()
            pn = b.new_page(viewport={"width": 1400, "height": 1000})
            pn.goto(url_normal)
            pn.wait_for_selector("body[data-ready='1']", timeout=60_000)
            for i in range(args.repeats):
                rows["no channel"].append(run(work, f"a{i}", args.duration, False))
                rows["channel, nobody attached"].append(run(work, f"b{i}", args.duration,
                                                            True))
                rows["channel, a socket client"].append(run(work, f"c{i}", args.duration,
                                                            True, client=True))
                rows["channel, Live view attached"].append(run(work, f"d{i}", args.duration,
                                                               True, pg))
                rows["Design view recomputing, nice +10"].append(
                    run_beside_design(work, f"e{i}", args.duration, pg))
                pg.get_by_role("tab", name="Live").click()
                rows["Design view recomputing, nice 0"].append(
                    run_beside_design(work, f"f{i}", args.duration, pn))
                pn.get_by_role("tab", name="Live").click()
                rows["no channel, realtime 10"].append(run(work, f"n{i}", args.duration,
                                                           False, extra=RT))
                rows["Live view attached, realtime 10"].append(
                    run(work, f"g{i}", args.duration, True, pg, extra=RT))
                rows["Design view recomputing, realtime 10"].append(
                    run_beside_design(work, f"h{i}", args.duration, pg, extra=RT))
                pg.get_by_role("tab", name="Live").click()
            b.close()
    finally:
        for st in (studio, normal):
            st.terminate()
            st.wait(10)
    print(f"pfcdob run --plant virtual, {args.duration:g} s at ts 2 ms (10000 samples), "
          f"{args.repeats} run(s) each, alternating")
    print("page fps: the Live view's frames per second; for the Design view, its "
          "recomputations (experiments and population) per second")
    print(f"{'condition':35s} {'misses':>7s} {'lateness p99':>13s} {'max':>9s} {'page fps':>9s}")
    for name, rs in rows.items():
        for r in rs:
            if r.get("refused"):
                print(f"{name:35s} refused here (the system does not grant SCHED_FIFO)")
                continue
            fps = "" if r["fps"] is None else f"{r['fps']:.{0 if r['fps'] >= 10 else 2}f}"
            print(f"{name:35s} {r['misses']:7d} {r['p99_ms']:10.3f} ms {r['max_ms']:6.3f} ms "
                  f"{fps:>9s}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
