// The live view: applies the server-sent news of /events (launch/live/server.py) to the page. Everything is
// drawn on canvases, and only in an animation frame after something changed, so an open page costs the browser
// little: the curves at most once a second, the board once per animation step.
"use strict";

const MAX_DRAWN = 800; // points drawn per curve (the curve is thinned beyond that)
const CURVE_EVERY_MS = 1000;
const CELL_PX = 20; // the board's canvas pixels per grid cell (the page scales it)
const CAPTION_PX = 15; // the board's canvas pixels per caption line
const CAPTION_FONT = `${CAPTION_PX - 3}px ui-monospace, monospace`;
const BOARD_BACKGROUND = "#cfe8b8";
const COLORS = { corral: "#8b5a2b", road: "#999", city: "#f0c040", mine: "#333", target: "#2ca02c",
  shepherd: "#1f77b4", sheep: "#fff", vehicle: "#d62728" };
const state = { total: null, legend: {}, fps: 4, success: [], nodes: [], frames: [], frame: 0, timer: null,
  curveTimer: null, curveDrawn: 0, dirty: { board: false, curves: false }, pending: false };

function requestDraw(what) {
  state.dirty[what] = true;
  if (state.pending) return;
  state.pending = true;
  requestAnimationFrame(() => {
    state.pending = false;
    if (state.dirty.board) { state.dirty.board = false; drawFrame(state.frames[state.frame]); }
    if (state.dirty.curves) {
      state.dirty.curves = false;
      state.curveDrawn = Date.now();
      drawCurve("success-curve", state.success, 1.0, "#1f77b4");
      drawCurve("nodes-curve", state.nodes, 0, "#d62728");
    }
  });
}

function sizedContext(canvas, width, height) {
  // the canvas's bitmap follows its size on the page (sharp lines at any width)
  const ratio = window.devicePixelRatio || 1;
  const w = Math.round(width * ratio), h = Math.round(height * ratio);
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return ctx;
}

function drawCurve(id, values, yMax, color) {
  const canvas = document.getElementById(id);
  canvas.setAttribute("data-points", String(values.length));
  const width = canvas.clientWidth || 400, height = 160;
  const ctx = sizedContext(canvas, width, height);
  ctx.clearRect(0, 0, width, height);
  if (!values.length) return;
  let top = yMax;
  if (!top) { top = 1; for (const v of values) if (v > top) top = v; }
  const stride = Math.max(1, Math.ceil(values.length / MAX_DRAWN));
  const span = Math.max(1, values.length - 1);
  const x = (i) => (i / span) * width, y = (v) => height - (v / top) * (height - 10);
  ctx.strokeStyle = color;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.moveTo(x(0), y(values[0]));
  for (let i = stride; i < values.length; i += stride) ctx.lineTo(x(i), y(values[i]));
  ctx.lineTo(x(values.length - 1), y(values[values.length - 1]));
  ctx.stroke();
  ctx.fillStyle = "#666";
  ctx.font = "11px system-ui, sans-serif";
  ctx.textBaseline = "top";
  ctx.textAlign = "left";
  ctx.fillText(yMax ? yMax.toFixed(1) : String(Math.round(top)), 3, 2);
  ctx.textBaseline = "bottom";
  ctx.textAlign = "right";
  ctx.fillText(String(values.length), width - 3, height - 2);
}

function splitPicture(text) {
  const lines = text.split("\n");
  const width = lines[0].length;
  let n = 0;
  while (n < lines.length && lines[n].length === width && width > 0 && !lines[n].includes(" ")) n++;
  return { grid: lines.slice(0, n), caption: lines.slice(n).join("\n") };
}

function drawFrame(text) {
  // draws one text picture (env.text()) with its caption (the step counter, ...) under the grid, all on the
  // canvas (a changed text on the page would cost the browser a layout per frame); the canvas's data-drawn
  // counts what was drawn, per kind, and data-caption holds the caption (both set only when they change)
  const { grid, caption } = splitPicture(text);
  const canvas = document.getElementById("board");
  const notes = caption ? caption.split("\n") : [];
  const drawn = {};
  const ctx = canvas.getContext("2d");
  ctx.font = CAPTION_FONT;
  const gridWidth = (grid.length ? grid[0].length : 0) * CELL_PX, gridHeight = grid.length * CELL_PX;
  let width = Math.max(1, gridWidth);
  for (const line of notes) width = Math.max(width, Math.ceil(ctx.measureText(line).width) + 4);
  const height = gridHeight + (notes.length ? notes.length * CAPTION_PX + 4 : 0);
  if (canvas.width !== width || canvas.height !== height) { canvas.width = width; canvas.height = height; }
  ctx.clearRect(0, 0, width, height);
  ctx.fillStyle = BOARD_BACKGROUND;
  ctx.fillRect(0, 0, gridWidth, gridHeight);
  ctx.font = `bold ${Math.round(CELL_PX * 0.6)}px system-ui, sans-serif`;
  ctx.textAlign = "center";
  ctx.textBaseline = "middle";
  grid.forEach((row, y) => {
    [...row].forEach((ch, x) => {
      const entry = state.legend[ch];
      if (!entry) return;
      const [cls, kind] = entry;
      drawn[cls] = (drawn[cls] || 0) + 1;
      ctx.fillStyle = COLORS[cls] || "#ccc";
      if (kind === "cell") { ctx.fillRect(x * CELL_PX, y * CELL_PX, CELL_PX, CELL_PX); return; }
      ctx.beginPath();
      ctx.arc((x + 0.5) * CELL_PX, (y + 0.5) * CELL_PX, 0.42 * CELL_PX, 0, 2 * Math.PI);
      ctx.fill();
      if (cls === "sheep") { ctx.strokeStyle = "#555"; ctx.lineWidth = 1.5; ctx.stroke(); return; }
      ctx.fillStyle = "#fff";
      ctx.fillText(ch, (x + 0.5) * CELL_PX, (y + 0.53) * CELL_PX);
    });
  });
  ctx.fillStyle = "#222";
  ctx.font = CAPTION_FONT;
  ctx.textAlign = "left";
  ctx.textBaseline = "top";
  notes.forEach((line, i) => ctx.fillText(line, 2, gridHeight + 4 + i * CAPTION_PX));
  setData(canvas, "drawn", JSON.stringify(drawn));
  setData(canvas, "caption", caption);
}

function setData(node, key, value) {
  if (node.dataset[key] !== value) node.dataset[key] = value;
}

function showBoard(board) {
  state.frames = board.frames;
  state.frame = 0;
  document.getElementById("board-title").textContent =
    `board: seed ${board.seed} trial ${board.trial} (${board.outcome})`;
  if (state.timer) clearInterval(state.timer);
  requestDraw("board");
  state.timer = setInterval(() => {
    if (state.frame + 1 >= state.frames.length) { clearInterval(state.timer); state.timer = null; return; }
    state.frame += 1;
    requestDraw("board");
  }, 1000 / state.fps);
}

function showLegend() {
  const box = document.getElementById("legend");
  box.replaceChildren();
  const seen = new Set();
  for (const [cls, , label] of Object.values(state.legend)) {
    if (seen.has(label)) continue;
    seen.add(label);
    const span = document.createElement("span");
    const swatch = document.createElement("i");
    swatch.className = `swatch ${cls}`;
    swatch.style.background = COLORS[cls] || "#ccc";
    span.append(swatch, label);
    box.appendChild(span);
  }
}

function showHealth(health) {
  const body = document.querySelector("#health tbody");
  body.replaceChildren();
  for (const [name, p] of Object.entries(health)) {
    const tr = document.createElement("tr");
    tr.setAttribute("data-process", name);
    const cells = [name, p.alive ? "alive" : "gone", p.restarts ?? "-", p.invalid ?? "-"];
    cells.forEach((text, i) => {
      const td = document.createElement("td");
      td.textContent = String(text);
      if (i === 1) td.className = p.alive ? "alive" : "gone";
      tr.appendChild(td);
    });
    body.appendChild(tr);
  }
}

function configLines(config, prefix = "") {
  const lines = [];
  for (const [key, value] of Object.entries(config)) {
    if (value && typeof value === "object" && !Array.isArray(value) && Object.keys(value).length) {
      lines.push(...configLines(value, `${prefix}${key}.`));
    } else {
      lines.push(`${prefix}${key}: ${JSON.stringify(value)}`);
    }
  }
  return lines;
}

function scheduleCurves() {
  // at most one redraw of the curves per CURVE_EVERY_MS, however often rows come
  if (state.curveTimer) return;
  const wait = Math.max(0, state.curveDrawn + CURVE_EVERY_MS - Date.now());
  state.curveTimer = setTimeout(() => { state.curveTimer = null; requestDraw("curves"); }, wait);
}

function apply(news) {
  if (news.fps) state.fps = news.fps;
  if (news.config) {
    state.total = news.total;
    state.legend = news.legend || {};
    document.getElementById("domain").textContent = news.domain;
    document.getElementById("config").textContent = configLines(news.config).join("\n");
    state.success = []; // a new stream (a reconnect) sends every row again
    state.nodes = [];
    showLegend();
  }
  if (news.rows && news.rows.length) {
    for (const [, , , moving, nodes] of news.rows) { state.success.push(moving); state.nodes.push(nodes); }
    const [seed, trial, , moving, nodes] = news.rows[news.rows.length - 1];
    const of = state.total ? ` of ${state.total}` : "";
    document.getElementById("trial").textContent = `seed ${seed}: trial ${trial}${of}`;
    document.getElementById("success").textContent = `success ${moving.toFixed(3)}`;
    document.getElementById("nodes").textContent = `nodes ${nodes}`;
    scheduleCurves();
  }
  if (news.board) showBoard(news.board);
  if (news.health) showHealth(news.health);
}

const events = new EventSource("events" + window.location.search);
events.onopen = () => { document.getElementById("status").textContent = "live"; };
events.onerror = () => { document.getElementById("status").textContent = "disconnected (the run may have ended)"; };
events.onmessage = (msg) => apply(JSON.parse(msg.data));
