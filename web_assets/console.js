// MicroNeuro Console page: camera views with overlays, click to servo, teleoperation.
// Plain JS, no build step. Talks to the backend over one WebSocket (/ws), in a worker.
"use strict";

// worker: the WebSocket's (stream_worker.js); fresh: decoded frames not yet shown;
// overlayDirty: the inner overlay needs redrawing
const state = { tel: null, fresh: {}, cfg: null, worker: null, deadmanButton: false, keys: new Set(),
                drawing: null, overlayDirty: false, statusDrawn: 0 };
const STATUS_PERIOD_MS = 100;  // the status table and plot: 10 Hz is as fast as anyone reads
const $ = (id) => document.getElementById(id);
// text from the server (event texts quote what clients sent) is never markup
const esc = (v) => String(v ?? "").replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
const CAMS = ["inner", "sheath"];

// the access token from the page's URL goes with every request (see docs/console.md)
const TOKEN = new URLSearchParams(location.search).get("token") || "";
function withToken(url) { return TOKEN ? `${url}${url.includes("?") ? "&" : "?"}token=${encodeURIComponent(TOKEN)}` : url; }

// the WebSocket is a worker's (stream_worker.js): read there, it keeps up with the server
// however long this thread is kept busy (the 3-D scene's rendering on a busy machine)
function send(msg) {
  if (state.worker) state.worker.postMessage({ kind: "send", text: JSON.stringify(msg) });
}

function connect() {
  const url = withToken(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  const worker = new Worker("/static/stream_worker.js");
  worker.onmessage = (ev) => {
    const m = ev.data;
    if (m.kind === "text") onText(m.data, m.gen);
    else if (m.kind === "frame") onFrame(m.data, m.gen);
    else if (m.kind === "open") { $("conn").textContent = "connected"; state.linkDown = false; renderLink(); }
    else if (m.kind === "unsent") addEvent(`not connected: ${JSON.parse(m.text).type} was not sent`, "alarm");
    else if (m.kind === "close") {  // the close code says who ended it (1006: the link dropped)
      $("conn").textContent = `disconnected (code ${m.code}${m.reason ? `: ${m.reason}` : ""}): retrying`;
      console.warn(`console WebSocket closed: code ${m.code} ${m.reason}`);
      state.linkDown = true; renderLink();
    }
  };
  worker.postMessage({ kind: "start", url });
  state.worker = worker;
}

async function onFrame(data, gen) {
  const bytes = new Uint8Array(data);
  const cam = CAMS[bytes[0]];
  const captured = new DataView(data, 1, 8).getFloat64(0, true);
  if (!replaying()) {  // image-to-browser latency, live only
    (state.latency = state.latency || []).push(Date.now() / 1000 - captured);
    if (state.latency.length > 300) state.latency.shift();
  }
  let bitmap = null;
  try {
    bitmap = await createImageBitmap(new Blob([bytes.subarray(9)], { type: "image/jpeg" }));
  } finally {  // decoded (or not decodable): the server may send the next one
    state.worker.postMessage({ kind: "decoded", gen });
  }
  if (state.fresh[cam]) state.fresh[cam].close();  // decoded but never shown: superseded
  state.fresh[cam] = bitmap;
  state.frames = (state.frames || 0) + 1;
}

// the image goes to its canvas without a copy (bitmaprenderer); the overlay is its own
// transparent canvas on top, redrawn only when the telemetry or the drawn path changes
function showImage(cam) {
  const img = state.fresh[cam];
  if (!img) return;
  $(`cam-${cam}`).getContext("bitmaprenderer").transferFromImageBitmap(img);
  state.fresh[cam] = null;
}

function onText(data, gen) {
  const msg = JSON.parse(data);
  if (msg.type === "telemetry") {
    try { state.tel = msg; state.overlayDirty = true; onTelemetry(msg); renderLease(msg.lease); }
    finally { state.worker.postMessage({ kind: "handled", gen }); }  // flow control (streams.py)
  }
  else if (msg.type === "error") {
    addEvent(`error: ${msg.error}`);
    if (msg.command === "lease_claim") state.autoClaimed = false;  // retried while free
  }
  else if (msg.type === "lease_lost") { addEvent(`${msg.by} took over control of the robot`); }
  else if (msg.type === "controller") {  // the controller process went down or came back
    state.controllerDown = !msg.up;
    addEvent(msg.up ? "controller up" : "CONTROLLER DOWN: nothing can be commanded");
    renderLink();
  }
  else onReply(msg);
}

function drawOverlay() {
  const canvas = $("ovl-inner"), ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const tel = state.tel;
  if (!tel) return;
  ctx.lineWidth = 2;
  for (const d of tel.detections || []) {
    ctx.strokeStyle = d.id === tel.target ? "#ff0" : "#0f0";
    ctx.beginPath();
    d.corners.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath(); ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle; ctx.fillText(`#${d.id}`, d.centre[0] + 8, d.centre[1] - 8);
  }
  const reach = state.cfg && state.cfg.reach_px;  // the servo's reach: a goal must lie inside
  if (reach) {
    ctx.save(); ctx.setLineDash([6, 6]); ctx.lineWidth = 1; ctx.strokeStyle = "rgba(255,255,255,0.35)";
    ctx.strokeRect(reach[0], reach[1], reach[2] - reach[0], reach[3] - reach[1]); ctx.restore();
  }
  const [gx, gy] = tel.desired;
  ctx.strokeStyle = "#f0f";
  ctx.beginPath(); ctx.arc(gx, gy, (state.cfg && state.cfg.mpe_px) || 30, 0, 2 * Math.PI); ctx.stroke();
  ctx.beginPath(); ctx.moveTo(gx - 10, gy); ctx.lineTo(gx + 10, gy); ctx.moveTo(gx, gy - 10);
  ctx.lineTo(gx, gy + 10); ctx.stroke();
  const path = state.drawing || tel.path;
  if (path) {
    ctx.strokeStyle = "#0ff"; ctx.beginPath();
    path.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y))); ctx.stroke();
  }
  if (tel.predicted) {
    ctx.strokeStyle = "#fa0"; ctx.beginPath();
    tel.predicted.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y))); ctx.stroke();
  }
}

// DOM writes only when the text changed: no style and layout work for an unchanged value
const lastSet = new Map();
function setIfChanged(el, prop, value) {
  const key = `${el.id}.${prop}`;
  if (lastSet.get(key) === value) return;
  lastSet.set(key, value);
  el[prop] = value;
}

// clearances to the ventricle walls [mm]: [tip, whole body, the endoscope's exposed segment,
// the sheath] (a session recorded before the segments were measured: [tip, body])
const IN_TISSUE_MM = 0.05;  // a measured part this far past where the fixture stops it: in tissue
// the wall fixture's reasons (servo/safety.py)
const WALL_STOP = "tip at the ventricle wall";
const SHEATH_STOP = "sheath at the wall of its passage";
const WALL_SLOW = "slowed near the ventricle wall";
// how deep the fixture lets the sheath touch a wall (servo.toml's sheath_press_mm, from the
// controller); a session replayed without it: none
const sheathPress = () => (state.cfg && state.cfg.sheath_press_mm) || 0;
const sheathInTissue = (sheath) => sheath < -(sheathPress() + IN_TISSUE_MM);

function wallText(wall, active = []) {
  if (!wall) return "- (no anatomy)";
  const [tip, body, segment, sheath] = wall;
  const tipText = tip < 0 ? `IN TISSUE (${(-tip).toFixed(1)} mm)` : `${tip.toFixed(1)} mm (tip)`;
  const depth = (v) => `${(-v).toFixed(1)} mm IN TISSUE`;
  if (sheath === undefined) return `${tipText}, body ${body < -IN_TISSUE_MM ? depth(body) : `${Math.max(body, 0).toFixed(1)} mm`}`;
  // the sheath's clearance is not a distance to watch: it lies on its access tract and passes
  // the foramen's rim with tenths of a millimetre to spare by design, and may touch it as
  // deep as the fixture lets it (docs/console.md)
  const segmentText = segment < 0 ? `segment ${depth(segment)}` : `segment ${segment.toFixed(1)} mm`;
  const press = `(${Math.max(-sheath, 0).toFixed(2)} mm)`;
  const sheathText = sheathInTissue(sheath) ? `sheath ${depth(sheath)}`
    : active.includes(SHEATH_STOP) ? `sheath stopped at the wall ${press}`
    : sheath < 0 ? `sheath touching the wall ${press}` : "sheath in the fluid";
  return `${tipText}, ${segmentText}, ${sheathText}`;
}

// red at the wall (the fixture stops motion toward it) or any part in tissue, amber while
// the fixture slows motion toward it or the sheath touches a wall
function wallClass(t) {
  const active = t.active || [];
  const wall = t.wall_mm || [];
  const inTissue = wall[0] < 0 || wall[2] < 0 || sheathInTissue(wall[3]);
  if (inTissue || active.includes(WALL_STOP) || active.includes(SHEATH_STOP)) return "alarm";
  return active.includes(WALL_SLOW) || wall[3] < 0 ? "warn" : "";
}

// what keeps this page from knowing the robot's state: its own link to the console (the web
// process gone, the network) or the controller behind it; null when the telemetry is live
function linkDownText() {
  return state.linkDown ? "NO CONNECTION" : state.controllerDown ? "CONTROLLER DOWN" : null;
}

// a page that hears nothing shows nothing as live: the mode says why, the last images and
// figures are dimmed, the lease is not claimed to be held
function renderLink() {
  document.body.classList.toggle("not-live", linkDownText() !== null);
  renderMode();
  if (state.linkDown) {
    setIfChanged($("lease"), "textContent", "not connected");
    setIfChanged($("lease"), "className", "lease other");
  }
}

// the mode banner: why the page knows nothing, else the telemetry's mode (none before any)
function renderMode() {
  const down = linkDownText(), mode = down || (state.tel && state.tel.mode);
  if (!mode) return;
  setIfChanged($("mode"), "textContent", mode);
  setIfChanged($("mode"), "className", `mode ${down ? "DOWN" : mode}`);
}

// the play the drives compensate, [sheath, endoscope] mm, and where it came from
function playText(t) {
  if (!t.play_mm) return "-";
  const [sheath, endo] = t.play_mm.map((v) => v.toFixed(3));
  return `sheath ${sheath} / endoscope ${endo} mm, ${t.play || "-"}`;
}

// calibrating: blue; the lead suspended on cables that reverse every tick: amber
const playClass = (play) => (play.startsWith("calibrating") ? "busy" : play.includes("suspended") ? "warn" : "");

function renderStatus() {
  const t = state.tel, stale = t.status === "stale";  // a SERVO tick not run on a too-old frame
  const settled = t.status === "settled";
  renderMode();
  const fmt = (v, d = 1) => (v === null || v === undefined ? "-" : Number(v).toFixed(d));
  const rows = [
    // settled: the servo has arrived and holds still (servo/settle.py) until the error grows
    // held short: a limit stops the servo before the target (servo/shortfall.py); which
    // ones, the active-constraints row below and the event say
    ["tracking error", `${fmt(t.error_px)} px / ${fmt(t.error_mm, 2)} mm${settled ? ", holding" : t.held_short ? ", held short" : ""}`,
      settled ? "ok" : t.held_short ? "warn" : ""],
    ["loop rate", `${fmt(t.loop_hz)} Hz (missed ${t.missed})`],
    ["solve time", `${fmt(t.solve_ms, 2)} ms (${t.status || "-"})`],
    ["image latency", `${fmt(t.image_age_ms)} ms${stale ? " (stale)" : ""}`, stale ? "alarm" : ""],
    ["distance to wall", wallText(t.wall_mm, t.active || []), wallClass(t)],
    ["active constraints", (t.active || []).join(", ") || "-"],
    ["cable play", playText(t), playClass(t.play || "")],
    ["illumination", fmt(t.aux.illumination, 2)],
    ["irrigation / suction", `${t.aux.irrigation ? "on" : "off"} / ${t.aux.suction ? "on" : "off"}`],
  ];
  setIfChanged($("status"), "innerHTML", rows.map(([k, v, cls]) => `<tr class="${cls || ""}"><td>${esc(k)}</td><td>${esc(v)}</td></tr>`).join(""));
  renderEvents(t);
  drawPlot($("plot"), t.errors || [], (state.cfg && state.cfg.mpe_px) || 30);
}

// the control lease: one operator commands, others observe. A free lease is claimed on
// connect; a held one only by an explicit take-over; a stale one (its holder left) by a click.
function renderLease(lease) {
  if (!lease) return;
  state.lease = lease;  // at the telemetry rate: DOM writes only on a change
  setIfChanged($("lease"), "textContent", lease.you ? "you have control"
    : lease.stale ? "lease stale: take control to re-arm"
    : lease.holder ? `observer (${lease.holder} has control)` : "no one has control");
  setIfChanged($("lease"), "className", `lease ${lease.you ? "you" : "other"}`);
  setIfChanged($("claim"), "hidden", lease.you);
  if (!lease.holder && !lease.stale && !state.autoClaimed) { state.autoClaimed = true; send({ type: "lease_claim" }); }
}

// Events in one time base, the session's (the controller's clock since it started; the
// page's own notes are stamped with the latest telemetry's time); the newest mode changes
// and alarms are pinned at the top, whatever came after them
const SAFETY_KINDS = ["mode", "alarm"];
function addEvent(text, kind = "page") {
  const t = state.tel ? state.tel.t : 0;
  const events = (state.pageEvents = state.pageEvents || []);
  if (events.length && events[events.length - 1].text === text) events.pop();  // repeated: once
  events.push({ t, kind, text });
  state.pageEvents = state.pageEvents.slice(-12);
  renderEvents(state.tel || {});  // shown before any telemetry too (not yet connected)
}

function clock(seconds) {
  const m = Math.floor(seconds / 60), s = seconds - 60 * m;
  return `${String(m).padStart(2, "0")}:${s.toFixed(1).padStart(4, "0")}`;
}

function renderEvents(t) {
  const all = [...(t.events || []), ...(state.pageEvents || [])].sort((a, b) => b.t - a.t);
  const pinned = all.filter((e) => SAFETY_KINDS.includes(e.kind)).slice(0, 3);
  const rest = all.filter((e) => !pinned.includes(e)).slice(0, 12);
  const li = (e, cls) => `<li class="ev-${esc(e.kind)} ${cls}">${clock(e.t)} ${esc(e.kind)}: ${esc(e.text)}</li>`;
  setIfChanged($("events"), "innerHTML",
    pinned.map((e) => li(e, "pinned")).join("") + rest.map((e) => li(e, "")).join(""));
}

function imagePoint(canvas, ev) {
  const r = canvas.getBoundingClientRect();
  return [(ev.clientX - r.left) * (canvas.width / r.width), (ev.clientY - r.top) * (canvas.height / r.height)];
}

function setupImage() {
  const c = $("cam-inner");
  c.addEventListener("mousedown", (ev) => {
    if (ev.button === 0 && ev.shiftKey) state.drawing = [imagePoint(c, ev)];
  });
  c.addEventListener("mousemove", (ev) => {
    if (state.drawing) { state.drawing.push(imagePoint(c, ev)); state.overlayDirty = true; }
  });
  c.addEventListener("contextmenu", (ev) => {  // right-click: where the target should go
    ev.preventDefault();
    if (replaying()) return;
    const [x, y] = imagePoint(c, ev);
    send({ type: "desired", x, y });
  });
  $("desired-centre").onclick = () => {
    const [x, y] = state.cfg.centre;
    send({ type: "desired", x, y });
  };
  c.addEventListener("mouseup", (ev) => {
    if (ev.button !== 0) return;  // the right button sets the desired point
    if (replaying()) { state.drawing = null; return; }  // a replay is read-only
    const [x, y] = imagePoint(c, ev);
    if (state.drawing) {
      const pts = state.drawing.filter((_, i) => i % 3 === 0).slice(0, 500);
      state.drawing = null;
      if (pts.length >= 2) send({ type: "path", points: pts });
      return;
    }
    send({ type: "click", camera: "inner", x, y });
  });
}

function frame(now) {
  CAMS.forEach(showImage);  // only what changed since the last frame
  if (state.overlayDirty) { drawOverlay(); state.overlayDirty = false; }
  if (state.tel && state.tel !== state.statusOf && now - state.statusDrawn >= STATUS_PERIOD_MS) {
    renderStatus(); state.statusOf = state.tel; state.statusDrawn = now;
  }
  requestAnimationFrame(frame);
}

function setupControls() {
  $("estop").onclick = () => send({ type: "estop" });
  $("reset").onclick = () => send({ type: "reset" });
  $("hold").onclick = () => send({ type: "hold" });
  $("retract").onclick = () => send({ type: "retract" });
  $("calibrate-play").onclick = () => send({ type: "calibrate_play" });
  const dm = $("deadman");
  dm.onmousedown = () => { state.deadmanButton = true; };
  dm.onmouseup = dm.onmouseleave = () => { state.deadmanButton = false; };
  document.querySelectorAll("[data-jog]").forEach((b) => {
    const [axis, v] = b.dataset.jog.split(":");
    b.onmousedown = () => { state.jog = { [axis]: Number(v) }; };
    b.onmouseup = b.onmouseleave = () => { state.jog = null; };
  });
  $("light").oninput = (e) => send({ type: "aux", illumination: Number(e.target.value) });
  $("irrigation").onchange = (e) => send({ type: "aux", irrigation: e.target.checked });
  $("suction").onchange = (e) => send({ type: "aux", suction: e.target.checked });
  $("scene-images").onchange = (e) => send({ type: "scene_images", on: e.target.checked });
  // taking control from another operator asks twice on the button itself (a confirm() dialog
  // would freeze the camera views while it is open)
  $("claim").onclick = () => {
    const l = state.lease || {};
    const held = l.holder && !l.stale && !l.you;
    const btn = $("claim");
    if (held && !btn.dataset.armed) {
      btn.dataset.armed = "1"; btn.textContent = `Take over from ${l.holder}?`;
      setTimeout(() => { delete btn.dataset.armed; btn.textContent = "Take control"; }, 5000);
      return;
    }
    delete btn.dataset.armed; btn.textContent = "Take control";
    send({ type: "lease_claim", takeover: !!held });
  };
  $("keyhint").innerHTML = keyHint();
  window.addEventListener("keydown", (ev) => {
    if (ev.key === KEYMAP.estop[0]) { ev.preventDefault(); send({ type: "estop" }); return; }
    if (ev.ctrlKey || ev.altKey || ev.metaKey) { state.keys.clear(); return; }  // a browser chord
    state.keys.add(ev.key.length === 1 ? ev.key.toLowerCase() : ev.key);
  });
  window.addEventListener("keyup", (ev) => state.keys.delete(ev.key.length === 1 ? ev.key.toLowerCase() : ev.key));
  window.addEventListener("blur", () => state.keys.clear());
}

// The 3-D scene comes through the backend, /viser/<token>/ (viser's client opens its
// WebSocket at its page's path, so the token rides there). On loopback it is loaded under the
// page's other loopback name (127.0.0.1 <-> localhost): another site, so the browser renders
// it in its own process and its WebGL never stalls the camera views.
function sceneUrl(prefix) {
  const u = new URL(`${prefix}${encodeURIComponent(TOKEN)}/`, location.href);
  const twin = { "127.0.0.1": "localhost", localhost: "127.0.0.1" }[u.hostname];
  if (twin) u.hostname = twin;
  return u.href;
}

// Below ~576 px wide viser lays itself out for a phone (its panels a sheet over the scene):
// the scene keeps a layout width of SCENE_MIN_PX and is zoomed out to fit its box (the
// browser then renders it at the box's own pixel size, so it costs no more to draw).
const SCENE_MIN_PX = 640;
function fitScene() {
  const frame = $("scene"), box = frame.parentElement.getBoundingClientRect();
  const zoom = Math.min(1, box.width / SCENE_MIN_PX);
  Object.assign(frame.style, {
    zoom: String(zoom), flex: "none",
    width: `${Math.floor(box.width / zoom)}px`, height: `${Math.floor(box.height / zoom)}px`,
  });
}

async function main() {
  state.cfg = await (await fetch(withToken("/api/config"))).json();
  const scene = state.cfg.viser_url;  // /viser/: the scene through the backend
  const noScene = new URLSearchParams(location.search).has("noscene");  // ?noscene: images only
  if (scene && !noScene) {
    new ResizeObserver(fitScene).observe($("scene").parentElement);
    $("scene").src = sceneUrl(scene);
  }
  setupControls(); setupGamepadPanel(); setupImage(); connect(); requestAnimationFrame(frame);
  setInterval(sendTeleop, TELEOP_SEND_MS);
}
main();
