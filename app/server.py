"""The FastAPI application: owns the control loop of the (simulated) cell and serves the first page.

Settings, the cell and the loop are built in the lifespan, never at import.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Request
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from controller.loop import ControlLoop

FRONTEND = Path(__file__).resolve().parent.parent / "frontend"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="POLISHCELL_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    control_hz: float = Field(default=500.0, ge=125.0, le=1000.0)
    surface: str = "whiteboard"
    seed: int = 0


class Health(BaseModel):
    status: str


class CellState(BaseModel):
    backend: str
    simulated: bool
    mode: str
    phase: str
    t_s: float
    tripped: str | None
    surface: str
    pos_wp_m: list[float]
    f_h: list[float] = Field(description="human force, N, world frame")
    f_int: list[float] = Field(description="interaction force at the flange, N")
    f_env: list[float] = Field(description="force of the tool on the workpiece, N")
    f_env_normal_n: float = Field(description="pressing force −F_env,z, N")
    mu: float
    in_contact: bool
    ink_removed: float | None
    loop_hz: float
    rtf: float
    lag_ms: float


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    from app.headless import make_session

    settings: Settings = app.state.settings
    session = make_session(settings.surface, seed=settings.seed, control_hz=settings.control_hz)
    session.loop.start_live()
    app.state.session = session
    try:
        yield
    finally:
        session.loop.stop_live()
        session.cell.close()


def get_loop(request: Request) -> ControlLoop:
    loop: ControlLoop = request.app.state.session.loop
    return loop


LoopDep = Annotated[ControlLoop, Depends(get_loop)]


def _finite(values: Any) -> list[float]:
    return [float(v) if math.isfinite(float(v)) else 0.0 for v in values]


def create_app(settings: Settings | None = None) -> FastAPI:
    app = FastAPI(title="polishcell", version="0.1.0", lifespan=lifespan)
    app.state.settings = settings or Settings()

    @app.get("/api/v1/health", response_model=Health)
    async def health() -> Health:
        return Health(status="ok")

    @app.get("/api/v1/cell", response_model=CellState)
    async def cell(loop: LoopDep, request: Request) -> CellState:
        snap = loop.snapshot
        info = loop.cell.info
        surface = request.app.state.session.config.surface.name
        if snap is None:
            raise RuntimeError("the control loop has not ticked yet")
        ink = snap.ink_removed
        return CellState(
            backend=info.backend,
            simulated=info.simulated,
            mode=snap.mode.name.lower(),
            phase=snap.phase.name.lower(),
            t_s=snap.t_s,
            tripped=None if snap.tripped is None else snap.tripped.detail,
            surface=surface,
            pos_wp_m=_finite(snap.pos_wp_m),
            f_h=_finite(snap.f_h),
            f_int=_finite(snap.f_int),
            f_env=_finite(snap.f_env),
            f_env_normal_n=snap.f_env_n if math.isfinite(snap.f_env_n) else 0.0,
            mu=snap.mu,
            in_contact=snap.in_contact,
            ink_removed=ink if math.isfinite(ink) else None,
            loop_hz=snap.timing.achieved_hz,
            rtf=snap.timing.rtf,
            lag_ms=snap.timing.lag_ms,
        )

    app.mount("/", StaticFiles(directory=FRONTEND, html=True), name="frontend")
    return app


def serve(settings: Settings | None = None) -> None:
    import uvicorn

    settings = settings or Settings()
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")
