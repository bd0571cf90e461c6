"""Websocket routes. Browsers cannot set headers on a websocket: they authenticate by the session
cookie or by a short-lived, single-use ticket in the query string (`POST /api/v1/ws-ticket`); other
clients may send an API key. A browser's socket must come from the app's own pages (or
`allowed_origins`): a page elsewhere is refused even with the visitor's cookie."""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.api.deps import foreign_origin, identify, refuse_socket, settle
from app.services.auth import TokenStore
from app.services.telemetry import QUEUE_EVENTS, QUEUE_FRAMES, Client, TelemetryHub
from app.tables import Role

router = APIRouter()


async def _ws_role(ws: WebSocket, ticket: str | None, ticket_role: Role | None) -> Role | None:
    if not ws.app.state.settings.auth:
        return Role.ADMIN
    if ticket:
        return (await settle(ws, ticket_role)).role
    return (await identify(ws)).role


async def _serve(ws: WebSocket, clients: set[Client], queue_size: int) -> None:
    # A ticket is spent as it arrives, whatever comes of the socket: the server's log names the
    # path with its query string.
    ticket = ws.query_params.get("ticket")
    tokens: TokenStore = ws.app.state.tokens
    ticket_role = tokens.role(ticket, consume=True) if ticket else None
    origin = foreign_origin(ws)
    if origin is not None:
        await refuse_socket(ws, 403, f"pages from {origin} may not open this socket", 1008)
        return
    if await _ws_role(ws, ticket, ticket_role) is None:
        await ws.close(code=4401, reason="a ticket, session cookie or API key is required")
        return
    await ws.accept()
    client = Client(queue_size)
    clients.add(client)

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
    await _serve(ws, hub.events, QUEUE_EVENTS)
