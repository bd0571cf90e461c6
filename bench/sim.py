"""`polishcell bench sim`: headless real-time factor of the cell and a per-section tick breakdown.

Workload: an expert's demonstration on the whiteboard (operator, contact, friction, ink, sensors,
safety, recording), the heaviest thing the loop does every tick.

Wall time is what a run takes; on a shared machine it also counts the time other processes held
the CPU, so the process's CPU time per tick is reported beside it (it moved by about 1 % between
runs where the wall time moved by 30 %).
"""

from __future__ import annotations

import time
from typing import Any

import mujoco

from controller.commands import SetSpindle, StartDemonstration
from sim.commands import SimAttachOperator


def run(control_hz: float = 500.0, seconds: float = 20.0, repeats: int = 3) -> dict[str, Any]:
    """Median and best of `repeats` runs: a shared machine's speed drifts between runs."""
    runs = [_run_once(control_hz, seconds) for _ in range(max(1, repeats))]
    runs.sort(key=lambda r: r["rtf"])
    median = runs[len(runs) // 2]
    best = runs[-1]
    lines = [
        median["text"],
        f"real-time factor over {len(runs)} runs: median {median['rtf']:.1f}x, "
        f"best {best['rtf']:.1f}x, worst {runs[0]['rtf']:.1f}x; CPU time per tick "
        + ", ".join(f"{r['cpu_tick_us']:.1f}" for r in runs)
        + " us",
    ]
    return {
        **median,
        "rtf_best": best["rtf"],
        "rtf_all": [r["rtf"] for r in runs],
        "text": "\n".join(lines),
    }


def _run_once(control_hz: float, seconds: float) -> dict[str, Any]:
    from app.assembly import assemble

    session = assemble("whiteboard", seed=1, control_hz=control_hz)
    loop = session.loop
    loop.submit(SimAttachOperator("expert", 50, 1))
    loop.submit(StartDemonstration())
    loop.submit(SetSpindle(True))
    loop.run_for(3.0)  # reach, touch down, start polishing
    before = loop.clock.section_s.copy()
    ticks0 = loop.timing_ticks
    t_cell0 = loop.snapshot.t_s if loop.snapshot else 0.0
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    snap = loop.run_for(seconds)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    ticks = loop.timing_ticks - ticks0
    sections = {
        name: float(v) / ticks * 1e6
        for name, v in zip(loop.SECTIONS, loop.clock.section_s - before, strict=True)
    }
    sim_s = snap.t_s - t_cell0
    # The bare physics step in the same state, for scale.
    m, d = session.cell.model, session.cell.data
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    step_us = (time.perf_counter() - t0) / n * 1e6
    rtf = sim_s / wall
    tick_us = wall / ticks * 1e6
    cpu_tick_us = cpu / ticks * 1e6
    lines = [
        f"headless demonstration, {control_hz:g} Hz control, 1 ms physics, {sim_s:.1f} s simulated",
        f"real-time factor: {rtf:.1f}x   (target >= 25x; median run shown)",
        f"tick: {tick_us:.1f} us mean over {ticks} ticks ({cpu_tick_us:.1f} us of CPU time, "
        f"{sim_s / cpu:.1f}x real time on CPU); physics step alone {step_us:.1f} us",
        "per-section (us/tick): " + ", ".join(f"{k} {v:.1f}" for k, v in sections.items()),
        f"in contact at end: {snap.in_contact}, ink removed {snap.ink_removed * 100:.1f} %",
    ]
    return {
        "control_hz": control_hz,
        "sim_s": sim_s,
        "wall_s": wall,
        "rtf": rtf,
        "tick_us": tick_us,
        "cpu_tick_us": cpu_tick_us,
        "rtf_cpu": sim_s / cpu,
        "physics_step_us": step_us,
        "sections_us": sections,
        "text": "\n".join(lines),
    }
