"""Every request and answer body of the API, in one place, and the functions that make answers
from database rows. Base/Create/Public/Update split; what clients send forbids extra fields and is
a `JsonInput` (its numbers and booleans are JSON's, as the schema says)."""

from __future__ import annotations

import math
import re
from datetime import datetime
from typing import Annotated, Any, Literal, cast

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, WithJsonSchema
from sqlmodel import Session, select

from app.api.deps import DbId
from app.jobs.training import progress_of
from app.services.learning import BaselineVerdict, ModelFacts
from app.services.names import LABEL_PATTERN, NAME_MAX, NAME_PATTERN, SURFACE_PATTERN, check_name
from app.tables import ModelRow, OrderState, Run, Surface, TrainingRun, WorkOrder
from controller.json_input import JsonInput
from models.features import DEFAULT_FEATURES

# --- schemas -------------------------------------------------------------------------------------
HandForce = Annotated[float, Field(ge=-200.0, le=200.0, allow_inf_nan=False)]


Degrees = Annotated[float, Field(ge=-360.0, le=720.0, allow_inf_nan=False)]


Positive = Annotated[float, Field(gt=0.0, le=1e5, allow_inf_nan=False)]


# --- names ---------------------------------------------------------------------------------------
# The rules live in app.services.names, which the command line shares.


def _check_label(value: str) -> str:
    return value if value == "" else check_name(value)


def _check_surface_name(value: str) -> str:
    check_name(value)
    if not re.fullmatch(SURFACE_PATTERN, value):
        raise ValueError(
            "a surface name is letters, digits, '_', '.' and '-' (it is part of the URLs)"
        )
    return value


def _string(pattern: str, min_length: int) -> WithJsonSchema:
    return WithJsonSchema(
        {"type": "string", "minLength": min_length, "maxLength": NAME_MAX, "pattern": pattern}
    )


# A surface's or an operator's name.
Name = Annotated[str, AfterValidator(check_name), _string(NAME_PATTERN, 1)]
# A surface's name is also part of URLs (/surfaces/{name}/...): a narrower alphabet.
SurfaceName = Annotated[str, AfterValidator(_check_surface_name), _string(SURFACE_PATTERN, 1)]
# An operator's label on a run: a name, or "" for none given.
OperatorLabel = Annotated[str, AfterValidator(_check_label), _string(LABEL_PATTERN, 0)]


class LoopState(BaseModel):
    running: bool
    mode: str | None
    last_tick_age_ms: float | None
    failed_ticks: int
    last_failure: str | None
    scheduling: str | None = Field(
        default=None,
        description="what the cell process got: its scheduling policy and priority, its cores, "
        "the RLIMIT_RTTIME guard (paced live; none headless)",
    )


class Health(BaseModel):
    status: Literal["ok", "stale"]
    loop: LoopState


class SurfaceBase(JsonInput):
    model_config = ConfigDict(extra="forbid")

    name: SurfaceName
    label: str = Field(default="", max_length=200)
    friction_mean: float = Field(gt=0.0, le=3.0)
    friction_std: float = Field(default=0.0, ge=0.0, le=1.0)
    friction_scale_m: float = Field(default=0.03, gt=0.002, le=1.0)
    friction_seed: int = Field(default=0, ge=0, le=2**31 - 1)
    contact_stiffness_n_per_m: float = Field(default=2e4, ge=1e3, le=2e4)
    ink_removal_per_pa: float = Field(gt=0.0, le=1e-6)


class SurfacePublic(SurfaceBase):
    model_config = ConfigDict(extra="ignore")

    id: int
    created_at: datetime


class SurfaceUpdate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    name: SurfaceName | None = None
    label: str | None = Field(default=None, max_length=200)


class DemonstrationCreate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    operator_label: OperatorLabel = ""
    virtual_operator: Literal["expert", "naive"] | None = None
    cycles: int = Field(default=5, ge=1, le=100)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class RunPublic(BaseModel):
    id: int
    kind: str
    surface: str
    operator_label: str
    virtual_operator: str | None
    status: str
    started_at: datetime
    ended_at: datetime | None
    sample_rate_hz: float
    n_samples: int
    meta: dict[str, Any]
    cycle_stats: dict[str, Any]


class RunFacets(BaseModel):
    """The distinct values the runs hold, for the runs table's filters."""

    surfaces: list[str] = Field(description="names of the surfaces runs were recorded on")
    operators: list[str] = Field(description="operator labels given (blank ones left out)")
    kinds: list[str]
    statuses: list[str]


class RunUpdate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    operator_label: OperatorLabel


class Samples(BaseModel):
    columns: list[str]
    rows: list[list[float | None]]


class RunColumnsPublic(BaseModel):
    stored: list[str] = Field(description="the columns every run stores (controller/record.py)")
    derived: list[str] = Field(description="computed from them: fenv_n, fh_n, fh_t, speed, …")
    units: dict[str, str] = Field(description='each column\'s unit ("" for a pure number)')


class EnvelopePublic(BaseModel):
    """A run's samples decimated for a plot: per equal time bucket, each column's least and
    greatest sample (never every n-th sample), or the samples themselves at full rate."""

    run_id: int
    x: Literal["t", "start", "cycle"] = Field(
        description="the axis: cell time (s), time from the run's start (s), or cycles"
    )
    t_start: float = Field(description="the run's first sample's cell time (s)")
    columns: list[str]
    t0: float = Field(description="where the buckets start on the axis (s, or cycles)")
    t1: float = Field(description="where the buckets end on the axis")
    buckets: int = Field(description="buckets asked for")
    rows_in_range: int = Field(description="samples with t0 ≤ t_s ≤ t1")
    full_rate: bool = Field(
        description="no more samples than buckets: t, min and max are the samples (min == max)"
    )
    t: list[float] = Field(
        description="each bucket's start on the axis, or each sample's place at full rate"
    )
    min: dict[str, list[float | None]] = Field(description="per column; null for an empty bucket")
    max: dict[str, list[float | None]]


class ContactPathPublic(BaseModel):
    """The in-contact samples thinned for the colormap: from each of `buckets` consecutive groups,
    the sample with the largest pressing force."""

    run_id: int
    n_contact: int = Field(description="in-contact samples in the run")
    x_m: list[float | None] = Field(description="workpiece frame, as the console's live map")
    y_m: list[float | None]
    fenv_n: list[float | None] = Field(description="pressing force F_env,n (N) at each point")


class HumanForce(JsonInput):
    model_config = ConfigDict(extra="forbid")

    force: list[HandForce] = Field(
        min_length=3, max_length=3, description="N, world frame; −z presses down"
    )
    duration_s: float = Field(gt=0.0, le=600.0)
    sector_deg: list[Degrees] | None = Field(default=None, min_length=2, max_length=2)


class Workpiece(JsonInput):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    dense_arc_deg: list[Degrees] | None = Field(default=None, min_length=2, max_length=2)


class ControllerParams(JsonInput):
    model_config = ConfigDict(extra="forbid")

    mass_kg: list[Positive] = Field(min_length=3, max_length=3)
    damping_n_s_per_m: list[Positive] = Field(min_length=3, max_length=3)


class BandsPublic(BaseModel):
    """Where each trend normally lies on a surface: not limits, the runs' own range."""

    surface: str
    model_id: int | None = Field(
        description="the active model whose training runs the bands come from; null: none is "
        "active, and they come from the surface's completed demonstrations"
    )
    run_ids: list[int] = Field(description="the runs they come from")
    source: str = Field(description="where they come from, in words")
    forces: list[float] | None = Field(description="[low, high] N, per axis; null: no run says")
    fenv_n: list[float] | None = Field(description="[low, high] N of the pressing force")
    speed: list[float] | None = Field(description="[low, high] m/s along the circle")
    mu: list[float] | None = Field(description="[low, high] of μ, from the surface's friction")
    rules: dict[str, str] = Field(description="each band's rule, in words")


class SafetyLimitsPublic(BaseModel):
    """The limits the controller's safety monitor trips on (controller/safety.py SafetyLimits)."""

    max_force_n: float = Field(description="|F_h|, |F_int|, |F_env| trip above this")
    max_speed_m_s: float = Field(description="commanded TCP speed limit")
    overspeed_factor: float = Field(description="measured speed above limit × this trips")
    workspace_min_m: list[float] = Field(min_length=3, max_length=3)
    workspace_max_m: list[float] = Field(min_length=3, max_length=3)
    max_travel_below_contact_m: float
    watchdog_periods: float = Field(description="a sensor's periods without a new sample: trip")
    frozen_repeats: int = Field(description="reads in a row whose new sample repeats the last")
    spike_warn_n: float = Field(description="a one-sample outlier this large: a warning")
    warn_interval_s: float = Field(description="at most one warning of a kind this often")
    drift_warn_n: float = Field(description="tare-relative bias seen in the air: warning")
    drift_limit_n: float = Field(description="tare-relative bias seen in the air: trip")
    drift_clearance_m: float = Field(description="pad height over the workpiece that is air")
    drift_filter_s: float = Field(description="the bias estimate's low-pass")
    following_error_m: float = Field(description="tool this far from where commands put it: trip")
    following_leak_s: float = Field(description="how long the following error remembers")
    backoff_m: float = Field(description="the retraction in +z before a stop holds")
    backoff_speed_m_s: float


class SafetyEventPublic(BaseModel):
    id: int
    at: datetime
    cell_t_s: float
    reason: str
    detail: str
    backoff: bool
    run_id: int | None


class EventPublic(BaseModel):
    """A safety event, a run's start or end, or a command that stopped, reset or handed over
    the cell (with who gave it)."""

    id: str = Field(description="safety-12, run-5-start, run-5-end, command-7 (audit entry 7)")
    at: datetime
    kind: Literal["safety", "run", "command"]
    what: str = Field(
        description="a safety event's reason, the run's kind and what happened to it "
        "(demonstration started, autonomous completed, ...), or the command (protective stop "
        "pressed, reset, control to Remote, ...)"
    )
    detail: str
    run_id: int | None


class AlarmPublic(BaseModel):
    id: int = Field(description="the safety event's id")
    priority: Literal["high", "medium", "low"] = Field(
        description="the protective stop: medium (a deliberate stop); every other trip: high"
    )
    raised_at: datetime
    cell_t_s: float
    reason: str
    text: str
    run_id: int | None
    first_out: bool = Field(description="the first alarm of its trip (since the previous reset)")
    active: bool = Field(description="its trip has not been reset")
    acknowledged: bool
    acknowledged_at: datetime | None
    acknowledged_by: str | None
    shelved: bool = Field(description="shelved now: listed, not announced, until shelved_until")
    shelved_until: datetime | None
    shelved_by: str | None
    shelved_reason: str | None


class AlarmShelve(JsonInput):
    model_config = ConfigDict(extra="forbid")

    reason: str = Field(min_length=1, max_length=300, description="why it is shelved, kept")
    minutes: float = Field(gt=0, le=480, description="how long: at most a shift (8 h)")


class CellState(BaseModel):
    backend: str
    simulated: bool
    mode: str
    phase: str
    t_s: float
    tripped: str | None
    surface: str | None
    active_run: int | None
    pos_wp_m: list[float]
    f_h: list[float]
    f_int: list[float]
    f_env: list[float]
    f_env_normal_n: float
    mu: float
    in_contact: bool
    ink_removed: float | None
    control_hz: float = Field(description="the control loop's configured rate")
    loop_hz: float = Field(description="the rate the loop achieved over its recent ticks")
    rtf: float
    lag_ms: float
    lag_p99_ms: float
    late_ticks: int
    viewer_url: str | None
    control: Literal["local", "remote"] = Field(description="who may move the robot")


class InkMapPublic(BaseModel):
    t_s: float = Field(description="cell time the ink was read at")
    resolution_m: float = Field(description="side of one square ink cell")
    x_m: list[float] = Field(description="the marked cells' centres, workpiece frame")
    y_m: list[float]
    left: list[float] = Field(description="fraction of each cell's ink still there (0..1)")
    ink_left: float | None = Field(
        default=None,
        description="the share of the marked ink left (0..1), as a run records it at its start",
    )
    warning: str | None = Field(
        default=None,
        description="a nearly clean board: a demonstration started now is flagged in training",
    )


class ControlRequestPublic(BaseModel):
    by: str = Field(description="the Remote person or system asking for control")
    at: datetime


class ControlPublic(BaseModel):
    location: Literal["local", "remote"] = Field(
        description="local: a screen at the cell (a local station's session); remote: the MES, "
        "scripts (API keys) and browsers elsewhere"
    )
    changed_at: datetime
    changed_by: str = Field(description="the person or system that handed control over")
    request: ControlRequestPublic | None = Field(
        default=None, description="Remote's open request for control, for Local to answer"
    )


class ControlChange(JsonInput):
    model_config = ConfigDict(extra="forbid")

    location: Literal["local", "remote"]


class ControlAnswer(JsonInput):
    model_config = ConfigDict(extra="forbid")

    accept: bool


class Message(BaseModel):
    detail: str


JOG_AXES = {
    "x+": (1.0, 0.0, 0.0), "x-": (-1.0, 0.0, 0.0),
    "y+": (0.0, 1.0, 0.0), "y-": (0.0, -1.0, 0.0),
    "z+": (0.0, 0.0, 1.0), "z-": (0.0, 0.0, -1.0),
}  # fmt: skip


class JogStart(JsonInput):
    model_config = ConfigDict(extra="forbid")

    direction: Literal["x+", "x-", "y+", "y-", "z+", "z-"] = Field(
        description="the world axis and its sense (z up, away from the part)"
    )


class MotionPublic(BaseModel):
    detail: str
    phase: str = Field(description="the cell's phase after the command: lift, jog or none")
    hold_ms: float | None = Field(
        default=None, description="a jog: it stops unless held again within this long"
    )


class Ticket(BaseModel):
    ticket: str
    expires_in_s: float


class SessionPublic(BaseModel):
    role: Literal["viewer", "operator", "engineer", "admin"] = Field(
        description="the role of the caller's key or session cookie"
    )
    name: str = Field(description="the person or system the credential belongs to")
    location: Literal["local", "remote", "open"] = Field(
        description="local: a session at a local station; remote: anything else"
    )
    via: Literal["key", "session", "open"]
    station: str | None = Field(description="the local station, where the caller is at one")
    locked: bool = Field(description="a session locked for idleness: it reads, and may STOP")
    lock_after_s: float = Field(description="a session locks after this long without use")
    by_pin: bool = Field(description="the session was signed in by a PIN (it unlocks by PIN)")


class SessionByKey(JsonInput):
    """Sign in by an API key (anywhere)."""

    model_config = ConfigDict(extra="forbid")

    api_key: str = Field(min_length=1, max_length=200)


class SessionByPin(JsonInput):
    """Sign in by a person's name and PIN (at a local station only)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=100)
    pin: str = Field(pattern=r"^[0-9]{4,12}$")


SessionCreate = SessionByKey | SessionByPin


class SessionUnlock(JsonInput):
    model_config = ConfigDict(extra="forbid")

    pin: str = Field(pattern=r"^[0-9]{4,12}$")


class StationPublic(BaseModel):
    address: str = Field(description="this client's address, as the server sees it")
    listed: bool = Field(description="the address is one of POLISHCELL_LOCAL_STATIONS")
    token_required: bool = Field(description="a station at this address also needs its token")
    station: str | None = Field(description="the local station this client is, or None")


class StationRegister(JsonInput):
    model_config = ConfigDict(extra="forbid")

    token: str = Field(min_length=1, max_length=200)


class TrainingCreate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    surfaces: list[str] | None = Field(default=None, max_length=20)
    run_ids: list[DbId] | None = Field(default=None, max_length=200)
    features: Literal["thesis", "nocopy"] = DEFAULT_FEATURES.value
    epochs: int = Field(default=200, ge=1, le=10000)
    learning_rate: float = Field(default=0.05, gt=0.0, le=10.0)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class FeatureSetPublic(BaseModel):
    name: Literal["thesis", "nocopy"]
    default: bool = Field(description="what training takes unless told otherwise")
    fed_back: bool = Field(
        description="its inputs take something the closed loop feeds back (F_env, μ, velocity, "
        "depth): its models face the loop-gain check (α, β) at activation"
    )
    activation: str = Field(description="what to expect when its model is activated, and why")


class TrainingPublic(BaseModel):
    id: int
    status: str
    features: str
    settings: dict[str, Any]
    run_ids: list[int]
    progress: dict[str, Any] = Field(
        description="always stage, fold (null while the folds train together), folds, epoch, "
        "epochs, fraction (0..1 of the whole job) and eta_s (null until known); and the losses"
    )
    cv: dict[str, Any] = Field(
        description="the cross-validation: folds (each with fold, held_out run ids and rmse "
        "[x, y, z] of the model, the constant and the replay baseline) and per_surface"
    )
    error: str
    model_id: int | None
    created_at: datetime
    ended_at: datetime | None
    warnings: list[str] = Field(
        default=[],
        description="what to know about the runs it took (those on a nearly clean board); in "
        "the answer to its start and to GET /training-runs/{id}, not in the listing",
    )


class PredictedTrial(BaseModel):
    run_id: int = Field(description="the held-out run")
    fold: int = Field(description="the fold that held it out (as in cv.folds)")
    t_s: list[float] = Field(description="cell time of the run's samples (s)")
    measured_fh_n: list[float] = Field(description="F_h,n = −F_h,z measured (N)")
    predicted_fh_n: list[float] = Field(description="F̂_h,n predicted by the fold's model (N)")


class TrainingPredictions(BaseModel):
    """Predicted against measured F_h,n of each held-out trial (the thesis's Fig. 4.2): bucket
    means of the trial's series at the training rate, at most about 3,000 points a trial."""

    training_run_id: int
    trials: list[PredictedTrial]


class AdmittancePublic(BaseModel):
    mass_kg: list[float] = Field(min_length=3, max_length=3)
    damping_n_s_per_m: list[float] = Field(min_length=3, max_length=3)


class LoopGainPublic(BaseModel):
    decision: Literal["accepted", "warned", "refused"] = Field(
        description="whether the model may drive the robot under the current admittance and "
        "tool: refused (α ≥ 0.9, β ≥ 0.8·b_t, another admittance or payload), warned (α > 0.5)"
    )
    reason: str


class ModelPublic(BaseModel):
    id: int
    features: str
    inputs: list[str] = Field(description="what the model is fed, in order (its feature names)")
    created_at: datetime
    alpha: float | None = Field(
        description="∂F̂_h,n/∂F_env,n; null where the feature set feeds nothing back"
    )
    beta: float | None = Field(description="∂F̂_h,t/∂v_t (N·s/m); null likewise")
    lineage: list[str]
    metrics: dict[str, Any]
    active_for: list[str]
    training_run_id: int | None = Field(description="the training run that made it")
    run_ids: list[int] = Field(description="the runs that trained it")
    admittance: AdmittancePublic | None = Field(
        description="the admittance its demonstrations were recorded under"
    )
    fed_back: bool = Field(description="whether its inputs include what the closed loop feeds back")
    loop_gain: LoopGainPublic
    baselines: list[BaselinesPublic] = Field(
        description="per surface it was trained on: its force RMSE against both baselines'"
    )


class Activate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    override_reason: str | None = Field(
        default=None,
        min_length=1,
        max_length=300,
        pattern=r"^\s*\S[\s\S]*$",
        description="an engineer's written reason to activate a model that beats neither "
        "baseline on the surface (refused without it); kept in the activation history",
    )


class BaselinesPublic(BaseModel):
    """A model's cross-validated force RMSE against both baselines' on one surface."""

    surface: str
    folds: int = Field(
        description="folds held out on this surface; 0: not cross-validated on it; -1: "
        "cross-validated, but only per-axis means were kept (a model trained before)"
    )
    rmse: dict[str, list[float | None]] = Field(
        description="model, constant, replay: [mean, std] of the force vector's RMSE over the "
        "folds (N); std null where not kept"
    )
    beats: list[Literal["constant", "replay"]]
    beats_neither: bool = Field(description="refused at activation without an override reason")
    text: str


class ActivationPublic(BaseModel):
    model_id: int
    surface: str
    warnings: list[str]
    decision: Literal["accepted", "warned"] = Field(description="a refusal is a 409")
    reason: str
    previous_model_id: int | None = Field(description="the surface's active model before")
    baselines: BaselinesPublic


class DeactivationPublic(BaseModel):
    surface: str
    model_id: None = Field(default=None, description="no model is active any more")
    previous_model_id: int = Field(description="the model that was active")


class ActivationRecord(BaseModel):
    model_id: int | None = Field(description="active after the change (null: deactivated)")
    action: Literal["activate", "deactivate", "rollback"]
    by: str = Field(description="the API key's name and role, or session (role)")
    at: datetime
    override_reason: str | None = Field(
        default=None, description="why a model that beats neither baseline was activated"
    )


class AutonomousCreate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    model_id: DbId | None = None
    cycles: float = Field(default=5.0, gt=0.0, le=100.0)


class WorkOrderCreate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    order_id: str = Field(
        min_length=1,
        max_length=100,
        pattern=r"^[A-Za-z0-9_.:-]*[A-Za-z0-9_:-][A-Za-z0-9_.:-]*$",
        description="the MES's id, as its URL takes it (/work-orders/{order_id}): letters, "
        "digits, '_', '.', ':' and '-', not only dots",
    )
    surface: str = Field(min_length=1, max_length=64)
    cycles: float = Field(default=5.0, gt=0.0, le=100.0)


class WorkOrderPublic(BaseModel):
    order_id: str
    surface: str
    cycles: float
    state: str
    run_id: int | None
    model_id: int | None
    result: dict[str, Any] = Field(
        description="once its run ended: run_status, ink_removed and ink_left (fractions), "
        "mean_fenv_n and max_fenv_n (pressing force in contact, N), duration_s, cycles"
    )
    error: str
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None
    waiting_for: str | None = Field(
        default=None,
        description="while waiting: what the dispatcher found in the way when it last looked, "
        "e.g. Local (the cell's screen) has control; null until it has looked since the order came",
    )


class ReportCreate(JsonInput):
    model_config = ConfigDict(extra="forbid")

    quick: bool = Field(default=True, description="fewer training epochs (about a minute)")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class ReportPublic(BaseModel):
    id: int
    status: str = Field(description="queued, running, completed, failed or cancelled")
    quick: bool
    seed: int
    created_at: str
    started_at: str | None = None
    ended_at: str | None = None
    error: str = ""
    step: str = ""
    steps_done: int = 0
    steps_total: int = 0
    checks_passed: int | None = None
    checks_total: int | None = None
    files: list[str] = []


# --- answers from rows ---
def run_public(db: Session, run: Run) -> RunPublic:
    surface = db.get(Surface, run.surface_id)
    return RunPublic(
        id=int(run.id or 0),
        kind=run.kind,
        surface=surface.name if surface else "",
        operator_label=run.operator_label,
        virtual_operator=run.virtual_operator,
        status=run.status,
        started_at=run.started_at,
        ended_at=run.ended_at,
        sample_rate_hz=run.sample_rate_hz,
        n_samples=run.n_samples,
        meta=dict(run.meta or {}),
        cycle_stats=dict(run.cycle_stats or {}),
    )


def training_public(tr: TrainingRun, warnings: list[str] | None = None) -> TrainingPublic:
    # Field by field: the row's predictions (large, often left unloaded) are not part of it.
    skip = ("progress", "warnings")
    fields = {k: getattr(tr, k) for k in TrainingPublic.model_fields if k not in skip}
    return TrainingPublic.model_validate(
        {**fields, "progress": progress_of(tr), "warnings": warnings or []}
    )


def model_public(db: Session, m: ModelRow, facts: ModelFacts) -> ModelPublic:
    active = db.exec(select(Surface).where(Surface.active_model_id == m.id)).all()
    meta = m.meta or {}
    return ModelPublic(
        id=int(m.id or 0),
        features=m.features,
        inputs=[str(n) for n in meta.get("feature_names", [])],
        created_at=m.created_at,
        alpha=float(meta.get("alpha", 0.0)) if facts.fed_back else None,
        beta=float(meta.get("beta", 0.0)) if facts.fed_back else None,
        lineage=list(meta.get("lineage", [])),
        metrics=dict(meta.get("metrics", {})),
        active_for=[s.name for s in active],
        training_run_id=facts.training_run_id,
        run_ids=facts.run_ids,
        admittance=None if facts.admittance is None else AdmittancePublic(**facts.admittance),
        fed_back=facts.fed_back,
        loop_gain=LoopGainPublic(decision=facts.loop_gain.decision, reason=facts.loop_gain.reason),
        baselines=[baselines_public(v) for v in facts.baselines],
    )


def baselines_public(v: BaselineVerdict) -> BaselinesPublic:
    def clean(pair: list[float]) -> list[float | None]:
        return [None if math.isnan(float(x)) else float(x) for x in pair]

    return BaselinesPublic(
        surface=v.surface,
        folds=v.folds,
        rmse={k: clean(pair) for k, pair in v.rmse.items()},
        beats=cast(list[Literal["constant", "replay"]], list(v.beats)),
        beats_neither=v.beats_neither,
        text=v.text,
    )


def order_public(db: Session, o: WorkOrder, waiting_for: str | None = None) -> WorkOrderPublic:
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
        waiting_for=waiting_for if o.state == OrderState.WAITING.value else None,
    )


def report_public(st: dict[str, Any]) -> ReportPublic:
    fields = ReportPublic.model_fields
    return ReportPublic.model_validate({k: v for k, v in st.items() if k in fields})


# --- fault injection in the simulated cell (the request bodies are sim/faults.py's models) ---
class FaultPublic(BaseModel):
    id: int = Field(description="0: not held by the cell (a control error still to come)")
    fault: str
    description: str
    spec: dict[str, Any] = Field(description="the fault as it was asked for")
    injected_t_s: float | None = Field(description="cell time of the request")
    start_t_s: float = Field(description="cell time it switches on (after_s after the request)")
    until_t_s: float | None = Field(description="cell time it ends; none: until cleared")
    on: bool
    onset_t_s: float | None = Field(description="cell time of the first reading it reached")
    note: str


class FaultsPublic(BaseModel):
    detail: str
    t_s: float | None = Field(description="the cell's time now")
    faults: list[FaultPublic] = Field(description="the faults injected now")


class ResetPublic(Message):
    """What a reset cleared, and what is still injected into a simulated cell."""

    cleared_reason: str | None = Field(description="the latched trip's reason")
    cleared_detail: str | None
    alarms_cleared: int | None = Field(description="none: the database had not answered yet")
    faults_injected: list[FaultPublic]


# --- the audit log --------------------------------------------------------------------------------
class AuditEntryPublic(BaseModel):
    """One command in the audit log: who, from where, when, what, and what came of it."""

    id: int
    cell_id: str
    seq: int = Field(description="1, 2, 3, ... per cell: a gap is a deleted entry")
    at: datetime
    who: str = Field(description="the person or system, or unknown (not identified)")
    role: str | None
    location: str = Field(description="local, remote, open (authentication off) or unknown")
    address: str
    via: str | None = Field(description="the credential: key, session, ticket, station, open")
    action: str = Field(description='e.g. "POST /api/v1/safety/protective-stop: protective stop"')
    target: str = Field(description='the path parameters, e.g. "run 12"')
    outcome: str = Field(description='"ok 200", "refused 409: <why>", "failed 500: <why>"')
    detail: Any = Field(description="the request body, secret fields shown as ***")
    prev_hash: str
    hash: str
