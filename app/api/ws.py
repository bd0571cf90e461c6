"""Websocket routes. Browsers cannot set headers on a websocket: they authenticate by the session
cookie or by a short-lived, single-use ticket in the query string (`POST /api/v1/ws-ticket`); other
clients may send an API key. A browser's socket must come from the app's own pages (or
`allowed_origins`): a page elsewhere is refused even with the visitor's cookie.

The sockets open at once are bounded, in all (`ws_clients_max`) and per credential
(`ws_clients_per_key`): one beyond is accepted and closed with 1013 (try again later) and the bound
in its reason, which a browser's WebSocket reads from its close event (a refusal in HTTP reaches
a page only as a bare error)."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.api.deps import (
    SESSION_COOKIE,
    _api_key,
    client_of,
    foreign_origin,
    identify,
    refuse_socket,
    settle,
)
from app.api.limits import TRY_AGAIN_LATER, SocketSlots
from app.services.auth import Grant, Granted, TokenStore, hash_key
from app.services.identity import Principal, Via
from app.services.telemetry import QUEUE_EVENTS, QUEUE_FRAMES, Client, TelemetryHub

router = APIRouter()


async def _ws_principal(
    ws: WebSocket, ticket: str | None, granted: Granted | None
) -> Principal | None:
    """Who opens the socket: by its ticket (only a ticket: a session cookie's value is no ticket),
    else by its API key or session cookie."""
    if ticket:
        who = None
        if granted is not None:
            h = granted.holder
            who = Principal(h.name, h.role, None, client_of(ws), Via.TICKET, h.key_id)
        return (await settle(ws, who)).principal
    return (await identify(ws)).principal


async def _serve(
    ws: WebSocket,
    clients: set[Client],
    queue_size: int,
    greet: Callable[[Client], None] | None = None,
) -> None:
    # A ticket is spent as it arrives, whatever comes of the socket: the server's log names the
    # path with its query string.
    ticket = ws.query_params.get("ticket")
    tokens: TokenStore = ws.app.state.tokens
    granted = tokens.get(ticket, Grant.TICKET, consume=True) if ticket else None
    origin = foreign_origin(ws)
    if origin is not None:
        await refuse_socket(ws, 403, f"pages from {origin} may not open this socket", 1008)
        return
    who = await _ws_principal(ws, ticket, granted)
    if who is None:
        await ws.close(code=4401, reason="a ticket, session cookie or API key is required")
        return
    slots = _slots(ws)
    owner = _owner(ws, who, ticket)
    refused = slots.take(owner)
    if refused is not None:
        await ws.accept()
        await ws.close(code=TRY_AGAIN_LATER, reason=refused)
        return
    try:
        await _stream(ws, clients, queue_size, greet)
    finally:
        slots.give_back(owner)


def _slots(ws: WebSocket) -> SocketSlots:
    slots: SocketSlots | None = getattr(ws.app.state, "socket_slots", None)
    if slots is None:  # made on the event loop, on first use
        settings = ws.app.state.settings
        slots = SocketSlots(settings.ws_clients_max, settings.ws_clients_per_key)
        ws.app.state.socket_slots = slots
    return slots


def _owner(ws: WebSocket, who: Principal, ticket: str | None) -> str:
    """Whose socket it is, for the bound per credential: the key's id (the sessions and tickets
    made from a key are its own), else the digest of the key or cookie it came by, else its
    address (a ticket is spent once: its own digest would bound nothing)."""
    if who.key_id is not None:
        return f"key {who.key_id}"
    credential = None if ticket else (_api_key(ws) or ws.cookies.get(SESSION_COOKIE))
    if credential:
        return f"credential {hash_key(credential)}"
    return f"address {who.address}"


async def _stream(
    ws: WebSocket,
    clients: set[Client],
    queue_size: int,
    greet: Callable[[Client], None] | None,
) -> None:
    await ws.accept()
    client = Client(queue_size)
    clients.add(client)
    if greet is not None:
        greet(client)

    async def drain_incoming() -> None:
        # Notice a client that goes away even while nothing is being sent to it.
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass

    async def send_frames() -> None:
        while True:
            await ws.send_bytes(await client.queue.get())

    reader = asyncio.create_task(drain_incoming())
    sender = asyncio.create_task(send_frames())
    try:
        # The first to end ends the socket: the client gone, or a send that failed. Waiting on the
        # sender alone kept a socket whose client had left until the next frame came, and an idle
        # cell sends none (the server's shutdown waited on it).
        await asyncio.wait({reader, sender}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        clients.discard(client)
        for task in (reader, sender):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                await task


@router.websocket("/ws/telemetry")
async def telemetry(ws: WebSocket) -> None:
    hub: TelemetryHub = ws.app.state.hub
    await _serve(ws, hub.telemetry, QUEUE_FRAMES)


@router.websocket("/ws/events")
async def events(ws: WebSocket) -> None:
    hub: TelemetryHub = ws.app.state.hub
    await _serve(ws, hub.events, QUEUE_EVENTS, hub.greet)
