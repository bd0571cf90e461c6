// Training: pick runs (those ticked in Runs, or all of a surface's demonstrations) and a feature
// set, start; follow it by fold and epoch (a progress bar with the time left) from /ws/events,
// cancel; afterwards the per-fold RMSE beside the constant and record-and-play baselines, and the
// predicted against the measured F_h,n of every held-out trial (the thesis's Fig. 4.2).

import { act, clock, esc, get, latest, num, parseTime, post, say } from "../api.js";
import { Chart } from "../chart.js";
import { store } from "../state.js";
import { eventsLive } from "../sync.js";
import { fillSelect, may } from "../widgets.js";
import { selection } from "./runs.js";

const $ = (id) => document.getElementById(id);
const ACTIVE = ["queued", "running"];

let current = null; // the training run shown
let fig = [];
let poll = null;

function secs(s) {
  if (!Number.isFinite(s)) return "estimating…";
  if (s < 90) return `about ${Math.max(1, Math.round(s))} s left`;
  return `about ${Math.round(s / 60)} min left`;
}

// The feature sets as the server has them (GET /api/v1/feature-sets): its default chosen, and
// what each set's model meets at activation said before anyone trains one.
let featureSets = null;
let asking = null; // the request under way (one at a time; a failure is asked again later)
let defaulted = false; // the server's default chosen once; the user's choice kept after

function loadFeatureSets() {
  if (featureSets || asking) return;
  asking = askFeatureSets().finally(() => { asking = null; });
}

async function askFeatureSets() {
  const r = await get("/api/v1/feature-sets");
  if (!r.ok) { $("tr-features-note").textContent = `feature sets: ${r.error}`; await new Promise((ok) => setTimeout(ok, 5000)); return; }
  featureSets = r.data;
  const sel = $("tr-features");
  fillSelect(sel, featureSets, { value: (f) => f.name,
    label: (f) => `${f.name}${f.default ? " (default)" : ""}${f.fed_back ? ", fed-back inputs" : ", no fed-back inputs"}` });
  const d = featureSets.find((f) => f.default);
  if (d && !defaulted) sel.value = d.name;
  defaulted = true;
  renderFeatureNote();
}

function renderFeatureNote() {
  const f = featureSets && featureSets.find((x) => x.name === $("tr-features").value);
  const note = $("tr-features-note");
  note.textContent = f ? `At activation: ${f.activation}.` : "";
  note.className = f && f.fed_back ? "small abn-med" : "small";
}

export function renderTrainingForm() {
  loadFeatureSets();
  fillSelect($("tr-surface"), store.surfaces.map((s) => s.name));
  const picked = [...selection].sort((a, b) => a - b);
  $("tr-picked").textContent = picked.length ? `the ${picked.length} runs ticked in Runs: ${picked.join(", ")}` : "the runs ticked in Runs (none ticked yet)";
  const fromPicked = $("tr-src-picked").checked;
  const engineer = may("engineer");
  const running = current && ACTIVE.includes(current.status);
  const why = !engineer ? "needs the engineer role" : fromPicked && !picked.length ? "tick runs in the Runs view first, or train on a surface's demonstrations"
    : running ? `training run ${current.id} is still ${current.status}` : "";
  $("tr-start").disabled = Boolean(why);
  $("why-tr-start").textContent = why;
  $("tr-cancel").disabled = !(running && engineer);
}

const runsTurn = latest(); // reloaded on every change announced: the latest answer only
export async function loadTrainingRuns() {
  const fresh = runsTurn();
  const r = await get("/api/v1/training-runs");
  if (!fresh()) return;
  if (!r.ok) {
    say($("tr-msg"), r);
    return;
  }
  const rows = [...r.data].reverse().slice(0, 20);
  document.querySelector("#tr-table tbody").innerHTML = rows.length ? rows.map((t) => `<tr data-tr="${t.id}"${current && current.id === t.id ? ' class="open"' : ""}>
      <td class="num">${t.id}</td><td>${t.status === "failed" ? `<span class="abn-med">failed</span>` : esc(t.status)}</td><td>${esc(t.features)}</td>
      <td class="num">${t.run_ids.length}</td><td class="num">${clock(parseTime(t.created_at))}</td>
      <td>${t.model_id ? `model ${t.model_id}` : "—"}</td>
      <td><button type="button" data-show="${t.id}">Show</button></td></tr>`).join("")
    : `<tr><td colspan="7">no training runs yet</td></tr>`;
  if (!current && rows.length) show(rows[0].id);
}

async function show(id) {
  const r = await get(`/api/v1/training-runs/${id}`);
  if (!r.ok) {
    say($("tr-msg"), r);
    return;
  }
  setCurrent(r.data);
}

function setCurrent(t) {
  const before = current;
  current = t;
  renderProgress(t.progress || {}, t.status);
  renderTrainingForm();
  if (ACTIVE.includes(t.status)) {
    // Its progress comes on the events socket (onTrainingEvent); asked for only while that is down.
    if (!poll) poll = setInterval(() => { if (current && !eventsLive()) refresh(current.id); }, 2000);
  } else if (poll) {
    clearInterval(poll);
    poll = null;
  }
  const done = t.status === "completed";
  if (done && (!before || before.id !== t.id || before.status !== t.status || !fig.length)) renderResults(t);
  if (!done) renderResults(null, t);
}

async function refresh(id) {
  const r = await get(`/api/v1/training-runs/${id}`);
  if (r.ok) {
    setCurrent(r.data);
    if (!ACTIVE.includes(r.data.status)) loadTrainingRuns();
  }
}

function renderProgress(p, status) {
  const bar = $("tr-progress");
  const frac = Number.isFinite(p.fraction) ? p.fraction : status === "completed" ? 1 : 0;
  bar.value = frac;
  const parts = [`training run ${current ? current.id : "?"}: ${status}`];
  if (p.stage) parts.push(p.stage);
  // The folds of the cross-validation train together (fold is null then): name their number.
  if (Number.isFinite(p.fold) && p.folds) parts.push(`fold ${p.fold} of ${p.folds}`);
  else if (p.folds && p.stage === "cross-validation") parts.push(`${p.folds} folds together`);
  if (Number.isFinite(p.epoch) && Number.isFinite(p.epochs)) parts.push(`epoch ${p.epoch} of ${p.epochs}`);
  parts.push(`${Math.round(100 * frac)} %`);
  if (ACTIVE.includes(status)) parts.push(secs(p.eta_s));
  $("tr-progress-text").textContent = parts.join(" · ");
  if (current && current.error) $("tr-progress-text").textContent += ` — ${current.error}`;
  const warned = (current && current.warnings) || [];
  $("tr-warnings").textContent = warned.length ? warned.join("; ") : "";
  $("tr-warnings").hidden = !warned.length;
}

/** A "training" message from /ws/events. */
export function onTrainingEvent(msg) {
  const id = msg.training_run_id ?? msg.id;
  if (!current || current.id !== id) {
    if (ACTIVE.includes(msg.status)) show(id);
    return;
  }
  const p = { ...(current.progress || {}), ...(msg.progress || {}) };
  for (const k of ["stage", "fold", "folds", "epoch", "epochs", "fraction", "eta_s"]) if (msg[k] !== undefined && msg[k] !== null) p[k] = msg[k];
  current = { ...current, status: msg.status || current.status, progress: p };
  renderProgress(p, current.status);
  if (!ACTIVE.includes(current.status)) { refresh(id); loadTrainingRuns(); }
}

function renderResults(t, pending) {
  const table = document.querySelector("#tr-folds tbody");
  for (const c of fig) c.destroy();
  fig = [];
  if (!t) {
    table.innerHTML = `<tr><td colspan="5">${pending ? (pending.status === "failed" || pending.status === "cancelled" ? `no results: the run ${esc(pending.status)}` : "the results come when the run completes") : "—"}</td></tr>`;
    $("tr-fig-note").textContent = "";
    return;
  }
  const folds = (t.cv && t.cv.folds) || [];
  table.innerHTML = folds.length ? folds.map((f) => {
    const rm = f.rmse || {};
    const model = Array.isArray(rm) ? rm : rm.model;
    return `<tr><td class="num">${f.fold}</td><td>${(f.held_out || []).join(", ")}</td>
      <td class="num">${(model || []).map((x) => num(x, 2)).join(" / ")}</td>
      <td class="num">${(rm.constant || []).map((x) => num(x, 2)).join(" / ") || "—"}</td>
      <td class="num">${(rm.replay || []).map((x) => num(x, 2)).join(" / ") || "—"}</td></tr>`;
  }).join("") : `<tr><td colspan="5">this training run stored no per-fold results</td></tr>`;
  drawFig(t);
}

async function drawFig(t) {
  const root = $("tr-fig");
  const r = await get(`/api/v1/training-runs/${t.id}/predictions`);
  if (!r.ok) {
    $("tr-fig-note").textContent = `Fig. 4.2: ${r.error}`;
    return;
  }
  if (!current || current.id !== t.id) return;
  for (const c of fig) c.destroy();
  fig = r.data.trials.map((trial) => {
    const c = new Chart(root, { id: `fig42-tr${t.id}-run${trial.run_id}`, title: `Run ${trial.run_id} held out (fold ${trial.fold})`,
      note: "F_h,n measured against predicted", unit: "N", height: 160 });
    c.set(trial.t_s, [{ label: "measured F_h,n", y: trial.measured_fh_n }, { label: "predicted F_h,n", y: trial.predicted_fh_n }]);
    return c;
  });
  $("tr-fig-note").textContent = `${fig.length} held-out trials (Fig. 4.2 of the thesis, drawn from the stored predictions).`;
}

export function wireTraining() {
  for (const id of ["tr-src-picked", "tr-src-surface"]) $(id).addEventListener("change", renderTrainingForm);
  $("tr-features").addEventListener("change", renderFeatureNote);
  $("tr-start").addEventListener("click", async (ev) => {
    const body = { features: $("tr-features").value, epochs: Number($("tr-epochs").value), seed: Number($("tr-seed").value) };
    if ($("tr-src-picked").checked) body.run_ids = [...selection].sort((a, b) => a - b);
    else body.surfaces = [$("tr-surface").value];
    // Runs on a nearly clean board, and the like, are trained on but named (the answer's warnings).
    const res = await act(ev.currentTarget, $("tr-msg"), () => post("/api/v1/training-runs", body),
      (r) => `training run ${r.data.id} started${(r.data.warnings || []).length ? `; warning: ${r.data.warnings.join("; ")}` : ""}`);
    if (res.ok) { setCurrent(res.data); loadTrainingRuns(); }
  });
  $("tr-cancel").addEventListener("click", async (ev) => {
    if (!current) return;
    const res = await act(ev.currentTarget, $("tr-msg"), () => post(`/api/v1/training-runs/${current.id}/cancel`), "cancelled");
    if (res.ok) setCurrent(res.data);
  });
  document.querySelector("#tr-table").addEventListener("click", (ev) => {
    const b = ev.target.closest("button[data-show]");
    if (b) show(Number(b.dataset.show));
  });
}
