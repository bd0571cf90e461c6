// Recorded runs: the list, and an "open" that draws a run's path coloured by F_env,n from its
// samples (GET /api/v1/runs/{id}/samples?every=…), the same view as the live colormap.

import { clock, esc, get, parseTime, say } from "./api.js";
import { ForceMap } from "./colormap.js";
import { update } from "./state.js";

const $ = (id) => document.getElementById(id);
const MAX_POINTS = 6000;

let map = null;

export async function loadRuns() {
  const r = await get("/api/v1/runs");
  if (!r.ok) {
    say($("runs-msg"), r);
    return;
  }
  update({ runs: r.data });
  const rows = [...r.data].reverse().slice(0, 100); // the newest hundred
  const body = document.querySelector("#runs-table tbody");
  body.innerHTML = rows.length ? rows.map((run) => `<tr>
      <td class="num">${run.id}</td><td>${esc(run.kind)}${run.virtual_operator ? ` (${esc(run.virtual_operator)})` : ""}</td>
      <td>${esc(run.surface)}</td><td>${esc(run.operator_label || "—")}</td>
      <td>${run.status === "faulted" || run.status === "interrupted" ? `<span class="abn-med">${esc(run.status)}</span>` : esc(run.status)}</td>
      <td class="num">${clock(parseTime(run.started_at))}</td>
      <td class="num">${run.meta && run.meta.mean_fenv_n !== undefined ? `${run.meta.mean_fenv_n.toFixed(1)} N` : "—"}</td>
      <td><button type="button" data-open="${run.id}" data-n="${run.n_samples}">Open</button></td></tr>`).join("")
    : `<tr><td colspan="8">no runs yet</td></tr>`;
}

export async function openRun(id, n) {
  if (!map) map = new ForceMap($("run-map"));
  $("run-map-title").textContent = `Run ${id}, top view`;
  $("run-map-note").textContent = "loading its samples…";
  const every = Math.max(1, Math.floor(n / MAX_POINTS));
  const r = await get(`/api/v1/runs/${id}/samples?every=${every}`);
  if (!r.ok) {
    say($("run-map-note"), r);
    return;
  }
  const cols = r.data.columns;
  const ix = cols.indexOf("pos_x");
  const iy = cols.indexOf("pos_y");
  const iz = cols.indexOf("fenv_z");
  const ic = cols.indexOf("in_contact");
  map.frameOn(0, 0, 0.15);
  let drawn = 0;
  let maxF = 0;
  for (const row of r.data.rows) {
    if (!row[ic]) continue;
    const fn = -row[iz];
    maxF = Math.max(maxF, fn);
    map.addPoint(row[ix], row[iy], fn);
    drawn++;
  }
  map.draw();
  $("run-map-note").textContent = `${drawn} points in contact (${every > 1 ? `one sample in ${every}` : "every sample"}), max F_env,n ${maxF.toFixed(1)} N. ` +
    "The ink under it is not drawn: the server serves only the current workpiece's ink map.";
}

export function wireRuns() {
  document.querySelector("#runs-table").addEventListener("click", (ev) => {
    const b = ev.target.closest("button[data-open]");
    if (b) openRun(Number(b.dataset.open), Number(b.dataset.n));
  });
}
