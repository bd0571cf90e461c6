"""The thesis's three use-cases (chapter 3), end to end and headless, with the closed-loop
evaluation the thesis could not do.

Everything goes through the code the server uses: the MuJoCo cell and virtual operators, the
controller and its loop, the recording format, preprocessing, cross-validation, training and the
learned force source. `run_usecases` returns the typed report (`results.UsecaseReport`, the
`report.json` contract) and the raw traces the figures are drawn from.

UC1  expert vs naive on whiteboard: per-cycle max forces, ink removed, per impulse, uniformity.
UC2  the expert on whiteboard and chipboard: per-cycle stats, leave-one-trial-out CV of both feature
     sets with both baselines, then autonomous polishing of each surface by each pooled model.
UC3  autonomous polishing of a whiteboard with a densely marked arc, alone and with a person's push
     while the pad crosses the arc.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from app.assembly import SimSession, assemble
from app.usecases.checks import checks
from app.usecases.headless import Push, run_autonomous, run_demonstration
from app.usecases.measures import (
    DENSE_ARC_DEG,
    auto_measures,
    cycle_block,
    demos_profile,
    expert_fenv_n,
    mean_std,
    uc1_block,
    uc3_measures,
)
from app.usecases.results import (
    FEATURE_SETS,
    SURFACES,
    UC1,
    UC2,
    AutoMeasures,
    LoopGains,
    MeanStd,
    PredictorsRmse,
    ReportMeta,
    RmseZ,
    SurfaceBlock,
    UC3Block,
    UsecaseReport,
)
from app.usecases.runfile import to_columns
from app.usecases.traces import AutoRun, Demo, Recording, Traces
from models.artifact import ModelArtifact
from models.cv import CVResult, cross_validate
from models.features import DEFAULT_FEATURES, FeatureSet
from models.geometry import WorkpieceCircle
from models.learn import load_trials, train_artifact
from models.train import TrainSettings
from sim.ink import InkSpec


@dataclass(frozen=True)
class UsecaseConfig:
    quick: bool = False
    seed: int = 0
    control_hz: float = 500.0
    trials: int = 3  # per operator and surface, as in the thesis
    cycles: int = 5
    epochs: int = 200  # the thesis's number
    quick_epochs: int = 60
    push_n: float = 5.0  # the person's extra normal force over the dense arc (UC3)

    def __post_init__(self) -> None:
        if not 0 <= self.seed < 2**31:
            raise ValueError(f"seed must be 0 to 2**31 - 1, got {self.seed}")
        if self.trials < 2 or self.cycles < 1 or self.push_n <= 0:
            raise ValueError("trials ≥ 2, cycles ≥ 1 and a positive push are needed")

    @property
    def train_epochs(self) -> int:
        return self.quick_epochs if self.quick else self.epochs

    @property
    def cut(self) -> str:
        if not self.quick:
            return ""
        return (
            f"training epochs {self.epochs} → {self.quick_epochs} (cross-validation and the "
            "pooled models); every use-case, trial, cycle and autonomous run is kept"
        )


Progress = Callable[[str], None]


def plan_steps(cfg: UsecaseConfig) -> int:
    """How many progress steps a run takes (for a progress bar)."""
    demos = cfg.trials * 3  # expert whiteboard, naive whiteboard, expert chipboard
    learning = 2 * len(FEATURE_SETS)  # CV and the pooled model per feature set
    autos = len(FEATURE_SETS) * (len(SURFACES) + 2)  # UC2 per surface, UC3 alone and pushed
    return demos + learning + autos


# --- runs --------------------------------------------------------------------------------------
RunOn = Callable[[SimSession], tuple[np.ndarray, dict[str, Any]]]  # (record rows, metadata)


def _record(session: SimSession, name: str, surface: str, what: str, run: RunOn) -> Recording:
    """Run on the session's workpiece; keep its columns, metadata, circle and ink maps."""
    before = session.cell.ink.thickness_grid()
    rows, meta = run(session)
    return Recording(
        name=name,
        surface=surface,
        cols=to_columns(rows),
        meta=meta,
        circle=WorkpieceCircle.from_meta(meta, f"{what} {name}"),
        ink_before=before,
        ink_after=session.cell.ink.thickness_grid(),
    )


def _demo(cfg: UsecaseConfig, operator: str, surface: str, trial: int) -> Demo:
    seed = cfg.seed + 1 + trial
    session = assemble(surface, seed=seed, control_hz=cfg.control_hz)
    name = f"{operator}-{surface}-{trial + 1}"
    rec = _record(
        session,
        name,
        surface,
        "demonstration",
        lambda s: run_demonstration(s, operator, cfg.cycles, seed),
    )
    return Demo(
        **vars(rec),
        operator=operator,
        seed=seed,
        ink_uniformity=session.cell.ink.left_uniformity(),
        habits=session.habits,
    )


def _auto(
    cfg: UsecaseConfig,
    artifact: ModelArtifact,
    surface: str,
    name: str,
    ink: InkSpec | None = None,
    push: Push | None = None,
) -> AutoRun:
    # A freshly marked workpiece, with a friction field none of the demonstrations saw.
    session = assemble(surface, seed=cfg.seed + 100, control_hz=cfg.control_hz, ink=ink)
    # Five cycles at the expert's pace take ~35 s; a stalled run is stopped after three times that.
    timeout_s = 30.0 + 21.0 * cfg.cycles
    rec = _record(
        session,
        name,
        surface,
        "autonomous run",
        lambda s: run_autonomous(s, artifact, float(cfg.cycles), push=push, timeout_s=timeout_s),
    )
    q = session.cell.ink.quality()
    return AutoRun(
        **vars(rec),
        features=artifact.features,
        dense_left=1.0 - q.dense if math.isfinite(q.dense) else math.nan,
        push=push,
    )


# --- the whole job -------------------------------------------------------------------------------
def run_usecases(
    cfg: UsecaseConfig, progress: Progress | None = None
) -> tuple[UsecaseReport, Traces]:
    wall0 = time.perf_counter()
    say = progress or (lambda step: None)
    tr = Traces()

    def demo(operator: str, surface: str) -> list[Demo]:
        out = []
        for i in range(cfg.trials):
            say(f"demonstration: {operator} on {surface}, trial {i + 1}")
            out.append(_demo(cfg, operator, surface, i))
        return out

    expert = {s: demo("expert", s) for s in SURFACES}
    naive = demo("naive", "whiteboard")
    tr.demos = expert["whiteboard"] + naive + expert["chipboard"]

    # UC1
    st_expert_wb = cycle_block(expert["whiteboard"])
    st_naive = cycle_block(naive)
    uc1 = UC1(
        expert=uc1_block(expert["whiteboard"], st_expert_wb),
        naive=uc1_block(naive, st_naive),
    )

    # UC2: per-cycle statistics, CV, pooled models and autonomous runs.
    pooled = expert["whiteboard"] + expert["chipboard"]
    trials, metas = load_trials([(d.name, d.cols, d.meta) for d in pooled])
    settings = TrainSettings(epochs=cfg.train_epochs, seed=cfg.seed)
    cv: dict[FeatureSet, CVResult] = {}
    models: dict[FeatureSet, ModelArtifact] = {}
    for fs in FEATURE_SETS:
        say(f"cross-validation: {fs.value} features, {len(trials)} folds")
        preds: list[tuple[str, np.ndarray, np.ndarray]] = []
        cv[fs] = cross_validate(trials, fs, settings, predictions=preds)
        tr.cv_predictions[fs] = preds
        tr.cv_rate_hz = cv[fs].rate_hz
        say(f"pooled model: {fs.value} features on all {len(trials)} trials")
        models[fs] = train_artifact(trials, metas, fs, settings)

    blocks: dict[str, SurfaceBlock] = {}
    stats = {"whiteboard": st_expert_wb, "chipboard": cycle_block(expert["chipboard"])}
    tr.cycle_stats = {"expert_whiteboard": st_expert_wb, "naive_whiteboard": st_naive, **stats}
    for s in SURFACES:
        per = cv[FeatureSet.THESIS].per_surface[s]
        ref = expert_fenv_n(expert[s])
        ref_profile = demos_profile(expert[s])
        auto: dict[FeatureSet, AutoMeasures] = {}
        for fs in FEATURE_SETS:
            say(f"autonomous: {fs.value} model on {s}")
            run = _auto(cfg, models[fs], s, f"uc2-{s}-{fs.value}")
            tr.autos.append(run)
            auto[fs] = auto_measures(run, ref, ref_profile)
        blocks[s] = SurfaceBlock(
            max_fh_n=mean_std(stats[s]["max_fh_n"]),
            max_fenv_t=mean_std(stats[s]["max_fenv_t"]),
            max_speed=mean_std(stats[s]["max_speed"]),
            max_mu=mean_std(stats[s]["max_mu"]),
            rmse_z=RmseZ(
                thesis=MeanStd(*per.mlp.z),
                nocopy=MeanStd(*cv[FeatureSet.NOCOPY].per_surface[s].mlp.z),
                constant=MeanStd(*per.constant.z),
                replay=MeanStd(*per.replay.z),
            ),
            auto=auto,
        )
    uc2 = UC2(default_features=DEFAULT_FEATURES, **blocks)

    # UC3
    uc3: dict[FeatureSet, UC3Block] = {}
    dense = InkSpec(dense_arc_deg=DENSE_ARC_DEG)
    push = Push((0.0, 0.0, -cfg.push_n), 3600.0, DENSE_ARC_DEG)
    for fs in FEATURE_SETS:
        say(f"intervention: {fs.value} model alone")
        alone = _auto(cfg, models[fs], "whiteboard", f"uc3-alone-{fs.value}", ink=dense)
        say(f"intervention: {fs.value} model with a {cfg.push_n:g} N push over the dense arc")
        pushed = _auto(cfg, models[fs], "whiteboard", f"uc3-push-{fs.value}", ink=dense, push=push)
        tr.autos += [alone, pushed]
        uc3[fs] = uc3_measures(alone, pushed, cfg.push_n)

    try:
        pkg_version = version("polishcell")
    except PackageNotFoundError:
        pkg_version = "unknown"
    meta = ReportMeta(
        quick=cfg.quick,
        cut=cfg.cut,
        seed=cfg.seed,
        control_hz=cfg.control_hz,
        duration_s=time.perf_counter() - wall0,
        version=pkg_version,
        epochs=cfg.train_epochs,
        trials=cfg.trials,
        cycles=cfg.cycles,
        push_n=cfg.push_n,
        dense_arc_deg=DENSE_ARC_DEG,
        cv={
            fs: {s: PredictorsRmse.model_validate(sm.as_dict()) for s, sm in r.per_surface.items()}
            for fs, r in cv.items()
        },
        timed_out_runs=[a.name for a in tr.autos if a.meta.get("timed_out")],
        models={
            fs: LoopGains(alpha=m.alpha, beta=m.beta, features=m.feature_names)
            for fs, m in models.items()
        },
    )
    report = UsecaseReport(uc1=uc1, uc2=uc2, uc3=uc3, meta=meta)
    return report.model_copy(update={"checks": checks(report)}), tr
