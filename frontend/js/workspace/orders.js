// Work orders from the MES: their ISA-95 states live (read again while the view is open, whenever
// the events socket says the orders changed or a run started or ended), their results (ink removed, pressing force, duration), and cancel.

import { act, clock, esc, get, latest, num, parseTime, post, say } from "../api.js";
import { may } from "../widgets.js";

const $ = (id) => document.getElementById(id);
const OPEN = ["waiting", "running"];
// ISA-95's job-order states, with a shape beside the word (never colour alone).
const STATE = {
  waiting: "◷ waiting",
  running: "▶ running",
  completed: "✓ completed",
  aborted: "■ aborted",
  failed: '<span class="abn-med">failed</span>',
};

const turn = latest(); // reloaded on every change announced: the latest answer only
export async function loadOrders() {
  const fresh = turn();
  const r = await get("/api/v1/work-orders");
  if (!fresh()) return;
  if (!r.ok) {
    say($("orders-msg"), r);
    return;
  }
  const operator = may("operator");
  const rows = [...r.data].reverse();
  const body = document.querySelector("#orders-table tbody");
  body.innerHTML = rows.length ? rows.map((o) => {
    const res = o.result || {};
    const why = !operator ? "needs the operator role" : OPEN.includes(o.state) ? "" : `already ${o.state}`;
    return `<tr data-order="${esc(o.order_id)}">
      <td>${esc(o.order_id)}</td><td>${esc(o.surface)}</td><td class="num">${num(o.cycles)}</td>
      <td>${STATE[o.state] || esc(o.state)}${o.error ? `<br><small>${esc(o.error)}</small>` : ""}</td>
      <td class="num">${o.run_id ?? "—"}</td><td class="num">${o.model_id ?? "—"}</td>
      <td class="num">${Number.isFinite(res.ink_removed) ? `${(100 * res.ink_removed).toFixed(1)} %` : "—"}</td>
      <td class="num">${num(res.mean_fenv_n)} N</td><td class="num">${num(res.duration_s)} s</td>
      <td class="num">${clock(parseTime(o.created_at))}</td>
      <td><button type="button" data-cancel="${esc(o.order_id)}" ${why ? `disabled title="${why}"` : ""}>Cancel</button></td></tr>`;
  }).join("") : `<tr><td colspan="11">no work orders (the MES posts them to /api/v1/work-orders)</td></tr>`;
}

export function wireOrders() {
  document.querySelector("#orders-table").addEventListener("click", async (ev) => {
    const b = ev.target.closest("button[data-cancel]");
    if (!b) return;
    const id = b.dataset.cancel;
    const res = await act(b, $("orders-msg"), () => post(`/api/v1/work-orders/${encodeURIComponent(id)}/cancel`), `order ${id}: cancel requested`);
    if (res.ok) loadOrders();
  });
}
