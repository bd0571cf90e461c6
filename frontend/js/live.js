// The live view (Operate): the telemetry into the page's ring, the four trends with their limits
// and normal bands, the live map over the ink, and what each animation frame draws. main.js, the
// shell, owns the views, the sign-in and the sockets; this owns what the telemetry feeds.

import { get, hasRoute, latest } from "./api.js";
import { ForceMap } from "./colormap.js";
import { showInkLeft } from "./controls.js";
import { Diagnostics } from "./diagnostics.js";
import { LIMITS, Trends, setLimits } from "./plots.js";
import { Ring } from "./ring.js";
import { feed, noteClockMoved, setDiagnostics } from "./status.js";
import { activeModel, store, subscribe, update } from "./state.js";
import { FrameStats, frameRows } from "./telemetry.js";

const $ = (id) => document.getElementById(id);

// --- the data the page keeps: 65,536 ticks (over 60 s at 1 kHz) of the channels it draws -------
const CHANNELS = ["t_s", "pos_x", "pos_y", "vel_x", "vel_y", "vel_z", "fh_x", "fh_y", "fh_z",
  "fint_x", "fint_y", "fint_z", "fenv_x", "fenv_y", "fenv_z", "mu", "in_contact", "mode", "cycles"];
export const ring = new Ring(CHANNELS, 1 << 16);
export const stats = new FrameStats();

// --- the trends' normal bands: the server's (GET /api/v1/safety/bands), from the runs that
// trained the surface's active model, or its completed demonstrations before one is active ------
// The cell's surface's bands only: another surface's, still held while the new ones load, are none.
const cellBands = () => {
  const b = store.bands;
  return b && store.cell && b.surface === store.cell.surface ? b : null;
};
const bandOf = (k) => () => {
  const b = cellBands();
  return b && Array.isArray(b[k]) ? b[k] : null;
};
const bandNote = (k) => {
  const b = cellBands();
  if (!b) return "band: loading";
  return b[k] ? `band: ${b.rules[k]}, from ${b.source}` : `band: none yet (${b.source})`;
};
const bandCtx = {
  band: { forces: bandOf("forces"), fenvN: bandOf("fenv_n"), speed: bandOf("speed"), mu: bandOf("mu") },
  notes: {
    forces: () => `limits ±${LIMITS.force_n} N (drawn when on scale) · ${bandNote("forces")}`,
    fenvN: () => `limit ${LIMITS.force_n} N (safety limit, ${LIMITS.source}) · ${bandNote("fenv_n")}`,
    speed: () => `limit ${LIMITS.speed_m_s} m/s (commanded, ${LIMITS.source}) · ${bandNote("speed")}`,
    mu: () => bandNote("mu"),
  },
};

export const trends = new Trends($("plots"), ring, bandCtx);
export const diag = new Diagnostics(stats, trends, ring);
setDiagnostics(diag);
export const liveMap = new ForceMap($("live-map"), { limitN: LIMITS.force_n });

// Main-thread work per animation frame: the telemetry handlers since the last frame plus the
// frame's own drawing (bounded; the diagnostics view and `polishcell bench dashboard` read it).
export const perf = {
  work: [], // ms of script per animation frame
  interval: [], // ms between animation frames
  pending: 0,
  last: 0,
  take() {
    const out = { work: this.work, interval: this.interval };
    this.work = [];
    this.interval = [];
    return out;
  },
};
const timed = (fn) => (...a) => {
  const t0 = performance.now();
  try {
    return fn(...a);
  } finally {
    perf.pending += performance.now() - t0;
  }
};

// --- telemetry into the ring, the trends and the live map ---------------------------------------
let mapRun = null;
function telemetryFrame(msg) {
  const fr = frameRows(msg);
  if (!fr || !fr.n) return;
  const w = fr.columns.length;
  const firstT = fr.t[0];
  if (ring.size && firstT < ring.last() - 1) ring.clear(); // the cell's clock started again
  const newest = fr.t[fr.n - 1];
  if (!(newest <= feed.lastTickT)) noteClockMoved();
  ring.push(fr.rows, fr.n, fr.columns, fr.t);
  stats.note(fr, newest);
  feed.frameAt = performance.now();
  feed.lastTickT = newest;
  const transit = fr.sentMs === null ? null : Date.now() - fr.sentMs;
  feed.transitMs = transit !== null && transit > -50 && transit < 60000 ? Math.max(0, transit) : null;
  const ix = fr.columns.indexOf("pos_x");
  const iy = fr.columns.indexOf("pos_y");
  const iz = fr.columns.indexOf("fenv_z");
  const ic = fr.columns.indexOf("in_contact");
  for (let i = 0; i < fr.n; i++) {
    const o = i * w;
    if (fr.rows[o + ic] > 0) liveMap.addPoint(fr.rows[o + ix], fr.rows[o + iy], -fr.rows[o + iz]);
  }
  trends.touch();
}
/** The telemetry socket's message handler (its time counts in the frame's work). */
export const onTelemetry = timed(telemetryFrame);

/** The telemetry socket's state into the store. */
export function onTelemetryState(s) {
  if (s.state === "live") feed.openAt = performance.now();
  update({ telemetry: { ...store.telemetry, ...s } });
}

// --- the trends' bands for the cell's surface, again when its runs or its active model change ---
const bandsTurn = latest();
export async function loadBands() {
  const surface = store.cell && store.cell.surface;
  if (!surface || !hasRoute("GET", "/api/v1/safety/bands")) return;
  const current = bandsTurn();
  const r = await get(`/api/v1/safety/bands?${new URLSearchParams({ surface })}`);
  if (current() && r.ok) update({ bands: r.data });
}

// --- the ink map under the live path ------------------------------------------------------------
let inkMissing = false;
let inkFramed = false;
let inkBusy = false;
export async function loadInk() {
  if (inkBusy) return;
  inkBusy = true;
  try {
    if (!hasRoute("GET", "/api/v1/cell/ink")) {
      inkMissing = true;
      $("live-map-note").textContent = "The path coloured by F_env,n. The ink map is not drawn: this server has no ink-map route yet (GET /api/v1/cell/ink).";
      return;
    }
    const r = await get("/api/v1/cell/ink");
    if (r.status === 404) {
      inkMissing = true;
      $("live-map-note").textContent = "The path coloured by F_env,n. The ink map is not drawn: this server has no ink-map route yet (GET /api/v1/cell/ink answered 404).";
      return;
    }
    if (!r.ok) {
      if (r.status !== 401) $("live-map-note").textContent = `The path coloured by F_env,n. Ink map: ${r.error}.`;
      return;
    }
    const m = r.data;
    if (!inkFramed && m.x_m && m.x_m.length) {
      let x0 = Infinity; let x1 = -Infinity; let y0 = Infinity; let y1 = -Infinity;
      for (let i = 0; i < m.x_m.length; i++) {
        x0 = Math.min(x0, m.x_m[i]); x1 = Math.max(x1, m.x_m[i]);
        y0 = Math.min(y0, m.y_m[i]); y1 = Math.max(y1, m.y_m[i]);
      }
      inkFramed = true;
      liveMap.frameOn((x0 + x1) / 2, (y0 + y1) / 2, Math.max(x1 - x0, y1 - y0) / 2 + 0.035);
    }
    liveMap.setInk(m);
    showInkLeft(m);
    // The share left as a run records it (null on a cell without it: the cells' mean).
    const left = Number.isFinite(m.ink_left) ? m.ink_left : m.left.length ? m.left.reduce((a, b) => a + b, 0) / m.left.length : NaN;
    $("live-map-note").textContent = `The path coloured by F_env,n over the ink (darker: more ink left): ${Number.isFinite(left) ? `${(100 * left).toFixed(0)} % of the marked ink left` : "no ink"}.`;
  } finally {
    inkBusy = false;
  }
}

/** The ink is read again while a run removes it (once a second, from the shell's clock). */
export function inkDue() {
  return !inkMissing && Boolean(store.cell && store.cell.active_run);
}

// --- the safety limits the trends and the map draw, from the server ------------------------------
export async function loadLimits() {
  if (!hasRoute("GET", "/api/v1/safety/limits")) return; // the fallback stays, and its notes say so
  const r = await get("/api/v1/safety/limits");
  if (!r.ok || !setLimits(r.data)) return;
  trends.build();
  liveMap.setLimit(LIMITS.force_n);
}

// --- the store → the live view: a new run clears the map's path; a new surface, or its new
// active model, brings its bands -----------------------------------------------------------------
let lastRun = undefined;
let lastSurface = undefined;
let lastBands = null;
let lastActive;
subscribe(() => {
  if (store.bands !== lastBands) {
    lastBands = store.bands;
    trends.refreshNotes();
  }
  const active = store.cell && activeModel(store.cell.surface);
  const activeId = active ? active.id : null;
  if (activeId !== lastActive) {
    lastActive = activeId;
    loadBands();
  }
  const c = store.cell;
  if (!c) return;
  if (c.active_run !== lastRun) {
    if (c.active_run && c.active_run !== mapRun) {
      mapRun = c.active_run;
      liveMap.clearPath();
    }
    lastRun = c.active_run;
    loadInk();
  }
  if (c.surface !== lastSurface) {
    lastSurface = c.surface;
    loadBands();
    trends.refreshNotes();
    loadInk();
  }
});

/** The theme changed: the charts and the map take its colours. */
export function restyle() {
  trends.build();
  if (liveMap.inkMap) liveMap.setInk(liveMap.inkMap);
  liveMap.dirty = true;
}

/** The trends' own controls: the window, pause and scrub, the signals and axes shown. */
export function wireLive() {
  $("window").addEventListener("change", (ev) => trends.setWindow(Number(ev.target.value)));
  $("pause").addEventListener("click", () => {
    if (trends.paused) trends.resume(); else trends.pause();
    $("pause").textContent = trends.paused ? "Resume live" : "Pause";
    $("scrub").disabled = !trends.paused;
    $("scrub").value = 1000;
  });
  $("scrub").addEventListener("input", (ev) => trends.scrub(Number(ev.target.value) / 1000));
  const selection = () => {
    const src = [...document.querySelectorAll("[data-sig]:checked")].map((e) => e.dataset.sig);
    const ax = [...document.querySelectorAll("[data-axis]:checked")].map((e) => e.dataset.axis);
    trends.setSelection(src, ax);
  };
  for (const el of document.querySelectorAll("[data-sig], [data-axis]")) el.addEventListener("change", selection);
}

// --- one drawing per animation frame ------------------------------------------------------------
let slot = 0;
/** The Operate view's drawing for one animation frame: a trend chart, or the live map (every
 * fifth frame at least, when it has new points, and whenever no chart is behind). */
export function drawFrame() {
  slot = (slot + 1) % 5;
  const drew = slot === 0 && liveMap.draw();
  if (!drew && !trends.frame()) liveMap.draw();
  let note;
  if (trends.paused) {
    const [lo, hi] = trends.scrubRange();
    const behind = hi - trends.viewEnd;
    note = `Paused at t = ${trends.viewEnd.toFixed(1)} s, ${behind.toFixed(1)} s behind live; data keeps arriving (${(hi - lo).toFixed(0)} s to scrub).`;
  } else {
    note = ring.size ? "" : "No ticks received yet: the trends fill while the cell's loop streams.";
  }
  // Only a change is written: an unchanged write would still force a style pass each frame.
  const el = $("paused-note");
  if (el.textContent !== note) el.textContent = note;
}
