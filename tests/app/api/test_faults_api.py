"""Fault injection through the API (`/api/v1/sim/faults`) and the CLI (`polishcell demo --fault`):
roles, clear 422s, 409 on a cell that is not the simulation, the reaction stored (the run faulted
with its samples up to the fault, the event on /safety/events and /alarms), and the reset saying
what it cleared and what is still injected."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema_rs
import numpy as np
import pytest

from app.usecases.runfile import read_run
from controller.modes import Mode
from controller.record import COL
from tests.app.waits import wait_mode, wait_status

URL = "/api/v1/sim/faults"


def _faults(client: Any, headers: dict[str, str]) -> list[dict[str, Any]]:
    r = client.get(URL, headers=headers)
    assert r.status_code == 200, r.text
    faults: list[dict[str, Any]] = r.json()["faults"]
    return faults


def _events(client: Any, headers: dict[str, str], reason: str) -> list[dict[str, Any]]:
    """The stored events of a reason, once there is one (the recorder stores every 250 ms)."""
    deadline = time.monotonic() + 60
    while True:
        events = client.get("/api/v1/safety/events", headers=headers).json()
        found = [e for e in events if e["reason"] == reason]
        if found or time.monotonic() > deadline:
            return found
        time.sleep(0.05)


def test_engineers_inject_operators_clear_anyone_who_sees_the_cell_reads(server) -> None:
    client, keys, _ = server
    # Long enough to be still on when it is cleared: a headless cell's clock runs several times
    # faster than the wall clock, and a loaded machine's requests take seconds.
    body = {"fault": "spikes", "sensor": "handle", "magnitude_n": 60, "duration_s": 3600}
    assert client.post(URL, json=body).status_code == 401
    for role in ("viewer", "operator"):
        r = client.post(URL, json=body, headers=keys[role])
        assert r.status_code == 403 and "engineer" in r.json()["detail"], r.text
    assert client.delete(URL, headers=keys["viewer"]).status_code == 403
    # The side in control (Remote, for these keys) may clear: an operator too.
    assert client.delete(URL, headers=keys["operator"]).status_code == 200
    assert client.get(URL).status_code == 401
    assert _faults(client, keys["viewer"]) == []
    r = client.post(URL, json=body, headers=keys["engineer"])
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["detail"].startswith("injected: spikes of 60 N every 0.25 s on the handle sensor")
    (f,) = answer["faults"]
    assert f["fault"] == "spikes" and f["on"] and f["spec"]["magnitude_n"] == 60.0
    assert f["until_t_s"] == pytest.approx(f["start_t_s"] + 3600.0)
    assert _faults(client, keys["viewer"])[0]["id"] == f["id"]
    # Cleared with {"fault": "none"} or DELETE.
    r = client.post(URL, json={"fault": "none"}, headers=keys["admin"])
    assert r.status_code == 200 and r.json()["faults"] == [], r.text
    assert (
        r.json()["detail"] == "cleared 1 fault(s): spikes of 60 N every 0.25 s on the handle sensor"
    )
    r = client.delete(URL, headers=keys["engineer"])
    assert r.status_code == 200 and r.json()["detail"] == "cleared: no fault was injected"


BAD_FAULTS: list[tuple[dict[str, Any], list[str]]] = [
    ({}, ["body"]),
    ({"fault": "melt"}, ["body"]),
    ({"fault": "spikes", "sensor": "handle"}, ["body", "spikes", "magnitude_n"]),
    ({"fault": "spikes", "sensor": "wrist", "magnitude_n": 5}, ["body", "spikes", "sensor"]),
    (
        {"fault": "drift", "sensor": "flange", "rate_n_per_s": 0},
        ["body", "drift", "rate_n_per_s"],
    ),
    ({"fault": "nan", "sensor": "flange", "duration_s": 0}, ["body", "nan", "duration_s"]),
    ({"fault": "lost_commands", "fraction": 2}, ["body", "lost_commands", "fraction"]),
    ({"fault": "yank", "direction": [0, 0, 0]}, ["body", "yank", "direction"]),
    ({"fault": "yank", "after_s": -1}, ["body", "yank", "after_s"]),
    ({"fault": "dropout", "sensor": "handle", "colour": 1}, ["body", "dropout", "colour"]),
    ({"fault": "none", "sensor": "handle"}, ["body", "none", "sensor"]),
]


@pytest.mark.parametrize(("body", "loc"), BAD_FAULTS)
def test_a_bad_fault_gets_a_422_naming_the_field(server, body: dict, loc: list[str]) -> None:
    client, keys, _ = server
    r = client.post(URL, json=body, headers=keys["engineer"])
    assert r.status_code == 422, r.text
    assert any(e["loc"] == loc for e in r.json()["detail"]), r.json()
    assert _faults(client, keys["viewer"]) == [], "a refused fault injects nothing"


def _published_body_schema(client: Any) -> dict[str, Any]:
    """The request body's schema as the server publishes it, its references resolvable."""
    doc = client.get("/openapi.json").json()
    body = doc["paths"][URL]["post"]["requestBody"]["content"]["application/json"]["schema"]
    return {**body, "components": doc["components"]}


def test_the_published_schema_refuses_what_the_server_refuses_and_takes_the_edges(server) -> None:
    """A client that checks its body against the OpenAPI schema is never surprised by a 422: a
    zero drift rate and a zero yank direction are refused by the schema too, and the smallest
    directions and rates it admits are taken (a direction scaled without underflow)."""
    client, keys, _ = server
    schema = jsonschema_rs.Draft202012Validator(_published_body_schema(client))
    for body, _ in BAD_FAULTS:
        assert not schema.is_valid(body), f"the schema admits {body}, which the server refuses"
    edges: list[tuple[dict[str, Any], dict[str, Any]]] = [
        (
            {"fault": "yank", "direction": [5e-324, 0, 0], "after_s": 3600},
            {"direction": [1.0, 0.0, 0.0]},
        ),
        (
            {"fault": "yank", "direction": [0, -1e-300, 1e-300], "after_s": 3600},
            {"direction": [0.0, -(0.5**0.5), 0.5**0.5]},
        ),
        (
            {"fault": "drift", "sensor": "flange", "rate_n_per_s": -5e-324, "after_s": 3600},
            {"rate_n_per_s": -5e-324},
        ),
    ]
    for body, expected in edges:
        assert schema.is_valid(body), body
        r = client.post(URL, json=body, headers=keys["engineer"])
        assert r.status_code == 200, r.text
        (held,) = r.json()["faults"]
        for name, value in expected.items():
            assert held["spec"][name] == pytest.approx(value, rel=1e-12), held
        assert client.delete(URL, headers=keys["engineer"]).status_code == 200
        assert _faults(client, keys["viewer"]) == []


def test_a_cell_that_is_not_the_simulation_answers_409(hardware_like) -> None:
    client, keys, _ = hardware_like
    for method in ("GET", "POST", "DELETE"):
        r = client.request(method, URL, json={"fault": "nan", "sensor": "handle"},
                           headers=keys["engineer"])  # fmt: skip
        assert r.status_code == 409, (method, r.text)
        assert "needs the simulated cell; this cell is hardware-like" in r.json()["detail"]


def test_a_fault_during_a_demonstration_is_stored_and_the_reset_says_what_it_cleared(
    server,
) -> None:
    client, keys, _ = server
    op, eng, viewer = keys["operator"], keys["engineer"], keys["viewer"]
    body = {"surface": "whiteboard", "operator_label": "tester", "virtual_operator": "expert"}
    run = client.post("/api/v1/demonstrations", json=body, headers=op).json()
    # Some of the run stored before the fault comes.
    deadline = time.monotonic() + 60
    while client.get(f"/api/v1/runs/{run['id']}", headers=viewer).json()["n_samples"] <= 50:
        assert time.monotonic() < deadline, "the run stored no samples"
        time.sleep(0.02)
    r = client.post(URL, json={"fault": "nan", "sensor": "flange"}, headers=eng)
    assert r.status_code == 200, r.text
    wait_mode(client, viewer, "fault", timeout_s=60)
    # The run ends faulted, with its samples up to the tick that latched.
    done = wait_status(client, run["id"], viewer)
    assert done["status"] == "faulted" and done["n_samples"] > 50
    samples = client.get(f"/api/v1/runs/{run['id']}/samples", headers=viewer).json()
    modes = [row[COL["mode"]] for row in samples["rows"]]
    assert modes[-1] == int(Mode.FAULT) and set(modes[:-1]) == {int(Mode.DEMONSTRATION)}
    t = np.array([row[0] for row in samples["rows"]])
    np.testing.assert_allclose(np.diff(t), 0.002, atol=1e-9)  # none missing
    # The event, with its reason, on the safety log and as an active alarm of the run.
    (event,) = _events(client, viewer, "nan")
    assert event["run_id"] == run["id"] and "flange sensor reading is not finite" in event["detail"]
    alarm = client.get("/api/v1/alarms", params={"active": True}, headers=viewer).json()[0]
    assert alarm["reason"] == "nan" and alarm["first_out"] and alarm["run_id"] == run["id"]
    # The reset is refused while the fault would trip the cell again at once.
    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 409, r.text
    assert "reset refused: still injected, nan on the flange sensor" in r.json()["detail"]
    assert client.delete(URL, headers=eng).json()["faults"] == []
    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["cleared_reason"] == "nan" and "not finite" in answer["cleared_detail"]
    assert answer["alarms_cleared"] == 1 and answer["faults_injected"] == []
    assert answer["detail"].startswith("reset: the cell is idle; cleared nan (flange sensor")
    assert answer["detail"].endswith("; 1 alarm(s) cleared; no faults injected")


def test_a_reset_with_a_fault_still_injected_names_it(server) -> None:
    client, keys, _ = server
    op, eng, viewer = keys["operator"], keys["engineer"], keys["viewer"]
    spikes = {"fault": "spikes", "sensor": "flange", "magnitude_n": 40, "interval_s": 0.5}
    assert client.post(URL, json=spikes, headers=eng).status_code == 200
    # One-sample spikes are warnings: stored events that latch nothing.
    first = _events(client, viewer, "sensor_spike")[-1]  # newest first
    size = float(first["detail"].removeprefix("flange sensor: a one-sample outlier of ")[:4])
    assert size == pytest.approx(40.0, abs=0.5) and not first["backoff"], first
    alarm = next(
        a for a in client.get("/api/v1/alarms", headers=viewer).json() if a["id"] == first["id"]
    )
    assert alarm["priority"] == "low" and alarm["text"].startswith("Sensor spike (warning): ")
    assert not alarm["first_out"]
    assert client.get("/api/v1/cell", headers=viewer).json()["mode"] == "idle"
    assert client.post(URL, json={"fault": "yank"}, headers=eng).status_code == 200
    wait_mode(client, viewer, "fault", timeout_s=60)
    (trip,) = _events(client, viewer, "force_limit")
    assert trip["backoff"]
    # The retraction runs its course: the tool backs off, then the phase ends (still latched).
    deadline = time.monotonic() + 60
    while (cell := client.get("/api/v1/cell", headers=viewer).json())["phase"] != "none":
        assert cell["phase"] == "backoff" and time.monotonic() < deadline, cell
        time.sleep(0.02)
    assert cell["mode"] == "fault", cell
    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["cleared_reason"] == "force_limit"
    assert [f["fault"] for f in answer["faults_injected"]] == ["spikes"]
    assert answer["detail"].endswith(
        "faults still injected: spikes of 40 N every 0.5 s on the flange sensor"
    )


def test_an_injected_control_error_latches_through_the_guard(server) -> None:
    client, keys, _ = server
    eng, viewer = keys["engineer"], keys["viewer"]
    r = client.post(URL, json={"fault": "control_error", "after_s": 0.2}, headers=eng)
    assert r.status_code == 200, r.text
    assert r.json()["detail"] == "injected: a control error: the first tick in 0.2 s raises"
    assert [f["fault"] for f in r.json()["faults"]] == ["control_error"]
    cell = wait_mode(client, viewer, "fault", timeout_s=60)
    assert "InjectedTickError: injected control error" in cell["tripped"]
    (event,) = _events(client, viewer, "control_error")
    assert event["detail"].startswith("control tick failed: InjectedTickError")
    assert _faults(client, viewer) == []
    health = client.get("/api/v1/health").json()
    assert health["loop"]["failed_ticks"] == 1 and health["status"] == "ok"


# --- the CLI ------------------------------------------------------------------------------------
def _demo(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "demo", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_demo_with_a_fault_ends_at_the_trip_and_keeps_the_ticks_up_to_it(tmp_path: Path) -> None:
    out = tmp_path / "run.csv"
    fault = {"fault": "nan", "sensor": "handle", "after_s": 1.0}
    p = _demo(
        "--cycles", "1", "--control-hz", "250", "--fault", json.dumps(fault), "--out", str(out),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "the cell faulted at" in p.stdout and "nan: handle sensor reading" in p.stdout
    cols, meta = read_run(out)
    assert meta["fault"] == {"fault": "nan", "sensor": "handle", "after_s": 1.0, "duration_s": None}
    (trip,) = meta["safety_events"]
    assert trip["reason"] == "nan" and not trip["warning"]
    t = cols["t_s"]
    np.testing.assert_allclose(np.diff(t), 1 / 250, atol=1e-9)  # every tick up to the trip
    assert set(cols["mode"]) == {"demonstration"}
    assert t[-1] < trip["t_s"] <= t[-1] + 2 / 250  # the last tick before the one that latched
    assert t[-1] - t[0] == pytest.approx(1.0, abs=0.01)


def test_demo_with_spikes_goes_on_and_records_the_warnings(tmp_path: Path) -> None:
    out = tmp_path / "run.parquet"
    fault = {"fault": "spikes", "sensor": "flange", "magnitude_n": 50, "interval_s": 2.0}
    p = _demo(
        "--cycles", "1", "--control-hz", "250", "--fault", json.dumps(fault), "--out", str(out),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "faulted" not in p.stdout
    cols, meta = read_run(out)
    events = meta["safety_events"]
    assert events and {(e["reason"], e["warning"]) for e in events} == {("sensor_spike", True)}
    assert meta["sim_duration_s"] > 4.0  # the whole cycle, not cut short


def test_demo_refuses_a_fault_that_is_not_one(tmp_path: Path) -> None:
    p = _demo(
        "--fault", '{"fault": "spikes", "sensor": "handle"}', "--out", str(tmp_path / "a.csv")
    )
    assert p.returncode == 2
    assert "--fault: not a fault: spikes.magnitude_n: Field required" in p.stderr
    assert not (tmp_path / "a.csv").exists()
