// Alarms: priority (shape and word, never colour alone), time, first-out, acknowledge.

import { act, clock, esc, get, hasRoute, parseTime, post } from "./api.js";
import { roleRank, store, update } from "./state.js";

const $ = (id) => document.getElementById(id);
const PRIORITY = {
  high: { shape: "▲", cls: "abn-high", word: "High" },
  medium: { shape: "◆", cls: "abn-med", word: "Medium" },
  low: { shape: "●", cls: "", word: "Low" },
};

export async function loadAlarms() {
  if (!hasRoute("GET", "/api/v1/alarms")) {
    update({ alarms: { missing: "this server has no alarms route yet (GET /api/v1/alarms is not in its API)" } });
    return;
  }
  const q = $("alarms-active").checked ? "?active=true" : "";
  const r = await get(`/api/v1/alarms${q}`);
  if (r.status === 404) {
    update({ alarms: { missing: "this server has no alarms route yet (GET /api/v1/alarms answered 404)" } });
  } else if (r.ok) {
    update({ alarms: r.data });
  } else if (r.status !== 401) {
    update({ alarms: { missing: r.error } });
  }
}

let shown = "";

export function renderAlarms() {
  const a = store.alarms;
  // Rebuild only what changed: a button replaced under a finger loses its press.
  const key = `${store.role}|${JSON.stringify(a)}`;
  if (key === shown) return;
  shown = key;
  const body = document.querySelector("#alarms-table tbody");
  const msg = $("alarms-msg");
  const count = $("alarm-count");
  if (!a) return;
  if (a.missing) {
    msg.className = "msg missing";
    msg.textContent = a.missing;
    body.innerHTML = "";
    count.textContent = "";
    return;
  }
  if (msg.classList.contains("missing")) { msg.textContent = ""; msg.className = "msg"; }
  const unack = a.filter((x) => !x.acknowledged).length;
  const activeHigh = a.some((x) => x.active && x.priority === "high");
  count.textContent = unack ? `(${unack} unacknowledged)` : "";
  count.className = unack ? (activeHigh ? "abn-high" : "abn-med") : "";
  const mayAck = store.role && roleRank(store.role) >= roleRank("operator");
  if (!a.length) {
    body.innerHTML = `<tr><td colspan="6">no alarms</td></tr>`;
    return;
  }
  body.innerHTML = a.map((x) => {
    const p = PRIORITY[x.priority] || PRIORITY.low;
    const raised = parseTime(x.raised_at);
    // Cleared and acknowledged: nothing is left to do, so it loses its priority colour (ISA-18.2's
    // "normal" state) and keeps its shape and word.
    const done = !x.active && x.acknowledged;
    const state = `${x.active ? "<b>Active</b>" : "Cleared"} · ${x.acknowledged
      ? `acknowledged${x.acknowledged_by ? ` by ${esc(x.acknowledged_by)}` : ""}${x.acknowledged_at ? ` at ${clock(parseTime(x.acknowledged_at))}` : ""}`
      : "<b>unacknowledged</b>"}`;
    const why = !mayAck ? "needs the operator role" : x.acknowledged ? "already acknowledged" : "";
    return `<tr data-alarm="${x.id}"${done ? ' class="done"' : ""}>
      <td>${done ? `<span class="alarm-done">${p.shape} ${p.word}</span>` : `<span class="${p.cls}" style="padding:0 6px">${p.cls ? "" : p.shape + " "}${p.word}</span>`}</td>
      <td class="num">${clock(raised)}<br><small>cell t ${Number(x.cell_t_s).toFixed(2)} s</small></td>
      <td>${x.first_out ? '<span class="badge">FIRST OUT</span>' : ""}</td>
      <td>${esc(x.text || x.reason)}${x.run_id ? ` <small>(run ${x.run_id})</small>` : ""}</td>
      <td>${state}</td>
      <td><button type="button" data-ack="${x.id}" ${why ? `disabled title="${why}"` : ""}>Acknowledge</button>${why && !x.acknowledged ? `<br><small>${why}</small>` : ""}</td>
    </tr>`;
  }).join("");
}

export function wireAlarms() {
  $("alarms-active").addEventListener("change", loadAlarms);
  document.querySelector("#alarms-table").addEventListener("click", async (ev) => {
    const b = ev.target.closest("button[data-ack]");
    if (!b) return;
    const res = await act(b, $("alarms-msg"), () => post(`/api/v1/alarms/${b.dataset.ack}/ack`), `alarm ${b.dataset.ack} acknowledged`);
    if (res.ok) loadAlarms();
  });
}
