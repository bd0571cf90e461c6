// The status bar: mode and phase, the latched safety reason, the connection, surface and active
// model, the run and its elapsed time, who has control, one flag for diagnostics, STOP and reset.

import { act, esc, get, hasRoute, parseTime, post, say } from "./api.js";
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

export async function pollControl() {
  if (!hasRoute("GET", "/api/v1/control")) {
    update({ control: { missing: "this server has no control-location route (GET /api/v1/control)" } });
    return;
  }
  const r = await get("/api/v1/control");
  if (r.status === 404) {
    update({ control: { missing: "this server has no control-location route (GET /api/v1/control answered 404)" } });
  } else if (r.ok) {
    update({ control: r.data });
  }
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
  // Control location.
  const ctl = store.control;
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
    $("control").title = ctl.changed_at ? `since ${ctl.changed_at} (${ctl.changed_by || "?"})` : "";
    btn.textContent = local ? "Give to Remote" : "Take control";
    delete btn.dataset.missing;
  }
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
  $("role").textContent = store.role ? `signed in as ${store.role}` : "role unknown: sign in again to see it";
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

export function wireStatus(showView) {
  new MutationObserver(fadeOk).observe($("status-msg"), { childList: true, characterData: true, subtree: true });
  const stop = () => {
    const out = $("status-msg");
    // Straight to the API, no confirmation: a stop is always allowed.
    act($("stop"), out, () => post("/api/v1/safety/estop"));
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
    const want = store.control && store.control.location === "local" ? "remote" : "local";
    const res = await act(btn, $("status-msg"), () => post("/api/v1/control", { location: want }),
      want === "local" ? "this screen has control (Local)" : "control given to Remote (the MES)");
    if (res.ok) update({ control: res.data });
  });
  $("diag-flag").addEventListener("click", () => showView("diagnostics"));
  setInterval(() => { if (store.cell && store.cell.active_run) renderStatus(); }, 1000);
}
