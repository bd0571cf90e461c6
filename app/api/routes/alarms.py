"""Alarms: one per safety event, newest first, acknowledged by an operator (one or all), shelved
for a limited time with a reason, and cleared by the reset that ends their trip. The rules live in
`app.services.alarms`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import ERRORS, Db, Id, Operator, Viewer
from app.api.schemas import AlarmPublic, AlarmShelve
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


@router.post("/alarms/ack-all", response_model=list[AlarmPublic], responses=ERRORS)
def acknowledge_all(db: Db, who: Operator) -> list[AlarmPublic]:
    """Acknowledge every alarm not acknowledged yet; answers with those acknowledged now."""
    return [AlarmPublic.model_validate(a) for a in alarms.acknowledge_all(db, who.name)]


@router.post("/alarms/{alarm_id}/shelve", response_model=AlarmPublic, responses=ERRORS)
def shelve(alarm_id: Id, body: AlarmShelve, db: Db, who: Operator) -> AlarmPublic:
    """Shelve an active alarm: listed still, not announced, until the time runs out (at most
    8 h) or it is unshelved. The reason and who shelved it are kept. A cleared alarm: 409."""
    return AlarmPublic.model_validate(
        alarms.shelve(db, alarm_id, body.minutes, body.reason, who.name)
    )


@router.post("/alarms/{alarm_id}/unshelve", response_model=AlarmPublic, responses=ERRORS)
def unshelve(alarm_id: Id, db: Db, _: Operator) -> AlarmPublic:
    """Announce a shelved alarm again."""
    return AlarmPublic.model_validate(alarms.unshelve(db, alarm_id))
