"""Fault injection in the simulated cell, for engineers: what `/api/v1/sim/faults` and the reset's
answer use. The faults, what each does to the cell and the controller's reaction to each are
specified in sim/faults.py (its table). Every command goes through the loop's queue; what is
injected is asked of the cell process between its ticks."""

from __future__ import annotations

import asyncio
from typing import Any

from app.services.cell import CellService, await_ticket
from app.services.errors import Conflict
from controller.commands import Ticket
from sim.commands import SimClearFaults, SimInjectFault, SimTickError
from sim.faults import ActiveFault, ControlError, Fault, describe


def _faults(svc: CellService) -> None:
    info = svc.link.info
    if not info.simulated:
        raise Conflict(f"fault injection needs the simulated cell; this cell is {info.backend}")


async def injected(svc: CellService) -> list[dict[str, Any]]:
    """The faults injected now, as answer fields (none on a cell without fault injection)."""
    if not svc.link.info.simulated or svc.link.lost is not None:
        return []
    active, pending = await asyncio.wrap_future(svc.link.query("faults"))
    return _listed(active, pending)


def _listed(active: Any, pending: Any) -> list[dict[str, Any]]:
    out = [fields(f) for f in active]
    if pending is not None:
        out.append(
            {
                "id": 0,
                "fault": "control_error",
                "description": f"control error ({pending[0]})",
                "spec": {"fault": "control_error"},
                "injected_t_s": None,
                "start_t_s": pending[1],
                "until_t_s": None,
                "on": False,
                "onset_t_s": None,
                "note": "the first tick from start_t_s raises",
            }
        )
    return out


def fields(f: ActiveFault) -> dict[str, Any]:
    return {
        "id": f.id,
        "fault": f.spec.fault,
        "description": describe(f.spec),
        "spec": f.spec.model_dump(mode="json"),
        "injected_t_s": f.injected_t_s,
        "start_t_s": f.start_t_s,
        "until_t_s": f.until_t_s,
        "on": f.on,
        "onset_t_s": f.onset_t_s,
        "note": f.note,
    }


Done = tuple[str, list[dict[str, Any]]]  # what was done, in words; the faults injected after it


async def _after(svc: CellService, ticket: Ticket) -> list[dict[str, Any]]:
    """The faults as the tick that took the command left them."""
    extra = ticket.extra or {}
    if "faults" in extra:
        return _listed(*extra["faults"])
    return await injected(svc)


async def inject(svc: CellService, spec: Fault) -> Done:
    """Switch a fault on; what was done, in words, and the faults then. A control error goes to
    the loop itself."""
    _faults(svc)
    when = f" in {spec.after_s:g} s" if spec.after_s > 0 else ""
    if isinstance(spec, ControlError):
        ticket = svc.submit(SimTickError(after_s=spec.after_s))
        await await_ticket(ticket)
        text = f"injected: a control error: the {'first' if when else 'next'} tick{when} raises"
        return text, await _after(svc, ticket)
    ticket = svc.submit(SimInjectFault(spec))
    fault: ActiveFault = await await_ticket(ticket)
    duration = getattr(spec, "duration_s", None)
    lasting = f" for {duration:g} s" if duration is not None else ""
    start = when or " from now"
    text = f"injected: {describe(fault.spec)}{start}{lasting} (fault {fault.id})"
    return text, await _after(svc, ticket)


async def clear(svc: CellService) -> Done:
    """Switch every injected fault off; what was done, in words, and the faults then."""
    _faults(svc)
    ticket = svc.submit(SimClearFaults())
    gone: tuple[ActiveFault, ...] = await await_ticket(ticket)
    if not gone:
        return "cleared: no fault was injected", await _after(svc, ticket)
    text = f"cleared {len(gone)} fault(s): " + "; ".join(describe(f.spec) for f in gone)
    return text, await _after(svc, ticket)


def check(svc: CellService) -> None:
    """Conflict, with the reason, on a cell without fault injection."""
    _faults(svc)
