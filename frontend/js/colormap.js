// The top view of the path coloured by F_env,n (the thesis's Fig. 3.2a) over the workpiece's ink
// map. Two layers: the ink (redrawn when a new map arrives) and the path (each new point drawn
// once onto its own canvas), so memory stays bounded however long a run lasts.

// A perceptual sequential colormap (viridis, 9 stops), for data, not for alarms.
const STOPS = [
  [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
  [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
];

export function colour(f) {
  // The darkest eighth is left out: it would vanish against the ink.
  const x = (0.12 + 0.88 * Math.max(0, Math.min(1, f))) * (STOPS.length - 1);
  const i = Math.min(STOPS.length - 2, Math.floor(x));
  const a = STOPS[i];
  const b = STOPS[i + 1];
  const u = x - i;
  return `rgb(${Math.round(a[0] + (b[0] - a[0]) * u)},${Math.round(a[1] + (b[1] - a[1]) * u)},${Math.round(a[2] + (b[2] - a[2]) * u)})`;
}

const css = (name) => getComputedStyle(document.documentElement).getPropertyValue(name).trim();

export class ForceMap {
  /** @param {HTMLElement} root  an element holding a canvas and a .scale div */
  constructor(root, opts = {}) {
    this.root = root;
    this.canvas = root.querySelector("canvas");
    this.size = this.canvas.width;
    this.maxN = opts.maxN || 20; // the colour scale's top, N
    this.limitN = opts.limitN || 80;
    this.ink = document.createElement("canvas");
    this.path = document.createElement("canvas");
    for (const c of [this.ink, this.path]) { c.width = this.size; c.height = this.size; }
    // The view: the workpiece frame, centred on the marked circle (0.15 m default half-width).
    this.cx = 0;
    this.cy = 0;
    this.half = 0.15;
    this.last = null;
    this.points = 0;
    this.inkMap = null;
    this.dirty = true;
    this._scale();
  }

  _scale() {
    const scale = this.root.querySelector(".scale");
    if (!scale) return;
    const bar = document.createElement("canvas");
    bar.width = 200;
    bar.height = 14;
    const g = bar.getContext("2d");
    for (let i = 0; i < 200; i++) { g.fillStyle = colour(i / 199); g.fillRect(i, 0, 1, 14); }
    scale.innerHTML = "";
    const lo = document.createElement("span");
    lo.textContent = "F_env,n 0 N";
    const hi = document.createElement("span");
    hi.textContent = `≥ ${this.maxN} N (limit ${this.limitN} N: ▲ red ring)`;
    scale.append(lo, bar, hi);
  }

  /** A new pressing-force limit (N): the red rings and the scale's words follow it. */
  setLimit(n) {
    this.limitN = n;
    this._scale();
    this.dirty = true;
  }

  /** World (workpiece frame, m) to canvas pixels. */
  px(x, y) {
    const s = this.size / (2 * this.half);
    return [(x - this.cx + this.half) * s, (this.cy + this.half - y) * s];
  }

  /** Frame the view on a centre and a half-width (m); clears the path. */
  frameOn(cx, cy, half) {
    this.cx = cx;
    this.cy = cy;
    this.half = half;
    this.clearPath();
    if (this.inkMap) this.setInk(this.inkMap);
  }

  clearPath() {
    this.path.getContext("2d").clearRect(0, 0, this.size, this.size);
    this.last = null;
    this.points = 0;
    this.dirty = true;
  }

  /** The ink map: {resolution_m, x_m, y_m, left} (GET /api/v1/cell/ink). */
  setInk(map) {
    this.inkMap = map;
    const g = this.ink.getContext("2d");
    g.clearRect(0, 0, this.size, this.size);
    if (!map || !map.x_m || !map.x_m.length) { this.dirty = true; return; }
    const s = this.size / (2 * this.half);
    const w = Math.max(1, map.resolution_m * s);
    const dark = document.documentElement.dataset.theme === "dark";
    const ink = dark ? "190,190,185" : "70,70,66";
    // Quantise alpha so that consecutive cells share a fillStyle (fewer state changes).
    let lastA = -1;
    for (let i = 0; i < map.x_m.length; i++) {
      const a = Math.round(Math.max(0, Math.min(1, map.left[i])) * 20) / 20;
      if (a <= 0) continue;
      if (a !== lastA) { g.fillStyle = `rgba(${ink},${(0.08 + 0.5 * a).toFixed(2)})`; lastA = a; }
      const [px, py] = this.px(map.x_m[i], map.y_m[i]);
      g.fillRect(px - w / 2, py - w / 2, w, w);
    }
    this.dirty = true;
  }

  /** Add path points (m) with their pressing force (N); only points in contact are drawn. */
  addPoint(x, y, fn) {
    if (!Number.isFinite(x) || !Number.isFinite(y) || !Number.isFinite(fn)) return;
    const [px, py] = this.px(x, y);
    // Bounded work: skip points less than half a pixel from the last one drawn.
    if (this.last && Math.abs(px - this.last[0]) < 0.5 && Math.abs(py - this.last[1]) < 0.5 && fn <= this.limitN) return;
    const g = this.path.getContext("2d");
    g.fillStyle = colour(fn / this.maxN);
    g.beginPath();
    g.arc(px, py, 3, 0, 2 * Math.PI);
    g.fill();
    if (fn > this.limitN) {
      g.strokeStyle = css("--limit") || "#b3261e";
      g.lineWidth = 2;
      g.beginPath();
      g.arc(px, py, 7, 0, 2 * Math.PI);
      g.stroke();
    }
    this.last = [px, py];
    this.points += 1;
    this.dirty = true;
  }

  /** Draw the layers onto the visible canvas (once per animation frame at most). */
  draw() {
    if (!this.dirty) return false;
    const g = this.canvas.getContext("2d");
    g.fillStyle = css("--plot-bg") || "#f7f7f5";
    g.fillRect(0, 0, this.size, this.size);
    // A 5 cm grid and a scale bar, for distances on the part.
    g.strokeStyle = css("--plot-grid") || "#ddd";
    g.lineWidth = 1;
    const step = 0.05;
    for (let v = Math.ceil((this.cx - this.half) / step) * step; v <= this.cx + this.half; v += step) {
      const [px] = this.px(v, 0);
      g.beginPath(); g.moveTo(px, 0); g.lineTo(px, this.size); g.stroke();
    }
    for (let v = Math.ceil((this.cy - this.half) / step) * step; v <= this.cy + this.half; v += step) {
      const [, py] = this.px(0, v);
      g.beginPath(); g.moveTo(0, py); g.lineTo(this.size, py); g.stroke();
    }
    g.drawImage(this.ink, 0, 0);
    g.drawImage(this.path, 0, 0);
    g.fillStyle = css("--text") || "#222";
    g.font = "24px system-ui, sans-serif";
    g.fillText("grid 5 cm · x →, y ↑ (workpiece frame)", 12, this.size - 14);
    this.dirty = false;
    return true;
  }
}
