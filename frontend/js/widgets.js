// The console's shared widgets: a select filled from a list that keeps the choice, a paged
// table's pager, and the gates of its controls (the role a control needs, and the rules other
// modules register: each gives the reason in words, or null when the control may be used).

import { ROLES, roleRank, store } from "./state.js";

const byId = (x) => (typeof x === "string" ? document.getElementById(x) : x);
const text = (v) => (v === null || v === undefined ? "" : String(v));
const isObject = (x) => x !== null && typeof x === "object";
const valueOf = (x) => (isObject(x) ? x.value : x);
const labelOf = (x) => (isObject(x) ? x.text ?? x.label ?? x.value : x);

// --- a select filled from a list ----------------------------------------------------------------

/** Fill `el` with `items` (strings, or objects read through `value` and `label`, functions of an
 * item), after an `all` option of value "" when given. The options are rebuilt only when they
 * changed (their values and texts), their text set as text (never markup). With `keep`, the
 * choice stays when it is still offered, else the first option (the `all` one) is chosen.
 * Returns whether the chosen value changed. */
export function fillSelect(el, items, { all, keep = true, label = labelOf, value = valueOf } = {}) {
  const before = el.value;
  const options = (items || []).map((x) => [text(value(x)), text(label(x))]);
  if (all !== undefined) options.unshift(["", text(all)]);
  const sig = JSON.stringify(options);
  if (el.dataset.options === sig) return false;
  el.dataset.options = sig;
  el.replaceChildren(...options.map(([v, t]) => {
    const o = document.createElement("option");
    o.value = v;
    o.textContent = t;
    return o;
  }));
  if (keep && options.some(([v]) => v === before)) el.value = before;
  else el.selectedIndex = options.length ? 0 : -1;
  return el.value !== before;
}

// --- a paged table ------------------------------------------------------------------------------

/** The paging of a table the server pages: `size` rows a page from `offset`, "a–b of N" (or
 * "0 <noun>") in `label`, and the `prev` and `next` buttons (ids or elements), which move a page
 * and call `onChange(pager)`. */
export class Pager {
  constructor({ prev, next, label, size, noun = "rows", onChange = () => {} }) {
    this.prev = byId(prev);
    this.next = byId(next);
    this.label = byId(label);
    this.size = size;
    this.noun = noun;
    this.offset = 0;
    this.total = 0;
    this.prev.addEventListener("click", () => {
      this.offset = Math.max(0, this.offset - this.size);
      onChange(this);
    });
    this.next.addEventListener("click", () => {
      this.offset += this.size;
      onChange(this);
    });
  }

  /** The server's answer: `total` rows in all, `shown` of them on this page. */
  set(total, shown) {
    this.total = total;
    const last = Math.min(total, this.offset + shown);
    this.label.textContent = total ? `${this.offset + 1}–${last} of ${total}` : `0 ${this.noun}`;
    this.prev.disabled = this.offset === 0;
    this.next.disabled = this.offset + this.size >= total;
  }

  /** Back to the first page (the filters changed). */
  reset() {
    this.offset = 0;
  }

  /** The page to ask the server for. */
  params() {
    return { limit: this.size, offset: this.offset };
  }
}

// --- gates ----------------------------------------------------------------------------------------

/** Whether the signed-in role ranks at least `role`. */
export function may(role) {
  return Boolean(store.role) && roleRank(store.role) >= roleRank(role);
}

function needsRole(need) {
  return () => {
    if (!store.role) return `needs the ${need} role; sign in again to show yours`;
    if (roleRank(store.role) < roleRank(need)) return `needs the ${need} role; you are ${store.role}`;
    return null;
  };
}

/** Each rule, by name, of the cell's state (null until it is known): null when the control may be
 * used, else the reason in words. The roles are rules of their own. */
const RULES = Object.fromEntries(ROLES.map((r) => [r, needsRole(r)]));

/** Register rules ({name: (cell) => reason | null}) that `data-gate` attributes can name. */
export function addGateRules(rules) {
  Object.assign(RULES, rules);
}

/** The first reason among the named rules ("role:operator" is the rule "operator"); null: none. */
export function gateReason(names) {
  for (const name of names) {
    if (!name) continue;
    const rule = RULES[name.startsWith("role:") ? name.slice(5) : name];
    const why = rule ? rule(store.cell) : null;
    if (why) return why;
  }
  return null;
}

/** Enable or disable every gated control (`data-gate`: its rules' names), with its reason in its
 * title and in its `why-<id>` note. */
export function gate() {
  for (const el of document.querySelectorAll("[data-gate]")) {
    const why = gateReason(el.dataset.gate.split(/\s+/).filter(Boolean));
    el.disabled = Boolean(why);
    el.title = why || "";
    const note = el.id ? document.getElementById(`why-${el.id}`) : null;
    if (note) note.textContent = why || "";
  }
}
