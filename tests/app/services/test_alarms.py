"""Alarms: one per stored safety event, with a priority, the first out of its trip, acknowledged
(once) by an operator, and cleared by the reset that ends the trip."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import msgpack
import pytest
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import text

from app.db import alembic_config, make_engine, upgrade
from app.main import create_app
from app.services.alarms import priority, shelved
from app.services.auth import create_key
from app.settings import Settings
from app.tables import Role, SafetyEventRow
from controller.commands import ProtectiveStop, Reset
from tests.app.databases import BOTH_DATABASES
from tests.app.waits import wait_mode


def _alarms(client: TestClient, headers: dict[str, str], n: int, **params) -> list[dict]:
    """The alarms once at least `n` are stored (the recorder stores events every 250 ms)."""
    deadline = time.monotonic() + 60
    while True:
        got = client.get("/api/v1/alarms", params=params, headers=headers)
        assert got.status_code == 200, got.text
        if len(got.json()) >= n or time.monotonic() > deadline:
            return got.json()
        time.sleep(0.05)


@BOTH_DATABASES
def test_three_protective_stops_one_alarm_acknowledged_once_and_cleared_by_the_reset(
    server,
) -> None:
    client, keys, _ = server
    op, viewer = keys["operator"], keys["viewer"]
    assert client.get("/api/v1/alarms", headers=viewer).json() == []
    for _ in range(3):  # three STOPs in a row: one trip, one condition, one alarm (ISA-18.2)
        assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
        wait_mode(client, viewer, "fault", timeout_s=60)
    alarms = _alarms(client, viewer, 1)
    assert len(alarms) == 1, alarms
    (a,) = alarms
    assert a["priority"] == "medium" and a["reason"] == "protective_stop" and a["active"], a
    # The software STOP is a protective stop, and names who pressed it, from where.
    assert a["text"].startswith("Protective stop: protective stop pressed by Viewer Tester, ")
    assert a["run_id"] is None and a["first_out"]
    assert not a["acknowledged"] and a["acknowledged_at"] is None
    assert client.get("/api/v1/alarms", params={"active": True}, headers=viewer).json() == alarms
    # Acknowledged once; again changes nothing.
    acked = client.post(f"/api/v1/alarms/{a['id']}/ack", headers=op).json()
    assert acked["acknowledged"] and acked["active"]
    assert acked["acknowledged_by"] == "Operator Tester"  # the person the key belongs to
    # The clock past the first acknowledgement: a second one that wrote would say a later time.
    acked_at = datetime.fromisoformat(acked["acknowledged_at"]).replace(tzinfo=UTC)
    while datetime.now(UTC) <= acked_at:
        time.sleep(0.001)
    again = client.post(f"/api/v1/alarms/{a['id']}/ack", headers=keys["admin"]).json()
    assert again == acked
    r = client.post("/api/v1/alarms/999999/ack", headers=op)
    assert r.status_code == 404 and "no alarm 999999" in r.json()["detail"]
    # The reset clears the trip's alarms before it answers: every event of the trip is stored
    # by then, so the two later presses made none.
    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 200 and "1 alarm(s) cleared" in r.json()["detail"], r.text
    (cleared,) = client.get("/api/v1/alarms", headers=viewer).json()
    assert cleared["id"] == a["id"] and not cleared["active"] and cleared["first_out"]
    assert cleared["acknowledged_at"] == acked["acknowledged_at"]
    assert client.get("/api/v1/alarms", params={"active": True}, headers=viewer).json() == []
    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 409 and "nothing to reset" in r.json()["detail"]
    # A person yanks the handle during a demonstration: a new trip, high priority, first out;
    # a STOP pressed while it is latched is another condition, another alarm, not first out.
    body = {"surface": "whiteboard", "operator_label": "tester"}
    run = client.post("/api/v1/demonstrations", json=body, headers=op).json()
    push = {"force": [0, 0, -150], "duration_s": 1.0}
    assert client.post("/api/v1/sim/human-force", json=push, headers=op).status_code == 200
    wait_mode(client, viewer, "fault", timeout_s=60)
    assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
    alarms = _alarms(client, viewer, 3)
    stop, limit, old = alarms
    assert limit["reason"] == "force_limit" and limit["priority"] == "high", limit
    assert limit["first_out"] and limit["active"] and limit["run_id"] == run["id"]
    assert limit["text"].startswith("Force limit: |") and "over 80 N" in limit["text"]
    assert stop["reason"] == "protective_stop" and stop["active"] and not stop["first_out"]
    assert old["id"] == a["id"] and not old["active"]
    assert client.get("/api/v1/alarms", params={"limit": 1}, headers=viewer).json() == [stop]
    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 200 and "2 alarm(s) cleared" in r.json()["detail"], r.text


def test_a_trip_that_begins_right_after_a_reset_stays_active(server) -> None:
    """The reset's clearing follows every event it ended, and spares the trip latched by then."""
    client, keys, _ = server
    viewer = keys["viewer"]
    svc = client.app.state.service  # type: ignore[attr-defined]
    assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
    wait_mode(client, viewer, "fault", timeout_s=60)
    # A reset, and a new STOP before the reset's clearing reaches the recorder.
    svc.submit(Reset()).wait(60)
    svc.submit(ProtectiveStop()).wait(60)
    assert svc.recorder.clear_alarms("operator").result(60) == 1
    old, new = sorted(_alarms(client, viewer, 2), key=lambda a: a["id"])
    assert not old["active"] and old["first_out"]
    assert new["active"] and new["first_out"]
    assert client.get("/api/v1/cell", headers=viewer).json()["mode"] == "fault"


@BOTH_DATABASES
def test_an_alarm_is_announced_on_the_events_socket(server) -> None:
    client, keys, _ = server
    viewer = keys["viewer"]
    ticket = client.post("/api/v1/ws-ticket", headers=viewer).json()["ticket"]
    with client.websocket_connect(f"/ws/events?ticket={ticket}") as events:
        assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
        for _ in range(20):  # mode and safety events come too
            msg = msgpack.unpackb(events.receive_bytes())
            if msg.get("type") == "alarm":
                break
    (stored,) = _alarms(client, viewer, 1)
    assert msg == {"type": "alarm", **stored}
    assert msg["priority"] == "medium" and msg["first_out"] and msg["active"]


def test_an_older_database_migrates_and_alarms_left_active_are_cleared_at_start(
    tmp_path: Path,
) -> None:
    """A database of the schema before alarms keeps its events; the server's start clears them
    (no trip is latched in a new controller)."""
    settings = Settings(data_dir=tmp_path, pacing="headless", viewer=False)
    url = settings.db_url()
    command.upgrade(alembic_config(url), "0004")
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO safety_event (at, cell_t_s, reason, detail, backoff) VALUES "
                "('2026-12-01 10:00:00.000000', 12.5, 'force_limit', '|F_h| = 90.0 N over 80 N', 1)"
            )
        )
    upgrade(url)
    key = {"X-API-Key": create_key(engine, Role.VIEWER)}
    engine.dispose()
    with TestClient(create_app(settings)) as client:
        (alarm,) = client.get("/api/v1/alarms", headers=key).json()
    assert alarm["reason"] == "force_limit" and alarm["priority"] == "high"
    assert alarm["first_out"] and not alarm["active"] and not alarm["acknowledged"]
    assert alarm["raised_at"].startswith("2026-12-01T10:00:00")
    assert alarm["cell_t_s"] == pytest.approx(12.5)


def test_stored_stops_of_the_old_name_migrate_to_protective_stop_and_back(tmp_path: Path) -> None:
    """The software STOP is a protective stop: events stored as `estop` say `protective_stop`
    after the migration, and say `estop` again after its downgrade; other reasons stay."""
    url = Settings(data_dir=tmp_path, pacing="headless", viewer=False).db_url()
    command.upgrade(alembic_config(url), "0008")
    engine = make_engine(url)
    with engine.begin() as conn:
        for reason in ("estop", "force_limit", "estop"):
            conn.execute(
                text(
                    "INSERT INTO safety_event (at, cell_t_s, reason, detail, backoff) VALUES "
                    f"('2026-12-01 10:00:00.000000', 1.0, '{reason}', 'stored', 0)"
                )
            )

    def reasons() -> list[str]:
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT reason FROM safety_event ORDER BY id"))
            return [r[0] for r in rows]

    upgrade(url)
    assert reasons() == ["protective_stop", "force_limit", "protective_stop"]
    assert priority("protective_stop") == "medium"
    command.downgrade(alembic_config(url), "0008")
    assert reasons() == ["estop", "force_limit", "estop"]
    engine.dispose()


def test_alarms_are_acknowledged_all_at_once_and_shelved_with_a_reason_for_a_time(
    server,
) -> None:
    client, keys, _ = server
    op, viewer = keys["operator"], keys["viewer"]
    # Two conditions in one trip: a person's yank (force limit), then a STOP while latched.
    run = client.post("/api/v1/demonstrations", json={"surface": "whiteboard"}, headers=op).json()
    push = {"force": [0, 0, -150], "duration_s": 1.0}
    assert client.post("/api/v1/sim/human-force", json=push, headers=op).status_code == 200
    wait_mode(client, viewer, "fault", timeout_s=60)
    assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
    stop, limit = _alarms(client, viewer, 2)
    assert limit["run_id"] == run["id"] and not limit["shelved"] and not stop["shelved"]
    # Shelving: a reason and a time limit are required, and only an operator may.
    bad_bodies = [
        {"minutes": 10},
        {"reason": "", "minutes": 10},
        {"reason": "x", "minutes": 0},
        {"reason": "x", "minutes": 481},
        {"reason": "x", "minutes": 10, "more": 1},
    ]
    for bad in bad_bodies:
        r = client.post(f"/api/v1/alarms/{stop['id']}/shelve", json=bad, headers=op)
        assert r.status_code == 422, (bad, r.text)
    body = {"reason": "stop button under test", "minutes": 30}
    r = client.post(f"/api/v1/alarms/{stop['id']}/shelve", json=body, headers=viewer)
    assert r.status_code == 403
    r = client.post(f"/api/v1/alarms/{stop['id']}/shelve", json=body, headers=op)
    assert r.status_code == 200, r.text
    shelved = r.json()
    assert shelved["shelved"] and shelved["shelved_reason"] == "stop button under test"
    assert shelved["shelved_by"] == "Operator Tester" and shelved["active"]
    until = datetime.fromisoformat(shelved["shelved_until"])
    assert 29 * 60 < (until - datetime.now(UTC)).total_seconds() <= 30 * 60
    listed = {a["id"]: a for a in client.get("/api/v1/alarms", headers=viewer).json()}
    assert listed[stop["id"]]["shelved"] and not listed[limit["id"]]["shelved"]
    r = client.post(f"/api/v1/alarms/{stop['id']}/unshelve", headers=op)
    assert r.status_code == 200 and not r.json()["shelved"] and r.json()["shelved_until"] is None
    assert client.post("/api/v1/alarms/999999/shelve", json=body, headers=op).status_code == 404
    # Acknowledge all: both at once, by one person; again acknowledges nothing.
    r = client.post("/api/v1/alarms/ack-all", headers=viewer)
    assert r.status_code == 403
    acked = client.post("/api/v1/alarms/ack-all", headers=op).json()
    assert [a["id"] for a in acked] == [stop["id"], limit["id"]]
    assert all(a["acknowledged"] and a["acknowledged_by"] == "Operator Tester" for a in acked)
    assert client.post("/api/v1/alarms/ack-all", headers=op).json() == []
    # A cleared alarm has nothing to shelve.
    assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
    r = client.post(f"/api/v1/alarms/{stop['id']}/shelve", json=body, headers=op)
    assert r.status_code == 409 and "cleared" in r.json()["detail"], r.text


def test_a_shelved_alarm_comes_back_when_its_time_runs_out() -> None:
    row = SafetyEventRow(id=1, cell_t_s=0.0, reason="force_limit", detail="")
    now = datetime.now(UTC)
    row.shelved_until = now + timedelta(minutes=1)
    assert shelved(row, now) and not shelved(row, now + timedelta(minutes=1))
    row.shelved_until = (now + timedelta(minutes=1)).replace(tzinfo=None)  # as SQLite answers
    assert shelved(row, now)
    row.cleared_at = now  # the reset ended its trip: nothing to announce
    assert not shelved(row, now)
