// The status bar: mode and phase, the latched safety reason, the connection, surface and active
// model, the run and its elapsed time, who has control and the hand-over between Local and Remote,
// the console's lock, one flag for diagnostics, STOP and reset. Who is signed in shows at the tabs'
// end.

import { act, clock, esc, get, hasRoute, onLocked, parseTime, post, say } from "./api.js";
import { noteActivity, signedInBy, unlock } from "./session.js";
import { activeModel, store, update } from "./state.js";

const $ = (id) => document.getElementById(id);

let runStarted = null; // {id, at: Date, kind}
let diag = null;

export function setDiagnostics(d) {
  diag = d;
}

export async function pollCell() {
  const r = await get("/api/v1/cell");
  if (r.status === 401) return "signed-out";
  if (!r.ok) {
    update({ cellError: r.error });
    return "error";
  }
  if (r.data.active_run && (!runStarted || runStarted.id !== r.data.active_run)) {
    runStarted = { id: r.data.active_run, at: null, kind: "" };
    get(`/api/v1/runs/${r.data.active_run}`).then((run) => {
      if (run.ok && runStarted && runStarted.id === run.data.id) {
        runStarted.at = parseTime(run.data.started_at);
        runStarted.kind = run.data.kind;
      }
    });
  }
  if (!r.data.active_run) runStarted = null;
  update({ cell: r.data, cellError: "" });
  return "ok";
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

export function renderStatus() {
  const c = store.cell;
  const t = store.telemetry;
  if (c) {
    const mode = $("mode");
    mode.textContent = MODE_WORDS[c.mode] || c.mode.toUpperCase();
    $("phase").textContent = c.phase && c.phase !== "none" ? `phase: ${c.phase}` : "";
    mode.className = `v ${c.mode === "fault" ? "abn-high" : ""}`;
    const trip = $("tripped");
    trip.textContent = c.tripped ? `latched: ${c.tripped}` : "no stop latched";
    trip.className = `v ${c.tripped ? "abn-high" : "normal"}`;
    trip.title = c.tripped || "";
    const model = activeModel(c.surface);
    $("surface").textContent = c.surface || "no workpiece";
    $("surface").title = c.surface || "";
    $("model").textContent = model ? `model ${model.id} (${model.features})` : "none";
    const run = $("run");
    if (c.active_run) {
      run.textContent = `${c.active_run} · ${elapsed() || "…"}`;
      $("run-kind").textContent = runStarted && runStarted.kind ? runStarted.kind : "";
    } else {
      run.textContent = "none";
      $("run-kind").textContent = "";
    }
  } else if (store.cellError) {
    $("mode").textContent = "unknown";
    $("tripped").textContent = store.cellError;
    $("tripped").className = "v abn-high";
  }
  // Connection: the telemetry socket, and whether the REST API answers.
  const conn = $("connection");
  if (store.cellError && store.cellError.startsWith("no answer")) {
    conn.textContent = "LOST · no answer";
    conn.className = "v abn-high";
  } else if (t.state === "live") {
    conn.textContent = "live";
    conn.className = "v normal";
  } else if (t.state === "lost") {
    conn.textContent = `LOST · retry ${t.attempt}`;
    conn.title = t.reason || "";
    conn.className = "v abn-high";
  } else {
    conn.textContent = t.state === "signed-out" ? "signed out" : "connecting…";
    conn.className = "v";
  }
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
  // One abnormal flag for diagnostics.
  const flag = $("diag-flag");
  const issues = diag ? diag.issues() : [];
  if (issues.length) {
    flag.textContent = `${issues[0]}${issues.length > 1 ? ` (+${issues.length - 1})` : ""}`;
    flag.className = "abn-med";
  } else {
    flag.textContent = "normal";
    flag.className = "";
  }
  const who = me ? whoText(me) : store.role ? `signed in as ${store.role}` : "role unknown: sign in again to see it";
  if ($("role").textContent !== who) $("role").textContent = who;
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
      stop();
    }
  });
  const dlg = $("reset-dialog");
  $("reset").addEventListener("click", () => {
    const c = store.cell;
    $("reset-reason").innerHTML = c && c.tripped ? `Latched: <b>${esc(c.tripped)}</b>` : "";
    dlg.showModal();
  });
  $("reset-cancel").addEventListener("click", () => dlg.close());
  $("reset-confirm").addEventListener("click", async () => {
    dlg.close();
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
  setInterval(() => { if (store.cell && store.cell.active_run) renderStatus(); }, 1000);
}
