"""The rules of learning: which runs may train a model, and whether a model may drive the robot.

Blocking (database, model files): call from a worker thread. Errors are the services' own
(`NotFound`, `Conflict`); the API turns them into 404 and 409.
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal, NamedTuple, cast

from sqlalchemy.orm import QueryableAttribute, defer
from sqlmodel import Session, col, select

from app.jobs.training import CV_MIN_TRIALS, artifact_from_blob, initial_progress
from app.services.cell import CellService
from app.services.errors import Conflict, NotFound
from app.services.runs import (
    CLEAN_BOARD_SHARE,
    clean_board_warning,
    ink_left_at_start,
    surface_named,
)
from app.tables import (
    ActivationAction,
    ModelActivation,
    ModelRow,
    Run,
    RunKind,
    RunStatus,
    Surface,
    TrainingRun,
    TrainingStatus,
)
from models.features import DEFAULT_FEATURES, FeatureSet
from models.loop_gain import ALPHA_REFUSE, ALPHA_WARN, Activation, check_activation, feeds_back

MIN_DEMONSTRATIONS = 2
# A demonstration shorter than this (cell time) holds too little of the skill to learn from: a
# fraction of one cycle, or a run ended at its start.
MIN_DEMONSTRATION_S = 2.0

# A named run that ended like this cannot teach the skill: why, for the refusal.
_NOT_TRAINABLE = {
    RunStatus.RECORDING.value: "still recording",
    RunStatus.INTERRUPTED.value: "interrupted (the server stopped while it recorded)",
    RunStatus.FAULTED.value: "faulted (a safety stop ended it)",
}


def too_short(r: Run) -> bool:
    return r.n_samples < MIN_DEMONSTRATION_S * r.sample_rate_hz


def training_warnings(db: Session, run_ids: list[int]) -> list[str]:
    """What to know about the runs a training took: those on a nearly clean board."""
    if not run_ids:
        return []
    runs = db.exec(select(Run).where(col(Run.id).in_(run_ids)).order_by(col(Run.id))).all()
    clean = [int(r.id or 0) for r in runs if clean_board_warning(ink_left_at_start(r))]
    if not clean:
        return []
    return [
        f"run{'s' if len(clean) > 1 else ''} {', '.join(map(str, clean))} started with less than "
        f"{CLEAN_BOARD_SHARE:.0%} of the ink left (a nearly clean board)"
    ]


def untrainable(runs: list[Run]) -> str:
    """Why some of the named runs may not be trained on, or "" if all may. Stopped runs may: the
    user named them."""
    why: dict[str, list[int]] = {}
    for r in runs:
        if r.kind != RunKind.DEMONSTRATION.value:
            why.setdefault(f"{r.kind}, not a demonstration", []).append(int(r.id or 0))
        elif r.status in _NOT_TRAINABLE:
            why.setdefault(_NOT_TRAINABLE[r.status], []).append(int(r.id or 0))
        elif too_short(r):
            why.setdefault(f"shorter than {MIN_DEMONSTRATION_S:g} s", []).append(int(r.id or 0))
    return "; ".join(
        f"run{'s' if len(ids) > 1 else ''} {ids} {reason}" for reason, ids in why.items()
    )


def training_runs(db: Session, run_ids: list[int] | None, surfaces: list[str] | None) -> list[Run]:
    """The selection: the runs named (each a demonstration that completed, or was stopped, and
    lasted `MIN_DEMONSTRATION_S` at least), plus every completed demonstration that long on the
    surfaces named."""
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
            if r.id not in known and not too_short(r)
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


def _verdict(
    svc: CellService, alpha: float, beta: float, controller: dict, payload_kg: float
) -> Activation:
    params = svc.link.admittance
    return check_activation(
        alpha=alpha,
        beta=beta,
        trained_controller=controller,
        trained_payload_kg=payload_kg,
        controller=params.model_dump(mode="json"),
        payload_kg=svc.link.info.payload_flange_kg,
    )


def activation(svc: CellService, artifact: Any) -> Activation:
    """May this model drive the robot with the controller and the tool the cell has now?"""
    return _verdict(
        svc, artifact.alpha, artifact.beta, artifact.controller, artifact.payload_flange_kg
    )


Decision = Literal["accepted", "warned", "refused"]


class LoopGain(NamedTuple):
    decision: Decision
    reason: str


def loop_gain(verdict: Activation, fed_back: bool, alpha: float, beta: float) -> LoopGain:
    """The verdict in the page's words: refused (why), warned (the warnings), accepted."""
    if not verdict.allowed:
        return LoopGain("refused", verdict.reason)
    if verdict.warnings:
        return LoopGain("warned", "; ".join(verdict.warnings))
    if not fed_back:
        return LoopGain("accepted", "no fed-back inputs: nothing the closed loop could amplify")
    return LoopGain(
        "accepted",
        f"α = {alpha:.2f} ≤ {ALPHA_WARN} and β = {beta:.1f} N·s/m below its limit under the "
        "current admittance",
    )


# The baselines a model must beat on a surface, in the page's words.
BASELINES = {"constant": "the constant", "replay": "record-and-play"}


class BaselineVerdict(NamedTuple):
    """How a model's cross-validated force RMSE compares with both baselines' on one surface."""

    surface: str
    folds: int  # the folds tested on this surface; 0: not cross-validated on it; -1: not kept
    rmse: dict[str, list[float]]  # model, constant, replay: [mean, std] (N); std NaN if unknown
    beats: list[str]  # the baselines whose mean it is below
    text: str

    @property
    def beats_neither(self) -> bool:
        return self.folds != 0 and not self.beats


def _ms(v: list[float]) -> str:
    mean, std = (float(x) for x in v)
    return f"{mean:.2f} N" if math.isnan(std) else f"{mean:.2f} ± {std:.2f} N"


def baseline_verdict(metrics: dict[str, Any], surface: str) -> BaselineVerdict:
    """The model against the constant and record-and-play baselines on `surface`: the RMSE of
    the force vector F_h (√ of the axes' squared RMSEs), mean ± std over the folds whose held-out
    run is on that surface (`models.cv.force_summary`, stored at training). A model stored before
    those figures were kept is judged on its per-axis means, with no spread."""
    force = (metrics.get("cv_force") or {}).get(surface)
    if force is None:
        axes = (metrics.get("cv") or {}).get(surface)
        if axes:
            force = {"folds": -1}
            for name in ("mlp", *BASELINES):
                mean = math.sqrt(sum(float(v[0]) ** 2 for v in axes[name].values()))
                force[name] = [mean, math.nan]
    if not force:
        return BaselineVerdict(
            surface,
            0,
            {},
            [],
            f"not cross-validated on {surface}: cross-validation needs {CV_MIN_TRIALS} or more "
            "runs, and one of them on this surface",
        )
    rmse = {"model": list(force["mlp"]), **{b: list(force[b]) for b in BASELINES}}
    beats = [b for b in BASELINES if rmse["model"][0] < rmse[b][0]]
    folds = int(force["folds"])
    verdict = (
        "beats both baselines"
        if len(beats) == len(BASELINES)
        else f"beats {BASELINES[beats[0]]} only"
        if beats
        else "beats neither baseline"
    )
    over = f"over {folds} fold(s)" if folds > 0 else "(per-axis means, no spread kept)"
    text = (
        f"on {surface}, force RMSE {over}: model {_ms(rmse['model'])}, "
        + ", ".join(f"{BASELINES[b]} {_ms(rmse[b])}" for b in BASELINES)
        + f": {verdict}"
    )
    return BaselineVerdict(surface, folds, rmse, beats, text)


def baselines_by_surface(m: ModelRow) -> list[BaselineVerdict]:
    """The verdict on every surface the model was trained on."""
    meta = m.meta or {}
    surfaces = list(meta.get("surfaces") or (meta.get("metrics") or {}).get("cv", {}).keys())
    return [baseline_verdict(meta.get("metrics") or {}, s) for s in surfaces]


class ModelFacts(NamedTuple):
    training_run_id: int | None
    run_ids: list[int]
    fed_back: bool
    admittance: dict[str, list[float]] | None  # mass_kg, damping_n_s_per_m it was trained under
    loop_gain: LoopGain  # under the current admittance and tool
    baselines: list[BaselineVerdict]  # per surface it was trained on


def model_sources(db: Session) -> dict[int, tuple[int, list[int]]]:
    """model id → (the training run that made it, the runs that trained it)."""
    rows = db.exec(
        select(TrainingRun.id, TrainingRun.model_id, TrainingRun.run_ids).where(
            col(TrainingRun.model_id).is_not(None)
        )
    ).all()
    return {int(m or 0): (int(t or 0), [int(i) for i in (r or [])]) for t, m, r in rows}


def lineage_runs(meta: dict[str, Any]) -> list[int]:
    """The runs a model's stored lineage names ("run12", …)."""
    return [int(n[3:]) for n in meta.get("lineage", []) if re.fullmatch(r"run\d+", n)]


def trained_on(db: Session, m: ModelRow) -> list[int]:
    """The runs that trained the model: its training run's, else those its lineage names."""
    ids = db.exec(select(TrainingRun.run_ids).where(TrainingRun.model_id == m.id)).first()
    return [int(i) for i in ids] if ids else lineage_runs(m.meta or {})


def model_facts(svc: CellService, m: ModelRow, source: tuple[int, list[int]] | None) -> ModelFacts:
    """What the models page shows beside the stored metadata: where the model came from, the
    admittance its demonstrations were recorded under, and whether it may drive the robot now
    (from its metadata: α, β, the controller and payload it was trained with)."""
    meta = m.meta or {}
    fed = feeds_back(FeatureSet(m.features))
    if source is not None:
        tr_id, run_ids = source
    else:  # a model stored without its training run: its lineage names the runs
        tr_id = None
        run_ids = lineage_runs(meta)
    ctrl = dict(meta.get("controller") or {})
    admittance = (
        {k: [float(v) for v in ctrl[k]] for k in ("mass_kg", "damping_n_s_per_m")}
        if "mass_kg" in ctrl and "damping_n_s_per_m" in ctrl
        else None
    )
    alpha, beta = float(meta.get("alpha", 0.0)), float(meta.get("beta", 0.0))
    verdict = _verdict(svc, alpha, beta, ctrl, float(meta.get("payload_flange_kg", 0.0)))
    gain = loop_gain(verdict, fed, alpha, beta)
    return ModelFacts(tr_id, run_ids, fed, admittance, gain, baselines_by_surface(m))


def model_row(db: Session, model_id: int) -> ModelRow:
    m = db.get(ModelRow, model_id)
    if m is None:
        raise NotFound(f"no model {model_id}")
    return m


class ActivationResult(NamedTuple):
    model_id: int
    surface: str
    warnings: list[str]
    decision: Decision  # accepted or warned (a refusal is a Conflict)
    reason: str
    previous_model_id: int | None  # active on the surface before
    baselines: BaselineVerdict  # the model against both baselines on this surface


def _record(
    db: Session,
    surface: Surface,
    action: ActivationAction,
    model_id: int | None,
    previous: int | None,
    by: str,
    override_reason: str | None = None,
) -> None:
    surface.active_model_id = model_id
    db.add(surface)
    db.add(
        ModelActivation(
            surface_id=int(surface.id or 0),
            model_id=model_id,
            previous_model_id=previous,
            action=action.value,
            by=by,
            override_reason=override_reason,
        )
    )
    db.commit()


def _activate(
    db: Session,
    svc: CellService,
    m: ModelRow,
    surface: Surface,
    by: str,
    action: ActivationAction,
    override_reason: str | None = None,
) -> ActivationResult:
    artifact = artifact_from_blob(m.artifact)
    if artifact.features is FeatureSet.NOCOPY and surface.name not in artifact.surfaces:
        raise Conflict(f"the model was not trained on {surface.name!r}")
    verdict = activation(svc, artifact)
    if not verdict.allowed:
        raise Conflict(f"activation refused: {verdict.reason}")
    quality = baseline_verdict(((m.meta or {}).get("metrics")) or {}, surface.name)
    warnings = list(verdict.warnings)
    if quality.beats_neither:
        if override_reason is None:
            how = (
                f"POST /api/v1/models/{m.id}/activate with a written override_reason"
                if action is ActivationAction.ROLLBACK
                else "a written reason (override_reason)"
            )
            raise Conflict(
                f"activation refused: model {m.id} {quality.text}; an engineer may activate it "
                f"anyway with {how}"
            )
        warnings.append(f"{quality.text}; activated anyway by {by}: {override_reason}")
    elif override_reason is not None:
        override_reason = None  # nothing was overridden: no reason is kept
    previous = surface.active_model_id
    _record(db, surface, action, int(m.id or 0), previous, by, override_reason)
    gain = loop_gain(verdict, feeds_back(artifact.features), artifact.alpha, artifact.beta)
    decision: Decision = "warned" if warnings else gain.decision
    reason = "; ".join(warnings) if warnings else gain.reason
    return ActivationResult(
        int(m.id or 0), surface.name, warnings, decision, reason, previous, quality
    )


def activate(
    db: Session,
    svc: CellService,
    model_id: int,
    surface_name: str,
    by: str,
    override_reason: str | None = None,
) -> ActivationResult:
    """Make the model the surface's active one, if it may drive the robot there and, where it
    was cross-validated on the surface, beats at least one baseline there (or an engineer
    overrides that with a written reason, kept in the activation history). A model that was not
    cross-validated on the surface (fewer than 3 runs, none of them there) is not judged: its
    verdict says so."""
    m = model_row(db, model_id)
    surface = surface_named(db, surface_name)
    return _activate(db, svc, m, surface, by, ActivationAction.ACTIVATE, override_reason)


def deactivate(db: Session, surface_name: str, by: str) -> tuple[str, int]:
    """The surface has no active model any more: (its name, the model that was)."""
    surface = surface_named(db, surface_name)
    previous = surface.active_model_id
    if previous is None:
        raise Conflict(f"surface {surface.name!r} has no active model to deactivate")
    _record(db, surface, ActivationAction.DEACTIVATE, None, previous, by)
    return surface.name, previous


def rollback(db: Session, svc: CellService, surface_name: str, by: str) -> ActivationResult:
    """Re-activate the model that was active on the surface before the current one (after a
    deactivation: the one deactivated), through the same checks as an activation."""
    surface = surface_named(db, surface_name)
    current = surface.active_model_id
    q = (
        select(ModelActivation.model_id)
        .where(ModelActivation.surface_id == surface.id)
        .where(col(ModelActivation.model_id).is_not(None))
    )
    if current is not None:
        q = q.where(col(ModelActivation.model_id) != current)
    earlier = db.exec(
        q.order_by(col(ModelActivation.id).desc())  # ids grow with time
    ).first()
    if earlier is None:
        now = f"model {current}" if current is not None else "no model"
        raise Conflict(
            f"surface {surface.name!r} has {now} active and no other model was active before"
        )
    m = model_row(db, int(earlier))
    # A model that beats neither baseline comes back with the reason it was overridden for
    # (the newest one on this surface), or not at all.
    kept = db.exec(
        select(ModelActivation.override_reason)
        .where(ModelActivation.surface_id == surface.id)
        .where(ModelActivation.model_id == m.id)
        .where(col(ModelActivation.override_reason).is_not(None))
        .order_by(col(ModelActivation.id).desc())
    ).first()
    return _activate(db, svc, m, surface, by, ActivationAction.ROLLBACK, kept)


def activations(db: Session, surface_name: str) -> list[ModelActivation]:
    """The surface's activation history, newest first."""
    surface = surface_named(db, surface_name)
    return list(
        db.exec(
            select(ModelActivation)
            .where(ModelActivation.surface_id == surface.id)
            .order_by(col(ModelActivation.id).desc())
        ).all()
    )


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


# What to expect at activation, per feature set, said before anyone trains one. The thesis set's
# figure is the use-case report's (README: `polishcell usecases` without --quick).
_ACTIVATION_NOTES = {
    FeatureSet.NOCOPY: (
        "its inputs hold nothing the closed loop feeds back (the position in the plane, the phase "
        "and the passes round the circle, the surface): the loop-gain check has nothing to "
        "amplify, and its model may drive the robot"
    ),
    FeatureSet.THESIS: (
        "its inputs take F_env and μ, which the closed loop feeds back: a model that copies the "
        f"reaction (α ≥ {ALPHA_REFUSE:g}) is refused at activation, and the thesis set's models "
        "measured here copy it (α 1.02 in the use-case report): expect a refusal; train it to "
        "compare, not to polish"
    ),
}


def feature_sets() -> list[dict[str, Any]]:
    """Every feature set, the default first, with what its model meets at activation."""
    order = sorted(FeatureSet, key=lambda fs: fs is not DEFAULT_FEATURES)
    return [
        {
            "name": fs.value,
            "default": fs is DEFAULT_FEATURES,
            "fed_back": feeds_back(fs),
            "activation": _ACTIVATION_NOTES[fs],
        }
        for fs in order
    ]
