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
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from app.usecases.headless import Push, SimSession, make_session, run_autonomous, run_demonstration
from app.usecases.results import (
    FEATURE_SETS,
    SURFACES,
    UC1,
    UC2,
    AutoMeasures,
    Check,
    LoopGains,
    MeanStd,
    OperatorBlock,
    PredictorsRmse,
    ReportMeta,
    RmseZ,
    SurfaceBlock,
    UC3Block,
    UsecaseReport,
    mean_of,
)
from app.usecases.runfile import to_columns
from controller.modes import Phase
from models.artifact import ModelArtifact
from models.cv import CVResult, cross_validate
from models.cycles import cycle_stats
from models.features import DEFAULT_FEATURES, FeatureSet
from models.geometry import WorkpieceCircle
from models.learn import load_trials, train_artifact
from models.train import TrainSettings
from sim.ink import InkSpec

DENSE_ARC_DEG = (45.0, 135.0)
POLISH, RETRACT = Phase.POLISH.name.lower(), Phase.RETRACT.name.lower()  # as run files name them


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


@dataclass
class Demo:
    name: str
    operator: str
    surface: str
    seed: int
    cols: dict[str, np.ndarray]
    meta: dict[str, Any]
    circle: WorkpieceCircle
    ink_before: np.ndarray
    ink_after: np.ndarray
    ink_uniformity: float


@dataclass
class AutoRun:
    name: str
    surface: str
    features: FeatureSet
    cols: dict[str, np.ndarray]
    meta: dict[str, Any]
    circle: WorkpieceCircle
    ink_before: np.ndarray
    ink_after: np.ndarray
    dense_left: float
    push: Push | None = None


@dataclass
class Traces:
    """What the figures are drawn from (not part of report.json)."""

    demos: list[Demo] = field(default_factory=list)
    autos: list[AutoRun] = field(default_factory=list)
    cv_predictions: dict[FeatureSet, list[tuple[str, np.ndarray, np.ndarray]]] = field(
        default_factory=dict
    )
    cycle_stats: dict[str, Any] = field(default_factory=dict)
    cv_rate_hz: float = 125.0


Progress = Callable[[str], None]


def mean_std(values: ArrayLike) -> MeanStd | None:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return MeanStd(float(a.mean()), float(a.std()))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def plan_steps(cfg: UsecaseConfig) -> int:
    """How many progress steps a run takes (for a progress bar)."""
    demos = cfg.trials * 3  # expert whiteboard, naive whiteboard, expert chipboard
    learning = 2 * len(FEATURE_SETS)  # CV and the pooled model per feature set
    autos = len(FEATURE_SETS) * (len(SURFACES) + 2)  # UC2 per surface, UC3 alone and pushed
    return demos + learning + autos


# --- runs --------------------------------------------------------------------------------------
def _demo(cfg: UsecaseConfig, operator: str, surface: str, trial: int) -> Demo:
    seed = cfg.seed + 1 + trial
    session = make_session(surface, seed=seed, control_hz=cfg.control_hz)
    before = session.cell.ink.thickness_grid()
    rows, meta = run_demonstration(session, operator, cfg.cycles, seed)
    ink = session.cell.ink
    name = f"{operator}-{surface}-{trial + 1}"
    return Demo(
        name=name,
        operator=operator,
        surface=surface,
        seed=seed,
        cols=to_columns(rows),
        meta=meta,
        circle=WorkpieceCircle.from_meta(meta, f"demonstration {name}"),
        ink_before=before,
        ink_after=ink.thickness_grid(),
        ink_uniformity=ink.left_uniformity(),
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
    session: SimSession = make_session(
        surface, seed=cfg.seed + 100, control_hz=cfg.control_hz, ink=ink
    )
    before = session.cell.ink.thickness_grid()
    # Five cycles at the expert's pace take ~35 s; a stalled run is stopped after three times that.
    rows, meta = run_autonomous(
        session, artifact, float(cfg.cycles), push=push, timeout_s=30.0 + 21.0 * cfg.cycles
    )
    q = session.cell.ink.quality()
    return AutoRun(
        name=name,
        surface=surface,
        features=artifact.features,
        cols=to_columns(rows),
        meta=meta,
        circle=WorkpieceCircle.from_meta(meta, f"autonomous run {name}"),
        ink_before=before,
        ink_after=session.cell.ink.thickness_grid(),
        dense_left=1.0 - q.dense if math.isfinite(q.dense) else math.nan,
        push=push,
    )


# --- measures ------------------------------------------------------------------------------------
def in_contact(cols: dict[str, np.ndarray]) -> np.ndarray:
    return np.asarray(cols["in_contact"]) > 0.5


def normal_impulse(cols: dict[str, np.ndarray]) -> float:
    """∫ F_env,n dt over the samples in contact (N·s)."""
    t = np.asarray(cols["t_s"])
    if t.size < 2:
        return 0.0
    dt = float(np.median(np.diff(t)))
    fn = -np.asarray(cols["fenv_z"])
    return float(np.sum(np.clip(fn, 0.0, None)[in_contact(cols)]) * dt)


def auto_measures(run: AutoRun, expert_fenv_n: MeanStd | None) -> AutoMeasures:
    """The AUTO block of report.json for one autonomous run."""
    cols, meta = run.cols, run.meta
    phase = np.asarray(cols["phase"])
    contact = in_contact(cols)
    idx = np.flatnonzero(contact)
    if idx.size:
        # From touchdown (first contact) to the start of the retract (or the end of the run).
        retract = np.flatnonzero(phase == RETRACT)
        end = int(retract[0]) if retract.size else len(phase)
        window = contact[idx[0] : max(end, idx[0] + 1)]
        contact_fraction = float(window.mean())
    else:
        contact_fraction = 0.0
    polish = phase == POLISH
    fn = -np.asarray(cols["fenv_z"])
    fdelta = -np.asarray(cols["fdelta_z"])
    cx, cy = run.circle.center_xy
    r = np.hypot(np.asarray(cols["pos_x"]) - cx, np.asarray(cols["pos_y"]) - cy)
    path_err = np.abs(r - run.circle.radius_m)[polish]
    return AutoMeasures(
        ink_removed=float(meta["ink_removed"]),
        contact_fraction=contact_fraction,
        fenv_n=mean_std(fn[polish & contact]),
        expert_fenv_n=expert_fenv_n,
        fdelta_n=mean_std(fdelta[polish]),
        alpha=float(meta["alpha"]),
        path_error_m=float(path_err.mean()) if path_err.size else None,
        cycles=int(math.floor(float(meta["cycles"]) + 1e-6)),
        safety_trips=len(meta["safety_events"]),
    )


def _in_arc(cols: dict[str, np.ndarray], circle: WorkpieceCircle) -> np.ndarray:
    cx, cy = circle.center_xy
    ang = np.degrees(np.arctan2(cols["pos_y"] - cy, cols["pos_x"] - cx)) % 360.0
    a0, a1 = DENSE_ARC_DEG
    polish = np.asarray(cols["phase"]) == POLISH
    return polish & in_contact(cols) & ((ang - a0) % 360.0 <= (a1 - a0) % 360.0)


def uc3_measures(alone: AutoRun, pushed: AutoRun, push_n: float) -> UC3Block:
    """The UC3 block: ink left in the dense arc, and how much of the push reached the surface."""
    fa = -alone.cols["fenv_z"][_in_arc(alone.cols, alone.circle)]
    fp = -pushed.cols["fenv_z"][_in_arc(pushed.cols, pushed.circle)]
    amp = (float(fp.mean()) - float(fa.mean())) / push_n if fa.size and fp.size else math.nan
    return UC3Block(
        dense_ink_left_alone=_finite(alone.dense_left),
        dense_ink_left_with_intervention=_finite(pushed.dense_left),
        push_amplification=_finite(amp),
        safety_trips=len(alone.meta["safety_events"]) + len(pushed.meta["safety_events"]),
    )


def _cycle_block(demos: list[Demo]) -> dict[str, np.ndarray]:
    keys = ("max_fh_n", "max_fh_t", "max_fenv_t", "max_speed", "max_mu")
    acc: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for d in demos:
        cs = cycle_stats(d.cols, d.circle.center_xy, d.circle.direction)
        for k in keys:
            acc[k].append(getattr(cs, k))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in acc.items()}


def uc1_block(demos: list[Demo], stats: dict[str, np.ndarray]) -> OperatorBlock:
    removed = [float(d.meta["ink_removed"]) for d in demos]
    per_impulse = [float(d.meta["ink_removed"]) / max(normal_impulse(d.cols), 1e-9) for d in demos]
    return OperatorBlock(
        max_fh_n=mean_std(stats["max_fh_n"]),
        max_fh_t=mean_std(stats["max_fh_t"]),
        ink_removed=float(np.mean(removed)),
        ink_per_impulse=float(np.mean(per_impulse)),
        ink_uniformity=float(np.mean([d.ink_uniformity for d in demos])),
    )


def expert_fenv_n(demos: list[Demo]) -> MeanStd | None:
    """The expert's pressing force on a surface: F_env,n in contact, over all its trials."""
    fn = [-d.cols["fenv_z"][in_contact(d.cols)] for d in demos]
    return mean_std(np.concatenate(fn)) if fn else None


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
    st_expert_wb = _cycle_block(expert["whiteboard"])
    st_naive = _cycle_block(naive)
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
    stats = {"whiteboard": st_expert_wb, "chipboard": _cycle_block(expert["chipboard"])}
    tr.cycle_stats = {"expert_whiteboard": st_expert_wb, "naive_whiteboard": st_naive, **stats}
    for s in SURFACES:
        per = cv[FeatureSet.THESIS].per_surface[s]
        ref = expert_fenv_n(expert[s])
        auto: dict[FeatureSet, AutoMeasures] = {}
        for fs in FEATURE_SETS:
            say(f"autonomous: {fs.value} model on {s}")
            run = _auto(cfg, models[fs], s, f"uc2-{s}-{fs.value}")
            tr.autos.append(run)
            auto[fs] = auto_measures(run, ref)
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


# --- what must come out --------------------------------------------------------------------------
def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def checks(report: UsecaseReport) -> list[Check]:
    """The relations the issue asks for, each computed from the report."""
    out: list[Check] = []

    def add(name: str, kind: Literal["sign", "result"], ok: bool, detail: str) -> None:
        out.append(Check(name=name, kind=kind, passed=bool(ok), detail=detail))

    uc1, uc2, uc3 = report.uc1, report.uc2, report.uc3
    for key, expert, naive in (
        ("max_fh_n", uc1.expert.max_fh_n, uc1.naive.max_fh_n),
        ("max_fh_t", uc1.expert.max_fh_t, uc1.naive.max_fh_t),
    ):
        e, n = mean_of(expert), mean_of(naive)
        add(f"expert {key} below naive", "sign", e < n, f"{e:.2f} N vs {n:.2f} N")
    wb, cb = uc2.whiteboard, uc2.chipboard
    add(
        "chipboard max F_h,n above whiteboard",
        "sign",
        mean_of(cb.max_fh_n) > mean_of(wb.max_fh_n),
        f"{mean_of(cb.max_fh_n):.2f} N vs {mean_of(wb.max_fh_n):.2f} N",
    )
    add(
        "whiteboard max μ above chipboard",
        "sign",
        mean_of(wb.max_mu) > mean_of(cb.max_mu),
        f"{mean_of(wb.max_mu):.2f} vs {mean_of(cb.max_mu):.2f}",
    )
    for s in SURFACES:
        r = uc2.surface(s).rmse_z
        t = r.thesis.mean
        add(
            f"{s}: thesis-feature RMSE z below both baselines",
            "result",
            t < r.constant.mean and t < r.replay.mean,
            f"{t:.2f} N vs constant {r.constant.mean:.2f} N, replay {r.replay.mean:.2f} N",
        )
    d = uc2.default_features
    for s in SURFACES:
        a = uc2.surface(s).auto[d]
        f, ref = mean_of(a.fenv_n), mean_of(a.expert_fenv_n)
        fd = a.fdelta_n or MeanStd(math.nan, math.nan)
        add(
            f"{s} ({d}): contact ≥ 95 %",
            "result",
            a.contact_fraction >= 0.95,
            f"{a.contact_fraction * 100:.1f} %",
        )
        add(
            f"{s} ({d}): pressing within 20 % of the expert's",
            "result",
            abs(f - ref) <= 0.2 * ref,
            f"{f:.2f} N vs {ref:.2f} N",
        )
        add(
            f"{s} ({d}): |mean F_Δ,n| ≤ 0.3 N, std ≤ 1 N",
            "result",
            abs(fd.mean) <= 0.3 and fd.std <= 1.0,
            f"{fd.mean:+.3f} ± {fd.std:.3f} N",
        )
        add(
            f"{s} ({d}): ≥ 90 % of the ink removed",
            "result",
            a.ink_removed >= 0.9,
            f"{a.ink_removed * 100:.1f} %",
        )
        add(
            f"{s} ({d}): no safety trip",
            "result",
            a.safety_trips == 0,
            f"{a.safety_trips} trips",
        )
    fa, fw = mean_of(wb.auto[d].fenv_n), mean_of(cb.auto[d].fenv_n)
    add(
        f"chipboard pressed harder than whiteboard by the same {d} model",
        "result",
        fa < fw,
        f"{fw:.2f} N vs {fa:.2f} N",
    )
    u = uc3[d]
    left_a, left_p = u.dense_ink_left_alone, u.dense_ink_left_with_intervention
    amp = u.push_amplification
    add(
        f"UC3 ({d}): the push leaves less ink in the dense arc",
        "result",
        left_a is not None and left_p is not None and left_p < left_a,
        f"{_fmt(left_p)} left with the push vs {_fmt(left_a)} alone",
    )
    add(
        f"UC3 ({d}): push amplification in [0.8, 1.25]",
        "result",
        amp is not None and 0.8 <= amp <= 1.25,
        _fmt(amp),
    )
    add(f"UC3 ({d}): no safety trip", "result", u.safety_trips == 0, f"{u.safety_trips} trips")
    return out
