// The RDCR console page: draws what the server pushes; sends only watch, stop and estop.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const PATH_POINTS = 600;        // the end-effector's path: its last positions
const SILENT_MS = 1000;         // no message for this long: the link counts as lost
const STALE_MS = 400;           // no state for this long: what is shown is marked stale
const BEEP_REPEAT_MS = 5000;    // an alarm still active beeps again this often
const PANEL_MS = 100;           // the text panels are redrawn at most this often (the drawing at every state)

const $ = (id) => document.getElementById(id);
const stats = { frames: [], draws: [], received: [], lastFrame: null };  // read by benchmarks/bench_console.py
window.consoleStats = stats;

let socket = null;
let scene = null;
let latest = null;        // the newest state, drawn at the next animation frame
let drawn = null;
let lastMessage = 0;
let lastPanel = -Infinity;
let path = [];
let alarmsHeard = new Map();
let audio = null;

function el(tag, attrs, parent) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}
const pt = (p) => `${p[0]},${-p[1]}`;   // site metres (y north) to SVG (y down)
const ring = (points) => points.map(pt).join(" ");
const fmt = (v, d = 2) => (v === null || v === undefined ? "-" : Number(v).toFixed(d));
function setText(node, value) { if (node.textContent !== value) node.textContent = value; }
function setClass(node, value) { if (node.getAttribute("class") !== value) node.setAttribute("class", value); }
function setStyle(node, property, value) { if (node.style[property] !== value) node.style[property] = value; }
function setAttr(node, name, value) {
  const text = String(value);
  if (node.getAttribute(name) !== text) node.setAttribute(name, text);
}
function text(parent, html) { if (parent.innerHTML !== html) parent.innerHTML = html; }
function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }

// --- the link ---------------------------------------------------------------------------------
function setLink(up, words, stale = false) {
  const link = $("link");
  setClass(link, "link " + (up ? (stale ? "stale" : "up") : "down"));
  setText(link, words);
  for (const id of ["estop", "stop"]) if ($(id).disabled === up) $(id).disabled = !up;
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  socket = ws;
  ws.onopen = () => { lastMessage = performance.now(); ws.send(JSON.stringify({ type: "watch" })); };
  ws.onmessage = (event) => { lastMessage = performance.now(); handle(JSON.parse(event.data)); };
  ws.onclose = () => {
    if (socket === ws) socket = null;
    setLink(false, "disconnected: e-stop unavailable here");
    setTimeout(connect, 1000);
  };
}

function send(type) {
  if (!socket || socket.readyState !== WebSocket.OPEN) {
    showReply(false, `${type}: disconnected, not sent: e-stop unavailable here`);
    return;
  }
  socket.send(JSON.stringify({ type }));
  showReply(true, `${type} sent...`);
}

function showReply(ok, message) {
  const reply = $("reply");
  reply.className = ok ? "" : "bad";
  reply.textContent = message;
}

function handle(message) {
  switch (message.type) {
    case "hello":
      setScene(message.scene);
      if (message.workspace) setWorkspace(message.workspace);
      setMap(message.map);
      break;
    case "state": latest = message; break;
    case "workspace": setWorkspace(message); break;
    case "map": setMap(message); break;
    case "reply": showReply(message.ok, `${message.request}: ${message.message}`); break;
    case "refused": showReply(false, `refused by the console: ${message.message}`); break;
  }
}

// --- the static drawing ------------------------------------------------------------------------
function setScene(s) {
  scene = s;
  const [x0, y0] = s.bounds_m.min, [x1, y1] = s.bounds_m.max;
  const svg = $("site");
  svg.setAttribute("viewBox", `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`);
  svg.dataset.fontM = String(Math.max(x1 - x0, y1 - y0) / 45);
  const outline = $("outline");
  outline.replaceChildren();
  el("polygon", { class: "outline", points: ring(s.outline_m) }, outline);
  el("polygon", { class: "area", points: ring(s.search_area_m) }, outline);
  const trucks = $("trucks");
  trucks.replaceChildren();
  const labels = $("labels");
  labels.replaceChildren();
  const font = Number(svg.dataset.fontM);
  for (const truck of s.trucks) {
    const g = el("g", { class: "truck", "data-truck": truck.name, "data-x-m": truck.pole_top_m[0],
      "data-y-m": truck.pole_top_m[1] }, trucks);
    if (truck.base_m) {
      el("line", { class: "pole", x1: truck.base_m[0], y1: -truck.base_m[1], x2: truck.pole_top_m[0],
        y2: -truck.pole_top_m[1] }, g);
      el("rect", { class: "truck-base", x: truck.base_m[0] - 1.2, y: -truck.base_m[1] - 1.2, width: 2.4, height: 2.4 }, g);
    }
    for (const pair of truck.pairs) {
      for (const pulley of pair.pulleys_m) el("circle", { class: "pulley", cx: pulley[0], cy: -pulley[1], r: 0.5 }, g);
    }
    const label = el("text", { x: truck.pole_top_m[0] + font * 0.6, y: -truck.pole_top_m[1] - font * 0.6,
      "font-size": font }, labels);
    label.textContent = truck.name;
  }
  const cables = $("cables");
  cables.replaceChildren();
  for (const truck of s.trucks) {
    for (const pair of truck.pairs) {
      for (let i = 0; i < 2; i++) el("line", { class: "cable", "data-pair": pair.pair, "data-i": i }, cables);
    }
  }
  path = [];
  $("path").setAttribute("points", "");
}

function polygons(group, list, cls) {
  group.replaceChildren();
  for (const polygon of list) {
    const d = [polygon.exterior_m, ...polygon.holes_m].map((r) => "M" + r.map(pt).join("L") + "Z").join(" ");
    el("path", { class: cls, d, "fill-rule": "evenodd" }, group);
  }
}

function setWorkspace(w) {
  polygons($("workspace"), w.polygons, "ws");
  $("ws-z").textContent = `at z = ${fmt(w.z_m, 2)} m`;
}

function setMap(m) {
  polygons($("coverage"), m.coverage, "seen");
  const markers = $("markers");
  markers.replaceChildren();
  const font = Number($("site").dataset.fontM || 1);
  for (const marker of m.markers) {
    const [x, y] = marker.position_m;
    const g = el("g", { class: "marker-group", "data-marker": marker.name }, markers);
    el("circle", { class: `marker ${marker.kind}`, cx: x, cy: -y, r: font * 0.5 }, g);
    const label = el("text", { x: x + font * 0.6, y: -y + font * 0.3, "font-size": font * 0.8 }, g);
    label.textContent = `${marker.name} ${marker.kind}`;
  }
  text($("map-info"), `${m.markers.length} active marker(s); ${m.frames} camera frame(s) recorded` +
    (m.note ? `<br><span class="stale">${esc(m.note)}</span>` : ""));
}

// --- the live drawing --------------------------------------------------------------------------
function draw(state, panels) {
  const stale = state.status_age_s === null || state.status_age_s > 1.0;
  const estimate = state.estimate;
  const pairs = new Map();
  for (const truck of state.trucks) for (const w of truck.winches) pairs.set(w.pair, w);
  const platform = $("platform");
  setClass(platform, estimate && !estimate.stale ? "" : "stale");
  setStyle(platform, "display", estimate ? "" : "none");
  if (estimate && scene) {
    // Drawn to the centimetre: a platform at rest changes nothing on the page.
    const [x, y, z] = estimate.position_m.map((v) => Math.round(v * 100) / 100);
    const ee = $("ee");
    setAttr(ee, "cx", x); setAttr(ee, "cy", -y);
    setAttr(ee, "data-x-m", estimate.position_m[0]); setAttr(ee, "data-y-m", estimate.position_m[1]);
    setAttr(ee, "data-z-m", estimate.position_m[2]);
    const corners = scene.attachments_m.flat().map((a) => [x + a[0], y + a[1]]);
    setAttr($("ee-shape"), "points", ring(corners));
    const last = path[path.length - 1];
    if (!last || Math.hypot(last[0] - x, last[1] - y) > 0.02) {  // the path's points edited, not re-parsed
      const points = $("path").points;
      path.push([x, y]);
      const point = $("site").createSVGPoint();
      point.x = x; point.y = -y;
      points.appendItem(point);
      if (path.length > PATH_POINTS) { path.shift(); points.removeItem(0); }
    }
    scene.pairs.forEach((key, k) => {
      const truck = scene.trucks.find((t) => t.pairs.some((p) => p.pair === key));
      const pair = truck.pairs.find((p) => p.pair === key);
      const w = pairs.get(key);
      for (let i = 0; i < 2; i++) {
        const line = $("cables").querySelector(`line[data-pair="${key}"][data-i="${i}"]`);
        const a = scene.attachments_m[k][i];
        setAttr(line, "x1", pair.pulleys_m[i][0]); setAttr(line, "y1", -pair.pulleys_m[i][1]);
        setAttr(line, "x2", x + a[0]); setAttr(line, "y2", -(y + a[1]));
        setClass(line, "cable " + (w ? w.tension_state : ""));
      }
    });
    text($("position"), `x <b>${fmt(x)}</b> y <b>${fmt(y)}</b> z <b>${fmt(z)}</b> m, ` +
      `${fmt(estimate.speed_mps, 2)} m/s` + (estimate.stale ? ` <span class="stale">STALE (${fmt(estimate.age_s, 1)} s old)</span>` : ""));
  } else {
    text($("position"), `<span class="bad">unknown</span>`);
  }
  for (const truck of state.trucks) {
    const g = $("trucks").querySelector(`g[data-truck="${truck.name}"]`);
    if (g) setClass(g, "truck" + (truck.present ? "" : " lost"));
  }
  if (!panels) return;
  drawTrucks(state.trucks);
  drawMove(state.move);
  const ready = state.ready ? `<span class="good">yes</span>` :
    (state.not_ready.length ? `<span class="bad">no:</span> ${state.not_ready.map(esc).join("; ")}` :
      (state.move ? "moving" : `<span class="bad">no</span>`));
  text($("ready"), ready);
  drawAlarms(state.alarms);
  if (stale) setLink(true, "connected, but the coordinator is not answering: shown data STALE", true);
  else setLink(true, state.estop && state.estop.latched ? "connected: E-STOP LATCHED" : "connected");
}

// The trucks panel: built once per set of trucks and winches, then only what changed is written.
let truckKey = null;


function buildTrucks(trucks) {
  const list = $("truck-list");
  list.innerHTML = trucks.map((truck) => `<div class="truck" data-truck="${esc(truck.name)}">` +
    `<h3><span>${esc(truck.name)} <span class="t-lost bad"></span></span><span class="t-clock"></span></h3>` +
    `<div class="t-stale stale"></div>` +
    truck.winches.map((w) => `<div class="winch" data-pair="${esc(w.pair)}"><b>${esc(w.winch)}</b>` +
      `<div class="tension"><div class="window"></div><div class="value"></div><span class="w-label"></span></div>` +
      `<div class="detail"><span class="w-state"></span><span class="w-homed bad"></span>` +
      `<span class="w-length"></span> <span class="w-fault bad"></span></div></div>`).join("") +
    `<div class="t-faults bad"></div></div>`).join("") || `<span class="bad">no trucks reported</span>`;
}

function drawTrucks(trucks) {
  const key = trucks.map((t) => t.name + ":" + t.winches.map((w) => w.winch).join(",")).join(";");
  if (key !== truckKey) { truckKey = key; buildTrucks(trucks); }
  const cards = $("truck-list").querySelectorAll(".truck");
  trucks.forEach((truck, i) => {
    const card = cards[i];
    setText(card.querySelector(".t-lost"), truck.present ? "" : "LOST");
    const clock = card.querySelector(".t-clock");
    setText(clock, `clock ${truck.clock}`);
    setClass(clock, "t-clock " + (truck.clock_synchronised ? "good" : "bad"));
    setText(card.querySelector(".t-stale"), truck.stale ? `telemetry STALE` +
      (truck.telemetry_age_s === null ? "" : ` (${fmt(truck.telemetry_age_s, 1)} s old)`) : "");
    const rows = card.querySelectorAll(".winch");
    truck.winches.forEach((w, j) => {
      const row = rows[j];
      const bar = row.querySelector(".tension");
      setClass(bar, "tension " + w.tension_state);
      const windowed = w.min_tension_n !== null;
      const top = windowed ? Math.max(w.max_tension_n * 1.25, w.tension_n) : 1;
      const pct = (v) => `${Math.max(0, Math.min(100, 100 * v / top)).toFixed(1)}%`;
      const band = row.querySelector(".window"), value = row.querySelector(".value");
      setStyle(band, "display", windowed ? "" : "none");
      setStyle(value, "display", windowed ? "" : "none");
      if (windowed) {
        setStyle(band, "left", pct(w.min_tension_n));
        setStyle(band, "width", `${(100 * (w.max_tension_n - w.min_tension_n) / top).toFixed(1)}%`);
        setStyle(value, "left", pct(w.tension_n));
      }
      setText(row.querySelector(".w-label"), `${fmt(w.tension_n, 0)} N` +
        (windowed ? ` (${fmt(w.min_tension_n, 0)}-${fmt(w.max_tension_n, 0)})` : ""));
      setText(row.querySelector(".w-state"), `${w.drive_state}, ${w.mode}`);
      setText(row.querySelector(".w-homed"), w.homed ? "" : ", not homed");
      setText(row.querySelector(".w-length"), w.length_m === null ? "" : `, ${fmt(w.length_m, 2)} m`);
      setText(row.querySelector(".w-fault"), w.fault ? `FAULT ${w.fault}` : "");
    });
    setText(card.querySelector(".t-faults"), truck.faults.join("\n"));
  });
}

function drawMove(move) {
  if (!move) { text($("move"), "none"); setStyle($("move-bar"), "width", "0px"); return; }
  const eta = move.eta_s === null ? "" : `, ${fmt(move.eta_s, 0)} s to go`;
  text($("move"), `${esc(move.move_id)} <b>${esc(move.state)}</b>: ${fmt(move.progress * 100, 0)} % of ` +
    `${fmt(move.duration_s, 1)} s${eta}${move.reason ? ` (${esc(move.reason)})` : ""}`);
  setStyle($("move-bar"), "width", `${Math.max(0, Math.min(100, move.progress * 100)).toFixed(1)}%`);
}

function drawAlarms(alarms) {
  text($("alarms"), alarms.map((a) => `<div>${esc(a)}</div>`).join(""));
  const now = performance.now();
  let beep = false;
  for (const alarm of alarms) {
    const heard = alarmsHeard.get(alarm);
    if (heard === undefined || now - heard > BEEP_REPEAT_MS) { alarmsHeard.set(alarm, now); beep = true; }
  }
  for (const alarm of alarmsHeard.keys()) if (!alarms.includes(alarm)) alarmsHeard.delete(alarm);
  if (beep) sound();
}

function enableSound() {
  if (audio) return;
  try { audio = new AudioContext(); } catch (error) { audio = null; }
  $("sound").hidden = true;
}

function sound() {
  if (!audio) return;  // browsers allow sound only after a tap or a key: the alarm is shown meanwhile
  try {
    const osc = audio.createOscillator(), gain = audio.createGain();
    osc.type = "square"; osc.frequency.value = 880;
    gain.gain.value = 0.2;
    osc.connect(gain).connect(audio.destination);
    osc.start(); osc.stop(audio.currentTime + 0.25);
  } catch (error) { /* no audio device: the alarm is still shown */ }
}

function frame(now) {
  if (stats.lastFrame !== null) {
    stats.frames.push(now - stats.lastFrame);
    if (stats.frames.length > 5000) stats.frames.shift();
  }
  stats.lastFrame = now;
  if (latest !== drawn && latest !== null) {
    drawn = latest;
    const began = performance.now();
    const panels = began - lastPanel >= PANEL_MS;
    if (panels) lastPanel = began;
    draw(latest, panels);
    stats.draws.push(performance.now() - began);
    if (stats.draws.length > 5000) stats.draws.shift();
    if (latest.estimate && latest.estimate.sent_s !== null) {
      stats.received.push([performance.timeOrigin + performance.now(), latest.estimate.sent_s]);
      if (stats.received.length > 5000) stats.received.shift();
    }
  }
  const silent = performance.now() - lastMessage;
  if (socket && socket.readyState === WebSocket.OPEN) {
    if (silent > SILENT_MS) socket.close();
    else if (silent > STALE_MS) setLink(true, `connected, no update for ${fmt(silent / 1000, 1)} s: shown data STALE`, true);
  }
  requestAnimationFrame(frame);
}

document.addEventListener("pointerdown", enableSound);
$("sound").addEventListener("click", enableSound);
$("estop").addEventListener("click", () => send("estop"));
$("stop").addEventListener("click", () => send("stop"));
document.addEventListener("keydown", (event) => {
  enableSound();
  if (event.repeat) return;
  if (event.code === "Space" || event.key === "Escape") { event.preventDefault(); send("estop"); }
  else if (event.key === "s" || event.key === "S") { event.preventDefault(); send("stop"); }
});
connect();
requestAnimationFrame(frame);
