"""Control of the cell: who may move the robot, the cell's screen (Local) or the MES (Remote).
The rules live in `app.services.control`."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import ERRORS, Operator, Service, Viewer
from app.api.schemas import ControlChange, ControlPublic
from app.services.control import ControlState, Location

router = APIRouter(prefix="/api/v1")


def _public(state: ControlState) -> ControlPublic:
    return ControlPublic(
        location=state.location.value, changed_at=state.changed_at, changed_by=state.changed_by
    )


@router.get("/control", response_model=ControlPublic, responses=ERRORS)
async def get_control(svc: Service, _: Viewer) -> ControlPublic:
    return _public(svc.control.state)


@router.post("/control", response_model=ControlPublic, responses=ERRORS)
async def set_control(body: ControlChange, svc: Service, role: Operator) -> ControlPublic:
    """Take control for the caller's side or give it to the other; accepted from either side,
    never waits for a run (a run under way goes on, and either side may stop it)."""
    return _public(svc.control.hand_to(Location(body.location), role.name.lower()))
