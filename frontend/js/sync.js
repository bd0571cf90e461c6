// The store's one feed: the events socket (/ws/events). The server pushes what the console shows
// as it changes, so nothing polls while the socket is live:
// - the cell's state ({type: "cell", …}: GET /api/v1/cell's body) as the socket opens, when a field
//   the console shows changes (mode, phase, the latched stop, surface, run, contact, control), and
//   once a second for its clock and timing figures;
// - the control location and its hand-over ({type: "control"}), alarms, safety events, runs,
//   training progress;
// - {type: "changed", what} when a request or a job changed a collection ("alarms", "models",
//   "surfaces", "training", "orders", "reports", "runs", "controller"): the views that show it read
//   it again (onChange).
// While the socket is not live (connecting, lost), the same reads are polled instead (FALLBACK),
// and each time it opens everything is read once, for what came while it was down.

import { pollCell, pollControl, applyCell, setControl } from "./status.js";
import { store, update } from "./state.js";
import { Socket } from "./telemetry.js";

// What is polled while the socket is down, every n-th 250 ms step: the cell's state at the old
// poll's rate, the control location and the views' collections more slowly.
const STEP_MS = 250;
const FALLBACK = [
  { every: 1, read: () => pollCell() },
  { every: 8, read: () => pollControl() },
  { every: 20, read: () => changed("*") },
];

const handlers = new Map(); // what → Set of fn(msg)

/** Call `fn(msg)` when the server says `what` changed ("alarms", "models", …), and on every
 * resynchronisation ("*": the socket opened, or the fallback's turn). Returns the unsubscribe. */
export function onChange(what, fn) {
  if (!handlers.has(what)) handlers.set(what, new Set());
  handlers.get(what).add(fn);
  return () => handlers.get(what).delete(fn);
}

function changed(what, msg = { type: "changed", what }) {
  const whats = what === "*" ? [...handlers.keys()] : [what];
  const called = new Set(); // a handler listed under several names runs once
  for (const w of whats) {
    for (const fn of handlers.get(w) || []) {
      if (called.has(fn)) continue;
      called.add(fn);
      try {
        fn(msg);
      } catch (e) {
        console.warn(`on ${w} changed`, e);
      }
    }
  }
}

/** Whether the events socket is live (the views poll nothing then). */
export const eventsLive = () => Boolean(store.events && store.events.state === "live");

/** What the feed has taken (the diagnostics and the page's own checks read it). */
export const feedStats = { messages: 0, cells: 0, changed: 0, polls: 0 };

let socket = null;
let step = 0;
let timer = null;
let onEvent = () => {};

function dispatch(msg) {
  feedStats.messages += 1;
  switch (msg.type) {
    case "cell": {
      feedStats.cells += 1;
      const { type: _, ...cell } = msg;
      applyCell(cell);
      break;
    }
    case "control": {
      const { type: _, ...control } = msg; // the same fields as GET /api/v1/control
      setControl(control);
      break;
    }
    case "changed":
      feedStats.changed += 1;
      changed(msg.what, msg);
      break;
    case "mode":
      break; // the cell's state that comes with it says more
    case "safety":
    case "alarm":
      changed("alarms", msg);
      break;
    case "run":
      changed("runs", msg);
      break;
    default:
      break;
  }
  onEvent(msg);
}

/**
 * Open the events socket. `refused()` runs when its ticket is refused (the session ended);
 * `each(msg)` sees every message after the store has taken it (training progress, for one).
 */
export function startFeed({ refused, each }) {
  stopFeed();
  onEvent = each || (() => {});
  socket = new Socket("/ws/events", dispatch, (s) => {
    update({ events: s });
    if (s.state === "live") {
      // Opened (again): what changed while it was down is read once.
      pollCell();
      pollControl();
      changed("*");
    }
    if (s.state === "signed-out" && refused) refused(socket);
  });
  socket.start();
  timer = setInterval(() => {
    if (eventsLive()) return;
    step += 1;
    feedStats.polls += 1;
    for (const f of FALLBACK) if (step % f.every === 0) f.read();
  }, STEP_MS);
  return socket;
}

export function stopFeed() {
  if (socket) socket.stop();
  socket = null;
  clearInterval(timer);
  timer = null;
  update({ events: { state: "connecting", attempt: 0 } });
}
