"""Control of the cell: Local (the cell's screen: a session cookie from a local station, here the
test client on 127.0.0.1) or Remote (the MES, an API key). Commands from the side without control
are refused with the holder's name; the STOP, a run's stop and a work order's cancel are accepted
from either side; work orders wait while Local has control."""

from __future__ import annotations

import time

import msgpack
from fastapi.testclient import TestClient

from tests.app.waits import wait_mode, wait_status

LOCAL_HAS_IT = "Local (the cell's screen) has control: take control first"
REMOTE_HAS_IT = "Remote (the MES) has control: take control first"
NOBODY: dict[str, str] = {}  # no key: the client's session cookie, i.e. the cell's screen
DEMO = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 5}


def _sign_in(client: TestClient, key: dict[str, str]) -> None:
    """The test client keeps the cookie; a request that also carries a key is the key's (Remote)."""
    r = client.post("/api/v1/session", json={"api_key": key["X-API-Key"]})
    assert r.status_code == 200, r.text


def _hand_to(client: TestClient, headers: dict[str, str], location: str) -> dict:
    r = client.post("/api/v1/control", json={"location": location}, headers=headers)
    assert r.status_code == 200, r.text
    assert r.json()["location"] == location
    return r.json()


# Every motion command, as (method, path, body): from the side without control, a 409.
MOTION = [
    ("POST", "/api/v1/demonstrations", DEMO),
    ("POST", "/api/v1/autonomous", {"surface": "whiteboard"}),
    ("POST", "/api/v1/sim/human-force", {"force": [0, 0, -5], "duration_s": 0.5}),
    ("POST", "/api/v1/sim/workpiece", {"surface": "whiteboard"}),
    ("POST", "/api/v1/sensors/tare", None),
    ("POST", "/api/v1/safety/reset", None),
    ("PATCH", "/api/v1/controller/params", {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [9, 9, 9]}),
    ("POST", "/api/v1/sim/faults", {"fault": "dropout", "sensor": "handle"}),
    ("DELETE", "/api/v1/sim/faults", None),
]


def _refused(client: TestClient, headers: dict[str, str], detail: str) -> None:
    for method, path, body in MOTION:
        r = client.request(method, path, json=body, headers=headers)
        assert r.status_code == 409 and r.json()["detail"] == detail, (method, path, r.text)


def test_control_is_taken_and_given_and_the_other_side_is_refused(server) -> None:
    client, keys, _ = server
    admin, viewer = keys["admin"], keys["viewer"]
    state = client.get("/api/v1/control", headers=viewer).json()
    assert state["location"] == "remote" and state["changed_by"] == "server start"
    assert client.get("/api/v1/cell", headers=viewer).json()["control"] == "remote"
    _sign_in(client, admin)  # the cell's screen, as an admin: every motion command is allowed
    _refused(client, NOBODY, REMOTE_HAS_IT)
    r = client.post("/api/v1/control", json={"location": "local"}, headers=viewer)
    assert r.status_code == 403  # handing control over needs an operator
    ticket = client.post("/api/v1/ws-ticket", headers=viewer).json()["ticket"]
    with client.websocket_connect(f"/ws/events?ticket={ticket}") as events:
        taken = _hand_to(client, NOBODY, "local")  # the screen takes control
        for _ in range(20):  # the hub's mode event may come first
            msg = msgpack.unpackb(events.receive_bytes())
            if msg.get("type") == "control":
                break
    assert taken["changed_by"] == "Admin Tester"  # the person the key belongs to
    assert msg == {"type": "control", **taken}
    again = _hand_to(client, NOBODY, "local")  # the same location again changes nothing
    assert again == taken
    assert client.get("/api/v1/control", headers=viewer).json() == taken
    assert client.get("/api/v1/cell", headers=viewer).json()["control"] == "local"
    _refused(client, admin, LOCAL_HAS_IT)
    # Local moves the robot now; Remote's STOP and a run's stop are still accepted.
    run = client.post("/api/v1/demonstrations", json=DEMO, headers=NOBODY)
    assert run.status_code == 201, run.text
    stopped = client.post(f"/api/v1/runs/{run.json()['id']}/stop", headers=keys["operator"])
    assert stopped.status_code == 200 and stopped.json()["status"] == "stopped"
    assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
    wait_mode(client, viewer, "fault", timeout_s=60)
    r = client.post("/api/v1/safety/reset", headers=admin)
    assert r.status_code == 409 and r.json()["detail"] == LOCAL_HAS_IT
    assert client.post("/api/v1/safety/reset", headers=NOBODY).status_code == 200
    wait_mode(client, viewer, "idle", timeout_s=60)
    # The screen gives control back; then the screen's STOP and run stop are still accepted.
    given = _hand_to(client, NOBODY, "remote")
    assert given["changed_by"] == "Admin Tester" and given["changed_at"] > taken["changed_at"]
    run = client.post("/api/v1/demonstrations", json=DEMO, headers=admin)
    assert run.status_code == 201, run.text
    r = client.post("/api/v1/demonstrations", json=DEMO, headers=NOBODY)
    assert r.status_code == 409 and r.json()["detail"] == REMOTE_HAS_IT
    stopped = client.post(f"/api/v1/runs/{run.json()['id']}/stop", headers=NOBODY)
    assert stopped.status_code == 200 and stopped.json()["status"] == "stopped"
    assert client.post("/api/v1/safety/protective-stop", headers=NOBODY).status_code == 200
    wait_mode(client, viewer, "fault", timeout_s=60)
    assert client.post("/api/v1/safety/reset", headers=admin).status_code == 200


def _train_and_activate(client: TestClient, keys: dict[str, dict[str, str]]) -> int:
    """A quickly trained model (few epochs) made the whiteboard's active model."""
    op, eng = keys["operator"], keys["engineer"]
    run_ids = []
    for seed in (1, 2):  # training takes two demonstrations at least
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1, "seed": seed}
        run = client.post("/api/v1/demonstrations", json=body, headers=op).json()
        assert wait_status(client, run["id"], op)["status"] == "completed"
        run_ids.append(run["id"])
    body = {"run_ids": run_ids, "epochs": 10}
    r = client.post("/api/v1/training-runs", json=body, headers=eng)
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 300
    tr = r.json()
    while tr["status"] not in ("completed", "failed", "cancelled"):
        assert time.monotonic() < deadline, tr
        time.sleep(0.2)
        tr = client.get(f"/api/v1/training-runs/{tr['id']}", headers=eng).json()
    assert tr["status"] == "completed", tr
    r = client.post(
        f"/api/v1/models/{tr['model_id']}/activate", json={"surface": "whiteboard"}, headers=eng
    )
    assert r.status_code == 200, r.text
    return int(tr["model_id"])


def test_a_work_order_waits_while_local_has_control_and_starts_under_remote(server) -> None:
    client, keys, _ = server
    op = keys["operator"]
    model_id = _train_and_activate(client, keys)
    _sign_in(client, op)
    _hand_to(client, NOBODY, "local")
    order = {"order_id": "WO-LOCAL-1", "surface": "whiteboard", "cycles": 1}
    r = client.post("/api/v1/work-orders", json=order, headers=op)  # the MES may still queue it
    assert r.status_code == 201 and r.json()["state"] == "waiting", r.text
    # The dispatcher looks after the order came, finds the cell idle and free (it names that
    # reason only then) and leaves the order waiting because the cell's screen has control.
    deadline = time.monotonic() + 120
    while (o := client.get("/api/v1/work-orders/WO-LOCAL-1", headers=op).json())[
        "waiting_for"
    ] != "Local (the cell's screen) has control":
        assert time.monotonic() < deadline, o
        time.sleep(0.05)
    assert o["state"] == "waiting" and o["run_id"] is None, o
    assert client.get("/api/v1/cell", headers=op).json()["mode"] == "idle"
    _hand_to(client, NOBODY, "remote")
    deadline = time.monotonic() + 120
    while o["state"] == "waiting":
        assert time.monotonic() < deadline, o
        time.sleep(0.05)
        o = client.get("/api/v1/work-orders/WO-LOCAL-1", headers=op).json()
    assert o["state"] in ("running", "completed"), o
    assert o["run_id"] is not None and o["model_id"] == model_id and o["waiting_for"] is None
    run = client.get(f"/api/v1/runs/{o['run_id']}", headers=op).json()
    assert run["kind"] == "autonomous"
    # The cell's screen may cancel the MES's order even without control.
    _hand_to(client, NOBODY, "local")
    c = client.post("/api/v1/work-orders/WO-LOCAL-1/cancel", headers=NOBODY)
    if c.status_code == 200:
        assert c.json()["state"] == "aborted", c.text
    else:  # it ran to its end first
        assert c.status_code == 409 and "is completed" in c.json()["detail"], c.text
    assert wait_status(client, o["run_id"], op)["status"] != "recording"
