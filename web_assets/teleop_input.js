// The operator's input: the keyboard map, the teleop message made from the keyboard, the
// gamepad (gamepad.js) or the on-screen jog buttons, and the timer that sends it. Plain JS,
// loaded before console.js, whose state, $, send and replaying it uses when called.
"use strict";

// The keyboard map, the one place it is written (the page's hint is made from it). The deadman
// is Shift: no browser reserves Shift with these keys (Ctrl+W closes the tab, Ctrl+D bookmarks),
// and no Ctrl / Alt / Meta chord moves the robot.
const KEYMAP = {
  deadman: ["Shift", "Shift"], right: ["ArrowRight", "→"], left: ["ArrowLeft", "←"],
  up: ["ArrowUp", "↑"], down: ["ArrowDown", "↓"], insert: ["w", "W"], pullBack: ["s", "S"],
  extend: ["e", "E"], withdraw: ["d", "D"], estop: [" ", "Space"],
};
const held = (name) => state.keys.has(KEYMAP[name][0]);

function keyHint() {
  const K = (name) => `<kbd>${KEYMAP[name][1]}</kbd>`;
  return `Hold ${K("deadman")} for motion (or a pedal key, or the deadman button): ` +
    `${K("left")}${K("right")}${K("up")}${K("down")} move the view, ${K("insert")}/${K("pullBack")} ` +
    `insertion, ${K("extend")}/${K("withdraw")} extension; ${K("estop")} is E-STOP. ` +
    "Released for 0.5 s, the robot goes to HOLD.";
}

function teleopInput() {
  const pad = readGamepad();
  const key = { x: (held("right") ? 1 : 0) - (held("left") ? 1 : 0),
                y: (held("up") ? 1 : 0) - (held("down") ? 1 : 0),
                insertion: (held("insert") ? 1 : 0) - (held("pullBack") ? 1 : 0),
                extension: (held("extend") ? 1 : 0) - (held("withdraw") ? 1 : 0),
                deadman: held("deadman") || state.deadmanButton,
                source: state.deadmanButton ? "screen" : "keyboard" };
  if (state.jog) return { type: "teleop", x: 0, y: 0, insertion: 0, extension: 0, ...state.jog,
                          deadman: true, speed: Number($("speed").value),
                          steering_mode: Number($("steer").value), source: "screen" };
  const padMoved = pad && Math.abs(pad.x) + Math.abs(pad.y) + Math.abs(pad.insertion) + Math.abs(pad.extension) > 0;
  const src = pad && (pad.deadman || padMoved) ? pad : key;
  const raw = src === pad ? { axes: pad.axes, buttons: pad.buttons } : {};
  return { type: "teleop", x: unitRange(src.x), y: unitRange(src.y), insertion: unitRange(src.insertion),
           extension: unitRange(src.extension || 0), deadman: !!src.deadman,
           speed: Number($("speed").value), steering_mode: Number($("steer").value),
           source: src.source, ...raw };
}

// Operator input goes out on its own timer, not with the drawing: a page whose drawing is slow
// (software rendering on a busy machine draws a few frames a second) still sends fresh input
// every 40 ms while moving, well inside the backend's 250 ms deadman timeout.
const TELEOP_SEND_MS = 40;
function sendTeleop() {
  const input = teleopInput();
  const moving = input.deadman && (input.x || input.y || input.insertion || input.extension);
  if (!replaying() && (moving || state.wasMoving)) send(input);  // the last one says "stopped"
  state.wasMoving = moving;
}
