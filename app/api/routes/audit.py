"""The audit log over the API: read it (engineers and admins), filtered and paged, or as CSV; no
route changes or deletes an entry (PUT, PATCH and DELETE on these paths are the fallback's 405).

And the middleware that writes it: `AuditTrail` records every POST, PUT, PATCH and DELETE under
/api/v1/ (the simulation's own commands are under /api/v1/sim/) once its answer has gone out: who
(the `Principal` the dependencies put on `request.state`), the route, its path parameters, the
outcome, and the request's body with its secrets masked (`app.services.audit`). The entry goes to
the one `AuditWriter` thread: no response waits for the database. Not recorded: a request refused
as unauthenticated (401 without a principal: a flood of wrong keys must not fill the log), one no
route took from a caller no one identified (404, 405), and taking a websocket ticket, which changes
nothing.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import StreamingResponse
from fastapi.routing import APIRoute, RouteContext, iter_route_contexts
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.deps import ERRORS, DateTime, Db, DbEngine, Engineer
from app.api.schemas import AuditEntryPublic
from app.services import audit
from app.services.identity import Principal
from app.tables import AuditEntry

router = APIRouter(prefix="/api/v1")

TOTAL_COUNT = {
    "X-Total-Count": {
        "description": "how many match the filters, before paging",
        "schema": {"type": "integer"},
    }
}
COLUMNS = list(AuditEntryPublic.model_fields)


def audit_filters(
    request: Request,
    cell_id: Annotated[
        str | None,
        Query(max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$", description="default: this cell"),
    ] = None,
    who: Annotated[str | None, Query(max_length=200, description="the name, exactly")] = None,
    action: Annotated[
        str | None, Query(max_length=300, description='part of the action, e.g. "protective stop"')
    ] = None,
    location: Literal["local", "remote", "open", "unknown"] | None = None,
    since: Annotated[DateTime | None, Query(description="at or after (ISO; naive is UTC)")] = None,
    until: Annotated[DateTime | None, Query(description="at or before (ISO)")] = None,
    outcome: Annotated[
        str | None, Query(max_length=400, description='how the outcome begins: "ok", "refused"')
    ] = None,
    before_seq: Annotated[
        int | None, Query(ge=1, le=2**62, description="older than this seq (the next page)")
    ] = None,
) -> dict[str, Any]:
    return {
        "cell_id": cell_id or request.app.state.settings.cell_id,
        "who": who,
        "action": action,
        "location": location,
        "since": since,
        "until": until,
        "outcome": outcome,
        "before_seq": before_seq,
    }


Filters = Annotated[dict[str, Any], Depends(audit_filters)]


def entry_public(e: AuditEntry) -> AuditEntryPublic:
    fields = {name: getattr(e, name) for name in COLUMNS}
    return AuditEntryPublic.model_validate({**fields, "detail": json.loads(e.detail)})


@router.get(
    "/audit",
    response_model=list[AuditEntryPublic],
    responses={**ERRORS, 200: {"headers": TOTAL_COUNT, "content": {"text/csv": {}}}},
)
def list_audit(
    db: Db,
    engine: DbEngine,
    response: Response,
    _: Engineer,
    filters: Filters,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
    format: Literal["json", "csv"] = "json",
) -> Any:
    """The cell's audit log, newest first, every filter given applying; `X-Total-Count` says how
    many match in all. Page on with `before_seq` (the last seq shown) or `offset`.
    `format=csv` is `GET /audit.csv` (every match, unless `limit` is given there)."""
    if format == "csv":
        return _csv(engine, filters, None)
    page, total = audit.list_entries(db, **filters, limit=limit, offset=offset)
    response.headers["X-Total-Count"] = str(total)
    return [entry_public(e) for e in page]


@router.get("/audit.csv", responses={**ERRORS, 200: {"content": {"text/csv": {}}}})
async def export_audit(
    engine: DbEngine,
    _: Engineer,
    filters: Filters,
    limit: Annotated[int | None, Query(ge=1, le=10_000_000)] = None,
) -> StreamingResponse:
    """The entries `GET /audit` would list (newest first), every one of them unless `limit`
    says, as CSV with a header row, streamed as it is read. A cell that begins with = + - or @
    is prefixed with ' so that a spreadsheet takes it as text, not as a formula."""
    return _csv(engine, filters, limit)


def _csv(engine: Any, filters: dict[str, Any], limit: int | None) -> StreamingResponse:
    name = f"audit-{filters['cell_id']}.csv"
    return StreamingResponse(
        _csv_rows(engine, filters, limit),  # a plain iterator: read in worker threads
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )


def _cell(value: Any) -> str:
    text = "" if value is None else value.isoformat() if isinstance(value, datetime) else str(value)
    return "'" + text if text[:1] in ("=", "+", "-", "@") else text


def _csv_rows(engine: Any, filters: dict[str, Any], limit: int | None) -> Iterator[str]:
    buf = io.StringIO()
    out = csv.writer(buf)
    out.writerow(COLUMNS)
    n = 0
    for e in audit.iter_entries(engine, limit=limit, **filters):
        out.writerow([_cell(getattr(e, c)) for c in COLUMNS])
        n += 1
        if n % 200 == 0:
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
    yield buf.getvalue()


# --- recording the requests ----------------------------------------------------------------------
WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
AUDITED_PREFIX = "/api/v1/"
# Taking a websocket ticket changes nothing (the socket only reads), and the console takes one for
# every socket it opens.
# A jog's hold messages come every 100 ms while a button is held: the jog's start and stop are
# the commands.
NOT_COMMANDS = frozenset({("POST", "/api/v1/ws-ticket"), ("POST", "/api/v1/motion/jog/hold")})
ANSWER_MAX_BYTES = 4096  # of an error's answer, for its detail
WHY_MAX = 300  # characters of an error's detail in the outcome
_PARAM = re.compile(r"\{(\w+)(?::\w+)?\}")


def target_of(path_format: str, params: dict[str, Any]) -> str:
    """The path parameters in words, each named by the collection before it: "run 12",
    "surface whiteboard", "work order WO-7"."""
    parts = path_format.strip("/").split("/")
    out = []
    for i, part in enumerate(parts):
        m = _PARAM.fullmatch(part)
        if m is None or m.group(1) not in params:
            continue
        before = parts[i - 1] if i and _PARAM.fullmatch(parts[i - 1]) is None else m.group(1)
        noun = before.removesuffix("s").replace("-", " ").replace("_", " ")
        out.append(f"{noun} {params[m.group(1)]}")
    return ", ".join(out)


def _why(answer: bytes) -> str:
    """An error answer's `detail` in one line: a message, or a validation error's fields."""
    try:
        detail = json.loads(answer).get("detail")
    except (ValueError, AttributeError):
        return ""
    if isinstance(detail, list):
        parts = []
        for err in detail[:5]:
            if isinstance(err, dict):
                loc = ".".join(str(p) for p in err.get("loc", ()))
                parts.append(f"{loc}: {err.get('msg', '')}")
        return audit.clean("; ".join(parts), WHY_MAX)
    return "" if detail is None else audit.clean(detail, WHY_MAX)


def outcome_of(status: int | None, answer: bytes, error: str | None) -> str:
    if status is None:  # an exception no handler took is answered 500 outside this middleware
        return f"failed 500: {error}" if error else "no answer: the connection closed first"
    if status < 400:
        return f"ok {status}"
    word = "refused" if status < 500 else "failed"
    why = _why(answer) or error
    return f"{word} {status}: {why}" if why else f"{word} {status}"


def _who(principal: Any, scope: Scope) -> dict[str, Any]:
    if isinstance(principal, Principal):
        return {
            "who": principal.name,
            "role": principal.role,
            "location": "open" if principal.location is None else principal.location.value,
            "address": principal.address,
            "via": principal.via.value,
        }
    client = scope.get("client")
    return {
        "who": audit.UNKNOWN,
        "role": None,
        "location": audit.UNKNOWN,
        "address": client[0] if client else "",  # the socket's peer
        "via": None,
    }


class AuditTrail:
    """The pure ASGI middleware that records commands (see the module's docstring). It passes the
    app's messages on untouched, keeping a copy of the request body (at most `max_body_bytes`)
    and of an error answer's first `ANSWER_MAX_BYTES`."""

    def __init__(self, app: ASGIApp, *, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self._routes: list[RouteContext] | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] != "http"
            or scope["method"] not in WRITE_METHODS
            or not scope["path"].startswith(AUDITED_PREFIX)
        ):
            await self.app(scope, receive, send)
            return
        at = datetime.now(UTC)
        asked = {  # the request as it came, for matching it to its route afterwards
            "type": "http",
            "method": scope["method"],
            "path": scope["path"],
            "root_path": scope.get("root_path", ""),
        }
        body = bytearray()
        kept_all = True
        status: int | None = None
        answer = bytearray()
        error: str | None = None

        async def tee_receive() -> Message:
            nonlocal kept_all
            message = await receive()
            if message["type"] == "http.request":
                chunk = message.get("body", b"")
                if len(body) + len(chunk) <= self.max_body_bytes:
                    body.extend(chunk)
                else:
                    kept_all = False
            return message

        async def tee_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            elif message["type"] == "http.response.body" and status is not None and status >= 400:
                room = ANSWER_MAX_BYTES - len(answer)
                if room > 0:
                    answer.extend(message.get("body", b"")[:room])
            await send(message)

        try:
            await self.app(scope, tee_receive, tee_send)
        except Exception as exc:
            error = type(exc).__name__
            raise
        finally:
            try:
                self._record(scope, asked, at, status, body, kept_all, bytes(answer), error)
            except Exception as exc:  # the log's trouble never becomes the request's
                print(f"audit: could not record {asked['method']} {asked['path']}: {exc!r}")

    def _route(self, scope: Scope, asked: Scope) -> tuple[str, str, dict[str, Any]] | None:
        """The API route that took the request: its path template, name and parameters."""
        if self._routes is None:  # the app's routes are all in place by the first request
            self._routes = [
                r
                for r in iter_route_contexts(scope["app"].router.routes)
                if isinstance(r.original_route, APIRoute)
            ]
        for route in self._routes:
            match, child = route.matches(asked)
            if match is Match.FULL:
                template = route.path_format or asked["path"]
                return template, route.name or "", dict(child.get("path_params", {}))
        return None

    def _record(
        self,
        scope: Scope,
        asked: Scope,
        at: datetime,
        status: int | None,
        body: bytearray,
        kept_all: bool,
        answer: bytes,
        error: str | None,
    ) -> None:
        writer: audit.AuditWriter | None = getattr(scope["app"].state, "audit", None)
        if writer is None:
            return
        principal = (scope.get("state") or {}).get("principal")
        if principal is None and status in (401, 413):
            return  # refused before anyone was identified: a key flood must not fill the log
        route = self._route(scope, asked)
        if route is None and principal is None:
            return  # no route took it (404, 405) and no one was identified
        method = asked["method"]
        if route is None:
            action, target = f"{method} {asked['path']}", ""
        else:
            template, name, params = route
            if (method, template) in NOT_COMMANDS:
                return
            action = f"{method} {template}: {name.replace('_', ' ')}"
            target = target_of(template, params)
        detail: Any = bytes(body) if kept_all else {"body_bytes_over": self.max_body_bytes}
        writer.submit(
            **_who(principal, scope),
            action=action,
            target=target,
            outcome=outcome_of(status, answer, error),
            detail=detail,
            at=at,
        )
