// Analysis: the runs ticked in the Runs view compared the way the thesis does, drawn here from their
// data — max forces per cycle (expert against naive, Fig. 3.2b), surfaces side by side (force,
// speed, μ; Fig. 4.1), the interaction force with and without a person's intervention (Fig. 4.3),
// and two runs' force colormaps next to each other. Every chart exports as PNG and CSV.

import { get } from "../api.js";
import { Chart, download, toCsv } from "../chart.js";
import { ForceMap } from "../colormap.js";
import { selectedRuns } from "./runs.js";
import { fillSelect } from "../widgets.js";

const $ = (id) => document.getElementById(id);
const mean = (a) => {
  const v = (a || []).filter(Number.isFinite);
  return v.length ? v.reduce((x, y) => x + y, 0) / v.length : null;
};
const who = (r) => `run ${r.id} ${r.virtual_operator || r.operator_label || r.kind}`;

let charts = [];
let maps = null;
let runs = [];

function clear() {
  for (const c of charts) c.destroy();
  charts = [];
}

export async function renderAnalysis() {
  runs = await selectedRuns();
  const note = $("an-note");
  clear();
  const pickA = $("an-a");
  const pickB = $("an-b");
  for (const [sel, i] of [[pickA, 0], [pickB, 1]]) {
    const cur = sel.value;
    fillSelect(sel, runs, { value: (r) => r.id, label: (r) => `${who(r)} (${r.surface})` });
    // A choice no longer offered: run A the first ticked, run B the second.
    if (!runs.some((r) => String(r.id) === cur) && runs[i]) sel.value = String(runs[i].id);
  }
  if (runs.length < 1) {
    note.textContent = "Tick the runs to compare in the Runs view (for example an expert's and a naive operator's demonstration).";
    return;
  }
  note.textContent = `Comparing ${runs.length} runs: ${runs.map(who).join("; ")}.`;
  maxForces();
  surfaces();
  await Promise.all([intervention(), colormaps()]);
}

/** Fig. 3.2b: the largest normal and tangential human force of every cycle, per run. */
function maxForces() {
  const root = $("an-fig32b");
  const n = Math.max(0, ...runs.map((r) => ((r.cycle_stats || {}).max_fh_n || []).length));
  const x = Array.from({ length: n }, (_, i) => i + 1);
  const pad = (a) => x.map((_, i) => (a && Number.isFinite(a[i]) ? a[i] : null));
  for (const [key, label] of [["max_fh_n", "F_h,n"], ["max_fh_t", "F_h,t"]]) {
    const c = new Chart(root, { id: `fig32b-${key}`, title: `Max ${label} per cycle (Fig. 3.2b)`, unit: "N", xLabel: "cycle", xUnit: "",
      height: 190, points: true, xIncrs: [1, 2, 5, 10, 20, 50], note: "expert against naive: tick both kinds of run" });
    c.set(x, runs.map((r) => ({ label: who(r), y: pad((r.cycle_stats || {})[key]) })));
    charts.push(c);
  }
}

/** Fig. 4.1: per surface, the mean over its runs of the pressing force, speed and friction. */
function surfaces() {
  const root = $("an-fig41");
  const names = [...new Set(runs.map((r) => r.surface))];
  const x = names.map((_, i) => i + 1);
  const per = (f) => names.map((s) => mean(runs.filter((r) => r.surface === s).map(f)));
  const specs = [
    ["fig41-force", "Pressing force F_env,n, mean", "N", (r) => (r.meta || {}).mean_fenv_n, 1],
    ["fig41-speed", "Tangential speed, mean of the cycles", "mm/s", (r) => { const v = mean((r.cycle_stats || {}).mean_speed); return v === null ? null : 1000 * v; }, 0],
    ["fig41-mu", "Friction μ, mean of the cycles' max", "", (r) => mean((r.cycle_stats || {}).max_mu), 2],
  ];
  for (const [id, title, unit, f, digits] of specs) {
    const c = new Chart(root, { id, title: `${title} (Fig. 4.1)`, unit, xLabel: "surface", xUnit: "", kind: "bars", height: 170, digits, xIncrs: [1],
      xValues: (u, vals) => vals.map((v) => (Number.isInteger(v) && names[v - 1] ? names[v - 1] : "")),
      note: `${names.length} surface(s)` });
    c.set(x, [{ label: title.split(",")[0], y: per(f) }]);
    charts.push(c);
  }
}

async function envelope(id) {
  const r = await get(`/api/v1/runs/${id}/envelope?buckets=800&columns=fint_z`);
  if (!r.ok) return { error: r.error };
  const e = r.data;
  const t0 = e.t.length ? e.t[0] : 0;
  return { t: e.t.map((t) => t - t0), lo: e.max.fint_z.map((v) => (v === null ? null : -v)), hi: e.min.fint_z.map((v) => (v === null ? null : -v)) };
}

/** Fig. 4.3: F_int,n over time for two runs (one with a person's push, one without). */
async function intervention() {
  const a = runs.find((r) => String(r.id) === $("an-a").value);
  const b = runs.find((r) => String(r.id) === $("an-b").value);
  const root = $("an-fig43");
  const chosen = [a, b].filter(Boolean);
  if (!chosen.length) return;
  const envs = await Promise.all(chosen.map((r) => envelope(r.id)));
  const bad = envs.find((e) => e.error);
  if (bad) { $("an-fig43-note").textContent = bad.error; return; }
  // One time axis from the runs' own starts; each run keeps its own samples (gaps spanned).
  const xs = [...new Set(envs.flatMap((e) => e.t))].sort((p, q) => p - q);
  const at = envs.map((e) => new Map(e.t.map((t, i) => [t, i])));
  const series = chosen.map((r, k) => ({
    label: who(r), spanGaps: true,
    lo: xs.map((t) => { const i = at[k].get(t); return i === undefined ? null : envs[k].lo[i]; }),
    hi: xs.map((t) => { const i = at[k].get(t); return i === undefined ? null : envs[k].hi[i]; }),
  }));
  const c = new Chart(root, { id: "fig43-fint", title: "Interaction force F_int,n with and without intervention (Fig. 4.3)", unit: "N",
    xLabel: "t from the run's start", height: 210, note: "min/max per bucket of each run" });
  c.set(xs, series);
  charts.push(c);
  $("an-fig43-note").textContent = `Run A: ${a ? who(a) : "—"}; run B: ${b ? who(b) : "—"}.`;
}

async function colormaps() {
  if (!maps) maps = { a: new ForceMap($("an-map-a")), b: new ForceMap($("an-map-b")) };
  for (const [k, sel] of [["a", "an-a"], ["b", "an-b"]]) {
    const m = maps[k];
    const id = $(sel).value;
    m.frameOn(0, 0, 0.15);
    m.pathData = null;
    const title = $(`an-map-${k}-title`);
    if (!id) { m.draw(); title.textContent = `Run ${k.toUpperCase()}: none`; continue; }
    const r = await get(`/api/v1/runs/${id}/path?buckets=6000`);
    if (!r.ok) { title.textContent = `Run ${id}: ${r.error}`; continue; }
    const p = r.data;
    for (let i = 0; i < p.x_m.length; i++) m.addPoint(p.x_m[i], p.y_m[i], p.fenv_n[i]);
    m.pathData = p;
    m.draw();
    const run = runs.find((x) => String(x.id) === id);
    title.textContent = `Run ${k.toUpperCase()}: ${run ? who(run) : id} (${p.x_m.length} points)`;
  }
}

export function wireAnalysis() {
  $("an-a").addEventListener("change", () => { clear(); renderAnalysis(); });
  $("an-b").addEventListener("change", () => { clear(); renderAnalysis(); });
  $("an-refresh").addEventListener("click", () => renderAnalysis());
  for (const k of ["a", "b"]) {
    $(`an-map-${k}-png`).addEventListener("click", () => {
      const m = maps && maps[k];
      if (m) download(`colormap-run-${$(`an-${k}`).value}.png`, m.canvas.toDataURL("image/png"));
    });
    $(`an-map-${k}-csv`).addEventListener("click", () => {
      const m = maps && maps[k];
      if (!m || !m.pathData) return;
      const p = m.pathData;
      const rows = p.x_m.map((x, i) => [x, p.y_m[i], p.fenv_n[i]]);
      download(`colormap-run-${$(`an-${k}`).value}.csv`, new Blob([toCsv(["x (m)", "y (m)", "F_env,n (N)"], rows)], { type: "text/csv" }));
    });
  }
}
