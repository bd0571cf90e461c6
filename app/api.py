"""REST routes under /api/v1. Thin: validate, call a service, shape the answer."""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable, Iterator
from datetime import datetime
from typing import Annotated, Any, Literal, TypeVar

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi import Path as FastPath
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import Engine
from sqlmodel import Session, col, select

from app.auth import KeyCache, TokenStore
from app.db import run_blocking
from app.services import CellService, Conflict, NotFound, await_ticket, load_rows
from app.tables import Role, Run, RunKind, RunStatus, SafetyEventRow, Surface
from controller.admittance import AdmittanceParams
from controller.errors import ControllerError
from controller.loop import EStop, Reset, SetAdmittance, SimPush, Tare
from controller.record import COLUMNS
from sim.ink import InkSpec

SESSION_COOKIE = "polishcell_session"


# --- dependencies --------------------------------------------------------------------------------
def get_service(request: Request) -> CellService:
    svc: CellService = request.app.state.service
    return svc


def get_db(request: Request) -> Iterator[Session]:
    """A database session for a synchronous route (run in the bounded worker pool)."""
    with Session(request.app.state.engine) as s:
        yield s


async def caller_role(request: Request) -> Role | None:
    if not request.app.state.settings.auth:
        return Role.ADMIN
    key = request.headers.get("x-api-key")
    auth = request.headers.get("authorization", "")
    if not key and auth.lower().startswith("bearer "):
        key = auth[7:].strip()
    if key:
        keys: KeyCache = request.app.state.keys
        return await keys.role(key)
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie:
        tokens: TokenStore = request.app.state.tokens
        return tokens.role(cookie)
    return None


def require(role: Role) -> Callable[..., Awaitable[Role]]:
    # Async, so that checking a key never takes a worker thread from the pool the database uses.
    async def dep(request: Request) -> Role:
        got = await caller_role(request)
        if got is None:
            raise HTTPException(401, "an API key (X-API-Key or Bearer) or a session is required")
        if got < role:
            raise HTTPException(
                403, f"this needs the {role.name.lower()} role; the key has {got.name.lower()}"
            )
        return got

    return dep


def get_engine(request: Request) -> Engine:
    engine: Engine = request.app.state.engine
    return engine


Service = Annotated[CellService, Depends(get_service)]
DbEngine = Annotated[Engine, Depends(get_engine)]
Id = Annotated[int, FastPath(ge=1, le=2**31 - 1)]
DbId = Annotated[int, Field(ge=1, le=2**31 - 1)]
Db = Annotated[Session, Depends(get_db)]
Viewer = Annotated[Role, Depends(require(Role.VIEWER))]
Operator = Annotated[Role, Depends(require(Role.OPERATOR))]
Engineer = Annotated[Role, Depends(require(Role.ENGINEER))]

router = APIRouter(prefix="/api/v1")

ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"description": "malformed request"},
    401: {"description": "not authenticated"},
    403: {"description": "role too low"},
    404: {"description": "not found"},
    409: {"description": "does not fit the cell's state"},
    422: {"description": "invalid input"},
}


def _conflict(exc: Exception) -> HTTPException:
    return HTTPException(409, str(exc))


T = TypeVar("T")


def get_or_404(db: Session, table: type[T], key: int, what: str) -> T:
    row = db.get(table, key)
    if row is None:
        raise HTTPException(404, f"no {what} {key}")
    return row


async def command(svc: CellService, cmd: Any) -> Any:
    """Queue a command for the loop and wait for it; a refusal by the cell's state is a 409."""
    try:
        return await await_ticket(svc.submit(cmd))
    except ControllerError as exc:
        raise _conflict(exc) from None


async def blocking(fn: Callable[..., T], *args: Any) -> T:
    """Blocking work of an async route, in the bounded pool, with the services' errors mapped."""
    try:
        return await run_blocking(fn, *args)
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None
    except Conflict as exc:
        raise _conflict(exc) from None


def in_session(engine: Engine, fn: Callable[..., T], *args: Any) -> T:
    """Call fn(session, *args) in a new session (from a worker thread)."""
    with Session(engine) as s:
        return fn(s, *args)


# --- schemas -------------------------------------------------------------------------------------
HandForce = Annotated[float, Field(ge=-200.0, le=200.0, allow_inf_nan=False)]
Degrees = Annotated[float, Field(ge=-360.0, le=720.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, le=1e5, allow_inf_nan=False)]


class LoopState(BaseModel):
    running: bool
    mode: str | None
    last_tick_age_ms: float | None
    failed_ticks: int
    last_failure: str | None


class Health(BaseModel):
    status: Literal["ok", "stale"]
    loop: LoopState


class SurfaceBase(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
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


class SurfaceUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(
        default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$"
    )
    label: str | None = Field(default=None, max_length=200)


class DemonstrationCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    operator_label: str = Field(default="", max_length=100)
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


class RunUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    operator_label: str = Field(max_length=100)


class Samples(BaseModel):
    columns: list[str]
    rows: list[list[float | None]]


class HumanForce(BaseModel):
    model_config = ConfigDict(extra="forbid")

    force: list[HandForce] = Field(
        min_length=3, max_length=3, description="N, world frame; −z presses down"
    )
    duration_s: float = Field(gt=0.0, le=600.0)
    sector_deg: list[Degrees] | None = Field(default=None, min_length=2, max_length=2)


class Workpiece(BaseModel):
    model_config = ConfigDict(extra="forbid")

    surface: str = Field(min_length=1, max_length=64)
    dense_arc_deg: list[Degrees] | None = Field(default=None, min_length=2, max_length=2)


class ControllerParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mass_kg: list[Positive] = Field(min_length=3, max_length=3)
    damping_n_s_per_m: list[Positive] = Field(min_length=3, max_length=3)


class SafetyEventPublic(BaseModel):
    id: int
    at: datetime
    cell_t_s: float
    reason: str
    detail: str
    backoff: bool
    run_id: int | None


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
    loop_hz: float
    rtf: float
    lag_ms: float
    lag_p99_ms: float
    late_ticks: int
    viewer_url: str | None


class Message(BaseModel):
    detail: str


def _viewer_url(request: Request) -> str | None:
    viewer = getattr(request.app.state, "viewer", None)
    if viewer is None:
        return None
    host = request.app.state.settings.viewer_host
    return f"http://{host}:{viewer.port}/"


def _finite(values: Any) -> list[float]:
    return [float(v) if math.isfinite(float(v)) else 0.0 for v in values]


def _run_public(db: Session, run: Run) -> RunPublic:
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


def _surface_by_name(db: Session, name: str) -> Surface:
    row = db.exec(select(Surface).where(Surface.name == name)).first()
    if row is None:
        raise HTTPException(404, f"no surface named {name!r}")
    return row


# --- routes --------------------------------------------------------------------------------------
STALE_AFTER_S = 0.5  # no tick that read the cell for this long: the loop is stale


@router.get(
    "/health",
    response_model=Health,
    responses={503: {"model": Health, "description": "the control loop is stale or stopped"}},
)
async def health(svc: Service) -> Any:
    """No key needed; never waits for the database or a run's start."""
    h = svc.loop.health
    stale = h.stale(STALE_AFTER_S, expect_ticks=svc.settings.pacing.value == "live")
    body = Health(
        status="stale" if stale else "ok",
        loop=LoopState(
            running=h.running,
            mode=h.mode.name.lower() if h.mode is not None else None,
            last_tick_age_ms=None if h.last_tick_age_s is None else h.last_tick_age_s * 1e3,
            failed_ticks=h.failed_ticks,
            last_failure=h.last_failure,
        ),
    )
    if stale:
        return JSONResponse(status_code=503, content=body.model_dump())
    return body


@router.get("/cell", response_model=CellState, responses=ERRORS)
async def cell(svc: Service, request: Request, _: Viewer) -> CellState:
    snap = svc.loop.snapshot
    if snap is None:
        raise HTTPException(409, "the control loop has not started")
    info = svc.loop.cell.info
    ink = snap.ink_removed
    return CellState(
        backend=info.backend,
        simulated=info.simulated,
        mode=snap.mode.name.lower(),
        phase=snap.phase.name.lower(),
        t_s=snap.t_s,
        tripped=None if snap.tripped is None else snap.tripped.detail,
        surface=svc.surface_name,
        active_run=svc.active_run,
        pos_wp_m=_finite(snap.pos_wp_m),
        f_h=_finite(snap.f_h),
        f_int=_finite(snap.f_int),
        f_env=_finite(snap.f_env),
        f_env_normal_n=snap.f_env_n if math.isfinite(snap.f_env_n) else 0.0,
        mu=snap.mu if math.isfinite(snap.mu) else 0.0,
        in_contact=snap.in_contact,
        ink_removed=ink if math.isfinite(ink) else None,
        loop_hz=snap.timing.achieved_hz,
        rtf=snap.timing.rtf,
        lag_ms=snap.timing.lag_ms,
        lag_p99_ms=snap.timing.lag_p99_ms,
        late_ticks=snap.timing.late_ticks,
        viewer_url=_viewer_url(request),
    )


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


@router.post("/demonstrations", response_model=RunPublic, status_code=201, responses=ERRORS)
async def start_demonstration(
    body: DemonstrationCreate, engine: DbEngine, svc: Service, _: Operator
) -> RunPublic:
    try:
        run = await svc.start_demonstration(
            body.surface, body.operator_label, body.virtual_operator, body.cycles, body.seed
        )
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None
    except (Conflict, ControllerError) as exc:
        raise _conflict(exc) from None
    return await blocking(in_session, engine, _run_public, run)


@router.get("/runs", response_model=list[RunPublic], responses=ERRORS)
def list_runs(
    db: Db,
    _: Viewer,
    surface: str | None = None,
    operator: str | None = None,
    kind: Literal["demonstration", "autonomous"] | None = None,
) -> list[RunPublic]:
    q = select(Run).order_by(col(Run.id))
    if surface is not None:
        q = q.where(Run.surface_id == _surface_by_name(db, surface).id)
    if operator is not None:
        q = q.where(Run.operator_label == operator)
    if kind is not None:
        q = q.where(Run.kind == RunKind(kind).value)
    return [_run_public(db, r) for r in db.exec(q).all()]


def _get_run(db: Session, run_id: int) -> Run:
    return get_or_404(db, Run, run_id, "run")


@router.get("/runs/{run_id}", response_model=RunPublic, responses=ERRORS)
def get_run(run_id: Id, db: Db, _: Viewer) -> RunPublic:
    return _run_public(db, _get_run(db, run_id))


def _run_by_id(db: Session, run_id: int) -> RunPublic:
    return _run_public(db, _get_run(db, run_id))


@router.post("/runs/{run_id}/stop", response_model=RunPublic, responses=ERRORS)
async def stop_run(run_id: Id, engine: DbEngine, svc: Service, _: Operator) -> RunPublic:
    """Never waits for a run being started: it goes onto the loop's queue at once."""
    if svc.active_run != run_id:
        await blocking(in_session, engine, _get_run, run_id)  # 404 for a run that never was
    try:
        await svc.stop_run(run_id)
    except (Conflict, ControllerError) as exc:
        raise _conflict(exc) from None
    return await blocking(in_session, engine, _run_by_id, run_id)


@router.patch("/runs/{run_id}", response_model=RunPublic, responses=ERRORS)
def relabel_run(run_id: Id, body: RunUpdate, db: Db, _: Operator) -> RunPublic:
    run = _get_run(db, run_id)
    run.operator_label = body.operator_label
    db.add(run)
    db.commit()
    db.refresh(run)
    return _run_public(db, run)


@router.delete("/runs/{run_id}", status_code=204, responses=ERRORS)
def delete_run(run_id: Id, db: Db, _: Operator) -> Response:
    from app.tables import SampleChunk

    run = _get_run(db, run_id)
    if run.status == RunStatus.RECORDING.value:
        raise HTTPException(409, f"run {run_id} is recording; stop it first")
    for c in db.exec(select(SampleChunk).where(SampleChunk.run_id == run_id)).all():
        db.delete(c)
    for e in db.exec(select(SafetyEventRow).where(SafetyEventRow.run_id == run_id)).all():
        e.run_id = None
        db.add(e)
    db.delete(run)
    db.commit()
    return Response(status_code=204)


@router.get(
    "/runs/{run_id}/samples",
    response_model=Samples,
    responses={
        **ERRORS,
        200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}}},
    },
)
def run_samples(
    run_id: Id,
    db: Db,
    _: Viewer,
    format: Literal["json", "csv", "parquet"] = "json",
    t0: Annotated[float | None, Query(ge=0.0, le=1e7)] = None,
    t1: Annotated[float | None, Query(ge=0.0, le=1e7)] = None,
    every: Annotated[int, Query(ge=1, le=100000, description="keep every n-th row")] = 1,
) -> Any:
    run = _get_run(db, run_id)
    rows = load_rows(db, int(run.id or 0))
    if t0 is not None:
        rows = rows[rows[:, 0] >= t0]
    if t1 is not None:
        rows = rows[rows[:, 0] <= t1]
    rows = rows[::every]
    if format == "json":
        out = [[None if not math.isfinite(v) else v for v in r] for r in rows.tolist()]
        return Samples(columns=list(COLUMNS), rows=out)
    from app.runfile import write_run_bytes

    data, media = write_run_bytes(rows, dict(run.meta or {}), format)
    return Response(content=data, media_type=media)


@router.post("/sim/human-force", response_model=Message, responses=ERRORS)
async def human_force(body: HumanForce, svc: Service, _: Operator) -> Message:
    f = (body.force[0], body.force[1], body.force[2])
    sector = None if body.sector_deg is None else (body.sector_deg[0], body.sector_deg[1])
    await command(svc, SimPush(f, body.duration_s, sector))
    return Message(detail=f"pushing {list(body.force)} N for {body.duration_s:g} s")


@router.post("/sim/workpiece", response_model=Message, responses=ERRORS)
async def set_workpiece(body: Workpiece, svc: Service, _: Operator) -> Message:
    arc = None if body.dense_arc_deg is None else (body.dense_arc_deg[0], body.dense_arc_deg[1])
    try:
        row = await svc.set_workpiece(body.surface, InkSpec(dense_arc_deg=arc))
    except NotFound as exc:
        raise HTTPException(404, str(exc)) from None
    except (Conflict, ControllerError) as exc:
        raise _conflict(exc) from None
    return Message(detail=f"workpiece: {row.name}, freshly marked")


@router.get("/controller/params", response_model=ControllerParams, responses=ERRORS)
async def get_params(svc: Service, _: Viewer) -> ControllerParams:
    p = svc.loop.controller.admittance.params
    return ControllerParams(mass_kg=list(p.mass_kg), damping_n_s_per_m=list(p.damping_n_s_per_m))


@router.patch("/controller/params", response_model=ControllerParams, responses=ERRORS)
async def set_params(body: ControllerParams, svc: Service, _: Engineer) -> ControllerParams:
    m, b = body.mass_kg, body.damping_n_s_per_m
    params = AdmittanceParams(mass_kg=(m[0], m[1], m[2]), damping_n_s_per_m=(b[0], b[1], b[2]))
    try:
        await await_ticket(svc.submit(SetAdmittance(params)))
    except ValueError as exc:
        # The validator's reason: these values cannot be stable with this cell's payload and rate.
        raise HTTPException(409, str(exc)) from None
    return body


@router.post("/sensors/tare", response_model=Message, responses=ERRORS)
async def tare(svc: Service, _: Operator) -> Message:
    await command(svc, Tare())
    return Message(detail="taring: hands off for a moment")


@router.post("/safety/estop", response_model=Message, responses=ERRORS)
async def estop(svc: Service, _: Viewer) -> Message:
    # Anyone who can see the cell may stop it.
    await command(svc, EStop())
    return Message(detail="e-stop latched; reset to continue")


@router.post("/safety/reset", response_model=Message, responses=ERRORS)
async def reset(svc: Service, _: Operator) -> Message:
    await command(svc, Reset())
    return Message(detail="reset: the cell is idle")


@router.get("/safety/events", response_model=list[SafetyEventPublic], responses=ERRORS)
def safety_events(
    db: Db, _: Viewer, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[SafetyEventPublic]:
    rows = db.exec(
        select(SafetyEventRow).order_by(col(SafetyEventRow.id).desc()).limit(limit)
    ).all()
    return [SafetyEventPublic.model_validate(r.model_dump()) for r in rows]


class Ticket(BaseModel):
    ticket: str
    expires_in_s: float


@router.post("/ws-ticket", response_model=Ticket, responses=ERRORS)
async def ws_ticket(request: Request, role: Viewer) -> Ticket:
    """A single-use ticket for a websocket (`?ticket=…`), valid for 30 s."""
    tokens: TokenStore = request.app.state.tokens
    return Ticket(ticket=tokens.issue(role, 30.0), expires_in_s=30.0)


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    api_key: str = Field(min_length=1, max_length=200)


@router.post("/session", response_model=Message, responses=ERRORS)
async def create_session(body: SessionCreate, request: Request, response: Response) -> Message:
    keys: KeyCache = request.app.state.keys
    role = await keys.role(body.api_key)
    if role is None:
        raise HTTPException(401, "unknown or revoked API key")
    tokens: TokenStore = request.app.state.tokens
    ttl = request.app.state.settings.session_ttl_s
    response.set_cookie(
        SESSION_COOKIE, tokens.issue(role, ttl), httponly=True, samesite="strict", max_age=int(ttl)
    )
    return Message(detail=f"signed in as {role.name.lower()}")
