// Runs: the table (filters and paging done by the server), and a run opened: its summary, per-cycle
// statistics, relabel, delete and export, its plots from the server's min/max decimation (drag to
// zoom down to the full rate), its force colormap and the ink map before and after it.

import { act, call, clock, esc, get, latest, num, parseTime, say } from "../api.js";
import { ForceMap } from "../colormap.js";
import { closePlots, openPlots, wirePlotter } from "./plotter.js";
import { store, update } from "../state.js";
import { Pager, fillSelect, may } from "../widgets.js";

const $ = (id) => document.getElementById(id);
const PAGE = 25;

export const selection = new Set(); // run ids ticked in the table (training and analysis use them)
const listeners = new Set();
export const onSelection = (fn) => listeners.add(fn);
const changed = () => { for (const fn of listeners) fn(selection); };

const state = { rows: [], open: null };
const pager = new Pager({ prev: "runs-prev", next: "runs-next", label: "runs-page", size: PAGE, noun: "runs", onChange: () => loadRunsTable() });
let pathMap = null;
let inkBefore = null;
let inkAfter = null;

const maxOf = (a) => (Array.isArray(a) && a.length ? Math.max(...a.filter(Number.isFinite)) : NaN);

function filters() {
  const q = new URLSearchParams();
  for (const [id, key] of [["rf-surface", "surface"], ["rf-operator", "operator"], ["rf-kind", "kind"], ["rf-status", "status"]]) {
    const v = $(id).value;
    if (v) q.set(key, v);
  }
  const since = $("rf-since").value;
  const until = $("rf-until").value;
  if (since) q.set("since", new Date(`${since}T00:00:00`).toISOString());
  if (until) q.set("until", new Date(`${until}T23:59:59.999`).toISOString());
  return q;
}

export async function loadFacets() {
  const r = await get("/api/v1/runs/facets");
  if (!r.ok) return;
  const facet = (v) => v || "(no label)";
  fillSelect($("rf-surface"), r.data.surfaces, { all: "every surface", label: facet });
  fillSelect($("rf-operator"), r.data.operators, { all: "every operator", label: facet });
  fillSelect($("rf-kind"), r.data.kinds, { all: "every kind", label: facet });
  fillSelect($("rf-status"), r.data.statuses, { all: "every status", label: facet });
}

const turn = latest(); // only the latest request for the table is shown

/** The page of runs the filters select, newest first. Only the latest request's answer is shown:
 * filters changed in quick succession can be answered out of order. */
export async function loadRunsTable() {
  const q = filters();
  q.set("order", "desc");
  for (const [k, v] of Object.entries(pager.params())) q.set(k, String(v));
  const current = turn();
  const r = await call("GET", `/api/v1/runs?${q}`);
  if (!current()) return; // a later request's answer is, or will be, shown
  if (!r.ok) {
    say($("runs-msg"), r);
    return;
  }
  state.rows = r.data;
  const total = Number(r.headers && r.headers.get("x-total-count"));
  pager.set(Number.isFinite(total) ? total : r.data.length, r.data.length);
  renderTable();
}

function renderTable() {
  const body = document.querySelector("#runs-table tbody");
  const rows = state.rows;
  body.innerHTML = rows.length ? rows.map((run) => {
    const st = run.cycle_stats || {};
    const bad = run.status === "faulted" || run.status === "interrupted";
    return `<tr data-run="${run.id}"${state.open && state.open.id === run.id ? ' class="open"' : ""}>
      <td><label class="check"><input type="checkbox" data-pick="${run.id}" ${selection.has(run.id) ? "checked" : ""} aria-label="select run ${run.id}"></label></td>
      <td class="num">${run.id}</td>
      <td>${esc(run.kind)}${run.virtual_operator ? ` <small>(${esc(run.virtual_operator)})</small>` : ""}</td>
      <td>${esc(run.surface)}</td><td>${esc(run.operator_label || "—")}</td>
      <td>${bad ? `<span class="abn-med">${esc(run.status)}</span>` : esc(run.status)}</td>
      <td class="num">${started(run)}</td>
      <td class="num">${num(run.meta && run.meta.duration_s, 1)} s</td>
      <td class="num">${inkLeft(run)}</td>
      <td class="num">${num(run.meta && run.meta.mean_fenv_n)} N</td>
      <td class="num">${num(maxOf(st.max_fh_n))} N</td>
      <td><button type="button" data-open="${run.id}">Open</button></td></tr>`;
  }).join("") : `<tr><td colspan="12">no runs match</td></tr>`;
  $("runs-picked").textContent = selection.size ? `${selection.size} selected: ${[...selection].sort((a, b) => a - b).join(", ")}` : "none selected";
}

function started(run) {
  const d = parseTime(run.started_at);
  return d ? `${d.toLocaleDateString()} ${clock(d)}` : "—";
}

// --- one run ---------------------------------------------------------------------------------------

/** Open run `id`; `wanted`: the plots' view from a link (plotter.js parseHash). */
export async function openRun(id, wanted = null) {
  const r = await get(`/api/v1/runs/${id}`);
  if (!r.ok) {
    say($("run-msg"), r);
    return;
  }
  state.open = r.data;
  $("run-detail").hidden = false;
  $("run-msg").textContent = "";
  renderSummary();
  renderTable();
  await Promise.all([openPlots(r.data, wanted), drawPath(), drawInk()]);
}

function renderSummary() {
  const run = state.open;
  const m = run.meta || {};
  $("run-title").textContent = `Run ${run.id}: ${run.kind}${run.virtual_operator ? ` (${run.virtual_operator})` : ""} on ${run.surface}`;
  $("run-facts").innerHTML = [
    ["Status", esc(run.status)],
    ["Started", started(run)],
    ["Duration", `${num(m.duration_s)} s`],
    ["Samples", `${run.n_samples} at ${num(run.sample_rate_hz, 0)} Hz`],
    ["Cycles", `${((run.cycle_stats || {}).max_fh_n || []).length} complete`],
    ["Ink removed", Number.isFinite(m.ink_removed) ? `${(100 * m.ink_removed).toFixed(1)} %` : "—"],
    ["Mean F_env,n", `${num(m.mean_fenv_n)} N`],
  ].map(([k, v]) => `<div><span class="k">${k}</span> <b>${v}</b></div>`).join("");
  $("run-label").value = run.operator_label || "";
  if (String(run.id) !== $("run-delete-confirm").dataset.run) $("run-delete-confirm").hidden = true;
  $("run-csv").href = `/api/v1/runs/${run.id}/samples?format=csv`;
  $("run-parquet").href = `/api/v1/runs/${run.id}/samples?format=parquet`;
  const mayLabel = may("operator");
  const mayDelete = may("engineer");
  const recording = run.status === "recording";
  $("run-relabel").disabled = !mayLabel;
  $("why-run-relabel").textContent = mayLabel ? "" : "needs the operator role";
  $("run-delete").disabled = !mayDelete || recording;
  $("why-run-delete").textContent = !mayDelete ? "needs the engineer role" : recording ? "stop the run first" : "";
  const st = run.cycle_stats || {};
  const n = (st.max_fh_n || []).length;
  const body = document.querySelector("#cycle-table tbody");
  body.innerHTML = n ? Array.from({ length: n }, (_, i) => `<tr><td class="num">${i + 1}</td>
      <td class="num">${num(st.max_fh_n[i])}</td><td class="num">${num((st.max_fh_t || [])[i])}</td>
      <td class="num">${num((st.max_mu || [])[i], 2)}</td>
      <td class="num">${num((st.mean_speed || [])[i] * 1000, 0)}</td><td class="num">${num((st.max_speed || [])[i] * 1000, 0)}</td>
      <td class="num">${Number.isFinite((st.ink_removed || [])[i]) ? (100 * st.ink_removed[i]).toFixed(2) : "—"}</td></tr>`).join("")
    : `<tr><td colspan="7">no complete cycle recorded</td></tr>`;
}

async function drawPath() {
  const run = state.open;
  if (!pathMap) pathMap = new ForceMap($("run-map"));
  $("run-map-note").textContent = "loading its path…";
  pathMap.frameOn(0, 0, 0.15);
  const r = await get(`/api/v1/runs/${run.id}/path?buckets=6000`);
  if (!r.ok) {
    say($("run-map-note"), r);
    return;
  }
  const p = r.data;
  for (let i = 0; i < p.x_m.length; i++) pathMap.addPoint(p.x_m[i], p.y_m[i], p.fenv_n[i]);
  pathMap.draw();
  const mx = p.fenv_n.length ? Math.max(...p.fenv_n) : NaN;
  $("run-map-note").textContent = `${p.x_m.length} points of ${p.n_contact} in contact (the largest F_env,n of each stretch, so spikes show), max F_env,n ${num(mx)} N.`;
}

async function drawInk() {
  const run = state.open;
  if (!inkBefore) inkBefore = new ForceMap($("ink-before"));
  if (!inkAfter) inkAfter = new ForceMap($("ink-after"));
  for (const [m, when, note] of [[inkBefore, "before", "ink-before-note"], [inkAfter, "after", "ink-after-note"]]) {
    const r = await get(`/api/v1/runs/${run.id}/ink?when=${when}`);
    m.frameOn(0, 0, 0.15);
    if (!r.ok) {
      m.setInk(null);
      m.draw();
      $(note).textContent = r.status === 404 ? r.error : `${r.status} ${r.error}`;
      continue;
    }
    m.setInk(r.data);
    m.draw();
    const left = r.data.left || [];
    const mean = left.length ? left.reduce((a, b) => a + b, 0) / left.length : NaN;
    $(note).textContent = `${when} the run: ${Number.isFinite(mean) ? (100 * mean).toFixed(1) : "—"} % of the marked ink left (mean over ${left.length} cells)`;
  }
}

// --- wiring -------------------------------------------------------------------------------------------

const pct = (v) => (Number.isFinite(v) ? `${Math.round(100 * v)} %` : "—");

/** The ink left at the run's start and at its end; a run started on a nearly clean board (the
 * server's warning, kept with the run) is flagged: its forces are not what a marked board needs. */
function inkLeft(run) {
  const m = run.meta || {};
  if (!Number.isFinite(m.ink_left_start) && !Number.isFinite(m.ink_left)) return "—";
  const text = `${pct(m.ink_left_start)} → ${pct(m.ink_left)}`;
  return m.warning ? `${text}<br><span class="abn-med" title="${esc(m.warning)}">clean board</span>` : text;
}

export function wireRunsTable() {
  wirePlotter();
  for (const id of ["rf-surface", "rf-operator", "rf-kind", "rf-status", "rf-since", "rf-until"]) {
    $(id).addEventListener("change", () => { pager.reset(); loadRunsTable(); });
  }
  $("runs-clear").addEventListener("click", () => { selection.clear(); changed(); renderTable(); });
  document.querySelector("#runs-table").addEventListener("click", (ev) => {
    const b = ev.target.closest("button[data-open]");
    if (b) openRun(Number(b.dataset.open));
  });
  document.querySelector("#runs-table").addEventListener("change", (ev) => {
    const c = ev.target.closest("input[data-pick]");
    if (!c) return;
    const id = Number(c.dataset.pick);
    if (c.checked) selection.add(id); else selection.delete(id);
    changed();
    renderTable();
  });
  $("run-relabel").addEventListener("click", async (ev) => {
    const run = state.open;
    const res = await act(ev.currentTarget, $("run-msg"),
      () => call("PATCH", `/api/v1/runs/${run.id}`, { operator_label: $("run-label").value }), "label saved");
    if (res.ok) { state.open = res.data; renderSummary(); loadRunsTable(); loadFacets(); }
  });
  // Deleting asks first, inline beside the button (a browser's confirm() would block the page
  // and its STOP until answered).
  const confirmBox = $("run-delete-confirm");
  const closeConfirm = () => {
    confirmBox.hidden = true;
    $("run-delete").setAttribute("aria-expanded", "false");
  };
  $("run-delete").addEventListener("click", () => {
    const run = state.open;
    if (!run || !confirmBox.hidden) { closeConfirm(); return; }
    $("run-delete-what").textContent = `Delete run ${run.id} and its ${run.n_samples} samples? This cannot be undone.`;
    confirmBox.dataset.run = String(run.id);
    confirmBox.hidden = false;
    $("run-delete").setAttribute("aria-expanded", "true");
    $("run-delete-no").focus();
  });
  $("run-delete-no").addEventListener("click", closeConfirm);
  $("run-delete-yes").addEventListener("click", async (ev) => {
    const run = state.open;
    closeConfirm();
    if (!run || String(run.id) !== confirmBox.dataset.run) return; // another run opened meanwhile
    const res = await act(ev.currentTarget, $("run-msg"), () => call("DELETE", `/api/v1/runs/${run.id}`), `run ${run.id} deleted`);
    if (res.ok) {
      closePlots(run.id);
      selection.delete(run.id);
      changed();
      state.open = null;
      $("run-detail").hidden = true;
      loadRunsTable();
      update({});
    }
  });
}

/** For other views: the runs ticked, with what the table knows of them (fetched where not shown). */
export async function selectedRuns() {
  const out = [];
  for (const id of [...selection].sort((a, b) => a - b)) {
    const known = state.rows.find((r) => r.id === id);
    if (known) { out.push(known); continue; }
    const r = await get(`/api/v1/runs/${id}`);
    if (r.ok) out.push(r.data);
  }
  return out;
}
