"""The cell itself: health, its state, the controller's parameters, sensors, safety, and the
simulation's own controls (a person's push, a new workpiece)."""

from __future__ import annotations

import asyncio
import math
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import JSONResponse
from sqlmodel import col, select

from app.api.deps import (
    ERRORS,
    Db,
    Engineer,
    EngineerInControl,
    OperatorInControl,
    Service,
    Stopper,
    Viewer,
    command,
)
from app.api.schemas import (
    JOG_AXES,
    BandsPublic,
    CellState,
    ControllerParams,
    FaultPublic,
    Health,
    HumanForce,
    InkMapPublic,
    JogStart,
    LoopState,
    Message,
    MotionPublic,
    ResetPublic,
    SafetyEventPublic,
    SafetyLimitsPublic,
    Workpiece,
)
from app.cellproc.link import CellLost
from app.services import await_ticket, bands, faults
from app.services.cell import CellService
from app.services.runs import clean_board_warning
from app.tables import SafetyEventRow
from controller.admittance import AdmittanceParams
from controller.commands import Jog, JogHold, JogStop, Retract, SetAdmittance, Tare
from controller.core import JOG_HOLD_S, JOG_SPEED_M_S, RETRACT_M, RETRACT_SPEED_M_S
from controller.modes import Phase
from sim.commands import SimPush
from sim.ink import InkSpec

router = APIRouter(prefix="/api/v1")
STALE_AFTER_S = 0.5  # no tick that read the cell for this long: the loop is stale


@router.get(
    "/health",
    response_model=Health,
    responses={503: {"model": Health, "description": "the control loop is stale or stopped"}},
)
async def health(svc: Service) -> Any:
    """No key needed; never waits for the database or a run's start."""
    h = svc.link.health
    stale = h.stale(STALE_AFTER_S, expect_ticks=svc.settings.pacing.value == "live")
    body = Health(
        status="stale" if stale else "ok",
        loop=LoopState(
            running=h.running,
            mode=h.mode.name.lower() if h.mode is not None else None,
            last_tick_age_ms=None if h.last_tick_age_s is None else h.last_tick_age_s * 1e3,
            failed_ticks=h.failed_ticks,
            last_failure=h.last_failure,
            scheduling=svc.link.scheduling,
        ),
    )
    if stale:
        return JSONResponse(status_code=503, content=body.model_dump())
    return body


@router.get("/cell", response_model=CellState, responses=ERRORS)
async def cell(svc: Service, request: Request, _: Viewer) -> CellState:
    state = cell_state(svc, request.app.state)
    if state is None:
        raise HTTPException(409, "the control loop has not started")
    return state


def cell_state(svc: CellService, app_state: Any) -> CellState | None:
    """The cell's state as `GET /cell` answers it (None before the loop's first snapshot); the
    events socket pushes the same body (`{"type": "cell", …}`) when it changes."""
    snap = svc.link.snapshot
    if snap is None:
        return None
    info = svc.link.info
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
        control_hz=svc.link.config.control_hz,
        loop_hz=snap.timing.achieved_hz,
        rtf=snap.timing.rtf,
        lag_ms=snap.timing.lag_ms,
        lag_p99_ms=snap.timing.lag_p99_ms,
        late_ticks=snap.timing.late_ticks,
        viewer_url=_viewer_url(app_state),
        control=svc.control.location.value,
    )


@router.get("/cell/timing", response_model=dict[str, Any], responses=ERRORS)
async def cell_timing(svc: Service, _: Viewer) -> dict[str, Any]:
    """The cell process's own timing since its window began: each tick's start error against its
    deadline (p50, p99, p99.9, max), late and skipped ticks, the age of the sensor data at each
    tick, the last STOP (the tick that took it, and the ticks to the first zero command), and
    what real-time scheduling the process got."""
    stats: dict[str, Any] = await asyncio.wrap_future(svc.link.query("stats", False))
    return stats


@router.post("/cell/timing/window", response_model=dict[str, Any], responses=ERRORS)
async def cell_timing_window(svc: Service, _: Engineer) -> dict[str, Any]:
    """The timing as `GET /cell/timing` says it, and a new window from now (for a benchmark)."""
    stats: dict[str, Any] = await asyncio.wrap_future(svc.link.query("stats", True))
    return stats


@router.get("/cell/ink", response_model=InkMapPublic, responses=ERRORS)
async def ink_map(svc: Service, _: Viewer) -> InkMapPublic:
    """The current workpiece's marked cells and the fraction of ink left on each, from the loop's
    latest snapshot (about 30 times a second of cell time); 409 on a cell without an ink map."""
    scene = await svc.scene()
    xy = np.round(scene.ink_xy, 6)
    snap = svc.link.snapshot
    left = None
    if snap is not None and math.isfinite(snap.ink_removed):
        left = float(np.clip(1.0 - snap.ink_removed, 0.0, 1.0))
    return InkMapPublic(
        t_s=scene.t_s,
        resolution_m=scene.ink_cell_m,
        x_m=xy[:, 0].tolist(),
        y_m=xy[:, 1].tolist(),
        left=np.round(np.clip(scene.ink_left, 0.0, 1.0), 3).tolist(),
        ink_left=left,
        warning=clean_board_warning(left),
    )


def _viewer_url(app_state: Any) -> str | None:
    # The view is proxied on the app's own origin (app/api/viewer_proxy.py); viser's own port
    # is loopback only.
    return "/viewer/" if getattr(app_state, "viewer", None) is not None else None


def _finite(values: Any) -> list[float]:
    return [float(v) if math.isfinite(float(v)) else 0.0 for v in values]


@router.post("/sim/human-force", response_model=Message, responses=ERRORS)
async def human_force(body: HumanForce, svc: Service, _: OperatorInControl) -> Message:
    f = (body.force[0], body.force[1], body.force[2])
    sector = None if body.sector_deg is None else (body.sector_deg[0], body.sector_deg[1])
    await command(svc, SimPush(f, body.duration_s, sector))
    return Message(detail=f"pushing {list(body.force)} N for {body.duration_s:g} s")


@router.post("/sim/workpiece", response_model=Message, responses=ERRORS)
async def set_workpiece(body: Workpiece, svc: Service, _: OperatorInControl) -> Message:
    arc = None if body.dense_arc_deg is None else (body.dense_arc_deg[0], body.dense_arc_deg[1])
    row = await svc.set_workpiece(body.surface, InkSpec(dense_arc_deg=arc))
    return Message(detail=f"workpiece: {row.name}, freshly marked")


@router.get("/controller/params", response_model=ControllerParams, responses=ERRORS)
async def get_params(svc: Service, _: Viewer) -> ControllerParams:
    p = svc.link.admittance
    return ControllerParams(mass_kg=list(p.mass_kg), damping_n_s_per_m=list(p.damping_n_s_per_m))


@router.patch("/controller/params", response_model=ControllerParams, responses=ERRORS)
async def set_params(
    body: ControllerParams, svc: Service, _: EngineerInControl
) -> ControllerParams:
    m, b = body.mass_kg, body.damping_n_s_per_m
    params = AdmittanceParams(mass_kg=(m[0], m[1], m[2]), damping_n_s_per_m=(b[0], b[1], b[2]))
    try:
        await await_ticket(svc.submit(SetAdmittance(params)))
    except ValueError as exc:
        # The validator's reason: these values cannot be stable with this cell's payload and rate.
        raise HTTPException(409, str(exc)) from None
    return body


@router.post("/sensors/tare", response_model=Message, responses=ERRORS)
async def tare(svc: Service, _: OperatorInControl) -> Message:
    await command(svc, Tare())
    return Message(detail="taring: hands off for a moment")


@router.post("/safety/protective-stop", response_model=Message, responses=ERRORS)
async def protective_stop(svc: Service, who: Stopper) -> Message:
    """The software protective stop (motion and spindle stopped, latched until a
    reset): anyone signed in may press it (a locked console too), and anyone at a local station,
    signed in or not. The emergency stop is the hard-wired one, outside this software."""
    try:
        await svc.protective_stop(f"{who.name}, {who.where}")
    except CellLost as exc:
        # No cell process: nothing can move (motion is refused until a reset starts a new one).
        return Message(detail=f"protective stop: {exc}")
    return Message(detail=f"protective stop latched by {who.name}; reset to continue")


# The path this stop had before it was named for what it is; kept for the clients that use it.
router.add_api_route(
    "/safety/estop",
    protective_stop,
    methods=["POST"],
    response_model=Message,
    responses=ERRORS,
    deprecated=True,
    name="protective_stop",
    summary="Protective Stop (old path: use POST /safety/protective-stop)",
)


def _phase_name(phase: Any) -> str:
    return Phase(int(phase)).name.lower()


@router.post("/motion/retract", response_model=MotionPublic, responses=ERRORS)
async def retract(svc: Service, _: OperatorInControl) -> MotionPublic:
    """Lift the tool straight up off the part, slowly, after a stop: idle only (a latched stop
    is reset first), for whoever holds control, through the same safety checks as any motion."""
    phase = await command(svc, Retract())
    return MotionPublic(
        detail=f"retracting: {RETRACT_M * 1e3:g} mm up at {RETRACT_SPEED_M_S * 1e3:g} mm/s",
        phase=_phase_name(phase),
    )


@router.post("/motion/jog", response_model=MotionPublic, responses=ERRORS)
async def jog(body: JogStart, svc: Service, _: OperatorInControl) -> MotionPublic:
    """Hold-to-run: move along one axis at reduced speed while held. The jog stops unless
    `POST /motion/jog/hold` comes within `hold_ms` of the last (the button let go, or the
    network lost); `POST /motion/jog/stop` ends it at once. Idle only; it never presses."""
    phase = await command(svc, Jog(JOG_AXES[body.direction]))
    return MotionPublic(
        detail=f"jogging {body.direction} at {JOG_SPEED_M_S * 1e3:g} mm/s while held",
        phase=_phase_name(phase),
        hold_ms=JOG_HOLD_S * 1e3,
    )


@router.post("/motion/jog/hold", response_model=MotionPublic, responses=ERRORS)
async def jog_hold(svc: Service, _: OperatorInControl) -> MotionPublic:
    """The button is still held: the jog goes on another `hold_ms`. 409 once it has stopped."""
    phase = await command(svc, JogHold())
    return MotionPublic(detail="held", phase=_phase_name(phase), hold_ms=JOG_HOLD_S * 1e3)


@router.post("/motion/jog/stop", response_model=MotionPublic, responses=ERRORS)
async def jog_stop(svc: Service, _: OperatorInControl) -> MotionPublic:
    """End a jog or a retract at once; the tool holds where it is."""
    phase = await command(svc, JogStop())
    return MotionPublic(detail="stopped: the tool holds", phase=_phase_name(phase))


@router.post("/safety/reset", response_model=ResetPublic, responses=ERRORS)
async def reset(svc: Service, who: OperatorInControl) -> ResetPublic:
    """Clear the latched trip; says which, how many alarms it cleared, and what a simulation still
    injects. Refused (409) while an injected fault would trip the cell again at once."""
    latched = svc.link.tripped
    cleared = await svc.reset(who.name)
    alarms = f"{cleared} alarm(s) cleared" if cleared is not None else "alarms cleared once stored"
    what = f"cleared {latched.reason.value} ({latched.detail})" if latched is not None else ""
    still = await faults.injected(svc)
    parts = ["reset: the cell is idle", what, alarms]
    if still:
        parts.append("faults still injected: " + "; ".join(f["description"] for f in still))
    elif svc.link.info.simulated:
        parts.append("no faults injected")
    return ResetPublic(
        detail="; ".join(p for p in parts if p),
        cleared_reason=None if latched is None else latched.reason.value,
        cleared_detail=None if latched is None else latched.detail,
        alarms_cleared=cleared,
        faults_injected=[FaultPublic.model_validate(f) for f in still],
    )


@router.get("/safety/limits", response_model=SafetyLimitsPublic, responses=ERRORS)
async def safety_limits(svc: Service, _: Viewer) -> SafetyLimitsPublic:
    """The limits the controller runs with now (force, speed, workspace, watchdogs)."""
    return SafetyLimitsPublic.model_validate(svc.link.limits.model_dump())


@router.get("/safety/bands", response_model=BandsPublic, responses=ERRORS)
def normal_bands(
    db: Db, _: Viewer, surface: Annotated[str, Query(min_length=1, max_length=64)]
) -> BandsPublic:
    """The trends' normal bands on a surface: from the runs that trained its active model (not
    every demonstration: a naive operator's runs are not the skill), or before a model is active
    there, from its completed demonstrations. Beside the limits; they are not limits."""
    return BandsPublic.model_validate({**bands.bands(db, surface)._asdict(), "rules": bands.RULES})


@router.get("/safety/events", response_model=list[SafetyEventPublic], responses=ERRORS)
def safety_events(
    db: Db, _: Viewer, limit: Annotated[int, Query(ge=1, le=1000)] = 100
) -> list[SafetyEventPublic]:
    rows = db.exec(
        select(SafetyEventRow).order_by(col(SafetyEventRow.id).desc()).limit(limit)
    ).all()
    return [SafetyEventPublic.model_validate(r.model_dump()) for r in rows]
