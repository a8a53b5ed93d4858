"use strict";
// The operator page: one EventSource for the live status, fetch() for the commands.
const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const TIMELINE_S = 300;  // the longest span the timeline shows
const TIMELINE_MIN_S = 60;  // the shortest: a young history is drawn over one minute
const PALETTE = ["#2563eb", "#db2777", "#ea580c", "#7c3aed", "#0891b2", "#65a30d", "#ca8a04", "#4b5563"];
const STATE_COLOURS = {
  EXECUTE: "#059669", IDLE: "#9ca3af", STOPPED: "#6b7280", HELD: "#d97706", HOLDING: "#f59e0b",
  UNHOLDING: "#fbbf24", SUSPENDED: "#b45309", SUSPENDING: "#f59e0b", UNSUSPENDING: "#fbbf24",
  STARTING: "#3b82f6", RESETTING: "#60a5fa", STOPPING: "#1d4ed8", CLEARING: "#93c5fd",
  ABORTING: "#ef4444", ABORTED: "#b91c1c",
};
const EXECUTE_SUBSTATES = ["WAIT", "APPROACH", "PROCESS", "NEXT"];
let layout = null;
let user = null;
const classColour = {};
window.hmi = { updates: 0, last: null, firstUpdateMs: null };

function packmlOf(sub) { return EXECUTE_SUBSTATES.includes(sub) ? "EXECUTE" : sub; }
function colourOfClass(name) {
  if (!(name in classColour)) {
    const fixed = layout && layout.class_colours ? layout.class_colours[name] : null;
    classColour[name] = fixed || PALETTE[Object.keys(classColour).length % PALETTE.length];
  }
  return classColour[name];
}
function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function text(parent, x, y, s, attrs) {
  const t = el("text", Object.assign({ x, y, "font-size": 12, fill: "#374151" }, attrs || {}), parent);
  t.textContent = s;
  return t;
}
// Legends are built with the DOM (the page's CSP allows no inline style attributes).
function swatch(colour, border) {
  const sw = document.createElement("span");
  sw.className = "sw";
  sw.style.background = colour;
  if (border) sw.style.border = `2px solid ${border}`;
  return sw;
}
function setLegend(id, items) {
  const key = JSON.stringify(items);
  const box = $(id);
  if (box.dataset.key === key) return;
  box.dataset.key = key;
  box.replaceChildren(...items.map(([colour, border, label]) => {
    const item = document.createElement("span");
    if (colour) item.appendChild(swatch(colour, border));
    item.appendChild(document.createTextNode(label));
    return item;
  }));
}
function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits); }
function setText(id, s) { const e = $(id); if (e.textContent !== String(s)) e.textContent = s; }

// -- the belt ---------------------------------------------------------------------------
let beltScale = null;
function beltGeometry() {
  const x0 = -150, x1 = Math.max(layout.diverter_x_mm || 0, layout.window_end_x_mm) + 150;
  const w = layout.belt_width_mm, top = 26, bottom = 22, px = 1200;
  const k = px / (x1 - x0);
  const h = top + w * k + bottom;
  return { x0, x1, w, top, k, h, X: (x) => (x - x0) * k, Y: (y) => top + (w / 2 - y) * k };
}
function drawBeltStatic() {
  const g = beltGeometry();
  beltScale = g;
  const svg = $("belt");
  svg.setAttribute("viewBox", `0 0 1200 ${g.h}`);
  svg.innerHTML = "";
  el("rect", { x: 0, y: g.top, width: 1200, height: g.w * g.k, fill: "#e5e7eb" }, svg);
  // each station's working window and its tool's reach (x and y axes); barrier, cameras, diverter
  stationsOf(layout).forEach((s, i) => {
    const rx = s.reach_mm.x, ry = s.reach_mm.y;
    if (rx && ry) {
      el("rect", { x: g.X(rx[0]), y: g.Y(ry[1]), width: (rx[1] - rx[0]) * g.k, height: (ry[1] - ry[0]) * g.k,
        fill: "none", stroke: "#6b7280", "stroke-dasharray": "2 4", class: "reach", "data-station": i }, svg);
    }
    el("rect", { x: g.X(s.window_start_x_mm), y: g.top, width: (s.window_end_x_mm - s.window_start_x_mm) * g.k,
      height: g.w * g.k, fill: "#bfdbfe", opacity: 0.45, stroke: "#3b82f6", class: "window", "data-station": i }, svg);
    text(svg, g.X(s.window_start_x_mm) + 4, g.top - 8, `working window, tool ${i + 1}`, { fill: "#1d4ed8" });
  });
  const mark = (x, colour, label, dash, before) => {
    el("line", { x1: g.X(x), x2: g.X(x), y1: g.top - 4, y2: g.top + g.w * g.k + 4, stroke: colour, "stroke-width": 2,
      "stroke-dasharray": dash || "" }, svg);
    text(svg, g.X(x) + (before ? -3 : 3), g.top - 8, label, { fill: colour, "text-anchor": before ? "end" : "start" });
  };
  const barrierFirst = layout.barrier_x_mm <= layout.camera_x_mm;
  mark(layout.barrier_x_mm, "#b91c1c", "light barrier", "6 3", barrierFirst);
  mark(layout.camera_x_mm, "#7c3aed", "cameras", "2 2", !barrierFirst);
  if (layout.diverter_x_mm) mark(layout.diverter_x_mm, "#b45309", "diverter");
  for (let x = 0; x <= g.x1; x += 200) {
    el("line", { x1: g.X(x), x2: g.X(x), y1: g.top + g.w * g.k, y2: g.top + g.w * g.k + 5, stroke: "#6b7280" }, svg);
    text(svg, g.X(x) - 8, g.h - 5, String(x), { "font-size": 11, fill: "#6b7280" });
  }
  el("g", { id: "belt-objects" }, svg);
  el("g", { id: "belt-tools" }, svg);
}
function stationsOf(lay) {
  if (lay.stations && lay.stations.length) return lay.stations;
  return [{ window_start_x_mm: lay.window_start_x_mm, window_end_x_mm: lay.window_end_x_mm, reach_mm: {},
    tool_radius_mm: lay.tool_radius_mm }];
}
// Each station's tool where its drives report it (machine X, Y; Z as text), red while treating.
function drawTools(st) {
  const g = beltScale, layer = $("belt-tools");
  if (!g || !layer) return;
  const tools = st.stations || [];
  const lays = stationsOf(layout);
  while (layer.children.length > tools.length) layer.lastChild.remove();
  tools.forEach((t, i) => {
    let grp = layer.children[i];
    if (!grp) {
      grp = el("g", { class: "tool", "data-station": i }, layer);
      el("circle", { class: "tool-ring" }, grp);
      el("path", { class: "tool-cross" }, grp);
      const tx = el("text", { class: "tool-label", "font-size": 12 }, grp);
      tx.textContent = "";
      el("title", {}, grp);
    }
    const x = g.X(t.x_mm), y = g.Y(t.y_mm);
    const r = Math.max(7, ((lays[i] || lays[0]).tool_radius_mm || 3) * g.k);
    const treating = !!t.treating;
    grp.setAttribute("class", treating ? "tool treating" : "tool");
    grp.setAttribute("data-x", t.x_mm.toFixed(1));
    grp.setAttribute("data-y", t.y_mm.toFixed(1));
    const ring = grp.children[0], cross = grp.children[1], label = grp.children[2];
    ring.setAttribute("cx", x); ring.setAttribute("cy", y); ring.setAttribute("r", r);
    ring.setAttribute("fill", treating ? "#dc2626" : "#111827");
    ring.setAttribute("fill-opacity", treating ? 0.55 : 0.15);
    ring.setAttribute("stroke", treating ? "#dc2626" : "#111827");
    ring.setAttribute("stroke-width", 2.5);
    cross.setAttribute("d", `M${x - r - 5} ${y}H${x + r + 5}M${x} ${y - r - 5}V${y + r + 5}`);
    cross.setAttribute("stroke", treating ? "#dc2626" : "#111827");
    cross.setAttribute("stroke-width", 1.5);
    label.setAttribute("x", x + r + 6);
    label.setAttribute("y", y + r + 14);  // below: the objects' ids are above them
    label.setAttribute("fill", treating ? "#b91c1c" : "#111827");
    label.setAttribute("font-weight", 600);
    label.textContent = `tool ${i + 1}${treating ? " treating" : ""} · z ${t.z_mm.toFixed(0)} mm`;
    grp.children[3].textContent = `tool ${i + 1}: x ${t.x_mm.toFixed(1)}, y ${t.y_mm.toFixed(1)}, z ${t.z_mm.toFixed(1)} mm (machine frame)${treating ? ", treating" : ""}`;
  });
  setText("stations", tools.map((t, i) => `tool ${i + 1}: x ${t.x_mm.toFixed(1)}  y ${t.y_mm.toFixed(1)}  z ${t.z_mm.toFixed(1)} mm${t.treating ? "  (treating)" : ""}`).join("   ·   ") || "no tool position in the status");
}
function drawObjects(view, st) {
  const g = beltScale;
  const layer = $("belt-objects");
  if (!g || !layer) return;
  layer.innerHTML = "";
  for (const o of view.objects || []) {
    const L = o.length_mm || 70;
    const lead = o.x_mm;
    if (lead - L > g.x1 || lead < g.x0) continue;
    const ys = (o.defects || []).map((d) => d.y_mm);
    const yc = ys.length ? ys.reduce((a, b) => a + b, 0) / ys.length : 0;
    const active = st.current_object === o.id;
    const fill = o.status === "uninspected" ? "#fde68a" : o.flags.includes("diverted") ? "#fdba74" : "#d6b48a";
    el("ellipse", { cx: g.X(lead - L / 2), cy: g.Y(yc), rx: (L / 2) * g.k, ry: Math.min(L * 0.36, g.w / 2) * g.k,
      fill, stroke: active ? "#facc15" : "#78350f", "stroke-width": active ? 3 : 1, class: "object",
      "data-object": o.id }, layer);
    text(layer, g.X(lead - L / 2) - 6, g.Y(yc) - Math.min(L * 0.36, g.w / 2) * g.k - 3, `#${o.id}`, { "font-size": 11 });
    for (const d of o.defects || []) {
      const cx = g.X(lead + d.x_mm), cy = g.Y(d.y_mm), r = Math.max(5, (d.r_mm || 2) * g.k);
      const c = colourOfClass(d.class);
      const attrs = { cx, cy, r, fill: c, stroke: "#fff", "stroke-width": 1.5, class: `defect ${d.outcome}` };
      if (d.outcome === "treated") Object.assign(attrs, { "fill-opacity": 0.35, stroke: "#059669", "stroke-width": 2.5 });
      if (d.outcome === "ignored") Object.assign(attrs, { fill: "#9ca3af" });
      if (d.outcome === "missed") Object.assign(attrs, { stroke: "#dc2626", "stroke-width": 2.5 });
      if (d.outcome === "active") Object.assign(attrs, { stroke: "#facc15", "stroke-width": 3.5 });
      const circle = el("circle", attrs, layer);
      const title = el("title", {}, circle);
      title.textContent = `object ${o.id} defect ${d.id}: ${d.class}, ${d.treatment}, ${d.outcome}`;
      if (d.outcome === "missed") {
        el("path", { d: `M${cx - r} ${cy - r}L${cx + r} ${cy + r}M${cx - r} ${cy + r}L${cx + r} ${cy - r}`,
          stroke: "#dc2626", "stroke-width": 2 }, layer);
      }
    }
  }
}
function drawBeltLegend() {
  const items = Object.entries(classColour).map(([k, c]) => [c, null, k]);
  items.push(["#fff", "#facc15", "being treated"], ["#fff", "#059669", "removed"],
    ["#fff", "#dc2626", "missed (×)"], ["#9ca3af", null, "ignored by the recipe"],
    ["#d6b48a", null, "object"], ["#fde68a", null, "uninspected object"], ["#fdba74", null, "diverted object"],
    ["#111827", null, "tool (where its drives are)"], ["#dc2626", null, "tool treating"],
    [null, null, "dashed box: the tool's reach"]);
  setLegend("belt-legend", items);
}

// -- the timeline -------------------------------------------------------------------------
function drawTimeline(view) {
  const svg = $("timeline");
  svg.innerHTML = "";
  // one band per PackML state: the Execute substates (WAIT, APPROACH, ...) merge
  const tl = [];
  for (const e of view.timeline || []) {
    const state = packmlOf(e.state);
    if (tl.length && tl[tl.length - 1].state === state) continue;
    tl.push({ t_s: e.t_s, state, reason: e.reason, name: e.state });
  }
  const now = view.now_s, W = 1200;
  const span = Math.min(TIMELINE_S, Math.max(TIMELINE_MIN_S, tl.length ? now - tl[0].t_s : 0));
  const t0 = now - span, k = W / span;
  setText("timeline-span", span >= TIMELINE_S ? "last 5 minutes" : `last ${Math.ceil(span / 60)} min (the controller's history so far)`);
  const seen = new Set();
  for (let i = 0; i < tl.length; i++) {
    const a = Math.max(tl[i].t_s, t0), b = i + 1 < tl.length ? tl[i + 1].t_s : now;
    if (b < t0) continue;
    const state = tl[i].state;
    seen.add(state);
    const r = el("rect", { x: (a - t0) * k, y: 6, width: Math.max(1.5, (b - a) * k), height: 34,
      fill: STATE_COLOURS[state] || "#d1d5db", class: "segment", "data-state": state }, svg);
    el("title", {}, r).textContent = `${tl[i].name} from ${new Date(tl[i].t_s * 1000).toLocaleTimeString()}: ${tl[i].reason}`;
  }
  const step = span > 120 ? 60 : span > 60 ? 30 : 10;
  for (let dt = 0; dt <= span + 0.01; dt += step) {
    const x = W - dt * k;
    el("line", { x1: x, x2: x, y1: 40, y2: 46, stroke: "#6b7280" }, svg);
    const label = dt === 0 ? "now" : dt % 60 === 0 ? `-${dt / 60} min` : `-${dt} s`;
    const t = text(svg, Math.min(Math.max(x, 14), W - 14), 60, label, { "font-size": 11, "text-anchor": "middle" });
    t.setAttribute("fill", "#6b7280");
  }
  setLegend("timeline-legend", [...seen].map((s) => [STATE_COLOURS[s] || "#d1d5db", null, s]));
}

// -- the status ---------------------------------------------------------------------------
function show(st) {
  window.hmi.updates += 1;
  window.hmi.last = st;
  if (window.hmi.firstUpdateMs === null) window.hmi.firstUpdateMs = performance.now();
  if (!st.ok) {
    setText("link", "no status");
    $("link").classList.add("stale");
    setText("rate", st.error || "");
    return;
  }
  const age = st.snapshot_age_s || 0;
  setText("link", age > 1 ? `stale ${age.toFixed(1)} s` : "live");
  $("link").classList.toggle("stale", age > 1);
  const packml = (st.packml_state || "-").toUpperCase();
  setText("packml-state", packml);
  setText("substate", st.state === packml ? "" : `(${st.state})`);
  $("state-box").className = `state ${packml.toLowerCase()}`;
  setText("unit-mode", st.unit_mode || "-");
  setText("recipe", st.recipe || "-");
  setText("pending-recipe", st.pending_recipe ? `next: ${st.pending_recipe}` : "");
  const f = st.faults || {};
  $("fault-bar").hidden = !(f.active && f.active.length);
  setText("fault-bar", f.active && f.active.length ? `Fault ${f.code || ""}: ${f.active.join("; ")}` : "");
  const o = st.objects || {}, d = st.defects || {}, c = st.cycle || {}, v = st.view || {};
  setText("c-objects", o.triggered ?? "-");
  setText("c-in-flight", o.in_flight ?? "-");
  setText("c-uninspected", o.uninspected ?? "-");
  setText("c-treated", d.treated ?? "-");
  setText("c-missed", d.missed ?? "-");
  setText("c-ignored", d.ignored ?? "-");
  setText("c-diverted", v.diverted ?? "-");
  setText("c-left", v.left ?? "-");
  setText("c-shipped-untreated", v.shipped_untreated ?? "-");
  setText("c-shipped-uninspected", v.shipped_uninspected ?? "-");
  setText("c-belt", st.belt ? `${fmt(st.belt.v_mm_s, 0)} mm/s, ${fmt(st.belt.s_mm / 1000, 2)} m` : "-");
  setText("s-period", c.period_us ? `${c.period_us} µs` : "-");
  setText("s-lateness", `${fmt(c.lateness_mean_us, 0)} / ${fmt(c.lateness_p99_us, 0)} / ${fmt(c.lateness_max_us, 0)} µs`);
  setText("s-exec", `${fmt(c.exec_mean_us, 0)} / ${fmt(c.exec_max_us, 0)} µs`);
  setText("s-lost", c.lost ?? "-");
  setText("s-overruns", c.overruns ?? "-");
  setText("s-healthy", c.healthy ? "healthy" : "NOT healthy");
  $("s-healthy").classList.toggle("stale", !c.healthy);
  setText("s-records", st.records ? `${st.records.written} / ${st.records.dropped}` : "-");
  drawClasses(v.classes || {});
  const now = performance.now();
  if (layout) {
    drawObjects(v, st);
    drawTools(st);
    drawBeltLegend();
  }
  drawAlarms(st.alarms || {});
  lastInspection(st, v.last_inspection);
  if (v.timeline && now - lastTimelineMs > 500) {
    lastTimelineMs = now;
    drawTimeline(v);
  }
}
let lastTimelineMs = -1e9;
function drawClasses(classes) {
  const tbody = $("classes").tBodies[0];
  const key = JSON.stringify(classes);
  if (tbody.dataset.key === key) return;
  tbody.dataset.key = key;
  const rows = Object.entries(classes).map(([k, n]) => {
    const tr = document.createElement("tr");
    const name = document.createElement("td");
    name.append(swatch(colourOfClass(k)), k);
    tr.appendChild(name);
    for (const o of ["treated", "missed", "ignored"]) {
      const td = document.createElement("td");
      td.textContent = n[o];
      tr.appendChild(td);
    }
    return tr;
  });
  if (!rows.length) {
    const tr = document.createElement("tr");
    const td = document.createElement("td");
    td.colSpan = 4;
    td.className = "sub";
    td.textContent = "none yet";
    tr.appendChild(td);
    rows.push(tr);
  }
  tbody.replaceChildren(...rows);
}

// -- alarms ------------------------------------------------------------------------------
const ALARM_STATES = {
  unack_active: "active, unacknowledged", ack_active: "active, acknowledged",
  unack_cleared: "cleared, unacknowledged", normal: "normal",
};
// Rows are kept per alarm and updated in place: a button never moves or vanishes
// under the operator's pointer because another alarm's count went up.
function drawAlarms(alarms) {
  const shown = alarms.shown || [];
  setText("alarm-summary", shown.length
    ? `${alarms.active || 0} active, ${alarms.unacknowledged || 0} to acknowledge`
    : "none");
  $("alarms-panel").classList.toggle("alarming", (alarms.unacknowledged || 0) > 0);
  const tbody = $("alarms").tBodies[0];
  const keep = new Set(shown.map((a) => String(a.id)));
  for (const tr of [...tbody.rows]) if (!keep.has(tr.dataset.alarm || "")) tr.remove();
  let prev = null;
  for (const a of shown) {
    let tr = tbody.querySelector(`tr.alarm[data-alarm="${a.id}"]`);
    if (!tr) tr = alarmRow(a.id);
    const want = prev ? prev.nextSibling : tbody.firstChild;
    if (tr !== want) tbody.insertBefore(tr, want);
    prev = tr;
    const cls = `alarm ${a.state} ${a.severity}`;
    if (tr.className !== cls) tr.className = cls;
    tr.dataset.state = a.state;
    const texts = [String(a.id), a.code, a.severity, a.message, ALARM_STATES[a.state] || a.state,
      a.raised_at_s ? new Date(a.raised_at_s * 1000).toLocaleTimeString() : "-", String(a.count)];
    texts.forEach((t, i) => { if (tr.cells[i].textContent !== t) tr.cells[i].textContent = t; });
    tr.cells[2].className = `sev ${a.severity}`;
    tr.cells[7].firstChild.hidden = !!a.acknowledged;
  }
  if (!shown.length) {
    const tr = document.createElement("tr");
    const td = document.createElement("td");
    td.colSpan = 8;
    td.className = "sub";
    td.textContent = "no alarm";
    tr.appendChild(td);
    tbody.appendChild(tr);
  }
}
function alarmRow(id) {
  const tr = document.createElement("tr");
  tr.dataset.alarm = id;
  for (let i = 0; i < 8; i++) tr.appendChild(document.createElement("td"));
  tr.cells[4].className = "alarm-state";
  const b = document.createElement("button");
  b.type = "button";
  b.className = "ack";
  b.textContent = "Acknowledge";
  b.dataset.alarm = id;
  b.addEventListener("click", () => acknowledge(String(id)));
  tr.cells[7].appendChild(b);
  return tr;
}
async function acknowledge(which) {
  const label = which === "all" ? "acknowledge all" : `acknowledge ${which}`;
  message("alarm-message", true, `${label}: sent…`);
  const r = await post("/api/command", { cmd: "ack", alarm: which });
  if (r.httpStatus === 401) setUser(null);
  if (r.ok) {
    const ids = (r.acknowledged || []).map((a) => `${a.id} ${a.code}`).join(", ");
    message("alarm-message", true, `${label}: acknowledged ${ids}`);
  } else message("alarm-message", false, `${label}: ${r.error || "refused"}`);
}

// -- the last inspected object --------------------------------------------------------------
let inspectionShown = null, inspectionBusy = false, inspectionTried = 0;
function lastInspection(st, summary) {
  if (st.vision && st.vision !== "pipeline") {
    setText("inspection-title", `no camera images: the vision is "${st.vision}" (images come with the pipeline)`);
    return;
  }
  if (!summary) return;
  const now = performance.now();
  if (summary.object_id === inspectionShown || inspectionBusy || now - inspectionTried < 1000) return;
  inspectionBusy = true;
  inspectionTried = now;
  fetch("/api/last-inspection", { credentials: "same-origin" })
    .then((r) => r.json())
    .then(showInspection)
    .catch((e) => console.error(e))
    .finally(() => { inspectionBusy = false; });
}
function showInspection(r) {
  if (!r.ok) { setText("inspection-title", r.error || "no images"); return; }
  inspectionShown = r.object_id;
  window.hmi.inspection = { object_id: r.object_id, cameras: r.cameras.map((c) => ({ name: c.name, drawn: c.drawn })),
    defects: r.defects.length };
  const when = new Date(r.inspected_at_s * 1000).toLocaleTimeString();
  setText("inspection-title", `object #${r.object_id} (${r.recipe}), inspected ${when}, ${r.defects.length} defect${r.defects.length === 1 ? "" : "s"} to treat`);
  const box = $("inspection-images");
  box.replaceChildren(...r.cameras.map((c) => {
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.src = `data:image/jpeg;base64,${c.jpeg_b64}`;
    img.width = c.width;
    img.height = c.height;
    img.alt = `${c.name}: LED image of object ${r.object_id}`;
    img.dataset.drawn = c.drawn.length;
    img.className = "inspection";
    const cap = document.createElement("figcaption");
    cap.textContent = `camera ${c.camera} (${c.name}): ${c.drawn.length ? `defect${c.drawn.length === 1 ? "" : "s"} ${c.drawn.map((d) => `#${d}`).join(", ")}` : "no defect in view"}`;
    fig.append(img, cap);
    return fig;
  }));
  const ul = $("inspection-defects");
  ul.replaceChildren(...(r.defects.length ? r.defects : [null]).map((d) => {
    const li = document.createElement("li");
    if (!d) { li.textContent = "no defect found that the recipe treats; white: the object's outline"; return li; }
    classColour[d.class] = classColour[d.class] || d.colour;
    li.append(swatch(d.colour), `#${d.id} ${d.class}: ${d.treatment}, r ${d.radius_mm} mm, score ${d.score}`);
    return li;
  }));
}

let rateCount = 0;
const RENDER_MS = 80;  // the page redraws at 12.5 Hz at most, always the newest status
let pending = null, timer = null, lastRenderMs = -1e9;
function render() {
  timer = null;
  lastRenderMs = performance.now();
  const data = pending;
  pending = null;
  if (data) { try { show(JSON.parse(data)); } catch (e) { console.error(e); } }
}
setInterval(() => { setText("rate", `${rateCount} updates/s`); rateCount = 0; }, 1000);
function connect() {
  const es = new EventSource("/api/events");
  es.onmessage = (ev) => {
    rateCount += 1;
    window.hmi.received = (window.hmi.received || 0) + 1;
    pending = ev.data;
    if (!timer) timer = setTimeout(render, Math.max(0, RENDER_MS - (performance.now() - lastRenderMs)));
  };
  es.onerror = () => { setText("link", "reconnecting"); $("link").classList.add("stale"); };
}

// -- login and commands -------------------------------------------------------------------
function setUser(name) {
  user = name;
  $("login-form").hidden = !!name;
  $("logged-in").hidden = !name;
  setText("user-name", name ? `logged in: ${name}` : "");
  document.body.classList.toggle("readonly", !name);
  setText("write-note", name ? `as ${name}` : "log in to command");
}
async function post(path, body) {
  const r = await fetch(path, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body), credentials: "same-origin" });
  let data = {};
  try { data = await r.json(); } catch (e) { data = { ok: false, error: `HTTP ${r.status}` }; }
  data.httpStatus = r.status;
  return data;
}
function message(id, ok, s) {
  const m = $(id);
  m.className = `message ${ok ? "ok" : "error"}`;
  m.textContent = s;
}
async function command(body) {
  const label = body.cmd === "recipe_load" ? `recipe ${body.name}` : body.cmd === "mode" ? `mode ${body.mode}` : body.cmd;
  message("command-message", true, `${label}: sent…`);
  const r = await post("/api/command", body);
  if (r.httpStatus === 401) setUser(null);
  if (r.ok) message("command-message", true, `${label}: accepted${r.applies ? `, ${r.applies}` : ""}`);
  else message("command-message", false, `${label}: ${r.error || "refused"}`);
  return r;
}
function showRecipeErrors(r) {
  const ul = $("recipe-errors");
  ul.innerHTML = "";
  $("recipe-input").classList.toggle("invalid", !r.ok && !!r.fields);
  for (const f of r.fields || []) {
    const li = document.createElement("li");
    if (f.field) {
      const code = document.createElement("code");
      code.textContent = f.field;
      li.appendChild(code);
      li.appendChild(document.createTextNode(f.value ? ` = ${f.value}: ${f.rule}` : `: ${f.rule}`));
    } else li.textContent = f.text;
    li.title = f.text;
    ul.appendChild(li);
  }
}
function wire() {
  for (const b of document.querySelectorAll("button[data-cmd]")) {
    b.addEventListener("click", () => command({ cmd: b.dataset.cmd }));
  }
  $("mode-button").addEventListener("click", () => command({ cmd: "mode", mode: $("mode-select").value }));
  $("recipe-button").addEventListener("click", async () => {
    const name = $("recipe-input").value.trim();
    const r = await command({ cmd: "recipe_load", name });
    showRecipeErrors(r);
  });
  $("login-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const r = await post("/api/login", { user: $("login-user").value, password: $("login-password").value });
    $("login-password").value = "";
    if (r.ok) { setUser(r.user); message("login-message", true, ""); }
    else message("login-message", false, r.error || "login refused");
  });
  $("logout-button").addEventListener("click", async () => { await post("/api/logout", {}); setUser(null); });
  $("ack-all").addEventListener("click", () => acknowledge("all"));
}

async function init() {
  wire();
  setUser(null);
  const r = await fetch("/api/layout", { credentials: "same-origin" });
  layout = await r.json();
  setText("cell-name", layout.cell);
  document.title = `${layout.cell}: HMI`;
  setUser(layout.user || null);
  $("recipe-list").innerHTML = layout.recipes.map((n) => `<option value="${n}">`).join("");
  drawBeltStatic();
  connect();
}
init();
