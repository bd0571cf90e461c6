"""Alarms: one per stored safety event, with a priority, acknowledged by an operator and cleared by
the reset that ends its trip.

A trip runs from its first event (the first out) to the reset that clears all of its events at
once, so the alarms one reset cleared share their `cleared_at`; the alarms not yet cleared are the
trip under way. An alarm is active until cleared. A restart clears what the last server left
active: the new controller starts without a latched fault.

Shelving (ISA-18.2) hides an alarm from the announcement (the console's banner, the unacknowledged
count) for a limited time, with a reason and who shelved it; the alarm stays listed, and comes
back on its own when the time runs out, or when someone unshelves it. Blocking: call from a worker
thread.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

from pydantic_core import to_jsonable_python
from sqlalchemy import Engine, func, or_
from sqlmodel import Session, col, select

from app.services.errors import Conflict, NotFound
from app.tables import SafetyEventRow
from controller.safety import TripReason

CLEARED_BY_RESTART = "server start"
SHELVE_MAX_MIN = 8 * 60  # a shift: shelving is never open-ended
TITLES = {
    TripReason.FORCE.value: "Force limit",
    TripReason.OVERSPEED.value: "Overspeed",
    TripReason.WORKSPACE.value: "Workspace limit",
    TripReason.TRAVEL_BELOW_CONTACT.value: "Travel below contact",
    TripReason.WATCHDOG.value: "Sensor watchdog",
    TripReason.NAN.value: "Reading not finite",
    TripReason.PROTECTIVE_STOP.value: "Protective stop",
    TripReason.CELL.value: "Cell error",
    TripReason.CONTROL.value: "Control error",
    TripReason.FROZEN.value: "Sensor frozen",
    TripReason.DRIFT.value: "Sensor drift",
    TripReason.FOLLOWING.value: "Following error",
    TripReason.SPIKE.value: "Sensor spike (warning)",
    TripReason.DRIFT_WARNING.value: "Sensor drift (warning)",
}
WARNINGS = {TripReason.SPIKE.value, TripReason.DRIFT_WARNING.value}  # events that latch nothing


def priority(reason: str) -> str:
    # A protective stop is someone's deliberate stop; every other trip is the cell protecting
    # itself; a warning latches nothing.
    if reason in WARNINGS:
        return "low"
    return "medium" if reason == TripReason.PROTECTIVE_STOP.value else "high"


def alarm_fields(row: SafetyEventRow, first_out: bool) -> dict[str, Any]:
    """The alarm of a stored safety event (`first_out`: the first of its trip)."""
    return {
        "id": int(row.id or 0),
        "priority": priority(row.reason),
        "raised_at": row.at,
        "cell_t_s": row.cell_t_s,
        "reason": row.reason,
        "text": f"{TITLES.get(row.reason, row.reason)}: {row.detail}",
        "run_id": row.run_id,
        "first_out": first_out,
        "active": row.cleared_at is None,
        "acknowledged": row.acknowledged_at is not None,
        "acknowledged_at": row.acknowledged_at,
        "acknowledged_by": row.acknowledged_by,
        "shelved": shelved(row),
        "shelved_until": row.shelved_until if shelved(row) else None,
        "shelved_by": row.shelved_by if shelved(row) else None,
        "shelved_reason": row.shelved_reason if shelved(row) else None,
    }


def shelved(row: SafetyEventRow, now: datetime | None = None) -> bool:
    """Shelved now: active, and its shelf time has not run out."""
    until = row.shelved_until
    if until is None or row.cleared_at is not None:
        return False
    if until.tzinfo is None:  # SQLite hands back naive UTC
        until = until.replace(tzinfo=UTC)
    return until > (now or datetime.now(UTC))


def alarm_event(row: SafetyEventRow, first_out: bool) -> dict[str, Any]:
    """The alarm as a websocket event (times as ISO text, like the API's answers)."""
    out: dict[str, Any] = to_jsonable_python({"type": "alarm", **alarm_fields(row, first_out)})
    return out


def _first_outs(s: Session, rows: list[SafetyEventRow]) -> set[int]:
    """The first event of each trip the rows belong to; a trip is told apart by the reset that
    cleared it (None: the trip under way)."""
    resets = {r.cleared_at for r in rows}
    done = [t for t in resets if t is not None]
    conds = [col(SafetyEventRow.cleared_at).in_(done)] if done else []
    if None in resets:
        conds.append(col(SafetyEventRow.cleared_at).is_(None))
    if not conds:
        return set()
    q = (
        select(func.min(SafetyEventRow.id))
        .where(or_(*conds), col(SafetyEventRow.reason).not_in(WARNINGS))  # a warning trips nothing
        .group_by(col(SafetyEventRow.cleared_at))
    )
    return {int(i) for i in s.exec(q).all() if i is not None}


def list_alarms(s: Session, active: bool | None, limit: int) -> list[dict[str, Any]]:
    """Newest first; `active` True for active alarms only, False for cleared ones only."""
    q = select(SafetyEventRow).order_by(col(SafetyEventRow.id).desc()).limit(limit)
    if active is True:
        q = q.where(col(SafetyEventRow.cleared_at).is_(None))
    elif active is False:
        q = q.where(col(SafetyEventRow.cleared_at).is_not(None))
    rows = list(s.exec(q).all())
    firsts = _first_outs(s, rows)
    return [alarm_fields(r, r.id in firsts) for r in rows]


def acknowledge(s: Session, alarm_id: int, by: str) -> dict[str, Any]:
    """Acknowledge an alarm, active or cleared; a second acknowledgement keeps the first's time
    and name."""
    row = s.get(SafetyEventRow, alarm_id)
    if row is None:
        raise NotFound(f"no alarm {alarm_id}")
    if row.acknowledged_at is None:
        row.acknowledged_at = datetime.now(UTC)
        row.acknowledged_by = by
        s.add(row)
        s.commit()
        s.refresh(row)
    return alarm_fields(row, row.id in _first_outs(s, [row]))


def acknowledge_all(s: Session, by: str) -> list[dict[str, Any]]:
    """Acknowledge every alarm not yet acknowledged (shelved ones too: someone has seen the
    list); the alarms acknowledged now, newest first."""
    rows = list(
        s.exec(
            select(SafetyEventRow)
            .where(col(SafetyEventRow.acknowledged_at).is_(None))
            .order_by(col(SafetyEventRow.id).desc())
        ).all()
    )
    now = datetime.now(UTC)
    for row in rows:
        row.acknowledged_at, row.acknowledged_by = now, by
        s.add(row)
    s.commit()
    for row in rows:
        s.refresh(row)
    firsts = _first_outs(s, rows)
    return [alarm_fields(r, r.id in firsts) for r in rows]


def shelve(s: Session, alarm_id: int, minutes: float, reason: str, by: str) -> dict[str, Any]:
    """Shelve an active alarm for `minutes` (at most `SHELVE_MAX_MIN`), with the reason; again
    replaces the time and the reason. A cleared alarm announces nothing: 409."""
    row = s.get(SafetyEventRow, alarm_id)
    if row is None:
        raise NotFound(f"no alarm {alarm_id}")
    if row.cleared_at is not None:
        raise Conflict(f"alarm {alarm_id} is cleared: there is nothing to shelve")
    if not 0 < minutes <= SHELVE_MAX_MIN:
        raise ValueError(f"minutes must be more than 0 and at most {SHELVE_MAX_MIN}")
    row.shelved_until = datetime.now(UTC) + timedelta(minutes=minutes)
    row.shelved_by, row.shelved_reason = by, reason
    s.add(row)
    s.commit()
    s.refresh(row)
    return alarm_fields(row, row.id in _first_outs(s, [row]))


def unshelve(s: Session, alarm_id: int) -> dict[str, Any]:
    """Announce a shelved alarm again (one not shelved stays as it is)."""
    row = s.get(SafetyEventRow, alarm_id)
    if row is None:
        raise NotFound(f"no alarm {alarm_id}")
    if row.shelved_until is not None:
        row.shelved_until = None
        s.add(row)
        s.commit()
        s.refresh(row)
    return alarm_fields(row, row.id in _first_outs(s, [row]))


def clear(s: Session, ids: list[int], at: datetime, by: str) -> None:
    """Clear these alarms as one reset (no commit)."""
    if not ids:
        return
    for row in s.exec(select(SafetyEventRow).where(col(SafetyEventRow.id).in_(ids))).all():
        row.cleared_at, row.cleared_by = at, by
        s.add(row)


def clear_left_active(engine: Engine) -> int:
    """At start-up: the alarms the last server left active are cleared by this start."""
    with Session(engine) as s:
        ids = [
            int(i)
            for i in s.exec(
                select(SafetyEventRow.id).where(col(SafetyEventRow.cleared_at).is_(None))
            ).all()
            if i is not None
        ]
        clear(s, ids, datetime.now(UTC), CLEARED_BY_RESTART)
        s.commit()
    return len(ids)
