"""Bounded work: one training job and one use-case report at a time, each with a bounded queue
(429 with Retry-After beyond it); a bounded queue of work orders; bounded telemetry sockets, in
all and per credential (closed with 1013 beyond); and the wrong-key slowdown, which a valid key
from the same address no longer resets, while the valid key itself is never held."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.db import make_engine, upgrade
from app.jobs.queue import JobQueue, QueueFull, retry_after
from app.main import create_app
from app.services.auth import create_key
from app.settings import Settings
from app.tables import Role
from tests.app.databases import BOTH_DATABASES
from tests.app.server_proc import server_process
from tests.app.waits import poll, wait_status

pytestmark = pytest.mark.timeout(900)

ENDED = ("completed", "failed", "cancelled")
TRAINING_FULL = "the training queue is full: 1 running, 4 waiting (POLISHCELL_TRAINING_QUEUE)"


def at_once(n: int, send: Callable[[int], httpx.Response]) -> list[httpx.Response]:
    """`send(i)` for i < n from n threads released together; the answers in i's order."""
    barrier = threading.Barrier(n)
    answers: list[Any] = [None] * n

    def one(i: int) -> None:
        barrier.wait()
        answers[i] = send(i)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return answers


def _full(answers: list[httpx.Response], detail: str) -> None:
    """Every answer a 429 naming the queue, with a Retry-After in whole seconds."""
    for r in answers:
        assert r.status_code == 429, r.text
        assert r.json()["detail"] == detail
        assert int(r.headers["retry-after"]) >= 1


# --- training ------------------------------------------------------------------------------------
def _demonstrations(client: TestClient, op: dict[str, str], n: int) -> list[int]:
    run_ids = []
    for seed in range(1, n + 1):
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1, "seed": seed}
        r = client.post("/api/v1/demonstrations", json=body, headers=op)
        assert r.status_code == 201, r.text
        assert wait_status(client, r.json()["id"], op, timeout_s=300)["status"] == "completed"
        run_ids.append(r.json()["id"])
    return run_ids


def test_one_training_runs_four_wait_and_more_are_refused_and_the_queue_drains_in_order(
    server,
) -> None:
    client, keys, _ = server
    eng = keys["engineer"]
    body = {"run_ids": _demonstrations(client, keys["operator"], 2), "epochs": 1}
    answers = at_once(8, lambda _: client.post("/api/v1/training-runs", json=body, headers=eng))
    accepted = sorted((r.json() for r in answers if r.status_code == 202), key=lambda t: t["id"])
    _full([r for r in answers if r.status_code != 202], TRAINING_FULL)
    assert len(accepted) == 5
    # The queue's order is the rows' order: the first made trains, the others wait.
    assert [t["status"] for t in accepted] == ["running"] + ["queued"] * 4
    ids = [t["id"] for t in accepted]
    # Nothing was recorded for the refused starts.
    listed = client.get("/api/v1/training-runs", headers=eng).json()
    assert sorted(t["id"] for t in listed) == ids
    # A queued run cancelled leaves the queue, and its place is free for another start.
    r = client.post(f"/api/v1/training-runs/{ids[2]}/cancel", headers=eng)
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    again = client.post("/api/v1/training-runs", json=body, headers=eng)
    assert again.status_code == 202 and again.json()["status"] == "queued", again.text
    full = client.post("/api/v1/training-runs", json=body, headers=eng)
    _full([full], TRAINING_FULL)
    order = [ids[0], ids[1], ids[3], ids[4], again.json()["id"]]
    # Drains one at a time, in order: never two running; each ends before the next ends.
    seen_running: list[int] = []

    def look() -> dict[int, dict]:
        runs = {t["id"]: t for t in client.get("/api/v1/training-runs", headers=eng).json()}
        running = [i for i in order if runs[i]["status"] == "running"]
        assert len(running) <= 1, runs
        if running and running[0] not in seen_running:
            seen_running.append(running[0])
        return runs

    runs = poll(
        look, lambda rs: all(rs[i]["status"] in ENDED for i in order), "the queue drained", 900
    )
    assert [runs[i]["status"] for i in order] == ["completed"] * 5, [runs[i] for i in order]
    assert runs[ids[2]]["status"] == "cancelled" and runs[ids[2]]["model_id"] is None
    ended = [runs[i]["ended_at"] for i in order]
    assert ended == sorted(ended)
    # Those seen running, in queue order (each trains for seconds: a look every 50 ms sees most).
    assert len(seen_running) >= 2 and seen_running == sorted(seen_running, key=order.index)


# --- use-case reports ----------------------------------------------------------------------------
def test_one_report_runs_four_wait_more_are_refused_and_a_cancel_starts_the_next(server) -> None:
    client, keys, _ = server
    eng, viewer = keys["engineer"], keys["viewer"]
    answers = at_once(
        8, lambda _: client.post("/api/v1/usecase-reports", json={"quick": True}, headers=eng)
    )
    accepted = sorted((r.json() for r in answers if r.status_code == 202), key=lambda j: j["id"])
    _full(
        [r for r in answers if r.status_code != 202],
        "the use-case report queue is full: 1 running, 4 waiting (POLISHCELL_REPORT_QUEUE)",
    )
    assert [j["status"] for j in accepted] == ["running"] + ["queued"] * 4
    ids = [j["id"] for j in accepted]
    listed = client.get("/api/v1/usecase-reports", headers=viewer).json()
    assert [j["id"] for j in listed] == ids  # the refused left nothing behind

    def status(job_id: int) -> str:
        return str(client.get(f"/api/v1/usecase-reports/{job_id}", headers=viewer).json()["status"])

    # A queued report cancelled leaves the queue without ever starting.
    r = client.post(f"/api/v1/usecase-reports/{ids[1]}/cancel", headers=eng)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert r.json()["steps_done"] == 0 and r.json().get("started_at") is None
    # The running one cancelled, the next in the queue starts: ids[2], then ids[3], ids[4].
    for running, nxt in ((ids[0], ids[2]), (ids[2], ids[3]), (ids[3], ids[4])):
        assert status(running) == "running"
        r = client.post(f"/api/v1/usecase-reports/{running}/cancel", headers=eng)
        assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
        assert status(nxt) == "running"
        assert all(status(j) == "queued" for j in ids if j > nxt)
    r = client.post(f"/api/v1/usecase-reports/{ids[4]}/cancel", headers=eng)
    assert r.status_code == 200
    assert [status(j) for j in ids] == ["cancelled"] * 5
    again = client.post(f"/api/v1/usecase-reports/{ids[1]}/cancel", headers=eng)
    assert again.status_code == 409 and "neither queued nor running" in again.json()["detail"]


# --- work orders ---------------------------------------------------------------------------------
@BOTH_DATABASES
def test_fifty_work_orders_wait_and_the_fifty_first_is_refused(server) -> None:
    client, keys, _ = server
    op = keys["operator"]
    # A recording run keeps the dispatcher from starting any: they all wait.
    demo = client.post("/api/v1/demonstrations", json={"surface": "whiteboard"}, headers=op)
    assert demo.status_code == 201, demo.text

    def order(i: int) -> dict[str, Any]:
        return {"order_id": f"WO-{i}", "surface": "whiteboard", "cycles": 1}

    # 60 at once: the bound holds against a race, not only in sequence.
    answers = at_once(60, lambda i: client.post("/api/v1/work-orders", json=order(i), headers=op))
    created = [i for i, r in enumerate(answers) if r.status_code == 201]
    assert len(created) == 50, [r.status_code for r in answers]
    detail = "the work order queue is full: 0 running, 50 waiting (POLISHCELL_WORK_ORDER_QUEUE)"
    refused = [r for r in answers if r.status_code != 201]
    _full(refused, detail)
    assert {r.headers["retry-after"] for r in refused} == {"30"}  # a fixed figure
    listed = client.get("/api/v1/work-orders", headers=op).json()
    assert sorted(o["order_id"] for o in listed) == sorted(f"WO-{i}" for i in created)
    assert {o["state"] for o in listed} == {"waiting"}
    # The same order posted again is the same job, full queue or not.
    same = client.post("/api/v1/work-orders", json=order(created[0]), headers=op)
    assert same.status_code == 200 and same.json()["order_id"] == f"WO-{created[0]}"
    late = next(i for i in range(60) if i not in created)
    _full([client.post("/api/v1/work-orders", json=order(late), headers=op)], detail)
    # An order that ends (cancelled) frees its place.
    r = client.post(f"/api/v1/work-orders/WO-{created[1]}/cancel", headers=op)
    assert r.status_code == 200 and r.json()["state"] == "aborted", r.text
    assert client.post("/api/v1/work-orders", json=order(late), headers=op).status_code == 201
    _full([client.post("/api/v1/work-orders", json=order(999), headers=op)], detail)
    stopped = client.post(f"/api/v1/runs/{demo.json()['id']}/stop", headers=op)
    assert stopped.status_code == 200, stopped.text


# --- telemetry sockets ---------------------------------------------------------------------------
PER_KEY = "too many sockets: {n} open for this credential (POLISHCELL_WS_CLIENTS_PER_KEY)"
IN_ALL = "too many sockets: {n} open in all (POLISHCELL_WS_CLIENTS_MAX)"


def _closed_with(ws: Any) -> tuple[int, str]:
    """The close code and reason of a socket the server accepted and closed at once."""
    with pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_bytes()
    return closed.value.code, closed.value.reason


def test_sockets_are_bounded_per_credential_and_in_all(server) -> None:
    client, keys, settings = server
    assert (settings.ws_clients_max, settings.ws_clients_per_key) == (32, 8)  # the defaults
    engine = make_engine(settings.db_url())
    fifth = {"X-API-Key": create_key(engine, Role.VIEWER, "a fifth viewer")}
    engine.dispose()
    roles = ["viewer", "operator", "engineer", "admin"]
    with ExitStack() as stack, ExitStack() as last_viewer:
        opened: list[Any] = []
        for role in roles:
            for i in range(8):
                ws = client.websocket_connect("/ws/events", headers=keys[role])
                holder = last_viewer if (role, i) == ("viewer", 7) else stack
                opened.append(holder.enter_context(ws))
            if role == "viewer":  # its ninth: refused, on either socket kind
                for path in ("/ws/events", "/ws/telemetry"):
                    with client.websocket_connect(path, headers=keys[role]) as ws:
                        assert _closed_with(ws) == (1013, PER_KEY.format(n=8))
        # 32 open: a fifth credential, with none of its own open, is refused by the total.
        with client.websocket_connect("/ws/events", headers=fifth) as ws:
            assert _closed_with(ws) == (1013, IN_ALL.format(n=32))
        # Every one of the 32 is served: the STOP's events reach each.
        assert (
            client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]).status_code == 200
        )
        for ws in opened:
            assert ws.receive_bytes()
        # One closed, its slot is given back once the server has seen it go.
        last_viewer.close()
        slots = client.app.state.socket_slots
        poll(lambda: len(slots), lambda n: n == 31, "the closed socket's slot given back")
        with client.websocket_connect("/ws/telemetry", headers=fifth) as ws:
            assert ws.receive_bytes()  # a frame: open and served
    poll(lambda: len(slots), lambda n: n == 0, "every slot given back")


def test_a_real_websocket_client_sees_1013_and_the_bound(tmp_path: Path) -> None:
    env = {"POLISHCELL_WS_CLIENTS_MAX": "3", "POLISHCELL_WS_CLIENTS_PER_KEY": "2"}
    with server_process(tmp_path, **env) as srv:
        url = srv.base.replace("http://", "ws://") + "/ws/telemetry"

        async def run() -> None:
            import websockets

            def connect(role: str) -> Any:
                return websockets.connect(url, additional_headers=srv.keys[role], max_size=None)

            async with connect("viewer") as a, connect("viewer") as b:
                assert await a.recv() and await b.recv()  # frames: both open and served
                async with connect("viewer") as third:  # the handshake succeeds (101) ...
                    with pytest.raises(websockets.ConnectionClosedError) as closed:
                        await third.recv()  # ... and the server closes at once
                assert closed.value.rcvd is not None
                assert (closed.value.rcvd.code, closed.value.rcvd.reason) == (
                    1013,
                    PER_KEY.format(n=2),
                )
                async with connect("operator") as c:
                    assert await c.recv()
                    async with connect("admin") as fourth:
                        with pytest.raises(websockets.ConnectionClosedError) as closed:
                            await fourth.recv()
                    assert closed.value.rcvd is not None
                    assert closed.value.rcvd.code == 1013
                    assert closed.value.rcvd.reason == IN_ALL.format(n=3)

        asyncio.run(run())


# --- the wrong-key slowdown ----------------------------------------------------------------------
@pytest.fixture
def fast_throttle(tmp_path: Path) -> Iterator[tuple[TestClient, dict[str, str]]]:
    """The app with the default five free failures and waits of 10 ms doubling to 80 ms."""
    settings = Settings(
        data_dir=tmp_path,
        pacing="headless",
        viewer=False,
        auth_delay_s=0.01,
        auth_delay_max_s=0.08,
    )
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    key = {"X-API-Key": create_key(engine, Role.VIEWER, "a viewer")}
    engine.dispose()
    with TestClient(create_app(settings)) as client:
        yield client, key


def test_a_valid_stop_between_wrong_keys_resets_nothing_and_is_never_held(fast_throttle) -> None:
    client, valid = fast_throttle
    delays, stops = [], []
    for i in range(20):
        r = client.get("/api/v1/cell", headers={"X-API-Key": f"pc_wrong_{i}"})
        assert r.status_code == 401
        delays.append(int(r.headers.get("x-auth-delay-ms", "0")))
        if i % 5 == 4:  # a valid STOP after every fifth wrong key, from the same address
            stops.append(client.post("/api/v1/safety/protective-stop", headers=valid))
    # The five free failures, then each held twice as long as the one before, up to 80 ms: the
    # valid STOPs in between forgot none of them (before, each gave five more free ones).
    assert delays == [0] * 5 + [10, 20, 40, 80, 80] + [80] * 10
    assert all(r.status_code == 200 for r in stops), [r.text for r in stops]
    assert all("x-auth-delay-ms" not in r.headers for r in stops)  # never held
    assert all("retry-after" not in r.headers for r in stops)


# --- the queue on its own ------------------------------------------------------------------------
def test_the_job_queue_starts_in_order_skips_what_cannot_start_and_refuses_when_full() -> None:
    spawned: list[int] = []
    failed: list[tuple[int, str]] = []

    def spawn(job_id: int) -> None:
        if job_id == 3:
            raise OSError("no more processes")
        spawned.append(job_id)

    q = JobQueue(spawn, lambda job_id, exc: failed.append((job_id, str(exc))))
    assert q.full(2) is None and q.add(1) is True  # nothing ran: it starts
    assert q.add(2) is False and q.add(3) is False  # they wait
    assert q.full(2) == (1, 2)
    assert q.add(4) is False and q.occupancy() == (1, (2, 3, 4))  # a manager checks `full` first
    assert q.remove(4) is True and q.remove(4) is False
    assert q.ended(2) is None  # not the running one: nothing changes
    assert q.ended(1) == 2 and q.ended(1) is None
    assert q.ended(2) is None and failed == [(3, "no more processes")]  # 3 could not start
    assert spawned == [1, 2] and q.occupancy() == (None, ())
    q.add(5)
    q.add(6)
    assert q.clear() == [6] and q.occupancy() == (5, ())
    err = QueueFull("training", 1, 4, "POLISHCELL_TRAINING_QUEUE", retry_after(12.2))
    assert str(err) == TRAINING_FULL
    assert err.retry_after_s == 13
    assert retry_after(None) == 10 and retry_after(0.01) == 1 and retry_after(1e9) == 3600
