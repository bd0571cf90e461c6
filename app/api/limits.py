"""What the app refuses before any route runs, and before the request's body is read:

- a body over `max_body_bytes` (POLISHCELL_MAX_BODY_BYTES): by its Content-Length at once, or, sent
  chunked, as soon as what has streamed in passes the limit; 413 with the limit named, and the
  connection closed, so that the rest is never read;
- with authentication on, a request to a route that needs a role (`deps.needs_role`) carrying no
  credential at all (no API key, no session cookie): the 401 the route would give, without its
  body. Routes open without a key (the health check, signing in) are untouched, and so is every
  request that carries a credential: whether it is valid is the route's to decide.

A pure ASGI middleware: it passes the app's own messages through untouched and never buffers.

And the bounds on work that routes apply (settings `training_queue`, `report_queue`,
`work_order_queue`, `ws_clients_max`, `ws_clients_per_key`): a start beyond its queue is a 429
naming the queue, with Retry-After; a telemetry or event socket beyond its bound is accepted and
closed at once with 1013 (try again later) and the bound in its reason, which a browser's
WebSocket can read (a refusal in HTTP reaches a page only as a bare error).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, HTTPException
from fastapi.routing import APIRoute, RouteContext, iter_route_contexts
from starlette.datastructures import Headers
from starlette.requests import HTTPConnection
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.deps import NOT_AUTHENTICATED, has_credential, needs_role
from app.jobs.queue import QueueFull

API_PREFIX = "/api/"


class BodyTooLarge(Exception):
    """Raised from `receive` once a streamed body has passed the limit (the 413 is already sent)."""


def guarded_routes(app: FastAPI) -> list[RouteContext]:
    """The API routes (as included, with their routers' prefixes and dependencies) that refuse a
    caller without a role."""
    return [
        route
        for route in iter_route_contexts(app.routes)
        if isinstance(route.original_route, APIRoute) and needs_role(route.dependant)
    ]


def _too_large(limit: int, declared: int | None) -> str:
    what = "the request body" if declared is None else f"the request body ({declared} bytes)"
    return f"{what} is over the limit of {limit} bytes (POLISHCELL_MAX_BODY_BYTES)"


async def _answer(send: Send, status: int, detail: str, *, close: bool) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:
        # The body behind this request is not wanted: the server closes rather than read it.
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _declared_length(headers: Headers) -> int | None:
    value = headers.get("content-length")
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:  # the server's parser refuses these first; never trust one here
        return None


class RequestGate:
    def __init__(
        self, app: ASGIApp, *, max_body_bytes: int, guarded: Sequence[RouteContext] = ()
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.guarded = list(guarded)

    def _needs_credential(self, scope: Scope) -> bool:
        if not self.guarded or not scope["path"].startswith(API_PREFIX):
            return False
        if has_credential(HTTPConnection(scope)):
            return False
        # Only an exact match (path and method): anything else is the router's to answer (404,
        # 405), as it would have been.
        return any(route.matches(scope)[0] is Match.FULL for route in self.guarded)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        headers = Headers(scope=scope)
        declared = _declared_length(headers)
        if declared is not None and declared > limit:
            await _answer(send, 413, _too_large(limit, declared), close=True)
            return
        if self._needs_credential(scope):
            has_body = bool(declared) or "transfer-encoding" in headers
            await _answer(send, 401, NOT_AUTHENTICATED, close=has_body)
            return

        received = 0
        started = False
        answered = False

        async def limited_receive() -> Message:
            nonlocal received, answered
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    if not started and not answered:
                        await _answer(send, 413, _too_large(limit, None), close=True)
                        answered = True
                    raise BodyTooLarge(_too_large(limit, None))
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if answered:
                return  # the 413 went out: whatever the app makes of the cut-off body is dropped
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except BodyTooLarge:
            if not answered:
                raise


# --- bounded work --------------------------------------------------------------------------------
BUSY: dict[int | str, dict[str, Any]] = {
    429: {"description": "its queue is full; Retry-After says when a place should free"},
}


def queue_full(exc: QueueFull) -> HTTPException:
    """The 429 for a start its queue has no place for."""
    return HTTPException(429, str(exc), headers={"Retry-After": str(exc.retry_after_s)})


TRY_AGAIN_LATER = 1013  # the websocket close code: the server is overloaded, try again later


class SocketSlots:
    """The telemetry and event websockets open at once: at most `total` in all and `per_owner`
    for one owner (whom the socket's credential belongs to, or its address). Use from the event
    loop only: taking a slot is one step, with no await between the count and the take."""

    def __init__(self, total: int, per_owner: int) -> None:
        self.total = total
        self.per_owner = per_owner
        self._open: Counter[str] = Counter()

    def __len__(self) -> int:
        return self._open.total()

    def take(self, owner: str) -> str | None:
        """Take a slot for `owner`; None when taken, else why not (the close reason)."""
        if self._open[owner] >= self.per_owner:
            return (
                f"too many sockets: {self.per_owner} open for this credential "
                "(POLISHCELL_WS_CLIENTS_PER_KEY)"
            )
        if self._open.total() >= self.total:
            return f"too many sockets: {self.total} open in all (POLISHCELL_WS_CLIENTS_MAX)"
        self._open[owner] += 1
        return None

    def give_back(self, owner: str) -> None:
        self._open[owner] -= 1
        if self._open[owner] <= 0:
            del self._open[owner]
