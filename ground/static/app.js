// swarmsight dashboard: polls /api/state and draws it; operator buttons POST /api/command.
"use strict";
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"];
const SVGNS = "http://www.w3.org/2000/svg";
const $ = (sel) => document.querySelector(sel);

function fmt(x, digits) { return (x === null || x === undefined) ? "-" : Number(x).toFixed(digits); }

function svgEl(name, attrs, text) {
  const el = document.createElementNS(SVGNS, name);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, v);
  if (text !== undefined) el.textContent = text;
  return el;
}

function drawTop(state) {
  const svg = $("#topview");
  svg.replaceChildren();
  const top = state.top || {};
  if (!top.positions) {
    svg.appendChild(svgEl("text", {x: 20, y: 200, fill: "#889"}, "no connected estimates yet"));
    return;
  }
  const pts = top.positions.concat(top.desired || []);
  const xs = pts.map(p => p[0]), ys = pts.map(p => p[1]);
  const cx = (Math.min(...xs) + Math.max(...xs)) / 2, cy = (Math.min(...ys) + Math.max(...ys)) / 2;
  const span = Math.max(4, Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys)) * 1.3;
  const sx = (x) => 200 + (x - cx) * 360 / span, sy = (y) => 200 - (y - cy) * 360 / span;
  const at = {};
  top.ids.forEach((id, k) => { at[id] = top.positions[k]; });
  for (const [i, j] of state.edges) {
    if (at[i] && at[j]) svg.appendChild(svgEl("line", {x1: sx(at[i][0]), y1: sy(at[i][1]), x2: sx(at[j][0]), y2: sy(at[j][1]), stroke: "#bbb", "stroke-width": 2}));
  }
  (top.desired || []).forEach((p, k) => svg.appendChild(svgEl("circle", {cx: sx(p[0]), cy: sy(p[1]), r: 14, fill: "none", stroke: COLORS[top.ids[k] % 8], "stroke-dasharray": "4 3"})));
  top.positions.forEach((p, k) => {
    const id = top.ids[k];
    svg.appendChild(svgEl("circle", {cx: sx(p[0]), cy: sy(p[1]), r: 8, fill: COLORS[id % 8]}));
    svg.appendChild(svgEl("text", {x: sx(p[0]) + 10, y: sy(p[1]) - 10, "font-size": 14}, String(id)));
  });
}

function drawError(state) {
  const svg = $("#errorplot");
  svg.replaceChildren();
  const h = state.error_history || [];
  const lo = -4, hi = 0;  // log10 of the error
  const y = (e) => 150 - (Math.min(hi, Math.max(lo, Math.log10(Math.max(e, 1e-4)))) - lo) / (hi - lo) * 140;
  const thr = state.converge_error;
  svg.appendChild(svgEl("line", {x1: 0, x2: 400, y1: y(thr), y2: y(thr), stroke: "#999", "stroke-dasharray": "5 4"}));
  if (h.length < 2) return;
  const t0 = h[0][0], t1 = Math.max(h[h.length - 1][0], t0 + 1);
  const pts = h.map(([t, e]) => `${(t - t0) / (t1 - t0) * 395 + 2},${y(e)}`).join(" ");
  svg.appendChild(svgEl("polyline", {points: pts, fill: "none", stroke: "#1f77b4", "stroke-width": 2}));
  svg.appendChild(svgEl("text", {x: 4, y: 12, "font-size": 11, fill: "#667"}, `latest ${fmt(h[h.length - 1][1], 4)}`));
}

function drawVehicles(state) {
  const body = $("#vehicles tbody");
  for (const v of state.vehicles) {
    let row = body.querySelector(`tr[data-vehicle="${v.id}"]`);
    if (!row) {
      row = document.createElement("tr");
      row.dataset.vehicle = String(v.id);
      for (const cls of ["id", "phase", "altitude", "health", "age", "error"]) {
        const td = document.createElement("td");
        td.className = cls;
        row.appendChild(td);
      }
      body.appendChild(row);
    }
    row.classList.toggle("dead", !v.alive);
    row.dataset.phase = v.phase;
    row.dataset.altitude = v.altitude_m === null ? "" : String(v.altitude_m);
    row.querySelector(".id").textContent = String(v.id);
    row.querySelector(".id").style.color = COLORS[v.id % 8];
    row.querySelector(".phase").textContent = v.phase;
    row.querySelector(".altitude").textContent = v.altitude_m === null ? "-" : `${fmt(v.altitude_m, 1)} m`;
    const health = !v.alive ? "lost" : (v.failsafes && v.failsafes.length ? v.failsafes.join(",") : "ok");
    row.querySelector(".health").textContent = health;
    row.querySelector(".age").textContent = v.estimate_age_s === null ? "-" : `${fmt(v.estimate_age_s, 1)} s (${v.estimates})`;
    row.querySelector(".error").textContent = fmt(v.local_error, 3);
  }
}

function drawLinks(state) {
  const box = $("#links");
  box.replaceChildren();
  const budget = state.budget_bytes_per_s;
  const full = budget * 1.5;
  for (const [name, bps] of Object.entries(state.links)) {
    const label = document.createElement("div");
    label.className = "barlabel";
    label.textContent = `${name}: ${fmt(bps, 0)} B/s`;
    const bar = document.createElement("div");
    bar.className = "bar";
    bar.dataset.link = name;
    const fill = document.createElement("div");
    fill.className = "fill" + (bps > budget ? " over" : "");
    fill.style.width = `${Math.min(100, bps / full * 100)}%`;
    const line = document.createElement("div");
    line.className = "budget";
    line.style.left = `${budget / full * 100}%`;
    bar.append(fill, line);
    box.append(label, bar);
  }
}

function drawCommands(state) {
  const ul = $("#commands");
  ul.replaceChildren();
  for (const c of state.commands.slice().reverse()) {
    const li = document.createElement("li");
    li.dataset.seq = String(c.seq);
    li.dataset.command = c.name;
    const acks = Object.keys(c.acks).sort();
    li.dataset.acks = acks.join(",");
    const parts = acks.map(v => `${v}: ${c.acks[v]}`);
    li.textContent = `#${c.seq} ${c.name} (sent ${c.sent}x) acks: ${parts.length ? parts.join(", ") : "none yet"}`;
    ul.appendChild(li);
  }
  $("#events").textContent = state.events.join("\n");
}

function draw(state) {
  $("#mission").textContent = state.mission + (state.replay ? " (replay)" : "");
  $("#phase").textContent = state.phase;
  $("#team-error").textContent = fmt(state.team_error, 4);
  $("#clock").textContent = fmt(state.t, 1);
  drawTop(state); drawVehicles(state); drawError(state); drawLinks(state); drawCommands(state);
}

async function poll() {
  try {
    const res = await fetch("/api/state", {cache: "no-store"});
    if (!res.ok) throw new Error(`HTTP ${res.status}`);
    draw(await res.json());
    $("#link-state").textContent = "live";
  } catch (err) {
    $("#link-state").textContent = `no connection (${err.message}); retrying`;
  }
  setTimeout(poll, 400);
}

async function send(command) {
  const out = $("#operator-answer");
  out.textContent = `${command}: sending...`;
  try {
    const res = await fetch("/api/command", {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify({command})});
    const doc = await res.json();
    out.textContent = res.ok ? `${command}: ${doc.answer}` : `${command}: ${doc.error}`;
  } catch (err) {
    out.textContent = `${command}: failed (${err.message})`;
  }
}

// leader-follower: hold the arrow keys (or W A S D) to fly the leader, Q E to yaw
const STEER_KEYS = {ArrowUp: [1, 0, 0], w: [1, 0, 0], ArrowDown: [-1, 0, 0], s: [-1, 0, 0],
  ArrowRight: [0, 1, 0], d: [0, 1, 0], ArrowLeft: [0, -1, 0], a: [0, -1, 0],
  e: [0, 0, 1], q: [0, 0, -1]};
const held = new Set();
document.addEventListener("keydown", (ev) => { if (STEER_KEYS[ev.key]) { held.add(ev.key); ev.preventDefault(); } });
document.addEventListener("keyup", (ev) => held.delete(ev.key));
window.addEventListener("blur", () => held.clear());
setInterval(async () => {
  if (!held.size) return;
  const v = [0, 0, 0];
  for (const k of held) STEER_KEYS[k].forEach((x, i) => { v[i] += x; });
  const body = {forward: 1.0 * v[0], right: 1.0 * v[1], yaw_rate: 10.0 * v[2]};
  try {
    const res = await fetch("/api/steer", {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)});
    const doc = await res.json();
    $("#operator-answer").textContent = res.ok ? `steer ${v.join(" ")}: ${doc.answer}` : `steer: ${doc.error}`;
  } catch (err) { $("#operator-answer").textContent = `steer: failed (${err.message})`; }
}, 200);

for (const b of document.querySelectorAll("button[data-command]")) {
  b.addEventListener("click", () => send(b.dataset.command));
}
poll();
