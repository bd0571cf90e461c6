"""The FastAPI application: owns the control loop of the (simulated) cell.

Settings, the database engine, the cell, the loop and its threads are built in the lifespan, never
at import.
"""

from __future__ import annotations

import gc
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from app.api import router
from app.api_learning import activation
from app.api_learning import router as learning_router
from app.api_reports import router as reports_router
from app.auth import TokenStore
from app.db import make_engine, upgrade
from app.orders import Dispatcher
from app.report_jobs import ReportManager
from app.services import CellService, mark_interrupted, seed_surfaces
from app.settings import Settings
from app.telemetry import TelemetryHub
from app.training import TrainingManager
from app.ws import router as ws_router

GIL_SWITCH_S = 0.0005
FRONTEND = Path(__file__).resolve().parent.parent / "frontend"


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    # The loop thread gives up the GIL in every MuJoCo step and sleep; with the default 5 ms
    # switch interval, each time it wants it back a busy request or telemetry thread may keep it
    # for up to 5 ms. 0.5 ms bounds that wait at a small cost in switching.
    sys.setswitchinterval(GIL_SWITCH_S)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    url = settings.db_url()
    upgrade(url)
    engine = make_engine(url)
    seed_surfaces(engine)
    interrupted = mark_interrupted(engine)
    if interrupted:
        print(f"marked {interrupted} run(s) interrupted by the last shutdown")
    service = CellService(settings, engine)
    training = TrainingManager(engine, url)
    service.training = training
    app.state.training = training
    app.state.reports = ReportManager(settings.data_dir / "reports")
    app.state.engine = engine
    app.state.service = service
    app.state.tokens = TokenStore()
    service.start()
    hub = TelemetryHub(service.loop)
    app.state.hub = hub
    hub.start()
    service.listeners.append(hub.publish_threadsafe)
    training.listeners.append(hub.publish_threadsafe)
    dispatcher = Dispatcher(service, activation)
    dispatcher.start()
    # Everything made so far lives as long as the server: keep the collector from walking it on
    # every full collection (a pause that stops the loop's thread with all the others).
    gc.collect()
    gc.freeze()
    viewer = None
    if settings.viewer:
        from app.viewer import Viewer

        viewer = Viewer(service.loop, settings.viewer_host, settings.viewer_port)
        viewer.start()
    app.state.viewer = viewer
    try:
        yield
    finally:
        if viewer is not None:
            viewer.stop()
        await dispatcher.stop()
        await hub.stop()
        training.close()
        app.state.reports.close()
        service.close()
        engine.dispose()


def create_app(settings: Settings | None = None) -> FastAPI:
    app = FastAPI(title="polishcell", version="0.1.0", lifespan=lifespan)
    app.state.settings = settings or Settings()
    app.include_router(router)
    app.include_router(learning_router)
    app.include_router(reports_router)
    app.include_router(ws_router)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Say what is wrong, in one place, without echoing the whole body back.
        detail = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        return JSONResponse(status_code=422, content={"detail": detail})

    app.mount("/", StaticFiles(directory=FRONTEND, html=True), name="frontend")
    return app


def serve(settings: Settings | None = None) -> None:
    import uvicorn

    settings = settings or Settings()
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")
