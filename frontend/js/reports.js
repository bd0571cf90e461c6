// The use-case reports an engineer started (POST /api/v1/usecase-reports), each opened from here.

import { esc, get } from "./api.js";

export async function loadReports() {
  const r = await get("/api/v1/usecase-reports");
  if (!r.ok || !r.data.length) return;
  document.getElementById("reports").innerHTML = [...r.data].reverse().map((j) => {
    const what = `report ${j.id} (${j.quick ? "quick" : "full"}, seed ${j.seed}): ${j.status}`;
    if (j.status === "completed") {
      const base = `/api/v1/usecase-reports/${j.id}/files`;
      return `<li><a href="${base}/report.html">${what}</a>, ${j.checks_passed} of ` +
        `${j.checks_total} checks hold (<a href="${base}/report.json">report.json</a>)</li>`;
    }
    return `<li>${what}${j.step ? ` — ${esc(j.step)} (${j.steps_done}/${j.steps_total})` : ""}` +
      `${j.error ? ` — ${esc(j.error)}` : ""}</li>`;
  }).join("");
}
