// The engineer's plots of a recorded run: any stored or derived column on any plot; the x axis
// as time from the run's start, cell time, or cycles along the circle; other runs overlaid,
// aligned by their start or by cycle; x and y zoom (drag a box) and pan; the safety limits and
// the normal bands drawn as on the live trends; the view kept in the page's address, so that a
// link opens it again. Every zoom and pan asks the server for its min/max envelope of the new
// window (GET /api/v1/runs/{id}/envelope), so a one-sample spike shows at any zoom.

import uPlot from "../../vendor/uplot-1.6.32/uPlot.esm.js";
import { esc, get, hasRoute, num, say } from "../api.js";
import { COLOURS, DASHES, Chart } from "../chart.js";
import { LIMITS } from "../plots.js";

const $ = (id) => document.getElementById(id);
export const BUCKETS = 900;
export const MAX_OVERLAY = 5;

// The four plots a run opens with; a plot's id is kept for these (links and tests name them).
export const DEFAULT_PLOTS = [
  { id: "run-fn", cols: ["fh_n", "fenv_n", "fint_n"] },
  { id: "run-ft", cols: ["fh_t"] },
  { id: "run-speed", cols: ["speed"] },
  { id: "run-mu", cols: ["mu"] },
];
const LABELS = {
  fh_n: "F_h,n", fenv_n: "F_env,n", fint_n: "F_int,n", fh_t: "F_h,t", fenv_t: "F_env,t", speed: "|v|", mu: "μ",
  local_mu: "μ local", ink_removed: "ink removed",
};
const label = (c) => LABELS[c] || c.replace(/^(f[a-z]+)_([xyz])$/, (_, f, a) => `${f.replace(/^f/, "F_")},${a}`);
const X_MODES = { // the view's axis → its label, unit and the envelope's `x`
  start: { label: "t from start", unit: "s", axis: "start" },
  cell: { label: "t", unit: "s", axis: "t" },
  cycle: { label: "cycle", unit: "", axis: "cycle" },
};

// The view: what the address keeps.
export const view = { run: null, x: "start", range: null, plots: null, y: {}, with: [] };
let columns = null; // GET /api/v1/runs/columns
let charts = [];
let bands = null; // GET /api/v1/safety/bands for the opened run's surface
let turn = 0;
let openPick = null; // the plot whose column picker is open

async function loadColumns() {
  if (columns) return columns;
  if (!hasRoute("GET", "/api/v1/runs/columns")) {
    columns = { stored: [], derived: [], units: {} };
    return columns;
  }
  const r = await get("/api/v1/runs/columns");
  columns = r.ok ? r.data : { stored: [], derived: [], units: {} };
  return columns;
}

const unitOf = (cols) => {
  const u = [...new Set(cols.map((c) => (columns && columns.units[c]) ?? ""))];
  return u.length === 1 ? u[0] : u.join(", ");
};

// --- the address ---------------------------------------------------------------------------------

/** `#runs/12?x=cycle&p=fh_n,fenv_n;speed&r=0.5,1.5&y0=0,20&with=13,14` → the view (null: none). */
export function parseHash(hash) {
  const m = /^#runs\/(\d+)(?:\?(.*))?$/.exec(hash || "");
  if (!m) return null;
  const q = new URLSearchParams(m[2] || "");
  const out = { run: Number(m[1]), x: "start", range: null, plots: null, y: {}, with: [] };
  if (X_MODES[q.get("x")]) out.x = q.get("x");
  const pair = (t) => {
    const v = String(t || "").split(",").map(Number);
    return v.length === 2 && v.every(Number.isFinite) && v[0] < v[1] ? v : null;
  };
  out.range = pair(q.get("r"));
  if (q.get("p")) {
    out.plots = q.get("p").split(";").map((s) => s.split(",").filter((c) => /^[a-z_]+$/.test(c))).filter((c) => c.length);
  }
  for (const [k, v] of q) {
    const i = /^y(\d+)$/.exec(k);
    if (i && pair(v)) out.y[Number(i[1])] = pair(v);
  }
  out.with = (q.get("with") || "").split(",").map(Number).filter((n) => Number.isInteger(n) && n > 0).slice(0, MAX_OVERLAY);
  return out;
}

export function toHash(v) {
  const q = new URLSearchParams();
  if (v.x !== "start") q.set("x", v.x);
  if (v.range) q.set("r", v.range.map((x) => +x.toPrecision(8)).join(","));
  const plots = v.plots.map((p) => p.cols.join(","));
  if (plots.join(";") !== DEFAULT_PLOTS.map((p) => p.cols.join(",")).join(";")) q.set("p", plots.join(";"));
  for (const [i, r] of Object.entries(v.y)) if (r) q.set(`y${i}`, r.map((x) => +x.toPrecision(6)).join(","));
  if (v.with.length) q.set("with", v.with.join(","));
  const s = q.toString().replace(/%2C/g, ",").replace(/%3B/g, ";");
  return `#runs/${v.run}${s ? `?${s}` : ""}`;
}

/** The page's address shows the plots' view (a link to it opens them again). */
export function keepInAddress() {
  if (view.run === null || !view.plots) return;
  const h = toHash(view);
  if (location.hash !== h) history.replaceState(null, "", h);
}

// --- the guides: limits and bands --------------------------------------------------------------

function guidesFor(cols) {
  return () => {
    const lines = [];
    const forces = cols.every((c) => (columns && columns.units[c]) === "N");
    if (forces) {
      lines.push({ y: LIMITS.force_n, label: `limit ${LIMITS.force_n} N` });
      if (cols.some((c) => /_[xyz]$/.test(c))) lines.push({ y: -LIMITS.force_n, label: `limit −${LIMITS.force_n} N` });
    }
    if (cols.every((c) => c === "speed")) lines.push({ y: LIMITS.speed_m_s, label: `limit ${LIMITS.speed_m_s} m/s` });
    let band = null;
    if (bands) {
      if (cols.every((c) => c === "fenv_n")) band = bands.fenv_n;
      else if (cols.every((c) => c === "speed")) band = bands.speed;
      else if (cols.every((c) => c === "mu" || c === "local_mu")) band = bands.mu;
      else if (cols.every((c) => /^fh_/.test(c))) band = bands.forces;
    }
    return { band, lines };
  };
}

function guideNote(cols) {
  const g = guidesFor(cols)();
  const parts = [];
  if (g.lines.length) parts.push(g.lines.map((l) => l.label).join(", "));
  if (g.band && bands) parts.push(`band: ${bands.source}`);
  return parts.join(" · ");
}

// --- drawing --------------------------------------------------------------------------------------

/** The envelope's query: the plot's columns on the view's axis and range (the server's own axes:
 * time from a run's start, cell time, cycles). */
function query(cols) {
  const q = new URLSearchParams({ buckets: String(BUCKETS), columns: cols.join(","), x: X_MODES[view.x].axis });
  if (view.range) {
    q.set("x0", String(view.range[0]));
    q.set("x1", String(view.range[1]));
  }
  return q;
}

/** Each run's envelope for the plot's columns. */
async function envelopes(cols) {
  const ids = [view.run, ...view.with.filter((i) => i !== view.run)];
  const q = query(cols);
  return Promise.all(ids.map(async (id) => ({ id, r: await get(`/api/v1/runs/${id}/envelope?${q}`) })));
}

async function drawOne(i, mine) {
  const p = view.plots[i];
  const c = charts[i];
  const cols = p.cols;
  c.setStatus("loading…");
  const got = await envelopes(cols);
  if (mine !== turn) return;
  const bad = got.find((g) => !g.r.ok);
  if (bad) {
    c.setStatus("");
    say($("run-msg"), { ...bad.r, error: `run ${bad.id}: ${bad.r.error}` });
    if (bad.id === view.run) return;
  }
  const ok = got.filter((g) => g.r.ok);
  const tables = ok.map(({ r }) => [r.data.t, ...cols.flatMap((k) => [r.data.min[k], r.data.max[k]])]);
  const joined = tables.length > 1 ? uPlot.join(tables) : tables[0];
  const x = joined[0];
  const series = [];
  ok.forEach(({ id }, ri) => {
    cols.forEach((k, ci) => {
      const at = 1 + ri * cols.length * 2 + ci * 2;
      const who = ok.length > 1 ? `run ${id} ` : "";
      // One run: a colour per column. Overlaid runs: a colour per run, a dash per column.
      const colour = ok.length > 1 ? COLOURS[ri % COLOURS.length] : COLOURS[ci % COLOURS.length];
      const dash = DASHES[ci % DASHES.length];
      series.push({ label: `${who}${label(k)}`, lo: joined[at], hi: joined[at + 1], colour, dash, spanGaps: ok.length > 1 });
    });
  });
  c.set(x, series);
  const e = ok[0].r.data;
  const how = e.full_rate ? `every sample (${e.rows_in_range}), full rate` : `${e.rows_in_range} samples as min/max of ${e.buckets} buckets`;
  const where = `${X_MODES[view.x].label} ${num(e.t0, 2)}–${num(e.t1, 2)}${X_MODES[view.x].unit ? ` ${X_MODES[view.x].unit}` : ""}`;
  const y = view.y[i] ? ` · y ${num(view.y[i][0], 2)}–${num(view.y[i][1], 2)}` : "";
  c.setStatus(`${where}${y} · ${how} · drag across to zoom (a tall box: y too)`);
}

function buildCharts() {
  const root = $("run-plots");
  for (const c of charts) c.destroy();
  root.innerHTML = "";
  charts = view.plots.map((p, i) => {
    const cols = p.cols;
    const c = new Chart(root, {
      id: p.id,
      title: cols.map(label).join(", "),
      note: guideNote(cols),
      unit: unitOf(cols),
      digits: cols.every((k) => k === "speed") ? 3 : cols.some((k) => /mu|ink/.test(k)) ? 2 : 1,
      xLabel: X_MODES[view.x].label,
      xUnit: X_MODES[view.x].unit,
      height: 170,
      zoom: (a, b) => zoomX(a, b),
      zoomY: (a, b) => zoomY(i, a, b),
      yFixed: () => view.y[i] || null,
      guides: guidesFor(cols),
    });
    plotTools(c, i);
    return c;
  });
}

/** A plot's own tools: its columns, pan, y back to auto, remove. */
function plotTools(c, i) {
  const t = c.tools;
  const cols = view.plots[i].cols;
  const pick = document.createElement("details");
  pick.className = "col-pick";
  const names = [...(columns.derived || []), ...(columns.stored || []).filter((n) => n !== "t_s")];
  pick.innerHTML = `<summary>Columns (${cols.length})</summary><div class="col-list">${names.map((n) =>
    `<label class="check"><input type="checkbox" data-col="${esc(n)}" ${cols.includes(n) ? "checked" : ""}> ${esc(label(n))}${columns.units[n] ? ` <small>${esc(columns.units[n])}</small>` : ""}</label>`).join("")}</div>`;
  // Kept open while its columns are changed (each change draws the plot anew).
  if (openPick === i) pick.open = true;
  pick.addEventListener("toggle", () => {
    if (pick.open) openPick = i;
    else if (openPick === i) openPick = null;
  });
  pick.addEventListener("change", (ev) => {
    const box = ev.target.closest("input[data-col]");
    if (!box) return;
    const next = [...pick.querySelectorAll("input[data-col]:checked")].map((e) => e.dataset.col);
    if (!next.length) { box.checked = true; return; } // a plot keeps one column at least
    view.plots[i].cols = next;
    delete view.y[i];
    redrawAll(true);
  });
  const btn = (text, title, fn) => {
    const b = document.createElement("button");
    b.type = "button";
    b.textContent = text;
    b.title = title;
    b.addEventListener("click", fn);
    return b;
  };
  t.prepend(
    pick,
    btn("◀", "pan left by half the window", () => pan(-0.5)),
    btn("▶", "pan right by half the window", () => pan(0.5)),
    btn("▲", "pan up by half the y range", () => panY(i, 0.5)),
    btn("▼", "pan down by half the y range", () => panY(i, -0.5)),
    btn("y auto", "fit y to the data again", () => { delete view.y[i]; redrawAll(false); }),
  );
  if (view.plots.length > 1) {
    t.append(btn("Remove", "remove this plot", () => {
      view.plots.splice(i, 1);
      openPick = null;
      const y = {};
      for (const [k, v] of Object.entries(view.y)) if (Number(k) < i) y[k] = v; else if (Number(k) > i) y[Number(k) - 1] = v;
      view.y = y;
      redrawAll(true);
    }));
  }
}

function zoomX(a, b) {
  view.range = a === null ? null : [Math.min(a, b), Math.max(a, b)];
  if (a === null) view.y = {};
  redrawAll(false);
}

function zoomY(i, a, b) {
  view.y[i] = [Math.min(a, b), Math.max(a, b)];
  redrawAll(false);
}

function currentX() {
  if (view.range) return view.range;
  const c = charts[0];
  if (!c || !c.u) return null;
  const s = c.u.scales.x;
  return Number.isFinite(s.min) && Number.isFinite(s.max) ? [s.min, s.max] : null;
}

function pan(frac) {
  const r = currentX();
  if (!r) return;
  const d = (r[1] - r[0]) * frac;
  view.range = [r[0] + d, r[1] + d];
  redrawAll(false);
}

function panY(i, frac) {
  const c = charts[i];
  const r = view.y[i] || (c && c.u ? [c.u.scales.y.min, c.u.scales.y.max] : null);
  if (!r || !r.every(Number.isFinite)) return;
  const d = (r[1] - r[0]) * frac;
  view.y[i] = [r[0] + d, r[1] + d];
  redrawAll(false);
}

/** Draw every plot again (`rebuild`: the plots themselves changed). */
export async function redrawAll(rebuild) {
  const mine = ++turn;
  if (rebuild || charts.length !== view.plots.length) buildCharts();
  keepInAddress();
  renderToolbar();
  await Promise.all(view.plots.map((_, i) => drawOne(i, mine)));
}

function renderToolbar() {
  $("rp-x").value = view.x;
  if (document.activeElement !== $("rp-with")) $("rp-with").value = view.with.join(", ");
  const others = view.with.length ? `; overlaid: run${view.with.length > 1 ? "s" : ""} ${view.with.join(", ")}, aligned by ${view.x === "cycle" ? "cycle" : view.x === "start" ? "their start" : "cell time"}` : "";
  $("rp-note").textContent = `${view.plots.length} plot(s) of run ${view.run}${others}.`;
}

// --- opening a run ----------------------------------------------------------------------------------

/** Open the plots of `run` (a RunPublic); `wanted`, a view from an address, else the defaults. */
export async function openPlots(run, wanted) {
  await loadColumns();
  const same = view.run === run.id;
  view.run = run.id;
  if (wanted && wanted.run === run.id) {
    view.x = wanted.x;
    view.range = wanted.range;
    view.plots = (wanted.plots || DEFAULT_PLOTS.map((p) => p.cols)).map((cols, i) => ({ id: idFor(cols, i), cols: [...cols] }));
    view.y = { ...wanted.y };
    view.with = wanted.with.filter((i) => i !== run.id);
  } else {
    // Another run: its whole span, on the plots and the axis chosen before.
    if (!view.plots) view.plots = DEFAULT_PLOTS.map((p) => ({ id: p.id, cols: [...p.cols] }));
    if (!same) {
      view.range = null;
      view.y = {};
      view.with = view.with.filter((i) => i !== run.id);
    }
  }
  bands = null;
  if (hasRoute("GET", "/api/v1/safety/bands") && run.surface) {
    const b = await get(`/api/v1/safety/bands?${new URLSearchParams({ surface: run.surface })}`);
    if (view.run !== run.id) return; // another run opened meanwhile: its own bands are asked
    if (b.ok) bands = b.data;
  }
  await redrawAll(true);
}

function idFor(cols, i) {
  const d = DEFAULT_PLOTS[i];
  return d && d.cols.join(",") === cols.join(",") ? d.id : `run-p${i + 1}`;
}

/** The run shown was deleted: no plots, and the address names none. */
export function closePlots(runId) {
  if (view.run !== runId) return;
  view.run = null;
  for (const c of charts) c.destroy();
  charts = [];
  if (location.hash.startsWith("#runs/")) history.replaceState(null, "", `${location.pathname}${location.search}`);
}

export function wirePlotter() {
  $("rp-x").addEventListener("change", () => {
    view.x = $("rp-x").value;
    view.range = null;
    view.y = {};
    redrawAll(true);
  });
  const overlay = () => {
    const ids = $("rp-with").value.split(/[\s,]+/).map(Number).filter((n) => Number.isInteger(n) && n > 0 && n !== view.run);
    if (ids.length > MAX_OVERLAY) {
      say($("run-msg"), { ok: false, status: 0, error: `at most ${MAX_OVERLAY} runs overlaid` });
      return;
    }
    view.with = [...new Set(ids)];
    redrawAll(true);
  };
  $("rp-with-apply").addEventListener("click", overlay);
  $("rp-with").addEventListener("keydown", (ev) => { if (ev.key === "Enter") overlay(); });
  $("rp-add").addEventListener("click", () => {
    view.plots.push({ id: `run-p${view.plots.length + 1}`, cols: ["fenv_n"] });
    redrawAll(true);
  });
  $("rp-reset").addEventListener("click", () => zoomX(null, null));
  $("rp-link").addEventListener("click", async () => {
    const url = `${location.origin}${location.pathname}${toHash(view)}`;
    try {
      await navigator.clipboard.writeText(url);
      say($("run-msg"), { ok: true }, `link copied: ${url}`);
    } catch {
      say($("run-msg"), { ok: true }, `the link: ${url}`);
    }
  });
}

/** What each plot draws now, for the page's own checks (and the browser's console): its id,
 * title, x values, series (label, min, max), fixed y range and guides. */
export function drawn() {
  return charts.map((c, i) => ({
    id: c.spec.id,
    title: c.spec.title,
    xLabel: c.spec.xLabel,
    x: c.x,
    series: c.series.map((s) => ({ label: s.label, lo: s.lo, hi: s.hi })),
    y: view.y[i] || null,
    guides: c.spec.guides ? c.spec.guides() : null,
  }));
}
