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

from app.db import run_blocking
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
    """Runs in the event loop; its database work runs in the bounded pool."""

    def __init__(self, svc: CellService, activation: Any) -> None:
        self.svc = svc
        self.activation = activation  # (svc, artifact) -> Activation
        self._task: asyncio.Task[None] | None = None
        self._lock: asyncio.Lock | None = None

    def start(self) -> None:
        self._lock = asyncio.Lock()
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

    async def settle(self) -> None:
        """Copy the outcome of ended runs into their orders now."""
        assert self._lock is not None
        async with self._lock:
            await run_blocking(self._settle, self.svc.engine)

    async def step(self) -> None:
        assert self._lock is not None
        async with self._lock:
            busy = await run_blocking(self._settle, self.svc.engine)
            snap = self.svc.loop.snapshot
            if busy or self.svc.active_run is not None or snap is None:
                return
            if snap.mode is not Mode.IDLE or self.svc.owner.locked():
                return
            nxt = await run_blocking(self._next, self.svc.engine)
            if nxt is None:
                return
            order_pk, surface, model_id, artifact = nxt
            try:
                # Each order is a new part: in simulation, a freshly marked workpiece.
                run = await self.svc.start_autonomous(
                    surface, model_id, artifact, order_pk.cycles, fresh=True
                )
            except Conflict:
                return  # the cell got busy meanwhile: try again later
            order_id = int(order_pk.id or 0)
            if not await run_blocking(self._started, self.svc.engine, order_id, run, model_id):
                # Cancelled while its run was starting: the order stays aborted, the run stops.
                with contextlib.suppress(Conflict):
                    await self.svc.stop_run(int(run.id or 0))

    @staticmethod
    def _settle(engine: Any) -> bool:
        """Orders whose run ended take its outcome; True while an order is still running."""
        with Session(engine) as s:
            running = s.exec(
                select(WorkOrder).where(WorkOrder.state == OrderState.RUNNING.value)
            ).all()
            still = False
            for order in running:
                run = s.get(Run, order.run_id) if order.run_id else None
                if run is None or run.status == RunStatus.RECORDING.value:
                    still = True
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
            return still

    def _next(self, engine: Any) -> tuple[WorkOrder, Surface, int, Any] | None:
        """The oldest waiting order that may run, with its surface and model; orders that cannot
        run fail with the reason."""
        with Session(engine) as s:
            order = s.exec(
                select(WorkOrder)
                .where(WorkOrder.state == OrderState.WAITING.value)
                .order_by(col(WorkOrder.id))
            ).first()
            if order is None:
                return None
            surface = s.get(Surface, order.surface_id)
            model = (
                s.get(ModelRow, surface.active_model_id)
                if surface and surface.active_model_id
                else None
            )
            if surface is None or model is None:
                self._fail(s, order, "the surface has no active model")
                return None
            artifact = artifact_from_blob(model.artifact)
            verdict = self.activation(self.svc, artifact)
            if not verdict.allowed:
                self._fail(s, order, f"the model may not drive the robot: {verdict.reason}")
                return None
            s.expunge(order)
            s.expunge(surface)
            return order, surface, int(model.id or 0), artifact

    @staticmethod
    def _started(engine: Any, order_pk: int, run: Run, model_id: int) -> bool:
        with Session(engine) as s:
            order = s.get(WorkOrder, order_pk)
            if order is None or order.state != OrderState.WAITING.value:
                return False
            order.state = OrderState.RUNNING.value
            order.run_id = run.id
            order.model_id = model_id
            order.started_at = datetime.now(UTC)
            s.add(order)
            s.commit()
            return True

    @staticmethod
    def _fail(s: Session, order: WorkOrder, reason: str) -> None:
        order.state = OrderState.FAILED.value
        order.error = reason
        order.ended_at = datetime.now(UTC)
        s.add(order)
        s.commit()
