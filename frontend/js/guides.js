// What the trends and the recorded runs' charts draw behind their data, one way for both: the
// normal band, and the limit lines with their labels (uPlot draw hooks, in canvas pixels).

const css = (name) => getComputedStyle(document.documentElement).getPropertyValue(name).trim();

/** The band [lo, hi], clipped to the plotting area: a band wider than the scale must not paint
 * over the axes. */
export function drawBand(u, band) {
  if (!band) return;
  const y0 = u.valToPos(band[0], "y", true);
  const y1 = u.valToPos(band[1], "y", true);
  const top = Math.max(u.bbox.top, Math.min(y0, y1));
  const bottom = Math.min(u.bbox.top + u.bbox.height, Math.max(y0, y1));
  if (bottom <= top) return;
  const ctx = u.ctx;
  ctx.save();
  ctx.fillStyle = css("--band");
  ctx.fillRect(u.bbox.left, top, u.bbox.width, bottom - top);
  ctx.restore();
}

/** Dashed limit lines [{y, label}]; one off the scale is not drawn (the plot's note names it). */
export function drawLimits(u, lines) {
  if (!lines || !lines.length) return;
  const ctx = u.ctx;
  const dpr = window.devicePixelRatio || 1;
  const [ymin, ymax] = [u.scales.y.min, u.scales.y.max];
  ctx.save();
  ctx.strokeStyle = css("--limit");
  ctx.fillStyle = css("--limit");
  ctx.lineWidth = 2 * dpr;
  ctx.setLineDash([10 * dpr, 5 * dpr]);
  ctx.font = `${14 * dpr}px system-ui, sans-serif`;
  ctx.textAlign = "left";
  ctx.textBaseline = "alphabetic";
  for (const { y: v, label } of lines) {
    if (v < ymin || v > ymax) continue;
    const y = u.valToPos(v, "y", true);
    ctx.beginPath();
    ctx.moveTo(u.bbox.left, y);
    ctx.lineTo(u.bbox.left + u.bbox.width, y);
    ctx.stroke();
    ctx.fillText(label, u.bbox.left + 6 * dpr, y + (v > 0 ? 16 : -6) * dpr);
  }
  ctx.restore();
}
