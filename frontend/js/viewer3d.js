// The 3D view, embedded from the app's own origin (/viewer/, behind the session cookie).

import { get, words } from "./api.js";
import { store } from "./state.js";

const $ = (id) => document.getElementById(id);
let loaded = false;

export async function showViewer() {
  if (loaded) return;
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
    note.textContent = `The 3D view does not answer (${e.message}).`;
    return;
  }
  if (!r.ok) {
    const data = await r.json().catch(() => null);
    note.textContent = `The 3D view is not available: ${r.status} ${words(r.status, data)}.`;
    return;
  }
  loaded = true;
  note.textContent = `The cell in 3D, served through this app at ${path}.`;
  frame.src = path;
  frame.hidden = false;
}
