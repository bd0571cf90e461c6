"""What routes depend on: the services, a database session, the caller's role, typed path
parameters, and the helpers that keep routes thin (a loop command, blocking work off the event
loop)."""

from __future__ import annotations

import asyncio
import math
import re
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from datetime import datetime
from typing import Annotated, Any, NamedTuple, TypeVar
from urllib.parse import urlsplit

import anyio
import anyio.to_thread
from fastapi import Depends, HTTPException, Request, WebSocket
from fastapi import Path as FastPath
from fastapi.dependencies.models import Dependant
from fastapi.responses import JSONResponse
from pydantic import BeforeValidator, Field
from sqlalchemy import Engine
from sqlmodel import Session
from starlette.requests import HTTPConnection

from app.jobs.reports import ReportManager
from app.jobs.training import TrainingManager
from app.services import CellService, await_ticket
from app.services.auth import (
    FailureThrottle,
    Grant,
    Holder,
    KeyCache,
    KeyIdCache,
    LocalStations,
    StationCache,
    TokenStore,
    client_address,
)
from app.services.control import Location
from app.services.dispatcher import Dispatcher
from app.services.errors import NotFound
from app.services.identity import OPEN_NAME, Principal, Via
from app.tables import Role
from controller.errors import ControllerError

SESSION_COOKIE = "polishcell_session"
STATION_COOKIE = "polishcell_station"  # a local station's token, set once on its browser
NOBODY_AT_STATION = "nobody signed in"
T = TypeVar("T")


# --- the server's parts --------------------------------------------------------------------------
def get_service(request: Request) -> CellService:
    svc: CellService = request.app.state.service
    return svc


def get_engine(request: Request) -> Engine:
    engine: Engine = request.app.state.engine
    return engine


# Sessions open at once for routes, well inside the engine's pool (5 + 10 overflow connections)
# beside the other users of connections (the recorder, key lookups, `run_blocking` work).
DB_SESSIONS = 8


async def get_db(request: Request) -> AsyncIterator[Session]:
    """A database session for a synchronous route (which runs in the bounded worker pool).

    A sync route's session keeps its connection until its answer has been serialized, and that
    takes a worker thread again. Unbounded, a burst of requests (16 at once) would hold every
    pooled connection while waiting for a thread, and the threads would wait for a connection:
    every database route stuck for the pool's 30 s timeout, then 500s. So at most `DB_SESSIONS`
    sessions exist at once; a request beyond them waits here, holding neither."""
    gate: asyncio.Semaphore | None = getattr(request.app.state, "db_sessions", None)
    if gate is None:  # made on the event loop, on first use
        gate = request.app.state.db_sessions = asyncio.Semaphore(DB_SESSIONS)
    async with gate:
        s = Session(request.app.state.engine)  # connects on first use, in the route's thread
        try:
            yield s
        finally:
            # Closing returns the connection (a rollback: I/O). Off the event loop, on a thread
            # of its own (not one a waiting route may hold), and even when the request was
            # cancelled: an unclosed session would keep its connection.
            with anyio.CancelScope(shield=True):
                await anyio.to_thread.run_sync(s.close, limiter=anyio.CapacityLimiter(1))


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
NOT_AUTHENTICATED = "an API key (X-API-Key or Bearer) or a session is required"


def _api_key(request: HTTPConnection) -> str | None:
    """The API key a caller sent (X-API-Key, or Bearer); a key wins over a session cookie."""
    key = request.headers.get("x-api-key")
    auth = request.headers.get("authorization", "")
    if not key and auth.lower().startswith("bearer "):
        key = auth[7:].strip()
    return key or None


def has_credential(conn: HTTPConnection) -> bool:
    """Did the caller send anything to authenticate by (valid or not)?"""
    return _api_key(conn) is not None or bool(conn.cookies.get(SESSION_COOKIE))


class Caller(NamedTuple):
    principal: Principal | None  # None: not authenticated
    delay_s: float = 0.0  # how long this refusal was held (repeated failures are slowed)
    locked: bool = False  # a browser session idle past console_lock_s: it reads, and may STOP

    @property
    def role(self) -> Role | None:
        return self.principal.role if self.principal is not None else None


def client_of(conn: HTTPConnection) -> str:
    """The caller's address: the socket's peer, or what a trusted proxy says it forwarded."""
    settings = conn.app.state.settings
    peer = conn.client.host if conn.client is not None else None
    return client_address(peer, conn.headers.get("x-forwarded-for"), settings.trusted_proxies)


async def station_of(conn: HTTPConnection) -> str | None:
    """The name of the local station a request comes from, or None: its address is one of
    POLISHCELL_LOCAL_STATIONS and, where the station needs one, it carries its token's cookie."""
    stations: LocalStations = conn.app.state.stations
    address = client_of(conn)
    if not stations.listed(address):
        return None
    if not stations.needs_token(address):
        return f"station {address}"
    token = conn.cookies.get(STATION_COOKIE)
    if not token:
        return None
    cache: StationCache = conn.app.state.station_tokens
    return await cache.get(token)


async def settle(
    conn: HTTPConnection, principal: Principal | None, *, slow: bool = True, locked: bool = False
) -> Caller:
    """The outcome of a credential the caller sent: a success is answered at once; a failure is
    counted and, after the first few, held (asyncio.sleep: the event loop runs on). A success
    neither waits nor forgets the address's failures: only their window does."""
    if principal is not None:
        # Somebody at the cell's screen (a locked console is nobody: it cannot answer Remote).
        if principal.location is Location.LOCAL and not locked:
            svc: CellService = conn.app.state.service
            svc.control.seen_local()
        return Caller(principal, locked=locked)
    if not slow:
        return Caller(None)
    throttle: FailureThrottle = conn.app.state.auth_throttle
    client = client_of(conn)
    delay = throttle.failed(client)
    if delay > 0:
        # Said as the hold begins, so that a client guessing keys shows in the log meanwhile.
        print(f"authentication failed again from {client}: answered in {delay:g} s", flush=True)
        await asyncio.sleep(delay)
    return Caller(None, delay)


def principal_for(
    holder: Holder, location: Location, address: str, via: Via, station: str | None
) -> Principal:
    return Principal(holder.name, holder.role, location, address, via, holder.key_id, station)


async def key_principal(conn: HTTPConnection, key: str) -> Principal | None:
    """Whom an API key belongs to, as a caller: always Remote (the MES, a script)."""
    keys: KeyCache = conn.app.state.keys
    holder = await keys.get(key)
    if holder is None:
        return None
    return principal_for(holder, Location.REMOTE, client_of(conn), Via.KEY, None)


async def identify(conn: HTTPConnection, *, slow: bool = True) -> Caller:
    """Who a request or a websocket is, by its API key or session cookie (the key first). A key
    is Remote; a session is Local only from a local station. Without any credential nothing was
    guessed: no failure is counted."""
    if not conn.app.state.settings.auth:
        return Caller(Principal(OPEN_NAME, Role.ADMIN, None, client_of(conn), Via.OPEN))
    key = _api_key(conn)
    if key:
        return await settle(conn, await key_principal(conn, key), slow=slow)
    cookie = conn.cookies.get(SESSION_COOKIE)
    if cookie:
        tokens: TokenStore = conn.app.state.tokens
        granted = tokens.get(cookie, Grant.SESSION)
        if granted is not None and granted.holder.key_id:
            # The key the session was made from, revoked meanwhile: the session ends with it.
            key_ids: KeyIdCache = conn.app.state.key_ids
            if await key_ids.get(str(granted.holder.key_id)) is None:
                tokens.revoke(cookie)
                granted = None
        if granted is None:
            return await settle(conn, None, slow=slow)
        station = await station_of(conn)
        location = Location.LOCAL if station is not None else Location.REMOTE
        principal = principal_for(granted.holder, location, client_of(conn), Via.SESSION, station)
        locked = granted.idle_s > conn.app.state.settings.console_lock_s
        return await settle(conn, principal, slow=slow, locked=locked)
    return Caller(None)


def not_authenticated(caller: Caller, detail: str = NOT_AUTHENTICATED) -> HTTPException:
    """The 401 for a caller; a slowed one says how long it was held."""
    headers = None
    if caller.delay_s > 0:
        headers = {
            "Retry-After": str(max(1, math.ceil(caller.delay_s))),
            "X-Auth-Delay-Ms": str(round(caller.delay_s * 1000)),
        }
    return HTTPException(401, detail, headers=headers)


def locked_out(conn: HTTPConnection) -> HTTPException:
    minutes = conn.app.state.settings.console_lock_s / 60
    return HTTPException(
        401,
        f"this console locked after {minutes:g} min without use: sign in again (PIN or key); "
        "the STOP still works",
        headers={"X-Console-Locked": "1"},
    )


async def caller_role(request: HTTPConnection) -> Role | None:
    """The role of a request or a websocket, or None without a valid key or session."""
    return (await identify(request)).role


_ROLE_CHECKS: set[Callable[..., Any]] = set()  # the dependencies that refuse a caller without one


def _admit(request: Request, caller: Caller, command: bool = True) -> Principal:
    """The caller, authenticated and (for a command) not locked, remembered on the request; a
    command from a session restarts its idle time."""
    principal = caller.principal
    if principal is None:
        raise not_authenticated(caller)
    request.state.principal = principal
    if command and request.method not in SAFE_METHODS:
        if caller.locked:
            raise locked_out(request)
        cookie = request.cookies.get(SESSION_COOKIE)
        if principal.via is Via.SESSION and cookie:
            tokens: TokenStore = request.app.state.tokens
            tokens.touch(cookie)
    return principal


def require(role: Role, command: bool = True) -> Callable[..., Awaitable[Principal]]:
    """The caller with at least `role`; a POST that changes nothing (`command=False`: a
    websocket's ticket) is allowed to a locked console too."""

    # Async, so that checking a key never takes a worker thread from the pool the database uses.
    async def dep(request: Request) -> Principal:
        principal = _admit(request, await identify(request), command)
        origin = cross_site_command(request)
        if origin is not None:
            raise HTTPException(403, f"pages from {origin} may not send commands with this session")
        if principal.role < role:
            raise HTTPException(
                403,
                f"this needs the {role.name.lower()} role; "
                f"{principal.name} has {principal.role.name.lower()}",
            )
        return principal

    _ROLE_CHECKS.add(dep)
    return dep


async def stopper(request: Request) -> Principal:
    """Who presses the STOP: anyone authenticated (a locked console too, and never slowed for a
    valid key), or anyone at a local station, signed in or not."""
    caller = await identify(request)
    if caller.principal is None:
        station = await station_of(request)
        if station is None:
            raise not_authenticated(caller)
        caller = Caller(
            Principal(
                NOBODY_AT_STATION,
                Role.VIEWER,
                Location.LOCAL,
                client_of(request),
                Via.STATION,
                None,
                station,
            )
        )
    principal = caller.principal
    assert principal is not None
    request.state.principal = principal
    return principal


def needs_role(dependant: Dependant) -> bool:
    """Does a route (by its dependencies) refuse a caller without a role?"""
    return any(d.call in _ROLE_CHECKS or needs_role(d) for d in dependant.dependencies)


# --- where a browser's websocket comes from ------------------------------------------------------
def _host_port(scheme: str, netloc: str) -> str:
    netloc = netloc.lower()
    default = {"http": ":80", "https": ":443"}.get(scheme, "")
    return netloc[: -len(default)] if default and netloc.endswith(default) else netloc


def origin_allowed(origin: str | None, host: str | None, allowed: Sequence[str]) -> bool:
    """May a page from `origin` open a websocket on `host` (the request's Host header)?

    No Origin: not a browser (a browser always sends one), so no page can be riding on a
    visitor's cookie. Otherwise the origin must be one of `allowed` (normalized by Settings) or,
    by default, the request's own host: the app's own pages."""
    if origin is None:
        return True
    o = origin.strip().lower().rstrip("/")
    if o in allowed:
        return True
    parts = urlsplit(o)
    if parts.scheme not in ("http", "https") or not parts.netloc or not host:
        return False
    return _host_port(parts.scheme, parts.netloc) == _host_port(parts.scheme, host)


def foreign_origin(conn: HTTPConnection) -> str | None:
    """The Origin of a websocket or request from a page the app did not serve (nor allowed_origins
    names), or None. A websocket is checked before its credentials: a page elsewhere must not ride
    on a visitor's session cookie."""
    origin = conn.headers.get("origin")
    allowed = conn.app.state.settings.allowed_origins
    return None if origin_allowed(origin, conn.headers.get("host"), allowed) else origin


SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def cross_site_command(request: Request) -> str | None:
    """The foreign Origin of a request that changes something on the strength of the session
    cookie alone, or None. The cookie is SameSite=Strict, but a page on another port of the same
    host is the same site to a browser; an API key is never sent by a browser on its own."""
    if request.method in SAFE_METHODS or _api_key(request) is not None:
        return None
    return foreign_origin(request)


async def refuse_socket(ws: WebSocket, status: int, detail: str, close_code: int) -> None:
    """Refuse a websocket before accepting it: in HTTP (status and detail) where the server can,
    else by closing it with `close_code`."""
    if "websocket.http.response" in ws.scope.get("extensions", {}):
        await ws.send_denial_response(JSONResponse({"detail": detail}, status_code=status))
    else:
        await ws.close(code=close_code, reason=detail.encode()[:120].decode(errors="ignore"))


def require_control(role: Role) -> Callable[..., Awaitable[Principal]]:
    """The role, then control: a command from the location without it is refused (409)."""
    check_role = require(role)

    async def dep(request: Request) -> Principal:
        got = await check_role(request)
        svc: CellService = request.app.state.service
        svc.control.check(got.location)
        return got

    _ROLE_CHECKS.add(dep)
    return dep


Service = Annotated[CellService, Depends(get_service)]
DbEngine = Annotated[Engine, Depends(get_engine)]
Db = Annotated[Session, Depends(get_db)]
Dispatch = Annotated[Dispatcher, Depends(get_dispatcher)]
Training = Annotated[TrainingManager, Depends(get_training)]
Reports = Annotated[ReportManager, Depends(get_reports)]
Viewer = Annotated[Principal, Depends(require(Role.VIEWER))]
# A viewer's request that changes nothing, though it is a POST (a websocket's ticket): a locked
# console may still watch.
Watcher = Annotated[Principal, Depends(require(Role.VIEWER, command=False))]
Operator = Annotated[Principal, Depends(require(Role.OPERATOR))]
Engineer = Annotated[Principal, Depends(require(Role.ENGINEER))]
Admin = Annotated[Principal, Depends(require(Role.ADMIN))]
# Commands that move or change the cell: the role, and the caller's location must hold control.
OperatorInControl = Annotated[Principal, Depends(require_control(Role.OPERATOR))]
EngineerInControl = Annotated[Principal, Depends(require_control(Role.ENGINEER))]
# The STOP: anyone signed in, or anyone at a local station.
Stopper = Annotated[Principal, Depends(stopper)]

# --- typed parameters ----------------------------------------------------------------------------
Id = Annotated[int, FastPath(ge=1, le=2**31 - 1)]
DbId = Annotated[int, Field(ge=1, le=2**31 - 1)]

_DATE_AND_TIME = re.compile(r"\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}")


def _date_and_time(value: object) -> object:
    """A date-time in a query is a date and a time of day: on its own pydantic also takes a number
    (seconds since 1970) or a bare date, which the schema's `date-time` does not admit."""
    if isinstance(value, str) and not _DATE_AND_TIME.match(value):
        raise ValueError(
            f"expected an ISO 8601 date and time such as 2026-12-18T09:00:00Z (naive is UTC), "
            f"got {value[:40]!r}"
        )
    return value


DateTime = Annotated[datetime, BeforeValidator(_date_and_time)]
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
    413: {"description": "request body over the limit (POLISHCELL_MAX_BODY_BYTES)"},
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
