"""Alarms: one per safety event, newest first, acknowledged by an operator and cleared by the
reset that ends their trip. The rules live in `app.services.alarms`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import ERRORS, Db, Id, Operator, Viewer
from app.api.schemas import AlarmPublic
from app.services import alarms

router = APIRouter(prefix="/api/v1")


@router.get("/alarms", response_model=list[AlarmPublic], responses=ERRORS)
def list_alarms(
    db: Db,
    _: Viewer,
    active: Annotated[bool | None, Query(description="true: active only; false: cleared")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> list[AlarmPublic]:
    return [AlarmPublic.model_validate(a) for a in alarms.list_alarms(db, active, limit)]


@router.post("/alarms/{alarm_id}/ack", response_model=AlarmPublic, responses=ERRORS)
def acknowledge(alarm_id: Id, db: Db, who: Operator) -> AlarmPublic:
    """Acknowledge an alarm, from either side; again changes nothing."""
    return AlarmPublic.model_validate(alarms.acknowledge(db, alarm_id, who.name))
