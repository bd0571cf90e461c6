// REST calls with the session cookie, and their errors in words.

const WHAT = {
  0: "no answer from the server",
  400: "malformed request",
  401: "not signed in",
  403: "not allowed",
  404: "not found",
  409: "refused",
  422: "invalid input",
  503: "the cell is not answering",
};

/** A number to d decimals, or a dash where there is none (null, undefined, NaN, ±∞). */
export const num = (v, d = 1) => (Number.isFinite(v) ? v.toFixed(d) : "—");

/** The API's reason, word for word where it gives one. */
export function words(status, data) {
  const d = data && data.detail;
  if (status === 404 && (d === "Not Found" || d === undefined)) {
    return "this server has no such route yet (404)";
  }
  let text = "";
  if (typeof d === "string") text = d;
  else if (Array.isArray(d)) {
    text = d.map((e) => {
      const loc = (e.loc || []).filter((x) => x !== "body").join(".");
      return loc ? `${loc}: ${e.msg}` : e.msg;
    }).join("; ");
  }
  const head = WHAT[status] || `error ${status}`;
  return text ? text : head;
}

const lockListeners = new Set();

/** Call `fn` whenever the server answers that this console is locked. */
export function onLocked(fn) {
  lockListeners.add(fn);
}

/** fetch with JSON in and out; never throws. */
export async function call(method, path, body) {
  const opt = { method, headers: {}, credentials: "same-origin" };
  if (body !== undefined) {
    opt.headers["Content-Type"] = "application/json";
    opt.body = JSON.stringify(body);
  }
  let r;
  try {
    r = await fetch(path, opt);
  } catch (e) {
    return { ok: false, status: 0, data: null, error: `no answer from the server (${e.message})` };
  }
  let data = null;
  if ((r.headers.get("content-type") || "").includes("json")) {
    data = await r.json().catch(() => null);
  }
  // A session idle too long is refused every command (401 with X-Console-Locked): the lock bar
  // shows at once, whichever control posted the command.
  const locked = r.status === 401 && r.headers.get("x-console-locked") === "1";
  if (locked) for (const fn of lockListeners) fn();
  return { ok: r.ok, status: r.status, data, headers: r.headers, locked, error: r.ok ? "" : words(r.status, data) };
}

export const get = (path) => call("GET", path);

/** For a view that reloads on every change, whose requests can be answered out of order: make
 * one `const turn = latest()`, then per load `const current = turn()` before the request and
 * `if (!current()) return;` after it, so only the latest request's answer is shown. */
export function latest() {
  let asked = 0;
  return () => {
    const mine = ++asked;
    return () => mine === asked;
  };
}
export const post = (path, body) => call("POST", path, body === undefined ? {} : body);
export const patch = (path, body) => call("PATCH", path, body);
export const del = (path) => call("DELETE", path);

/** Show an answer next to the control that caused it. */
export function say(el, res, okText) {
  if (!el) return;
  el.classList.remove("ok", "err");
  if (res.ok) {
    el.classList.add("ok");
    el.textContent = okText !== undefined ? okText : (res.data && res.data.detail) || "done";
  } else {
    el.classList.add("err");
    el.textContent = `${res.status ? `${res.status} ` : ""}${res.error}`;
  }
}

/** Run an action from a button: the button is busy meanwhile, the answer goes to `out`. */
export async function act(button, out, fn, okText) {
  if (button) button.setAttribute("aria-busy", "true");
  try {
    const res = await fn();
    say(out, res, typeof okText === "function" ? (res.ok ? okText(res) : undefined) : okText);
    return res;
  } finally {
    if (button) button.removeAttribute("aria-busy");
  }
}

/**
 * A text for a place of fixed size, by one stated rule: the whole text when it has at most `max`
 * characters; else its head up to the last clause boundary (": ", "; ", " (", ", ") within `max`
 * characters, or else up to the last space. Never an ellipsis: the whole text is in the Alarms
 * view (and in the element's title). Safety details and alarm texts name their figure first.
 */
export function abridge(text, max) {
  const t = String(text || "");
  if (t.length <= max) return t;
  const head = t.slice(0, max);
  let cut = -1;
  for (const b of [": ", "; ", " (", ", "]) cut = Math.max(cut, head.lastIndexOf(b));
  if (cut < max / 3) cut = head.lastIndexOf(" ");
  return (cut > 0 ? head.slice(0, cut) : head).replace(/[\s:;,(]+$/, "");
}

/**
 * Write `full` into `el`, a box of a few lines (its max-height, overflow hidden), abridged by
 * `abridge`'s rule as far as it must be to fit: the last clause that fits. `build` wraps the text
 * (a prefix, a suffix). The whole text goes into the title. Nothing is cut off at the box's edge.
 */
export function fitText(el, full, build = (t) => t) {
  const key = `${full}|${build("")}|${el.clientWidth}`;
  if (el.dataset.fit === key) return;
  el.dataset.fit = key;
  el.title = full;
  let max = full.length;
  el.textContent = build(full);
  while (el.scrollHeight > el.clientHeight + 1 && max > 12) {
    max = Math.floor(max * 0.85);
    el.textContent = build(abridge(full, max));
  }
}

export const esc = (t) => String(t).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);

/** Server datetimes are UTC, sometimes without a zone. */
export function parseTime(s) {
  if (!s) return null;
  const z = /[zZ]|[+-]\d\d:?\d\d$/.test(s) ? s : `${s}Z`;
  const t = Date.parse(z);
  return Number.isFinite(t) ? new Date(t) : null;
}

export function clock(d) {
  return d ? d.toLocaleTimeString([], { hour12: false }) : "—";
}

/** HH:MM, 24 h. */
export function hhmm(d) {
  return d ? d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", hour12: false }) : "—";
}

// The routes this server has, from its OpenAPI document (public): a control whose route is
// missing says so instead of calling it and logging a 404.
let routeSet = null;

export async function loadRoutes() {
  const r = await get("/openapi.json");
  if (!r.ok || !r.data || !r.data.paths) return; // unknown: call and see
  routeSet = new Set();
  for (const [p, ops] of Object.entries(r.data.paths)) {
    for (const m of Object.keys(ops)) routeSet.add(`${m.toUpperCase()} ${p}`);
  }
}

export function hasRoute(method, path) {
  return routeSet === null || routeSet.has(`${method} ${path}`);
}
