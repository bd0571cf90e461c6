// Every operator action, and the rules that disable a control with the reason: the role it needs,
// the mode that forbids it, who has control. The server checks everything again; a 409 or 422 it
// gives appears next to the control that caused it, in its own words.

import { act, get, hasRoute, latest, patch, post, say } from "./api.js";
import { activeModel, store, update } from "./state.js";
import { addGateRules, fillSelect, gate } from "./widgets.js";

const $ = (id) => document.getElementById(id);
const num = (id) => Number($(id).value);

const MODE_FIRST = {
  demonstration: "stop the demonstration first",
  autonomous: "stop the autonomous run first",
  fault: "reset the stop first",
};

/** The cell's rules for the gated controls (widgets.js gate(); the roles are its own rules):
 * each gives null when the control may be used, else the reason in words. */
const needsCell = (rule) => (c) => (c ? rule(c) : "waiting for the cell's state");
addGateRules({
  sim: needsCell((c) => (c.simulated ? null : "simulation only: this cell is real hardware")),
  idle: needsCell((c) => (c.mode === "idle" ? null : MODE_FIRST[c.mode] || `the cell is ${c.mode}`)),
  fault: needsCell((c) => (c.mode === "fault" ? null : "nothing to reset: no stop is latched")),
  moving: needsCell((c) => (c.mode === "demonstration" || c.mode === "autonomous" ? null
    : c.mode === "fault" ? "reset the stop first" : "start a demonstration or an autonomous run first")),
  run: needsCell((c) => (c.active_run ? null : "no run is recording")),
  model: needsCell(() => {
    const s = store.chosenSurface;
    return activeModel(s) ? null : `no active model for ${s || "this surface"}: an engineer activates one`;
  }),
  "route:control": () => (hasRoute("POST", "/api/v1/control") ? null
    : "no control-location route on this server"),
  control: needsCell(() => {
    const ctl = store.control;
    if (!ctl || ctl.missing) return null; // a server without control locations enforces none
    // This console's own side (GET /api/v1/session): a browser elsewhere is Remote.
    const mine = store.me && store.me.location;
    if (!mine || mine === "open") return null; // authentication off: every caller holds control
    if (ctl.location === mine) return null;
    return ctl.location === "local"
      ? "Local (the cell's screen) has control: ask for control"
      : "Remote (the MES) has control: take control first";
  }),
});

/** Enable or disable every gated control, with its reason beside it (main.js imports it here). */
export { gate };

function chosenSurfaceRow() {
  return store.surfaces.find((s) => s.name === store.chosenSurface) || null;
}

export function renderSurfaces() {
  const sel = $("surface-select");
  const names = store.surfaces.map((s) => s.name);
  if (!store.chosenSurface || !names.includes(store.chosenSurface)) {
    const cur = store.cell && store.cell.surface;
    store.chosenSurface = names.includes(cur) ? cur : names[0] || null;
  }
  fillSelect(sel, store.surfaces, { value: (s) => s.name, label: (s) => (s.label ? `${s.name} — ${s.label}` : s.name) });
  sel.value = store.chosenSurface || "";
  const m = activeModel(store.chosenSurface);
  const onCell = store.cell && store.cell.surface === store.chosenSurface;
  $("surface-model").textContent = `${onCell ? "on the cell" : "not on the cell"} · ${m ? `active model ${m.id} (${m.features})` : "no active model"}`;
  $("auto-model").textContent = m ? `model ${m.id} (${m.features}, α ${m.alpha == null ? "n/a" : m.alpha.toFixed(2)})` : "model: none active";
  const row = chosenSurfaceRow();
  const label = $("surface-label");
  if (row && document.activeElement !== label && label.dataset.for !== row.name) {
    label.value = row.label || "";
    label.dataset.for = row.name;
  }
}

const surfacesTurn = latest(); // reloaded on every change announced: the latest answer only
export async function loadSurfacesAndModels() {
  const fresh = surfacesTurn();
  const [s, m] = await Promise.all([get("/api/v1/surfaces"), get("/api/v1/models")]);
  if (!fresh()) return;
  const patchState = {};
  if (s.ok) patchState.surfaces = s.data;
  if (m.ok) patchState.models = m.data;
  update(patchState);
}

async function loadParams() {
  const r = await get("/api/v1/controller/params");
  if (!r.ok) {
    say($("params-msg"), r);
    return;
  }
  ["x", "y", "z"].forEach((ax, i) => {
    $(`m-${ax}`).value = r.data.mass_kg[i];
    $(`b-${ax}`).value = r.data.damping_n_s_per_m[i];
  });
}

function sector() {
  return $("push-sector").checked ? [num("sector-from"), num("sector-to")] : undefined;
}

async function push(force, button) {
  const body = { force, duration_s: num("push-duration") };
  const sec = sector();
  if (sec) body.sector_deg = sec;
  await act(button, $("push-msg"), () => post("/api/v1/sim/human-force", body));
}

// --- Moving the tool when idle: retract, and a jog held to run -------------------------------
// A jog starts on a press, is kept going by a hold message every HOLD_EVERY_MS while the button
// stays down, and stops on release; should the messages stop coming (the page gone or stalled,
// the network lost), the cell stops it by itself once its hold time (MotionPublic.hold_ms,
// 200 ms) lapses. The holds come from this page's main thread on purpose: a page too busy to see
// the button let go is too busy to hold the jog. A quarter of the hold time apart, a hold is
// still in time after a main-thread stall of 150 ms (software-drawn charts stall it for 50 ms).
const HOLD_EVERY_MS = 50;
let jogging = null; // { button, timer } of the jog under way here

function endJog(send) {
  const j = jogging;
  if (!j) return;
  jogging = null;
  clearInterval(j.timer);
  j.button.removeAttribute("aria-pressed");
  if (send) post("/api/v1/motion/jog/stop").then((r) => say($("motion-msg"), r, r.ok ? "jog stopped: the tool holds where it is" : undefined));
}

async function startJog(button) {
  if (button.disabled || jogging) return;
  const mine = { button, timer: null };
  jogging = mine;
  button.setAttribute("aria-pressed", "true");
  const dir = button.dataset.jog;
  const r = await post("/api/v1/motion/jog", { direction: dir });
  say($("motion-msg"), r);
  if (!r.ok) { if (jogging === mine) endJog(false); return; }
  if (jogging !== mine) { post("/api/v1/motion/jog/stop"); return; } // let go meanwhile
  mine.timer = setInterval(async () => {
    // A button gone or disabled (the view redrawn, the cell's state lost) is let go.
    if (!button.isConnected || button.disabled) { if (jogging === mine) endJog(true); return; }
    const h = await post("/api/v1/motion/jog/hold");
    if (!h.ok && jogging === mine) { // it stopped: contact, a stop, or the hold lapsed
      endJog(false);
      say($("motion-msg"), h);
    }
  }, HOLD_EVERY_MS);
}

function wireMotion(refresh) {
  $("retract").addEventListener("click", async (ev) => {
    await act(ev.currentTarget, $("motion-msg"), () => post("/api/v1/motion/retract"));
    refresh();
  });
  $("jog-stop").addEventListener("click", async (ev) => {
    endJog(false); // the stop below is sent with its answer shown
    await act(ev.currentTarget, $("motion-msg"), () => post("/api/v1/motion/jog/stop"));
  });
  for (const b of document.querySelectorAll("[data-jog]")) {
    b.addEventListener("pointerdown", (ev) => {
      if (ev.button !== 0) return;
      ev.preventDefault();
      b.setPointerCapture(ev.pointerId);
      startJog(b);
    });
    for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) {
      b.addEventListener(type, () => { if (jogging && jogging.button === b) endJog(true); });
    }
    b.addEventListener("contextmenu", (ev) => ev.preventDefault()); // a long touch is a hold
    // From the keyboard: held while Enter or Space is down.
    b.addEventListener("keydown", (ev) => {
      if ((ev.key === "Enter" || ev.key === " ") && !ev.repeat) { ev.preventDefault(); startJog(b); }
    });
    b.addEventListener("keyup", (ev) => {
      if ((ev.key === "Enter" || ev.key === " ") && jogging && jogging.button === b) endJog(true);
    });
    // Focus moved away while a key held it (Tab, a click elsewhere): its keyup never comes here.
    b.addEventListener("blur", () => { if (jogging && jogging.button === b) endJog(true); });
  }
  window.addEventListener("blur", () => endJog(true));
  document.addEventListener("visibilitychange", () => { if (document.hidden) endJog(true); });
}

/** The ink left on the workpiece, from GET /api/v1/cell/ink: on a nearly clean board, said
 * beside the demonstration's start with a fresh workpiece at hand (the server's rule). */
export function showInkLeft(m) {
  const warn = m && m.warning;
  const box = $("demo-ink-warn");
  if (box.hidden === !warn && $("demo-ink-text").textContent === (warn || "")) return;
  $("demo-ink-text").textContent = warn ? warn : "";
  box.hidden = !warn;
}

/** A fresh workpiece of the chosen surface (with its dense arc if ticked) on the cell. */
async function freshWorkpiece(refresh, button, out, okText) {
  const body = { surface: store.chosenSurface };
  if ($("dense-arc").checked) body.dense_arc_deg = [num("arc-from"), num("arc-to")];
  await act(button, out, () => post("/api/v1/sim/workpiece", body), okText);
  refresh();
}

export function wireControls(refresh) {
  wireMotion(refresh);
  // The same fresh workpiece, offered beside a nearly clean board's warning.
  $("demo-fresh").addEventListener("click", (ev) => freshWorkpiece(refresh, ev.currentTarget, $("demo-msg"), "a fresh workpiece is on the cell"));
  $("surface-select").addEventListener("change", (ev) => {
    update({ chosenSurface: ev.target.value });
  });
  $("workpiece").addEventListener("click", (ev) => freshWorkpiece(refresh, ev.currentTarget, $("workpiece-msg")));
  $("surface-label-save").addEventListener("click", async (ev) => {
    const row = chosenSurfaceRow();
    if (!row) return;
    const res = await act(ev.currentTarget, $("label-msg"), () => patch(`/api/v1/surfaces/${row.id}`, { label: $("surface-label").value }),
      `label of ${row.name} saved`);
    if (res.ok) loadSurfacesAndModels();
  });
  $("surface-create").addEventListener("click", async (ev) => {
    const body = {
      name: $("new-name").value.trim(),
      label: $("new-label").value,
      friction_mean: num("new-mu"),
      ink_removal_per_pa: Number($("new-k").value),
    };
    const res = await act(ev.currentTarget, $("create-msg"), () => post("/api/v1/surfaces", body),
      (r) => `surface ${r.data.name} created`);
    if (res.ok) {
      store.chosenSurface = res.data.name;
      loadSurfacesAndModels();
    }
  });
  $("tare").addEventListener("click", (ev) => act(ev.currentTarget, $("tare-msg"), () => post("/api/v1/sensors/tare")));
  $("demo-start").addEventListener("click", async (ev) => {
    const who = document.querySelector("input[name=vop]:checked").value;
    const seed = Math.floor(Math.random() * 100000);
    const body = {
      surface: store.chosenSurface,
      operator_label: $("demo-label").value,
      virtual_operator: who === "hand" ? null : who,
      cycles: num("demo-cycles"),
      seed,
    };
    const res = await act(ev.currentTarget, $("demo-msg"), () => post("/api/v1/demonstrations", body),
      (r) => `demonstration ${r.data.id} recording${who === "hand" ? ": the push controls below are your hand" : ` (virtual ${who}, seed ${seed})`}`);
    if (res.ok) refresh();
  });
  $("auto-start").addEventListener("click", async (ev) => {
    const body = { surface: store.chosenSurface, cycles: num("auto-cycles") };
    const res = await act(ev.currentTarget, $("auto-msg"), () => post("/api/v1/autonomous", body),
      (r) => `autonomous run ${r.data.id} started`);
    if (res.ok) refresh();
  });
  $("run-stop").addEventListener("click", async (ev) => {
    const id = store.cell && store.cell.active_run;
    if (!id) return;
    await act(ev.currentTarget, $("runstop-msg"), () => post(`/api/v1/runs/${id}/stop`), (r) => `run ${r.data.id}: ${r.data.status}`);
    refresh();
  });
  for (const b of document.querySelectorAll("[data-push]")) {
    b.addEventListener("click", (ev) => {
      const f = num("push-force");
      const dir = ev.currentTarget.dataset.push.split(",").map(Number);
      push(dir.map((d) => d * f), ev.currentTarget);
    });
  }
  $("push-vector").addEventListener("click", (ev) => push([num("push-x"), num("push-y"), num("push-z")], ev.currentTarget));
  $("params-load").addEventListener("click", loadParams);
  $("params-apply").addEventListener("click", async (ev) => {
    const body = {
      mass_kg: ["x", "y", "z"].map((a) => num(`m-${a}`)),
      damping_n_s_per_m: ["x", "y", "z"].map((a) => num(`b-${a}`)),
    };
    await act(ev.currentTarget, $("params-msg"), () => patch("/api/v1/controller/params", body), "applied");
  });
  loadParams();
}
