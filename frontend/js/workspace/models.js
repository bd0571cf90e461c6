// Models: each with its metrics, feature set, α and β, the runs that trained it and the admittance
// they were recorded under; activate for a surface with the loop-gain decision shown before and
// after (accepted, warned, or refused with the reason); deactivate, roll back, who did each and
// when; download.

import { act, clock, esc, get, latest, num, parseTime, post, say } from "../api.js";
import { store } from "../state.js";
import { fillSelect, may } from "../widgets.js";

const $ = (id) => document.getElementById(id);

const DECISION = {
  accepted: (r) => `accepted${r ? `: ${esc(r)}` : ""}`,
  warned: (r) => `<span class="abn-med">warned</span> ${esc(r || "")}`,
  refused: (r) => `<span class="abn-high">refused</span> ${esc(r || "")}`,
};

function gain(m) {
  if (m.fed_back === false || m.alpha === null || m.alpha === undefined) return "n/a, no fed-back inputs";
  return `α ${num(m.alpha, 2)} · β ${num(m.beta, 2)}`;
}

function decision(m) {
  const g = m.loop_gain;
  if (!g) return "—";
  return (DECISION[g.decision] || ((r) => esc(`${g.decision} ${r || ""}`)))(g.reason);
}

/** Per surface: the model's cross-validated force RMSE against both baselines' (mean ± std over
 * the folds, N) and the verdict; then the per-axis means. A model that beats neither is refused
 * at activation unless an engineer writes why. */
function rmse(m) {
  const cv = (m.metrics && m.metrics.cv) || {};
  const ms = (v) => (Array.isArray(v) && v[0] !== null ? `${num(v[0], 2)}${v[1] === null || v[1] === undefined ? "" : ` ± ${num(v[1], 2)}`}` : "—");
  const mean = (p) => ["x", "y", "z"].map((a) => num(p && Array.isArray(p[a]) ? p[a][0] : NaN, 2));
  const parts = (m.baselines || []).map((b) => {
    const axes = cv[b.surface] && cv[b.surface].mlp ? `<br><small>model x / y / z ${mean(cv[b.surface].mlp).join(" / ")} N</small>` : "";
    if (!b.folds) return `${esc(b.surface)}: <small>${esc(b.text)}</small>`;
    const verdict = b.beats_neither ? '<span class="abn-med">beats neither baseline</span>'
      : b.beats.length === 2 ? "beats both baselines" : `beats ${b.beats[0] === "constant" ? "the constant" : "record-and-play"} only`;
    return `${esc(b.surface)}: model <b>${ms(b.rmse.model)}</b> N<br><small>constant ${ms(b.rmse.constant)} · replay ${ms(b.rmse.replay)} N, ${b.folds > 0 ? `${b.folds} fold(s)` : "per-axis means"}</small><br>${verdict}${axes}`;
  });
  return parts.length ? parts.join("<br>") : "—";
}

/** The model's verdict on a surface (null: not trained on it). */
function verdictOn(m, surface) {
  return (m.baselines || []).find((b) => b.surface === surface) || null;
}

function admittance(m) {
  const a = m.admittance;
  if (!a) return "—";
  return `m ${a.mass_kg.map((x) => num(x, 1)).join("/")} kg<br>b ${a.damping_n_s_per_m.map((x) => num(x, 0)).join("/")} N·s/m`;
}

export function renderModels() {
  const why = may("engineer") ? "" : "needs the engineer role";
  const surfaces = store.surfaces.map((s) => s.name);
  const rows = [...store.models].reverse();
  const key = JSON.stringify([rows, store.role, surfaces, overriding, overrideSurface]);
  const body = document.querySelector("#models-table tbody");
  if (body.dataset.key === key) return;
  body.dataset.key = key;
  const form = body.querySelector("form[data-override-form]");
  if (form) draftReason = form.elements.reason.value; // a reason being written survives a redraw
  const chosen = Object.fromEntries([...body.querySelectorAll("select[data-surface-for]")].map((e) => [e.dataset.surfaceFor, e.value]));
  body.innerHTML = rows.length ? rows.map((m) => `<tr data-model="${m.id}">
      <td class="num">${m.id}</td><td>${esc(m.features)}<br><small title="what it is fed">${esc((m.inputs || []).join(", "))}</small><br><small>${clock(parseTime(m.created_at))}</small></td>
      <td>${rmse(m)}</td>
      <td>${gain(m)}</td><td>${decision(m)}</td>
      <td>${(m.run_ids || []).join(", ") || "—"}${m.training_run_id ? `<br><small>training run ${m.training_run_id}</small>` : ""}</td>
      <td class="num">${admittance(m)}</td>
      <td>${(m.active_for || []).map((s) => `<span class="badge">active: ${esc(s)}</span>`).join(" ") || "—"}</td>
      <td><div class="row">
        <select data-surface-for="${m.id}" aria-label="surface for model ${m.id}"></select>
        <button type="button" data-activate="${m.id}" ${why ? `disabled title="${why}"` : ""}>Activate</button>
        <a class="button" href="/api/v1/models/${m.id}/download" download target="_blank" rel="noopener">Download</a></div>
        ${why ? `<small>${why}</small>` : ""}</td></tr>${overriding === m.id ? overrideRow(m) : ""}`).join("")
    : `<tr><td colspan="9">no models yet: train one in the Training view</td></tr>`;
  // Each model's surface chosen before the redraw stays chosen.
  for (const sel of body.querySelectorAll("select[data-surface-for]")) {
    fillSelect(sel, surfaces);
    const v = chosen[sel.dataset.surfaceFor];
    if (surfaces.includes(v)) sel.value = v;
  }
  if (overriding !== null) {
    const sel = body.querySelector(`select[data-surface-for="${overriding}"]`);
    if (sel) sel.value = overrideSurface;
  }
  renderSurfaceActions();
}

// The override asked for inline under the model's row (never a modal): the verdict, a written
// reason (required, kept in the activation history and the audit log), Activate anyway, Cancel.
let overriding = null; // the model whose override form is open
let overrideSurface = "";
let draftReason = "";

function overrideRow(m) {
  const b = verdictOn(m, overrideSurface);
  return `<tr class="override-row"><td colspan="9">
    <form class="row" data-override-form="${m.id}" novalidate>
      <span class="abn-med">Model ${m.id} ${esc(b ? b.text : "beats neither baseline")}.</span>
      <span class="small">It is refused for ${esc(overrideSurface)} unless you say why it should drive the robot anyway.</span>
      <label>Reason (required, kept) <input name="reason" maxlength="300" required value="${esc(draftReason)}"></label>
      <button type="submit">Activate anyway</button>
      <button type="button" data-override-cancel="${m.id}">Cancel</button>
    </form></td></tr>`;
}

function renderSurfaceActions() {
  fillSelect($("md-surface"), store.surfaces.map((s) => s.name));
  const engineer = may("engineer");
  for (const id of ["md-deactivate", "md-rollback"]) $(id).disabled = !engineer;
  $("why-md-actions").textContent = engineer ? "" : "needs the engineer role";
}

const turn = latest(); // only the latest request for the table is shown

/** The chosen surface's activations; only the latest request's answer is shown (a change of
 * surface right after an activation can be answered out of order). */
export async function loadActivations() {
  const s = $("md-surface").value;
  if (!s) return;
  const current = turn();
  const r = await get(`/api/v1/surfaces/${encodeURIComponent(s)}/activations`);
  if (!current()) return; // a later request's answer is, or will be, shown
  const body = document.querySelector("#activations-table tbody");
  if (!r.ok) {
    body.innerHTML = `<tr><td colspan="5">${esc(r.error)}</td></tr>`;
    return;
  }
  body.innerHTML = r.data.length ? r.data.map((a) => `<tr><td class="num">${clock(parseTime(a.at))} <small>${parseTime(a.at) ? parseTime(a.at).toLocaleDateString() : ""}</small></td>
      <td>${esc(a.action)}</td><td>${a.model_id ? `model ${a.model_id}` : "none"}</td><td>${esc(a.by)}</td>
      <td>${a.override_reason ? `overridden: ${esc(a.override_reason)}` : ""}</td></tr>`).join("")
    : `<tr><td colspan="5">no model was ever activated for ${esc(s)}</td></tr>`;
}

function outcome(res, surface) {
  const d = res.data || {};
  const before = d.previous_model_id ? `model ${d.previous_model_id}` : "none";
  const after = d.model_id ? `model ${d.model_id}` : "none";
  const dec = d.decision ? `Activation ${d.decision}${d.reason ? ` (${d.reason})` : ""}. ` : "";
  // A warned activation's reason is its warnings: said once.
  const ws = d.warnings || [];
  const warn = ws.length && ws.join("; ") !== d.reason ? ` Warnings: ${ws.join("; ")}.` : "";
  return `${dec}Active for ${surface}: before ${before}, after ${after}.${warn}`;
}

async function activate(button, id, surface, reload, overrideReason) {
  const body = overrideReason ? { surface, override_reason: overrideReason } : { surface };
  const res = await act(button, $("md-msg"), () => post(`/api/v1/models/${id}/activate`, body), (r) => outcome(r, surface));
  if (!res.ok) $("md-msg").textContent = `${res.status} model ${id} for ${surface}: ${res.error}`;
  if (res.ok) { overriding = null; draftReason = ""; }
  await reload();
  $("md-surface").value = surface;
  loadActivations();
  return res;
}

export function wireModels(reload) {
  const table = document.querySelector("#models-table");
  table.addEventListener("click", async (ev) => {
    const cancel = ev.target.closest("button[data-override-cancel]");
    if (cancel) { overriding = null; renderModels(); return; }
    const b = ev.target.closest("button[data-activate]");
    if (!b) return;
    const id = Number(b.dataset.activate);
    const surface = document.querySelector(`select[data-surface-for="${id}"]`).value;
    const m = store.models.find((x) => x.id === id);
    const v = m ? verdictOn(m, surface) : null;
    if (v && v.beats_neither) { // asked for a reason first, inline
      overriding = id;
      overrideSurface = surface;
      draftReason = "";
      renderModels();
      const input = table.querySelector(`form[data-override-form="${id}"] [name=reason]`);
      if (input) input.focus();
      return;
    }
    await activate(b, id, surface, reload, null);
  });
  table.addEventListener("submit", async (ev) => {
    const form = ev.target.closest("form[data-override-form]");
    if (!form) return;
    ev.preventDefault();
    const reason = form.elements.reason.value.trim();
    if (!reason) {
      say($("md-msg"), { ok: false, status: 0, error: "an override needs a written reason" });
      form.elements.reason.focus();
      return;
    }
    await activate(form.querySelector("button[type=submit]"), Number(form.dataset.overrideForm), overrideSurface, reload, reason);
  });
  $("md-surface").addEventListener("change", loadActivations);
  for (const [id, path, what] of [["md-deactivate", "deactivate", "deactivated"], ["md-rollback", "rollback", "rolled back"]]) {
    $(id).addEventListener("click", async (ev) => {
      const surface = $("md-surface").value;
      const res = await act(ev.currentTarget, $("md-msg"), () => post(`/api/v1/surfaces/${encodeURIComponent(surface)}/${path}`),
        (r) => `${surface}: ${what}. ${outcome(r, surface)}`);
      if (res.ok || res.status === 409) { await reload(); loadActivations(); }
    });
  }
}
