"""The rules of learning: which runs may train a model, and whether a model may drive the robot.

Blocking (database, model files): call from a worker thread. Errors are the services' own
(`NotFound`, `Conflict`); the API turns them into 404 and 409.
"""

from __future__ import annotations

from typing import Any, cast

from sqlalchemy.orm import QueryableAttribute, defer
from sqlmodel import Session, col, select

from app.jobs.training import CV_MIN_TRIALS, artifact_from_blob, initial_progress
from app.services.cell import CellService
from app.services.errors import Conflict, NotFound
from app.services.runs import surface_named
from app.tables import ModelRow, Run, RunKind, RunStatus, Surface, TrainingRun, TrainingStatus
from models.features import FeatureSet
from models.loop_gain import Activation, check_activation

MIN_DEMONSTRATIONS = 2

# A named run that ended like this cannot teach the skill: why, for the refusal.
_NOT_TRAINABLE = {
    RunStatus.RECORDING.value: "still recording",
    RunStatus.INTERRUPTED.value: "interrupted (the server stopped while it recorded)",
    RunStatus.FAULTED.value: "faulted (a safety stop ended it)",
}


def untrainable(runs: list[Run]) -> str:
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


def training_runs(db: Session, run_ids: list[int] | None, surfaces: list[str] | None) -> list[Run]:
    """The selection: the runs named (each a demonstration that completed, or was stopped), plus
    every completed demonstration on the surfaces named."""
    runs: list[Run] = []
    if run_ids:
        got = [db.get(Run, i) for i in run_ids]
        missing = [i for i, r in zip(run_ids, got, strict=True) if r is None]
        if missing:
            raise NotFound(f"no runs {missing}")
        runs = [r for r in got if r is not None]
        refused = untrainable(runs)
        if refused:
            raise Conflict("training takes completed demonstrations only: " + refused)
    if surfaces:
        ids = [surface_named(db, n).id for n in surfaces]
        known = {r.id for r in runs}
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
    if len(runs) < MIN_DEMONSTRATIONS:
        raise Conflict(
            f"training needs at least {MIN_DEMONSTRATIONS} completed demonstrations, "
            f"found {len(runs)}"
        )
    return runs


def new_training_run(db: Session, runs: list[Run], features: str, settings: dict) -> TrainingRun:
    tr = TrainingRun(
        status=TrainingStatus.QUEUED.value,
        features=features,
        settings=settings,
        run_ids=[int(r.id or 0) for r in runs],
        progress=initial_progress(len(runs), int(settings["epochs"])),
    )
    db.add(tr)
    db.commit()
    db.refresh(tr)
    return tr


_PREDICTIONS = cast("QueryableAttribute[Any]", TrainingRun.predictions)


def training_run(db: Session, tr_id: int, predictions: bool = False) -> TrainingRun:
    """A training run; its predictions (large) are loaded only if asked for."""
    q = select(TrainingRun).where(TrainingRun.id == tr_id)
    if not predictions:
        q = q.options(defer(_PREDICTIONS))
    tr = db.exec(q).first()
    if tr is None:
        raise NotFound(f"no training run {tr_id}")
    return tr


def training_list(db: Session) -> list[TrainingRun]:
    q = select(TrainingRun).options(defer(_PREDICTIONS))
    return list(db.exec(q.order_by(col(TrainingRun.id))).all())


def predictions(db: Session, tr_id: int) -> dict[str, Any]:
    """Predicted against measured F_h,n of each held-out trial; NotFound, saying why, until the
    training run has them."""
    tr = training_run(db, tr_id, predictions=True)
    if tr.predictions:
        return tr.predictions
    if tr.status in (TrainingStatus.QUEUED.value, TrainingStatus.RUNNING.value):
        raise NotFound(
            f"training run {tr_id} is {tr.status}: its predictions come when it completes"
        )
    if tr.status == TrainingStatus.COMPLETED.value and len(tr.run_ids) < CV_MIN_TRIALS:
        raise NotFound(
            f"training run {tr_id} has no predictions: it had {len(tr.run_ids)} runs, and "
            f"cross-validation holds one out of at least {CV_MIN_TRIALS}"
        )
    raise NotFound(f"training run {tr_id} has no predictions ({tr.status})")


def activation(svc: CellService, artifact: Any) -> Activation:
    """May this model drive the robot with the controller and the tool the cell has now?"""
    params = svc.loop.controller.admittance.params
    return check_activation(
        alpha=artifact.alpha,
        beta=artifact.beta,
        trained_controller=artifact.controller,
        trained_payload_kg=artifact.payload_flange_kg,
        controller=params.model_dump(mode="json"),
        payload_kg=svc.loop.cell.info.payload_flange_kg,
    )


def model_row(db: Session, model_id: int) -> ModelRow:
    m = db.get(ModelRow, model_id)
    if m is None:
        raise NotFound(f"no model {model_id}")
    return m


def activate(db: Session, svc: CellService, model_id: int, surface_name: str) -> list[str]:
    """Make the model the surface's active one, if it may drive the robot there; the warnings."""
    m = model_row(db, model_id)
    surface = surface_named(db, surface_name)
    artifact = artifact_from_blob(m.artifact)
    if artifact.features is FeatureSet.NOCOPY and surface.name not in artifact.surfaces:
        raise Conflict(f"the model was not trained on {surface.name!r}")
    verdict = activation(svc, artifact)
    if not verdict.allowed:
        raise Conflict(f"activation refused: {verdict.reason}")
    surface.active_model_id = m.id
    db.add(surface)
    db.commit()
    return list(verdict.warnings)


def driving_model(
    db: Session, svc: CellService, surface_name: str, model_id: int | None
) -> tuple[Surface, int, Any]:
    """The surface, and the model that will drive the robot on it (the surface's active one
    unless named), checked to be allowed now."""
    surface = surface_named(db, surface_name)
    if model_id is None:
        model_id = surface.active_model_id
    if model_id is None:
        raise Conflict(f"surface {surface.name!r} has no active model; give model_id")
    artifact = artifact_from_blob(model_row(db, model_id).artifact)
    verdict = activation(svc, artifact)
    if not verdict.allowed:
        raise Conflict(f"the model may not drive the robot: {verdict.reason}")
    return surface, model_id, artifact
