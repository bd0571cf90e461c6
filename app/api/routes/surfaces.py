"""Surfaces: the materials a cell polishes, with their labels."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response
from sqlmodel import col, select

from app.api.deps import ERRORS, Db, Engineer, Id, Service, Viewer, get_or_404
from app.api.schemas import SurfaceBase, SurfacePublic, SurfaceUpdate
from app.tables import Run, Surface

router = APIRouter(prefix="/api/v1")


@router.get("/surfaces", response_model=list[SurfacePublic], responses=ERRORS)
def list_surfaces(db: Db, _: Viewer) -> list[SurfacePublic]:
    rows = db.exec(select(Surface).order_by(col(Surface.id))).all()
    return [SurfacePublic.model_validate(r.model_dump()) for r in rows]


@router.post("/surfaces", response_model=SurfacePublic, status_code=201, responses=ERRORS)
def create_surface(body: SurfaceBase, db: Db, _: Engineer) -> SurfacePublic:
    if db.exec(select(Surface).where(Surface.name == body.name)).first() is not None:
        raise HTTPException(409, f"a surface named {body.name!r} exists")
    row = Surface(**body.model_dump())
    db.add(row)
    db.commit()
    db.refresh(row)
    return SurfacePublic.model_validate(row.model_dump())


@router.patch("/surfaces/{surface_id}", response_model=SurfacePublic, responses=ERRORS)
def update_surface(surface_id: Id, body: SurfaceUpdate, db: Db, _: Engineer) -> SurfacePublic:
    row = get_or_404(db, Surface, surface_id, "surface")
    if body.name is not None and body.name != row.name:
        if db.exec(select(Surface).where(Surface.name == body.name)).first() is not None:
            raise HTTPException(409, f"a surface named {body.name!r} exists")
        row.name = body.name
    if body.label is not None:
        row.label = body.label
    db.add(row)
    db.commit()
    db.refresh(row)
    return SurfacePublic.model_validate(row.model_dump())


@router.delete("/surfaces/{surface_id}", status_code=204, responses=ERRORS)
def delete_surface(surface_id: Id, db: Db, svc: Service, _: Engineer) -> Response:
    row = get_or_404(db, Surface, surface_id, "surface")
    used = db.exec(select(Run).where(Run.surface_id == surface_id)).first()
    if used is not None or svc.surface_id == surface_id:
        raise HTTPException(409, f"surface {row.name!r} is in use (runs or the cell's workpiece)")
    db.delete(row)
    db.commit()
    return Response(status_code=204)
