"""Routes for training runs, models and autonomous runs."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Request, Response
from fastapi import Path as FastPath
from pydantic import BaseModel, ConfigDict, Field
from sqlmodel import Session, col, select

from app.api import (
    ERRORS,
    Db,
    DbEngine,
    DbId,
    Engineer,
    Id,
    Operator,
    RunPublic,
    Service,
    Viewer,
    _run_public,
    _surface_by_name,
    blocking,
    get_or_404,
    in_session,
)
from app.orders import Dispatcher
from app.services import Conflict
from app.tables import (
    ModelRow,
    OrderState,
    Run,
    RunKind,
    RunStatus,
    Surface,
    TrainingRun,
    TrainingStatus,
    WorkOrder,
)
from app.training import TrainingManager, artifact_from_blob
from controller.errors import ControllerError
from models.features import DEFAULT_FEATURES
from models.loop_gain import check_activation

router = APIRouter(prefix="/api/v1")


def get_dispatcher(request: Request) -> Dispatcher:
    d: Dispatcher = request.app.state.dispatcher
    return d


Dispatch = Annotated[Dispatcher, Depends(get_dispatcher)]
OrderId = Annotated[str, FastPath(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.:-]+$")]


class TrainingCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    surfaces: list[str] | None = Field(default=None, max_length=20)
    run_ids: list[DbId] | None = Field(default=None, max_length=200)
    features: Literal["thesis", "nocopy"] = DEFAULT_FEATURES.value
    epochs: int = Field(default=200, ge=1, le=10000)
    learning_rate: float = Field(default=0.05, gt=0.0, le=10.0)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class TrainingPublic(BaseModel):
    id: int
    status: str
    features: str
    settings: dict[str, Any]
    run_ids: list[int]
    progress: dict[str, Any]
    cv: dict[str, Any]
    error: str
    model_id: int | None
    created_at: datetime
    ended_at: datetime | None


class ModelPublic(BaseModel):
    id: int
    features: str
    created_at: datetime
    alpha: float
    beta: float
    lineage: list[str]
    metrics: dict[str, Any]
    active_for: list[str]


class Activate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)


class ActivationPublic(BaseModel):
    model_id: int
    surface: str
    warnings: list[str]


class AutonomousCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    model_id: DbId | None = None
    cycles: float = Field(default=5.0, gt=0.0, le=100.0)


# A named run that ended like this cannot teach the skill: why, for the refusal.
_NOT_TRAINABLE = {
    RunStatus.RECORDING.value: "still recording",
    RunStatus.INTERRUPTED.value: "interrupted (the server stopped while it recorded)",
    RunStatus.FAULTED.value: "faulted (a safety stop ended it)",
}


def _untrainable(runs: list[Run]) -> str:
    """Why some of the named runs may not be trained on, or "" if all may. Stopped runs may: the
    user named them."""
    why: dict[str, list[int]] = {}
    for r in runs:
        if r.kind != RunKind.DEMONSTRATION.value:
            why.setdefault(f"{r.kind}, not a demonstration", []).append(int(r.id or 0))
        elif r.status in _NOT_TRAINABLE:
            why.setdefault(_NOT_TRAINABLE[r.status], []).append(int(r.id or 0))
    return "; ".join(
        f"run{'s' if len(ids) > 1 else ''} {ids} {reason}" for reason, ids in why.items()
    )


def _tr_public(tr: TrainingRun) -> TrainingPublic:
    return TrainingPublic.model_validate(tr.model_dump())


def _model_public(db: Db, m: ModelRow) -> ModelPublic:
    active = db.exec(select(Surface).where(Surface.active_model_id == m.id)).all()
    meta = m.meta or {}
    return ModelPublic(
        id=int(m.id or 0),
        features=m.features,
        created_at=m.created_at,
        alpha=float(meta.get("alpha", 0.0)),
        beta=float(meta.get("beta", 0.0)),
        lineage=list(meta.get("lineage", [])),
        metrics=dict(meta.get("metrics", {})),
        active_for=[s.name for s in active],
    )


def _manager(request: Request) -> TrainingManager:
    mgr: TrainingManager = request.app.state.training
    return mgr


@router.post("/training-runs", response_model=TrainingPublic, status_code=202, responses=ERRORS)
def start_training(body: TrainingCreate, request: Request, db: Db, _: Engineer) -> TrainingPublic:
    # The selection: the runs named, plus every completed demonstration on the surfaces named.
    runs: list[Run | None] = []
    if body.run_ids:
        runs = [db.get(Run, i) for i in body.run_ids]
        missing = [i for i, r in zip(body.run_ids, runs, strict=True) if r is None]
        if missing:
            raise HTTPException(404, f"no runs {missing}")
        refused = _untrainable([r for r in runs if r is not None])
        if refused:
            raise HTTPException(409, "training takes completed demonstrations only: " + refused)
    if body.surfaces:
        ids = [_surface_by_name(db, n).id for n in body.surfaces]
        known = {r.id for r in runs if r is not None}
        runs += [
            r
            for r in db.exec(
                select(Run)
                .where(col(Run.surface_id).in_(ids))
                .where(Run.kind == RunKind.DEMONSTRATION.value)
                .where(Run.status == RunStatus.COMPLETED.value)
                .order_by(col(Run.id))
            ).all()
            if r.id not in known
        ]
    usable = [r for r in runs if r is not None and r.kind == RunKind.DEMONSTRATION.value]
    if len(usable) < 2:
        raise HTTPException(
            409, f"training needs at least 2 completed demonstrations, found {len(usable)}"
        )
    tr = TrainingRun(
        status=TrainingStatus.QUEUED.value,
        features=body.features,
        settings={"epochs": body.epochs, "learning_rate": body.learning_rate, "seed": body.seed},
        run_ids=[int(r.id or 0) for r in usable],
    )
    db.add(tr)
    db.commit()
    db.refresh(tr)
    _manager(request).start(int(tr.id or 0))
    return _tr_public(tr)


@router.get("/training-runs", response_model=list[TrainingPublic], responses=ERRORS)
def list_training(db: Db, _: Viewer) -> list[TrainingPublic]:
    return [_tr_public(t) for t in db.exec(select(TrainingRun).order_by(col(TrainingRun.id))).all()]


@router.get("/training-runs/{tr_id}", response_model=TrainingPublic, responses=ERRORS)
def get_training(tr_id: Id, db: Db, _: Viewer) -> TrainingPublic:
    tr = get_or_404(db, TrainingRun, tr_id, "training run")
    return _tr_public(tr)


@router.post("/training-runs/{tr_id}/cancel", response_model=TrainingPublic, responses=ERRORS)
def cancel_training(tr_id: Id, request: Request, db: Db, _: Engineer) -> TrainingPublic:
    tr = get_or_404(db, TrainingRun, tr_id, "training run")
    if not _manager(request).cancel(tr_id):
        raise HTTPException(409, f"training run {tr_id} is {tr.status}, not running")
    db.refresh(tr)
    return _tr_public(tr)


@router.get("/models", response_model=list[ModelPublic], responses=ERRORS)
def list_models(db: Db, _: Viewer) -> list[ModelPublic]:
    return [
        _model_public(db, m) for m in db.exec(select(ModelRow).order_by(col(ModelRow.id))).all()
    ]


def _get_model(db: Db, model_id: int) -> ModelRow:
    return get_or_404(db, ModelRow, model_id, "model")


@router.get("/models/{model_id}", response_model=ModelPublic, responses=ERRORS)
def get_model(model_id: Id, db: Db, _: Viewer) -> ModelPublic:
    return _model_public(db, _get_model(db, model_id))


@router.get(
    "/models/{model_id}/download",
    responses={**ERRORS, 200: {"content": {"application/octet-stream": {}}}},
)
def download_model(model_id: Id, db: Db, _: Viewer) -> Response:
    m = _get_model(db, model_id)
    return Response(
        content=m.artifact,
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="model-{model_id}.npz"'},
    )


def activation(svc: Any, artifact: Any) -> Any:
    params = svc.loop.controller.admittance.params
    return check_activation(
        alpha=artifact.alpha,
        beta=artifact.beta,
        trained_controller=artifact.controller,
        trained_payload_kg=artifact.payload_flange_kg,
        controller=params.model_dump(mode="json"),
        payload_kg=svc.loop.cell.info.payload_flange_kg,
    )


@router.post("/models/{model_id}/activate", response_model=ActivationPublic, responses=ERRORS)
def activate_model(
    model_id: Id, body: Activate, db: Db, svc: Service, _: Engineer
) -> ActivationPublic:
    m = _get_model(db, model_id)
    surface = _surface_by_name(db, body.surface)
    artifact = artifact_from_blob(m.artifact)
    if artifact.features.value == "nocopy" and surface.name not in artifact.surfaces:
        raise HTTPException(409, f"the model was not trained on {surface.name!r}")
    verdict = activation(svc, artifact)
    if not verdict.allowed:
        raise HTTPException(409, f"activation refused: {verdict.reason}")
    surface.active_model_id = m.id
    db.add(surface)
    db.commit()
    return ActivationPublic(model_id=model_id, surface=surface.name, warnings=verdict.warnings)


def _driving_model(db: Session, svc: Any, body: AutonomousCreate) -> tuple[Surface, int, Any]:
    """The surface, and the model that will drive the robot on it, checked to be allowed."""
    surface = _surface_by_name(db, body.surface)
    model_id = body.model_id if body.model_id is not None else surface.active_model_id
    if model_id is None:
        raise HTTPException(409, f"surface {surface.name!r} has no active model; give model_id")
    m = _get_model(db, model_id)
    artifact = artifact_from_blob(m.artifact)
    verdict = activation(svc, artifact)
    if not verdict.allowed:
        raise HTTPException(409, f"the model may not drive the robot: {verdict.reason}")
    return surface, model_id, artifact


@router.post("/autonomous", response_model=RunPublic, status_code=201, responses=ERRORS)
async def start_autonomous(
    body: AutonomousCreate, engine: DbEngine, svc: Service, _: Operator
) -> RunPublic:
    surface, model_id, artifact = await blocking(in_session, engine, _driving_model, svc, body)
    try:
        run = await svc.start_autonomous(surface, model_id, artifact, body.cycles)
    except (Conflict, ControllerError, ValueError) as exc:
        raise HTTPException(409, str(exc)) from None
    return await blocking(in_session, engine, _run_public, run)


class WorkOrderCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    order_id: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.:/-]+$")
    surface: str = Field(min_length=1, max_length=64)
    cycles: float = Field(default=5.0, gt=0.0, le=100.0)


class WorkOrderPublic(BaseModel):
    order_id: str
    surface: str
    cycles: float
    state: str
    run_id: int | None
    model_id: int | None
    result: dict[str, Any]
    error: str
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None


def _order_public(db: Db, o: WorkOrder) -> WorkOrderPublic:
    surface = db.get(Surface, o.surface_id)
    return WorkOrderPublic(
        order_id=o.order_id,
        surface=surface.name if surface else "",
        cycles=o.cycles,
        state=o.state,
        run_id=o.run_id,
        model_id=o.model_id,
        result=dict(o.result or {}),
        error=o.error,
        created_at=o.created_at,
        started_at=o.started_at,
        ended_at=o.ended_at,
    )


def _get_order(db: Db, order_id: str) -> WorkOrder:
    o = db.exec(select(WorkOrder).where(WorkOrder.order_id == order_id)).first()
    if o is None:
        raise HTTPException(404, f"no work order {order_id!r}")
    return o


@router.post(
    "/work-orders",
    response_model=WorkOrderPublic,
    status_code=201,
    responses={**ERRORS, 200: {"model": WorkOrderPublic, "description": "already queued"}},
)
def create_work_order(
    body: WorkOrderCreate, db: Db, response: Response, _: Operator
) -> WorkOrderPublic:
    surface = _surface_by_name(db, body.surface)
    existing = db.exec(select(WorkOrder).where(WorkOrder.order_id == body.order_id)).first()
    if existing is not None:
        if existing.surface_id != surface.id or existing.cycles != body.cycles:
            raise HTTPException(409, f"work order {body.order_id!r} exists with other parameters")
        response.status_code = 200  # the same order posted again is the same job
        return _order_public(db, existing)
    order = WorkOrder(
        order_id=body.order_id,
        surface_id=int(surface.id or 0),
        cycles=body.cycles,
        state=OrderState.WAITING.value,
    )
    db.add(order)
    db.commit()
    db.refresh(order)
    return _order_public(db, order)


@router.get("/work-orders", response_model=list[WorkOrderPublic], responses=ERRORS)
def list_work_orders(db: Db, _: Viewer) -> list[WorkOrderPublic]:
    rows = db.exec(select(WorkOrder).order_by(col(WorkOrder.id))).all()
    return [_order_public(db, o) for o in rows]


@router.get("/work-orders/{order_id}", response_model=WorkOrderPublic, responses=ERRORS)
def get_work_order(order_id: OrderId, db: Db, _: Viewer) -> WorkOrderPublic:
    return _order_public(db, _get_order(db, order_id))


def _abort_waiting(db: Session, order_id: str) -> int | None:
    """Abort a waiting order at once; for a running one, the run to stop."""
    o = _get_order(db, order_id)
    if o.state == OrderState.WAITING.value:
        o.state = OrderState.ABORTED.value
        o.ended_at = datetime.now(UTC)
        db.add(o)
        db.commit()
        return None
    if o.state == OrderState.RUNNING.value and o.run_id is not None:
        return o.run_id
    raise HTTPException(409, f"work order {order_id!r} is {o.state}")


def _order_by_id(db: Session, order_id: str) -> WorkOrderPublic:
    return _order_public(db, _get_order(db, order_id))


@router.post("/work-orders/{order_id}/cancel", response_model=WorkOrderPublic, responses=ERRORS)
async def cancel_work_order(
    order_id: OrderId, engine: DbEngine, svc: Service, dispatcher: Dispatch, _: Operator
) -> WorkOrderPublic:
    run_id = await blocking(in_session, engine, _abort_waiting, order_id)
    if run_id is not None:
        try:
            await svc.stop_run(run_id)
        except (Conflict, ControllerError) as exc:
            raise HTTPException(409, str(exc)) from None
        await dispatcher.settle()  # the order takes its run's outcome before we answer
    return await blocking(in_session, engine, _order_by_id, order_id)
