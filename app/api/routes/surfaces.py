"""Surfaces: the materials a cell polishes, with their labels."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlmodel import col, select

from app.api.deps import ERRORS, Db, Engineer, Id, Service, Viewer
from app.api.schemas import SurfaceBase, SurfacePublic, SurfaceUpdate
from app.services import surfaces
from app.tables import Surface

router = APIRouter(prefix="/api/v1")


@router.get("/surfaces", response_model=list[SurfacePublic], responses=ERRORS)
def list_surfaces(db: Db, _: Viewer) -> list[SurfacePublic]:
    rows = db.exec(select(Surface).order_by(col(Surface.id))).all()
    return [SurfacePublic.model_validate(r.model_dump()) for r in rows]


@router.post("/surfaces", response_model=SurfacePublic, status_code=201, responses=ERRORS)
def create_surface(body: SurfaceBase, db: Db, _: Engineer) -> SurfacePublic:
    row = surfaces.create(db, body.model_dump())
    return SurfacePublic.model_validate(row.model_dump())


@router.patch("/surfaces/{surface_id}", response_model=SurfacePublic, responses=ERRORS)
def update_surface(
    surface_id: Id, body: SurfaceUpdate, db: Db, svc: Service, _: Engineer
) -> SurfacePublic:
    row = surfaces.update(db, svc, surface_id, body.name, body.label)
    return SurfacePublic.model_validate(row.model_dump())


@router.delete("/surfaces/{surface_id}", status_code=204, responses=ERRORS)
def delete_surface(surface_id: Id, db: Db, svc: Service, _: Engineer) -> Response:
    surfaces.delete(db, svc, surface_id)
    return Response(status_code=204)
