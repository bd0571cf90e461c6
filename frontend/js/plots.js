// Live trends at the full control rate. Every tick the frames carry is in the ring; each pixel
// column is drawn as the min/max envelope of its ticks (two uPlot series and a band between them),
// so a one-tick spike survives without drawing tens of thousands of points. Limit lines and the
// normal band are drawn on the plot; the legend gives units and the value under the cursor.

import uPlot from "../vendor/uplot-1.6.32/uPlot.esm.js";
import { num } from "./api.js";
import { drawBand, drawLimits } from "./guides.js";

// The safety limits the controller runs with, from GET /api/v1/safety/limits once signed in
// (main.js calls setLimits with its answer). Until it answers, or on a server without the route,
// the defaults of controller/safety.py's SafetyLimits (max_force_n, max_speed_m_s) stand in.
export const LIMITS = {
  force_n: 80,
  speed_m_s: 0.2,
  served: false, // true once the route has answered
  source: "controller/safety.py defaults until GET /api/v1/safety/limits answers",
};

/** The route's answer ({max_force_n, max_speed_m_s, ...}) replaces the fallback. */
export function setLimits(data) {
  if (!data || !Number.isFinite(data.max_force_n) || !Number.isFinite(data.max_speed_m_s)) return false;
  LIMITS.force_n = data.max_force_n;
  LIMITS.speed_m_s = data.max_speed_m_s;
  LIMITS.served = true;
  LIMITS.source = "GET /api/v1/safety/limits";
  return true;
}

const SRC = {
  fh: { label: "F_h", hue: "--tr-fh" },
  fint: { label: "F_int", hue: "--tr-fint" },
  fenv: { label: "F_env", hue: "--tr-fenv" },
};
const DASH = { x: [], y: [8, 4], z: [2, 3] };
const PALETTE = {
  light: { fh: "#2f5d9a", fint: "#6a6a6a", fenv: "#8a5a1c", one: "#33476a" },
  dark: { fh: "#8fb0e0", fint: "#b0b0ac", fenv: "#d9a866", one: "#b8c8e6" },
};

const css = (name) => getComputedStyle(document.documentElement).getPropertyValue(name).trim();
const theme = () => (document.documentElement.dataset.theme === "dark" ? "dark" : "light");

const speed = (d, p) => Math.hypot(d.vel_x[p], d.vel_y[p], d.vel_z[p]);
const fenvN = (d, p) => -d.fenv_z[p];

// The time axis's labels are drawn under the last chart only (the charts share one window and one
// cursor): the other charts keep its grid lines and give their height to the plot.
const X_AXIS_PX = 30;

/** One trend chart: signals, unit, limits, a normal band. */
class Trend {
  /** `xAxis`: draw the time axis's labels under this chart. */
  constructor(parent, spec, ring, xAxis = true) {
    this.spec = spec;
    this.ring = ring;
    this.xAxis = xAxis;
    this.env = null;
    this.t0 = 0;
    this.t1 = 1;
    this.h = spec.height || 150; // the plot's height in CSS px, set by Trends.resize
    this.el = document.createElement("div");
    this.el.className = "plot-wrap";
    this.el.id = `plot-${spec.id}`;
    // One line for the title, the OVER LIMIT flag and the legend; the note (limits, band) under it.
    this.top = document.createElement("div");
    this.top.className = "plot-top";
    this.title = document.createElement("span");
    this.title.className = "plot-title";
    this.legend = document.createElement("span");
    this.legend.className = "plot-legend";
    this.top.append(this.title, this.legend);
    this.noteEl = document.createElement("div");
    this.noteEl.className = "plot-note small";
    this.box = document.createElement("div");
    this.el.append(this.top, this.noteEl, this.box);
    parent.append(this.el);
    this.cursorIdx = null;
    this._build();
  }

  /** Height of everything but the plot (title, legend, note, padding, margin), in CSS px. */
  chrome() {
    const cs = getComputedStyle(this.el);
    return this.el.offsetHeight - this.box.offsetHeight + parseFloat(cs.marginTop) + parseFloat(cs.marginBottom);
  }

  destroy() {
    if (this.u) this.u.destroy();
    this.el.remove();
  }

  _build() {
    const s = this.spec;
    const pal = PALETTE[theme()];
    const axisColor = css("--plot-axis");
    const grid = css("--plot-grid");
    const series = [{}];
    // The envelope between a signal's min and max is filled by _drawFill, one plain polygon per
    // run of columns: uPlot's own bands clip to each series' path, which costs several times
    // more to raster without a GPU.
    const fills = [];
    this.fills = fills;
    s.signals.forEach((sig, i) => {
      const color = pal[sig.color] || pal.one;
      const base = { stroke: color, width: 1.5, dash: sig.dash || [], points: { show: false }, spanGaps: false };
      series.push({ ...base, label: `${sig.label} max` });
      series.push({ ...base, label: `${sig.label} min` });
      fills.push(`${color}55`);
    });
    const self = this;
    const width = Math.max(200, this.el.clientWidth - 14);
    const xAxis = this.xAxis
      ? { stroke: axisColor, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid }, size: X_AXIS_PX,
        values: (u, vals) => vals.map((v) => v.toFixed(v % 1 ? 1 : 0)) }
      : { stroke: axisColor, grid: { stroke: grid, width: 1 }, ticks: { show: false }, size: 4,
        values: (u, vals) => vals.map(() => "") };
    const opts = {
      width,
      height: this.h,
      legend: { show: false },
      cursor: { sync: { key: "trends" }, drag: { x: false, y: false }, points: { show: false } },
      scales: {
        x: { time: false, auto: false, range: () => [self.t0, self.t1] },
        y: { auto: true, range: s.yRange },
      },
      axes: [
        xAxis,
        { stroke: axisColor, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid }, size: 56,
          label: s.unit, labelSize: 18 },
      ],
      series,
      hooks: {
        drawAxes: [(u) => { self._drawBand(u); self._drawFill(u); }],
        draw: [(u) => self._drawLimits(u)],
        setCursor: [(u) => { self.cursorIdx = u.cursor.idx; self._legend(); }],
      },
    };
    const empty = [[0], ...s.signals.flatMap(() => [[null], [null]])];
    this.u = new uPlot(opts, empty, this.box);
    this._touch();
    this._legend();
  }

  _touch() {
    // uPlot follows the mouse; a touch screen moves the same cursor.
    const over = this.u.over;
    const move = (ev) => {
      const t = ev.touches[0];
      if (!t) return;
      const r = over.getBoundingClientRect();
      this.u.setCursor({ left: t.clientX - r.left, top: t.clientY - r.top });
      ev.preventDefault();
    };
    over.addEventListener("touchstart", move, { passive: false });
    over.addEventListener("touchmove", move, { passive: false });
  }

  resize(width, height = this.h) {
    this.h = height;
    this.u.setSize({ width: Math.max(200, width), height });
  }

  get bins() {
    return Math.max(50, Math.round(this.u.bbox.width / (window.devicePixelRatio || 1)));
  }

  render(t0, t1) {
    this.t0 = t0;
    this.t1 = t1;
    const sigs = this.spec.signals.map((x) => x.value);
    this.env = this.ring.envelope(sigs, t0, t1, this.bins, this.env);
    const data = [this.env.x];
    for (let i = 0; i < sigs.length; i++) data.push(this.env.hi[i], this.env.lo[i]);
    this.u.setData(data, true);
    this._legend();
  }

  /** The latest non-empty column, or the one under the cursor. */
  _col() {
    if (!this.env) return -1;
    if (this.cursorIdx !== null && this.cursorIdx !== undefined && this.cursorIdx >= 0) return this.cursorIdx;
    const hi = this.env.hi[0];
    for (let b = hi.length - 1; b >= 0; b--) if (hi[b] !== null) return b;
    return -1;
  }

  _legend() {
    const s = this.spec;
    const b = this._col();
    const pal = PALETTE[theme()];
    const at = b >= 0 && this.env ? this.env.x[b] : null;
    let over = false;
    const parts = s.signals.map((sig, i) => {
      const lo = b >= 0 && this.env ? this.env.lo[i][b] : null;
      const hi = b >= 0 && this.env ? this.env.hi[i][b] : null;
      if (s.limit !== undefined && hi !== null && Math.abs(hi) > s.limit) over = true;
      if (s.limit !== undefined && lo !== null && Math.abs(lo) > s.limit) over = true;
      const val = lo === null ? "—" : Math.abs(hi - lo) < 10 ** -s.digits ? num(hi, s.digits) : `${num(lo, s.digits)} … ${num(hi, s.digits)}`;
      const color = pal[sig.color] || pal.one;
      const dash = (sig.dash || []).length ? `border-top:3px ${sig.dash[0] > 4 ? "dashed" : "dotted"} ${color};height:0` : `background:${color}`;
      return `<span><span class="sw" style="${dash}"></span>${sig.label} <b>${val}</b> ${s.unit}</span>`;
    });
    const when = at === null ? "" : `<span>${this.cursorIdx !== null && this.cursorIdx >= 0 ? "at" : "now"} t = ${at.toFixed(2)} s</span>`;
    // Written only when they change: an unchanged innerHTML still costs a parse, a style pass
    // and a layout, on every redraw.
    const legend = parts.join("") + when;
    if (legend !== this._legendHtml) { this.legend.innerHTML = legend; this._legendHtml = legend; }
    const flag = over ? ` <span class="abn-high over-limit">OVER LIMIT</span>` : "";
    const title = `<b>${s.title}</b>${flag}`;
    if (title !== this._titleHtml) { this.title.innerHTML = title; this._titleHtml = title; }
    const note = s.note || "";
    if (note !== this.noteEl.textContent) this.noteEl.textContent = note;
  }

  _drawBand(u) {
    drawBand(u, this.spec.band && this.spec.band());
  }

  _drawFill(u) {
    const env = this.env;
    if (!env) return;
    const ctx = u.ctx;
    const n = env.x.length;
    const xs = new Float64Array(n);
    for (let b = 0; b < n; b++) xs[b] = u.valToPos(env.x[b], "x", true);
    ctx.save();
    for (let i = 0; i < this.fills.length; i++) {
      const hi = env.hi[i];
      const lo = env.lo[i];
      ctx.fillStyle = this.fills[i];
      ctx.beginPath();
      let b = 0;
      while (b < n) {
        while (b < n && hi[b] === null) b++;
        const start = b;
        while (b < n && hi[b] !== null) b++;
        if (b - start < 2) continue;
        ctx.moveTo(xs[start], u.valToPos(hi[start], "y", true));
        for (let k = start + 1; k < b; k++) ctx.lineTo(xs[k], u.valToPos(hi[k], "y", true));
        for (let k = b - 1; k >= start; k--) ctx.lineTo(xs[k], u.valToPos(lo[k], "y", true));
        ctx.closePath();
      }
      ctx.fill();
    }
    ctx.restore();
  }

  _drawLimits(u) {
    const lim = this.spec.limit;
    if (lim === undefined) return;
    drawLimits(u, (this.spec.symmetric ? [lim, -lim] : [lim]).map((v) => ({ y: v, label: `limit ${v} ${this.spec.unit}` })));
  }
}

/** The set of trends, the window, pause and scrub. */
export class Trends {
  constructor(root, ring, ctx) {
    this.root = root;
    this.ring = ring;
    this.ctx = ctx; // {band: {fenvN: () => [lo, hi] | null, mu: ..., speed: ...}, notes}
    this.windowS = 10;
    this.paused = false;
    this.viewEnd = 0;
    this.sources = ["fh", "fenv"];
    this.axes = ["x", "z"];
    this.charts = [];
    this.pending = []; // the charts of the round being redrawn, one per animation frame
    this.roundEnd = 0; // the instant the round draws up to
    this.dirty = true;
    this.lastRender = 0;
    this.renderMs = [];
    // A chart's title, legend or note that wraps onto another line changes what is left for the
    // plots: they are fitted again (the root's own size is the layout's, not its content's).
    this.heads = new ResizeObserver(() => this._fitSoon());
    this.build();
    new ResizeObserver(() => this.resize()).observe(root);
  }

  _fitSoon() {
    if (this._fitting) return;
    this._fitting = true;
    requestAnimationFrame(() => { this._fitting = false; this.resize(); });
  }

  specs() {
    const forces = [];
    for (const src of this.sources) {
      for (const ax of this.axes) {
        forces.push({ label: `${SRC[src].label},${ax}`, value: `${src}_${ax}`, color: src, dash: DASH[ax] });
      }
    }
    const b = this.ctx.band;
    const specs = [];
    if (forces.length) {
      specs.push({ id: "forces", title: "Forces per axis", unit: "N", digits: 1, signals: forces, limit: LIMITS.force_n,
        symmetric: true, band: b.forces, note: this.ctx.notes.forces(), height: 170 });
    }
    specs.push({ id: "fenvn", title: "Pressing force F_env,n", unit: "N", digits: 1,
      signals: [{ label: "F_env,n", value: fenvN, color: "fenv" }], limit: LIMITS.force_n,
      yRange: (u, min, max) => [Math.min(0, min), Math.max(LIMITS.force_n * 1.1, max)],
      band: b.fenvN, note: this.ctx.notes.fenvN(), height: 150 });
    specs.push({ id: "speed", title: "Speed |v|", unit: "m/s", digits: 3,
      signals: [{ label: "|v|", value: speed, color: "one" }], limit: LIMITS.speed_m_s,
      yRange: (u, min, max) => [0, Math.max(LIMITS.speed_m_s * 1.1, max)],
      band: b.speed, note: this.ctx.notes.speed(), height: 120 });
    specs.push({ id: "mu", title: "Friction μ", unit: "", digits: 2,
      signals: [{ label: "μ", value: "mu", color: "one" }],
      yRange: (u, min, max) => [0, Math.max(1.5, max)], band: b.mu, note: this.ctx.notes.mu(), height: 120 });
    return specs;
  }

  build() {
    for (const c of this.charts) { this.heads.unobserve(c.top); this.heads.unobserve(c.noteEl); c.destroy(); }
    const specs = this.specs();
    this.charts = specs.map((s, i) => new Trend(this.root, s, this.ring, i === specs.length - 1));
    for (const c of this.charts) { this.heads.observe(c.top); this.heads.observe(c.noteEl); }
    this.pending = [];
    this.resize();
  }

  /** Every chart as wide as the root, and the root's height shared among them in proportion to
   * their specs' heights (the time axis's labels go to the last one): the trends fill their box
   * at every screen size, and the page does not scroll. While the view is hidden nothing is
   * measured; the root's observer fits them when it shows again. */
  resize() {
    const w = this.root.clientWidth - 14;
    const H = this.root.clientHeight;
    if (this.root.clientWidth > 0 && H > 0 && this.charts.length) {
      const chrome = this.charts.reduce((a, c) => a + c.chrome(), 0);
      const axis = this.charts[this.charts.length - 1].xAxis ? X_AXIS_PX : 0;
      const room = Math.max(0, H - chrome - axis - 2);
      const weight = this.charts.reduce((a, c) => a + (c.spec.height || 150), 0);
      for (const c of this.charts) {
        const h = Math.max(36, Math.floor((room * (c.spec.height || 150)) / weight)) + (c.xAxis ? axis : 0);
        c.resize(w, h);
      }
    }
    this.dirty = true;
  }

  setSelection(sources, axes) {
    this.sources = sources;
    this.axes = axes;
    this.build();
  }

  setWindow(s) {
    this.windowS = s;
    this.dirty = true;
  }

  pause() {
    this.paused = true;
    this.viewEnd = this.ring.last();
    this.dirty = true;
  }

  resume() {
    this.paused = false;
    this.dirty = true;
  }

  /** Scrub while paused: f in [0, 1] over what the ring still holds. */
  scrub(f) {
    const [lo, hi] = this.scrubRange();
    this.viewEnd = lo + f * (hi - lo);
    this.dirty = true;
  }

  scrubRange() {
    const first = this.ring.first();
    const last = this.ring.last();
    return [Math.min(last, first + this.windowS), last];
  }

  /** Called every animation frame: redraws at most one chart and says whether it drew. Drawing
   * every chart in one frame costs their script and, heavier on a machine without a GPU, the
   * raster of all their canvases at that frame's commit; one per frame keeps each frame short.
   * The charts behind are redrawn in rounds, every chart of a round up to the same instant, so
   * their time axes agree; a round takes a frame per chart. */
  frame() {
    if (!this.ring.size) return false;
    if (!this.pending.length) {
      const stale = this.charts.filter((c) => c.stale);
      if (!stale.length) return false;
      for (const c of stale) c.stale = false;
      this.pending = stale;
      this.roundEnd = this.paused ? this.viewEnd : this.ring.last();
    }
    const c = this.pending.shift();
    const t0 = performance.now();
    c.render(this.roundEnd - this.windowS, this.roundEnd);
    this.renderMs.push(performance.now() - t0);
    if (this.renderMs.length > 300) this.renderMs.shift();
    return true;
  }

  /** Every chart is to be redrawn (new data, a new window, pause, scrub, a new size). */
  set dirty(v) {
    if (v) for (const c of this.charts || []) c.stale = true;
  }

  get dirty() {
    return (this.pending || []).length > 0 || (this.charts || []).some((c) => c.stale);
  }

  /** New data arrived; the charts follow it unless paused. */
  touch() {
    if (!this.paused) this.dirty = true;
  }

  /** Notes and bands changed (a new surface, new demonstrations). */
  refreshNotes() {
    const specs = this.specs();
    for (const c of this.charts) {
      const s = specs.find((x) => x.id === c.spec.id);
      if (s) c.spec.note = s.note;
      c._legend(); // the note shows at once (its height is observed: the plots are fitted again)
    }
    this.dirty = true;
  }
}
