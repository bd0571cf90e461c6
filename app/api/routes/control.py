"""Control of the cell: who may move the robot, a screen at the cell (Local) or the MES (Remote).
The rules live in `app.services.control`: Local takes and gives control; Remote asks, and Local
accepts or declines on its screen."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import ERRORS, Operator, Service, Viewer
from app.api.schemas import ControlAnswer, ControlChange, ControlPublic
from app.services.control import ControlState, Location, public

router = APIRouter(prefix="/api/v1")


def _public(state: ControlState) -> ControlPublic:
    return ControlPublic.model_validate(public(state))


@router.get("/control", response_model=ControlPublic, responses=ERRORS)
async def get_control(svc: Service, _: Viewer) -> ControlPublic:
    return _public(svc.control.state)


@router.post("/control", response_model=ControlPublic, responses=ERRORS)
async def set_control(body: ControlChange, svc: Service, who: Operator) -> ControlPublic:
    """Local takes control, or gives it to Remote, at any time (a run under way goes on). Remote
    may give control to Local; it takes control from Local only when no Local session has been
    seen for `local_absent_s` and no run is active (else 409: ask for it)."""
    state = svc.control.hand_to(
        Location(body.location), who.name, who.location, run_active=svc.active_run is not None
    )
    return _public(state)


@router.post("/control/request", response_model=ControlPublic, responses=ERRORS)
async def request_control(svc: Service, who: Operator) -> ControlPublic:
    """Remote asks for control; Local answers on its screen."""
    return _public(svc.control.ask(who.name, who.location))


@router.post("/control/request/answer", response_model=ControlPublic, responses=ERRORS)
async def answer_request(body: ControlAnswer, svc: Service, who: Operator) -> ControlPublic:
    """Local accepts Remote's request (control goes to Remote) or declines it; Remote may
    withdraw its own request by declining."""
    return _public(svc.control.answer(who.name, who.location, body.accept))
