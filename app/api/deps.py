"""What routes depend on: the services, a database session, the caller's role, typed path
parameters, and the helpers that keep routes thin (a loop command, blocking work off the event
loop)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Iterator
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Request
from fastapi import Path as FastPath
from pydantic import Field
from sqlalchemy import Engine
from sqlmodel import Session
from starlette.requests import HTTPConnection

from app.jobs.reports import ReportManager
from app.jobs.training import TrainingManager
from app.services import CellService, await_ticket
from app.services.auth import KeyCache, TokenStore
from app.services.control import Location
from app.services.dispatcher import Dispatcher
from app.services.errors import NotFound
from app.tables import Role
from controller.errors import ControllerError

SESSION_COOKIE = "polishcell_session"
T = TypeVar("T")


# --- the server's parts --------------------------------------------------------------------------
def get_service(request: Request) -> CellService:
    svc: CellService = request.app.state.service
    return svc


def get_engine(request: Request) -> Engine:
    engine: Engine = request.app.state.engine
    return engine


def get_db(request: Request) -> Iterator[Session]:
    """A database session for a synchronous route (run in the bounded worker pool)."""
    with Session(request.app.state.engine) as s:
        yield s


def get_dispatcher(request: Request) -> Dispatcher:
    d: Dispatcher = request.app.state.dispatcher
    return d


def get_training(request: Request) -> TrainingManager:
    mgr: TrainingManager = request.app.state.training
    return mgr


def get_reports(request: Request) -> ReportManager:
    mgr: ReportManager = request.app.state.reports
    return mgr


# --- who is calling ------------------------------------------------------------------------------
def _api_key(request: HTTPConnection) -> str | None:
    """The API key a caller sent (X-API-Key, or Bearer); a key wins over a session cookie."""
    key = request.headers.get("x-api-key")
    auth = request.headers.get("authorization", "")
    if not key and auth.lower().startswith("bearer "):
        key = auth[7:].strip()
    return key or None


async def caller_role(request: HTTPConnection) -> Role | None:
    """The role of a request or a websocket, or None without a valid key or session."""
    if not request.app.state.settings.auth:
        return Role.ADMIN
    key = _api_key(request)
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


def caller_location(request: Request) -> Location | None:
    """Where a caller is, by how it signed in (the same key-first rule as its role): an API key is
    Remote (the MES), the session cookie Local (the cell's screen); None without authentication
    (a local demo), which holds control."""
    if not request.app.state.settings.auth:
        return None
    return Location.REMOTE if _api_key(request) else Location.LOCAL


def require_control(role: Role) -> Callable[..., Awaitable[Role]]:
    """The role, then control: a motion command from the location without it is refused (409)."""
    check_role = require(role)

    async def dep(request: Request) -> Role:
        got = await check_role(request)
        svc: CellService = request.app.state.service
        svc.control.check(caller_location(request))
        return got

    return dep


Service = Annotated[CellService, Depends(get_service)]
DbEngine = Annotated[Engine, Depends(get_engine)]
Db = Annotated[Session, Depends(get_db)]
Dispatch = Annotated[Dispatcher, Depends(get_dispatcher)]
Training = Annotated[TrainingManager, Depends(get_training)]
Reports = Annotated[ReportManager, Depends(get_reports)]
Viewer = Annotated[Role, Depends(require(Role.VIEWER))]
Operator = Annotated[Role, Depends(require(Role.OPERATOR))]
Engineer = Annotated[Role, Depends(require(Role.ENGINEER))]
# Motion commands: the role, and the caller's location must hold control.
OperatorInControl = Annotated[Role, Depends(require_control(Role.OPERATOR))]
EngineerInControl = Annotated[Role, Depends(require_control(Role.ENGINEER))]

# --- typed parameters ----------------------------------------------------------------------------
Id = Annotated[int, FastPath(ge=1, le=2**31 - 1)]
DbId = Annotated[int, Field(ge=1, le=2**31 - 1)]
OrderId = Annotated[str, FastPath(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.:-]+$")]
FileName = Annotated[
    str, FastPath(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*$")
]

ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"description": "malformed request"},
    401: {"description": "not authenticated"},
    403: {"description": "role too low"},
    404: {"description": "not found"},
    409: {"description": "does not fit the cell's state"},
    422: {"description": "invalid input"},
}


# --- keeping routes thin -------------------------------------------------------------------------
def get_or_404(db: Session, table: type[T], key: int, what: str) -> T:
    row = db.get(table, key)
    if row is None:
        raise NotFound(f"no {what} {key}")
    return row


async def command(svc: CellService, cmd: Any) -> Any:
    """Queue a command for the loop and wait for it; a refusal by the cell's state is a 409."""
    try:
        return await await_ticket(svc.submit(cmd))
    except ControllerError as exc:
        raise HTTPException(409, str(exc)) from None


def in_session(engine: Engine, fn: Callable[..., T], *args: Any) -> T:
    """Call fn(session, *args) in a new session (from a worker thread)."""
    with Session(engine) as s:
        return fn(s, *args)
