"""Work orders from the MES: a queue of autonomous jobs, each run with its surface's active model.

The dispatcher starts the oldest waiting order whenever the cell is idle and free, and copies the
run's outcome into the order when the run ends.
"""

from __future__ import annotations

import asyncio
import contextlib
from datetime import UTC, datetime
from typing import Any

from sqlmodel import Session, col, select

from app.services import CellService, Conflict
from app.tables import ModelRow, OrderState, Run, RunStatus, Surface, WorkOrder
from app.training import artifact_from_blob
from controller.modes import Mode

RUN_TO_ORDER = {
    RunStatus.COMPLETED.value: OrderState.COMPLETED,
    RunStatus.STOPPED.value: OrderState.ABORTED,
    RunStatus.FAULTED.value: OrderState.FAILED,
    RunStatus.INTERRUPTED.value: OrderState.FAILED,
}


class Dispatcher:
    def __init__(self, svc: CellService, activation: Any) -> None:
        self.svc = svc
        self.activation = activation  # (svc, artifact) -> Activation
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(0.2)
            try:
                await self.step()
            except Exception as exc:  # one bad order must not stop the queue; say so
                print(f"dispatcher: {exc!r}")

    async def step(self) -> None:
        engine = self.svc.engine
        with Session(engine) as s:
            running = s.exec(
                select(WorkOrder).where(WorkOrder.state == OrderState.RUNNING.value)
            ).all()
            for order in running:
                run = s.get(Run, order.run_id) if order.run_id else None
                if run is None or run.status == RunStatus.RECORDING.value:
                    continue
                order.state = RUN_TO_ORDER.get(run.status, OrderState.FAILED).value
                order.ended_at = datetime.now(UTC)
                meta = run.meta or {}
                order.result = {
                    "ink_removed": meta.get("ink_removed"),
                    "ink_left": meta.get("ink_left"),
                    "mean_fenv_n": meta.get("mean_fenv_n"),
                    "max_fenv_n": meta.get("max_fenv_n"),
                    "duration_s": meta.get("duration_s"),
                    "cycles": meta.get("cycles_done"),
                    "run_status": run.status,
                }
                s.add(order)
            s.commit()
            if running and any(o.state == OrderState.RUNNING.value for o in running):
                return
            snap = self.svc.loop.snapshot
            if self.svc.active_run is not None or snap is None or snap.mode is not Mode.IDLE:
                return
            nxt = s.exec(
                select(WorkOrder)
                .where(WorkOrder.state == OrderState.WAITING.value)
                .order_by(col(WorkOrder.id))
            ).first()
            if nxt is None:
                return
            order = nxt
            surface = s.get(Surface, order.surface_id)
            model = (
                s.get(ModelRow, surface.active_model_id)
                if surface and surface.active_model_id
                else None
            )
            if surface is None or model is None:
                self._fail(s, order, "the surface has no active model")
                return
            artifact = artifact_from_blob(model.artifact)
            verdict = self.activation(self.svc, artifact)
            if not verdict.allowed:
                self._fail(s, order, f"the model may not drive the robot: {verdict.reason}")
                return
            try:
                # Each order is a new part: in simulation, a freshly marked workpiece.
                run = await self.svc.start_autonomous(
                    surface, int(model.id or 0), artifact, order.cycles, fresh=True
                )
            except Conflict:
                return  # the cell got busy meanwhile: try again later
            order.state = OrderState.RUNNING.value
            order.run_id = run.id
            order.model_id = model.id
            order.started_at = datetime.now(UTC)
            s.add(order)
            s.commit()

    @staticmethod
    def _fail(s: Session, order: WorkOrder, reason: str) -> None:
        order.state = OrderState.FAILED.value
        order.error = reason
        order.ended_at = datetime.now(UTC)
        s.add(order)
        s.commit()
