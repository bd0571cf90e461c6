// Signing in: an API key (anywhere), or at a local station a person's name and PIN, becomes the
// HttpOnly session cookie (POST /api/v1/session). Who the browser is (name, role, Local or Remote,
// locked or not) is the server's answer to GET /api/v1/session; localStorage only remembers that
// this browser signed in, to show the sign-in page first otherwise, and how (PIN or key), so that a
// locked console offers the right way back in.

import { del, get, hasRoute, post } from "./api.js";

const ROLE_KEY = "polishcell.role";
const HOW_KEY = "polishcell.signin"; // "pin" | "key"

export function storedRole() {
  return localStorage.getItem(ROLE_KEY);
}

/** How this browser signed in last: "pin" or "key" (what a locked console offers to unlock). */
export function signedInBy() {
  return localStorage.getItem(HOW_KEY) || "key";
}

function signedIn(res, how) {
  if (res.ok) {
    const m = /signed in as (\w+)/.exec((res.data && res.data.detail) || "");
    const role = m ? m[1] : "viewer";
    localStorage.setItem(ROLE_KEY, role);
    localStorage.setItem(HOW_KEY, how);
    res.role = role;
  }
  return res;
}

export async function signIn(apiKey) {
  return signedIn(await post("/api/v1/session", { api_key: apiKey }), "key");
}

/** At a local station: a person's name and PIN (the server refuses it elsewhere, 403). */
export async function signInWithPin(name, pin) {
  return signedIn(await post("/api/v1/session", { name, pin }), "pin");
}

/** Sign out: the server ends the session at once, and the browser forgets it signed in. */
export async function signOut() {
  const res = hasRoute("DELETE", "/api/v1/session") ? await del("/api/v1/session") : { ok: true };
  forget();
  return res;
}

/**
 * What this browser is to the cell: {address, listed, token_required, station} (station: the
 * local station's name, or null), or null where the server cannot say (no such route, no answer).
 */
export async function whereAmI() {
  if (!hasRoute("GET", "/api/v1/station")) return null;
  const r = await get("/api/v1/station");
  return r.ok && r.data ? r.data : null;
}

/** Register this browser as a local station with the station's token (an HttpOnly cookie). */
export const registerStation = (token) => post("/api/v1/station", { token });

/**
 * Who the server says this browser is: {state: "ok", role, me} (me: GET /api/v1/session's
 * answer, or null from a server without it) | {state: "signed-out"} | {state: "error", error}.
 */
export async function whoAmI() {
  if (!hasRoute("GET", "/api/v1/session")) return { state: "ok", role: storedRole(), me: null };
  const r = await get("/api/v1/session");
  if (r.status === 401) return { state: "signed-out" };
  if (!r.ok || !r.data || !r.data.role) return { state: "error", error: r.error };
  localStorage.setItem(ROLE_KEY, r.data.role);
  return { state: "ok", role: r.data.role, me: r.data };
}

export const unlock = (pin) => post("/api/v1/session/unlock", { pin });

// The operator touched the console: the session's idle time starts again. Said at most once in
// 30 s: the console locks after minutes (10 by default), so this is early enough, and rare.
const ACTIVITY_MS = 30000;
let lastActivity = -Infinity;

/** Tell the server this session is in use (a session's, unlocked, at most once in 30 s). */
export function noteActivity(me) {
  if (!me || me.via !== "session" || me.locked) return;
  if (!hasRoute("POST", "/api/v1/session/activity")) return;
  const now = performance.now();
  if (now - lastActivity < ACTIVITY_MS) return;
  lastActivity = now;
  post("/api/v1/session/activity"); // a locked answer shows the lock bar (api.js onLocked)
}

export function forget() {
  localStorage.removeItem(ROLE_KEY);
  localStorage.removeItem(HOW_KEY);
  lastActivity = -Infinity;
}
