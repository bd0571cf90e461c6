"""The FastAPI application: owns the control loop of the (simulated) cell.

Settings, the database engine, the cell, the loop and its threads are built in the lifespan, never
at import.
"""

from __future__ import annotations

import asyncio
import gc
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy import Engine

from app.api import viewer_proxy
from app.api.changes import ChangeNotes
from app.api.fallback import ApiFallback
from app.api.limits import RequestGate, guarded_routes
from app.api.routes import alarms, cell, control, learning, orders, reports, runs, session, surfaces
from app.api.routes import audit as audit_log
from app.api.routes import events as event_log
from app.api.routes import faults as fault_injection
from app.api.ws import router as ws_router
from app.assembly import check_backend
from app.db import bound_threads, make_engine, run_blocking, upgrade
from app.jobs.reports import ReportManager
from app.jobs.training import TrainingManager, fail_abandoned
from app.services import CellService, Conflict, NotFound, mark_interrupted, seed_surfaces
from app.services.alarms import clear_left_active
from app.services.audit import AuditWriter
from app.services.audit import head as audit_head
from app.services.auth import (
    FailureThrottle,
    KeyCache,
    KeyIdCache,
    LocalStations,
    StationCache,
    TokenStore,
)
from app.services.dispatcher import Dispatcher
from app.services.learning import activation
from app.services.telemetry import TelemetryHub
from app.settings import Settings
from controller.errors import ControllerError

FRONTEND = Path(__file__).resolve().parent.parent / "frontend"


JOBS_WATCH_S = 0.5  # how often child jobs are checked for progress and for having died


@dataclass
class _Parts:
    engine: Engine
    service: CellService
    training: TrainingManager
    reports: ReportManager


def _open(settings: Settings) -> _Parts:
    """The blocking part of start-up (migrations, the database, building the simulated cell), run
    in a worker thread so that the event loop stays free."""
    check_backend(settings.backend)  # a backend not built: its reason, before anything changes
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    url = settings.db_url()
    upgrade(url)
    engine = make_engine(url)
    seed_surfaces(engine)
    interrupted = mark_interrupted(engine)
    if interrupted:
        print(f"marked {interrupted} run(s) interrupted by the last shutdown")
    abandoned = fail_abandoned(engine)  # their processes ended with the last server
    if abandoned:
        print(f"marked {abandoned} training run(s) failed: the last server stopped during them")
    clear_left_active(engine)  # a new controller has no latched trip: no alarm stays active
    return _Parts(
        engine=engine,
        service=CellService(settings, engine),
        training=TrainingManager(engine, url),
        reports=ReportManager(settings.data_dir / "reports"),
    )


async def _watch_jobs(training: TrainingManager, reports: ReportManager, hub: TelemetryHub) -> None:
    seen: tuple[object, ...] | None = None
    while True:
        await asyncio.sleep(JOBS_WATCH_S)
        try:
            await run_blocking(training.reap)
            await run_blocking(training.report)
        except Exception as exc:  # a database hiccup: say so, look again next time
            print(f"training watcher: {exc!r}")
        try:
            key = await run_blocking(reports.progress_key)
            if key != seen:
                if seen is not None:
                    hub.publish_event({"type": "changed", "what": "reports"})
                seen = key
        except Exception as exc:  # the disk's trouble: say so, look again next time
            print(f"report watcher: {exc!r}")


async def _log_audit_head(engine: Engine, cell_id: str, every_s: float) -> None:
    """The audit chain's head in the server's log, at start-up and every `every_s`: deleting the
    newest entries together with the head row is found against it."""
    while True:
        try:
            seq, digest = await run_blocking(audit_head, engine, cell_id)
            print(f"audit head {cell_id} #{seq} {digest}", flush=True)
        except Exception as exc:  # a database hiccup: say so, look again next time
            print(f"audit head {cell_id}: not read: {exc!r}", flush=True)
        await asyncio.sleep(every_s)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    # Few worker threads for blocking work (anyio's default is 40).
    bound_threads(settings.db_threads)
    parts = await run_blocking(_open, settings)
    engine, service, training = parts.engine, parts.service, parts.training
    app.state.training = training
    app.state.reports = parts.reports
    app.state.engine = engine
    app.state.service = service
    audit_writer = AuditWriter(engine, settings.cell_id)  # before the first request can come
    audit_writer.start()
    app.state.audit = audit_writer
    app.state.tokens = TokenStore()
    app.state.keys = KeyCache(engine, settings.key_cache_s)
    app.state.key_ids = KeyIdCache(engine, settings.key_cache_s)
    app.state.stations = LocalStations(settings.local_stations, settings.station_tokens)
    app.state.station_tokens = StationCache(engine, settings.key_cache_s)
    app.state.auth_throttle = FailureThrottle(
        free=settings.auth_free_failures,
        window_s=settings.auth_failure_window_s,
        delay_s=settings.auth_delay_s,
        max_delay_s=settings.auth_delay_max_s,
        capacity=settings.auth_clients_tracked,
    )
    hub = TelemetryHub(service.link)
    app.state.hub = hub
    hub.cell_state = lambda: cell.cell_state(service, app.state)
    hub.start()
    service.listeners.append(hub.publish_threadsafe)
    training.listeners.append(hub.publish_threadsafe)
    dispatcher = Dispatcher(service, activation)
    app.state.dispatcher = dispatcher
    watcher = asyncio.create_task(_watch_jobs(training, parts.reports, hub))
    head_log = asyncio.create_task(
        _log_audit_head(engine, settings.cell_id, settings.audit_head_log_s)
    )
    # Everything made so far lives as long as the server: keep the collector from walking it on
    # every full collection (a pause that would hold back the heartbeat the cell watches).
    gc.collect()
    gc.freeze()
    await service.start()  # the cell: after the collection, which would hold back its heartbeat
    dispatcher.start()
    viewer = None
    upstream = None
    if settings.viewer:
        from app.services.viewer import Viewer

        # Building the view starts viser's thread and waits for its port: not on the event loop.
        viewer = await run_blocking(
            Viewer, service.link, settings.viewer_host, settings.viewer_port
        )
        await run_blocking(viewer.start)
        upstream = await run_blocking(viewer_proxy.Upstream, viewer.port)
    app.state.viewer = viewer
    app.state.viewer_upstream = upstream  # the proxy's way to viser's port (/viewer/)
    try:
        yield
    finally:
        # Motion and the spindle first, then the recording (interrupted), then the rest.
        try:
            await service.shutdown()
        finally:
            watcher.cancel()
            head_log.cancel()
            await dispatcher.stop()
            await hub.stop()
            if upstream is not None:
                await upstream.aclose()
            if viewer is not None:
                await run_blocking(viewer.stop)
            await run_blocking(training.close)
            await run_blocking(parts.reports.close)
            await run_blocking(audit_writer.stop)  # what is queued is appended first
            service.link.detach()  # nothing reads the cell's segments any more
            engine.dispose()


def _publish(app: FastAPI, msg: dict[str, object]) -> None:
    hub: TelemetryHub | None = getattr(app.state, "hub", None)
    if hub is not None:  # none before the lifespan has made it
        hub.publish_event(msg)


def create_app(settings: Settings | None = None) -> FastAPI:
    app = FastAPI(title="polishcell", version="0.1.0", lifespan=lifespan)
    settings = app.state.settings = settings or Settings()
    for module in (cell, control, alarms, surfaces, runs, session, learning, orders, reports):
        app.include_router(module.router)
    app.include_router(event_log.router)
    app.include_router(audit_log.router)
    app.include_router(fault_injection.router)  # fault injection in the simulated cell
    app.include_router(ws_router)
    app.include_router(viewer_proxy.router)  # /viewer/: before the frontend's catch-all mount
    # Every command is recorded once answered (app/api/routes/audit.py); inside the gate, so that
    # what it refuses unread never reaches the log.
    app.add_middleware(audit_log.AuditTrail, max_body_bytes=settings.max_body_bytes)
    # A write that changed a collection is announced on the events socket (app/api/changes.py).
    app.add_middleware(ChangeNotes, publish=lambda msg: _publish(app, msg))
    # Bodies over the limit, and keyless requests to routes that need a role, are refused before
    # their bodies are read.
    app.add_middleware(
        RequestGate,
        max_body_bytes=settings.max_body_bytes,
        guarded=guarded_routes(app) if settings.auth else (),
    )

    # The services' errors, answered with their message: routes need not translate them.
    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(exc)})

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(ControllerError)
    async def _refused(request: Request, exc: ControllerError) -> JSONResponse:
        # The cell's state refused a command (a mode, a fault, a simulation-only command).
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Say what is wrong, in one place, without echoing the whole body back.
        detail = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        return JSONResponse(status_code=422, content={"detail": detail})

    # Last: what no route took. API paths get their 405 (with every method of the path) or 404;
    # the rest is the console's files.
    files = StaticFiles(directory=FRONTEND, html=True)
    app.mount("/", ApiFallback(app.router.routes, files), name="frontend")
    return app


def serve(settings: Settings | None = None) -> None:
    import uvicorn

    settings = settings or Settings()
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="info",
        # On SIGTERM, open connections (websockets, a slow download) get this long, then the
        # lifespan's shutdown stops the cell: the process ends within a few seconds.
        timeout_graceful_shutdown=settings.shutdown_grace_s,
        ws_max_size=viewer_proxy.WS_MAX_BYTES,  # viser's messages, through /viewer
        # uvicorn would take X-Forwarded-For from any peer on 127.0.0.1 as the client's address;
        # the app reads it itself, only from POLISHCELL_TRUSTED_PROXIES.
        proxy_headers=False,
        # HTTPS of its own when given a certificate (else plain HTTP, behind a TLS proxy or on
        # the cell's own network).
        ssl_certfile=str(settings.tls_certfile) if settings.tls_certfile else None,
        ssl_keyfile=str(settings.tls_keyfile) if settings.tls_keyfile else None,
    )
