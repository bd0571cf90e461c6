"""Websocket routes. Browsers cannot set headers on a websocket: they authenticate by the session
cookie or by a short-lived, single-use ticket in the query string (`POST /api/v1/ws-ticket`)."""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.api.deps import SESSION_COOKIE
from app.services.auth import KeyCache, TokenStore
from app.services.telemetry import QUEUE_EVENTS, QUEUE_FRAMES, Client, TelemetryHub
from app.tables import Role

router = APIRouter()


async def _ws_role(ws: WebSocket) -> Role | None:
    app = ws.app
    if not app.state.settings.auth:
        return Role.ADMIN
    tokens: TokenStore = app.state.tokens
    ticket = ws.query_params.get("ticket")
    if ticket:
        return tokens.role(ticket, consume=True)
    cookie = ws.cookies.get(SESSION_COOKIE)
    if cookie:
        return tokens.role(cookie)
    key = ws.headers.get("x-api-key")
    if key:
        keys: KeyCache = app.state.keys
        return await keys.role(key)
    return None


async def _serve(ws: WebSocket, clients: set[Client], queue_size: int) -> None:
    if await _ws_role(ws) is None:
        await ws.close(code=4401, reason="a ticket, session cookie or API key is required")
        return
    await ws.accept()
    client = Client(queue_size)
    clients.add(client)

    async def drain_incoming() -> None:
        # Notice a client that goes away even while nothing is being sent to it.
        while True:
            await ws.receive()

    reader = asyncio.create_task(drain_incoming())
    try:
        while True:
            frame = await client.queue.get()
            await ws.send_bytes(frame)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        clients.discard(client)
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await reader


@router.websocket("/ws/telemetry")
async def telemetry(ws: WebSocket) -> None:
    hub: TelemetryHub = ws.app.state.hub
    await _serve(ws, hub.telemetry, QUEUE_FRAMES)


@router.websocket("/ws/events")
async def events(ws: WebSocket) -> None:
    hub: TelemetryHub = ws.app.state.hub
    await _serve(ws, hub.events, QUEUE_EVENTS)
