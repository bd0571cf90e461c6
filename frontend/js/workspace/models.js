// Models: each with its metrics, feature set, α and β, the runs that trained it and the admittance
// they were recorded under; activate for a surface with the loop-gain decision shown before and
// after (accepted, warned, or refused with the reason); deactivate, roll back, who did each and
// when; download.

import { act, clock, esc, get, latest, num, parseTime, post } from "../api.js";
import { roleRank, store } from "../state.js";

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

/** The stored cross-validation per surface: each predictor's {x, y, z: [mean, std]} (N). */
function rmse(m) {
  const cv = (m.metrics && m.metrics.cv) || {};
  const mean = (p) => ["x", "y", "z"].map((a) => num(p && Array.isArray(p[a]) ? p[a][0] : NaN, 2));
  const parts = Object.entries(cv).map(([surf, v]) => {
    if (!v || !v.mlp) return null;
    const base = ["constant", "replay"].filter((k) => v[k]).map((k) => `${k} z ${mean(v[k])[2]}`);
    return `${esc(surf)}: ${mean(v.mlp).join(" / ")} N${base.length ? `<br><small>${base.join(", ")}</small>` : ""}`;
  }).filter(Boolean);
  return parts.length ? parts.join("<br>") : "—";
}

function admittance(m) {
  const a = m.admittance;
  if (!a) return "—";
  return `m ${a.mass_kg.map((x) => num(x, 1)).join("/")} kg<br>b ${a.damping_n_s_per_m.map((x) => num(x, 0)).join("/")} N·s/m`;
}

export function renderModels() {
  const may = store.role && roleRank(store.role) >= roleRank("engineer");
  const why = may ? "" : "needs the engineer role";
  const surfaces = store.surfaces.map((s) => s.name);
  const opts = surfaces.map((n) => `<option>${esc(n)}</option>`).join("");
  const rows = [...store.models].reverse();
  const key = JSON.stringify([rows, store.role, surfaces]);
  const body = document.querySelector("#models-table tbody");
  if (body.dataset.key === key) return;
  body.dataset.key = key;
  body.innerHTML = rows.length ? rows.map((m) => `<tr data-model="${m.id}">
      <td class="num">${m.id}</td><td>${esc(m.features)}<br><small title="what it is fed">${esc((m.inputs || []).join(", "))}</small><br><small>${clock(parseTime(m.created_at))}</small></td>
      <td class="num">${rmse(m)}</td>
      <td>${gain(m)}</td><td>${decision(m)}</td>
      <td>${(m.run_ids || []).join(", ") || "—"}${m.training_run_id ? `<br><small>training run ${m.training_run_id}</small>` : ""}</td>
      <td class="num">${admittance(m)}</td>
      <td>${(m.active_for || []).map((s) => `<span class="badge">active: ${esc(s)}</span>`).join(" ") || "—"}</td>
      <td><div class="row">
        <select data-surface-for="${m.id}" aria-label="surface for model ${m.id}">${opts}</select>
        <button type="button" data-activate="${m.id}" ${why ? `disabled title="${why}"` : ""}>Activate</button>
        <a class="button" href="/api/v1/models/${m.id}/download" download target="_blank" rel="noopener">Download</a></div>
        ${why ? `<small>${why}</small>` : ""}</td></tr>`).join("")
    : `<tr><td colspan="9">no models yet: train one in the Training view</td></tr>`;
  renderSurfaceActions();
}

function renderSurfaceActions() {
  const sel = $("md-surface");
  const names = store.surfaces.map((s) => s.name);
  if (sel.dataset.names !== names.join("|")) {
    const cur = sel.value;
    sel.dataset.names = names.join("|");
    sel.innerHTML = names.map((n) => `<option>${esc(n)}</option>`).join("");
    if (names.includes(cur)) sel.value = cur;
  }
  const may = store.role && roleRank(store.role) >= roleRank("engineer");
  for (const id of ["md-deactivate", "md-rollback"]) $(id).disabled = !may;
  $("why-md-actions").textContent = may ? "" : "needs the engineer role";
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
    body.innerHTML = `<tr><td colspan="4">${esc(r.error)}</td></tr>`;
    return;
  }
  body.innerHTML = r.data.length ? r.data.map((a) => `<tr><td class="num">${clock(parseTime(a.at))} <small>${parseTime(a.at) ? parseTime(a.at).toLocaleDateString() : ""}</small></td>
      <td>${esc(a.action)}</td><td>${a.model_id ? `model ${a.model_id}` : "none"}</td><td>${esc(a.by)}</td></tr>`).join("")
    : `<tr><td colspan="4">no model was ever activated for ${esc(s)}</td></tr>`;
}

function outcome(res, surface) {
  const d = res.data || {};
  const before = d.previous_model_id ? `model ${d.previous_model_id}` : "none";
  const after = d.model_id ? `model ${d.model_id}` : "none";
  const dec = d.decision ? `loop gain: ${d.decision}${d.reason ? ` (${d.reason})` : ""}. ` : "";
  const warn = (d.warnings || []).length ? ` Warnings: ${d.warnings.join("; ")}.` : "";
  return `${dec}Active for ${surface}: before ${before}, after ${after}.${warn}`;
}

export function wireModels(reload) {
  document.querySelector("#models-table").addEventListener("click", async (ev) => {
    const b = ev.target.closest("button[data-activate]");
    if (!b) return;
    const id = Number(b.dataset.activate);
    const surface = document.querySelector(`select[data-surface-for="${id}"]`).value;
    const res = await act(b, $("md-msg"), () => post(`/api/v1/models/${id}/activate`, { surface }), (r) => outcome(r, surface));
    if (!res.ok) $("md-msg").textContent = `${res.status} model ${id} for ${surface}: ${res.error}`;
    await reload();
    $("md-surface").value = surface;
    loadActivations();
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
