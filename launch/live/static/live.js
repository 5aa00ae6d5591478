// The live view: applies the server-sent news of /events (launch/live/server.py) to the page.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const MAX_DRAWN = 800; // points drawn per curve (the curve is thinned beyond that)
const CURVE_EVERY_MS = 1000;
const state = { total: null, legend: {}, fps: 4, success: [], nodes: [], last: null, frames: [], frame: 0, timer: null,
  curveTimer: null, curveDrawn: 0 };

function el(tag, attrs, parent) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function drawCurve(id, values, yMax) {
  const svg = document.getElementById(id);
  svg.replaceChildren();
  svg.setAttribute("data-points", String(values.length));
  if (!values.length) return;
  const top = yMax || Math.max(1, ...values);
  const stride = Math.max(1, Math.ceil(values.length / MAX_DRAWN));
  const pts = [];
  for (let i = 0; i < values.length; i += stride) pts.push([i, values[i]]);
  if ((values.length - 1) % stride) pts.push([values.length - 1, values[values.length - 1]]);
  const span = Math.max(1, values.length - 1);
  const points = pts.map(([i, v]) => `${(i / span) * 400},${160 - (v / top) * 150}`).join(" ");
  el("polyline", { points }, svg);
  el("text", { x: 2, y: 9 }, svg).textContent = yMax ? yMax.toFixed(1) : String(Math.round(top));
  el("text", { x: 370, y: 157 }, svg).textContent = String(values.length);
}

function splitPicture(text) {
  const lines = text.split("\n");
  const width = lines[0].length;
  let n = 0;
  while (n < lines.length && lines[n].length === width && width > 0 && !lines[n].includes(" ")) n++;
  return { grid: lines.slice(0, n), caption: lines.slice(n).join("\n") };
}

function drawFrame(text) {
  const { grid, caption } = splitPicture(text);
  const svg = document.getElementById("board");
  svg.replaceChildren();
  document.getElementById("board-caption").textContent = caption;
  if (!grid.length) return;
  svg.setAttribute("viewBox", `0 0 ${grid[0].length} ${grid.length}`);
  grid.forEach((row, y) => {
    [...row].forEach((ch, x) => {
      const entry = state.legend[ch];
      if (!entry) return;
      const [cls, kind] = entry;
      if (kind === "cell") {
        el("rect", { x, y, width: 1, height: 1, class: `cell ${cls}`, "data-char": ch }, svg);
      } else {
        el("circle", { cx: x + 0.5, cy: y + 0.5, r: 0.42, class: `piece ${cls}`, "data-char": ch }, svg);
        if (cls !== "sheep") el("text", { x: x + 0.5, y: y + 0.52 }, svg).textContent = ch;
      }
    });
  });
}

function showBoard(board) {
  state.frames = board.frames;
  state.frame = 0;
  document.getElementById("board-title").textContent =
    `board: seed ${board.seed} trial ${board.trial} (${board.outcome})`;
  if (state.timer) clearInterval(state.timer);
  drawFrame(state.frames[0]);
  state.timer = setInterval(() => {
    if (state.frame + 1 >= state.frames.length) { clearInterval(state.timer); state.timer = null; return; }
    state.frame += 1;
    drawFrame(state.frames[state.frame]);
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
    swatch.style.background = { corral: "#8b5a2b", road: "#999", city: "#f0c040", mine: "#333", target: "#2ca02c",
      shepherd: "#1f77b4", sheep: "#fff", vehicle: "#d62728" }[cls] || "#ccc";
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
  state.curveTimer = setTimeout(() => {
    state.curveTimer = null;
    state.curveDrawn = Date.now();
    drawCurve("success-curve", state.success, 1.0);
    drawCurve("nodes-curve", state.nodes, 0);
  }, wait);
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
    state.last = news.rows[news.rows.length - 1];
    const [seed, trial, , moving, nodes] = state.last;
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
