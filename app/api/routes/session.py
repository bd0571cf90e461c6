"""Signing in: a browser exchanges an API key for an HttpOnly session cookie; a websocket client
gets a short-lived ticket."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from app.api.deps import ERRORS, SESSION_COOKIE, Viewer, identify, not_authenticated, settle
from app.api.schemas import Message, SessionCreate, SessionPublic, Ticket
from app.services.auth import KeyCache, TokenStore

router = APIRouter(prefix="/api/v1")


@router.post("/ws-ticket", response_model=Ticket, responses=ERRORS)
async def ws_ticket(request: Request, role: Viewer) -> Ticket:
    """A single-use ticket for a websocket (`?ticket=…`), valid for 30 s."""
    tokens: TokenStore = request.app.state.tokens
    return Ticket(ticket=tokens.issue(role, 30.0), expires_in_s=30.0)


@router.get("/session", response_model=SessionPublic, responses=ERRORS)
async def read_session(request: Request) -> SessionPublic:
    """Who the caller is: the role of its API key or session cookie (any role; 401 without)."""
    caller = await identify(request)
    if caller.role is None:
        raise not_authenticated(caller)
    return SessionPublic.model_validate({"role": caller.role.name.lower()})


@router.post("/session", response_model=Message, responses=ERRORS)
async def create_session(body: SessionCreate, request: Request, response: Response) -> Message:
    keys: KeyCache = request.app.state.keys
    caller = await settle(request, await keys.role(body.api_key))
    if caller.role is None:
        raise not_authenticated(caller, "unknown or revoked API key")
    role = caller.role
    tokens: TokenStore = request.app.state.tokens
    settings = request.app.state.settings
    ttl = settings.session_ttl_s
    response.set_cookie(
        SESSION_COOKIE,
        tokens.issue(role, ttl),
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,  # behind TLS: never sent over plain HTTP
        max_age=int(ttl),
    )
    return Message(detail=f"signed in as {role.name.lower()}")
