// Use-case reports: start one (quick or full, a seed), follow its steps live, open report.html and
// its figures (in a new tab: the console and its STOP stay); the checks of the report shown are
// tabled here.

import { act, esc, get, latest, post, say } from "./api.js";
import { may } from "./widgets.js";

const $ = (id) => document.getElementById(id);
let shown = null;

const turn = latest(); // reloaded on every change announced: the latest answer only
export async function loadReports() {
  const engineer = may("engineer");
  $("rp-start").disabled = !engineer;
  $("why-rp-start").textContent = engineer ? "" : "needs the engineer role";
  const fresh = turn();
  const r = await get("/api/v1/usecase-reports");
  if (!fresh()) return;
  if (!r.ok) {
    say($("rp-msg"), r);
    return;
  }
  const list = $("reports");
  if (!r.data.length) {
    list.innerHTML = "<li>none yet: start one above</li>";
    return;
  }
  list.innerHTML = [...r.data].reverse().map((j) => {
    const what = `report ${j.id} (${j.quick ? "quick" : "full"}, seed ${j.seed}): ${esc(j.status)}`;
    const bar = j.steps_total ? ` <progress max="${j.steps_total}" value="${j.steps_done}"></progress>` : "";
    if (j.status === "completed") {
      const base = `/api/v1/usecase-reports/${j.id}/files`;
      return `<li><a href="${base}/report.html" target="_blank" rel="noopener">${what}</a>, ${j.checks_passed} of ` +
        `${j.checks_total} checks hold (<a href="${base}/report.json" target="_blank" rel="noopener">report.json</a>) ` +
        `<button type="button" data-checks="${j.id}">Show checks</button></li>`;
    }
    return `<li>${what}${bar}${j.step ? ` — ${esc(j.step)} (${j.steps_done}/${j.steps_total})` : ""}` +
      `${j.error ? ` — ${esc(j.error)}` : ""}${["queued", "running"].includes(j.status) ? ` <button type="button" data-cancel-report="${j.id}">Cancel</button>` : ""}</li>`;
  }).join("");
  const done = [...r.data].reverse().find((j) => j.status === "completed");
  if (done && shown === null) showChecks(done.id);
}

async function showChecks(id) {
  shown = id;
  const r = await get(`/api/v1/usecase-reports/${id}/files/report.json`);
  const body = document.querySelector("#checks-table tbody");
  $("checks-title").textContent = `Checks of report ${id}`;
  if (!r.ok) {
    body.innerHTML = `<tr><td colspan="3">${esc(r.error)}</td></tr>`;
    return;
  }
  const checks = r.data.checks || [];
  body.innerHTML = checks.length ? checks.map((c) => `<tr><td>${c.passed ? "✓ holds" : '<span class="abn-med">does not hold</span>'}</td>
      <td>${esc(c.name)} <small>(${esc(c.kind)})</small></td><td>${esc(c.detail)}</td></tr>`).join("")
    : `<tr><td colspan="3">this report has no checks</td></tr>`;
  const figs = (r.data.figures || []).map((f) => `<a href="/api/v1/usecase-reports/${id}/files/${encodeURIComponent(f)}" target="_blank" rel="noopener">${esc(f)}</a>`);
  $("checks-figures").innerHTML = figs.length ? `Figures: ${figs.join(" · ")}` : "";
}

export function wireReports() {
  $("rp-start").addEventListener("click", async (ev) => {
    const body = { quick: $("rp-quick").checked, seed: Number($("rp-seed").value) };
    const res = await act(ev.currentTarget, $("rp-msg"), () => post("/api/v1/usecase-reports", body), (x) => `report ${x.data.id} started`);
    if (res.ok) loadReports();
  });
  $("reports").addEventListener("click", async (ev) => {
    const b = ev.target.closest("button[data-checks]");
    if (b) showChecks(Number(b.dataset.checks));
    const c = ev.target.closest("button[data-cancel-report]");
    if (c) {
      const res = await act(c, $("rp-msg"), () => post(`/api/v1/usecase-reports/${c.dataset.cancelReport}/cancel`), "cancel requested");
      if (res.ok) loadReports();
    }
  });
}
