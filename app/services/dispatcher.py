"""Work orders from the MES: a queue of autonomous jobs, each run with its surface's active model.

The dispatcher starts the oldest waiting order whenever the cell is idle and free and Remote (the
MES) has control; while the cell's screen has it, orders wait. It copies the run's outcome into the
order when the run ends. Each look that starts nothing keeps why (`waiting_for`), so an order
queued before that look can say what it waits for. The orders not yet ended are bounded
(`work_order_queue`): one more is refused (`QueueFull`), so an MES cannot bury the cell in work.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from datetime import UTC, datetime
from typing import Any

from sqlmodel import Session, col, func, select

from app.db import run_blocking
from app.jobs.queue import QueueFull
from app.jobs.training import artifact_from_blob
from app.services import CellService, Conflict, NotFound
from app.services.control import Location
from app.services.runs import surface_named
from app.tables import ModelRow, OrderState, Run, RunStatus, Surface, WorkOrder
from controller.modes import Mode

LOCAL_HAS_CONTROL = "Local (the cell's screen) has control"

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
        self._held: tuple[datetime, str] | None = None  # the last look's start and why it waited
        self._moved = False  # the look under way changed an order's state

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

    async def cancel(self, order_id: str) -> None:
        """Cancel an order: a waiting one is aborted at once; a running one's run is stopped and
        the order takes its outcome before this returns. Conflict for an order that has ended."""
        run_id = await run_blocking(_abort_waiting, self.svc.engine, order_id)
        if run_id is not None:
            await self.svc.stop_run(run_id)
            await self.settle()

    async def settle(self) -> None:
        """Copy the outcome of ended runs into their orders now."""
        assert self._lock is not None
        async with self._lock:
            _, ended = await run_blocking(self._settle, self.svc.engine)
            if ended:
                self.svc.announce({"type": "changed", "what": "orders"})

    def waiting_for(self, queued_at: datetime) -> str | None:
        """Why an order queued at `queued_at` has not started, as the dispatcher's last look found
        it; None if that look began before the order was queued, or found nothing in the way."""
        held = self._held
        if held is None:
            return None
        at, reason = held
        queued = queued_at if queued_at.tzinfo else queued_at.replace(tzinfo=UTC)  # stored as UTC
        return reason if at > queued else None

    async def step(self) -> None:
        assert self._lock is not None
        async with self._lock:
            began = datetime.now(UTC)
            self._moved = False
            reason = await self._look()
            before = None if self._held is None else self._held[1]
            self._held = None if reason is None else (began, reason)
            if self._moved or reason != before:  # an order's state, or why they wait
                self.svc.announce({"type": "changed", "what": "orders"})

    async def _look(self) -> str | None:
        """Start the oldest waiting order if the cell may take it; otherwise why not."""
        busy, settled = await run_blocking(self._settle, self.svc.engine)
        self._moved |= settled
        snap = self.svc.link.snapshot
        if busy:
            return "an order is running"
        if self.svc.active_run is not None:
            return "a run is recording"
        if snap is None:
            return "the control loop has not started"
        if snap.mode is not Mode.IDLE:
            return f"the cell is in {snap.mode.name.lower()}"
        if self.svc.owner.locked():
            return "another start is under way"
        if self.svc.control.location is not Location.REMOTE:
            return LOCAL_HAS_CONTROL
        nxt = await run_blocking(self._next, self.svc.engine)
        if nxt is None:
            return None
        if self.svc.control.location is not Location.REMOTE:
            return LOCAL_HAS_CONTROL
        order_pk, surface, model_id, artifact = nxt
        try:
            # Each order is a new part: in simulation, a freshly marked workpiece.
            run = await self.svc.start_autonomous(
                surface, model_id, artifact, order_pk.cycles, fresh=True
            )
        except Conflict:
            return "the cell got busy"  # try again on the next look
        order_id = int(order_pk.id or 0)
        self._moved = True  # running, or aborted while its run started
        if not await run_blocking(self._started, self.svc.engine, order_id, run, model_id):
            # Cancelled while its run was starting: the order stays aborted, the run stops.
            with contextlib.suppress(Conflict):
                await self.svc.stop_run(int(run.id or 0))
        return None

    @staticmethod
    def _settle(engine: Any) -> tuple[bool, bool]:
        """Orders whose run ended take its outcome: (an order is still running, one ended)."""
        with Session(engine) as s:
            running = s.exec(
                select(WorkOrder).where(WorkOrder.state == OrderState.RUNNING.value)
            ).all()
            still = False
            ended = False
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
                ended = True
            s.commit()
            return still, ended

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
                self._moved = True
                return None
            artifact = artifact_from_blob(model.artifact)
            verdict = self.activation(self.svc, artifact)
            if not verdict.allowed:
                self._fail(s, order, f"the model may not drive the robot: {verdict.reason}")
                self._moved = True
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


def order_named(s: Session, order_id: str) -> WorkOrder:
    o = s.exec(select(WorkOrder).where(WorkOrder.order_id == order_id)).first()
    if o is None:
        raise NotFound(f"no work order {order_id!r}")
    return o


def _abort_waiting(engine: Any, order_id: str) -> int | None:
    """Abort a waiting order at once; for a running one, the run to stop."""
    with Session(engine) as s:
        o = order_named(s, order_id)
        if o.state == OrderState.WAITING.value:
            o.state = OrderState.ABORTED.value
            o.ended_at = datetime.now(UTC)
            s.add(o)
            s.commit()
            return None
        if o.state == OrderState.RUNNING.value and o.run_id is not None:
            return o.run_id
        raise Conflict(f"work order {order_id!r} is {o.state}")


# Retry-After when the orders' queue is full: a fixed figure. An order runs for minutes (its
# cycles), and the next place may free when the running one ends or when any is cancelled.
ORDER_RETRY_AFTER_S = 30
_QUEUING = threading.Lock()  # the count and the insert as one step (one server owns a cell's data)


def queue_order(
    s: Session, order_id: str, surface_name: str, cycles: float, limit: int
) -> tuple[WorkOrder, bool]:
    """Queue an order from the MES; (the order, whether it is new). The same order posted again
    is the same job; the same id with other parameters is a conflict. QueueFull when `limit`
    orders have not ended (waiting or running)."""
    surface = surface_named(s, surface_name)
    with _QUEUING:
        existing = s.exec(select(WorkOrder).where(WorkOrder.order_id == order_id)).first()
        if existing is not None:
            if existing.surface_id != surface.id or existing.cycles != cycles:
                raise Conflict(f"work order {order_id!r} exists with other parameters")
            return existing, False
        running, waiting = _open_orders(s)
        if running + waiting >= limit:
            raise QueueFull(
                "work order", running, waiting, "POLISHCELL_WORK_ORDER_QUEUE", ORDER_RETRY_AFTER_S
            )
        order = WorkOrder(
            order_id=order_id,
            surface_id=int(surface.id or 0),
            cycles=cycles,
            state=OrderState.WAITING.value,
        )
        s.add(order)
        s.commit()
    s.refresh(order)
    return order, True


def _open_orders(s: Session) -> tuple[int, int]:
    """(running, waiting): the orders that have not ended."""
    rows = s.exec(
        select(WorkOrder.state, func.count())
        .where(col(WorkOrder.state).in_((OrderState.RUNNING.value, OrderState.WAITING.value)))
        .group_by(col(WorkOrder.state))
    ).all()
    counts = {state: int(n) for state, n in rows}
    return counts.get(OrderState.RUNNING.value, 0), counts.get(OrderState.WAITING.value, 0)
