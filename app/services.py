"""Services the routes use: the cell (through the loop's queue and snapshots only), the recorder
that writes sample chunks as they are recorded, and run bookkeeping."""

from __future__ import annotations

import asyncio
import threading
import time
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlmodel import Session, col, select

from app.headless import SimSession, make_session
from app.runfile import to_columns
from app.settings import PacingSetting, Settings
from app.tables import Run, RunKind, RunStatus, SafetyEventRow, SampleChunk, Surface
from controller.loop import (
    Command,
    SetSpindle,
    SimAttachOperator,
    SimDetachOperator,
    SimSetWorkpiece,
    StartDemonstration,
    Stop,
    Ticket,
)
from controller.modes import Mode
from controller.record import COL, N_COLUMNS
from controller.safety import SafetyEvent
from models.cycles import cycle_stats
from sim.operators import OperatorPhase
from sim.surfaces import PRESETS, SurfaceSpec


class Conflict(Exception):
    """The request does not fit the cell's state (HTTP 409)."""


class NotFound(Exception):
    """No such resource (HTTP 404)."""


def surface_spec(row: Surface) -> SurfaceSpec:
    return SurfaceSpec(
        name=row.name,
        label=row.label,
        friction_mean=row.friction_mean,
        friction_std=row.friction_std,
        friction_scale_m=row.friction_scale_m,
        friction_seed=row.friction_seed,
        contact_stiffness_n_per_m=row.contact_stiffness_n_per_m,
        ink_removal_per_pa=row.ink_removal_per_pa,
    )


def seed_surfaces(engine: Engine) -> None:
    with Session(engine) as s:
        existing = {r.name for r in s.exec(select(Surface)).all()}
        for spec in PRESETS.values():
            if spec.name not in existing:
                s.add(Surface(**spec.model_dump()))
        s.commit()


def mark_interrupted(engine: Engine) -> int:
    """Runs left recording by a crash are marked interrupted; their samples are kept."""
    with Session(engine) as s:
        rows = s.exec(select(Run).where(Run.status == RunStatus.RECORDING.value)).all()
        for r in rows:
            r.status = RunStatus.INTERRUPTED.value
            r.ended_at = datetime.now(UTC)
            s.add(r)
        s.commit()
        return len(rows)


async def await_ticket(ticket: Ticket, timeout_s: float = 5.0) -> Any:
    """Wait for the loop to take a command without blocking the event loop."""
    deadline = time.monotonic() + timeout_s
    while not ticket.done:
        if time.monotonic() > deadline:
            raise TimeoutError("the control loop did not answer in time")
        await asyncio.sleep(0.001)
    return ticket.wait(0)


class CellService:
    def __init__(self, settings: Settings, engine: Engine) -> None:
        self.settings = settings
        self.engine = engine
        with Session(engine) as s:
            row = s.exec(select(Surface).where(Surface.name == settings.surface)).first()
            spec = surface_spec(row) if row is not None else PRESETS["whiteboard"]
            self.surface_id = row.id if row is not None else None
        self.session: SimSession = make_session(
            spec, seed=settings.seed, control_hz=settings.control_hz
        )
        self.loop = self.session.loop
        self._lock = threading.Lock()
        self.active_run: int | None = None
        self._active_started_cell_t = 0.0
        self._chunk_seq = 0
        self._cursor = self.loop.buffer.written
        self._pending: list[np.ndarray] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._events: list[SafetyEvent] = []
        self.training: Any = None  # app.training.TrainingManager, set by the lifespan
        self.listeners: list[Any] = []  # called with event dicts, from any thread
        self.loop.on_safety_event(self._events.append)

    def _emit(self, msg: dict[str, Any]) -> None:
        for fn in list(self.listeners):
            fn(msg)

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        if self.settings.pacing is PacingSetting.LIVE:
            self.loop.start_live()
        else:
            self.loop.start_headless()
        self._thread = threading.Thread(target=self._record_forever, name="recorder", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.loop.stop_live()
        self._flush()

    def submit(self, cmd: Command) -> Ticket:
        return self.loop.submit(cmd)

    # --- runs ------------------------------------------------------------------------------------
    async def _prepare(self, surface: Surface, fresh: bool = False) -> Any:
        """Refuse when the cell is busy; put the run's workpiece in (in simulation with `fresh`, a
        newly marked one even of the same surface: a new part). Returns the snapshot."""
        snap = self.loop.snapshot
        if self.active_run is not None or (snap is not None and snap.mode is not Mode.IDLE):
            mode = snap.mode.name.lower() if snap is not None else "starting"
            raise Conflict(f"the cell is busy ({mode}); stop the current run first")
        if surface.id != self.surface_id or (fresh and self.loop.cell.info.simulated):
            await await_ticket(self.submit(SimSetWorkpiece(surface_spec(surface))))
            self.surface_id = surface.id
        return snap

    async def start_demonstration(
        self,
        surface: Surface,
        operator_label: str,
        virtual_operator: str | None,
        cycles: int,
        seed: int,
    ) -> Run:
        with self._lock:
            snap = await self._prepare(surface)
            if virtual_operator is not None:
                await await_ticket(self.submit(SimAttachOperator(virtual_operator, cycles, seed)))
            await await_ticket(self.submit(StartDemonstration()))
            await await_ticket(self.submit(SetSpindle(True)))
            run = Run(
                kind=RunKind.DEMONSTRATION.value,
                surface_id=int(surface.id or 0),
                operator_label=operator_label,
                virtual_operator=virtual_operator,
                status=RunStatus.RECORDING.value,
                sample_rate_hz=self.loop.config.control_hz,
                meta=self.session.demonstration_meta(
                    virtual_operator or operator_label, cycles, seed
                ),
            )
            with Session(self.engine) as s:
                s.add(run)
                s.commit()
                s.refresh(run)
            self.active_run = run.id
            self._active_started_cell_t = snap.t_s if snap is not None else 0.0
            self._chunk_seq = 0
            self._emit({"type": "run", "run_id": run.id, "kind": run.kind, "status": run.status})
            return run

    async def start_autonomous(
        self, surface: Surface, model_id: int, artifact: Any, cycles: float, fresh: bool = False
    ) -> Run:
        from controller.loop import StartAutonomous
        from models.source import LearnedSource, autonomous_plan

        with self._lock:
            await self._prepare(surface, fresh)
            origin = self.session.cell.info.workpiece_origin_m
            plan = autonomous_plan(artifact, origin, cycles)
            centre_wp = (np.asarray(plan.circle_center_m) - origin).tolist()
            source = LearnedSource(artifact, surface.name)
            await await_ticket(self.submit(StartAutonomous(plan, source)))
            await await_ticket(self.submit(SetSpindle(True)))
            run = Run(
                kind=RunKind.AUTONOMOUS.value,
                surface_id=int(surface.id or 0),
                operator_label=f"model {model_id}",
                status=RunStatus.RECORDING.value,
                sample_rate_hz=self.loop.config.control_hz,
                meta={
                    "kind": "autonomous",
                    "surface": surface.name,
                    "model_id": model_id,
                    "features": artifact.features.value,
                    "alpha": artifact.alpha,
                    "cycles": cycles,
                    "control_hz": self.loop.config.control_hz,
                    "sample_rate_hz": self.loop.config.control_hz,
                    "circle_center_wp_m": centre_wp,
                    "circle_radius_m": plan.radius_m,
                    "circle_direction": plan.direction,
                },
            )
            with Session(self.engine) as s:
                s.add(run)
                s.commit()
                s.refresh(run)
            self.active_run = run.id
            self._chunk_seq = 0
            self._emit({"type": "run", "run_id": run.id, "kind": run.kind, "status": run.status})
            return run

    async def stop_run(self, run_id: int) -> None:
        if self.active_run != run_id:
            raise Conflict(f"run {run_id} is not running")
        await await_ticket(self.submit(Stop()))
        await await_ticket(self.submit(SetSpindle(False)))
        if self.loop.cell.info.simulated:
            await await_ticket(self.submit(SimDetachOperator()))
        self._finish(RunStatus.STOPPED)

    # --- recorder --------------------------------------------------------------------------------
    def _record_forever(self) -> None:
        period = self.settings.chunk_s
        while not self._stop.wait(period):
            try:
                self._flush()
                if self.training is not None:
                    self.training.reap()
                    self.training.report()
            except Exception as exc:  # keep recording whatever one chunk did; say so
                print(f"recorder: {exc!r}")

    def _flush(self) -> None:
        d = self.loop.buffer.drain(self._cursor)
        self._cursor = d.cursor
        self._persist_events()
        if self.active_run is None:
            return
        rows = d.rows
        if len(rows):
            self._write_chunk(rows)
        snap = self.loop.snapshot
        if snap is None:
            return
        op_done = snap.truth is not None and snap.truth.operator_phase == OperatorPhase.DONE
        if snap.mode is Mode.FAULT:
            if self.loop.cell.info.simulated:
                self.submit(SimDetachOperator())  # a person lets go when the robot stops
            self._finish(RunStatus.FAULTED)
        elif op_done and snap.mode is Mode.DEMONSTRATION:
            self.submit(Stop())
            self.submit(SetSpindle(False))
            self._finish(RunStatus.COMPLETED)
        elif snap.mode is Mode.IDLE:
            self._finish(RunStatus.COMPLETED)

    def _write_chunk(self, rows: np.ndarray) -> None:
        run_id = self.active_run
        if run_id is None:
            return
        with Session(self.engine) as s:
            s.add(
                SampleChunk(
                    run_id=run_id,
                    seq=self._chunk_seq,
                    t0_s=float(rows[0, 0]),
                    t1_s=float(rows[-1, 0]),
                    n_rows=int(rows.shape[0]),
                    n_cols=int(rows.shape[1]),
                    data=np.ascontiguousarray(rows, dtype="<f8").tobytes(),
                )
            )
            run = s.get(Run, run_id)
            if run is not None:
                run.n_samples += int(rows.shape[0])
                s.add(run)
            s.commit()
        self._chunk_seq += 1

    def _finish(self, status: RunStatus) -> None:
        with self._lock:
            run_id = self.active_run
            if run_id is None:
                return
            d = self.loop.buffer.drain(self._cursor)
            self._cursor = d.cursor
            if len(d.rows):
                self._write_chunk(d.rows)
            self.active_run = None
            with Session(self.engine) as s:
                run = s.get(Run, run_id)
                if run is None:
                    return
                run.status = status.value
                run.ended_at = datetime.now(UTC)
                rows = load_rows(s, run_id)
                run.cycle_stats = _stats(rows, run.meta)
                contact = rows[rows[:, COL["in_contact"]] > 0] if len(rows) else rows
                meta = dict(run.meta)
                if len(contact):
                    meta["first_contact_wp_m"] = contact[0, 1:4].tolist()
                if len(rows):
                    # What this run removed, as a fraction of the ink marked; and what is left.
                    ink = rows[:, COL["ink_removed"]]
                    meta["ink_removed"] = float(ink[-1] - ink[0])
                    meta["ink_left"] = float(1.0 - ink[-1])
                    meta["duration_s"] = float(rows[-1, 0] - rows[0, 0])
                    meta["cycles_done"] = float(rows[-1, COL["cycles"]])
                if len(contact):
                    fn = -contact[:, COL["fenv_z"]]
                    meta["mean_fenv_n"] = float(fn.mean())
                    meta["max_fenv_n"] = float(fn.max())
                run.meta = meta
                s.add(run)
                s.commit()
                self._emit(
                    {
                        "type": "run",
                        "run_id": run_id,
                        "kind": run.kind,
                        "status": run.status,
                        "n_samples": run.n_samples,
                        "ink_removed": meta.get("ink_removed"),
                    }
                )

    def _persist_events(self) -> None:
        if not self._events:
            return
        events, self._events = self._events, []
        with Session(self.engine) as s:
            for e in events:
                s.add(
                    SafetyEventRow(
                        cell_t_s=e.t_s,
                        reason=e.reason.value,
                        detail=e.detail,
                        backoff=e.backoff,
                        run_id=self.active_run,
                    )
                )
            s.commit()


def load_rows(s: Session, run_id: int) -> np.ndarray:
    chunks = s.exec(
        select(SampleChunk).where(SampleChunk.run_id == run_id).order_by(col(SampleChunk.seq))
    ).all()
    if not chunks:
        return np.zeros((0, N_COLUMNS))
    return np.concatenate(
        [np.frombuffer(c.data, dtype="<f8").reshape(c.n_rows, c.n_cols) for c in chunks]
    )


def _stats(rows: np.ndarray, meta: dict[str, Any]) -> dict[str, Any]:
    if not len(rows):
        return {}
    cols = to_columns(rows)
    c = meta.get("circle_center_wp_m", [0.0, 0.0, 0.0])
    st = cycle_stats(cols, (float(c[0]), float(c[1])), int(meta.get("circle_direction", 1)))
    return {k: getattr(st, k).tolist() for k in st._fields}
