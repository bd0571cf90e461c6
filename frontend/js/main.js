// The console's shell: sign-in, then the status bar, the views, the sockets, the page's clock and
// its one animation loop. The live view (the trends, the map, what telemetry feeds) is live.js;
// the store's feed, the events socket, is sync.js.

import { act, loadRoutes, post } from "./api.js";
import { wireAlarms, loadAlarms, renderAlarms } from "./alarms.js";
import { gate, loadSurfacesAndModels, renderSurfaces, wireControls } from "./controls.js";
import {
  diag, drawFrame, inkDue, liveMap, loadBands, loadInk, loadLimits, onTelemetry, onTelemetryState,
  perf, restyle, ring, stats, trends, wireLive,
} from "./live.js";
import { loadFacets, loadRunsTable, onSelection, openRun, wireRunsTable } from "./workspace/runs.js";
import * as plotter from "./workspace/plotter.js";
import { loadTrainingRuns, onTrainingEvent, renderTrainingForm, wireTraining } from "./workspace/training.js";
import { loadActivations, renderModels, wireModels } from "./workspace/models.js";
import { renderAnalysis, wireAnalysis } from "./workspace/analysis.js";
import { loadOrders, wireOrders } from "./workspace/orders.js";
import { loadEvents, wireEvents } from "./workspace/events.js";
import { loadReports, wireReports } from "./reports.js";
import { forget, registerStation, signIn, signInWithPin, signOut, storedRole, whereAmI, whoAmI } from "./session.js";
import { pollCell, pollControl, pollSession, renderStatus, wireStatus } from "./status.js";
import { store, subscribe, update } from "./state.js";
import { feedStats, onChange, startFeed, stopFeed } from "./sync.js";
import { Socket } from "./telemetry.js";
import { hideViewer, showViewer } from "./viewer3d.js";

const $ = (id) => document.getElementById(id);

// --- theme: light by default, dark as an option, remembered -------------------------------------
const THEME_KEY = "polishcell.theme";
function applyTheme(t) {
  document.documentElement.dataset.theme = t;
  $("theme").textContent = t === "dark" ? "Light theme" : "Dark theme";
}
applyTheme(localStorage.getItem(THEME_KEY) === "dark" ? "dark" : "light");

// A debug hook for tests and the browser's console; `telemetry` is the telemetry socket (a
// Socket from telemetry.js) once signed in.
// `events` is the events socket, the store's feed, and `feed` what it took (sync.js).
window.__console = { ring, stats, trends, liveMap, diag, store, perf, plotter, feed: feedStats, telemetry: null, events: null };

// --- views -------------------------------------------------------------------------------------
let current = "operate";
function showView(name, { linked = false } = {}) {
  // The 3D view is unloaded when left: its software-rendered WebGL would take the trends' frames.
  if (current === "viewer3d" && name !== "viewer3d") hideViewer();
  // The address names the run's plots while the runs view shows them, nothing otherwise.
  if (name === "runs") { if (!linked) plotter.keepInAddress(); } // a link's address stays as it came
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

// A link to a run's plots followed in this page (pasted into the address, or back and forward
// through the history): its run and view open. The plots keep their own view in the address with
// replaceState, which fires no hashchange.
window.addEventListener("hashchange", () => {
  const linked = plotter.parseHash(location.hash);
  if (!started || !linked) return;
  showView("runs", { linked: true });
  openRun(linked.run, linked);
});

// --- the events socket's changes → the views that show them (sync.js) ---------------------------
onChange("alarms", () => { loadAlarms(); if (current === "events") loadEvents(); });
onChange("models", loadSurfacesAndModels);
onChange("surfaces", loadSurfacesAndModels);
onChange("training", () => { if (current === "training") loadTrainingRuns(); });
onChange("runs", loadSurfacesAndModels); // a run's end can change a surface's models' figures
onChange("runs", () => {
  loadBands();
  if (current === "runs") loadRunsTable();
  if (current === "orders") loadOrders();
  if (current === "events") loadEvents();
});
onChange("orders", () => { if (current === "orders") loadOrders(); });
onChange("reports", () => { if (current === "reports") loadReports(); });

function onEvent(msg) {
  if (msg.type !== "training") return;
  onTrainingEvent(msg);
  if (msg.status !== "running" && msg.status !== "queued") loadSurfacesAndModels();
}

// --- state → screen ------------------------------------------------------------------------------
subscribe(() => {
  renderStatus();
  renderSurfaces();
  renderAlarms();
  if (current === "models") renderModels();
  if (current === "training") renderTrainingForm();
  gate();
});

// --- sign-in and start --------------------------------------------------------------------------
let started = false;
const sockets = []; // the telemetry socket and the events socket (the store's feed, sync.js)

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
  stopFeed();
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
  wireControls(() => loadInk());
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
    restyle();
  });
  $("sign-out").addEventListener("click", async () => {
    started = false; // no poll starts from here on, and the answer of one under way is ignored
    const res = await signOut();
    signedOut(res.ok ? "" : `signing out: ${res.error}`);
  });
  wireLive();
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
  const tele = new Socket("/ws/telemetry", onTelemetry, (s) => {
    onTelemetryState(s);
    if (s.state === "signed-out") socketRefused(tele);
  });
  window.__console.telemetry = tele;
  tele.start();
  const events = startFeed({ refused: socketRefused, each: onEvent });
  window.__console.events = events;
  sockets.push(tele, events);
  if (linked) {
    showView("runs", { linked: true });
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
// Nothing else polls while the events socket is live (sync.js). Who this browser is, and whether
// its console has locked, is its session's own (the events socket is everyone's): asked every 5 s
// (a refused command shows a lock at once).
setInterval(async () => {
  if (started && (await pollSession()) === "signed-out" && started) {
    forget();
    signedOut("the session has ended: sign in again");
  }
}, 5000);
// The page's own clock: a run's elapsed time, a connection gone stale, the diagnostics, and the
// ink map while a run removes ink (read once a second: it is data, not a state).
let clockTurn = 0;
setInterval(() => {
  if (!started) return;
  renderStatus();
  if (current === "diagnostics") diag.render();
  clockTurn += 1;
  if (clockTurn % 2 === 0 && inkDue()) loadInk();
}, 500);

function animate(now) {
  const t0 = performance.now();
  if (started && current === "operate") drawFrame();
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

