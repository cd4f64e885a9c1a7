// The page's WebSocket and its camera images, off the page's main thread.
//
// The main thread also runs the 3-D scene (viser's iframe is same-origin, so the same thread),
// the status table, the plot and the input. On a machine without a GPU the scene's software
// rendering keeps that thread busy for most of every frame, and an image that arrived waited
// behind it. Here the socket is read, each JPEG decoded and drawn onto its camera's canvas
// (an OffscreenCanvas the page handed over) without the main thread: the image reaches the
// screen however busy the page is. Text messages (telemetry, replies) go on to the page.
//
// Messages from the page: {kind: "start", url, canvases: {cam: OffscreenCanvas}},
// {kind: "send", text} (a command), {kind: "handled"} (a telemetry message was handled).
// To the page: {kind: "open"}, {kind: "close", code, reason}, {kind: "text", data},
// {kind: "frame", cam, latency_s} (drawn; latency from capture to drawn, same clock).
"use strict";

const CAMS = ["inner", "sheath"];  // the first byte of a frame message (streams.py)
const RECONNECT_MS = 1000;
let ws = null, url = "", contexts = {};
let received = 0, telemetryHandled = 0;  // flow control: what this page handled (streams.py)

function send(text) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(text);
}

function ack() {
  send(JSON.stringify({ type: "frames_ack", received, telemetry: telemetryHandled }));
}

async function onFrame(data) {
  const cam = CAMS[new Uint8Array(data, 0, 1)[0]];
  const captured = new DataView(data, 1, 8).getFloat64(0, true);
  let bitmap = null;
  try {
    bitmap = await createImageBitmap(new Blob([new Uint8Array(data, 9)], { type: "image/jpeg" }));
  } catch (err) {  // not decodable: nothing to draw, the next one may be
    bitmap = null;
  } finally {  // decoded (or not decodable): the server may send the next one
    received++; ack();
  }
  if (!bitmap || !contexts[cam]) return;
  contexts[cam].transferFromImageBitmap(bitmap);  // shown at the next compositor frame
  postMessage({ kind: "frame", cam, latency_s: Date.now() / 1000 - captured });
}

function connect() {
  ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => {
    received = 0; telemetryHandled = 0;
    postMessage({ kind: "open" });
    ack();  // a few frames and telemetry messages in flight, no queue behind them
  };
  ws.onclose = (ev) => {  // the close code says who ended it (1006: the link dropped)
    postMessage({ kind: "close", code: ev.code, reason: ev.reason });
    setTimeout(connect, RECONNECT_MS);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") postMessage({ kind: "text", data: ev.data });
    else onFrame(ev.data);
  };
}

onmessage = (ev) => {
  const msg = ev.data;
  if (msg.kind === "start") {
    url = msg.url;
    for (const [cam, canvas] of Object.entries(msg.canvases)) {
      contexts[cam] = canvas.getContext("bitmaprenderer");
    }
    connect();
  } else if (msg.kind === "send") {
    send(msg.text);
  } else if (msg.kind === "handled") {
    telemetryHandled++; ack();
  }
};
