// The console: sign-in, then the status bar, the views, the sockets and one animation loop.

import { act, get, hasRoute, latest, loadRoutes, post } from "./api.js";
import { wireAlarms, loadAlarms, renderAlarms } from "./alarms.js";
import { ForceMap } from "./colormap.js";
import { gate, loadSurfacesAndModels, renderSurfaces, showInkLeft, wireControls } from "./controls.js";
import { Diagnostics } from "./diagnostics.js";
import { LIMITS, Trends, setLimits } from "./plots.js";
import { Ring } from "./ring.js";
import { loadFacets, loadRunsTable, onSelection, openRun, wireRunsTable } from "./workspace/runs.js";
import * as plotter from "./workspace/plotter.js";
import { loadTrainingRuns, onTrainingEvent, renderTrainingForm, wireTraining } from "./workspace/training.js";
import { loadActivations, renderModels, wireModels } from "./workspace/models.js";
import { renderAnalysis, wireAnalysis } from "./workspace/analysis.js";
import { loadOrders, wireOrders } from "./workspace/orders.js";
import { loadEvents, wireEvents } from "./workspace/events.js";
import { loadReports, wireReports } from "./reports.js";
import { forget, registerStation, signIn, signInWithPin, signOut, storedRole, whereAmI, whoAmI } from "./session.js";
import { feed, pollCell, pollControl, pollSession, renderStatus, setControl, setDiagnostics, wireStatus } from "./status.js";
import { activeModel, store, subscribe, update } from "./state.js";
import { FrameStats, Socket, frameRows } from "./telemetry.js";
import { hideViewer, showViewer } from "./viewer3d.js";

const $ = (id) => document.getElementById(id);

// --- theme: light by default, dark as an option, remembered -------------------------------------
const THEME_KEY = "polishcell.theme";
function applyTheme(t) {
  document.documentElement.dataset.theme = t;
  $("theme").textContent = t === "dark" ? "Light theme" : "Dark theme";
}
applyTheme(localStorage.getItem(THEME_KEY) === "dark" ? "dark" : "light");

// --- the data the page keeps: 65,536 ticks (over 60 s at 1 kHz) of the channels it draws -------
const CHANNELS = ["t_s", "pos_x", "pos_y", "vel_x", "vel_y", "vel_z", "fh_x", "fh_y", "fh_z",
  "fint_x", "fint_y", "fint_z", "fenv_x", "fenv_y", "fenv_z", "mu", "in_contact", "mode", "cycles"];
const ring = new Ring(CHANNELS, 1 << 16);
const stats = new FrameStats();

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

const trends = new Trends($("plots"), ring, bandCtx);
const diag = new Diagnostics(stats, trends, ring);
setDiagnostics(diag);
const liveMap = new ForceMap($("live-map"), { limitN: LIMITS.force_n });
// Main-thread work per animation frame: the telemetry handlers since the last frame plus the
// frame's own drawing (bounded; the diagnostics view and `polishcell bench dashboard` read it).
const perf = {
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
// A debug hook for tests and the browser's console; `telemetry` is the telemetry socket (a
// Socket from telemetry.js) once signed in.
window.__console = { ring, stats, trends, liveMap, diag, store, perf, plotter, telemetry: null };

// --- views -------------------------------------------------------------------------------------
let current = "operate";
function showView(name) {
  // The 3D view is unloaded when left: its software-rendered WebGL would take the trends' frames.
  if (current === "viewer3d" && name !== "viewer3d") hideViewer();
  // The address names the run's plots while the runs view shows them, nothing otherwise.
  if (name === "runs") plotter.keepInAddress();
  else if (location.hash) history.replaceState(null, "", `${location.pathname}${location.search}`);
  current = name;
  for (const tab of document.querySelectorAll(".tab")) tab.setAttribute("aria-selected", String(tab.dataset.view === name));
  for (const v of document.querySelectorAll(".view")) v.hidden = v.id !== `view-${name}`;
  if (name === "runs") { loadFacets(); loadRunsTable(); }
  if (name === "training") { renderTrainingForm(); loadTrainingRuns(); }
  if (name === "models") { loadSurfacesAndModels().then(() => { renderModels(); loadActivations(); }); }
  if (name === "analysis") renderAnalysis();
  if (name === "orders") loadOrders();
  if (name === "events") loadEvents();
  if (name === "alarms") loadAlarms();
  if (name === "viewer3d") showViewer();
  if (name === "diagnostics") diag.render();
  if (name === "reports") loadReports();
  if (name === "operate") trends.resize();
}
for (const tab of document.querySelectorAll(".tab")) tab.addEventListener("click", () => showView(tab.dataset.view));

// --- telemetry into the ring, the trends and the live map ---------------------------------------
let mapRun = null;
function onTelemetry(msg) {
  const fr = frameRows(msg);
  if (!fr || !fr.n) return;
  const w = fr.columns.length;
  const firstT = fr.t[0];
  if (ring.size && firstT < ring.last() - 1) ring.clear(); // the cell's clock started again
  ring.push(fr.rows, fr.n, fr.columns, fr.t);
  stats.note(fr, fr.t[fr.n - 1]);
  feed.frameAt = performance.now();
  feed.lastTickT = fr.t[fr.n - 1];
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

function onTelemetryState(s) {
  if (s.state === "live") feed.openAt = performance.now();
  update({ telemetry: { ...store.telemetry, ...s } });
  if (s.state === "signed-out") socketRefused(window.__console.telemetry);
}

function onEvent(msg) {
  switch (msg.type) {
    case "mode":
    case "safety":
      pollCell();
      loadAlarms();
      break;
    case "run":
      pollCell();
      loadBands();
      loadSurfacesAndModels();
      if (current === "runs") loadRunsTable();
      if (current === "orders") loadOrders();
      if (current === "events") loadEvents();
      break;
    case "alarm":
      loadAlarms();
      break;
    case "control": {
      const { type: _, ...control } = msg; // the same fields as GET /api/v1/control
      setControl(control);
      break;
    }
    case "training":
      onTrainingEvent(msg);
      if (msg.status !== "running" && msg.status !== "queued") loadSurfacesAndModels();
      break;
    default:
      break;
  }
}

// --- the trends' bands for the cell's surface, again when its runs or its active model change ---
const bandsTurn = latest();
async function loadBands() {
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
async function loadInk() {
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

// --- the safety limits the trends and the map draw, from the server ------------------------------
async function loadLimits() {
  if (!hasRoute("GET", "/api/v1/safety/limits")) return; // the fallback stays, and its notes say so
  const r = await get("/api/v1/safety/limits");
  if (!r.ok || !setLimits(r.data)) return;
  trends.build();
  liveMap.setLimit(LIMITS.force_n);
}

// --- state → screen ------------------------------------------------------------------------------
let lastRun = undefined;
let lastSurface = undefined;
let lastBands = null;
let lastActive;
subscribe(() => {
  if (store.bands !== lastBands) {
    lastBands = store.bands;
    trends.refreshNotes();
  }
  // The surface's active model changed (activated here or elsewhere): its runs give the bands.
  const active = store.cell && activeModel(store.cell.surface);
  const activeId = active ? active.id : null;
  if (activeId !== lastActive) {
    lastActive = activeId;
    loadBands();
  }
  const c = store.cell;
  if (c) {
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
  }
  renderStatus();
  renderSurfaces();
  renderAlarms();
  if (current === "models") renderModels();
  if (current === "training") renderTrainingForm();
  gate();
});

// --- sign-in and start --------------------------------------------------------------------------
let started = false;
const sockets = [];

// A socket refused its ticket (401). A locked console is still signed in: the socket waits for
// the unlock (the ticket is a command, which a locked session may not send). Else the session has
// ended.
function socketRefused(socket) {
  if (socket) socket.refused = true;
  if (store.me && store.me.locked) return;
  forget();
  signedOut("the session has ended: sign in again");
}

function unlocked() {
  for (const s of sockets) {
    if (s.refused) {
      s.refused = false;
      s.start();
    }
  }
}

// The sign-in view fits where this browser is: at a local station a name and PIN (and the STOP,
// which works there signed out); at a station address without its token, registering the screen
// first; elsewhere the API key only.
let signinTurn = 0;
async function showSignIn() {
  const turn = ++signinTurn;
  const here = await whereAmI();
  if (turn !== signinTurn || !$("app").hidden) return;
  const atStation = Boolean(here && here.station);
  const register = Boolean(here && here.listed && here.token_required && !here.station);
  $("signin-stop-box").hidden = !atStation;
  $("station-form").hidden = !register;
  $("signin-person").hidden = !atStation;
  $("signin-key-head").hidden = !(atStation || register);
  $("signin-where").textContent = atStation
    ? `Operator console of the polishing cell. This screen is a local station of the cell (${here.station.includes(here.address) ? here.station : `${here.station}, ${here.address}`}): sign in with your name and PIN.`
    : register
      ? `Operator console of the polishing cell. This address (${here.address}) is a local station's: register this screen with the station's token to sign in with a PIN here.`
      : `Operator console of the polishing cell. Sign in with your API key: it is exchanged for a session cookie that this browser keeps (the page itself never sees it).${here ? ` This browser (${here.address}) is Remote: it asks the cell's screen for control.` : ""}`;
  const first = register ? "station-token" : atStation ? "signin-name" : "key";
  if (!document.activeElement || document.activeElement === document.body) $(first).focus();
}

function signedOut(why) {
  for (const s of sockets) s.stop();
  sockets.length = 0;
  started = false;
  update({ me: null });
  $("app").hidden = true;
  $("signin-view").hidden = false;
  $("signin-msg").textContent = why || "";
  $("signin-msg").className = why ? "msg err" : "msg";
  $("signin-stop-msg").textContent = "";
  $("signin-stop-msg").className = "msg";
  document.activeElement?.blur();
  showSignIn();
}

let wired = false;
function wireOnce() {
  if (wired) return;
  wired = true;
  wireStatus(showView, { signedOut, unlocked });
  wireControls(() => { pollCell(); loadInk(); });
  wireAlarms(showView);
  wireRunsTable();
  wireTraining();
  wireModels(loadSurfacesAndModels);
  wireAnalysis();
  wireOrders();
  wireEvents();
  wireReports();
  onSelection(() => renderTrainingForm());
  $("theme").addEventListener("click", () => {
    const t = document.documentElement.dataset.theme === "dark" ? "light" : "dark";
    localStorage.setItem(THEME_KEY, t);
    applyTheme(t);
    trends.build();
    if (liveMap.inkMap) liveMap.setInk(liveMap.inkMap);
    liveMap.dirty = true;
  });
  $("sign-out").addEventListener("click", async () => {
    started = false; // no poll starts from here on, and the answer of one under way is ignored
    const res = await signOut();
    signedOut(res.ok ? "" : `signing out: ${res.error}`);
  });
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

async function start() {
  if (started) return;
  started = true;
  const linked = plotter.parseHash(location.hash); // a link to a run's plots, opened once signed in
  $("signin-view").hidden = true;
  $("app").hidden = false;
  wireOnce();
  // The role from the server, not from what this browser remembers.
  update({ role: null, me: null });
  const me = await whoAmI();
  if (me.state === "signed-out") {
    forget();
    signedOut("the session has ended: sign in again");
    return;
  }
  update({ role: me.state === "ok" ? me.role : null, me: me.state === "ok" ? me.me : null });
  trends.resize();
  await Promise.all([pollControl(), loadSurfacesAndModels(), loadBands(), loadAlarms(), loadLimits()]);
  const tele = new Socket("/ws/telemetry", timed(onTelemetry), onTelemetryState);
  const events = new Socket("/ws/events", onEvent, (s) => { if (s.state === "signed-out") socketRefused(events); });
  sockets.push(tele, events);
  window.__console.telemetry = tele;
  tele.start();
  events.start();
  if (linked) {
    showView("runs");
    openRun(linked.run, linked);
  }
}

async function signedInNow(res, clear) {
  const msg = $("signin-msg");
  msg.textContent = res.ok ? `${res.data.detail}` : `${res.error}`;
  msg.className = res.ok ? "msg ok" : "msg err";
  if (!res.ok) return;
  clear();
  update({ role: res.role });
  if ((await pollCell()) === "ok") start();
}

$("signin").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const res = await signIn($("key").value);
  await signedInNow(res, () => { $("key").value = ""; });
});

$("signin-person").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const res = await signInWithPin($("signin-name").value.trim(), $("signin-pin").value);
  $("signin-pin").value = "";
  await signedInNow(res, () => { $("signin-name").value = ""; });
});

$("station-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const res = await registerStation($("station-token").value.trim());
  const msg = $("signin-msg");
  msg.textContent = res.ok ? `this screen is registered as the local station ${res.data.station}` : res.error;
  msg.className = res.ok ? "msg ok" : "msg err";
  if (res.ok) {
    $("station-token").value = "";
    showSignIn();
  }
});

// The STOP on the sign-in view: straight to the API, no confirmation, as the status bar's.
const stopSignedOut = () => act($("signin-stop"), $("signin-stop-msg"), () => post("/api/v1/safety/protective-stop"));
$("signin-stop").addEventListener("click", stopSignedOut);
document.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape" && !ev.repeat && $("app").hidden && !$("signin-stop-box").hidden) {
    ev.preventDefault();
    stopSignedOut();
  }
});

// --- timers and the one animation loop ----------------------------------------------------------
setInterval(async () => {
  if (!started) return;
  if ((await pollCell()) === "signed-out" && started) {
    forget();
    signedOut("the session has ended: sign in again");
  }
}, 250);
setInterval(() => { if (started) pollControl(); }, 2000); // the events socket's fallback
// Who this browser is, and whether its console has locked (a refused command shows it at once).
setInterval(async () => {
  if (started && (await pollSession()) === "signed-out" && started) {
    forget();
    signedOut("the session has ended: sign in again");
  }
}, 5000);
setInterval(() => { if (started) { loadSurfacesAndModels(); loadAlarms(); } }, 5000);
setInterval(() => {
  if (!started || inkMissing) return;
  if (store.cell && store.cell.active_run) loadInk();
}, 1000);
setInterval(() => { if (started && current === "reports") loadReports(); }, 3000);
setInterval(() => { if (started && current === "orders") loadOrders(); }, 2000);
setInterval(() => { if (started) { renderStatus(); if (current === "diagnostics") diag.render(); } }, 1000);

let slot = 0;
function animate(now) {
  const t0 = performance.now();
  if (started && current === "operate") {
    // One drawing per animation frame: a trend chart, or the live map (every fifth frame at
    // least, when it has new points, and whenever no chart is behind).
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
  if (started) {
    perf.work.push(perf.pending + performance.now() - t0);
    if (perf.last) perf.interval.push(now - perf.last);
    if (perf.work.length > 20000) perf.take();
  }
  perf.pending = 0;
  perf.last = now;
  requestAnimationFrame(animate);
}
requestAnimationFrame(animate);

// First look: signed in already (the cookie), or the sign-in page.
(async () => {
  await loadRoutes();
  // Never signed in from this browser: the sign-in page, without asking (and logging) a 401.
  if (!storedRole()) {
    signedOut("");
    return;
  }
  const state = await pollCell();
  if (state === "signed-out") signedOut("");
  else if (state === "ok") start();
  else signedOut(store.cellError);
})();

