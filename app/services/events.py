"""The cell's event log for the workspace: the stored safety events merged with the runs' starts
and ends (from the run table) and the commands that stop, reset or hand over the cell (from the
audit log, with who gave them), newest first, filtered and paged in the database. Blocking: call
from a worker thread."""

from __future__ import annotations

import json
from datetime import datetime
from typing import Any, Literal, NamedTuple

from sqlalchemy import func, literal, or_, union_all
from sqlmodel import Session, col, select

from app.services.runs import utc
from app.tables import AuditEntry, Run, SafetyEventRow, Surface

EventKind = Literal["safety", "run", "command"]

# The audit log's commands that the event log shows, by the start of their action, in words.
COMMANDS = {
    "POST /api/v1/safety/protective-stop": "protective stop pressed",
    "POST /api/v1/safety/estop": "protective stop pressed",  # the old path, in older entries
    "POST /api/v1/safety/reset": "reset",
    "POST /api/v1/control/request/answer": "control request answered",
    "POST /api/v1/control/request": "control requested",
    "POST /api/v1/control": "control handed over",
}


class Event(NamedTuple):
    id: str  # safety-12, run-5-start, run-5-end
    at: datetime
    kind: EventKind
    what: str  # the safety event's reason, or "demonstration started", "autonomous completed"
    detail: str
    run_id: int | None


# Each source in the union: its name, and where it sorts among events at one instant.
_SAFETY, _START, _END, _COMMAND = "safety", "start", "end", "command"
_ORDER = {_START: 0, _COMMAND: 1, _SAFETY: 2, _END: 3}


def list_events(
    s: Session,
    *,
    kind: EventKind | None = None,
    reason: str | None = None,
    run_id: int | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
    limit: int = 100,
    offset: int = 0,
) -> tuple[list[Event], int]:
    """A page of the events matching every filter given, newest first, and how many match in
    all. `reason` is a safety event's reason (run events have none, so it selects safety events
    only); `since` and `until` bound the event's time, both inclusive."""
    parts: list[Any] = []
    if kind in (None, "safety"):
        q: Any = select(
            literal(_SAFETY).label("src"),
            literal(_ORDER[_SAFETY]).label("rank"),
            col(SafetyEventRow.id).label("id"),
            col(SafetyEventRow.at).label("at"),
        )
        if reason is not None:
            q = q.where(col(SafetyEventRow.reason) == reason)
        if run_id is not None:
            q = q.where(col(SafetyEventRow.run_id) == run_id)
        parts.append(_between(q, col(SafetyEventRow.at), since, until))
    if kind in (None, "run") and reason is None:
        for src, at in ((_START, col(Run.started_at)), (_END, col(Run.ended_at))):
            q = select(
                literal(src).label("src"),
                literal(_ORDER[src]).label("rank"),
                col(Run.id).label("id"),
                at.label("at"),
            ).where(at.is_not(None))
            if run_id is not None:
                q = q.where(col(Run.id) == run_id)
            parts.append(_between(q, at, since, until))
    if kind in (None, "command") and reason is None and run_id is None:
        q = select(
            literal(_COMMAND).label("src"),
            literal(_ORDER[_COMMAND]).label("rank"),
            col(AuditEntry.id).label("id"),
            col(AuditEntry.at).label("at"),
        ).where(
            col(AuditEntry.outcome).startswith("ok"),
            or_(*(col(AuditEntry.action).startswith(a + ":") for a in COMMANDS)),
        )
        parts.append(_between(q, col(AuditEntry.at), since, until))
    if not parts:
        return [], 0
    u = union_all(*parts).subquery()
    total = int(s.exec(select(func.count()).select_from(u)).one())
    page = s.exec(
        select(u.c.src, u.c.id, u.c.at)
        .order_by(u.c.at.desc(), u.c.rank.desc(), u.c.id.desc())
        .offset(offset)
        .limit(limit)
    ).all()
    return _describe(s, [(str(src), int(i)) for src, i, _ in page]), total


def _between(q: Any, at: Any, since: datetime | None, until: datetime | None) -> Any:
    if since is not None:
        q = q.where(at >= utc(since))
    if until is not None:
        q = q.where(at <= utc(until))
    return q


def _describe(s: Session, page: list[tuple[str, int]]) -> list[Event]:
    """The page's events in words, with two queries for the rows behind them."""
    safety_ids = [i for src, i in page if src == _SAFETY]
    command_ids = [i for src, i in page if src == _COMMAND]
    run_ids = {i for src, i in page if src in (_START, _END)}
    commands = {
        e.id: e for e in s.exec(select(AuditEntry).where(col(AuditEntry.id).in_(command_ids)))
    }
    safety = {
        e.id: e
        for e in s.exec(select(SafetyEventRow).where(col(SafetyEventRow.id).in_(safety_ids)))
    }
    runs = {r.id: r for r in s.exec(select(Run).where(col(Run.id).in_(run_ids)))}
    names = {x.id: x.name for x in s.exec(select(Surface))}
    out: list[Event] = []
    for src, i in page:
        if src == _SAFETY:
            e = safety[i]
            out.append(Event(f"safety-{i}", e.at, "safety", e.reason, e.detail, e.run_id))
            continue
        if src == _COMMAND:
            c = commands[i]
            out.append(Event(f"command-{i}", c.at, "command", *_command(c), None))
            continue
        r = runs[i]
        where = f"run {i} on {names.get(r.surface_id, '?')}"
        if src == _START:
            who = r.operator_label or r.virtual_operator
            detail = f"{where}{f' by {who}' if who else ''}"
            out.append(Event(f"run-{i}-start", r.started_at, "run", f"{r.kind} started", detail, i))
        else:
            assert r.ended_at is not None  # the query took ended runs only
            out.append(
                Event(
                    f"run-{i}-end", r.ended_at, "run", f"{r.kind} {r.status}", _ended(where, r), i
                )
            )
    return out


def _command(c: AuditEntry) -> tuple[str, str]:
    """What an audited command did, and who gave it from where."""
    action = c.action.split(":", 1)[0]
    what = COMMANDS.get(action, action)
    try:
        body = json.loads(c.detail or "{}")
    except ValueError:
        body = {}
    body = body if isinstance(body, dict) else {}
    if action == "POST /api/v1/control" and isinstance(body.get("location"), str):
        what = f"control to {body['location'].capitalize()}"
    elif action == "POST /api/v1/control/request/answer" and "accept" in body:
        what = "control request accepted" if body["accept"] is True else "control request declined"
    return what, f"by {c.who} ({c.location}, {c.address})"


def _ended(where: str, r: Run) -> str:
    meta = r.meta or {}
    facts = [f"{r.n_samples} samples"]
    if isinstance(meta.get("duration_s"), int | float):
        facts.insert(0, f"{meta['duration_s']:.1f} s")
    if isinstance(meta.get("ink_removed"), int | float):
        facts.append(f"{meta['ink_removed']:.0%} of the ink removed")
    return f"{where}: {', '.join(facts)}"
