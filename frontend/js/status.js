// The status bar: mode and phase, the latched safety reason, the connection (and whether its frames
// are fresh), whether the tool is in contact, surface and active model, the run and its elapsed
// time, who has control and the hand-over between Local and Remote, the console's lock, one flag
// for diagnostics, STOP and reset (confirmed inline, never in a modal). Who is signed in shows in
// the alarm row under it.

import { act, clock, fitText, get, hasRoute, onLocked, parseTime, post, say } from "./api.js";
import { noteActivity, signedInBy, unlock } from "./session.js";
import { activeModel, store, update } from "./state.js";

const $ = (id) => document.getElementById(id);

let runStarted = null; // {id, at: Date, kind}
let diag = null;

// The telemetry as it arrives (main.js writes it per frame: a plain write, no store update):
// when the newest frame came (performance.now()), how long it had been under way (ms from the
// server's send, where the clocks agree: as FrameStats measures it, else null), its last tick's
// cell time, and when the socket last opened.
export const feed = { frameAt: 0, transitMs: null, lastTickT: NaN, openAt: 0 };
// The newest frame older than this while the cell's clock runs: the connection is stale, even
// with its socket open.
export const STALE_S = 0.5;
// When the cell's clock was last seen to move (its state's t_s, pushed at least once a second,
// or a telemetry frame's newest tick): a headless cell that is idle does not tick, and then no
// frame is due.
let cellMovedAt = -Infinity;
const TICKING_MS = 2500; // the state comes once a second: two may be late under load

/** The cell's clock moved within the last 2.5 s. */
export function cellTicking(now = performance.now()) {
  return now - cellMovedAt < TICKING_MS;
}

/** A telemetry frame brought ticks newer than any before: the cell's clock moves. */
export function noteClockMoved(now = performance.now()) {
  cellMovedAt = now;
}

export function setDiagnostics(d) {
  diag = d;
}

/** The cell's state, asked for (GET /api/v1/cell): "ok", "signed-out" or "error". The events
 * socket pushes the same state (applyCell); this is its first read, and the fallback while the
 * socket is not live. */
export async function pollCell() {
  const r = await get("/api/v1/cell");
  if (r.status === 401) return "signed-out";
  if (!r.ok) {
    update({ cellError: r.error });
    return "error";
  }
  applyCell(r.data);
  return "ok";
}

// The cell's state arrives by two ways (a poll's answer, the socket's push): only the newest, by
// the cell's clock, is kept, unless the clock started again (a new cell process).
/** The cell's state (GET /api/v1/cell's body) into the store. */
export function applyCell(c) {
  const prev = store.cell;
  if (prev && c.t_s < prev.t_s && c.t_s > prev.t_s - 1) return; // an older state, overtaken
  if (c.active_run && (!runStarted || runStarted.id !== c.active_run)) {
    runStarted = { id: c.active_run, at: null, kind: "" };
    get(`/api/v1/runs/${c.active_run}`).then((run) => {
      if (run.ok && runStarted && runStarted.id === run.data.id) {
        runStarted.at = parseTime(run.data.started_at);
        runStarted.kind = run.data.kind;
      }
    });
  }
  if (!c.active_run) runStarted = null;
  // (Moved between two states: the first alone says nothing of a clock that runs.)
  if (prev && prev.t_s !== c.t_s) cellMovedAt = performance.now();
  update({ cell: c, cellError: "" });
}

// Bumped by every control state that is surely the newest (a hand-over's own answer, the event
// of a change): a poll sent before it is answered with an older state, which must not show.
let controlTurn = 0;

/** A control state from an event or a command's answer: newer than any poll under way. */
export function setControl(control) {
  controlTurn += 1;
  update({ control });
}

export async function pollControl() {
  const turn = controlTurn;
  if (!hasRoute("GET", "/api/v1/control")) {
    update({ control: { missing: "this server has no control-location route (GET /api/v1/control)" } });
    return;
  }
  const r = await get("/api/v1/control");
  if (turn !== controlTurn) return;
  if (r.status === 404) {
    update({ control: { missing: "this server has no control-location route (GET /api/v1/control answered 404)" } });
  } else if (r.ok) {
    update({ control: r.data });
  }
}

/** Who this browser is (GET /api/v1/session): "ok", "signed-out" or "error". */
export async function pollSession() {
  if (!hasRoute("GET", "/api/v1/session")) return "ok";
  const r = await get("/api/v1/session");
  if (r.status === 401) return "signed-out";
  if (!r.ok || !r.data) return "error";
  update({ me: r.data, role: r.data.role });
  return "ok";
}

/** "A. Operator · operator · Local (station 127.0.0.1)": who is signed in, and where. */
export function whoText(me) {
  const where = me.location === "local" ? `Local (${me.station || "a local station"})`
    : me.location === "remote" ? "Remote" : "authentication off";
  return `${me.name} · ${me.role} · ${where}`;
}

// The Control item's one button, by where this session is and who holds control.
const HANDOVER = {
  take: { label: "Take control", call: () => post("/api/v1/control", { location: "local" }), ok: "this screen has control (Local)" },
  "give-remote": { label: "Give to Remote", call: () => post("/api/v1/control", { location: "remote" }), ok: "control given to Remote" },
  ask: { label: "Ask for control", call: () => post("/api/v1/control/request"), ok: "asked Local for control: Local answers on the cell's screen" },
  withdraw: { label: "Withdraw request", call: () => post("/api/v1/control/request/answer", { accept: false }), ok: "request for control withdrawn" },
  "give-local": { label: "Give to Local", call: () => post("/api/v1/control", { location: "local" }), ok: "control given to Local (the cell's screen)" },
};

function handoverAction(ctl, me) {
  const local = ctl.location === "local";
  if (me && me.location === "remote") {
    if (!local) return "give-local";
    return ctl.request ? "withdraw" : "ask";
  }
  // A Local session, or authentication off (which holds control anywhere).
  return local ? "give-remote" : "take";
}

function renderHandover(ctl, me) {
  const banner = $("handover-banner");
  const text = $("handover-text");
  const req = ctl && !ctl.missing ? ctl.request : null;
  const remote = me && me.location === "remote";
  let words = "";
  if (req && !remote) {
    const at = clock(parseTime(req.at));
    words = `${req.by} asks for control (since ${at})`;
  } else if (req) {
    words = "waiting for Local to answer your request";
  } else if (ctl && !ctl.missing) {
    words = "no request for control open";
  }
  if (text.textContent !== words) text.textContent = words;
  text.className = req ? "" : "small";
  banner.classList.toggle("open", Boolean(req));
  $("handover-accept").hidden = !req || remote;
  $("handover-decline").hidden = !req || remote;
}

function minutes(s) {
  if (!Number.isFinite(s)) return "a while";
  if (s < 60) return `${s.toFixed(0)} s`;
  const m = s / 60;
  return `${Number.isInteger(m) ? m : m.toFixed(1)} min`;
}

function renderLock(me) {
  const bar = $("lock-bar");
  const locked = Boolean(me && me.locked);
  if (bar.hidden === !locked) return;
  bar.hidden = !locked;
  if (!locked) {
    $("unlock-pin").value = "";
    $("unlock-msg").textContent = "";
    $("unlock-msg").className = "msg";
    return;
  }
  $("lock-what").textContent = `Locked after ${minutes(me.lock_after_s)} without use`;
  const byPin = signedInBy() === "pin";
  $("lock-pin-box").hidden = !byPin;
  $("lock-sign-in").hidden = byPin;
}

const MODE_WORDS = { idle: "IDLE", demonstration: "DEMONSTRATION", autonomous: "AUTONOMOUS", fault: "STOPPED" };

function elapsed() {
  if (!runStarted || !runStarted.at) return "";
  const s = Math.max(0, (Date.now() - runStarted.at.getTime()) / 1000);
  const m = Math.floor(s / 60);
  return `${m}:${String(Math.floor(s % 60)).padStart(2, "0")}`;
}

/** Text and class of an element, written only where they change. */
function show(el, text, cls, title) {
  if (el.textContent !== text) el.textContent = text;
  if (cls !== undefined && el.className !== cls) el.className = cls;
  if (title !== undefined && el.title !== title) el.title = title;
}

/** The Connection item: the REST API's answer, the telemetry socket, and its frames' age. */
function connection(t, c, now = performance.now()) {
  if (store.cellError && store.cellError.startsWith("no answer")) return ["LOST · no answer", "v abn-high", store.cellError];
  if (t.state === "lost") return [`LOST · retry ${t.attempt}`, "v abn-high", t.reason || ""];
  if (t.state !== "live") return [t.state === "signed-out" ? "signed out" : "connecting", "v", ""];
  // The socket is open: stale when the cell ticks on and its newest frame here is too old (a
  // headless cell that is idle does not tick: then no frame is due). A frame's age: the time
  // since it came, plus the time it was under way (a page that falls behind reads frames that
  // came long after they were sent).
  const behind = !Number.isFinite(feed.lastTickT) || (c && c.t_s > feed.lastTickT);
  const since = Math.max(feed.frameAt, feed.openAt);
  const transit = feed.frameAt >= feed.openAt && feed.transitMs !== null ? feed.transitMs : 0;
  const age = (now - since + transit) / 1000;
  if (c && behind && cellTicking(now) && since > 0 && age > STALE_S) {
    const what = feed.frameAt >= feed.openAt ? `newest frame ${age.toFixed(1)} s old` : `no frame in ${age.toFixed(1)} s`;
    return [`stale: ${what}`, "v abn-med", `the socket is open, but the cell's clock runs on and no telemetry frame came for over ${STALE_S} s`];
  }
  return ["live", "v normal", ""];
}

export function renderStatus() {
  const c = store.cell;
  const t = store.telemetry;
  if (c) {
    show($("mode"), MODE_WORDS[c.mode] || c.mode.toUpperCase(), `v ${c.mode === "fault" ? "abn-high" : ""}`);
    show($("phase"), c.phase && c.phase !== "none" ? `phase: ${c.phase}` : "");
    // The latched stop's reason fills the Safety item (two rows high, five lines): where it is
    // longer it is abridged by api.js's rule, up to its last clause that fits; the whole text is
    // in the title and in the Alarms view.
    const trip = $("tripped");
    show(trip, trip.textContent, `v ${c.tripped ? "abn-high" : "normal"}`);
    if (c.tripped) fitText(trip, c.tripped, (t) => `latched: ${t}`);
    else fitText(trip, "no stop latched");
    // Contact: a pad still pressed after a stop is what an operator must see before a reset.
    const touching = Boolean(c.in_contact);
    show($("contact"), touching ? "in contact" : "clear",
      `v ${touching && c.mode === "fault" ? "abn-med" : "normal"}`,
      touching ? "the tool's pad is on the workpiece (the cell's in_contact)" : "the tool's pad is off the workpiece");
    const model = activeModel(c.surface);
    show($("surface"), c.surface || "no workpiece", undefined, c.surface || "");
    // "#12 · nocopy": the key says it is the active model.
    show($("model"), model ? `#${model.id} · ${model.features}` : "none", undefined, model ? `model ${model.id} (${model.features})` : "");
    if (c.active_run) {
      const e = elapsed();
      show($("run"), e ? `${c.active_run} · ${e}` : `${c.active_run}`);
      show($("run-kind"), runStarted && runStarted.kind ? runStarted.kind : "");
    } else {
      show($("run"), "none");
      show($("run-kind"), "");
    }
  } else if (store.cellError) {
    show($("mode"), "unknown");
    show($("tripped"), $("tripped").textContent, "v abn-high");
    fitText($("tripped"), store.cellError);
  }
  const [ct, cc, ctitle] = connection(t, c);
  show($("connection"), ct, cc, ctitle);
  renderResetConfirm(c);
  // Control location, who handed it over, and the hand-over's one button.
  const ctl = store.control;
  const me = store.me;
  const btn = $("take-control");
  if (!ctl) {
    $("control").textContent = "—";
  } else if (ctl.missing) {
    $("control").textContent = "—";
    $("control").title = ctl.missing;
    btn.dataset.missing = "1";
  } else {
    const local = ctl.location === "local";
    $("control").textContent = local ? "Local" : "Remote";
    const since = clock(parseTime(ctl.changed_at));
    $("control").title = `since ${since}, handed over by ${ctl.changed_by || "?"}`;
    $("control-by").textContent = ctl.changed_by ? `by ${ctl.changed_by}` : "";
    $("control-by").title = `handed over by ${ctl.changed_by || "?"} at ${since}`;
    const action = handoverAction(ctl, me);
    btn.dataset.action = action;
    if (btn.textContent !== HANDOVER[action].label) btn.textContent = HANDOVER[action].label;
    delete btn.dataset.missing;
  }
  renderHandover(ctl, me);
  renderLock(me);
  // One abnormal flag for diagnostics: the first condition raised (each with hysteresis, see
  // diagnostics.js), naming its figure and limit.
  const flag = $("diag-flag");
  const issues = diag ? diag.issues() : [];
  if (issues.length) {
    const more = issues.length > 1 ? ` (+${issues.length - 1})` : "";
    show(flag, flag.textContent, "abn-med");
    fitText(flag, issues[0], (t) => `${t}${more}`); // at most four lines: the bar keeps its height
    flag.title = issues.join("\n");
  } else {
    show(flag, flag.textContent, "");
    fitText(flag, "normal");
  }
  const who = me ? whoText(me) : store.role ? `signed in as ${store.role}` : "role unknown: sign in again to see it";
  if ($("role").textContent !== who) $("role").textContent = who;
}

// --- Reset, confirmed inline --------------------------------------------------------------------
// Reset opens a confirmation beside it, over the status items (never over the STOP, never modal):
// what the reset clears, Confirm and Cancel. Esc presses the STOP first, as everywhere, then
// cancels it; it closes by itself when no stop is latched any more.

let confirming = false;

function renderResetConfirm(c) {
  if (!confirming) return;
  if (!c || c.mode !== "fault") {
    closeResetConfirm();
    return;
  }
  show($("reset-reason"), c.tripped ? `latched: ${c.tripped}` : "the latched fault");
}

function openResetConfirm() {
  confirming = true;
  $("reset-confirm-box").hidden = false;
  $("reset").setAttribute("aria-expanded", "true");
  renderResetConfirm(store.cell);
  if (confirming) $("reset-cancel").focus();
}

export function closeResetConfirm() {
  if (!confirming) return;
  confirming = false;
  $("reset-confirm-box").hidden = true;
  $("reset").setAttribute("aria-expanded", "false");
}

// A confirmation in the status bar fades after a while; a refusal stays until the next action.
let clearTimer = null;
function fadeOk() {
  clearTimeout(clearTimer);
  clearTimer = setTimeout(() => {
    const out = $("status-msg");
    if (out.classList.contains("ok")) { out.textContent = ""; out.className = "msg"; }
  }, 10000);
}

/**
 * Wire the status bar. `session.signedOut(why)` shows the sign-in view; `session.unlocked()`
 * runs once a locked console is unlocked.
 */
export function wireStatus(showView, session) {
  new MutationObserver(fadeOk).observe($("status-msg"), { childList: true, characterData: true, subtree: true });
  const stop = () => {
    const out = $("status-msg");
    // Straight to the API, no confirmation: a stop is always allowed.
    act($("stop"), out, () => post("/api/v1/safety/protective-stop"));
  };
  $("stop").addEventListener("click", stop);
  document.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape" && !ev.repeat && !$("app").hidden) {
      ev.preventDefault();
      stop(); // the STOP first: its request leaves before anything else is done
      closeResetConfirm();
    }
  });
  $("reset").addEventListener("click", () => {
    if (confirming) closeResetConfirm();
    else openResetConfirm();
  });
  $("reset-cancel").addEventListener("click", () => closeResetConfirm());
  $("reset-confirm").addEventListener("click", async () => {
    closeResetConfirm();
    await act($("reset"), $("status-msg"), () => post("/api/v1/safety/reset"));
    pollCell();
  });
  $("take-control").addEventListener("click", async () => {
    const btn = $("take-control");
    if (btn.dataset.missing) {
      say($("status-msg"), { ok: false, status: 404, error: "this server has no control-location route yet (POST /api/v1/control)" });
      return;
    }
    const what = HANDOVER[btn.dataset.action] || HANDOVER[handoverAction(store.control || {}, store.me)];
    const res = await act(btn, $("status-msg"), what.call, what.ok);
    if (res.ok) setControl(res.data);
  });
  const answer = async (button, accept) => {
    const by = store.control && store.control.request ? store.control.request.by : "Remote";
    const res = await act(button, $("status-msg"),
      () => post("/api/v1/control/request/answer", { accept }),
      accept ? `control given to ${by} (Remote), at its request` : `request from ${by} declined: Local keeps control`);
    if (res.ok) setControl(res.data);
  };
  $("handover-accept").addEventListener("click", () => answer($("handover-accept"), true));
  $("handover-decline").addEventListener("click", () => answer($("handover-decline"), false));

  // The console's lock: a session idle past lock_after_s reads and may STOP, nothing else.
  onLocked(() => {
    if (store.me && !store.me.locked) update({ me: { ...store.me, locked: true } });
    pollSession();
  });
  const touched = () => { if (!$("app").hidden) noteActivity(store.me); };
  document.addEventListener("pointerdown", touched, true);
  document.addEventListener("keydown", touched, true);
  $("lock-bar").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const pin = $("unlock-pin").value;
    const res = await act($("unlock"), $("unlock-msg"), () => unlock(pin));
    $("unlock-pin").value = "";
    if (res.ok) {
      say($("status-msg"), res);
      if (store.me) update({ me: { ...store.me, locked: false } });
      session.unlocked();
      pollSession();
    } else if (res.status === 409) {
      $("lock-sign-in").hidden = false; // no PIN to unlock with: the key signs in again
    }
  });
  $("lock-sign-in").addEventListener("click", () => {
    session.signedOut(`this console locked after ${minutes(store.me && store.me.lock_after_s)} without use: sign in again`);
  });
  $("diag-flag").addEventListener("click", () => showView("diagnostics"));
}
