"""Headless runs of the simulated cell: the same cell, controller and record format the server uses
(a session from app/assembly.py), driven from the caller's thread as fast as the CPU allows."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.assembly import SimSession
from controller.commands import SetSpindle, StartAutonomous, StartDemonstration, Stop
from controller.loop import ControlLoop
from controller.modes import Mode
from controller.record import COL
from controller.snapshot import Snapshot
from models.geometry import WorkpieceCircle
from sim.commands import SimAttachOperator, SimPush
from sim.operators import OperatorPhase


class Recorder:
    """Drains the loop's tick buffer into memory (what the server's recorder writes to the DB)."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        self.cursor = loop.buffer.written
        self.chunks: list[np.ndarray] = []
        self.dropped = 0

    def drain(self) -> None:
        d = self.loop.buffer.drain(self.cursor)
        self.cursor = d.cursor
        self.dropped += d.dropped
        if len(d.rows):
            self.chunks.append(d.rows)

    def rows(self) -> np.ndarray:
        self.drain()
        if not self.chunks:
            return np.zeros((0, len(COL)))
        return np.concatenate(self.chunks)


def operator_done(snap: Snapshot) -> bool:
    return snap.truth is not None and snap.truth.operator_phase == OperatorPhase.DONE


def run_demonstration(
    session: SimSession,
    operator: str,
    cycles: int,
    seed: int,
    progress: Callable[[float], None] | None = None,
    timeout_s: float = 600.0,
) -> tuple[np.ndarray, dict[str, Any]]:
    """A virtual operator's demonstration, headless. Returns (record rows, metadata)."""
    loop = session.loop
    rec = Recorder(loop)
    t_sub = [
        loop.submit(SimAttachOperator(operator, cycles, seed)),
        loop.submit(StartDemonstration()),
        loop.submit(SetSpindle(True)),
    ]
    loop.tick()
    for t in t_sub:
        t.wait(0)
    person = session.cell.operator  # it sees the ink: the cell gave it its sight
    wall0 = time.perf_counter()

    def tick_progress(snap: Snapshot) -> None:
        rec.drain()
        if progress is not None:
            progress(snap.truth.operator_cycles if snap.truth is not None else 0.0)

    # A fault ends it too: the robot holds, and nothing more is demonstrated.
    snap = loop.run_until(
        lambda sn: operator_done(sn) or sn.mode is Mode.FAULT,
        timeout_s=timeout_s,
        progress=tick_progress,
    )
    loop.submit(Stop())
    loop.submit(SetSpindle(False))
    loop.tick()
    wall = time.perf_counter() - wall0
    rows = rec.rows()
    rows = rows[rows[:, COL["mode"]] == int(Mode.DEMONSTRATION)]
    origin = session.cell.info.workpiece_origin_m
    contact = snap.contact_point_m
    meta = {
        **session.demonstration_meta(operator, cycles, seed),
        "first_contact_wp_m": None if contact is None else (contact - origin).tolist(),
        "ink_removed": session.cell.ink.removed_fraction,
        "sim_duration_s": float(rows[-1, COL["t_s"]] - rows[0, COL["t_s"]]) if len(rows) else 0.0,
        "wall_s": wall,
        "dropped_rows": rec.dropped,
    }
    session.habits = person.habit_log() if person is not None else None
    return rows, meta


@dataclass(frozen=True)
class Push:
    """A person's push on the handle during an autonomous run (sim): force, duration, where."""

    force_n: tuple[float, float, float]
    duration_s: float
    sector_deg: tuple[float, float] | None = None


def run_autonomous(
    session: SimSession,
    artifact: Any,
    cycles: float,
    push: Push | None = None,
    progress: Callable[[float], None] | None = None,
    timeout_s: float = 600.0,
) -> tuple[np.ndarray, dict[str, Any]]:
    """An autonomous run with a learned model, headless, as the server starts one.

    Returns (record rows of the run, metadata incl. safety events and the ink removed)."""
    from models.source import LearnedSource, autonomous_plan

    loop = session.loop
    rec = Recorder(loop)
    plan = autonomous_plan(artifact, session.cell.info.workpiece_origin_m, cycles)
    source = LearnedSource(artifact, session.cell.surface.name)
    events0 = len(loop.controller.safety.events)
    t_sub = [loop.submit(StartAutonomous(plan, source)), loop.submit(SetSpindle(True))]
    if push is not None:
        t_sub.append(loop.submit(SimPush(push.force_n, push.duration_s, push.sector_deg)))
    loop.tick()
    for t in t_sub:
        t.wait(0)
    wall0 = time.perf_counter()

    def done(snap: Snapshot) -> bool:
        return snap.mode is not Mode.AUTONOMOUS

    def tick_progress(snap: Snapshot) -> None:
        rec.drain()
        if progress is not None:
            progress(float(loop.controller.cycles))

    try:
        loop.run_until(done, timeout_s=timeout_s, progress=tick_progress)
        timed_out = False
    except TimeoutError:  # stalled or too slow: stop it like an operator would, and say so
        timed_out = True
        loop.submit(Stop())
    loop.submit(SetSpindle(False))
    loop.tick()
    rows = rec.rows()
    rows = rows[rows[:, COL["mode"]] == int(Mode.AUTONOMOUS)]
    events = loop.controller.safety.events[events0:]
    cx, cy, cz = (np.asarray(plan.circle_center_m) - session.cell.info.workpiece_origin_m).tolist()
    meta = {
        "kind": "autonomous",
        "surface": session.cell.surface.name,
        "features": artifact.features.value,
        "alpha": artifact.alpha,
        "cycles_planned": cycles,
        "cycles": float(loop.controller.cycles),
        "control_hz": loop.config.control_hz,
        **WorkpieceCircle((cx, cy, cz), plan.radius_m, plan.direction).to_meta(),
        "ink_removed": session.cell.ink.removed_fraction,
        "safety_events": [
            {"t_s": e.t_s, "reason": e.reason.value, "detail": e.detail} for e in events
        ],
        "out_of_range_ticks": source.out_of_range_ticks,
        "timed_out": timed_out,
        "wall_s": time.perf_counter() - wall0,
    }
    return rows, meta
