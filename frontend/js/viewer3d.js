// The 3D view, embedded from the app's own origin (/viewer/, behind the session cookie). It is
// loaded only while its view is shown: viser keeps rendering in a hidden iframe, and WebGL drawn
// in software took the trends from about 35 to 11 frames/s. Leaving the view unloads it
// (about:blank: viser's page, its socket and its renderer are gone); showing it loads it again.

import { words } from "./api.js";
import { store } from "./state.js";

const $ = (id) => document.getElementById(id);
let turn = 0; // each show or hide; a probe answered after the view was left loads nothing

export async function showViewer() {
  const mine = ++turn;
  const note = $("viewer-note");
  const frame = $("viewer-frame");
  const url = store.cell && store.cell.viewer_url;
  if (store.cell && !url) {
    note.textContent = "The 3D view is switched off on this server.";
    return;
  }
  if (url && !url.startsWith("/")) {
    note.textContent = `The 3D view is on another port (${url}), not behind this app: this console embeds only the app's own /viewer/.`;
    return;
  }
  const path = url || "/viewer/";
  // Ask first, so that a missing proxy or a lost session is said in words, not shown as an error page.
  let r;
  try {
    r = await fetch(path, { credentials: "same-origin" });
  } catch (e) {
    if (mine === turn) note.textContent = `The 3D view does not answer (${e.message}).`;
    return;
  }
  if (mine !== turn) return; // left meanwhile
  if (!r.ok) {
    const data = await r.json().catch(() => null);
    note.textContent = `The 3D view is not available: ${r.status} ${words(r.status, data)}.`;
    return;
  }
  note.textContent = `The cell in 3D, served through this app at ${path}. It is unloaded when another view is chosen, and loaded again here.`;
  if (frame.getAttribute("src") !== path) frame.src = path;
  frame.hidden = false;
}

/** Unload the 3D view: nothing of it runs while another view is shown. */
export function hideViewer() {
  turn += 1;
  const frame = $("viewer-frame");
  frame.hidden = true;
  if (frame.getAttribute("src") && frame.getAttribute("src") !== "about:blank") frame.src = "about:blank";
}
