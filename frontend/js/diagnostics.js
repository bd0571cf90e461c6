// Diagnostics: the loop's rate, lag and real-time factor as the server reports them, and this
// screen's telemetry (frames, ticks, losses, latency, drawing time). Anything outside its normal
// range becomes the one abnormal flag in the status bar.

import { num } from "./api.js";
import { store } from "./state.js";

const $ = (id) => document.getElementById(id);

function pct(arr, q) {
  if (!arr.length) return NaN;
  const s = [...arr].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.floor(q * s.length))];
}

export class Diagnostics {
  constructor(stats, trends, ring) {
    this.stats = stats;
    this.trends = trends;
    this.ring = ring;
    this.lostAt = []; // [wall ms, lost total] to see recent losses
    this.frameMs = []; // main-thread time between animation frames (p95 here)
  }

  /** The control rate from the ticks themselves (median tick spacing). */
  controlHz() {
    const n = this.ring.size;
    if (n < 20) return NaN;
    const d = [];
    for (let i = n - 11; i < n - 1; i++) d.push(this.ring.get("t_s", i + 1) - this.ring.get("t_s", i));
    const m = pct(d, 0.5);
    return m > 0 ? 1 / m : NaN;
  }

  recentLost() {
    const now = performance.now();
    this.lostAt.push([now, this.stats.lost]);
    while (this.lostAt.length && now - this.lostAt[0][0] > 10000) this.lostAt.shift();
    return this.stats.lost - this.lostAt[0][1];
  }

  rows() {
    const c = store.cell || {};
    const r = this.stats.rates();
    const hz = this.controlHz();
    const lost10 = this.recentLost();
    const draw = this.trends.renderMs;
    const rows = [
      ["Loop rate", `${num(c.loop_hz, 0)} Hz achieved (ticks ${num(hz, 0)} Hz apart)`,
        Number.isFinite(hz) && c.loop_hz < 0.95 * hz && c.loop_hz > 0 ? `loop rate ${num(c.loop_hz, 0)} Hz below ${num(hz, 0)} Hz` : null],
      ["Loop lag", `${num(c.lag_ms)} ms now, p99 ${num(c.lag_p99_ms)} ms (10 s)`,
        c.lag_p99_ms > 20 ? `loop lag p99 ${num(c.lag_p99_ms)} ms` : null],
      ["Late ticks", `${c.late_ticks ?? "—"}`, null],
      ["Real-time factor", `${num(c.rtf, 3)} (sim time / wall time)`,
        c.rtf > 0 && c.rtf < 0.95 ? `real-time factor ${num(c.rtf, 2)}` : null],
      ["Telemetry frames", `${num(r.fps)} frames/s, ${num(r.tps, 0)} ticks/s received`, null],
      ["Frames lost", `${this.stats.lost} since the page opened (${lost10} in the last 10 s; gaps in seq)`,
        lost10 > 0 ? `${lost10} telemetry frames lost` : null],
      ["Ticks dropped by the server", `${this.stats.droppedTicks}`, null],
      ["Longest gap between frames", `${num(r.gapMs, 0)} ms (last 10 s; frames come every ~33 ms)`,
        r.gapMs > 500 ? `telemetry stalled ${num(r.gapMs, 0)} ms` : null],
      this.latencyRow(r),
      ["Drawing the trends", `p50 ${num(pct(draw, 0.5))} ms, p95 ${num(pct(draw, 0.95))} ms per redraw`,
        pct(draw, 0.95) > 16 ? `trend drawing p95 ${num(pct(draw, 0.95), 0)} ms` : null],
      ["Ticks kept for the trends", `${this.ring.size} of ${this.ring.capacity} (ring buffer)`, null],
    ];
    if (store.telemetry.state !== "live") rows.unshift(["Telemetry", store.telemetry.state, `telemetry ${store.telemetry.state}`]);
    return rows;
  }

  /** Measured from the frames' send time where the clocks agree, else estimated. */
  latencyRow(r) {
    const t = this.stats.transitStats();
    if (t) {
      return ["Frame latency", `p50 ${num(t.p50)} ms, p95 ${num(t.p95)} ms, max ${num(t.max)} ms from the server's send to this page (${t.n} frames, last 10 s)`,
        t.p95 > 250 ? `frame latency p95 ${num(t.p95, 0)} ms` : null];
    }
    return ["Frame latency", `${num(r.latency)} ms above the quickest frame of the last 2 s (estimated: the clocks of the server and this screen differ)`,
      r.latency > 250 ? `frame latency ${num(r.latency, 0)} ms` : null];
  }

  issues() {
    return this.rows().map((r) => r[2]).filter(Boolean);
  }

  render() {
    const body = $("diag-table").querySelector("tbody");
    body.innerHTML = this.rows().map(([k, v, bad]) =>
      `<tr><td>${k}</td><td class="num">${bad ? `<span class="abn-med">${bad}</span><br>` : ""}${v}</td></tr>`).join("");
  }
}
