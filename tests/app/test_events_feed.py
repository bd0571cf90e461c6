"""The events socket as the console's one feed: the cell's state pushed as the socket opens, at
once when a field the console shows changes, and at least once a second; and a `changed` event
after every write that changed a collection (alarms, surfaces, work orders, …), none after a
refused one. The console polls nothing while this socket is live (frontend/js/sync.js)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import msgpack

from app.api.changes import collection_of

DEADLINE_S = 120.0  # a wait longer than this is a hang, not a busy machine


def _until(evs: Any, want: Callable[[dict[str, Any]], bool], seen: list[dict[str, Any]]) -> dict:
    """The next message `want` takes (every message is kept in `seen`). The cell's state comes at
    least once a second, so the loop turns even when nothing else happens."""
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        msg: dict[str, Any] = msgpack.unpackb(evs.receive_bytes())
        seen.append(msg)
        if want(msg):
            return msg
    raise AssertionError(f"not seen in {DEADLINE_S} s; the last: {seen[-5:]}")


def test_the_cell_state_is_pushed_on_opening_on_a_change_and_every_second(server) -> None:
    client, keys, _ = server
    op, viewer = keys["operator"], keys["viewer"]
    ticket = client.post("/api/v1/ws-ticket", headers=viewer).json()["ticket"]
    seen: list[dict[str, Any]] = []
    with client.websocket_connect(f"/ws/events?ticket={ticket}") as evs:
        # The state as GET /cell answers it (and in the same fields): the first message, or, on a
        # socket opened before the loop's first snapshot, the first once there is one.
        first = _until(evs, lambda m: m["type"] == "cell", seen)
        assert all(m["type"] == "mode" for m in seen[:-1]), seen
        asked = client.get("/api/v1/cell", headers=viewer).json()
        assert set(first) - {"type"} == set(asked), set(first) ^ set(asked)
        assert first["mode"] == "idle" and first["tripped"] is None
        # Nothing changes, yet the state comes again (a headless cell that is idle does not
        # tick, so its clock stands; a live cell's moves on), so a console need not ask for it.
        again = _until(evs, lambda m: m["type"] == "cell", seen)
        assert again["mode"] == "idle" and again["t_s"] >= first["t_s"]
        # A stop: the state that says it comes without waiting for a poll.
        assert client.post("/api/v1/safety/protective-stop", headers=op).status_code == 200
        # (The mode comes from the cell's shared memory, the stop's reason a moment later on its
        # socket: a state may say "fault" before it names the reason; the next one names it.)
        stopped = _until(evs, lambda m: m["type"] == "cell" and m["tripped"] is not None, seen)
        assert stopped["mode"] == "fault" and "protective stop" in stopped["tripped"], stopped
        assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
        idle = _until(
            evs, lambda m: m["type"] == "cell" and m["mode"] == "idle" and not m["tripped"], seen
        )
        assert idle["t_s"] >= stopped["t_s"]


def test_a_write_that_changed_a_collection_is_announced_and_a_refused_one_is_not(server) -> None:
    client, keys, _ = server
    op, eng, viewer = keys["operator"], keys["engineer"], keys["viewer"]
    surfaces = client.get("/api/v1/surfaces", headers=viewer).json()
    url = "/api/v1/surfaces/{}".format(next(s["id"] for s in surfaces if s["name"] == "whiteboard"))
    ticket = client.post("/api/v1/ws-ticket", headers=viewer).json()["ticket"]
    seen: list[dict[str, Any]] = []

    def changed(what: str) -> Callable[[dict[str, Any]], bool]:
        return lambda m: m["type"] == "changed" and m["what"] == what

    with client.websocket_connect(f"/ws/events?ticket={ticket}") as evs:
        # Refused (a viewer may not rename; a label too long), then done by an engineer.
        assert client.patch(url, json={"label": "x"}, headers=viewer).status_code == 403
        assert client.patch(url, json={"label": "x" * 201}, headers=eng).status_code == 422
        r = client.patch(url, json={"label": "board A"}, headers=eng)
        assert r.status_code == 200, r.text
        _until(evs, changed("surfaces"), seen)
        # The two refusals announced nothing: the one announcement is the engineer's.
        assert sum(1 for m in seen if m["type"] == "changed") == 1, seen
        # Alarms: a stop raises one (the recorder's own event), acknowledging all is announced.
        assert client.post("/api/v1/safety/protective-stop", headers=op).status_code == 200
        _until(evs, lambda m: m["type"] == "alarm", seen)
        assert client.post("/api/v1/alarms/ack-all", headers=op).status_code == 200
        _until(evs, changed("alarms"), seen)
        assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
        # A work order: queued (the request's announcement), then failed by the dispatcher (no
        # active model for the surface): its own announcement, with no request behind it.
        body = {"order_id": "WO-77", "surface": "whiteboard", "cycles": 1}
        assert client.post("/api/v1/work-orders", json=body, headers=op).status_code == 201
        _until(evs, changed("orders"), seen)
        n = len(seen)

        def failed() -> bool:
            got: dict = client.get("/api/v1/work-orders/WO-77", headers=op).json()
            return bool(got["state"] == "failed")

        _until(evs, lambda m: changed("orders")(m) and failed(), seen)
        assert any(changed("orders")(m) for m in seen[n:])


def test_each_collection_is_named_by_its_path() -> None:
    assert collection_of("/api/v1/alarms/3/ack") == "alarms"
    assert collection_of("/api/v1/models/4/activate") == "models"
    assert collection_of("/api/v1/surfaces/1") == "surfaces"
    assert collection_of("/api/v1/work-orders/WO-1/cancel") == "orders"
    assert collection_of("/api/v1/usecase-reports") == "reports"
    assert collection_of("/api/v1/training-runs/2/cancel") == "training"
    assert collection_of("/api/v1/runs/5") == "runs"
    # The cell's own commands change its state, which is pushed by itself; other paths, nothing.
    assert collection_of("/api/v1/safety/protective-stop") is None
    assert collection_of("/api/v1/demonstrations") is None
    assert collection_of("/viewer/alarms") is None
