// Alarms: priority (shape and word, never colour alone), time, first-out, acknowledge (one or
// all), shelve for a limited time with a reason, unshelve; and the banner under the status bar,
// on every view, with the alarm that most needs an operator.

import { act, clock, esc, fitText, get, hasRoute, hhmm, latest, parseTime, post, say } from "./api.js";
import { store, update } from "./state.js";
import { may } from "./widgets.js";

const $ = (id) => document.getElementById(id);
const PRIORITY = {
  high: { shape: "▲", cls: "abn-high", word: "High", rank: 0 },
  medium: { shape: "◆", cls: "abn-med", word: "Medium", rank: 1 },
  low: { shape: "●", cls: "", word: "Low", rank: 2 },
};
const SHELVE_MAX_MIN = 480; // the server's limit: a shift

// Reloaded on every change the events socket announces: only the latest request's answer shows
// (an earlier one answered later would bring back a list from before the change).
const alarmsTurn = latest();
export async function loadAlarms() {
  if (!hasRoute("GET", "/api/v1/alarms")) {
    update({ alarms: { missing: "this server has no alarms route yet (GET /api/v1/alarms is not in its API)" } });
    return;
  }
  const q = $("alarms-active").checked ? "?active=true" : "";
  const fresh = alarmsTurn();
  const r = await get(`/api/v1/alarms${q}`);
  if (!fresh()) return;
  if (r.status === 404) {
    update({ alarms: { missing: "this server has no alarms route yet (GET /api/v1/alarms answered 404)" } });
  } else if (r.ok) {
    update({ alarms: r.data });
    unshelveWhenDue(r.data);
  } else if (r.status !== 401) {
    update({ alarms: { missing: r.error } });
  }
}

// A shelf runs out on its own, with no event: the list is read again when the first one does.
let shelfTimer = null;
function unshelveWhenDue(list) {
  clearTimeout(shelfTimer);
  const ends = list.filter((x) => x.shelved).map((x) => parseTime(x.shelved_until)).filter(Boolean).map((d) => d.getTime());
  if (!ends.length) return;
  const wait = Math.max(0, Math.min(...ends) - Date.now()) + 500;
  shelfTimer = setTimeout(loadAlarms, Math.min(wait, 2 ** 31 - 1));
}

/** Announced: not acknowledged and not shelved (a shelved alarm is listed, not announced). */
const announced = (x) => !x.acknowledged && !x.shelved;

/** The alarm the banner shows: active and announced, the highest priority, the newest of it. */
export function bannerAlarm(list) {
  if (!Array.isArray(list)) return null;
  let best = null;
  for (const x of list) { // newest first
    if (!x.active || !announced(x)) continue;
    const rank = (PRIORITY[x.priority] || PRIORITY.low).rank;
    if (!best || rank < (PRIORITY[best.priority] || PRIORITY.low).rank) best = x;
  }
  return best;
}

function priorityTag(x) {
  const p = PRIORITY[x.priority] || PRIORITY.low;
  // abn-high and abn-med draw their shape themselves (::before)
  return `<span class="${p.cls}" style="padding:0 6px">${p.cls ? "" : `${p.shape} `}${p.word}</span>`;
}

let bannerShown = "";

function renderBanner(a) {
  const x = a && !a.missing ? bannerAlarm(a) : null;
  const count = Array.isArray(a) ? a.filter((y) => y.active && announced(y)).length : 0;
  const key = `${x ? `${x.id}|${x.text}|${count}` : a && a.missing ? "missing" : "none"}|${innerWidth}`;
  if (key === bannerShown) return;
  bannerShown = key;
  const banner = $("alarm-banner");
  const text = $("banner-text");
  if (!x) {
    banner.className = "empty";
    $("banner-priority").innerHTML = "";
    delete text.dataset.fit;
    text.textContent = a && a.missing ? "alarms: not on this server" : "no unacknowledged alarms";
    text.title = a && a.missing ? a.missing : "";
    $("banner-time").textContent = "";
    $("banner-ack").hidden = true;
    delete $("banner-ack").dataset.alarm;
    return;
  }
  banner.className = x.priority;
  $("banner-priority").innerHTML = priorityTag(x);
  const more = count > 1 ? ` (+${count - 1} more)` : "";
  // Its buttons first, so that the text is fitted to the room they leave (three lines), by
  // api.js's rule: up to its last clause that fits; the whole text in the title and the list.
  $("banner-time").textContent = clock(parseTime(x.raised_at));
  $("banner-ack").hidden = false;
  fitText(text, x.text || x.reason, (t) => `${t}${more}`);
  $("banner-ack").dataset.alarm = String(x.id);
}

let shown = "";
let shelving = null; // the id of the alarm whose shelve form is open
const draft = { reason: "", minutes: "60" }; // its inputs, kept across a redraw

function stateText(x) {
  let state = `${x.active ? "<b>Active</b>" : "Cleared"} · ${x.acknowledged
    ? `acknowledged${x.acknowledged_by ? ` by ${esc(x.acknowledged_by)}` : ""}${x.acknowledged_at ? ` at ${clock(parseTime(x.acknowledged_at))}` : ""}`
    : "<b>unacknowledged</b>"}`;
  if (x.shelved) {
    state += `<br><span class="shelved">shelved by ${esc(x.shelved_by || "?")} until ${hhmm(parseTime(x.shelved_until))}: ${esc(x.shelved_reason || "")}</span>`;
  }
  return state;
}

function shelveForm(x) {
  return `<tr class="shelve-row" data-shelve-for="${x.id}"><td colspan="6">
    <form class="shelve-form row" data-shelve-form="${x.id}" novalidate>
      <span class="small">Shelve alarm ${x.id}: not announced (banner, count) until the time runs out, at most 8 h.</span>
      <label>Reason (required) <input name="reason" maxlength="300" required value="${esc(draft.reason)}"></label>
      <label>Minutes (1–${SHELVE_MAX_MIN}) <input name="minutes" type="number" min="1" max="${SHELVE_MAX_MIN}" step="1" required value="${esc(draft.minutes)}"></label>
      <button type="submit">Shelve</button>
      <button type="button" data-shelve-cancel="${x.id}">Cancel</button>
    </form></td></tr>`;
}

export function renderAlarms() {
  const a = store.alarms;
  renderBanner(a);
  // Rebuild only what changed: a button replaced under a finger loses its press.
  const key = `${store.role}|${shelving}|${JSON.stringify(a)}`;
  if (key === shown) return;
  const body = document.querySelector("#alarms-table tbody");
  // A shelve form being filled in: its inputs survive the redraw.
  const form = body.querySelector("form[data-shelve-form]");
  if (form) {
    draft.reason = form.elements.reason.value;
    draft.minutes = form.elements.minutes.value;
  }
  const focused = document.activeElement && form && form.contains(document.activeElement) ? document.activeElement.name : null;
  shown = key;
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
  // Unacknowledged and not shelved: a shelved alarm is not announced, here either.
  const unack = a.filter(announced);
  const activeHigh = unack.some((x) => x.active && x.priority === "high");
  count.textContent = unack.length ? String(unack.length) : "";
  count.className = unack.length ? (activeHigh ? "abn-high" : "abn-med") : "";
  count.title = unack.length ? `${unack.length} unacknowledged` : "";
  const mayAct = may("operator");
  if (!a.length) {
    body.innerHTML = `<tr><td colspan="6">no alarms</td></tr>`;
    return;
  }
  if (shelving !== null && !a.some((x) => x.id === shelving && x.active && !x.shelved)) shelving = null;
  body.innerHTML = a.map((x) => {
    const p = PRIORITY[x.priority] || PRIORITY.low;
    const raised = parseTime(x.raised_at);
    // Cleared and acknowledged: nothing is left to do, so it loses its priority colour (ISA-18.2's
    // "normal" state) and keeps its shape and word. Shelved: grey too, while it is.
    const done = (!x.active && x.acknowledged) || x.shelved;
    const why = !mayAct ? "needs the operator role" : x.acknowledged ? "already acknowledged" : "";
    const ack = `<button type="button" data-ack="${x.id}" ${why ? `disabled title="${why}"` : ""}>Acknowledge</button>`;
    let shelf = "";
    if (x.active && x.shelved) {
      shelf = `<button type="button" data-unshelve="${x.id}" ${mayAct ? "" : 'disabled title="needs the operator role"'}>Unshelve</button>`;
    } else if (x.active) {
      shelf = `<button type="button" data-shelve="${x.id}" aria-expanded="${shelving === x.id}" ${mayAct ? "" : 'disabled title="needs the operator role"'}>Shelve…</button>`;
    }
    const row = `<tr data-alarm="${x.id}"${done ? ' class="done"' : ""}>
      <td>${done ? `<span class="alarm-done">${p.shape} ${p.word}</span>` : priorityTag(x)}</td>
      <td class="num">${clock(raised)}<br><small>cell t ${Number(x.cell_t_s).toFixed(2)} s</small></td>
      <td>${x.first_out ? '<span class="badge">FIRST OUT</span>' : ""}</td>
      <td>${esc(x.text || x.reason)}${x.run_id ? ` <small>(run ${x.run_id})</small>` : ""}</td>
      <td>${stateText(x)}</td>
      <td><div class="alarm-actions">${ack}${shelf}</div>${why && !x.acknowledged ? `<small>${why}</small>` : ""}</td>
    </tr>`;
    return shelving === x.id ? row + shelveForm(x) : row;
  }).join("");
  if (focused) {
    const again = body.querySelector(`form[data-shelve-form] [name="${focused}"]`);
    if (again) again.focus();
  }
}

async function acknowledge(button, id, out) {
  const res = await act(button, out, () => post(`/api/v1/alarms/${id}/ack`), `alarm ${id} acknowledged`);
  if (res.ok) loadAlarms();
  return res;
}

export function wireAlarms(showView) {
  $("alarms-active").addEventListener("change", loadAlarms);
  window.addEventListener("resize", () => renderBanner(store.alarms)); // fitted to its new room
  // The banner: acknowledge its alarm where it shows, or go to the list.
  $("banner-ack").addEventListener("click", (ev) => {
    const id = ev.currentTarget.dataset.alarm;
    if (id) acknowledge(ev.currentTarget, id, $("status-msg"));
  });
  $("banner-alarms").addEventListener("click", (ev) => {
    ev.preventDefault();
    showView("alarms");
  });
  $("ack-all").addEventListener("click", async (ev) => {
    const res = await act(ev.currentTarget, $("alarms-msg"), () => post("/api/v1/alarms/ack-all"),
      (r) => (r.data.length ? `${r.data.length} alarm(s) acknowledged: ${r.data.map((x) => x.id).join(", ")}` : "nothing was left to acknowledge"));
    if (res.ok) loadAlarms();
  });
  const table = document.querySelector("#alarms-table");
  table.addEventListener("click", async (ev) => {
    const b = ev.target.closest("button");
    if (!b) return;
    if (b.dataset.ack) {
      acknowledge(b, b.dataset.ack, $("alarms-msg"));
    } else if (b.dataset.shelve) {
      const id = Number(b.dataset.shelve);
      shelving = shelving === id ? null : id;
      draft.reason = "";
      draft.minutes = "60";
      renderAlarms();
      const input = table.querySelector(`form[data-shelve-form="${id}"] [name=reason]`);
      if (input) input.focus();
    } else if (b.dataset.shelveCancel) {
      shelving = null;
      renderAlarms();
    } else if (b.dataset.unshelve) {
      const id = b.dataset.unshelve;
      const res = await act(b, $("alarms-msg"), () => post(`/api/v1/alarms/${id}/unshelve`), `alarm ${id} unshelved: announced again`);
      if (res.ok) loadAlarms();
    }
  });
  table.addEventListener("submit", async (ev) => {
    const form = ev.target.closest("form[data-shelve-form]");
    if (!form) return;
    ev.preventDefault();
    const id = Number(form.dataset.shelveForm);
    const reason = form.elements.reason.value.trim();
    const minutes = Number(form.elements.minutes.value);
    if (!reason) {
      say($("alarms-msg"), { ok: false, status: 0, error: "a shelved alarm needs a reason" });
      form.elements.reason.focus();
      return;
    }
    if (!Number.isFinite(minutes) || minutes < 1 || minutes > SHELVE_MAX_MIN) {
      say($("alarms-msg"), { ok: false, status: 0, error: `shelve for 1 to ${SHELVE_MAX_MIN} minutes (at most a shift)` });
      form.elements.minutes.focus();
      return;
    }
    const button = form.querySelector("button[type=submit]");
    const res = await act(button, $("alarms-msg"), () => post(`/api/v1/alarms/${id}/shelve`, { reason, minutes }),
      (r) => `alarm ${id} shelved until ${hhmm(parseTime(r.data.shelved_until))}`);
    if (res.ok) {
      shelving = null;
      loadAlarms();
    }
  });
}
