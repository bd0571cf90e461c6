"""Signing in: a browser exchanges an API key, or at a local station a person's name and PIN, for
an HttpOnly session cookie; a websocket client gets a short-lived ticket. A local station's browser
is registered once with the station's token (`polishcell stations add`)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response
from sqlalchemy import Engine
from sqlmodel import Session

from app.api.deps import (
    ERRORS,
    SESSION_COOKIE,
    STATION_COOKIE,
    Watcher,
    client_of,
    identify,
    key_principal,
    locked_out,
    not_authenticated,
    principal_for,
    settle,
    station_of,
)
from app.api.schemas import (
    Message,
    SessionByKey,
    SessionCreate,
    SessionPublic,
    SessionUnlock,
    StationPublic,
    StationRegister,
    Ticket,
)
from app.db import run_blocking
from app.services.auth import (
    Grant,
    Holder,
    LocalStations,
    StationCache,
    TokenStore,
    holder_by_pin,
    pin_matches,
)
from app.services.control import Location
from app.services.identity import Principal, Via
from app.tables import ApiKey, Role

router = APIRouter(prefix="/api/v1")
TICKET_S = 30.0
STATION_COOKIE_S = 365 * 24 * 3600


def _holder(p: Principal) -> Holder:
    assert p.key_id is not None or p.via is Via.OPEN
    return Holder(p.key_id or 0, p.name, p.role)


@router.post("/ws-ticket", response_model=Ticket, responses=ERRORS)
async def ws_ticket(request: Request, who: Watcher) -> Ticket:
    """A single-use ticket for a websocket (`?ticket=…`), valid for 30 s. It is only a ticket:
    never a session cookie."""
    tokens: TokenStore = request.app.state.tokens
    return Ticket(ticket=tokens.issue(_holder(who), TICKET_S, Grant.TICKET), expires_in_s=TICKET_S)


@router.get("/session", response_model=SessionPublic, responses=ERRORS)
async def read_session(request: Request) -> SessionPublic:
    """Who the caller is: name, role, Local or Remote, and whether its session is locked (any
    role; 401 without)."""
    caller = await identify(request)
    p = caller.principal
    if p is None:
        raise not_authenticated(caller)
    return SessionPublic(
        role=p.role.name.lower(),  # type: ignore[arg-type]
        name=p.name,
        location=p.location.value if p.location is not None else "open",
        via=p.via.value,  # type: ignore[arg-type]
        station=p.station,
        locked=caller.locked,
        lock_after_s=request.app.state.settings.console_lock_s,
        by_pin=_by_pin(request, p),
    )


def _by_pin(request: Request, p: Principal) -> bool:
    cookie = request.cookies.get(SESSION_COOKIE)
    if p.via is not Via.SESSION or not cookie:
        return False
    tokens: TokenStore = request.app.state.tokens
    granted = tokens.get(cookie, Grant.SESSION)
    return granted is not None and granted.by_pin


def _set_session(request: Request, response: Response, holder: Holder, by_pin: bool) -> None:
    tokens: TokenStore = request.app.state.tokens
    settings = request.app.state.settings
    ttl = settings.session_ttl_s
    old = request.cookies.get(SESSION_COOKIE)
    if old:  # signing in again ends the session this browser had
        tokens.revoke(old)
    response.set_cookie(
        SESSION_COOKIE,
        tokens.issue(holder, ttl, Grant.SESSION, by_pin=by_pin),
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,  # behind TLS: never sent over plain HTTP
        max_age=int(ttl),
    )


@router.post("/session", response_model=Message, responses=ERRORS)
async def create_session(body: SessionCreate, request: Request, response: Response) -> Message:
    """Sign in by an API key, or at a local station by name and PIN. The session is Local only
    while its requests come from a local station."""
    station = await station_of(request)
    location = Location.LOCAL if station is not None else Location.REMOTE
    address = client_of(request)
    if isinstance(body, SessionByKey):
        caller = await settle(request, await key_principal(request, body.api_key))
        if caller.principal is None:
            raise not_authenticated(caller, "unknown or revoked API key")
        holder, by_pin = _holder(caller.principal), False
    else:
        if station is None:
            raise HTTPException(
                403,
                f"PIN sign-in is for local stations only ({address} is not one): "
                "sign in with an API key",
            )
        found = await run_blocking(holder_by_pin, request.app.state.engine, body.name, body.pin)
        who = (
            None if found is None else principal_for(found, location, address, Via.SESSION, station)
        )
        caller = await settle(request, who)
        if found is None:
            raise not_authenticated(caller, "unknown name or wrong PIN")
        holder, by_pin = found, True
    request.state.principal = principal_for(holder, location, address, Via.SESSION, station)
    _set_session(request, response, holder, by_pin)
    return Message(detail=f"signed in as {holder.role.name.lower()}: {holder.name}")


@router.delete("/session", response_model=Message, responses=ERRORS)
async def end_session(request: Request, response: Response) -> Message:
    """Sign out: the session cookie stops working at once."""
    cookie = request.cookies.get(SESSION_COOKIE)
    tokens: TokenStore = request.app.state.tokens
    if cookie:
        granted = tokens.get(cookie, Grant.SESSION)
        if granted is not None:
            request.state.principal = Principal(
                granted.holder.name,
                granted.holder.role,
                None,
                client_of(request),
                Via.SESSION,
                granted.holder.key_id,
            )
        tokens.revoke(cookie)
    response.delete_cookie(SESSION_COOKIE)
    return Message(detail="signed out")


@router.post("/session/activity", response_model=Message, responses=ERRORS)
async def session_activity(request: Request) -> Message:
    """The operator touched the console: a session's idle time starts again (a locked one stays
    locked: unlock it with the PIN)."""
    caller = await identify(request)
    if caller.principal is None or caller.principal.via is not Via.SESSION:
        raise not_authenticated(caller, "a session is required")
    if caller.locked:
        raise locked_out(request)
    tokens: TokenStore = request.app.state.tokens
    tokens.touch(request.cookies[SESSION_COOKIE])
    return Message(detail="active")


def _pin_of(engine: Engine, key_id: int) -> str | None:
    with Session(engine) as s:
        row = s.get(ApiKey, key_id)
        return None if row is None or row.revoked else row.pin_hash


@router.post("/session/unlock", response_model=Message, responses=ERRORS)
async def unlock_session(body: SessionUnlock, request: Request) -> Message:
    """Unlock a locked session with its person's PIN (a key's session signs in again instead)."""
    caller = await identify(request)
    p = caller.principal
    if p is None or p.via is not Via.SESSION or p.key_id is None:
        raise not_authenticated(caller, "a session is required")
    stored = await run_blocking(_pin_of, request.app.state.engine, p.key_id)
    if stored is None:
        raise HTTPException(409, f"{p.name} has no PIN: sign in again with the key")
    if not await run_blocking(pin_matches, body.pin, stored):
        raise not_authenticated(await settle(request, None), "wrong PIN")
    request.state.principal = p
    tokens: TokenStore = request.app.state.tokens
    tokens.touch(request.cookies[SESSION_COOKIE])
    return Message(detail=f"unlocked: {p.name}")


@router.get("/station", response_model=StationPublic, responses=ERRORS)
async def read_station(request: Request) -> StationPublic:
    """Is this client a local station (no sign-in needed to ask)?"""
    stations: LocalStations = request.app.state.stations
    address = client_of(request)
    listed = stations.listed(address)
    return StationPublic(
        address=address,
        listed=listed,
        token_required=listed and stations.needs_token(address),
        station=await station_of(request),
    )


@router.post("/station", response_model=StationPublic, responses=ERRORS)
async def register_station(
    body: StationRegister, request: Request, response: Response
) -> StationPublic:
    """Register this browser as a local station by the station's token: an HttpOnly cookie keeps
    it. Only from an address in POLISHCELL_LOCAL_STATIONS."""
    stations: LocalStations = request.app.state.stations
    address = client_of(request)
    if not stations.listed(address):
        raise HTTPException(403, f"{address} is not a local station address")
    cache: StationCache = request.app.state.station_tokens
    name = await cache.get(body.token)
    caller = await settle(request, None if name is None else _station_principal(name, address))
    if name is None:
        raise not_authenticated(caller, "unknown or revoked station token")
    response.set_cookie(
        STATION_COOKIE,
        body.token,
        httponly=True,
        samesite="strict",
        secure=request.app.state.settings.cookie_secure,
        max_age=STATION_COOKIE_S,
    )
    return StationPublic(address=address, listed=True, token_required=True, station=name)


def _station_principal(name: str, address: str) -> Principal:
    return Principal(
        f"station {name}", Role.VIEWER, Location.LOCAL, address, Via.STATION, None, name
    )
