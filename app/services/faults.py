"""Fault injection in the simulated cell, for engineers: what `/api/v1/sim/faults` and the reset's
answer use. The faults, what each does to the cell and the controller's reaction to each are
specified in sim/faults.py (its table). Every command goes through the loop's queue; reading what is
injected never waits for the loop (the cell replaces its tuple of faults whole)."""

from __future__ import annotations

from typing import Any

from app.services.cell import CellService, await_ticket
from app.services.errors import Conflict
from sim.commands import SimClearFaults, SimFaults, SimInjectFault, SimTickError
from sim.faults import ActiveFault, ControlError, Fault, describe


def _faults(svc: CellService) -> SimFaults:
    cell = svc.loop.cell
    if not (cell.info.simulated and isinstance(cell, SimFaults)):
        raise Conflict(
            f"fault injection needs the simulated cell; this cell is {cell.info.backend}"
        )
    return cell


def injected(svc: CellService) -> list[dict[str, Any]]:
    """The faults injected now, as answer fields (none on a cell without fault injection)."""
    cell = svc.loop.cell
    if not (cell.info.simulated and isinstance(cell, SimFaults)):
        return []
    out = [fields(f) for f in cell.active_faults]
    pending = cell.injected_tick_error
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


async def inject(svc: CellService, spec: Fault) -> str:
    """Switch a fault on; what was done, in words. A control error goes to the loop itself."""
    _faults(svc)
    when = f" in {spec.after_s:g} s" if spec.after_s > 0 else ""
    if isinstance(spec, ControlError):
        await await_ticket(svc.submit(SimTickError(after_s=spec.after_s)))
        return f"injected: a control error: the {'first' if when else 'next'} tick{when} raises"
    fault: ActiveFault = await await_ticket(svc.submit(SimInjectFault(spec)))
    duration = getattr(spec, "duration_s", None)
    lasting = f" for {duration:g} s" if duration is not None else ""
    start = when or " from now"
    return f"injected: {describe(fault.spec)}{start}{lasting} (fault {fault.id})"


async def clear(svc: CellService) -> str:
    """Switch every injected fault off; what was done, in words."""
    _faults(svc)
    gone: tuple[ActiveFault, ...] = await await_ticket(svc.submit(SimClearFaults()))
    if not gone:
        return "cleared: no fault was injected"
    return f"cleared {len(gone)} fault(s): " + "; ".join(describe(f.spec) for f in gone)


def check(svc: CellService) -> None:
    """Conflict, with the reason, on a cell without fault injection."""
    _faults(svc)
