// The status panel's error plot, drawn on a canvas of its own (console.js calls it at the
// status table's rate).

// the tracking error over the last 150 measured frames (5 s at 30 Hz), with its axes and the
// maximum permissible error labelled
function drawPlot(c, errors, mpe) {
  const ctx = c.getContext("2d");
  const L = 40, B = 20, T = 8, R = 8, w = c.width - L - R, h = c.height - T - B;
  const top = 120;
  const y = (v) => T + h - (Math.min(v, top) / top) * h, x = (i) => L + (i / 149) * w;
  ctx.fillStyle = "#111"; ctx.fillRect(0, 0, c.width, c.height);
  ctx.font = "11px sans-serif"; ctx.fillStyle = "#aaa"; ctx.strokeStyle = "#333";
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (const v of [0, 30, 60, 90, 120]) {
    ctx.beginPath(); ctx.moveTo(L, y(v)); ctx.lineTo(L + w, y(v)); ctx.stroke();
    ctx.fillText(`${v}`, L - 4, y(v));
  }
  ctx.save(); ctx.translate(10, T + h / 2); ctx.rotate(-Math.PI / 2); ctx.textAlign = "center";
  ctx.fillText("error [px]", 0, 0); ctx.restore();
  ctx.textAlign = "left"; ctx.textBaseline = "top"; ctx.fillText("5 s ago", L, T + h + 4);
  ctx.textAlign = "right"; ctx.fillText("now", L + w, T + h + 4);
  ctx.strokeStyle = "#f33"; ctx.beginPath(); ctx.moveTo(L, y(mpe)); ctx.lineTo(L + w, y(mpe)); ctx.stroke();
  ctx.fillStyle = "#f66"; ctx.textBaseline = "bottom"; ctx.fillText(`MPE ${mpe} px`, L + w, y(mpe) - 2);
  ctx.strokeStyle = "#3f3"; ctx.lineWidth = 1.5; ctx.beginPath();
  const shown = errors.slice(-150), off = 150 - shown.length;
  shown.forEach((v, i) => (i ? ctx.lineTo(x(off + i), y(v)) : ctx.moveTo(x(off + i), y(v))));
  ctx.stroke(); ctx.lineWidth = 1;
}
