// Events: the safety events and the runs' starts and ends, newest first, filtered and paged by the
// server, each with the run it belongs to.

import { call, clock, esc, latest, parseTime, say } from "../api.js";
import { Pager } from "../widgets.js";

const $ = (id) => document.getElementById(id);
const PAGE = 50;
const pager = new Pager({ prev: "ev-prev", next: "ev-next", label: "ev-page", size: PAGE, noun: "events", onChange: () => loadEvents() });

const turn = latest(); // only the latest request for the list is shown

export async function loadEvents() {
  const { limit, offset } = pager.params();
  const q = new URLSearchParams({ limit: String(limit), offset: String(offset) });
  const kind = $("ev-kind").value;
  const reason = $("ev-reason").value.trim();
  const run = $("ev-run").value.trim();
  if (kind) q.set("kind", kind);
  if (reason) q.set("reason", reason);
  if (run) q.set("run_id", run);
  const current = turn();
  const r = await call("GET", `/api/v1/events?${q}`);
  if (!current()) return; // a later request's answer is, or will be, shown
  if (!r.ok) {
    say($("ev-msg"), r);
    return;
  }
  $("ev-msg").textContent = "";
  $("ev-msg").className = "msg";
  const total = Number(r.headers && r.headers.get("x-total-count"));
  document.querySelector("#events-table tbody").innerHTML = r.data.length ? r.data.map((e) => {
    const d = parseTime(e.at);
    const what = e.kind === "safety" ? `<span class="abn-med">${esc(e.what)}</span>` : esc(e.what);
    return `<tr><td class="num">${d ? `${d.toLocaleDateString()} ${clock(d)}` : "—"}</td><td>${esc(e.kind)}</td>
      <td>${what}</td><td>${esc(e.detail || "")}</td><td class="num">${e.run_id ?? "—"}</td></tr>`;
  }).join("") : `<tr><td colspan="5">no events match</td></tr>`;
  pager.set(Number.isFinite(total) ? total : r.data.length, r.data.length);
}

export function wireEvents() {
  for (const id of ["ev-kind", "ev-reason", "ev-run"]) $(id).addEventListener("change", () => { pager.reset(); loadEvents(); });
}
