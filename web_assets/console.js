// The console page: status header, e-stop, live uPlot traces fed by WS /api/stream,
// and the keyboard virtual master (POST /api/master). The 3D scene and the control
// panel are viser's, embedded from /viser/ on the same origin.
//
// Replay: while the console shows a recorded session, each streamed state is the
// replayed one and carries a `replay` block (session, position, speed, generation). The
// header turns violet, the replay bar (play/pause, speed, timeline, leave) appears, the
// keyboard master is off, and the traces show the recording: whenever the generation
// changes (start, seek, pause, re-simulation done) they are redrawn from
// GET /api/replay/trace, as they looked live, then extended by the stream. A finished
// re-simulation adds the re-run's |τ| to the force trace.
"use strict";

(function () {
  const TRACE_WINDOW_S = 20;   // seconds of twin time kept on the traces
  const TRACE_REDRAW_MS = 50;  // at most 20 trace redraws a second (queueRedraw)
  const KEY_THETA_RAD_S = 0.05; // keyboard master rates (the paper's signal-set values)
  const KEY_INSERTION_MM_S = 0.2;

  // Keyboard map (event.code): which master axis a key drives, and in which sense.
  const MASTER_KEYS = {
    ArrowRight: ["theta1", +1], ArrowLeft: ["theta1", -1],
    ArrowUp: ["theta2", +1], ArrowDown: ["theta2", -1],
    KeyW: ["insertion", +1], KeyS: ["insertion", -1],
  };

  const $ = (id) => document.getElementById(id);
  // moduleCounts: how many streamed states showed each module (idle, robot-caused, ...).
  // replay: the latest `replay` block (null while live).
  const state = { latest: null, messages: 0, connected: false, moduleCounts: {}, replay: null };
  // Exposed for tests and for poking at from the browser console.
  window.rcmConsole = state;

  // ---- traces ----------------------------------------------------------------------
  // Four uPlot charts on one time base (twin time): the cursor and the x zoom are
  // shared (drag to zoom, double-click to reset), each legend reads the values at the
  // cursor. Pausing freezes what is drawn (a copy of the columns) while the stream
  // goes on filling the live columns; a zoom pauses too, and resuming shows the live
  // window again. The |τ| chart's y range is the β band, full, or log; it has the
  // safety supervisor's force limit as a line, and every chart the events as markers.

  const columns = {
    t: [], norm: [], beta: [], betaC: [], a: [], b: [], c: [],
    q1: [], q2: [], q3: [], q4: [], q5: [], th1: [], th2: [], rerun: [],
  };
  state.columns = columns;
  // paused: the view is frozen on `frozen` (a copy of the columns); zoom: [min, max] of
  // twin time or null; yMode: band | full | log; forceLimit: mN (from the stream).
  const view = { paused: false, frozen: null, zoom: null, yMode: "band", forceLimit: null };
  state.view = view;

  const PALETTE = ["#1f5eea", "#e8590c", "#2f9e44", "#ae3ec9", "#0c8599"];
  const charts = [];

  // The smallest y span a trace shows, in its unit: flat data (the twin at rest) would
  // otherwise get uPlot's default 0..100, which reads as 100 mm or 100 rad.
  const MIN_SPAN = { mN: 20, mm: 1, rad: 0.05 };
  // Digits of a value read at the cursor, by unit.
  const DIGITS = { mN: 1, mm: 3, rad: 4 };
  // Which events mark the traces, and how (colour, one letter on the |τ| chart).
  const MARKS = {
    "eye-rotation": ["#0c8599", "E"], master: ["#2f9e44", "P"], params: ["#7048e8", "p"],
    strategy: ["#7048e8", "S"], estop: ["#d72828", "X"], "estop-reset": ["#868e96", "r"],
    "safety-trip": ["#d72828", "T"], "safety-reset": ["#868e96", "r"],
    reset: ["#1d232b", "R"],
  };

  function chartSpec(el, title, unit, series, dataKeys) {
    return { el, title, unit, series, dataKeys };
  }

  const specs = [
    chartSpec($("trace-force"), "|τ| with β and β + c", "mN", [
      { label: "|τ|", stroke: "#111", width: 2 },
      { label: "β", stroke: "#e6a014", width: 1.5, dash: [6, 4] },
      { label: "β + c", stroke: "#d72828", width: 1.5, dash: [6, 4] },
      { label: "re-run |τ|", stroke: "#8f3fe0", width: 2, show: false },
    ], ["norm", "beta", "betaC", "rerun"]),
    chartSpec($("trace-abc"), "τa, τb, τc (sensor frame)", "mN", [
      { label: "τa", stroke: PALETTE[0] }, { label: "τb", stroke: PALETTE[1] },
      { label: "τc", stroke: PALETTE[2] },
    ], ["a", "b", "c"]),
    chartSpec($("trace-q"), "joints q1…q5", "mm", [
      { label: "q1", stroke: PALETTE[0] }, { label: "q2", stroke: PALETTE[1] },
      { label: "q3", stroke: PALETTE[2] }, { label: "q4", stroke: PALETTE[3] },
      { label: "q5", stroke: PALETTE[4] },
    ], ["q1", "q2", "q3", "q4", "q5"]),
    chartSpec($("trace-theta"), "RCM angles θ1, θ2", "rad", [
      { label: "θ1", stroke: PALETTE[0] }, { label: "θ2", stroke: PALETTE[1] },
    ], ["th1", "th2"]),
  ];

  function fmt(digits) {
    return (u, v) => (v == null ? "–" : v.toFixed(digits));
  }

  // What the charts draw: the frozen copy while paused, else the live columns.
  function shown() {
    return view.frozen || columns;
  }

  // The indices of the samples of `cols` within twin time [min, max].
  function within(cols, min, max) {
    const t = cols.t;
    let lo = 0;
    while (lo < t.length && t[lo] < min) lo++;
    let hi = t.length;
    while (hi > lo && t[hi - 1] > max) hi--;
    return [lo, hi];
  }

  function visibleX(plot) {
    const x = plot.scales.x;
    const t = shown().t;
    return [x.min == null ? t[0] : x.min, x.max == null ? t[t.length - 1] : x.max];
  }

  function spanRange(span) {
    return (u, min, max) => {
      if (min == null || max == null) return [-span / 2, span / 2];
      if (max - min < span) {
        const mid = (min + max) / 2;
        return [mid - span / 2, mid + span / 2];
      }
      const pad = 0.05 * (max - min);
      return [min - pad, max + pad];
    };
  }

  // The |τ| chart's y range over the visible samples, in the chosen mode.
  function forceRange(u) {
    const cols = shown();
    const [xmin, xmax] = visibleX(u);
    const [lo, hi] = within(cols, xmin, xmax);
    let top = 0, bottom = Infinity, beta = 0, betaC = 0;
    for (let i = lo; i < hi; i++) {
      for (const v of [cols.norm[i], cols.rerun[i]]) {
        if (v != null) { top = Math.max(top, v); bottom = Math.min(bottom, v); }
      }
      beta = Math.max(beta, cols.beta[i] || 0);
      betaC = Math.max(betaC, cols.betaC[i] || 0);
    }
    if (view.yMode === "log") {
      return uPlot.rangeLog(Math.max(1, bottom === Infinity ? 1 : bottom),
        Math.max(10, top, betaC, view.forceLimit || 0), 10, true);
    }
    if (view.yMode === "full") {
      const max = Math.max(top, betaC, view.forceLimit || 0, MIN_SPAN.mN);
      return [0, max * 1.05];
    }
    // The β band: from β - c to β + 2c, so that a spike far above leaves the band
    // readable (it is clipped at the top).
    const c = Math.max(betaC - beta, MIN_SPAN.mN / 2);
    return [Math.max(0, beta - c), betaC + c];
  }

  // Twin-time markers of the events (state.events, the log), as drawn on each chart.
  state.markersDrawn = [];
  function drawMarkers(u, index) {
    const [xmin, xmax] = [u.scales.x.min, u.scales.x.max];
    const ctx = u.ctx;
    const { top, height } = u.bbox;
    const drawn = [];
    ctx.save();
    ctx.lineWidth = Math.max(1, devicePixelRatio);
    ctx.setLineDash([3 * devicePixelRatio, 3 * devicePixelRatio]);
    ctx.font = `${10 * devicePixelRatio}px system-ui`;
    ctx.textAlign = "center";
    for (const e of markerEvents()) {
      if (!(e.t_s >= xmin && e.t_s <= xmax)) continue;
      const [colour, letter] = MARKS[e.kind];
      const x = Math.round(u.valToPos(e.t_s, "x", true)) + 0.5;
      ctx.strokeStyle = colour;
      ctx.beginPath();
      ctx.moveTo(x, top);
      ctx.lineTo(x, top + height);
      ctx.stroke();
      if (index === 0) {
        ctx.fillStyle = colour;
        ctx.fillText(letter, x, top + 10 * devicePixelRatio);
      }
      drawn.push({ kind: e.kind, t_s: e.t_s, x_px: x / devicePixelRatio });
    }
    ctx.restore();
    state.markersDrawn[index] = drawn;
  }

  // The force limit of the safety supervisor on the |τ| chart: a line, or when above
  // the range shown, a note at the top.
  state.forceLimitLine = null;
  function drawForceLimit(u) {
    const limit = view.forceLimit;
    if (limit == null) return;
    const ctx = u.ctx;
    const { left, top, width } = u.bbox;
    const inRange = limit <= u.scales.y.max && limit >= u.scales.y.min;
    const y = inRange ? Math.round(u.valToPos(limit, "y", true)) + 0.5 : top;
    ctx.save();
    ctx.strokeStyle = "#d72828";
    ctx.fillStyle = "#d72828";
    ctx.lineWidth = 2 * devicePixelRatio;
    ctx.setLineDash([]); // solid: the dashed red line is β + c
    ctx.font = `bold ${10 * devicePixelRatio}px system-ui`;
    ctx.textAlign = "right";
    if (inRange) {
      ctx.beginPath();
      ctx.moveTo(left, y);
      ctx.lineTo(left + width, y);
      ctx.stroke();
    }
    ctx.fillText(`limit ${limit.toFixed(0)} mN${inRange ? "" : " ↑"}`, left + width - 4,
      inRange ? y - 3 * devicePixelRatio : top + 11 * devicePixelRatio);
    ctx.restore();
    state.forceLimitLine = { limit_mN: limit, drawn: inRange, y_px: y / devicePixelRatio };
  }

  function chartData(spec, cols) {
    const data = [cols.t, ...spec.dataKeys.map((k) => cols[k])];
    // A log scale has no place for 0 (the twin at rest).
    if (spec === specs[0] && view.yMode === "log") {
      return data.map((col, i) => (i === 0 ? col : col.map((v) => (v > 0 ? v : null))));
    }
    return data;
  }

  function makeChart(spec, index) {
    const force = index === 0;
    const digits = DIGITS[spec.unit] || 2;
    const opts = {
      title: spec.title,
      width: Math.max(200, spec.el.clientWidth),
      height: 80,
      scales: {
        x: { time: false },
        y: force ? { distr: view.yMode === "log" ? 3 : 1, range: forceRange }
          : { range: spanRange(MIN_SPAN[spec.unit] || 1) },
      },
      legend: { live: true },
      cursor: {
        sync: { key: "rcm-traces", setSeries: false },
        drag: { x: true, y: false, setScale: false },
      },
      hooks: {
        setSelect: [(u) => {
          if (u.select.width > 3) {
            setZoom([u.posToVal(u.select.left, "x"),
              u.posToVal(u.select.left + u.select.width, "x")]);
          }
          u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
        }],
        draw: [(u) => {
          drawMarkers(u, index);
          if (force) drawForceLimit(u);
        }],
      },
      axes: [
        { label: "t (s)", labelSize: 14, size: 30, font: "11px system-ui",
          labelFont: "11px system-ui" },
        { label: spec.unit, labelSize: 14, size: 48, font: "11px system-ui",
          labelFont: "11px system-ui" },
      ],
      series: [{ label: "t (s)", value: fmt(2) },
        ...spec.series.map((s) => ({ width: 1.5, value: fmt(digits), ...s }))],
    };
    const plot = new uPlot(opts, chartData(spec, shown()), spec.el);
    plot.over.addEventListener("dblclick", () => setZoom(null));
    charts[index] = { spec, plot };
    fitChart(charts[index]);
  }

  // Title and legend sit outside uPlot's height: the plot gets what they leave.
  function fitChart({ spec, plot }) {
    const chrome = [".u-title", ".u-legend"].reduce((h, sel) => {
      const el = plot.root.querySelector(sel);
      return h + (el ? el.offsetHeight : 0);
    }, 0);
    plot.setSize({ width: Math.max(200, spec.el.clientWidth),
      height: Math.max(60, spec.el.clientHeight - chrome - 2) });
  }

  function buildCharts() {
    specs.forEach(makeChart);
    // Once laid out (the legends' height is known then).
    requestAnimationFrame(() => charts.forEach(fitChart));
    // For tests: each trace's title and y range as drawn, and its x range.
    state.traceRanges = () => charts.map((c) => ({
      title: c.spec.title, unit: c.spec.unit,
      min: c.plot.scales.y.min, max: c.plot.scales.y.max,
      xMin: c.plot.scales.x.min, xMax: c.plot.scales.x.max }));
    state.charts = charts;
  }

  function redrawAll() {
    const cols = shown();
    // The re-run series shows only when there is a re-run to show.
    const force = charts[0];
    const rerun = cols.rerun.some((v) => v != null);
    const rerunIndex = force.spec.dataKeys.indexOf("rerun") + 1;
    if (rerun !== force.plot.series[rerunIndex].show) {
      force.plot.setSeries(rerunIndex, { show: rerun });
    }
    for (const { spec, plot } of charts) {
      plot.batch(() => {
        plot.setData(chartData(spec, cols), view.zoom === null);
        if (view.zoom !== null) plot.setScale("x", { min: view.zoom[0], max: view.zoom[1] });
      });
    }
  }

  // The traces are redrawn at most every TRACE_REDRAW_MS (a software-rendered page
  // spends most of its time drawing them at the stream's 50 Hz), at once when a
  // parameter or the strategy changed, so that a change shows without that wait.
  let redrawQueued = false;
  let lastRedrawMs = -Infinity;
  let redrawTimer = null;
  function queueRedraw(urgent = false) {
    if (urgent && redrawTimer !== null) {
      clearTimeout(redrawTimer);
      redrawTimer = null;
      redrawQueued = false;
    }
    if (redrawQueued) return;
    redrawQueued = true;
    const wait = urgent ? 0 : Math.max(0, lastRedrawMs + TRACE_REDRAW_MS - performance.now());
    redrawTimer = setTimeout(() => {
      redrawTimer = null;
      requestAnimationFrame(() => {
        redrawQueued = false;
        lastRedrawMs = performance.now();
        state.redraws += 1;
        redrawAll();
      });
    }, wait);
  }
  state.redraws = 0; // for tests

  function copyColumns() {
    const copy = {};
    for (const key of Object.keys(columns)) copy[key] = columns[key].slice();
    return copy;
  }

  function setPaused(paused) {
    view.paused = paused;
    view.frozen = paused ? copyColumns() : null;
    if (!paused) view.zoom = null; // resume: the live window again
    $("traces-pause").textContent = paused ? "Resume" : "Pause";
    $("traces-pause").title = paused ? "show the live traces again (the stream was kept)"
      : "freeze the traces (the stream is kept)";
    $("traces-paused").hidden = !paused;
    document.body.classList.toggle("traces-frozen", paused);
    redrawAll();
  }

  // A zoom freezes the view (live data would scroll out of it); null resets the zoom.
  function setZoom(range) {
    if (range !== null && !(range[1] > range[0])) return;
    if (range !== null && !view.paused) setPaused(true);
    view.zoom = range;
    redrawAll();
  }
  state.setZoom = setZoom;

  function setYMode(mode) {
    view.yMode = mode;
    charts[0].plot.destroy();
    makeChart(specs[0], 0);
    redrawAll();
    requestAnimationFrame(() => fitChart(charts[0]));
  }

  function clearColumns() {
    for (const key of Object.keys(columns)) columns[key].length = 0;
  }

  function setColumns(data) {
    for (const key of Object.keys(columns)) {
      columns[key].length = 0;
      for (const v of data[key] || []) columns[key].push(v);
    }
    queueRedraw();
  }

  function appendSample(s) {
    const t = columns.t;
    if (t.length && s.t_s < t[t.length - 1]) clearColumns(); // the twin was reset
    if (t.length && s.t_s === t[t.length - 1]) return;       // paused: nothing new
    const f = s.force_mN;
    const row = {
      t: s.t_s, norm: f.norm, beta: s.params.beta_mN, betaC: s.params.beta_mN + s.params.c_mN,
      a: f.a, b: f.b, c: f.c, q1: s.q_mm[0], q2: s.q_mm[1], q3: s.q_mm[2], q4: s.q_mm[3],
      q5: s.q_mm[4], th1: s.theta_rad[0], th2: s.theta_rad[1],
      rerun: s.replay ? s.replay.rerun_force_mN : null,
    };
    for (const key of Object.keys(columns)) columns[key].push(row[key]);
    let drop = 0;
    while (drop < t.length && t[t.length - 1] - t[drop] > TRACE_WINDOW_S) drop++;
    if (drop > 0) for (const key of Object.keys(columns)) columns[key].splice(0, drop);
    const limit = s.safety && s.safety.limits ? s.safety.limits.force_limit_mN : null;
    if (limit !== view.forceLimit) {
      view.forceLimit = limit;
      if (view.paused) redrawAll();
    }
    if (!view.paused) queueRedraw(changedSettings(s));
  }

  // Whether this state's parameters or strategy differ from the previous state's.
  let lastSettings = "";
  function changedSettings(s) {
    const settings = JSON.stringify([s.strategy, s.params]);
    const changed = lastSettings !== "" && settings !== lastSettings;
    lastSettings = settings;
    return changed;
  }

  window.addEventListener("resize", () => {
    for (const chart of charts) fitChart(chart);
  });

  // ---- export ----------------------------------------------------------------------

  function download(name, blob) {
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = name;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 1000);
  }

  // What the charts show as CSV: a header row with units, then every sample within the
  // visible twin time, each series that is shown.
  function tracesCsv() {
    const cols = shown();
    const [xmin, xmax] = visibleX(charts[0].plot);
    const [lo, hi] = within(cols, xmin, xmax);
    const keys = [], header = ["t (s)"];
    for (const { spec, plot } of charts) {
      spec.dataKeys.forEach((key, i) => {
        if (!plot.series[i + 1].show) return;
        keys.push(key);
        header.push(`${spec.series[i].label} (${spec.unit})`);
      });
    }
    const quote = (text) => (/[",]/.test(text) ? `"${text.replace(/"/g, '""')}"` : text);
    const lines = [header.map(quote).join(",")];
    for (let i = lo; i < hi; i++) {
      lines.push([cols.t[i], ...keys.map((k) => cols[k][i])]
        .map((v) => (v == null ? "" : String(v))).join(","));
    }
    return { text: `${lines.join("\n")}\n`, range: [xmin, xmax], rows: hi - lo };
  }
  state.tracesCsv = tracesCsv;

  function exportName(ext) {
    const [xmin, xmax] = visibleX(charts[0].plot);
    const where = state.replay ? `replay-${state.replay.session}` : "live";
    return `rcm-traces-${where}-t${xmin.toFixed(2)}-${xmax.toFixed(2)}.${ext}`;
  }

  // The four charts side by side as one PNG, each with its title.
  function exportPng() {
    const canvases = charts.map((c) => c.plot.ctx.canvas);
    const titleH = 18 * devicePixelRatio;
    const out = document.createElement("canvas");
    out.width = canvases.reduce((w, c) => w + c.width, 0);
    out.height = Math.max(...canvases.map((c) => c.height)) + titleH;
    const ctx = out.getContext("2d");
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, out.width, out.height);
    ctx.fillStyle = "#1d232b";
    ctx.font = `600 ${12 * devicePixelRatio}px system-ui`;
    let x = 0;
    charts.forEach((c, i) => {
      ctx.fillText(c.spec.title, x + 6 * devicePixelRatio, 13 * devicePixelRatio);
      ctx.drawImage(canvases[i], x, titleH);
      x += canvases[i].width;
    });
    out.toBlob((blob) => download(exportName("png"), blob), "image/png");
  }

  $("traces-pause").addEventListener("click", () => setPaused(!view.paused));
  $("traces-ymode").addEventListener("change", (e) => setYMode(e.target.value));
  $("traces-csv").addEventListener("click", () =>
    download(exportName("csv"), new Blob([tracesCsv().text], { type: "text/csv" })));
  $("traces-png").addEventListener("click", exportPng);

  // ---- event log -------------------------------------------------------------------
  // Live: GET /api/events after the newest entry the page has, whenever a stream
  // message says there is a newer one (events_seq). Replay: the recorded session's
  // events (GET /api/replay/events), once per session.

  const eventLog = { seq: 0, entries: [], fetching: false, replaySession: null };
  state.events = eventLog;
  const MAX_LOG_ROWS = 500;

  function markable(e) {
    return e.kind in MARKS && (e.kind !== "master" || e.data.preset || e.data.preset_ended);
  }

  function markerEvents() {
    // After a reset the twin time starts again: the earlier events are off the traces.
    let from = 0;
    eventLog.entries.forEach((e, i) => { if (e.kind === "reset") from = i; });
    return eventLog.entries.slice(from).filter(markable);
  }

  function clock(wall_s) {
    return new Date(wall_s * 1000).toLocaleTimeString([], { hour12: false });
  }

  function showLog() {
    const list = $("event-list");
    list.replaceChildren(...eventLog.entries.slice(-MAX_LOG_ROWS).reverse().map((e) => {
      const row = document.createElement("li");
      row.className = `event event-${e.kind}`;
      row.dataset.kind = e.kind;
      const twin = document.createElement("span");
      twin.className = "event-t";
      twin.textContent = `t ${e.t_s.toFixed(2)}`;
      twin.title = "twin time (s)";
      const wall = document.createElement("span");
      wall.className = "event-wall";
      wall.textContent = clock(e.wall_s);
      const source = document.createElement("span");
      source.className = "event-source";
      source.textContent = e.source;
      source.title = "who made it";
      const text = document.createElement("span");
      text.className = "event-text";
      text.textContent = e.text;
      text.title = e.text;
      row.append(twin, wall, source, text);
      return row;
    }));
    $("event-count").textContent = String(eventLog.entries.length);
    queueRedraw();
    if (view.paused) redrawAll();
  }

  const EVENTS_FETCH_MIN_MS = 200; // at most five asks a second, even if they fail
  let lastEventsFetch = -Infinity;

  function fetchLiveEvents() {
    if (eventLog.fetching || performance.now() - lastEventsFetch < EVENTS_FETCH_MIN_MS) return;
    eventLog.fetching = true;
    lastEventsFetch = performance.now();
    fetch(`/api/events?since=${eventLog.seq}`).then((r) => r.json()).then((answer) => {
      if (state.replay) return;
      if (answer.seq < eventLog.seq) { eventLog.seq = 0; eventLog.entries = []; } // restarted
      for (const e of answer.events) {
        if (e.seq <= eventLog.seq) continue;
        // A clamp that re-started is counted on a new entry, which stands for the old.
        if (e.replaces != null) {
          eventLog.entries = eventLog.entries.filter((x) => x.seq !== e.replaces);
        }
        eventLog.entries.push(e);
      }
      eventLog.entries = eventLog.entries.slice(-MAX_LOG_ROWS);
      eventLog.seq = answer.seq;
      showLog();
    }).catch(() => {}).finally(() => { eventLog.fetching = false; });
  }

  function fetchReplayEvents(r) {
    eventLog.replaySession = r.session;
    eventLog.entries = [];
    eventLog.seq = 0;
    showLog();
    fetch("/api/replay/events").then((res) => res.json()).then((answer) => {
      if (!state.replay || answer.session !== eventLog.replaySession) return;
      eventLog.entries = answer.events;
      showLog();
      showReplayMarks(r);
    }).catch(() => {});
  }

  function onEventsMessage(s) {
    if (s.replay) {
      if (s.replay.session !== eventLog.replaySession) fetchReplayEvents(s.replay);
      return;
    }
    if (eventLog.replaySession !== null) { // back from a replay: the live log afresh
      eventLog.replaySession = null;
      eventLog.entries = [];
      eventLog.seq = 0;
      $("replay-marks").replaceChildren();
    }
    if (s.events_seq !== undefined && s.events_seq !== eventLog.seq) fetchLiveEvents();
  }

  // The replayed session's events as ticks on the timeline (at their place on it,
  // where the slider is), each titled with its twin time.
  function showReplayMarks(r) {
    const marks = $("replay-marks");
    const span = Math.max(r.timeline_end_s - r.timeline_start_s, 1e-9);
    marks.replaceChildren(...eventLog.entries.filter((e) => markable(e) &&
        e.timeline_s != null).map((e) => {
      const tick = document.createElement("span");
      tick.className = "replay-mark";
      tick.dataset.kind = e.kind;
      tick.style.left = `${(100 * (e.timeline_s - r.timeline_start_s) / span).toFixed(3)}%`;
      tick.style.background = MARKS[e.kind][0];
      tick.title = `t ${e.t_s.toFixed(2)} s: ${e.text} (${e.source})`;
      return tick;
    }));
  }

  $("event-toggle").addEventListener("click", () => {
    const panel = $("event-log");
    panel.classList.toggle("collapsed");
    $("event-toggle").setAttribute("aria-expanded",
      String(!panel.classList.contains("collapsed")));
  });

  // ---- status header ---------------------------------------------------------------

  function showState(s) {
    $("chip-strategy").textContent = s.strategy;
    $("chip-module").textContent = s.module;
    const force = $("chip-force");
    force.textContent = `|τ| ${s.force_mN.norm.toFixed(0)} mN`;
    const beta = s.params.beta_mN;
    const level = s.force_mN.norm > beta + s.params.c_mN ? 2 : s.force_mN.norm > beta ? 1 : 0;
    force.className = `chip chip-force level-${level}`;
    $("chip-rate").textContent = `${s.loop.rate_hz.toFixed(0)} Hz`;
    $("chip-time").textContent = `${s.t_s.toFixed(1)} s`;
    // The e-stop and the safety supervisor's trips share the alarm chip and the reset.
    const tripped = s.safety ? s.safety.tripped : [];
    const loopDead = Boolean(s.loop && s.loop.process && !s.loop.process.alive);
    const alarms = [s.estop ? "E-STOP LATCHED" : "",
      tripped.length ? "SAFETY TRIP" : "",
      loopDead ? "LOOP STOPPED" : ""].filter(Boolean);
    $("chip-estop").hidden = !alarms.length;
    $("chip-estop").textContent = alarms.join(" · ");
    $("chip-estop").title = loopDead ? "the control loop's process has exited: nothing moves; restart the console"
      : tripped.length ? `safety trip: ${tripped.join(", ")}` : "";
    $("chip-paused").hidden = !s.paused;
    document.body.classList.toggle("estopped", alarms.length > 0);
    $("estop-reset").disabled = !(s.estop || tripped.length) || loopDead;
    const m = s.master_command;
    const preset = s.preset ? ` · preset ${s.preset}` : "";
    $("master-readout").textContent = s.replay ? "replay: keyboard master off" :
      `master θ1 ${m.theta1_rad_s.toFixed(3)} θ2 ${m.theta2_rad_s.toFixed(3)} rad/s, ` +
      `insertion ${m.insertion_mm_s.toFixed(2)} mm/s${preset}`;
    const rec = s.recording;
    $("chip-rec").hidden = !(rec && rec.recording);
    if (rec && rec.recording) {
      $("chip-rec").textContent = `● REC ${rec.elapsed_s.toFixed(0)} s`;
      $("chip-rec").title = `recording the live loop to ${rec.file}`;
    }
    showReplay(s.replay);
  }

  // ---- replay ----------------------------------------------------------------------

  const replayView = { generation: null, loading: false, held: [] };
  let scrubbing = false;

  function fmtS(v) {
    return v == null ? "–" : v.toFixed(2);
  }

  function resimNote(resim) {
    if (!resim || resim.status === "idle") return "";
    if (resim.status === "running") return "re-simulating…";
    if (resim.status === "error") return `re-simulation failed: ${resim.error}`;
    const names = { beta_mN: ["β", " mN"], c_mN: ["c", " mN"], l_r: ["l_r", ""] };
    const changes = Object.entries(resim.changes || {}).map(([k, v]) =>
      (names[k] ? `${names[k][0]} ${v}${names[k][1]}` : `${k} ${v}`));
    if (resim.strategy) changes.unshift(resim.strategy);
    const o = resim.original, r = resim.rerun;
    if (!o || !r) return "";
    return `re-run (${changes.join(", ") || "as recorded"}): mean |τ| ` +
      `${o.mean_force_mN.toFixed(0)} → ${r.mean_force_mN.toFixed(0)}, peak ` +
      `${o.peak_force_mN.toFixed(0)} → ${r.peak_force_mN.toFixed(0)} mN`;
  }

  // The replay's clock and timeline are in twin time, as the traces' axis. Twin time
  // falls back at a recorded reset: the timeline lays the runs between resets end to
  // end (sessions.timeline), so a place on it is a run and a twin time in that run.
  function timelinePlace(r, timeline_s) {
    let k = 0;
    while (k + 1 < r.runs.length && r.runs[k + 1].timeline_s <= timeline_s) k += 1;
    const run = r.runs[k] || { timeline_s: r.timeline_start_s, t_s: r.timeline_start_s };
    const where = r.runs.length > 1 ? ` (run ${k + 1} of ${r.runs.length})` : "";
    return `twin time ${fmtS(run.t_s + timeline_s - run.timeline_s)} s${where}`;
  }

  function showReplay(r) {
    state.replay = r;
    document.body.classList.toggle("replaying", !!r);
    $("replay-bar").hidden = !r;
    if (!r) return;
    $("replay-label").textContent = `REPLAY · ${r.session}`;
    $("replay-label").title = `showing recorded session ${r.session}, not the live twin`;
    $("replay-play").textContent = r.playing ? "Pause" : "Play";
    const runs = r.runs.length > 1 ? ` · run ${r.run}/${r.runs.length}` : "";
    $("replay-clock").textContent = `t ${fmtS(r.t_s)} / ${fmtS(r.end_t_s)} s${runs}`;
    $("replay-clock").title = `twin time; ${fmtS(r.position_s)} of ${fmtS(r.duration_s)} s ` +
      "of the session's recording" + (runs ? "; the twin was reset during it: the timeline " +
      "shows its runs one after the other" : "");
    const timeline = $("replay-time");
    timeline.min = String(r.timeline_start_s);
    timeline.max = String(r.timeline_end_s);
    if (!scrubbing) timeline.value = String(r.timeline_s);
    timeline.setAttribute("aria-valuetext", timelinePlace(r, Number(timeline.value)));
    const speed = $("replay-speed");
    if (speed.options.length === 0) {
      for (const v of r.speeds) speed.add(new Option(`${v}x`, String(v)));
    }
    if (document.activeElement !== speed) speed.value = String(r.speed);
    const note = resimNote(r.resim);
    $("resim-note").textContent = note;
    $("resim-note").title = note;
  }

  // The traces up to the replayed sample, as they looked live; messages that arrive
  // meanwhile are held and appended after.
  function loadReplayTrace(r) {
    replayView.generation = r.generation;
    replayView.loading = true;
    replayView.held = [];
    clearColumns();
    fetch(`/api/replay/trace?until_index=${r.index}`).then((response) => {
      if (!response.ok) throw new Error(`trace: ${response.status}`);
      return response.json();
    }).then((trace) => {
      if (replayView.generation !== r.generation) return; // superseded by a newer one
      setColumns(trace.columns);
      replayView.loading = false;
      for (const held of replayView.held) appendSample(held);
      replayView.held = [];
    }).catch((err) => {
      console.warn("replay trace unavailable", err);
      replayView.loading = false;
    });
  }

  function onReplayState(s) {
    if (s.replay.generation !== replayView.generation) loadReplayTrace(s.replay);
    if (replayView.loading) replayView.held.push(s);
    else appendSample(s);
  }

  function onLiveState(s) {
    if (replayView.generation !== null) { // back from a replay: live traces afresh
      replayView.generation = null;
      replayView.loading = false;
      clearColumns();
    }
    appendSample(s);
  }

  $("replay-play").addEventListener("click", () =>
    post(state.replay && state.replay.playing ? "/api/replay/pause" : "/api/replay/play"));
  $("replay-leave").addEventListener("click", () => post("/api/replay/stop"));
  $("replay-speed").addEventListener("change", (e) =>
    post("/api/replay/speed", { speed: Number(e.target.value) }));
  const timeline = $("replay-time");
  let lastSeek = 0;
  timeline.addEventListener("pointerdown", () => { scrubbing = true; });
  timeline.addEventListener("input", () => {
    scrubbing = true;
    const now = performance.now();
    if (now - lastSeek > 100) { // while dragging, at most ten seeks a second
      lastSeek = now;
      post("/api/replay/seek", { timeline_s: Number(timeline.value) });
    }
    if (state.replay) {
      timeline.setAttribute("aria-valuetext", timelinePlace(state.replay, Number(timeline.value)));
    }
  });
  timeline.addEventListener("change", () => {
    scrubbing = false;
    post("/api/replay/seek", { timeline_s: Number(timeline.value) });
  });

  // ---- stream ----------------------------------------------------------------------

  // The header shows the newest state once a frame: when the page falls behind, the
  // states that arrived meanwhile are not drawn one by one.
  let showQueued = false;
  function queueShowState() {
    if (showQueued) return;
    showQueued = true;
    requestAnimationFrame(() => {
      showQueued = false;
      if (state.latest) showState(state.latest);
    });
  }

  function connect() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = new WebSocket(`${scheme}://${location.host}/api/stream`);
    state.socket = socket;
    socket.onopen = () => {
      state.connected = true;
      state.reportedSceneMode = null; // a new stream has heard nothing yet
      showLink();
      reportSceneMode();
    };
    socket.onmessage = (event) => {
      const s = JSON.parse(event.data);
      state.latest = s;
      state.lastMessageAt = performance.now();
      state.messages += 1;
      state.moduleCounts[s.module] = (state.moduleCounts[s.module] || 0) + 1;
      queueShowState();
      if (s.replay) onReplayState(s);
      else onLiveState(s);
      onEventsMessage(s);
    };
    socket.onclose = () => {
      state.connected = false;
      showLink();
      setTimeout(connect, 500);
    };
  }

  // ---- link watchdog ---------------------------------------------------------------
  // The page has a link while its stream is open and a state arrived in the last
  // STALE_AFTER_MS (the server streams at 50 Hz, paused or not). Without one every value
  // shown is old: the header and traces grey out, the chip says since when, and a stop
  // pressed now is not delivered (sendEstop keeps trying and says so).

  const STALE_AFTER_MS = 1000;
  state.lastMessageAt = null;
  state.link = "connecting";
  state.linkChangedAt = performance.now();

  function linkKind() {
    if (!state.connected) return state.lastMessageAt === null ? "connecting" : "lost";
    if (state.lastMessageAt === null) return "connecting";
    return performance.now() - state.lastMessageAt > STALE_AFTER_MS ? "silent" : "ok";
  }

  function showLink() {
    const kind = linkKind();
    const stale = kind === "lost" || kind === "silent";
    if (kind !== state.link) state.linkChangedAt = performance.now();
    state.link = kind;
    const chip = $("chip-link");
    document.body.classList.toggle("nolink", stale);
    chip.hidden = kind === "ok";
    if (kind === "connecting") {
      chip.textContent = "connecting…";
      chip.title = "waiting for the console's stream";
      return;
    }
    if (!stale) return;
    const age = ((performance.now() - state.lastMessageAt) / 1000).toFixed(1);
    chip.textContent = kind === "lost" ? `NO LINK: stop not delivered · values ${age} s old`
      : `NO DATA for ${age} s: values stale`;
    chip.title = kind === "lost"
      ? "the console's server is unreachable: nothing shown is current and the " +
        "emergency stop cannot reach the loop from this page (see README, Lost link)"
      : "the stream is open but no state came for over a second: the loop or the " +
        "robot may have stopped answering";
  }

  setInterval(showLink, 200);

  // ---- operator token --------------------------------------------------------------
  // With a token set on the server, every change needs it (server/web/auth.py); viewing and
  // the emergency stop do not. The page keeps the operator's token for this tab only
  // (sessionStorage) and sends it with each request. The 3D panel asks for it itself.

  const TOKEN_KEY = "rcmConsoleOperatorToken";
  const OPERATOR_STATES = {
    viewer: "viewer", operator: "operator", wrong: "wrong token", needed: "token needed",
  };

  function operatorToken() {
    try {
      return sessionStorage.getItem(TOKEN_KEY) || "";
    } catch (err) {
      return "";
    }
  }

  function authHeaders() {
    const token = operatorToken();
    return token ? { Authorization: `Bearer ${token}` } : {};
  }

  function showOperator(kind) {
    const chip = $("operator-state");
    chip.textContent = OPERATOR_STATES[kind];
    chip.className = `chip operator-${kind}`;
    state.operator = kind;
  }

  async function checkToken() {
    const answer = await fetch("/api/operator", { headers: authHeaders() })
      .then((r) => r.json()).catch(() => null);
    if (!answer) return;
    $("operator").hidden = !answer.token_required;
    if (!answer.token_required) return;
    showOperator(answer.operator ? "operator" : operatorToken() ? "wrong" : "viewer");
  }

  const tokenField = $("operator-token");
  tokenField.value = operatorToken();
  tokenField.addEventListener("change", () => {
    const token = tokenField.value.trim();
    try {
      if (token) sessionStorage.setItem(TOKEN_KEY, token);
      else sessionStorage.removeItem(TOKEN_KEY);
    } catch (err) {
      console.warn("cannot keep the operator token in this tab", err);
    }
    checkToken();
  });
  tokenField.addEventListener("keydown", (event) => {
    if (event.key === "Enter") tokenField.blur(); // blur commits the field: "change"
  });

  // ---- requests --------------------------------------------------------------------

  // Every change carries X-RCM-Request, which a cross-site form or no-cors fetch cannot
  // send: the server refuses a change without it.
  function requestHeaders() {
    return { "Content-Type": "application/json", "X-RCM-Request": "1", ...authHeaders() };
  }

  async function post(path, body) {
    const response = await fetch(path, {
      method: "POST",
      headers: requestHeaders(),
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    if (response.status === 401) showOperator("needed");
    if (!response.ok) {
      const detail = await response.json().catch(() => ({}));
      console.warn(`${path}: ${response.status}`, detail.detail);
      showRefusal(`${path} refused (${response.status}): ${detail.detail || "no reason"}`);
    }
    return response;
  }

  // A refused request says so on the page for a few seconds (for example a master
  // command while the e-stop is latched), not only in the browser's console.
  const REFUSAL_SHOWN_MS = 5000;
  let refusalTimer = null;
  function showRefusal(text) {
    const el = $("refusal");
    el.textContent = text;
    el.title = text;
    el.hidden = false;
    clearTimeout(refusalTimer);
    refusalTimer = setTimeout(() => { el.hidden = true; }, REFUSAL_SHOWN_MS);
  }

  // ---- emergency stop --------------------------------------------------------------
  // A stop is sent until the server confirms it (2xx), every ESTOP_RETRY_MS, each try
  // bounded by ESTOP_TIMEOUT_MS; the status next to the button says which it is.

  const ESTOP_RETRY_MS = 250;
  const ESTOP_TIMEOUT_MS = 1000;
  const estop = { pending: false, tries: 0, delivered: null, error: "" };
  state.estop = estop;

  function showEstop() {
    const el = $("estop-status");
    el.hidden = !estop.pending && estop.delivered === null;
    el.className = `estop-status ${estop.pending ? "undelivered" : "delivered"}`;
    el.textContent = estop.pending
      ? `stop NOT delivered (${estop.error || "sending"}) · retrying, try ${estop.tries}`
      : `stop delivered ${estop.delivered}`;
  }

  async function tryEstop() {
    const controller = new AbortController();
    const timer = setTimeout(() => controller.abort(), ESTOP_TIMEOUT_MS);
    try {
      const response = await fetch("/api/estop", {
        method: "POST", headers: requestHeaders(), signal: controller.signal });
      if (response.ok) return "";
      const detail = await response.json().catch(() => ({}));
      return `${response.status} ${detail.detail || ""}`.trim();
    } catch (err) {
      return controller.signal.aborted ? "no answer" : "no link";
    } finally {
      clearTimeout(timer);
    }
  }

  async function sendEstop() {
    if (estop.pending) return; // a stop is on its way already: it keeps trying
    estop.pending = true;
    estop.tries = 0;
    estop.error = "";
    for (;;) {
      estop.tries += 1;
      showEstop();
      const error = await tryEstop();
      if (!error) break;
      estop.error = error;
      showEstop();
      await new Promise((resolve) => setTimeout(resolve, ESTOP_RETRY_MS));
    }
    estop.pending = false;
    estop.delivered = new Date().toLocaleTimeString([], { hour12: false });
    showEstop();
  }

  $("estop").addEventListener("click", sendEstop);
  $("estop-reset").addEventListener("click", () => post("/api/estop/reset"));

  // ---- keyboard virtual master -----------------------------------------------------

  const held = new Set();

  function isEditable(target) {
    if (!target || !target.tagName) return false;
    const tag = target.tagName.toUpperCase();
    return tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" ||
      target.isContentEditable || target.getAttribute("role") === "slider";
  }

  function sendKeyboardMaster() {
    const rate = { theta1: 0, theta2: 0, insertion: 0 };
    for (const code of held) {
      const [axis, sense] = MASTER_KEYS[code];
      rate[axis] += sense;
    }
    post("/api/master", {
      theta1_rad_s: rate.theta1 * KEY_THETA_RAD_S,
      theta2_rad_s: rate.theta2 * KEY_THETA_RAD_S,
      insertion_mm_s: rate.insertion * KEY_INSERTION_MM_S,
    });
  }

  function onKey(event, down) {
    // Esc stops from anywhere: a panel field, a slider, the scene, the page.
    if (down && (event.code === "Escape" || event.key === "Escape")) {
      sendEstop();
      return;
    }
    if (isEditable(event.target)) return;
    if (!(event.code in MASTER_KEYS)) return;
    // These keys belong to the master in the console: keep viser's camera keys off them.
    event.preventDefault();
    event.stopPropagation();
    if (state.replay && down) return; // replay: the master is off (a held key may still end)
    if (down) {
      if (held.has(event.code)) return; // auto-repeat
      held.add(event.code);
    } else if (!held.delete(event.code)) {
      return;
    }
    sendKeyboardMaster();
  }

  function releaseAll() {
    if (held.size === 0) return;
    held.clear();
    sendKeyboardMaster();
  }

  function listenForKeys(win) {
    win.addEventListener("keydown", (e) => onKey(e, true), true);
    win.addEventListener("keyup", (e) => onKey(e, false), true);
    win.addEventListener("blur", releaseAll);
  }

  listenForKeys(window);

  // The scene is same-origin, so keys pressed while it has focus (the 3D view or a panel
  // field) reach these listeners too. Its frame may have loaded before this script ran,
  // or load again (viser reloads on a new server), so each of its documents is checked
  // at load and every half second, and gets the listeners once.
  const SCENE_KEYS = "__rcmConsoleKeys";
  state.sceneKeys = 0; // documents of the scene frame that have the listeners (tests)

  // viser's camera takes its keys (arrows, W A S D Q E) at the scene's document unless a
  // form field has the focus; a panel slider is no form field, so the keys that move it
  // would orbit the camera too. They stop at the body, after the slider had them.
  const SCENE_CAMERA_KEYS = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE",
    "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);

  function keepSliderKeysFromTheCamera(event) {
    const target = event.target;
    if (target && target.getAttribute && target.getAttribute("role") === "slider" &&
        SCENE_CAMERA_KEYS.has(event.code)) event.stopPropagation();
  }

  function listenInScene() {
    try {
      const win = $("scene").contentWindow;
      const doc = win && win.document;
      if (!doc || doc.URL === "about:blank" || doc[SCENE_KEYS] || !doc.body) return;
      doc[SCENE_KEYS] = true;
      listenForKeys(win);
      doc.body.addEventListener("keydown", keepSliderKeysFromTheCamera);
      state.sceneKeys += 1;
    } catch (err) {
      console.warn("keyboard master unavailable inside the scene frame", err);
    }
  }


  // ---- 3D view pacing ----------------------------------------------------------------
  // The scene frame's pacer (web_assets/scene_pacing.js) draws the 3D view live, light
  // (a few frames a second; its default where WebGL is rendered in software, which
  // would starve this page) or not at all (traces only), and keeps the choice for this
  // browser. The select shows the frame's mode and sets it.

  function scenePacing() {
    try {
      const win = $("scene").contentWindow;
      return (win && win.rcmScenePacing) || null;
    } catch (err) {
      return null;
    }
  }

  function showSceneMode() {
    const pacing = scenePacing();
    const select = $("scene-mode");
    select.disabled = !pacing;
    if (!pacing || document.activeElement === select) return;
    select.value = pacing.mode;
    select.title = "how the 3D view is drawn in this browser" + (pacing.software
      ? `: WebGL is rendered in software here, so live drawing slows this page; light ` +
        `draws ${pacing.lightFps} frames a second` : "");
  }

  // The server sends the scene's poses less often while no page draws them live
  // (server.web.scene_demand): each page says its mode on its stream, when it changes.
  function reportSceneMode() {
    const pacing = scenePacing();
    const socket = state.socket;
    if (!pacing || !socket || socket.readyState !== WebSocket.OPEN ||
        pacing.mode === state.reportedSceneMode) return;
    socket.send(JSON.stringify({ scene_mode: pacing.mode }));
    state.reportedSceneMode = pacing.mode;
  }

  $("scene-mode").addEventListener("change", (event) => {
    const pacing = scenePacing();
    if (pacing) pacing.set(event.target.value);
    showSceneMode();
    reportSceneMode();
  });

  // The scene frame (re)loads on its own (viser reconnecting): listen in it, show and
  // report its mode on every load, and every WATCH_SCENE_MS for a load event missed.
  const WATCH_SCENE_MS = 500;
  function watchScene() {
    listenInScene();
    showSceneMode();
    reportSceneMode();
  }
  $("scene").addEventListener("load", watchScene);
  watchScene();
  setInterval(watchScene, WATCH_SCENE_MS);

  // ---- start -----------------------------------------------------------------------

  fetch("/api/info").then((r) => r.json()).then((info) => {
    $("scenario").textContent = `· ${info.scenario}`;
    document.querySelector(".brand").title = `scenario: ${info.scenario}`;
    $("chip-rate").title = `control loop rate; period ${(info.period_s * 1000).toFixed(0)} ms`;
  }).catch(() => {});
  checkToken();
  buildCharts();
  connect();
})();
