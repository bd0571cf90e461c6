"""Learning the skill: training runs, the models they make, activating a model for a surface, and
autonomous runs driven by one. The rules live in `app.services.learning`."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi import Path as FastPath
from sqlmodel import Session, col, select

from app.api.deps import (
    ERRORS,
    Db,
    DbEngine,
    Engineer,
    Id,
    OperatorInControl,
    Service,
    Training,
    Viewer,
    get_or_404,
    in_session,
)
from app.api.limits import BUSY, queue_full
from app.api.schemas import (
    Activate,
    ActivationPublic,
    ActivationRecord,
    AutonomousCreate,
    DeactivationPublic,
    FeatureSetPublic,
    ModelPublic,
    RunPublic,
    TrainingCreate,
    TrainingPredictions,
    TrainingPublic,
    baselines_public,
    model_public,
    run_public,
    training_public,
)
from app.db import run_blocking
from app.jobs.queue import QueueFull
from app.services import CellService, learning
from app.services.identity import Principal
from app.services.names import SURFACE_PATTERN
from app.tables import ModelRow, TrainingRun

router = APIRouter(prefix="/api/v1")


@router.post(
    "/training-runs",
    response_model=TrainingPublic,
    status_code=202,
    responses={**ERRORS, **BUSY},
)
def start_training(
    body: TrainingCreate, request: Request, db: Db, training: Training, _: Engineer
) -> TrainingPublic:
    """Train now, or wait in the queue behind the run that trains (status "queued"); 429 with
    Retry-After when the queue is full."""
    runs = learning.training_runs(db, body.run_ids, body.surfaces)
    settings = {"epochs": body.epochs, "learning_rate": body.learning_rate, "seed": body.seed}

    def record() -> int:
        return int(learning.new_training_run(db, runs, body.features, settings).id or 0)

    try:
        tr_id = training.start(request.app.state.settings.training_queue, record)
    except QueueFull as exc:
        raise queue_full(exc) from None
    db.expire_all()  # the row as the manager left it: "running" if it started at once
    tr = learning.training_run(db, tr_id)
    return training_public(tr, learning.training_warnings(db, tr.run_ids))


@router.get("/feature-sets", response_model=list[FeatureSetPublic], responses=ERRORS)
def list_feature_sets(_: Viewer) -> list[FeatureSetPublic]:
    """The feature sets a model can learn from, the default first, and what each one's model
    meets at activation (said before anyone spends a training on it)."""
    return [FeatureSetPublic.model_validate(f) for f in learning.feature_sets()]


@router.get("/training-runs", response_model=list[TrainingPublic], responses=ERRORS)
def list_training(db: Db, _: Viewer) -> list[TrainingPublic]:
    return [training_public(t) for t in learning.training_list(db)]


@router.get("/training-runs/{tr_id}", response_model=TrainingPublic, responses=ERRORS)
def get_training(tr_id: Id, db: Db, _: Viewer) -> TrainingPublic:
    tr = learning.training_run(db, tr_id)
    return training_public(tr, learning.training_warnings(db, tr.run_ids))


@router.get(
    "/training-runs/{tr_id}/predictions", response_model=TrainingPredictions, responses=ERRORS
)
def get_predictions(tr_id: Id, db: Db, _: Viewer) -> TrainingPredictions:
    """Predicted against measured F_h,n of each held-out trial; 404 until the run has them."""
    return TrainingPredictions(training_run_id=tr_id, **learning.predictions(db, tr_id))


@router.post("/training-runs/{tr_id}/cancel", response_model=TrainingPublic, responses=ERRORS)
def cancel_training(tr_id: Id, db: Db, training: Training, _: Engineer) -> TrainingPublic:
    tr = get_or_404(db, TrainingRun, tr_id, "training run")
    if not training.cancel(tr_id):
        raise HTTPException(409, f"training run {tr_id} is {tr.status}, not running")
    db.refresh(tr)
    return training_public(tr)


def _model(db: Session, svc: CellService, m: ModelRow, sources: dict) -> ModelPublic:
    return model_public(db, m, learning.model_facts(svc, m, sources.get(m.id)))


@router.get("/models", response_model=list[ModelPublic], responses=ERRORS)
def list_models(db: Db, svc: Service, _: Viewer) -> list[ModelPublic]:
    """Every model, with where it came from and its loop-gain verdict under the current
    admittance."""
    rows = db.exec(select(ModelRow).order_by(col(ModelRow.id))).all()
    sources = learning.model_sources(db)
    return [_model(db, svc, m, sources) for m in rows]


@router.get("/models/{model_id}", response_model=ModelPublic, responses=ERRORS)
def get_model(model_id: Id, db: Db, svc: Service, _: Viewer) -> ModelPublic:
    return _model(db, svc, learning.model_row(db, model_id), learning.model_sources(db))


@router.get(
    "/models/{model_id}/download",
    responses={**ERRORS, 200: {"content": {"application/octet-stream": {}}}},
)
def download_model(model_id: Id, db: Db, _: Viewer) -> Response:
    m = learning.model_row(db, model_id)
    return Response(
        content=m.artifact,
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="model-{model_id}.npz"'},
    )


def _by(who: Principal) -> str:
    """Who is calling, for the activation history: the person's or system's name and role."""
    return f"{who.name} ({who.role.name.lower()})"


def _activation(r: learning.ActivationResult) -> ActivationPublic:
    return ActivationPublic.model_validate(
        {**r._asdict(), "baselines": baselines_public(r.baselines)}
    )


@router.post("/models/{model_id}/activate", response_model=ActivationPublic, responses=ERRORS)
def activate_model(
    model_id: Id, body: Activate, db: Db, svc: Service, who: Engineer
) -> ActivationPublic:
    """Make the model the surface's active one if its loop gains allow it now (409 with the
    reason if not); recorded in the surface's activation history."""
    by = _by(who)
    reason = None if body.override_reason is None else body.override_reason.strip()
    return _activation(learning.activate(db, svc, model_id, body.surface, by, reason))


# A surface's name in a path: the alphabet surfaces are named by ("." and ".." are none).
SurfaceName = Annotated[str, FastPath(min_length=1, max_length=64, pattern=SURFACE_PATTERN)]


@router.post("/surfaces/{name}/deactivate", response_model=DeactivationPublic, responses=ERRORS)
def deactivate_surface(name: SurfaceName, db: Db, who: Engineer) -> DeactivationPublic:
    """The surface has no active model any more (409 if it had none)."""
    surface, previous = learning.deactivate(db, name, _by(who))
    return DeactivationPublic(surface=surface, previous_model_id=previous)


@router.post("/surfaces/{name}/rollback", response_model=ActivationPublic, responses=ERRORS)
def rollback_surface(name: SurfaceName, db: Db, svc: Service, who: Engineer) -> ActivationPublic:
    """Re-activate the model active on the surface before the current one, through the same
    loop-gain check; 409 when there is none, or when it may not drive the robot now."""
    return _activation(learning.rollback(db, svc, name, _by(who)))


@router.get("/surfaces/{name}/activations", response_model=list[ActivationRecord], responses=ERRORS)
def surface_activations(name: SurfaceName, db: Db, _: Viewer) -> list[ActivationRecord]:
    """Who activated, deactivated or rolled back the surface's model, and when; newest first."""
    return [
        ActivationRecord.model_validate(a, from_attributes=True)
        for a in learning.activations(db, name)
    ]


@router.post("/autonomous", response_model=RunPublic, status_code=201, responses=ERRORS)
async def start_autonomous(
    body: AutonomousCreate, engine: DbEngine, svc: Service, _: OperatorInControl
) -> RunPublic:
    surface, model_id, artifact = await run_blocking(
        in_session, engine, learning.driving_model, svc, body.surface, body.model_id
    )
    try:
        run = await svc.start_autonomous(surface, model_id, artifact, body.cycles)
    except ValueError as exc:  # the model's plan does not fit this cell
        raise HTTPException(409, str(exc)) from None
    return await run_blocking(in_session, engine, run_public, run)
