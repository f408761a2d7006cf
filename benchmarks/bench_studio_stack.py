"""How the studio's stack was chosen: Starlette + uPlot against Panel (Bokeh server).

The same design change on both: T_CLRT is set in the page's input, the server
runs the same computation (:meth:`pfcdob.studio.compute.Studio.simulate`), and the
four step/sinusoid plots (PFC, PFC+DOB, PI and the setpoint, 600 points each) and
the metrics table are redrawn. Latency is measured in the browser (Playwright on
the system Chromium), from the input change to the next animation frame after
the new data is in the plots; the median of 20 changes.

    # the studio as shipped (this environment):
    python benchmarks/bench_studio_stack.py studio
    # Panel, in an environment with ``pip install panel`` and pfcdob:
    PANEL_PYTHON=/path/to/venv/bin/python python benchmarks/bench_studio_stack.py panel

Install size: ``du -sk site-packages`` of a fresh venv with numpy, scipy and
matplotlib, before and after ``pip install starlette uvicorn`` or ``pip install
panel`` (docs/studio.md gives the figures).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import time

CLI = [sys.executable, "-c", "import sys; from pfcdob.cli import main; sys.exit(main())"]

PANEL_APP = r'''
import sys
import panel as pn
import pfcdob
from bokeh.models import ColumnDataSource
from bokeh.plotting import figure
from pfcdob.studio.compute import Studio

pn.extension()
studio = Studio(pfcdob.FOPDT(52.82, 0.385, 0.068))
studio.warm_up()
EXPS = ["step_1", "step_2", "step_3", "sinusoid"]
NAMES = ["pfc", "pfc_dob", "pid"]
sources = {e: ColumnDataSource({"t": [], "r": [], **{n: [] for n in NAMES}}, name=e)
           for e in EXPS}
figs = []
for e in EXPS:
    f = figure(width=440, height=220, title=e)
    for n, c in zip(["r", *NAMES], ["#888", "#1f77b4", "#d62728", "#2ca02c"]):
        f.line("t", n, source=sources[e], color=c)
    figs.append(f)
tclrt = pn.widgets.FloatInput(name="T_CLRT [s]", value=0.1, step=0.005)
table = pn.pane.HTML("")
stamp = pn.pane.Str("0", name="stamp")

def update(event=None):
    res = studio.simulate({"design": {"tclrt": float(tclrt.value), "cutoff_hz": 9.549}})
    for e in EXPS:
        tr = res["traces"][e]
        sources[e].data = {"t": tr["t"], "r": tr["r"], **{n: tr[n]["y"] for n in NAMES}}
    rows = "".join(f"<tr><td>{e}</td><td>{n}</td><td>{v}</td></tr>"
                   for e, per in res["metrics"].items() for n, m in per.items()
                   for v in [m.get("settling_time") or m.get("max_error")])
    table.object = f"<table id='metrics'>{rows}</table>"
    stamp.object = str(float(tclrt.value))

tclrt.param.watch(update, "value")
update()
app = pn.Column(tclrt, pn.Row(*figs[:2]), pn.Row(*figs[2:]), table, stamp)
server = pn.serve(app, port=0, show=False, start=False)
server.start()
print(f"panel: http://127.0.0.1:{server.port}/", flush=True)
server.io_loop.start()
'''


#: whether the Panel page shows ``v`` in its stamp (Bokeh renders into shadow roots)
SHOWN = """(v) => {
  const seen = (root) => [...root.querySelectorAll('*')].some((e) =>
    (e.tagName === 'PRE' && e.textContent.trim() === String(Number(v))) ||
    (e.shadowRoot && seen(e.shadowRoot)));
  return seen(document);
}"""


def _serve(cmd: list[str], prefix: str) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while True:
        line = p.stdout.readline()
        if line.startswith(prefix):
            return p, line.split(" ", 1)[1].strip()
        if not line:
            sys.exit(f"the server did not start: {cmd}")


def measure(which: str) -> list[float]:
    from playwright.sync_api import sync_playwright

    if which == "studio":
        p, url = _serve([*CLI, "studio", "--port", "0"], "studio: ")
    else:
        p, url = _serve([os.environ.get("PANEL_PYTHON", sys.executable), "-c", PANEL_APP],
                        "panel: ")
    lat: list[float] = []
    try:
        with sync_playwright() as pw:
            exe = shutil.which("chromium") or shutil.which("chromium-browser")
            b = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
            pg = b.new_page(viewport={"width": 1400, "height": 1000})
            pg.goto(url)
            if which == "studio":
                pg.wait_for_selector("body[data-ready='1']", timeout=60_000)
            else:
                pg.wait_for_selector("input", timeout=60_000)
                time.sleep(2.0)
            box = pg.get_by_label("T_CLRT [s]", exact=True) if which == "studio" else \
                pg.locator("input").first
            for i in range(21):
                v = f"{0.08 + 0.005 * i:g}"
                if which == "studio":
                    n = int(pg.evaluate("document.body.dataset.updates"))
                    box.fill(v)
                    pg.wait_for_function(f"Number(document.body.dataset.updates) > {n}")
                    lat.append(pg.evaluate("studio.latencies[studio.latencies.length - 1]"))
                else:
                    box.fill(v)
                    t0 = pg.evaluate("performance.now()")
                    box.press("Enter")
                    pg.wait_for_function(SHOWN, arg=v, polling="raf")
                    pg.evaluate("new Promise(r => requestAnimationFrame(() => r()))")
                    lat.append(pg.evaluate("performance.now()") - t0)
            b.close()
    finally:
        p.terminate()
        p.wait(10)
    return lat[1:]  # the first change warms the page


#: the studio's latency budget of one design change, median of 20 (ms; docs/studio.md)
BUDGET_MS = 150.0


def main() -> None:
    which = sys.argv[1] if len(sys.argv) > 1 else "studio"
    if which not in ("studio", "panel"):
        sys.exit("usage: bench_studio_stack.py studio|panel")
    lat = measure(which)
    med = statistics.median(lat)
    print(f"{which}: design-change latency median {med:.1f} ms, "
          f"max {max(lat):.1f} ms ({len(lat)} changes); the budget {BUDGET_MS:g} ms "
          f"{'met' if med <= BUDGET_MS else 'NOT met'}")


if __name__ == "__main__":
    main()
