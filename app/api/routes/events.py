"""The event log: safety events and the runs' starts and ends, newest first."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response

from app.api.deps import ERRORS, DateTime, Db, Viewer
from app.api.schemas import EventPublic
from app.services import events

router = APIRouter(prefix="/api/v1")

TOTAL_COUNT = {
    "X-Total-Count": {
        "description": "how many match the filters, before paging",
        "schema": {"type": "integer"},
    }
}


@router.get(
    "/events", response_model=list[EventPublic], responses={**ERRORS, 200: {"headers": TOTAL_COUNT}}
)
def list_events(
    db: Db,
    response: Response,
    _: Viewer,
    kind: Literal["safety", "run", "command"] | None = None,
    reason: Annotated[
        str | None, Query(max_length=64, description="a safety event's reason (safety only)")
    ] = None,
    run_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
    since: Annotated[DateTime | None, Query(description="at or after (ISO; naive is UTC)")] = None,
    until: Annotated[DateTime | None, Query(description="at or before (ISO)")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> list[EventPublic]:
    """Safety events (what: the reason) merged with the runs' starts and ends (what: e.g.
    "demonstration started", "autonomous completed") and the commands that stopped, reset or
    handed over the cell (kind "command", detail: who, from where), newest first;
    `X-Total-Count` says how many match in all."""
    page, total = events.list_events(
        db,
        kind=kind,
        reason=reason,
        run_id=run_id,
        since=since,
        until=until,
        limit=limit,
        offset=offset,
    )
    response.headers["X-Total-Count"] = str(total)
    return [EventPublic.model_validate(e._asdict()) for e in page]
