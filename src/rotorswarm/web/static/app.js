// rotorswarm draw-and-fly page: draw a shape, fit it on the server, fly it, watch the swarm live.
// World frame: SI units, x right, y up (top view), z up (side view).
"use strict";

const MARKER = "rgb(230, 0, 122)"; // UAV markers: a colour used for nothing else (the browser tests look for it)
const TRAIL = "rgba(40, 90, 200, 0.35)";
const SHAPE = "rgb(0, 150, 70)";
const PROPOSED = "rgb(224, 138, 0)";
const TRAIL_S = 3.0; // seconds of trail

const rs = (window.rotorswarm = {
  info: null,
  shapes: {}, // the server's shape types by name (GET /api/shapes)
  state: null,
  view: {},
  fitted: null, // the server's fit of the last stroke
  stroke: [],
  mode: "draw",
  ws: null,
  trails: [],
  // The last 1200 frame and message times (ms) and draw durations, for the benchmark (bench_web.py).
  stats: { messages: 0, frames: 0, wsRate: 0, fps: 0, drawMs: [], frameT: [], msgT: [], reconnects: 0, connected: false },
});

const $ = (id) => document.getElementById(id);
const topView = $("top");
const sideView = $("side");

function say(text, kind) {
  const m = $("message");
  m.textContent = text;
  m.className = "message " + (kind || "");
}

// -- views: world ↔ pixels -------------------------------------------------------------------------
function makeViews() {
  const lo = rs.info.area.low;
  const hi = rs.info.area.high;
  const m = 24;
  const s = Math.min((topView.width - 2 * m) / (hi[0] - lo[0]), (topView.height - 2 * m) / (hi[1] - lo[1]));
  rs.view.top = { scale: s, ox: m - lo[0] * s, oy: topView.height - m + lo[1] * s };
  const zs = Math.min(s, (sideView.height - 2 * m) / (hi[2] - 0));
  rs.view.side = { scale: zs, ox: m - lo[0] * s, sx: s, oy: sideView.height - m };
}
const toTop = (x, y) => [rs.view.top.ox + x * rs.view.top.scale, rs.view.top.oy - y * rs.view.top.scale];
const fromTop = (px, py) => [(px - rs.view.top.ox) / rs.view.top.scale, (rs.view.top.oy - py) / rs.view.top.scale];
const toSide = (x, z) => [rs.view.side.ox + x * rs.view.side.sx, rs.view.side.oy - z * rs.view.side.scale];

// -- shapes: specs on the page --------------------------------------------------------------------------
// The fitted shape moved to the centre and size in the form: its spec, moved by the fields its type declares
// as points and lengths (as the server moves specs), and its outline (the server's, moved alike; z is kept).
function proposal() {
  if (!rs.fitted) return null;
  const kind = rs.shapes[rs.fitted.spec.type];
  const c = [parseFloat($("cx").value), parseFloat($("cy").value)];
  const k = parseFloat($("size").value) / rs.fitted.size_m;
  if (!kind || !isFinite(c[0]) || !isFinite(c[1]) || !(k > 0)) return null;
  const c0 = rs.fitted.spec_center;
  const move = (q) => [
    +(c[0] + k * (q[0] - c0[0])).toFixed(3), +(c[1] + k * (q[1] - c0[1])).toFixed(3), ...q.slice(2),
  ];
  const spec = JSON.parse(JSON.stringify(rs.fitted.spec));
  kind.points.forEach((key) => {
    spec[key] = typeof spec[key][0] === "number" ? move(spec[key]) : spec[key].map(move);
  });
  kind.lengths.forEach((key) => {
    if (spec[key] != null) spec[key] = Array.isArray(spec[key]) ? spec[key].map((v) => +(v * k).toFixed(3)) : +(spec[key] * k).toFixed(3);
  });
  return { spec, outline: rs.fitted.outline.map(move) };
}

// Refusals the page can tell before asking the server (the server checks everything again).
function precheck(prop, n) {
  if (!prop) return "draw a shape first";
  const lo = rs.info.area.low;
  const hi = rs.info.area.high;
  const alt = parseFloat($("alt").value);
  for (const q of prop.outline) {
    if (q[0] < lo[0] || q[0] > hi[0] || q[1] < lo[1] || q[1] > hi[1]) {
      return `the shape leaves the flight area (x ${lo[0]}…${hi[0]} m, y ${lo[1]}…${hi[1]} m)`;
    }
  }
  if (!(alt >= lo[2] && alt <= hi[2])) return `altitude must be within ${lo[2]}…${hi[2]} m`;
  if (rs.fitted && rs.fitted.holds != null) {
    const holds = Math.floor((rs.fitted.holds * parseFloat($("size").value)) / rs.fitted.size_m);
    if (n > holds) return `this shape holds about ${holds} UAVs at ${rs.info.min_separation_m} m separation, not ${n}`;
  }
  if (!(n >= 2 && n <= rs.info.max_uavs)) return `UAVs must be 2…${rs.info.max_uavs}`;
  return null;
}

async function api(path, body) {
  const r = await fetch(path, {
    method: body === undefined ? "GET" : "POST",
    headers: { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    let why = (data && data.detail) || r.statusText;
    if (Array.isArray(why)) why = why.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
    throw new Error(why);
  }
  return data;
}

// -- drawing and moving on the top view ---------------------------------------------------------------
function pointerWorld(ev) {
  const r = topView.getBoundingClientRect(); // border box: the drawing starts inside the border
  const px = ((ev.clientX - r.left - topView.clientLeft) * topView.width) / topView.clientWidth;
  const py = ((ev.clientY - r.top - topView.clientTop) * topView.height) / topView.clientHeight;
  return fromTop(px, py);
}

let dragging = false;
let lastMove = 0;
topView.addEventListener("pointerdown", (ev) => {
  topView.setPointerCapture(ev.pointerId);
  dragging = true;
  if (rs.mode === "draw") rs.stroke = [pointerWorld(ev)];
  else sendMove(pointerWorld(ev), null, true);
});
topView.addEventListener("pointermove", (ev) => {
  if (!dragging) return;
  const events = ev.getCoalescedEvents ? ev.getCoalescedEvents() : [ev];
  if (rs.mode === "draw") events.forEach((e) => rs.stroke.push(pointerWorld(e)));
  else sendMove(pointerWorld(ev), null, false);
});
topView.addEventListener("pointerup", async (ev) => {
  if (!dragging) return;
  dragging = false;
  if (rs.mode === "draw") await fitStroke();
  else sendMove(pointerWorld(ev), null, true);
});
topView.addEventListener("wheel", (ev) => {
  if (rs.mode !== "move") return;
  ev.preventDefault();
  const s = Math.min(2, Math.max(0.5, parseFloat($("scale").value) * (ev.deltaY < 0 ? 1.05 : 1 / 1.05)));
  $("scale").value = s;
  sendMove(null, s, true);
}, { passive: false });
$("scale").addEventListener("input", () => sendMove(null, parseFloat($("scale").value), false));
$("scale").addEventListener("change", () => sendMove(null, parseFloat($("scale").value), true));

async function sendMove(center, scale, force) {
  const now = performance.now();
  if (!force && now - lastMove < 100) return; // at most 10 requests a second while dragging
  lastMove = now;
  const body = {};
  if (center) body.center = center.map((v) => +v.toFixed(3));
  if (scale != null) body.scale = scale;
  try {
    const r = await api("/api/move", body);
    say(r.message, "ok");
  } catch (e) {
    say("move refused: " + e.message, "error");
  }
}

async function fitStroke() {
  const stroke = rs.stroke.map((q) => [+q[0].toFixed(4), +q[1].toFixed(4)]);
  try {
    const f = await api("/api/fit", { stroke });
    rs.fitted = f;
    $("cx").value = f.center[0].toFixed(2);
    $("cy").value = f.center[1].toFixed(2);
    $("size").value = f.size_m.toFixed(2);
    $("fit").textContent = `${f.kind}: centre (${f.center[0].toFixed(2)}, ${f.center[1].toFixed(2)}) m, ` +
      `size ${f.size_m.toFixed(2)} m, holds ${f.holds} UAVs at ${rs.info.min_separation_m} m`;
    say(`fitted a ${f.kind}: set its centre, size, altitude and UAVs, then Start or Apply shape`, "ok");
  } catch (e) {
    rs.fitted = null;
    $("fit").textContent = "no shape: " + e.message;
    say("stroke refused: " + e.message, "error");
  }
}

function setMode(mode) {
  rs.mode = mode;
  $("mode-draw").classList.toggle("active", mode === "draw");
  $("mode-move").classList.toggle("active", mode === "move");
  topView.classList.toggle("moving", mode === "move");
  $("mode-hint").textContent = mode === "draw" ? "draw a closed shape" : "drag the centre · wheel or slider: size";
}
$("mode-draw").onclick = () => setMode("draw");
$("mode-move").onclick = () => setMode("move");

async function fly(path) {
  const prop = proposal();
  const n = parseInt($("n").value, 10);
  const why = precheck(prop, n);
  if (why) { say("refused: " + why, "error"); return; }
  const body = { shape: prop.spec, altitude: parseFloat($("alt").value) };
  if (path === "/api/start") body.n = n;
  try {
    const r = await api(path, body);
    rs.trails = [];
    $("scale").value = 1;
    say(r.message, "ok");
  } catch (e) {
    say("refused: " + e.message, "error");
  }
}
$("start").onclick = () => fly("/api/start");
$("apply").onclick = () => fly("/api/shape");
$("stop").onclick = async () => {
  try { say((await api("/api/stop", {})).message, "ok"); } catch (e) { say(e.message, "error"); }
};

// -- live state over a WebSocket that reconnects by itself ---------------------------------------------
let backoff = 250;
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  rs.ws = ws;
  ws.onopen = () => {
    backoff = 250;
    rs.stats.connected = true;
    $("conn").textContent = "live";
    $("conn").className = "conn up";
  };
  ws.onmessage = (ev) => {
    const s = JSON.parse(ev.data);
    rs.stats.messages++;
    keepLast(rs.stats.msgT, performance.now());
    if (!rs.state || s.shape_version !== rs.state.shape_version || s.n !== rs.state.n) rs.trails = [];
    rs.state = s;
    const keep = Math.round(TRAIL_S * rs.info.ws_hz);
    s.positions.forEach((p, i) => {
      const tr = rs.trails[i] || (rs.trails[i] = []);
      tr.push(p);
      if (tr.length > keep) tr.shift();
    });
  };
  ws.onclose = () => {
    rs.stats.connected = false;
    rs.stats.reconnects++;
    $("conn").textContent = "disconnected: reconnecting…";
    $("conn").className = "conn down";
    setTimeout(connect, backoff);
    backoff = Math.min(2000, backoff * 2);
  };
  ws.onerror = () => ws.close();
}

function keepLast(list, v) {
  list.push(v);
  if (list.length > 1200) list.shift();
}

// -- rendering -----------------------------------------------------------------------------------------
function polyline(ctx, pts, map, close) {
  if (!pts || pts.length < 2) return;
  ctx.beginPath();
  pts.forEach((q, k) => {
    const [px, py] = map(q);
    if (k === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
  });
  if (close) ctx.closePath();
  ctx.stroke();
}

function frame(ctx, canvas, xr, yr, map, stepx, stepy) {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.strokeStyle = "#e6e8ec";
  ctx.lineWidth = 1;
  for (let x = Math.ceil(xr[0]); x <= xr[1]; x += stepx) polyline(ctx, [[x, yr[0]], [x, yr[1]]], map);
  for (let y = Math.ceil(yr[0]); y <= yr[1]; y += stepy) polyline(ctx, [[xr[0], y], [xr[1], y]], map);
  ctx.strokeStyle = "#99a";
  polyline(ctx, [[xr[0], yr[0]], [xr[1], yr[0]], [xr[1], yr[1]], [xr[0], yr[1]]], map, true);
}

function markers(ctx, pts, map, labels) {
  ctx.fillStyle = MARKER;
  pts.forEach((q) => {
    const [px, py] = map(q);
    ctx.beginPath();
    ctx.arc(px, py, 6, 0, 2 * Math.PI);
    ctx.fill();
  });
  if (!labels) return;
  ctx.fillStyle = "#333";
  ctx.font = "10px sans-serif";
  pts.forEach((q, i) => {
    const [px, py] = map(q);
    ctx.fillText(String(i), px + 8, py - 8);
  });
}

function draw() {
  const t0 = performance.now();
  const lo = rs.info.area.low;
  const hi = rs.info.area.high;
  const c = topView.getContext("2d");
  const mapTop = (q) => toTop(q[0], q[1]);
  frame(c, topView, [lo[0], hi[0]], [lo[1], hi[1]], mapTop, 1, 1);
  const s = sideView.getContext("2d");
  const mapSide = (q) => toSide(q[0], q[2]);
  frame(s, sideView, [lo[0], hi[0]], [0, hi[2]], (q) => toSide(q[0], q[1]), 1, 1);
  const st = rs.state;
  c.lineWidth = 2;
  s.lineWidth = 2;
  if (st && st.outline) {
    c.strokeStyle = SHAPE;
    s.strokeStyle = SHAPE;
    polyline(c, st.outline, mapTop, st.planar);
    polyline(s, st.outline, mapSide, st.planar);
  }
  const prop = proposal();
  if (prop) {
    c.setLineDash([6, 5]);
    c.strokeStyle = PROPOSED;
    polyline(c, prop.outline, mapTop, true);
    c.setLineDash([]);
  }
  if (dragging && rs.mode === "draw") {
    c.strokeStyle = "#333";
    polyline(c, rs.stroke, mapTop, false);
  }
  c.lineWidth = 1.5;
  s.lineWidth = 1.5;
  c.strokeStyle = TRAIL;
  s.strokeStyle = TRAIL;
  rs.trails.forEach((tr) => { polyline(c, tr, mapTop); polyline(s, tr, mapSide); });
  if (st) {
    markers(c, st.positions, mapTop, st.n <= 40);
    markers(s, st.positions, mapSide, false);
  }
  rs.stats.frames++;
  keepLast(rs.stats.frameT, t0);
  keepLast(rs.stats.drawMs, performance.now() - t0);
  requestAnimationFrame(draw);
}

// Rates over the last second, and the text panels (4 times a second: a 100-row table is not redrawn at 60 Hz).
let lastCount = { t: performance.now(), m: 0, f: 0 };
function panels() {
  const now = performance.now();
  const dt = (now - lastCount.t) / 1000;
  if (dt >= 1) {
    rs.stats.wsRate = (rs.stats.messages - lastCount.m) / dt;
    rs.stats.fps = (rs.stats.frames - lastCount.f) / dt;
    lastCount = { t: now, m: rs.stats.messages, f: rs.stats.frames };
  }
  $("stats").textContent = `${rs.stats.wsRate.toFixed(0)} updates/s · ${rs.stats.fps.toFixed(0)} fps`;
  const st = rs.state;
  if (!st) return;
  const fmt = (v, unit, k) => (v == null ? "–" : (v * (k || 1)).toFixed(unit === "%" ? 1 : 3) + " " + unit);
  $("m-t").textContent = `${st.t.toFixed(1)} s · ${st.running ? "flying" : "idle"} · ${st.n} UAVs`;
  $("m-shape").textContent = fmt(st.shape_error_m, "m");
  $("m-balance").textContent = fmt(st.balance_error, "%", 100);
  $("m-sep").textContent = fmt(st.min_separation_m, "m");
  $("m-conv").textContent = st.converged ? `yes (for ${st.converged_for_s.toFixed(1)} s)` : "no";
  const body = $("uavs").tBodies[0];
  while (body.rows.length > st.n) body.deleteRow(-1);
  st.positions.forEach((p, i) => {
    const row = body.rows[i] || body.insertRow();
    if (row.cells.length === 0) for (let k = 0; k < 5; k++) row.insertCell();
    row.cells[0].textContent = i;
    for (let k = 0; k < 3; k++) row.cells[k + 1].textContent = p[k].toFixed(2);
    row.cells[4].textContent = st.status[i] || "";
  });
}

(async function main() {
  rs.info = await api("/api/info");
  const types = (await api("/api/shapes")).types;
  types.forEach((kind) => { rs.shapes[kind.name] = kind; });
  $("types").textContent = "shapes: " + types.map((kind) => kind.name).join(", ");
  $("types").title = types.map((kind) => `${kind.name}: ${kind.description}`).join("\n");
  makeViews();
  $("n").max = rs.info.max_uavs;
  $("alt").min = rs.info.area.low[2];
  $("alt").max = rs.info.area.high[2];
  if (rs.info.backend === "swarm") say("driving a running swarm: draw a shape and Apply it", "ok");
  connect();
  setInterval(panels, 250);
  requestAnimationFrame(draw);
})();
