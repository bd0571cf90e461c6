"""Every route × every role: who may call what (and that the table covers every route)."""

from __future__ import annotations

import re

import pytest

from app.tables import Role
from tests.app.conftest import NAMES

PUBLIC = {
    ("GET", "/api/v1/health"),
    ("POST", "/api/v1/session"),
    ("DELETE", "/api/v1/session"),  # signing out: whatever cookie the caller has stops working
    ("GET", "/api/v1/station"),  # is this client a local station
    ("POST", "/api/v1/station"),  # register this browser by a station's token
}
# Routes that check their own credential: a session only (a key is refused as not one).
SESSION_ONLY = {("POST", "/api/v1/session/activity"), ("POST", "/api/v1/session/unlock")}
V, OP, E = Role.VIEWER, Role.OPERATOR, Role.ENGINEER
REQUIRED: dict[tuple[str, str], Role] = {
    ("GET", "/api/v1/cell"): V,
    ("GET", "/api/v1/cell/ink"): V,
    ("GET", "/api/v1/cell/timing"): V,
    ("POST", "/api/v1/cell/timing/window"): E,
    ("GET", "/api/v1/control"): V,
    ("POST", "/api/v1/control"): OP,
    ("POST", "/api/v1/control/request"): OP,
    ("POST", "/api/v1/control/request/answer"): OP,
    ("GET", "/api/v1/surfaces"): V,
    ("POST", "/api/v1/surfaces"): E,
    ("PATCH", "/api/v1/surfaces/{surface_id}"): E,
    ("DELETE", "/api/v1/surfaces/{surface_id}"): E,
    ("POST", "/api/v1/demonstrations"): OP,
    ("GET", "/api/v1/runs"): V,
    ("GET", "/api/v1/runs/{run_id}"): V,
    ("PATCH", "/api/v1/runs/{run_id}"): OP,
    ("DELETE", "/api/v1/runs/{run_id}"): E,
    ("POST", "/api/v1/runs/{run_id}/stop"): OP,
    ("GET", "/api/v1/runs/{run_id}/samples"): V,
    ("GET", "/api/v1/runs/facets"): V,
    ("GET", "/api/v1/runs/{run_id}/envelope"): V,
    ("GET", "/api/v1/runs/columns"): V,
    ("GET", "/api/v1/runs/{run_id}/path"): V,
    ("GET", "/api/v1/runs/{run_id}/ink"): V,
    ("GET", "/api/v1/events"): V,
    ("GET", "/api/v1/audit"): E,
    ("GET", "/api/v1/audit.csv"): E,
    ("POST", "/api/v1/sim/human-force"): OP,
    ("POST", "/api/v1/sim/workpiece"): OP,
    ("GET", "/api/v1/sim/faults"): V,
    ("POST", "/api/v1/sim/faults"): E,
    ("DELETE", "/api/v1/sim/faults"): OP,  # the side in control clears what it injected
    ("GET", "/api/v1/controller/params"): V,
    ("PATCH", "/api/v1/controller/params"): E,
    ("POST", "/api/v1/sensors/tare"): OP,
    ("POST", "/api/v1/motion/retract"): OP,
    ("POST", "/api/v1/motion/jog"): OP,
    ("POST", "/api/v1/motion/jog/hold"): OP,
    ("POST", "/api/v1/motion/jog/stop"): OP,
    # Anyone who can see the cell may stop it; at a local station, anyone (see the test).
    ("POST", "/api/v1/safety/protective-stop"): V,
    ("POST", "/api/v1/safety/estop"): V,  # the old path of the protective stop
    ("POST", "/api/v1/safety/reset"): OP,
    ("GET", "/api/v1/safety/events"): V,
    ("GET", "/api/v1/safety/limits"): V,
    ("GET", "/api/v1/safety/bands"): V,
    ("GET", "/api/v1/alarms"): V,
    ("POST", "/api/v1/alarms/{alarm_id}/ack"): OP,
    ("POST", "/api/v1/alarms/ack-all"): OP,
    ("POST", "/api/v1/alarms/{alarm_id}/shelve"): OP,
    ("POST", "/api/v1/alarms/{alarm_id}/unshelve"): OP,
    ("POST", "/api/v1/ws-ticket"): V,
    ("GET", "/api/v1/session"): V,  # any role: who the caller is
    ("GET", "/api/v1/feature-sets"): V,
    ("GET", "/api/v1/training-runs"): V,
    ("POST", "/api/v1/training-runs"): E,
    ("GET", "/api/v1/training-runs/{tr_id}"): V,
    ("GET", "/api/v1/training-runs/{tr_id}/predictions"): V,
    ("POST", "/api/v1/training-runs/{tr_id}/cancel"): E,
    ("GET", "/api/v1/models"): V,
    ("GET", "/api/v1/models/{model_id}"): V,
    ("GET", "/api/v1/models/{model_id}/download"): V,
    ("POST", "/api/v1/models/{model_id}/activate"): E,
    ("POST", "/api/v1/surfaces/{name}/deactivate"): E,
    ("POST", "/api/v1/surfaces/{name}/rollback"): E,
    ("GET", "/api/v1/surfaces/{name}/activations"): V,
    ("POST", "/api/v1/autonomous"): OP,
    ("POST", "/api/v1/work-orders"): OP,
    ("GET", "/api/v1/work-orders"): V,
    ("GET", "/api/v1/work-orders/{order_id}"): V,
    ("POST", "/api/v1/work-orders/{order_id}/cancel"): OP,
    ("POST", "/api/v1/usecase-reports"): E,
    ("GET", "/api/v1/usecase-reports"): V,
    ("GET", "/api/v1/usecase-reports/{job_id}"): V,
    ("POST", "/api/v1/usecase-reports/{job_id}/cancel"): E,
    ("GET", "/api/v1/usecase-reports/{job_id}/files/{name}"): V,
}


def test_the_table_covers_every_route(server) -> None:
    client, _, _ = server
    spec = client.get("/openapi.json").json()
    routes = {(m.upper(), p) for p, ops in spec["paths"].items() for m in ops}
    assert routes == set(REQUIRED) | PUBLIC | SESSION_ONLY


@pytest.mark.parametrize("who", ["nobody", "viewer", "operator", "engineer", "admin"])
def test_every_route_for_every_role(server, who: str) -> None:
    client, keys, _ = server
    headers = keys.get(who, {})
    have = Role[who.upper()] if who != "nobody" else None
    for (method, path), need in REQUIRED.items():
        url = re.sub(r"\{[^}]+\}", "999999", path)
        r = client.request(method, url, headers=headers, json={})
        if have is None and path in ("/api/v1/safety/protective-stop", "/api/v1/safety/estop"):
            # The test client is the cell PC's own browser, a local station: its STOP needs no
            # sign-in (from elsewhere it does: tests/app/test_authority.py).
            assert r.status_code == 200 and "nobody signed in" in r.text, r.text
        elif have is None:
            assert r.status_code == 401, (method, path, r.status_code)
        elif have < need:
            assert r.status_code == 403, (method, path, who, r.status_code)
        else:
            # Allowed through: whatever the answer, it is not an auth refusal and not a crash.
            assert r.status_code not in (401, 403), (method, path, who, r.status_code, r.text)
            assert r.status_code < 500, (method, path, who, r.status_code, r.text)
    # The public routes answer whoever calls: health with the loop's state, the session with a
    # clear refusal of a body without a key, and a sign-in for a key of any role.
    assert client.get("/api/v1/health", headers=headers).json()["status"] == "ok"
    r = client.post("/api/v1/session", headers=headers, json={})
    # By a key, or by a name and PIN: each way's missing field is named.
    locs = [e["loc"] for e in r.json()["detail"]]
    assert r.status_code == 422 and ["body", "SessionByKey", "api_key"] in locs, r.text
    assert ["body", "SessionByPin", "pin"] in locs, r.text
    for method, path in SESSION_ONLY:  # a key is no session; nothing at all is not either
        r = client.request(method, path, headers=headers, json={"pin": "1234"})
        assert r.status_code == 401 and "session is required" in r.text, (path, r.text)
    r = client.post("/api/v1/session", json={"api_key": "pc_not-a-key"})
    assert r.status_code == 401 and "unknown" in r.json()["detail"]
    # The caller's own role, by its key; 401 without one.
    r = client.get("/api/v1/session", headers=headers)
    if have is None:
        assert r.status_code == 401, r.text
    else:
        me = r.json()
        assert r.status_code == 200 and me["role"] == who and me["via"] == "key", r.text
        assert me["name"] == NAMES[Role[who.upper()]] and me["location"] == "remote", me
    if have is not None:
        r = client.post("/api/v1/session", json={"api_key": headers["X-API-Key"]})
        name = NAMES[Role[who.upper()]]
        assert r.status_code == 200 and r.json()["detail"] == f"signed in as {who}: {name}"
        # ...and by the session cookie the sign-in left in the client, Local at this station.
        me = client.get("/api/v1/session").json()
        assert (me["role"], me["name"], me["via"]) == (who, name, "session"), me
        assert me["location"] == "local" and me["station"] == "station 127.0.0.1", me
