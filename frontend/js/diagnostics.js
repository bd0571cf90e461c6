// Diagnostics: the loop's rate, lag and real-time factor as the cell reports them (GET
// /api/v1/cell: loop_hz achieved over its recent ticks against control_hz, its configured rate),
// and this screen's telemetry (frames, ticks, losses, latency, drawing time). A condition becomes
// the one abnormal flag in the status bar only with hysteresis: it is raised after its figure has
// been past its limit for 2 s, and cleared after the figure has been back past a second, tighter
// limit for 2 s; the flag's text names the figure and its limit.
//
// (The rate is not taken from the ticks' t_s: in simulation consecutive ticks are exactly one
// period apart by construction, so their spacing says nothing about the loop.)

import { num } from "./api.js";
import { store } from "./state.js";
import { cellTicking } from "./status.js";

const $ = (id) => document.getElementById(id);
export const HOLD_MS = 2000;

function pct(arr, q) {
  if (!arr.length) return NaN;
  const s = [...arr].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.floor(q * s.length))];
}

/** A flag with hysteresis: raised once `raise` has held for HOLD_MS, cleared once `clear` has
 * held for HOLD_MS; between the two limits it keeps its state. */
export class Hysteresis {
  constructor(holdMs = HOLD_MS) {
    this.holdMs = holdMs;
    this.on = false;
    this.since = null; // when the condition that would switch it began to hold
  }

  /** `raise`, `clear`: booleans for the figure now (neither: unknown, no change). */
  update(raise, clear, now = performance.now()) {
    const switching = this.on ? clear : raise;
    if (!switching) {
      this.since = null;
      return this.on;
    }
    if (this.since === null) this.since = now;
    if (now - this.since >= this.holdMs) {
      this.on = !this.on;
      this.since = null;
    }
    return this.on;
  }
}

// Each condition: its figure, the limit that raises it and the one that clears it. `value` is
// NaN where the figure does not apply now (then the condition clears).
const CONDITIONS = {
  loopRate: {
    raise: (v, c) => v < 0.95 * c.control_hz,
    clear: (v, c) => v > 0.98 * c.control_hz,
    text: (v, c) => {
      const lim = 0.95 * c.control_hz;
      const d = num(v, 0) === num(lim, 0) ? 1 : 0; // 474.6 against 475.0: not "475, limit 475"
      return `loop rate ${num(v, d)} Hz (limit ${num(lim, d)} Hz)`;
    },
  },
  lag: {
    raise: (v) => v > 20,
    clear: (v) => v < 15,
    text: (v) => `loop lag p99 ${num(v)} ms (limit 20 ms)`,
  },
  rtf: {
    raise: (v) => v < 0.95,
    clear: (v) => v > 0.98,
    text: (v) => `real-time factor ${num(v, 2)} (limit 0.95)`,
  },
  lost: {
    raise: (v) => v > 0,
    clear: (v) => v === 0,
    text: (v) => `${v} frames lost in 10 s (limit 0)`,
  },
  gap: {
    raise: (v) => v > 500,
    clear: (v) => v < 250,
    text: (v) => `frame gap ${num(v, 0)} ms (limit 500 ms)`,
  },
  latency: {
    raise: (v) => v > 250,
    clear: (v) => v < 200,
    text: (v) => `frame latency ${num(v, 0)} ms (limit 250 ms)`,
  },
  drawing: {
    raise: (v) => v > 16,
    clear: (v) => v < 12,
    text: (v) => `trend drawing ${num(v, 0)} ms (limit 16 ms)`,
  },
  telemetry: {
    raise: (v) => v > 0,
    clear: (v) => v === 0,
    text: () => `telemetry ${store.telemetry.state} (limit: live)`,
  },
};

export class Diagnostics {
  constructor(stats, trends, ring) {
    this.stats = stats;
    this.trends = trends;
    this.ring = ring;
    this.lostAt = []; // [wall ms, lost total] to see recent losses
    this.flags = Object.fromEntries(Object.keys(CONDITIONS).map((k) => [k, new Hysteresis()]));
  }

  recentLost() {
    const now = performance.now();
    this.lostAt.push([now, this.stats.lost]);
    while (this.lostAt.length && now - this.lostAt[0][0] > 10000) this.lostAt.shift();
    return this.stats.lost - this.lostAt[0][1];
  }

  /** The condition's flag, updated with the figure now: its text while raised, else null. */
  flag(name, value, c, now) {
    const cond = CONDITIONS[name];
    const known = Number.isFinite(value);
    const on = this.flags[name].update(known && cond.raise(value, c), !known || cond.clear(value, c), now);
    return on ? cond.text(known ? value : NaN, c) : null;
  }

  rows() {
    const now = performance.now();
    const c = store.cell || {};
    const r = this.stats.rates();
    const lost10 = this.recentLost();
    const draw = this.trends.renderMs;
    // The loop's own figures mean something while it ticks (a headless cell that is idle does
    // not, and then keeps its last figures).
    const ticking = store.cell && cellTicking(now);
    const rateOk = ticking && c.control_hz > 0 && c.loop_hz > 0;
    const live = store.telemetry.state === "live";
    const t = this.stats.transitStats();
    const latency = t ? t.p95 : r.latency;
    const rows = [
      ["Loop rate", `${num(c.loop_hz, 0)} Hz achieved over its recent ticks, ${num(c.control_hz, 0)} Hz configured (GET /api/v1/cell); flagged below 95 % for 2 s, cleared above 98 % for 2 s`,
        this.flag("loopRate", rateOk ? c.loop_hz : NaN, c, now)],
      ["Loop lag", `${num(c.lag_ms)} ms now, p99 ${num(c.lag_p99_ms)} ms (10 s)`,
        this.flag("lag", ticking ? c.lag_p99_ms : NaN, c, now)],
      ["Late ticks", `${c.late_ticks ?? "—"}`, null],
      ["Real-time factor", `${num(c.rtf, 3)} (sim time / wall time)`,
        this.flag("rtf", ticking && c.rtf > 0 ? c.rtf : NaN, c, now)],
      ["Telemetry frames", `${num(r.fps)} frames/s, ${num(r.tps, 0)} ticks/s received`, null],
      ["Frames lost", `${this.stats.lost} since the page opened (${lost10} in the last 10 s; gaps in seq)`,
        this.flag("lost", lost10, c, now)],
      ["Ticks dropped by the server", `${this.stats.droppedTicks}`, null],
      ["Longest gap between frames", `${num(r.gapMs, 0)} ms (last 10 s; frames come every ~33 ms)`,
        this.flag("gap", ticking && live ? r.gapMs : NaN, c, now)],
      this.latencyRow(r, t, this.flag("latency", ticking && live ? latency : NaN, c, now)),
      ["Drawing the trends", `p50 ${num(pct(draw, 0.5))} ms, p95 ${num(pct(draw, 0.95))} ms per redraw`,
        this.flag("drawing", draw.length ? pct(draw, 0.95) : NaN, c, now)],
      ["Ticks kept for the trends", `${this.ring.size} of ${this.ring.capacity} (ring buffer)`, null],
    ];
    const tele = this.flag("telemetry", live ? 0 : 1, c, now);
    if (!live) rows.unshift(["Telemetry", store.telemetry.state, tele]);
    return rows;
  }

  /** Measured from the frames' send time where the clocks agree, else estimated. */
  latencyRow(r, t, flagged) {
    if (t) {
      return ["Frame latency", `p50 ${num(t.p50)} ms, p95 ${num(t.p95)} ms, max ${num(t.max)} ms from the server's send to this page (${t.n} frames, last 10 s)`, flagged];
    }
    return ["Frame latency", `${num(r.latency)} ms above the quickest frame of the last 2 s (estimated: the clocks of the server and this screen differ)`, flagged];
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
