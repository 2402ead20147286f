// Navi-Robot live view. Plain script, no library: the host sends the arm
// as points (mm, base frame, z up) computed from the kinematic model; this
// page projects them with its own orbit camera onto a 2D canvas, shows the
// joints and plots the angles. Commands are POSTs to /api/*.
"use strict";

const params = new URLSearchParams(location.search);
const token = params.get("token");
const FAULT_WORDS = {
  None: "none",
  EncoderError: "encoder error or no answer",
  EncoderJump: "encoder angle jumped",
  FollowingError: "following error (missed steps, stall or collision)",
  PositionTolerance: "missed the target position",
  BrakeTimeout: "brake or clutch too slow to reach its current",
  BrakeOverCurrent: "brake or clutch over-current",
  BrakeZeroCurrent: "brake or clutch open circuit",
  Watchdog: "watchdog: no bus traffic from the master",
  Estop: "E-stopped",
  LimitExceeded: "outside its angle limits",
  ConfigInvalid: "stored configuration invalid (defaults loaded)",
  Internal: "internal firmware error",
  HoldError: "drifted from its held position",
  WrongDirection: "moved against the step direction (wiring?)",
  EncoderStuck: "encoder line stuck",
  ClutchTimeout: "clutch too slow to reach its current",
  ClutchOverCurrent: "clutch over-current",
  ClutchZeroCurrent: "clutch open circuit",
  StepLate: "step timing late",
  BrakeSenseFault: "brake current sense implausible",
  ClutchSenseFault: "clutch current sense implausible",
};
const JOINT_COLOURS = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf"];
const LINK_STYLE = {
  base: ["#555b66", 10], fourbar: ["#8c6d31", 6], link: ["#2b5d9c", 9],
  tool: ["#444", 5], needle: ["#c00070", 2],
};
const PLOT_SECONDS = 10;

// What tests read (window.naviView): counts and the latest data.
const view = { scenes: 0, statuses: 0, scene: null, status: null, lastError: null };
window.naviView = view;

// ---- camera ---------------------------------------------------------------
const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const DEFAULT_CAM = { yaw: -0.9, pitch: 0.35, dist: 3300, target: [550, 0, 750] };
let cam = { ...DEFAULT_CAM };

function project(p) {
  const [tx, ty, tz] = cam.target;
  const x = p[0] - tx, y = p[1] - ty, z = p[2] - tz;
  const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
  const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
  // Yaw about the world z axis, then pitch about the camera's x axis.
  const xr = cy * x - sy * y;
  const yr = sy * x + cy * y;
  const depth = cam.dist + (yr * cp + z * sp);
  const up = z * cp - yr * sp;
  if (depth < 50) return null;
  const f = canvas.height * 1.4;
  return [canvas.width / 2 + (f * xr) / depth, canvas.height / 2 - (f * up) / depth, depth];
}

function line(a, b, colour, width) {
  const pa = project(a), pb = project(b);
  if (!pa || !pb) return;
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  ctx.beginPath();
  ctx.moveTo(pa[0], pa[1]);
  ctx.lineTo(pb[0], pb[1]);
  ctx.stroke();
}

function draw() {
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.lineCap = "round";
  // Floor grid, 250 mm.
  for (let v = -1500; v <= 1500; v += 250) {
    line([v, -1500, 0], [v, 1500, 0], "#e3e6eb", 1);
    line([-1500, v, 0], [1500, v, 0], "#e3e6eb", 1);
  }
  line([0, 0, 0], [400, 0, 0], "#e04040", 2);
  line([0, 0, 0], [0, 400, 0], "#40a040", 2);
  line([0, 0, 0], [0, 0, 400], "#4060e0", 2);
  const s = view.scene;
  if (!s) {
    ctx.fillStyle = "#667";
    ctx.font = "16px sans-serif";
    ctx.fillText("waiting for the arm…", 20, 30);
    return;
  }
  const pts = s.points.map((p) => p.p_mm);
  // Far links first so near ones cover them.
  const links = s.links.slice().sort((l, m) => depthOf(pts, m) - depthOf(pts, l));
  for (const [i, j, kind] of links) {
    const [colour, width] = LINK_STYLE[kind] || ["#000", 3];
    line(pts[i], pts[j], colour, width * (4000 / cam.dist));
  }
  // Joint axes and markers.
  const jointNames = ["O1", "J2", "J3", "J4", "J5", "J6"];
  jointNames.forEach((name, k) => {
    const p = s.points.find((q) => q.name === name);
    const axis = s.axes[k];
    if (!p || !axis) return;
    const a = p.p_mm.map((c, n) => c - 90 * axis[n]);
    const b = p.p_mm.map((c, n) => c + 90 * axis[n]);
    line(a, b, JOINT_COLOURS[k], 4);
    const pp = project(p.p_mm);
    if (!pp) return;
    ctx.fillStyle = JOINT_COLOURS[k];
    ctx.beginPath();
    ctx.arc(pp[0], pp[1], 7, 0, 2 * Math.PI);
    ctx.fill();
    ctx.fillStyle = "#1d2330";
    ctx.font = "bold 13px sans-serif";
    // q5 and q6 share an origin: put q6's label below.
    ctx.fillText("q" + (k + 1), pp[0] + 9, k === 5 ? pp[1] + 20 : pp[1] - 9);
  });
  const tip = s.points.find((q) => q.name === "needle");
  const tool = s.points.find((q) => q.name === "tool");
  const tp = tip && project(tip.p_mm), op = tool && project(tool.p_mm);
  if (tp && op) {
    // The label sits beside the needle's middle, off the line.
    const dx = tp[0] - op[0], dy = tp[1] - op[1], n = Math.hypot(dx, dy) || 1;
    const nx = -dy / n, ny = dx / n, side = ny > 0 ? -1 : 1;
    ctx.fillStyle = "#c00070";
    ctx.textAlign = "center";
    ctx.fillText("needle axis", (tp[0] + op[0]) / 2 + side * nx * 14, (tp[1] + op[1]) / 2 + side * ny * 14 + 4);
    ctx.textAlign = "left";
  }
}

function depthOf(pts, l) {
  const a = project(pts[l[0]]), b = project(pts[l[1]]);
  return a && b ? (a[2] + b[2]) / 2 : 0;
}

let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
window.addEventListener("mouseup", () => { drag = null; });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  cam.yaw += (e.clientX - drag[0]) * 0.01;
  cam.pitch = Math.max(-1.5, Math.min(1.5, cam.pitch + (e.clientY - drag[1]) * 0.01));
  drag = [e.clientX, e.clientY];
  draw();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  cam.dist = Math.max(1200, Math.min(20000, cam.dist * Math.exp(e.deltaY * 0.001)));
  draw();
}, { passive: false });
canvas.addEventListener("dblclick", () => { cam = { ...DEFAULT_CAM }; draw(); });

// ---- joint panel ----------------------------------------------------------
const tbody = document.querySelector("#joints tbody");
const message = document.getElementById("message");

function say(text, isError) {
  message.textContent = text;
  message.className = "message" + (isError ? " err" : "");
}

function deg(rad) { return (rad * 180 / Math.PI).toFixed(2) + "°"; }

function renderStatus(st) {
  tbody.textContent = "";
  for (const j of st.joints) {
    const tr = document.createElement("tr");
    tr.dataset.joint = j.joint;
    const faulted = j.fault && j.fault !== "None";
    if (faulted || j.mode === "faulted") tr.className = "faulted";
    const cells = [
      "q" + j.joint,
      j.angle_rad == null ? "—" : deg(j.angle_rad),
      j.answering ? (j.mode || "?") : "not answering",
      j.brake || "—",
      j.clutch || "—",
      j.fault ? (FAULT_WORDS[j.fault] || j.fault) : "—",
    ];
    cells.forEach((text, k) => {
      const td = document.createElement("td");
      td.textContent = text;
      if (k === 1) td.className = "num";
      if (k === 5) td.className = "fault";
      tr.appendChild(td);
    });
    const td = document.createElement("td");
    if (faulted) {
      const b = document.createElement("button");
      b.textContent = "Clear";
      b.addEventListener("click", () => command("clear_fault", { joint: j.joint }));
      td.appendChild(b);
    }
    tr.appendChild(td);
    tbody.appendChild(tr);
  }
  const list = document.getElementById("incidents");
  list.textContent = "";
  for (const text of st.events || []) {
    const li = document.createElement("li");
    li.textContent = text;
    list.appendChild(li);
  }
}

async function command(name, body) {
  const headers = { "Content-Type": "application/json" };
  if (token) headers["X-Navi-Token"] = token;
  try {
    const r = await fetch("/api/" + name, { method: "POST", headers, body: JSON.stringify(body || {}) });
    const v = await r.json();
    if (v.ok) say(name.replace("_", " ") + ": done", false);
    else { view.lastError = v.error; say(name.replace("_", " ") + " refused: " + v.error, true); }
    return v;
  } catch (e) {
    view.lastError = String(e);
    say(name + " failed: " + e, true);
    return { ok: false, error: String(e) };
  }
}
window.naviCommand = command;

document.getElementById("estop").addEventListener("click", () => command("estop"));
window.addEventListener("keydown", (e) => { if (e.key === "Escape") command("estop"); });
document.getElementById("clear-all").addEventListener("click", () => command("clear_fault", { joint: null }));
for (const b of document.querySelectorAll("button[data-mode]")) {
  b.addEventListener("click", () => command("mode", { mode: b.dataset.mode }));
}

// ---- plots ----------------------------------------------------------------
const plot = document.getElementById("plot");
const pctx = plot.getContext("2d");
const history = [];

function drawPlot() {
  const w = plot.width, h = plot.height, left = 44, right = 90;
  pctx.fillStyle = "#fff";
  pctx.fillRect(0, 0, w, h);
  pctx.font = "12px sans-serif";
  const yOf = (d) => h / 2 - (d / 180) * (h / 2 - 12);
  for (const d of [-180, -90, 0, 90, 180]) {
    pctx.strokeStyle = d === 0 ? "#aab" : "#e3e6eb";
    pctx.beginPath(); pctx.moveTo(left, yOf(d)); pctx.lineTo(w - right, yOf(d)); pctx.stroke();
    pctx.fillStyle = "#667";
    pctx.fillText(String(d), 4, yOf(d) + 4);
  }
  if (history.length < 2) return;
  const tEnd = history[history.length - 1].t;
  const xOf = (t) => left + (1 - (tEnd - t) / PLOT_SECONDS) * (w - left - right);
  const n = history[history.length - 1].q.length;
  for (let k = 0; k < n; k++) {
    pctx.strokeStyle = JOINT_COLOURS[k];
    pctx.lineWidth = 2;
    pctx.beginPath();
    history.forEach((s, i) => {
      const x = xOf(s.t), y = yOf(s.q[k] * 180 / Math.PI);
      if (i === 0) pctx.moveTo(x, y); else pctx.lineTo(x, y);
    });
    pctx.stroke();
    pctx.fillStyle = JOINT_COLOURS[k];
    pctx.fillText("q" + (k + 1) + " " + deg(history[history.length - 1].q[k]), w - right + 6, 16 + 16 * k);
  }
}

// ---- live data ------------------------------------------------------------
const linkBadge = document.getElementById("link");

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" +
    (token ? "?token=" + encodeURIComponent(token) : "");
  const ws = new WebSocket(url);
  ws.onmessage = (e) => {
    const m = JSON.parse(e.data);
    if (m.type === "hello") {
      linkBadge.textContent = "arm server: " + (m.server.emulated ? "emulated arm" : m.server.port);
      linkBadge.className = "link ok";
    } else if (m.type === "telemetry") {
      if (m.scene) { view.scene = m.scene; view.scenes += 1; draw(); }
      history.push({ t: m.master_time_us / 1e6, q: m.angles_rad });
      while (history.length && history[history.length - 1].t - history[0].t > PLOT_SECONDS) history.shift();
      drawPlot();
    } else if (m.type === "status") {
      view.status = m.status; view.statuses += 1; renderStatus(m.status);
    } else if (m.type === "link") {
      linkBadge.textContent = "no arm server: " + m.error;
      linkBadge.className = "link bad";
    }
  };
  ws.onclose = () => {
    linkBadge.textContent = "disconnected from navi web; reconnecting…";
    linkBadge.className = "link bad";
    setTimeout(connect, 1000);
  };
}

// For the browser test: how many canvas pixels differ from the background.
view.inkPixels = () => {
  const d = ctx.getImageData(0, 0, canvas.width, canvas.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4) if (d[i] < 200 || d[i + 1] < 200 || d[i + 2] < 200) n++;
  return n;
};

draw();
drawPlot();
connect();
