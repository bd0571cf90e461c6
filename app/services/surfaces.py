"""Surfaces: names are unique, a surface in use (by runs, work orders or as the cell's workpiece)
stays, and the cell's state shows a renamed workpiece by its new name. Blocking: call from a worker
thread."""

from __future__ import annotations

from typing import Any

from sqlmodel import Session, select

from app.services.cell import CellService
from app.services.errors import Conflict, NotFound
from app.tables import ModelActivation, Run, Surface, WorkOrder


def _get(s: Session, surface_id: int) -> Surface:
    row = s.get(Surface, surface_id)
    if row is None:
        raise NotFound(f"no surface {surface_id}")
    return row


def _name_free(s: Session, name: str) -> None:
    if s.exec(select(Surface).where(Surface.name == name)).first() is not None:
        raise Conflict(f"a surface named {name!r} exists")


def create(s: Session, fields: dict[str, Any]) -> Surface:
    _name_free(s, fields["name"])
    row = Surface(**fields)
    s.add(row)
    s.commit()
    s.refresh(row)
    return row


def update(
    s: Session, svc: CellService, surface_id: int, name: str | None, label: str | None
) -> Surface:
    row = _get(s, surface_id)
    if name is not None and name != row.name:
        _name_free(s, name)
        row.name = name
    if label is not None:
        row.label = label
    s.add(row)
    s.commit()
    s.refresh(row)
    svc.surface_changed(row)
    return row


def delete(s: Session, svc: CellService, surface_id: int) -> None:
    row = _get(s, surface_id)
    # Everything that refers to a surface keeps it: a delete would orphan those records.
    uses = [
        what
        for what, used in (
            ("runs", s.exec(select(Run.id).where(Run.surface_id == surface_id)).first()),
            (
                "work orders",
                s.exec(select(WorkOrder.id).where(WorkOrder.surface_id == surface_id)).first(),
            ),
            ("the cell's workpiece", surface_id if svc.surface_id == surface_id else None),
        )
        if used is not None
    ]
    if uses:
        raise Conflict(f"surface {row.name!r} is in use ({', '.join(uses)})")
    for a in s.exec(select(ModelActivation).where(ModelActivation.surface_id == surface_id)):
        s.delete(a)  # its activation history goes with it
    s.delete(row)
    s.commit()
