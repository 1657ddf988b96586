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

  const columns = {
    t: [], norm: [], beta: [], betaC: [], a: [], b: [], c: [],
    q1: [], q2: [], q3: [], q4: [], q5: [], th1: [], th2: [], rerun: [],
  };
  state.columns = columns;

  const PALETTE = ["#1f5eea", "#e8590c", "#2f9e44", "#ae3ec9", "#0c8599"];
  const charts = [];

  // The smallest y span a trace shows, in its unit: flat data (the twin at rest) would
  // otherwise get uPlot's default 0..100, which reads as 100 mm or 100 rad.
  const MIN_SPAN = { mN: 20, mm: 1, rad: 0.05 };

  function chartSpec(el, title, unit, series, dataKeys) {
    return { el, title, unit, series, dataKeys };
  }

  function yRange(span) {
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
        scales: { x: { time: false }, y: { range: yRange(MIN_SPAN[spec.unit] || 1) } },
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
    // For tests: each trace's title and y range as drawn.
    state.traceRanges = () => charts.map((c) => ({
      title: c.spec.title, unit: c.spec.unit,
      min: c.plot.scales.y.min, max: c.plot.scales.y.max }));
  }

  let redrawQueued = false;
  let rerunShown = false;
  function queueRedraw() {
    if (redrawQueued) return;
    redrawQueued = true;
    requestAnimationFrame(() => {
      redrawQueued = false;
      // The re-run series shows only when there is a re-run to show.
      const rerun = columns.rerun.some((v) => v != null);
      if (rerun !== rerunShown) {
        rerunShown = rerun;
        charts[0].plot.setSeries(charts[0].spec.dataKeys.indexOf("rerun") + 1, { show: rerun });
      }
      for (const { spec, plot } of charts) {
        plot.setData([columns.t, ...spec.dataKeys.map((k) => columns[k])]);
      }
    });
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

  function showReplay(r) {
    state.replay = r;
    document.body.classList.toggle("replaying", !!r);
    $("replay-bar").hidden = !r;
    if (!r) return;
    $("replay-label").textContent = `REPLAY · ${r.session}`;
    $("replay-label").title = `showing recorded session ${r.session}, not the live twin`;
    $("replay-play").textContent = r.playing ? "Pause" : "Play";
    $("replay-clock").textContent = `${fmtS(r.position_s)} / ${fmtS(r.duration_s)} s`;
    const timeline = $("replay-time");
    timeline.max = String(r.duration_s);
    if (!scrubbing) timeline.value = String(r.position_s);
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
      post("/api/replay/seek", { time_s: Number(timeline.value) });
    }
  });
  timeline.addEventListener("change", () => {
    scrubbing = false;
    post("/api/replay/seek", { time_s: Number(timeline.value) });
  });

  // ---- stream ----------------------------------------------------------------------

  function connect() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const socket = new WebSocket(`${scheme}://${location.host}/api/stream`);
    socket.onopen = () => {
      state.connected = true;
      showLink();
    };
    socket.onmessage = (event) => {
      const s = JSON.parse(event.data);
      state.latest = s;
      state.lastMessageAt = performance.now();
      state.messages += 1;
      state.moduleCounts[s.module] = (state.moduleCounts[s.module] || 0) + 1;
      showState(s);
      if (s.replay) onReplayState(s);
      else onLiveState(s);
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
    estop.delivered = new Date().toLocaleTimeString();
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

  function listenInScene() {
    try {
      const win = $("scene").contentWindow;
      const doc = win && win.document;
      if (!doc || doc.URL === "about:blank" || doc[SCENE_KEYS]) return;
      doc[SCENE_KEYS] = true;
      listenForKeys(win);
      state.sceneKeys += 1;
    } catch (err) {
      console.warn("keyboard master unavailable inside the scene frame", err);
    }
  }

  $("scene").addEventListener("load", listenInScene);
  listenInScene();
  setInterval(listenInScene, 500);

  // ---- start -----------------------------------------------------------------------

  fetch("/api/info").then((r) => r.json()).then((info) => {
    $("scenario").textContent = `· ${info.scenario}`;
    $("chip-rate").title = `control loop rate; period ${(info.period_s * 1000).toFixed(0)} ms`;
  }).catch(() => {});
  checkToken();
  buildCharts();
  connect();
})();
