"""Fault injection in the simulated cell: what is injected (any role that sees the cell), and
switching faults on and off (engineers). 409 on a cell that is not the simulation. The faults and
the reaction to each are in sim/faults.py."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import ERRORS, EngineerInControl, OperatorInControl, Service, Viewer
from app.api.schemas import FaultPublic, FaultsPublic
from app.services import faults
from sim.faults import FaultRequest, NoFault

router = APIRouter(prefix="/api/v1")


async def _answer(svc: Service, done: faults.Done) -> FaultsPublic:
    detail, injected = done
    snap = svc.link.snapshot
    return FaultsPublic(
        detail=detail,
        t_s=None if snap is None else snap.t_s,
        faults=[FaultPublic.model_validate(f) for f in injected],
    )


@router.get("/sim/faults", response_model=FaultsPublic, responses=ERRORS)
async def list_faults(svc: Service, _: Viewer) -> FaultsPublic:
    faults.check(svc)
    return await _answer(svc, ("faults injected now", await faults.injected(svc)))


@router.post("/sim/faults", response_model=FaultsPublic, responses=ERRORS)
async def inject_fault(body: FaultRequest, svc: Service, _: EngineerInControl) -> FaultsPublic:
    """Switch a fault on (`{"fault": "none"}` switches every fault off); the engineer's side
    must hold control, as for motion."""
    if isinstance(body, NoFault):
        return await _answer(svc, await faults.clear(svc))
    return await _answer(svc, await faults.inject(svc, body))


@router.delete("/sim/faults", response_model=FaultsPublic, responses=ERRORS)
async def clear_faults(svc: Service, _: OperatorInControl) -> FaultsPublic:
    """Switch every injected fault off: the side that holds control may, an operator too."""
    return await _answer(svc, await faults.clear(svc))
