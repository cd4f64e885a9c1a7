// Gamepad mapping, per device. Flight sticks, pedals and game controllers report no common
// layout, so each device (by its id) keeps its own axes, inversions, deadman button, deadzone
// and rest centres in localStorage. "Learn" takes the axis moved most (or the button pressed);
// "Set rest centres" records where a stick rests (a worn stick does not rest at 0).
"use strict";

const PAD_AXES = ["x", "y", "ins", "ext"];  // the panel's inputs map-x, map-y, map-ins, map-ext
// the direction the operator is asked to move while learning: right, up, insert, extend.
// The page's convention (standard pads): x = +raw, y / insertion / extension = -raw.
const PAD_PROMPTS = { x: "right", y: "up", ins: "forward (insert)", ext: "forward (extend)" };
const padState = { id: null, learning: null, rest: null, centre: [], shown: 0 };

function unitRange(v) { return Math.max(-1, Math.min(1, Number(v) || 0)); }

function firstPad() {
  const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
  return pads[0] || null;
}

function padKey(id) { return `microneuro.pad.${id}`; }

function padMapping() {
  const m = { deadman: Number($("map-dm").value), deadzone: Number($("deadzone").value),
              centre: padState.centre };
  for (const f of PAD_AXES) { m[f] = Number($(`map-${f}`).value); m[`inv_${f}`] = $(`inv-${f}`).checked; }
  return m;
}

function savePadMapping() {
  if (padState.id !== null) localStorage.setItem(padKey(padState.id), JSON.stringify(padMapping()));
}

function loadPadMapping(id) {
  padState.centre = [];
  let saved = null;
  try { saved = JSON.parse(localStorage.getItem(padKey(id)) || "null"); } catch (e) { saved = null; }
  if (!saved || typeof saved !== "object") return;  // a new device (or a damaged entry): defaults
  const num = (v, d) => (Number.isFinite(Number(v)) ? Number(v) : d);
  for (const f of PAD_AXES) {
    $(`map-${f}`).value = num(saved[f], $(`map-${f}`).value);
    $(`inv-${f}`).checked = !!saved[`inv_${f}`];
  }
  $("map-dm").value = num(saved.deadman, $("map-dm").value);
  $("deadzone").value = num(saved.deadzone, $("deadzone").value);
  padState.centre = Array.isArray(saved.centre) ? saved.centre.map((v) => num(v, 0)) : [];
}

function startLearning(what) {
  padState.learning = what; padState.rest = null;
  $("pad-learn").textContent = what === "dm" ? "press the deadman button"
    : `move the stick ${PAD_PROMPTS[what]} and hold it`;
}

function learnStep(p) {
  if (!padState.learning) return;
  if (!padState.rest) { padState.rest = { axes: p.axes.slice(), buttons: p.buttons.map((b) => b.pressed) }; return; }
  if (padState.learning === "dm") {
    const i = p.buttons.findIndex((b, k) => b.pressed && !padState.rest.buttons[k]);
    if (i >= 0) { $("map-dm").value = i; finishLearning(`deadman: button ${i}`); }
    return;
  }
  let best = -1, most = 0.5;  // half the travel: a deliberate move, not noise
  p.axes.forEach((v, i) => { const d = Math.abs(v - padState.rest.axes[i]); if (d > most) { most = d; best = i; } });
  if (best < 0) return;
  const f = padState.learning, delta = p.axes[best] - padState.rest.axes[best];
  $(`map-${f}`).value = best;
  $(`inv-${f}`).checked = f === "x" ? delta < 0 : delta > 0;
  finishLearning(`${f}: axis ${best}${$(`inv-${f}`).checked ? " (inverted)" : ""}`);
}

function finishLearning(text) { padState.learning = null; $("pad-learn").textContent = `learned ${text}`; savePadMapping(); }

function showPad(p, now) {
  if (now - padState.shown < 100) return;  // 10 Hz is enough to read
  padState.shown = now;
  const axes = p.axes.map((v, i) => `a${i} ${v >= 0 ? "+" : ""}${v.toFixed(2)}`).join("  ");
  const pressed = p.buttons.map((b, i) => (b.pressed ? i : null)).filter((i) => i !== null);
  $("pad-axes").textContent = `${axes}  buttons: ${pressed.join(", ") || "-"}`;
}

// the mapped gamepad input (camera frame, -1..1), or null without a gamepad
function readGamepad() {
  const p = firstPad();
  if (!p) { $("gamepad").textContent = "No gamepad"; padState.id = null; return null; }
  if (p.id !== padState.id) { padState.id = p.id; loadPadMapping(p.id); $("gamepad").textContent = `${p.id}`; }
  learnStep(p);
  showPad(p, performance.now());
  if (padState.learning) return { x: 0, y: 0, insertion: 0, extension: 0, deadman: false };  // no motion while mapping
  const m = padMapping();
  const axis = (f) => {
    const i = m[f];
    if (!(i >= 0) || i >= p.axes.length) return 0;  // unmapped (-1) or not on this device
    const v = unitRange((p.axes[i] || 0) - (m.centre[i] || 0));
    if (Math.abs(v) < m.deadzone) return 0;
    return m[`inv_${f}`] ? -v : v;
  };
  const dm = p.buttons[m.deadman];
  return { x: axis("x"), y: -axis("y"), insertion: -axis("ins"), extension: -axis("ext"),
           deadman: !!(dm && dm.pressed), source: "gamepad",
           axes: p.axes.slice(0, 16).map(unitRange),
           buttons: p.buttons.slice(0, 32).map((b) => !!b.pressed) };
}

function setupGamepadPanel() {
  document.querySelectorAll("[data-learn]").forEach((b) => { b.onclick = () => startLearning(b.dataset.learn); });
  $("pad-centre").onclick = () => {
    const p = firstPad();
    if (!p) return;
    padState.centre = p.axes.slice();
    $("pad-learn").textContent = "rest centres set";
    savePadMapping();
  };
  document.querySelectorAll("#pad-panel input").forEach((el) => el.addEventListener("change", savePadMapping));
}
