// Signing in: an API key becomes the HttpOnly session cookie (POST /api/v1/session). The role is
// in the answer ("signed in as operator"); the page keeps it to gate its controls (the server
// checks every call anyway).

import { post } from "./api.js";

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

export function forget() {
  localStorage.removeItem(ROLE_KEY);
}
