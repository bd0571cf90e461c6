"""The audit log through the server on the simulated cell: the commands people give appear with
who, where and the outcome, refusals as refused, wrong keys not at all; engineers read it,
filtered and paged or as CSV, and nothing changes it; the answer never waits for the append, and
the chain's head goes to the server's log."""

from __future__ import annotations

import csv
import io
import threading
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.db import make_engine, upgrade
from app.main import create_app
from app.services import audit
from app.services.auth import create_key
from app.settings import PacingSetting, Settings
from app.tables import Role
from tests.app.conftest import LOCAL_CLIENT, NAMES
from tests.app.databases import BOTH_DATABASES
from tests.app.waits import STOPPED, poll, wait_mode

DEADLINE_S = 120.0
DEMO = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 20}
HERE = LOCAL_CLIENT[0]


def _entries(client: TestClient, keys: dict, n: int, **params: Any) -> list[dict]:
    """The audit log (newest first) once it holds at least `n` entries matching `params`."""

    def get() -> list[dict]:
        r = client.get("/api/v1/audit", params=params, headers=keys["engineer"])
        assert r.status_code == 200, r.text
        return r.json()

    return poll(get, lambda got: len(got) >= n, f"{n} audit entries", DEADLINE_S)


def _one(entries: list[dict], action: str, outcome: str = "ok") -> dict:
    found = [e for e in entries if action in e["action"] and e["outcome"].startswith(outcome)]
    assert len(found) == 1, (action, outcome, [(e["action"], e["outcome"]) for e in entries])
    return found[0]


def _by_key(e: dict, role: Role) -> None:
    """An entry made with `role`'s test key: its person, Remote (a key is), from the test client."""
    assert (e["who"], e["role"]) == (NAMES[role], role.name.lower()), e
    assert (e["location"], e["address"], e["via"]) == ("remote", HERE, "key"), e


@BOTH_DATABASES
def test_commands_appear_with_who_where_and_the_outcome(server) -> None:
    client, keys, settings = server
    op, eng = keys["operator"], keys["engineer"]
    assert client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]).status_code == 200
    wait_mode(client, op, "fault", timeout_s=DEADLINE_S)
    assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
    wait_mode(client, op, "idle", timeout_s=DEADLINE_S)
    run = client.post("/api/v1/demonstrations", json=DEMO, headers=op)
    assert run.status_code == 201, run.text
    run_id = run.json()["id"]
    busy = client.post("/api/v1/demonstrations", json=DEMO, headers=op)
    assert busy.status_code == 409
    assert client.post(f"/api/v1/runs/{run_id}/stop", headers=op).status_code in STOPPED
    params = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [60, 60, 400]}
    assert client.patch("/api/v1/controller/params", json=params, headers=eng).status_code == 200
    bad = {"mass_kg": [0.5, 3, 10], "damping_n_s_per_m": [30, 30, 400]}
    assert client.patch("/api/v1/controller/params", json=bad, headers=eng).status_code == 409
    assert client.post("/api/v1/sim/faults", json={"fault": "none"}, headers=eng).status_code == 200

    entries = _entries(client, keys, 8)
    assert [e["seq"] for e in entries] == list(range(8, 0, -1))  # newest first, no gap
    stop = _one(entries, "POST /api/v1/safety/protective-stop: protective stop")
    _by_key(stop, Role.VIEWER)
    assert stop["outcome"] == "ok 200" and stop["cell_id"] == settings.cell_id
    _by_key(_one(entries, "POST /api/v1/safety/reset: reset"), Role.OPERATOR)
    start = _one(entries, "POST /api/v1/demonstrations: start demonstration", "ok 201")
    _by_key(start, Role.OPERATOR)
    assert start["detail"] == DEMO and start["target"] == ""
    refused = _one(entries, "POST /api/v1/demonstrations", "refused")
    assert refused["outcome"].startswith("refused 409: ") and len(refused["outcome"]) > 14
    stop = _one(entries, "POST /api/v1/runs/{run_id}/stop: stop run")
    assert stop["target"] == f"run {run_id}" and stop["outcome"] == "ok 200"
    changed = _one(entries, "PATCH /api/v1/controller/params: set params", "ok 200")
    _by_key(changed, Role.ENGINEER)
    assert changed["detail"] == params
    unstable = _one(entries, "PATCH /api/v1/controller/params", "refused")
    assert "refused 409: " in unstable["outcome"] and "below 1.5×" in unstable["outcome"]
    assert _one(entries, "POST /api/v1/sim/faults: inject fault")["detail"] == {"fault": "none"}
    engine = make_engine(settings.db_url())
    try:
        check = audit.verify(engine, settings.cell_id)
    finally:
        engine.dispose()
    assert check.intact and check.entries == 8 and check.head.hash == entries[0]["hash"]


def test_wrong_keys_and_keyless_requests_leave_no_entry(server) -> None:
    client, keys, _ = server
    # (Not the STOP: at a local station, as the test client is, it works without a key.)
    for i in range(6):  # a flood's start: past the free failures, each is held longer
        wrong = {"X-API-Key": f"pc_wrong{i}"}
        assert client.post("/api/v1/demonstrations", json=DEMO, headers=wrong).status_code == 401
    assert client.post("/api/v1/safety/reset").status_code == 401
    assert client.post("/api/v1/session", json={"api_key": "pc_wrong"}).status_code == 401
    assert client.post("/api/v1/nowhere", headers={"X-API-Key": "pc_x"}).status_code == 404
    # A 403 is an authenticated caller's refusal: recorded. Entries are appended in order, so
    # once it is there, anything the refusals above had left would be too.
    viewer = keys["viewer"]
    assert client.post("/api/v1/safety/reset", headers=viewer).status_code == 403
    entries = _entries(client, keys, 1)
    assert len(entries) == 1, entries
    _by_key(entries[0], Role.VIEWER)
    assert entries[0]["outcome"].startswith("refused 403: ") and "operator" in entries[0]["outcome"]


def test_signing_in_is_recorded_without_its_secret(server) -> None:
    client, keys, _ = server
    key = keys["operator"]["X-API-Key"]
    assert client.post("/api/v1/session", json={"api_key": key}).status_code == 200
    client.cookies.clear()
    (entry,) = _entries(client, keys, 1)
    assert entry["action"] == "POST /api/v1/session: create session"
    assert entry["outcome"] == "ok 200" and entry["detail"] == {"api_key": "***"}
    assert entry["address"] == HERE
    export = client.get("/api/v1/audit.csv", headers=keys["engineer"]).text
    assert key not in export and key not in str(entry)


def test_engineers_read_it_and_no_route_changes_it(server) -> None:
    client, keys, _ = server
    for role in ("viewer", "operator"):
        r = client.get("/api/v1/audit", headers=keys[role])
        assert r.status_code == 403 and "engineer" in r.json()["detail"], r.text
        assert client.get("/api/v1/audit.csv", headers=keys[role]).status_code == 403
    for role in ("engineer", "admin"):
        assert client.get("/api/v1/audit", headers=keys[role]).status_code == 200
    assert client.get("/api/v1/audit").status_code == 401
    for method in ("POST", "PUT", "PATCH", "DELETE"):
        for path in ("/api/v1/audit", "/api/v1/audit.csv"):
            r = client.request(method, path, headers=keys["admin"], json={})
            assert r.status_code == 405 and r.headers["allow"] == "GET", (method, path, r.text)


@BOTH_DATABASES
def test_the_log_is_filtered_paged_and_exported_as_csv(server) -> None:
    client, keys, _ = server
    for role in ("viewer", "viewer", "admin"):
        assert client.post("/api/v1/safety/protective-stop", headers=keys[role]).status_code == 200
    assert client.post("/api/v1/safety/reset", headers=keys["viewer"]).status_code == 403
    everything = _entries(client, keys, 4)
    assert len(everything) == 4
    eng = keys["engineer"]

    def listed(**params: Any) -> tuple[list[int], int]:
        r = client.get("/api/v1/audit", params=params, headers=eng)
        assert r.status_code == 200, r.text
        return [e["seq"] for e in r.json()], int(r.headers["x-total-count"])

    assert listed(who=NAMES[Role.VIEWER]) == ([4, 2, 1], 3)
    assert listed(action="protective") == ([3, 2, 1], 3)
    assert listed(action="%") == ([], 0)  # a substring, not a pattern
    assert listed(outcome="refused") == ([4], 1)
    assert listed(location="remote")[1] == 4 and listed(location="local") == ([], 0)
    at = [e["at"] for e in reversed(everything)]
    assert listed(since=at[1], until=at[2]) == ([3, 2], 2)
    assert listed(limit=2) == ([4, 3], 4)
    assert listed(limit=2, before_seq=3) == ([2, 1], 4)
    assert listed(limit=2, offset=3) == ([1], 4)
    r = client.get("/api/v1/audit", params={"limit": 1001}, headers=eng)
    assert r.status_code == 422
    r = client.get("/api/v1/audit", params={"since": "yesterday"}, headers=eng)
    assert r.status_code == 422 and "ISO 8601" in r.text

    r = client.get("/api/v1/audit.csv", headers=eng)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert 'filename="audit-cell-1.csv"' in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [int(x["seq"]) for x in rows] == [4, 3, 2, 1]
    assert [x["hash"] for x in rows] == [e["hash"] for e in everything]
    assert rows[0]["who"] == NAMES[Role.VIEWER] and rows[0]["outcome"].startswith("refused 403")
    assert r.text.splitlines()[0].split(",")[:4] == ["id", "cell_id", "seq", "at"]
    same = client.get("/api/v1/audit", params={"format": "csv", "outcome": "ok"}, headers=eng)
    assert [int(x["seq"]) for x in csv.DictReader(io.StringIO(same.text))] == [3, 2, 1]


def test_the_answer_goes_out_before_the_append_and_a_failed_append_is_only_said(
    server, capfd: pytest.CaptureFixture[str]
) -> None:
    client, keys, _ = server
    writer: audit.AuditWriter = client.app.state.audit
    real = writer.appender
    gate = threading.Event()

    def held(*args: Any, **kwargs: Any) -> object:
        gate.wait(DEADLINE_S)
        return real(*args, **kwargs)

    writer.appender = held
    try:
        # Had the request waited for its entry, it would be answered only once the gate gave
        # way, and its entry would then be listed below.
        assert (
            client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]).status_code == 200
        )
        r = client.get("/api/v1/audit", headers=keys["engineer"])
        assert r.json() == [] and r.headers["x-total-count"] == "0"
    finally:
        gate.set()
    assert len(_entries(client, keys, 1)) == 1

    def broken(*args: Any, **kwargs: Any) -> object:
        raise RuntimeError("the audit table is gone")

    writer.appender = broken
    assert client.post("/api/v1/safety/protective-stop", headers=keys["admin"]).status_code == 200
    out = poll(
        lambda: capfd.readouterr().out, lambda o: "could not append" in o, "the failure in the log"
    )
    assert "the audit table is gone" in out and NAMES[Role.ADMIN] in out
    writer.appender = real  # the thread lives on: the next entry is appended
    assert (
        client.post("/api/v1/safety/protective-stop", headers=keys["operator"]).status_code == 200
    )
    newest = _entries(client, keys, 2)[0]
    _by_key(newest, Role.OPERATOR)
    assert newest["seq"] == 2


def test_the_chain_head_goes_to_the_log_at_start_up_and_then_every_period(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    settings = Settings(
        data_dir=tmp_path,
        pacing=PacingSetting.HEADLESS,
        viewer=False,
        audit_head_log_s=0.2,
        cell_id="line-2",
    )
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    keys = {r.name.lower(): {"X-API-Key": create_key(engine, r, NAMES[r])} for r in Role}
    seen: list[str] = []

    def log() -> str:
        seen.append(capfd.readouterr().out)
        return "".join(seen)

    try:
        with TestClient(create_app(settings), client=LOCAL_CLIENT) as client:
            poll(log, lambda o: f"audit head line-2 #0 {audit.GENESIS}" in o, "the start-up line")
            assert (
                client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]).status_code
                == 200
            )
            (entry,) = _entries(client, keys, 1)
            assert entry["cell_id"] == "line-2"
            poll(log, lambda o: f"audit head line-2 #1 {entry['hash']}" in o, "the next line")
    finally:
        engine.dispose()
