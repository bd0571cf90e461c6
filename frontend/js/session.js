// Signing in: an API key becomes the HttpOnly session cookie (POST /api/v1/session). The role the
// page gates its controls with (the server checks every call anyway) is the server's answer to
// GET /api/v1/session at start; localStorage only remembers that this browser signed in, to show
// the sign-in page first otherwise.

import { get, hasRoute, post } from "./api.js";

const ROLE_KEY = "polishcell.role";

export function storedRole() {
  return localStorage.getItem(ROLE_KEY);
}

export async function signIn(apiKey) {
  const res = await post("/api/v1/session", { api_key: apiKey });
  if (res.ok) {
    const m = /signed in as (\w+)/.exec((res.data && res.data.detail) || "");
    const role = m ? m[1] : "viewer";
    localStorage.setItem(ROLE_KEY, role);
    res.role = role;
  }
  return res;
}

/**
 * Who the server says this browser is: {state: "ok", role} | {state: "signed-out"} |
 * {state: "error", error}. A server without the route: the remembered role, as before.
 */
export async function whoAmI() {
  if (!hasRoute("GET", "/api/v1/session")) return { state: "ok", role: storedRole() };
  const r = await get("/api/v1/session");
  if (r.status === 401) return { state: "signed-out" };
  if (!r.ok || !r.data || !r.data.role) return { state: "error", error: r.error };
  localStorage.setItem(ROLE_KEY, r.data.role);
  return { state: "ok", role: r.data.role };
}

export function forget() {
  localStorage.removeItem(ROLE_KEY);
}
