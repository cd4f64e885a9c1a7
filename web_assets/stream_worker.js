// The page's WebSocket, read off the page's main thread.
//
// The main thread also runs the 3-D scene (viser's iframe is same-origin, so the same thread),
// the status table, the plot and the input. On a machine without a GPU, beside CPU-bound
// processes, it was starved for tens of seconds; the socket, read there, went unread, the
// server's keepalive ping (uvicorn: every 20 s, 20 s to answer) waited behind the unread
// messages and the server closed the connection (code 1005; the page came back as a new client
// whose lease was stale). Read here, the socket keeps up; flow control (streams.py) still
// bounds what waits for the main thread: a frame counts as received once the page has decoded
// it, a telemetry message once the page has handled it.
//
// Decoding stays on the main thread: decoded here (createImageBitmap in the worker, drawn onto
// an OffscreenCanvas) the operator's image took 134 ms median from capture to drawn against
// 52 ms to its receipt (perf --serve, three Chromium pages), so that was not kept.
//
// Messages from the page: {kind: "start", url}, {kind: "send", text} (a command),
// {kind: "decoded", gen} (a frame), {kind: "handled", gen} (a telemetry message).
// To the page: {kind: "open"}, {kind: "close", code, reason}, {kind: "text", data, gen},
// {kind: "unsent", text} (a command that found no open connection: the page says so),
// {kind: "frame", data, gen} (data: the frame message as the server sent it, transferred;
// gen: the connection's number, which the page's acks name).
"use strict";

const RECONNECT_MS = 1000;
let ws = null, url = "";
let received = 0, telemetryHandled = 0;  // flow control: what this page handled (streams.py)
let generation = 0;  // the connection's: an ack for a message of an earlier one is dropped

function send(text) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return false;
  ws.send(text);
  return true;
}

function ack() {
  send(JSON.stringify({ type: "frames_ack", received, telemetry: telemetryHandled }));
}

function connect() {
  const gen = ++generation;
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
    if (typeof ev.data === "string") postMessage({ kind: "text", data: ev.data, gen });
    else postMessage({ kind: "frame", data: ev.data, gen }, [ev.data]);
  };
}

onmessage = (ev) => {
  const msg = ev.data;
  if (msg.kind === "start") {
    url = msg.url;
    connect();
  } else if (msg.kind === "send") {
    if (!send(msg.text)) postMessage({ kind: "unsent", text: msg.text });
  } else if (msg.kind === "decoded" && msg.gen === generation) {
    received++; ack();
  } else if (msg.kind === "handled" && msg.gen === generation) {
    telemetryHandled++; ack();
  }
};
