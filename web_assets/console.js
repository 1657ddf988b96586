// The console page: status header, e-stop, live uPlot traces fed by WS /api/stream,
// and the keyboard virtual master (POST /api/master). The 3D scene and the control
// panel are viser's, embedded from /viser/ on the same origin.
"use strict";

(function () {
  const TRACE_WINDOW_S = 20;   // seconds of twin time kept on the traces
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
  const state = { latest: null, messages: 0, connected: false, moduleCounts: {} };
  // Exposed for tests and for poking at from the browser console.
  window.rcmConsole = state;

  // ---- traces ----------------------------------------------------------------------

  const columns = {
    t: [], norm: [], beta: [], betaC: [], a: [], b: [], c: [],
    q1: [], q2: [], q3: [], q4: [], q5: [], th1: [], th2: [],
  };
  state.columns = columns;

  const PALETTE = ["#1f5eea", "#e8590c", "#2f9e44", "#ae3ec9", "#0c8599"];
  const charts = [];

  function chartSpec(el, title, unit, series, dataKeys) {
    return { el, title, unit, series, dataKeys };
  }

  const specs = [
    chartSpec($("trace-force"), "|τ| with β and β + c", "mN", [
      { label: "|τ|", stroke: "#111", width: 2 },
      { label: "β", stroke: "#e6a014", width: 1.5, dash: [6, 4] },
      { label: "β + c", stroke: "#d72828", width: 1.5, dash: [6, 4] },
    ], ["norm", "beta", "betaC"]),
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

  function chartSize(el) {
    // Title and legend sit outside uPlot's height; leave room for them.
    return { width: Math.max(200, el.clientWidth), height: Math.max(80, el.clientHeight - 52) };
  }

  function buildCharts() {
    for (const spec of specs) {
      const size = chartSize(spec.el);
      const opts = {
        title: spec.title,
        width: size.width,
        height: size.height,
        scales: { x: { time: false } },
        legend: { live: false },
        cursor: { drag: { x: false, y: false } },
        axes: [
          { label: "t (s)", labelSize: 14, size: 30, font: "11px system-ui",
            labelFont: "11px system-ui" },
          { label: spec.unit, labelSize: 14, size: 48, font: "11px system-ui",
            labelFont: "11px system-ui" },
        ],
        series: [{ label: "t (s)", value: fmt(2) },
          ...spec.series.map((s) => ({ width: 1.5, value: fmt(2), ...s }))],
      };
      const data = [columns.t, ...spec.dataKeys.map((k) => columns[k])];
      charts.push({ spec, plot: new uPlot(opts, data, spec.el) });
    }
  }

  let redrawQueued = false;
  function queueRedraw() {
    if (redrawQueued) return;
    redrawQueued = true;
    requestAnimationFrame(() => {
      redrawQueued = false;
      for (const { spec, plot } of charts) {
        plot.setData([columns.t, ...spec.dataKeys.map((k) => columns[k])]);
      }
    });
  }

  function clearColumns() {
    for (const key of Object.keys(columns)) columns[key].length = 0;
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
    };
    for (const key of Object.keys(columns)) columns[key].push(row[key]);
    let drop = 0;
    while (drop < t.length && t[t.length - 1] - t[drop] > TRACE_WINDOW_S) drop++;
    if (drop > 0) for (const key of Object.keys(columns)) columns[key].splice(0, drop);
    queueRedraw();
  }

  window.addEventListener("resize", () => {
    for (const { spec, plot } of charts) plot.setSize(chartSize(spec.el));
  });

  // ---- status header ---------------------------------------------------------------

  function showState(s) {
    $("chip-strategy").textContent = `strategy ${s.strategy}`;
    $("chip-module").textContent = `module ${s.module}`;
    const force = $("chip-force");
    force.textContent = `|τ| ${s.force_mN.norm.toFixed(0)} mN`;
    const beta = s.params.beta_mN;
    const level = s.force_mN.norm > beta + s.params.c_mN ? 2 : s.force_mN.norm > beta ? 1 : 0;
    force.className = `chip chip-force level-${level}`;
    $("chip-rate").textContent = `loop ${s.loop.rate_hz.toFixed(0)} Hz`;
    $("chip-time").textContent = `t ${s.t_s.toFixed(1)} s`;
    $("chip-estop").hidden = !s.estop;
    $("chip-paused").hidden = !s.paused;
    document.body.classList.toggle("estopped", s.estop);
    $("estop-reset").disabled = !s.estop;
    const m = s.master_command;
    const preset = s.preset ? ` · preset ${s.preset}` : "";
    $("master-readout").textContent =
      `master θ1 ${m.theta1_rad_s.toFixed(3)} θ2 ${m.theta2_rad_s.toFixed(3)} rad/s, ` +
      `insertion ${m.insertion_mm_s.toFixed(2)} mm/s${preset}`;
  }

  // ---- stream ----------------------------------------------------------------------

  function connect() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = new WebSocket(`${scheme}://${location.host}/api/stream`);
    socket.onopen = () => {
      state.connected = true;
      $("chip-link").hidden = true;
    };
    socket.onmessage = (event) => {
      const s = JSON.parse(event.data);
      state.latest = s;
      state.messages += 1;
      state.moduleCounts[s.module] = (state.moduleCounts[s.module] || 0) + 1;
      showState(s);
      appendSample(s);
    };
    socket.onclose = () => {
      state.connected = false;
      $("chip-link").hidden = false;
      setTimeout(connect, 1000);
    };
  }

  // ---- requests --------------------------------------------------------------------

  async function post(path, body) {
    const response = await fetch(path, {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body),
    });
    if (!response.ok) {
      const detail = await response.json().catch(() => ({}));
      console.warn(`${path}: ${response.status}`, detail.detail);
    }
    return response;
  }

  $("estop").addEventListener("click", () => post("/api/estop"));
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
    if (isEditable(event.target)) return;
    if (down && event.code === "Escape") {
      post("/api/estop");
      return;
    }
    if (!(event.code in MASTER_KEYS)) return;
    // These keys belong to the master in the console: keep viser's camera keys off them.
    event.preventDefault();
    event.stopPropagation();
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
  // The scene is same-origin, so keys pressed while it has focus drive the master too.
  $("scene").addEventListener("load", () => {
    try {
      listenForKeys($("scene").contentWindow);
    } catch (err) {
      console.warn("keyboard master unavailable inside the scene frame", err);
    }
  });

  // ---- start -----------------------------------------------------------------------

  fetch("/api/info").then((r) => r.json()).then((info) => {
    $("scenario").textContent = `· ${info.scenario}`;
    $("chip-rate").title = `control loop rate; period ${(info.period_s * 1000).toFixed(0)} ms`;
  }).catch(() => {});
  buildCharts();
  connect();
})();
