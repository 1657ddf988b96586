// The comparison page: two recorded sessions, or a session and the console's latest
// re-run of it, from GET /api/compare (or /api/compare/rerun). Both runs' metrics side by side and every trace
// overlaid (A solid, B dashed), each run with its own beta lines. The pair comes from
// the URL (?a=ID&b=ID or ?a=ID&rerun=1) or the two dropdowns. Read-only: no request
// here changes anything.
(() => {
  "use strict";

  const $ = (id) => document.getElementById(id);
  const RERUN = "rerun";
  const PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e"];
  const B_DASH = [7, 4];
  const state = { status: "idle", data: null, error: null };
  window.rcmCompare = state;

  // Each chart: its title, unit and, per channel, a column of the runs' traces. The
  // |tau| chart also draws each run's beta and beta + c.
  const CHARTS = [
    { el: "trace-force", title: "|τ| with each run's β and β + c", unit: "mN",
      channels: [{ key: "norm", label: "|τ|", width: 2, a: "#1d232b", b: "#8f3fe0" },
        { key: "beta", label: "β", width: 1.2, a: "#e6a014", b: "#e6a014" },
        { key: "betaC", label: "β + c", width: 1.2, a: "#d72828", b: "#d72828" }] },
    { el: "trace-abc", title: "τa, τb, τc (sensor frame)", unit: "mN",
      channels: ["a", "b", "c"].map((k, i) => ({ key: k, label: `τ${k}`, a: PALETTE[i] })) },
    { el: "trace-q", title: "joints q1…q5", unit: "mm",
      channels: [1, 2, 3, 4, 5].map((k) => ({ key: `q${k}`, label: `q${k}`,
        a: PALETTE[k - 1] })) },
    { el: "trace-theta", title: "RCM angles θ1, θ2", unit: "rad",
      channels: [{ key: "th1", label: "θ1", a: PALETTE[0] },
        { key: "th2", label: "θ2", a: PALETTE[1] }] },
  ];

  // The metrics table: label, where the value is in a run, digits.
  const ROWS = [
    ["strategy", (r) => r.strategy, null],
    ["β / c / l_r", (r) => r.params && [r.params.beta_mN, r.params.c_mN, r.params.l_r]
      .map((v) => (v == null ? "–" : +v.toFixed(3))).join(" / "), null],
    ["samples", (r) => r.metrics && r.metrics.steps, 0],
    ["duration (s)", (r) => r.duration_s, 2],
    ["mean |τ| (mN)", (r) => r.metrics && r.metrics.mean_force_mN, 1, "key"],
    ["peak |τ| (mN)", (r) => r.metrics && r.metrics.peak_force_mN, 1, "key"],
    ["force reduction (%)", (r) => r.relative && r.relative.force_reduction_pct, 1, "key"],
    ["θ1 range (rad)", (r) => r.metrics && r.metrics.theta1_range_rad, 4],
    ["θ2 range (rad)", (r) => r.metrics && r.metrics.theta2_range_rad, 4],
    ["angle range (% of ref.)", (r) => r.relative && r.relative.angle_range_pct, 1, "key"],
    ["recovery to β + c (s)", (r) => r.metrics && r.metrics.recovery_s, 2, "key"],
    ["peak |τ| after rotation (mN)", (r) => r.metrics && r.metrics.peak_force_after_mN, 1],
    ["mean RCM error (mm)", (r) => r.metrics && r.metrics.mean_rcm_error_mm, 3],
    ["learning steps", (r) => r.metrics && r.metrics.learning_steps, 0],
  ];

  let charts = [];

  function showStatus(text, error) {
    $("status").textContent = text;
    $("status").classList.toggle("error", Boolean(error));
  }

  async function getJson(path) {
    const response = await fetch(path, { headers: { Accept: "application/json" } });
    const body = await response.json().catch(() => ({}));
    if (!response.ok) {
      const detail = typeof body.detail === "string" ? body.detail : response.statusText;
      throw new Error(`${response.status}: ${detail}`);
    }
    return body;
  }

  function option(value, text) {
    const el = document.createElement("option");
    el.value = value;
    el.textContent = text;
    return el;
  }

  async function fillPickers(params) {
    const listed = await getJson("/api/sessions");
    const sessions = listed.sessions.filter((s) => s.status === "ok");
    const label = (s) => `${s.id} · ${(s.duration_s || 0).toFixed(1)} s · ${s.strategy}`;
    $("pick-a").replaceChildren(...sessions.map((s) => option(s.id, label(s))));
    $("pick-b").replaceChildren(option(RERUN, "re-run of A (latest re-simulation)"),
      ...sessions.map((s) => option(s.id, label(s))));
    if (params.a) $("pick-a").value = params.a;
    const other = sessions.find((s) => s.id !== $("pick-a").value);
    if (params.rerun) $("pick-b").value = RERUN;
    else if (params.b) $("pick-b").value = params.b;
    else if (other) $("pick-b").value = other.id;
  }

  function fmt(value, digits) {
    if (value == null || value === "") return "–";
    if (digits == null || typeof value !== "number") return String(value);
    return value.toFixed(digits);
  }

  function showMetrics(data) {
    const [a, b] = data.runs;
    const ref = data.runs[data.reference];
    $("head-a").textContent = "A" + (data.reference === 0 ? " (ref.)" : "");
    $("head-b").textContent = "B" + (data.reference === 1 ? " (ref.)" : "");
    $("runs").replaceChildren(...data.runs.map((run, k) => {
      const row = document.createElement("div");
      row.className = "run";
      row.dataset.run = k ? "b" : "a";
      row.innerHTML = `<span class="swatch ${k ? "b" : ""}"></span><b>${k ? "B" : "A"}</b>`;
      row.append(` ${run.title}` + (run.identical ? " (reproduces A exactly)" : ""));
      return row;
    }));
    $("metrics").tBodies[0].replaceChildren(...ROWS.map(([label, value, digits, cls]) => {
      const tr = document.createElement("tr");
      tr.dataset.metric = label;
      if (cls) tr.className = cls;
      const cells = [label, ...[a, b].map((run, k) =>
        (k === data.reference && label.includes("%") ? "ref." : fmt(value(run), digits)))];
      for (const [k, text] of cells.entries()) {
        const td = document.createElement("td");
        td.textContent = text;
        if (k === 0) td.className = "label";
        tr.append(td);
      }
      return tr;
    }));
    const notes = data.runs.map((r, k) => r.metrics && r.metrics.recovery_note
      ? `${k ? "B" : "A"}: ${r.metrics.recovery_note}.` : "").filter(Boolean);
    $("note").textContent = `Force reduction and angle range are against ${
      data.reference ? "B" : "A"} (${ref.strategy}): the fixed strategy's run when ` +
      "one of the two is fixed, as in the paper. Time: since each run's first sample. " +
      `Traces: ${a.traces.points} of ${a.traces.samples} and ${b.traces.points} of ${
        b.traces.samples} samples (each bucket's lowest and highest |τ| kept). ` +
      notes.join(" ");
  }

  // Time since the run's first sample, made non-decreasing across a recorded reset.
  function runTime(t) {
    const out = new Array(t.length);
    let offset = 0;
    for (let i = 0; i < t.length; i++) {
      if (i > 0 && t[i] + offset < out[i - 1]) offset = out[i - 1] - t[i];
      out[i] = t[i] + offset - t[0];
    }
    return out;
  }

  function chartSize(el) {
    return { width: Math.max(240, el.clientWidth), height: Math.max(120, el.clientHeight - 70) };
  }

  function showCharts(data) {
    for (const chart of charts) chart.destroy();
    charts = [];
    const [a, b] = data.runs;
    for (const spec of CHARTS) {
      const el = $(spec.el);
      el.replaceChildren();
      const tables = [a, b].map((run) => [runTime(run.traces.columns.t),
        ...spec.channels.map((c) => run.traces.columns[c.key])]);
      const aligned = uPlot.join(tables);
      const series = [{ label: "t (s)", value: (u, v) => (v == null ? "–" : v.toFixed(2)) }];
      for (const [k, run] of ["A", "B"].entries()) {
        for (const c of spec.channels) {
          series.push({ label: `${c.label} ${run}`, stroke: k ? (c.b || c.a) : c.a,
            width: c.width || 1.5, dash: k ? B_DASH : undefined, spanGaps: true,
            value: (u, v) => (v == null ? "–" : v.toFixed(2)) });
        }
      }
      const size = chartSize(el);
      charts.push(new uPlot({
        title: spec.title, width: size.width, height: size.height,
        scales: { x: { time: false } },
        // B's markers dashed, as its lines are.
        legend: { live: false, markers: { width: 2,
          dash: (u, i) => (u.series[i].dash ? "dashed" : "solid") } },
        cursor: { drag: { x: true, y: false } },
        axes: [
          { label: "time since the run's start (s)", labelSize: 14, size: 30,
            font: "11px system-ui", labelFont: "11px system-ui" },
          { label: spec.unit, labelSize: 14, size: 52, font: "11px system-ui",
            labelFont: "11px system-ui" },
        ],
        series,
      }, aligned, el));
    }
  }

  function query() {
    const params = new URLSearchParams(window.location.search);
    return { a: params.get("a"), b: params.get("b"),
      rerun: ["1", "true"].includes(params.get("rerun") || "") };
  }

  async function compare(params) {
    if (!params.a || !(params.b || params.rerun)) {
      showStatus("choose session A and B (or A's re-run), then Compare");
      return;
    }
    const search = new URLSearchParams({ a: params.a });
    if (params.rerun) search.set("rerun", "1");
    else search.set("b", params.b);
    history.replaceState(null, "", `/compare?${search}`);
    state.status = "loading";
    showStatus("reading both runs…");
    try {
      const data = await getJson(params.rerun
        ? `/api/compare/rerun?${new URLSearchParams({ a: params.a })}`
        : `/api/compare?${search}`);
      state.data = data;
      showMetrics(data);
      showCharts(data);
      state.status = "shown";
      showStatus("");
    } catch (err) {
      state.status = "error";
      state.error = err.message;
      showStatus(err.message, true);
    }
  }

  $("pick").addEventListener("submit", (event) => {
    event.preventDefault();
    const b = $("pick-b").value;
    compare({ a: $("pick-a").value, b: b === RERUN ? null : b, rerun: b === RERUN });
  });

  window.addEventListener("resize", () => {
    for (const chart of charts) chart.setSize(chartSize(chart.root.parentElement));
  });

  (async () => {
    const params = query();
    try {
      await fillPickers(params);
    } catch (err) {
      showStatus(`the sessions could not be listed: ${err.message}`, true);
      return;
    }
    await compare(params);
  })();
})();
