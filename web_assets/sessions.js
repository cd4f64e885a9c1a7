// Sessions: record the live console, list recordings, replay one (read-only) with the same views.
"use strict";

const sessions = { replay: null };

function replaying() { return !!sessions.replay; }

function onReply(msg) {
  if (msg.type === "ack" && msg.command === "record_start") addEvent(`recording to ${msg.file}`);
  if (msg.type === "ack" && msg.command === "record_stop") { addEvent(`saved ${msg.file}`); refreshSessions(); }
  if (msg.type === "ack" && msg.replay) showReplay(msg.replay);
  if (msg.type === "ack" && msg.command === "replay_close") showReplay(null);
}

function showReplay(r) {
  sessions.replay = r;
  $("replay-bar").hidden = !r;
  const banner = $("replay-banner");
  banner.hidden = !r;
  if (!r) return;
  banner.textContent = `REPLAY ${r.file} (read-only)`;
  const seek = $("replay-seek");
  seek.max = r.duration_s.toFixed(2);
  if (!sessions.dragging) seek.value = r.position_s.toFixed(2);
  $("replay-time").textContent = `${r.position_s.toFixed(1)} / ${r.duration_s.toFixed(1)} s`;
  $("replay-play").textContent = r.playing ? "Pause" : "Play";
}

function onTelemetry(t) {
  if (t.replay) {
    showReplay(t.replay);
    const q = (t.q || []).map((v) => (v * 1e3).toFixed(2)).join(", ");
    $("replay-pose").textContent = `q [mm] ${q}`;
  } else if (sessions.replay && !t.replay) {
    showReplay(null);
  }
}

async function refreshSessions() {
  const r = await (await fetch(withToken("/api/sessions"))).json();
  const rec = r.recording;
  $("recording").textContent = rec.recording ? `recording ${rec.file} (${rec.written} messages, ${rec.dropped} dropped)` : "not recording";
  $("record").textContent = rec.recording ? "\u25A0 Stop recording" : "\u25CF Record";
  $("record").dataset.recording = rec.recording ? "1" : "";
  $("sessions").innerHTML = r.sessions.map((s) =>
    `<tr><td>${esc(s.start || "?")}</td><td>${esc(s.duration_s ?? "-")} s</td><td>${esc(s.size_mb ?? "-")} MB</td>` +
    `<td>${esc(s.scenario)}</td><td>${esc(s.note || (s.error ? "damaged: " + s.error : ""))}</td>` +
    `<td><button data-open="${esc(s.file)}" ${s.complete ? "" : "disabled"}>Open</button></td></tr>`).join("");
  document.querySelectorAll("[data-open]").forEach((b) => {
    b.onclick = () => send({ type: "replay_open", file: b.dataset.open });
  });
}

function setupSessions() {
  $("record").onclick = async () => {
    send({ type: $("record").dataset.recording ? "record_stop" : "record_start", note: undefined });
    setTimeout(refreshSessions, 300);
  };
  $("note-add").onclick = () => { send({ type: "record_note", text: $("note").value }); $("note").value = ""; };
  $("sessions-refresh").onclick = refreshSessions;
  $("replay-play").onclick = () => send({ type: "replay_control", play: !sessions.replay.playing });
  $("replay-speed").onchange = (e) => send({ type: "replay_control", speed: Number(e.target.value) });
  const seek = $("replay-seek");
  seek.oninput = () => { sessions.dragging = true; };
  seek.onchange = () => { sessions.dragging = false; send({ type: "replay_control", seek_s: Number(seek.value) }); };
  $("replay-close").onclick = () => send({ type: "replay_close" });
  refreshSessions();
  setInterval(() => { if ($("record").dataset.recording) refreshSessions(); }, 2000);
}
setupSessions();
