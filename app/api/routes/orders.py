"""Work orders from the MES: queued, listed, cancelled; the dispatcher runs them."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from sqlmodel import Session, col, select

from app.api.deps import ERRORS, Db, DbEngine, Dispatch, Operator, OrderId, Viewer, in_session
from app.api.limits import BUSY, queue_full
from app.api.schemas import WorkOrderCreate, WorkOrderPublic, order_public
from app.db import run_blocking
from app.jobs.queue import QueueFull
from app.services.dispatcher import order_named, queue_order
from app.tables import WorkOrder

router = APIRouter(prefix="/api/v1")


@router.post(
    "/work-orders",
    response_model=WorkOrderPublic,
    status_code=201,
    responses={
        **ERRORS,
        **BUSY,
        200: {"model": WorkOrderPublic, "description": "already queued"},
    },
)
def create_work_order(
    body: WorkOrderCreate, request: Request, db: Db, response: Response, _: Operator
) -> WorkOrderPublic:
    """Queue an order; 429 with Retry-After when `work_order_queue` orders have not ended (the
    same order posted again is still the same job)."""
    limit = request.app.state.settings.work_order_queue
    try:
        order, new = queue_order(db, body.order_id, body.surface, body.cycles, limit)
    except QueueFull as exc:
        raise queue_full(exc) from None
    if not new:
        response.status_code = 200  # the same order posted again is the same job
    return order_public(db, order)


@router.get("/work-orders", response_model=list[WorkOrderPublic], responses=ERRORS)
def list_work_orders(db: Db, dispatcher: Dispatch, _: Viewer) -> list[WorkOrderPublic]:
    rows = db.exec(select(WorkOrder).order_by(col(WorkOrder.id))).all()
    return [order_public(db, o, dispatcher.waiting_for(o.created_at)) for o in rows]


def _order_by_id(db: Session, order_id: str) -> WorkOrderPublic:
    return order_public(db, order_named(db, order_id))


@router.get("/work-orders/{order_id}", response_model=WorkOrderPublic, responses=ERRORS)
def get_work_order(order_id: OrderId, db: Db, dispatcher: Dispatch, _: Viewer) -> WorkOrderPublic:
    o = order_named(db, order_id)
    return order_public(db, o, dispatcher.waiting_for(o.created_at))


@router.post("/work-orders/{order_id}/cancel", response_model=WorkOrderPublic, responses=ERRORS)
async def cancel_work_order(
    order_id: OrderId, engine: DbEngine, dispatcher: Dispatch, _: Operator
) -> WorkOrderPublic:
    await dispatcher.cancel(order_id)
    return await run_blocking(in_session, engine, _order_by_id, order_id)
