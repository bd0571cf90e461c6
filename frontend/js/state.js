// The console's one shared state and who listens to it.

export const store = {
  role: null, // "viewer" | "operator" | "engineer" | "admin"
  cell: null, // GET /api/v1/cell
  cellError: "",
  control: null, // GET /api/v1/control, or {missing: "…"} where the route is absent
  surfaces: [],
  models: [],
  bands: null, // GET /api/v1/safety/bands for the cell's surface
  chosenSurface: null, // the surface the controls act on
  alarms: null, // list, or {missing: "…"}
  telemetry: { state: "connecting", attempt: 0, frames: 0, lost: 0, droppedTicks: 0 },
  events: { state: "connecting", attempt: 0 }, // the events socket (sync.js), the store's feed
};

const listeners = new Set();

export function subscribe(fn) {
  listeners.add(fn);
  return () => listeners.delete(fn);
}

export function update(patch) {
  Object.assign(store, patch);
  for (const fn of listeners) {
    try {
      fn(store);
    } catch (e) {
      console.warn("listener failed", e);
    }
  }
}

export const ROLES = ["viewer", "operator", "engineer", "admin"];
export const roleRank = (r) => ROLES.indexOf(r);

/** The active model of a surface, from GET /api/v1/models' active_for. */
export function activeModel(surface) {
  return store.models.find((m) => (m.active_for || []).includes(surface)) || null;
}
