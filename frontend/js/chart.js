// A chart of recorded data (uPlot): lines, min/max envelopes, points or bars, with units in the
// legend, the cursor's value, drag-to-zoom where asked, and exports as PNG and as CSV of exactly
// what it draws. The workspace's views (runs, training, analysis) all draw through it.

import uPlot from "../vendor/uplot-1.6.32/uPlot.esm.js";
import { num } from "./api.js";
import { drawBand, drawLimits } from "./guides.js";

// Categorical colours for data (Okabe–Ito, distinguishable with the common colour-vision
// deficiencies), paired with dashes so that colour is never the only cue.
export const COLOURS = ["#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#555555"];
export const DASHES = [[], [8, 4], [2, 3], [12, 3, 2, 3], [4, 4], [1, 2]];

const css = (name) => getComputedStyle(document.documentElement).getPropertyValue(name).trim();

/** A file download of `data` (a Blob or a data: URL) named `name`. */
export function download(name, data) {
  const a = document.createElement("a");
  a.download = name;
  a.href = typeof data === "string" ? data : URL.createObjectURL(data);
  document.body.append(a);
  a.click();
  a.remove();
  if (typeof data !== "string") setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

/** CSV text of a header and rows (numbers as they are, text quoted where it must be). */
export function toCsv(header, rows) {
  const cell = (v) => {
    if (v === null || v === undefined || (typeof v === "number" && !Number.isFinite(v))) return "";
    const s = String(v);
    return /[",\n]/.test(s) ? `"${s.replace(/"/g, '""')}"` : s;
  };
  return [header, ...rows].map((r) => r.map(cell).join(",")).join("\n") + "\n";
}

export class Chart {
  /**
   * @param {HTMLElement} parent
   * @param {{id: string, title: string, unit: string, xLabel?: string, xUnit?: string,
   *   height?: number, digits?: number, kind?: "line"|"points"|"bars", zoom?: (x0, x1) => void,
   *   zoomY?: (y0, y1) => void, yFixed?: () => [number, number] | null,
   *   guides?: () => {band?: [number, number] | null, lines?: {y: number, label: string}[]},
   *   note?: string, xTime?: boolean}} spec
   * `zoom`: a box dragged across the plot zooms x (drawn again by the caller); with `zoomY`
   * too, a box dragged mostly upright zooms y, one dragged across both zooms both. `yFixed`: the
   * y range while zoomed in y. `guides`: a normal band and limit lines, drawn behind the data.
   */
  constructor(parent, spec) {
    this.spec = { height: 200, digits: 1, kind: "line", xLabel: "t", xUnit: "s", ...spec };
    this.el = document.createElement("div");
    this.el.className = "plot-wrap chart";
    this.el.id = `chart-${spec.id}`;
    this.head = document.createElement("div");
    this.head.className = "plot-title";
    this.box = document.createElement("div");
    this.legend = document.createElement("div");
    this.legend.className = "plot-legend";
    this.tools = document.createElement("div");
    this.tools.className = "row chart-tools";
    this.el.append(this.head, this.box, this.legend, this.tools);
    parent.append(this.el);
    this.series = [];
    this.x = [];
    this.u = null;
    this.cursorIdx = null;
    this._tools();
    this.setTitle(this.spec.title, this.spec.note);
  }

  _tools() {
    const png = document.createElement("button");
    png.type = "button";
    png.textContent = "PNG";
    png.title = "Download this chart as a PNG image";
    png.dataset.export = "png";
    png.addEventListener("click", () => this.exportPng());
    const csv = document.createElement("button");
    csv.type = "button";
    csv.textContent = "CSV";
    csv.title = "Download the data drawn here as CSV";
    csv.dataset.export = "csv";
    csv.addEventListener("click", () => this.exportCsv());
    this.tools.append(png, csv);
    if (this.spec.zoom) {
      const reset = document.createElement("button");
      reset.type = "button";
      reset.textContent = "Whole run";
      reset.title = "Zoom out to the whole run (drag across the plot to zoom in)";
      reset.addEventListener("click", () => this.spec.zoom(null, null));
      this.tools.append(reset);
    }
    this.status = document.createElement("span");
    this.status.className = "small";
    this.tools.append(this.status);
  }

  setTitle(title, note) {
    this.spec.title = title;
    this.spec.note = note || "";
    this.head.innerHTML = "";
    const b = document.createElement("b");
    b.textContent = title;
    const s = document.createElement("span");
    s.className = "small";
    s.textContent = this.spec.note;
    this.head.append(b, s);
  }

  setStatus(text) {
    this.status.textContent = text || "";
  }

  destroy() {
    if (this.resized) this.resized.disconnect();
    if (this.u) this.u.destroy();
    this.el.remove();
  }

  /**
   * @param {number[]} x
   * @param {{label: string, y?: (number|null)[], lo?: (number|null)[], hi?: (number|null)[],
   *   colour?: string, dash?: number[]}[]} series  a line (y) or a min/max envelope (lo, hi)
   */
  set(x, series) {
    this.x = x;
    this.series = series.map((s, i) => ({ colour: COLOURS[i % COLOURS.length], dash: DASHES[i % DASHES.length], ...s }));
    if (this.u) this.u.destroy();
    this.box.innerHTML = "";
    this._build();
  }

  _columns() {
    const cols = [];
    for (const s of this.series) {
      if (s.lo) cols.push({ label: `${s.label} max`, data: s.hi, s }, { label: `${s.label} min`, data: s.lo, s });
      else cols.push({ label: s.label, data: s.y, s });
    }
    return cols;
  }

  _build() {
    const spec = this.spec;
    const axis = css("--plot-axis");
    const grid = css("--plot-grid");
    const cols = this._columns();
    const bars = spec.kind === "bars" ? uPlot.paths.bars({ size: [0.6 / Math.max(1, this.series.length), 60], align: 0 }) : null;
    const uSeries = [{ label: spec.xLabel }];
    const bands = [];
    cols.forEach((c, i) => {
      const base = { label: c.label, stroke: c.s.colour, width: 1.6, dash: c.s.dash, spanGaps: Boolean(c.s.spanGaps),
        points: { show: spec.kind === "points" || Boolean(spec.points), size: 7, fill: c.s.colour } };
      if (spec.kind === "points") base.paths = () => null;
      if (bars) { base.paths = bars; base.fill = `${c.s.colour}99`; base.dash = []; }
      uSeries.push(base);
      if (c.s.lo && c.label.endsWith(" min")) bands.push({ series: [i, i + 1], fill: `${c.s.colour}44` });
    });
    const width = Math.max(260, this.el.clientWidth - 14);
    const self = this;
    const yRange = spec.yFixed
      ? (u, min, max) => spec.yFixed() || (spec.yRange ? spec.yRange(u, min, max) : uPlot.rangeNum(min, max, 0.1, true))
      : spec.yRange;
    const drag = spec.zoomY ? { x: true, y: true, uni: 40, setScale: false } : { x: Boolean(spec.zoom), y: false, setScale: false };
    const opts = {
      width,
      height: spec.height,
      legend: { show: false },
      cursor: { drag, points: { show: false } },
      scales: { x: { time: false }, y: { auto: true, range: yRange } },
      axes: [
        { stroke: axis, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid }, size: 40,
          label: `${spec.xLabel}${spec.xUnit ? ` (${spec.xUnit})` : ""}`, labelSize: 20,
          values: spec.xValues, incrs: spec.xIncrs },
        { stroke: axis, grid: { stroke: grid, width: 1 }, ticks: { stroke: grid }, size: 60,
          label: spec.unit, labelSize: 20 },
      ],
      series: uSeries,
      bands,
      hooks: {
        setCursor: [(u) => { self.cursorIdx = u.cursor.idx; self._legend(); }],
        setSelect: [(u) => {
          const sel = { ...u.select }; // setSelect below clears u.select itself
          if (!spec.zoom || (sel.width < 4 && sel.height < 4)) return;
          // A drag across the whole height is an x zoom; one across the whole width, a y zoom.
          const fullH = sel.height >= u.over.clientHeight - 1;
          const fullW = sel.width >= u.over.clientWidth - 1;
          const x0 = u.posToVal(sel.left, "x");
          const x1 = u.posToVal(sel.left + sel.width, "x");
          const y0 = u.posToVal(sel.top + sel.height, "y");
          const y1 = u.posToVal(sel.top, "y");
          u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
          if (spec.zoomY && !fullH && sel.height >= 4) spec.zoomY(y0, y1);
          if (!fullW && sel.width >= 4) spec.zoom(x0, x1);
        }],
        drawClear: [(u) => self._guides(u)],
      },
    };
    const data = [this.x, ...cols.map((c) => c.data)];
    this.u = new uPlot(opts, data, this.box);
    if (!this.resized) { // one observer per chart, however often it is drawn anew
      this.resized = new ResizeObserver(() => {
        const w = Math.max(260, this.el.clientWidth - 14);
        if (this.u && Math.abs(w - this.u.width) > 2) this.u.setSize({ width: w, height: this.spec.height });
      });
      this.resized.observe(this.el);
    }
    this._legend();
  }

  /** The normal band and the limit lines, behind the data, as the live trends draw them. */
  _guides(u) {
    if (!this.spec.guides) return;
    const g = this.spec.guides() || {};
    drawBand(u, g.band);
    drawLimits(u, g.lines);
  }

  _legend() {
    const spec = this.spec;
    const i = this.cursorIdx;
    const at = i !== null && i !== undefined && i >= 0 ? i : null;
    const parts = this.series.map((s) => {
      let val = "";
      if (at !== null) {
        if (s.lo) {
          const lo = s.lo[at];
          const hi = s.hi[at];
          val = lo === null || lo === undefined ? "—" : Math.abs(hi - lo) < 10 ** -spec.digits ? num(hi, spec.digits) : `${num(lo, spec.digits)} … ${num(hi, spec.digits)}`;
        } else val = num(s.y[at], spec.digits);
      }
      const sw = s.dash && s.dash.length && spec.kind !== "bars"
        ? `border-top:3px ${s.dash[0] > 4 ? "dashed" : "dotted"} ${s.colour};height:0`
        : `background:${s.colour}`;
      return `<span><span class="sw" style="${sw}"></span>${escape(s.label)}${at !== null ? ` <b>${val}</b>` : ""} ${escape(spec.unit)}</span>`;
    });
    const where = at !== null && Number.isFinite(this.x[at])
      ? `<span>at ${escape(spec.xLabel)} = ${spec.xValues ? escape(String(spec.xValues(null, [this.x[at]])[0])) : this.x[at].toFixed(2)}${spec.xUnit ? ` ${escape(spec.xUnit)}` : ""}</span>`
      : "";
    this.legend.innerHTML = parts.join("") + where;
  }

  /** The chart as drawn, with its title and legend written onto the image. */
  exportPng() {
    if (!this.u) return;
    const src = this.u.ctx.canvas;
    const pad = 12;
    const out = document.createElement("canvas");
    out.width = src.width + 2 * pad;
    out.height = src.height + 40 + 26 * Math.ceil(this.series.length / 3) + pad;
    const g = out.getContext("2d");
    g.fillStyle = css("--plot-bg") || "#fff";
    g.fillRect(0, 0, out.width, out.height);
    g.fillStyle = css("--text") || "#000";
    g.font = "600 18px system-ui, sans-serif";
    g.fillText(this.spec.title, pad, 24);
    g.drawImage(src, pad, 36);
    g.font = "15px system-ui, sans-serif";
    this.series.forEach((s, i) => {
      const x = pad + (i % 3) * Math.floor((out.width - 2 * pad) / 3);
      const y = 36 + src.height + 22 + 26 * Math.floor(i / 3);
      g.fillStyle = s.colour;
      g.fillRect(x, y - 10, 22, 6);
      g.fillStyle = css("--text") || "#000";
      g.fillText(`${s.label} (${this.spec.unit})`, x + 28, y - 3);
    });
    download(`${this.spec.id}.png`, out.toDataURL("image/png"));
  }

  csvText() {
    const cols = this._columns();
    const head = [`${this.spec.xLabel}${this.spec.xUnit ? ` (${this.spec.xUnit})` : ""}`,
      ...cols.map((c) => `${c.label}${this.spec.unit ? ` (${this.spec.unit})` : ""}`)];
    const rows = this.x.map((x, i) => [x, ...cols.map((c) => c.data[i])]);
    return toCsv(head, rows);
  }

  exportCsv() {
    download(`${this.spec.id}.csv`, new Blob([this.csvText()], { type: "text/csv" }));
  }
}

function escape(t) {
  return String(t).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
}
