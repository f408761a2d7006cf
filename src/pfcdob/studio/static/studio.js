// pfcdob studio: the page. Talks to the JSON API beside it (docs/studio.md).
"use strict";

const studio = { latencies: [], liveFrames: 0, liveSamples: 0, lastResult: null,
                 population: null, plots: {}, defaults: null };
window.studio = studio;

const $ = (id) => document.getElementById(id);
const TOKEN = new URLSearchParams(location.search).get("token");
const COLORS = { r: "#888", pfc: "#1f77b4", pfc_dob: "#d62728", pid: "#2ca02c" };
const LABELS = { pfc: "PFC", pfc_dob: "PFC+DOB", pid: "PI" };
const EXP_LABELS = { step_1: "step to 1 N", step_2: "step to 2 N", step_3: "step to 3 N",
                     sinusoid: "sinusoid" };
const EXPS = ["step_1", "step_2", "step_3", "sinusoid"];

function headers(json) {
  const h = {};
  if (json) h["Content-Type"] = "application/json";
  if (TOKEN) h["X-Studio-Token"] = TOKEN;
  return h;
}

async function post(path, body, kind = "json") {
  const res = await fetch(path, { method: "POST", headers: headers(true),
                                  body: JSON.stringify(body), credentials: "same-origin" });
  if (!res.ok) {
    let msg = res.status + " " + res.statusText;
    try { msg = (await res.json()).error || msg; } catch (e) { /* not JSON */ }
    throw new Error(msg);
  }
  return kind === "json" ? res.json() : res.blob();
}

function num(id) { return Number($(id).value); }
function show(x) { return Number(Number(x).toPrecision(6)); }

function requestBody() {
  const body = {
    design: { tclrt: num("tclrt"), cutoff_hz: num("cutoff"), dob: $("dob").checked,
              u_min: num("umin"), u_max: num("umax") },
    model: { gain: num("gain"), time_constant: num("tau"), delay: num("delay") },
    experiments: EXPS,
  };
  const p = $("plant").value;
  body.plant = p === "mismatch"
    ? { gain_factor: num("gf"), time_constant_factor: num("tf"), delay_add: num("da") } : p;
  return body;
}

// -- plots -----------------------------------------------------------------------------

function width(el) { return Math.max(300, el.clientWidth - 4); }

function makePlot(id, series, opts = {}) {
  const el = $(id);
  const o = Object.assign({
    width: width(el), height: opts.height || 220, series: [{}, ...series],
    scales: { x: { time: false } }, legend: { live: false },
    axes: [{ label: opts.xlabel || "t [s]" }, { label: opts.ylabel || "" }],
  }, opts.extra || {});
  const data = [[], ...series.map(() => [])];
  const u = new uPlot(o, data, el);
  studio.plots[id] = u;
  return u;
}

function stepSeries() {
  return [
    { label: "r", stroke: COLORS.r, dash: [4, 3] },
    { label: "PFC", stroke: COLORS.pfc },
    { label: "PFC+DOB", stroke: COLORS.pfc_dob },
    { label: "PI", stroke: COLORS.pid },
  ];
}

function setupPlots() {
  for (const e of EXPS) {
    makePlot("plot-" + e, stepSeries(), { ylabel: "force [N]" });
    makePlot("plot-u-" + e, stepSeries().slice(1), { ylabel: "input u [MPa]", height: 140 });
  }
  makePlot("plot-qdelta", [], {
    xlabel: "frequency [Hz]", ylabel: "|Q_d Δ|",
    extra: { scales: { x: { time: false, distr: 3 }, y: { distr: 3 } } },
  });
  const pop = [{ label: "PFC", stroke: COLORS.pfc, paths: uPlot.paths.stepped({ align: 1 }) },
               { label: "PFC+DOB", stroke: COLORS.pfc_dob,
                 paths: uPlot.paths.stepped({ align: 1 }) }];
  makePlot("plot-pop-settle", pop, { xlabel: "settling time [s]", ylabel: "fingers",
                                     height: 180 });
  makePlot("plot-pop-sine", pop, { xlabel: "sinusoid max error [N]", ylabel: "fingers",
                                   height: 180 });
  makePlot("plot-live", [
    { label: "r [N]", stroke: COLORS.r, dash: [4, 3] },
    { label: "y [N]", stroke: COLORS.pfc },
    { label: "u [MPa]", stroke: "#9467bd", scale: "mpa" },
    { label: "d^ [MPa]", stroke: "#ff7f0e", scale: "mpa" },
  ], { ylabel: "force [N]", height: 320,
       extra: { axes: [{ label: "t [s]" }, { label: "force [N]" },
                       { scale: "mpa", side: 1, label: "MPa", grid: { show: false } }] } });
}

function qdeltaPlot(q) {
  const names = Object.keys(q.curves);
  const old = studio.plots["plot-qdelta"];
  if (!old || old.series.length !== names.length + 2) {
    if (old) old.destroy();
    const palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd"];
    makePlot("plot-qdelta", [
      ...names.map((n, i) => ({ label: n, stroke: palette[i % palette.length] })),
      { label: "small-gain bound 1", stroke: "#b00", dash: [2, 3] },
    ], { xlabel: "frequency [Hz]", ylabel: "|Q_d Δ|",
         extra: { scales: { x: { time: false, distr: 3 }, y: { distr: 3 } } } });
  }
  studio.plots["plot-qdelta"].setData([q.freq_hz, ...names.map((n) => q.curves[n]),
                                       q.freq_hz.map(() => 1)]);
}

// -- the table -------------------------------------------------------------------------

const COLUMNS = [["settling_time", 3], ["overshoot_pct", 1], ["iae", 3], ["max_error", 3],
                 ["rms_error", 3], ["input_std", 4]];

function fillTable(metrics) {
  const rows = [];
  for (const e of Object.keys(metrics)) {
    for (const c of Object.keys(metrics[e])) {
      const m = metrics[e][c];
      const cells = COLUMNS.map(([k, digits]) => {
        const v = m[k];
        if (v === undefined) return "<td></td>";
        if (v === null) return `<td data-key="${k}" data-value="null">—</td>`;
        return `<td data-key="${k}" data-value="${v}">${v.toFixed(digits)}</td>`;
      });
      rows.push(`<tr data-experiment="${e}" data-controller="${c}">` +
                `<td>${EXP_LABELS[e] || e}</td>` +
                `<td>${LABELS[c]}</td>${cells.join("")}</tr>`);
    }
  }
  $("metrics").tBodies[0].innerHTML = rows.join("");
}

// -- updating ------------------------------------------------------------------------

let inflight = false, pending = false;

function nextFrame() { return new Promise((ok) => requestAnimationFrame(() => ok())); }

async function update() {
  if (inflight) { pending = true; return; }
  inflight = true;
  const t0 = performance.now();
  try {
    const res = await post("/api/simulate", requestBody());
    for (const e of EXPS) {
      const tr = res.traces[e];
      if (!tr) continue;
      studio.plots["plot-" + e].setData([tr.t, tr.r, tr.pfc.y, tr.pfc_dob.y, tr.pid.y]);
      studio.plots["plot-u-" + e].setData([tr.t, tr.pfc.u, tr.pfc_dob.u, tr.pid.u]);
    }
    qdeltaPlot(res.q_delta);
    fillTable(res.metrics);
    studio.lastResult = res;
    $("error").textContent = "";
    await nextFrame();
    const ms = performance.now() - t0;
    studio.latencies.push(ms);
    $("status").textContent = `updated in ${ms.toFixed(0)} ms; ${res.q_delta.describes}`;
    document.body.dataset.updates = String(studio.latencies.length);
  } catch (err) {
    $("error").textContent = err.message;
    document.body.dataset.errors = String(Number(document.body.dataset.errors || 0) + 1);
  } finally {
    inflight = false;
  }
  if (pending) { pending = false; update(); return; }
  if ($("population").checked) updatePopulation();
}

function histogram(values, lo, hi, bins) {
  const edges = Array.from({ length: bins + 1 }, (_, i) => lo + (hi - lo) * i / bins);
  const counts = new Array(bins + 1).fill(0);
  for (const v of values) {
    if (v === null || !isFinite(v)) continue;
    const i = Math.min(bins - 1, Math.max(0, Math.floor((v - lo) / (hi - lo) * bins)));
    counts[i] += 1;
  }
  return [edges, counts];
}

function popPlot(id, a, b) {
  const all = [...a, ...b].filter((v) => v !== null && isFinite(v));
  if (!all.length) return;
  const lo = Math.min(...all), hi = Math.max(...all) * 1.0001 + 1e-9;
  const [edges, ca] = histogram(a, lo, hi, 30);
  const [, cb] = histogram(b, lo, hi, 30);
  studio.plots[id].setData([edges, ca, cb]);
}

async function updatePopulation() {
  $("population-figures").hidden = false;
  $("population-summary").textContent = "running 200 fingers…";
  const t0 = performance.now();
  try {
    const res = await post("/api/population?n=200", requestBody());
    const f = res.fingers;
    popPlot("plot-pop-settle", f.pfc_settling_time, f.pfc_dob_settling_time);
    popPlot("plot-pop-sine", f.pfc_sinusoid_max_error, f.pfc_dob_sinusoid_max_error);
    const s = res.summary;
    const p = (x) => (x === null ? "—" : x.toFixed(3));
    $("population-summary").textContent =
      `${res.n} fingers in ${(performance.now() - t0).toFixed(0)} ms. Median settling: PFC ` +
      `${p(s.pfc.settling_time.p50)} s, PFC+DOB ${p(s.pfc_dob.settling_time.p50)} s; ` +
      `median sinusoid max error: PFC ${p(s.pfc.sinusoid_max_error.p50)} N, PFC+DOB ` +
      `${p(s.pfc_dob.sinusoid_max_error.p50)} N; PFC+DOB better on settling in ` +
      `${(100 * s.dob_helps_fraction.settling_time).toFixed(0)} % of fingers.`;
    studio.population = res;
    studio.populations = (studio.populations || 0) + 1;
  } catch (err) {
    $("population-summary").textContent = err.message;
  }
}

// -- exports ---------------------------------------------------------------------------

function download(blob, name) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.appendChild(a);
  a.click();
  setTimeout(() => { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
}

async function exportFile(path, name) {
  try { download(await post(path, requestBody(), "blob"), name); }
  catch (err) { $("error").textContent = err.message; }
}

function exportFigures() {
  const ids = [...EXPS.map((e) => "plot-" + e), "plot-qdelta"];
  const canvases = ids.map((id) => studio.plots[id].ctx.canvas);
  const w = Math.max(...canvases.map((c) => c.width));
  const out = document.createElement("canvas");
  out.width = w * 2;
  out.height = Math.ceil(canvases.length / 2) * Math.max(...canvases.map((c) => c.height));
  const ctx = out.getContext("2d");
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, out.width, out.height);
  canvases.forEach((c, i) => ctx.drawImage(c, (i % 2) * w, Math.floor(i / 2) * c.height));
  out.toBlob((b) => download(b, "studio-figures.png"), "image/png");
}

// -- the live view ---------------------------------------------------------------------

// the samples of the last WINDOW_S s: t, and per channel r, y, u, d^ (a multi-channel
// run's messages carry each signal as a list per channel; one channel's, flat)
const live = { t: [], ch: [], n: 1, shown: 0, dirty: false, source: null };
const WINDOW_S = 10;
const SIGNALS = ["r", "y", "u", "d"];

function resetLive(n) {
  live.t.length = 0;
  live.n = n;
  live.ch = Array.from({ length: n }, () => ({ r: [], y: [], u: [], d: [] }));
  live.shown = 0;
  const pick = $("live-channel");
  pick.replaceChildren(...live.ch.map((_, i) => new Option(`channel ${i}`, String(i))));
  $("channel-picker").hidden = n < 2;
  $("live-channels").textContent = "";
  captionLive();
}

function captionLive() {
  $("live-caption").textContent = (live.n > 1 ? `channel ${live.shown} of ${live.n}: ` : "") +
    "force y, setpoint r [N]; input u, d^ [MPa] (last 10 s)";
}

function onLiveMessages(msgs) {
  for (const m of msgs) {
    if (m.type === "samples") {
      const many = Array.isArray(m.y[0]);  // a list per channel (even of one), or flat
      const n = many ? m.y.length : 1;
      if (live.ch.length !== n) resetLive(n);  // (its hello no longer kept)
      const src = { r: m.r, y: m.y, u: m.u, d: m.d_hat };
      for (let c = 0; c < live.n; c++) {
        const ch = live.ch[c];
        for (const k of SIGNALS) {
          const v = many ? src[k][c] : src[k];
          for (let i = 0; i < m.t.length; i++) ch[k].push(v[i]);
        }
      }
      for (let i = 0; i < m.t.length; i++) live.t.push(m.t[i]);
      studio.liveSamples += m.t.length;
      const tmin = live.t[live.t.length - 1] - WINDOW_S;
      let cut = 0;
      while (cut < live.t.length && live.t[cut] < tmin) cut++;
      if (cut) {
        live.t.splice(0, cut);
        for (const ch of live.ch) for (const k of SIGNALS) ch[k].splice(0, cut);
      }
      live.dirty = true;
    } else if (m.type === "hello") {
      // a new run: nothing of the last one's acknowledgement, end or samples stays on
      // the page (liveSamples counts this run's)
      resetLive(m.channels || 1);
      studio.liveSamples = 0;
      $("ack").textContent = "";
      delete document.body.dataset.ack;
      delete document.body.dataset.ended;
      delete document.body.dataset.stoppedBy;
      $("live-end").textContent = "";
      $("safe-stop").disabled = false;
      $("live-info").textContent = `attached: run pid ${m.pid}, ` +
        (m.channels ? `${m.channels} channels, ` : "") + `ts ${m.ts * 1000} ms, ` +
        `${m.n_samples} samples, safe command ${m.safe_command} MPa`;
    } else if (m.type === "ack") {
      showAck(m);
    } else if (m.type === "end") {
      showEnd(m);
    }
  }
}

function faultText(f) {
  return Object.entries(f || {}).map(([k, v]) => `${k} x${v}`).join(", ") || "none";
}

function showEnd(m) {
  $("safe-stop").disabled = true;
  $("live-end").textContent = `run ended: ${m.stop_reason}; ${m.samples} samples, ` +
    `${m.held ?? 0} held, faults: ${faultText(m.faults)}` + (m.log ? `; log ${m.log}` : "");
  if (m.channels) {  // a multi-channel run: each channel's counts, and which stopped it
    const stopped = new Set(m.stopped_by || []);
    $("live-channels").textContent = Array.from({ length: m.channels }, (_, i) =>
      `channel ${i}: ${(m.held_per_channel || [])[i] ?? 0} held, faults: ` +
      faultText((m.faults_per_channel || [])[i]) +
      (stopped.has(i) ? " (stopped the run)" : "")).join("; ");
    document.body.dataset.stoppedBy = [...stopped].join(",");
  }
  document.body.dataset.ended = m.stop_reason;
}

function startSummary() {
  const b = requestBody(), d = b.design, m = b.model;
  const plant = $("live-plant").value.trim();
  const lo = $("live-umin").value, hi = $("live-umax").value;
  const base = plant.split("?")[0];
  const virtual = base === "virtual" || /^virtual-hand(:\d+)?$/.test(base);
  const lims = lo !== "" && hi !== "" ? `[${lo}, ${hi}] MPa (given here)`
    : virtual ? `the virtual ${base === "virtual" ? "finger" : "hand"}'s own`
    : "MISSING: give the plant's input limits";
  $("start-summary").textContent = `Start runs ` +
    (d.dob ? `PFC+DOB (Q ${d.cutoff_hz} Hz)` : "PFC") + `, T_CLRT ${d.tclrt} s, model ` +
    `K ${m.gain} N/MPa, T ${m.time_constant} s, L ${m.delay} s, on ${plant || "?"} for ` +
    `${$("live-duration").value} s to ${$("live-reference").value}; input limits ${lims}`;
}

function showAck(a) {
  $("ack").textContent = `runner acknowledged: ${a.state}; safe command ${a.safe_command} ` +
    `written: ${a.safe_command_written} (${a.stop_reason})`;
  document.body.dataset.ack = a.state;
}

// drawing costs the machine the loop runs on: at most LIVE_POINTS points a series
// (the window decimated) and at most LIVE_FPS frames a second
const LIVE_POINTS = 600, LIVE_FPS = 30;
let lastFrame = 0;

function decimated() {
  const n = live.t.length, k = Math.max(1, Math.ceil(n / LIVE_POINTS));
  const ch = live.ch[live.shown] || { r: [], y: [], u: [], d: [] };
  const series = [live.t, ch.r, ch.y, ch.u, ch.d];
  if (k === 1) return series;
  const pick = (a) => { const o = []; for (let i = 0; i < n; i += k) o.push(a[i]); return o; };
  return series.map(pick);
}

function liveFrame(now) {
  // nothing drawn while the Live view is hidden (the Design view shown): its samples are
  // kept, and drawn when it is shown again
  if (live.dirty && !$("live").hidden && now - lastFrame >= 1000 / LIVE_FPS - 2) {
    live.dirty = false;
    lastFrame = now;
    studio.plots["plot-live"].setData(decimated());
    studio.liveFrames += 1;
  }
  requestAnimationFrame(liveFrame);
}

function openStream() {
  if (live.source) return;
  const q = TOKEN ? "?token=" + encodeURIComponent(TOKEN) : "";
  live.source = new EventSource("/api/live/stream" + q);
  live.source.onmessage = (ev) => onLiveMessages(JSON.parse(ev.data));
}

async function liveCommand(path, body) {
  try {
    const res = await post(path, body);
    openStream();
    return res;
  } catch (err) {
    $("live-info").textContent = err.message;
    return null;
  }
}

// -- wiring ----------------------------------------------------------------------------

function selectTab(name) {
  for (const t of ["design", "live"]) {
    $(t).hidden = t !== name;
    $("tab-" + t).setAttribute("aria-selected", String(t === name));
  }
  if (name === "live") {
    const u = studio.plots["plot-live"];
    u.setSize({ width: width($("plot-live")), height: 320 });
    openStream();
  }
}

function setCutoff(hz) {
  $("cutoff").value = Number(hz.toPrecision(4));
  $("cutoff-range").value = Math.log10(hz);
}

async function init() {
  const res = await fetch("/api/defaults", { headers: headers(false),
                                            credentials: "same-origin" });
  const d = await res.json();
  studio.defaults = d;
  $("tclrt").value = d.design.tclrt;
  setCutoff(d.design.cutoff_hz);
  $("cutoff").max = d.nyquist_hz;
  $("dob").checked = d.design.dob;
  $("umin").value = show(d.design.u_min);
  $("umax").value = show(d.design.u_max);
  $("gain").value = show(d.model.gain);
  $("tau").value = show(d.model.time_constant);
  $("delay").value = show(d.model.delay);
  $("model-source").textContent = "model " + d.model.source;
  $("plant").value = d.plant;
  $("paper-hz").textContent = d.paper_cutoff_hz.toFixed(3);
  $("paper-mark").value = Math.log10(d.paper_cutoff_hz);
  setupPlots();
  for (const id of ["tclrt", "cutoff", "umin", "umax", "gain", "tau", "delay", "gf", "tf",
                    "da"]) $(id).addEventListener("input", update);
  $("cutoff-range").addEventListener("input", () => {
    setCutoff(10 ** Number($("cutoff-range").value));
    update();
  });
  $("cutoff").addEventListener("input", () => {
    $("cutoff-range").value = Math.log10(num("cutoff"));
  });
  $("paper-cutoff").addEventListener("click", () => { setCutoff(d.paper_cutoff_hz); update(); });
  $("plant").addEventListener("change", () => {
    $("mismatch").hidden = $("plant").value !== "mismatch";
    $("population").disabled = $("plant").value === "mismatch";
    update();
  });
  $("population").addEventListener("change", () => {
    if ($("population").checked) updatePopulation();
    else $("population-figures").hidden = true;
  });
  $("dob").addEventListener("change", update);
  $("export-design").addEventListener("click", () =>
    exportFile("/api/export/design", "design.toml"));
  $("export-c").addEventListener("click", () => exportFile("/api/export/c", "pfcdob_ctl.zip"));
  $("export-figures").addEventListener("click", exportFigures);
  $("tab-design").addEventListener("click", () => selectTab("design"));
  $("tab-live").addEventListener("click", () => selectTab("live"));
  $("live-channel").addEventListener("change", () => {
    live.shown = Number($("live-channel").value);
    captionLive();
    live.dirty = true;
  });
  $("attach").addEventListener("click", () =>
    liveCommand("/api/live/attach", { path: $("control-path").value }));
  $("start-run").addEventListener("click", () => {
    const b = requestBody();
    const body = { design: b.design, model: b.model, plant: $("live-plant").value,
                   duration: num("live-duration"), reference: $("live-reference").value };
    if ($("live-umin").value !== "" || $("live-umax").value !== "") {
      body.u_min = num("live-umin");
      body.u_max = num("live-umax");
    }
    liveCommand("/api/live/start", body);
  });
  document.addEventListener("input", startSummary);  // any field: the design or the run
  startSummary();
  $("safe-stop").addEventListener("click", async () => {
    $("ack").textContent = "safe stop sent…";
    const res = await liveCommand("/api/live/safe-stop", {});
    if (res) showAck(res.ack);
  });
  requestAnimationFrame(liveFrame);
  await update();
  document.body.dataset.ready = "1";
}

init();
