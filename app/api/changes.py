"""Tells the events socket when a request changed one of the collections a console shows, so
that no console polls for them: after a write (POST, PUT, PATCH, DELETE) under `/api/v1/` that
was answered with success, `{"type": "changed", "what": <collection>}`. The collection is the
path's first segment, named as the console's views name it (`COLLECTIONS`); writes to the cell
itself (a start, a stop, a jog) change its state, which the hub pushes on its own
(`app/services/telemetry.py`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

PREFIX = "/api/v1/"
WRITES = frozenset({"POST", "PUT", "PATCH", "DELETE"})
# The path's first segment → what changed.
COLLECTIONS = {
    "alarms": "alarms",
    "models": "models",
    "surfaces": "surfaces",
    "training-runs": "training",
    "work-orders": "orders",
    "usecase-reports": "reports",
    "runs": "runs",
    "controller": "controller",
}


def collection_of(path: str) -> str | None:
    if not path.startswith(PREFIX):
        return None
    return COLLECTIONS.get(path[len(PREFIX) :].split("/", 1)[0])


class ChangeNotes:
    """The pure ASGI middleware that announces changes; `publish` is called on the event loop
    with the event (the hub's `publish_event`, which only queues it for each client)."""

    def __init__(self, app: ASGIApp, *, publish: Callable[[dict[str, Any]], None]) -> None:
        self.app = app
        self.publish = publish

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        what = (
            collection_of(scope["path"])
            if scope["type"] == "http" and scope["method"] in WRITES
            else None
        )
        if what is None:
            await self.app(scope, receive, send)
            return
        status = 0

        async def noting_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, noting_send)
        finally:
            if 200 <= status < 300:
                self.publish({"type": "changed", "what": what})
