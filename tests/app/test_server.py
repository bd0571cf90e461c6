"""The server on the simulated cell (headless pacing) with a real SQLite file."""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from sqlmodel import Session

from app.db import make_engine, upgrade
from app.main import create_app
from app.services import seed_surfaces
from app.services.auth import create_key
from app.settings import Settings
from app.tables import Role, Run, RunStatus
from controller.safety import SafetyLimits
from sim.commands import SimSetWorkpiece
from sim.ink import InkSpec
from sim.surfaces import preset
from tests.app.databases import BOTH_DATABASES
from tests.app.waits import STOPPED, poll, wait_events, wait_mode, wait_status

DEADLINE_S = 120.0  # a wait longer than this is a hang, not a busy machine


def test_health_needs_no_key_and_everything_else_does(server) -> None:
    client, keys, _ = server
    # A loaded machine may leave the loop's thread unscheduled for the health check's half second
    # (503, stale): it is well once it comes round.
    h = poll(lambda: client.get("/api/v1/health"), lambda r: r.status_code == 200, "health").json()
    assert h["status"] == "ok" and h["loop"]["running"] and h["loop"]["mode"] == "idle"
    assert h["loop"]["failed_ticks"] == 0 and h["loop"]["last_failure"] is None
    r = client.get("/api/v1/cell")
    assert r.status_code == 401 and "API key" in r.json()["detail"]
    assert client.get("/api/v1/cell", headers={"X-API-Key": "pc_nonsense"}).status_code == 401
    cell = client.get("/api/v1/cell", headers=keys["viewer"]).json()
    assert (
        cell["backend"] == "mujoco" and cell["mode"] == "idle" and cell["surface"] == "whiteboard"
    )
    bearer = {"Authorization": "Bearer " + keys["viewer"]["X-API-Key"]}
    assert client.get("/api/v1/cell", headers=bearer).status_code == 200


def test_roles_gate_what_moves_the_robot_and_what_changes_the_controller(server) -> None:
    client, keys, _ = server
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
    r = client.post("/api/v1/demonstrations", json=body, headers=keys["viewer"])
    assert r.status_code == 403 and "operator" in r.json()["detail"]
    params = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [60, 60, 400]}
    assert (
        client.patch("/api/v1/controller/params", json=params, headers=keys["operator"]).status_code
        == 403
    )
    assert (
        client.patch("/api/v1/controller/params", json=params, headers=keys["engineer"]).status_code
        == 200
    )


def test_a_browser_signs_in_with_an_http_only_cookie(server) -> None:
    client, keys, _ = server
    r = client.post("/api/v1/session", json={"api_key": keys["operator"]["X-API-Key"]})
    assert r.status_code == 200
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "polishcell_session=" in cookie
    assert client.get("/api/v1/cell").status_code == 200  # the client keeps the cookie
    assert client.post("/api/v1/session", json={"api_key": "wrong"}).status_code == 401


@BOTH_DATABASES  # names are unique, and a surface others refer to stays
def test_surfaces_crud_with_clear_errors(server) -> None:
    client, keys, _ = server
    eng = keys["engineer"]
    names = [s["name"] for s in client.get("/api/v1/surfaces", headers=keys["viewer"]).json()]
    assert {"whiteboard", "chipboard"} <= set(names)
    new = {"name": "glass", "friction_mean": 0.3, "ink_removal_per_pa": 1e-10}
    r = client.post("/api/v1/surfaces", json=new, headers=eng)
    assert r.status_code == 201
    sid = r.json()["id"]
    assert client.post("/api/v1/surfaces", json=new, headers=eng).status_code == 409
    bad = client.post(
        "/api/v1/surfaces", json={**new, "name": "x", "friction_mean": -1}, headers=eng
    )
    assert bad.status_code == 422 and "friction_mean" in str(bad.json())
    extra = client.post("/api/v1/surfaces", json={**new, "name": "y", "colour": "red"}, headers=eng)
    assert extra.status_code == 422
    r = client.patch(f"/api/v1/surfaces/{sid}", json={"label": "float glass"}, headers=eng)
    assert r.json()["label"] == "float glass"
    assert client.delete(f"/api/v1/surfaces/{sid}", headers=eng).status_code == 204
    assert client.delete(f"/api/v1/surfaces/{sid}", headers=eng).status_code == 404
    # A surface a work order names stays (the order would be orphaned): 409 saying why.
    sid = client.post("/api/v1/surfaces", json=new, headers=eng).json()["id"]
    order = {"order_id": "WO-glass", "surface": "glass", "cycles": 1}
    assert client.post("/api/v1/work-orders", json=order, headers=eng).status_code == 201
    r = client.delete(f"/api/v1/surfaces/{sid}", headers=eng)
    assert r.status_code == 409 and "in use (work orders)" in r.json()["detail"], r.text
    assert sid in [s["id"] for s in client.get("/api/v1/surfaces", headers=eng).json()]


@BOTH_DATABASES  # a rename to a name taken is refused
def test_the_cell_names_its_workpiece_by_the_surface_s_new_name(server) -> None:
    client, keys, _ = server
    eng = keys["engineer"]
    assert client.get("/api/v1/cell", headers=eng).json()["surface"] == "whiteboard"
    wb = next(
        s for s in client.get("/api/v1/surfaces", headers=eng).json() if s["name"] == "whiteboard"
    )
    r = client.patch(f"/api/v1/surfaces/{wb['id']}", json={"name": "wb-2"}, headers=eng)
    assert r.status_code == 200 and r.json()["name"] == "wb-2"
    assert client.get("/api/v1/cell", headers=eng).json()["surface"] == "wb-2"
    r = client.delete(f"/api/v1/surfaces/{wb['id']}", headers=eng)
    assert r.status_code == 409 and "the cell's workpiece" in r.json()["detail"]
    r = client.patch(f"/api/v1/surfaces/{wb['id']}", json={"name": "chipboard"}, headers=eng)
    assert r.status_code == 409 and "exists" in r.json()["detail"]


# On both databases: the recorder's chunks, read back while and after it writes them; a run
# deleted with the chunks and ink maps that refer to it.
@BOTH_DATABASES
def test_demonstration_records_samples_and_stats_and_exports(server) -> None:
    client, keys, _ = server
    op = keys["operator"]
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1, "seed": 2,
            "operator_label": "virtual expert"}  # fmt: skip
    r = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["status"] == "recording" and run["kind"] == "demonstration"
    busy = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert busy.status_code == 409 and "busy" in busy.json()["detail"]
    # Deleting needs the engineer role; a run still recording is refused even so.
    assert client.delete(f"/api/v1/runs/{run['id']}", headers=op).status_code == 403
    eng = keys["engineer"]
    assert client.delete(f"/api/v1/runs/{run['id']}", headers=eng).status_code == 409
    done = wait_status(client, run["id"], op, timeout_s=DEADLINE_S)
    assert done["status"] == "completed"
    assert done["n_samples"] > 1000
    assert len(done["cycle_stats"]["max_fh_n"]) == 1
    assert 0.2 <= done["meta"]["ink_removed"] <= 0.6
    # The ink left as it started (a fresh board) and as it ended; the one cycle demonstrated
    # (a demonstration's cycles come from its path about the circle, not the controller).
    meta = done["meta"]
    assert meta["ink_left_start"] == pytest.approx(1.0, abs=0.01)
    assert meta["ink_left"] == pytest.approx(meta["ink_left_start"] - meta["ink_removed"])
    assert 0.9 <= meta["cycles_done"] <= 1.3, meta
    js = client.get(f"/api/v1/runs/{run['id']}/samples", params={"every": 10}, headers=op).json()
    assert js["columns"][:4] == ["t_s", "pos_x", "pos_y", "pos_z"]
    assert abs(len(js["rows"]) - done["n_samples"] / 10) <= 1
    csv = client.get(
        f"/api/v1/runs/{run['id']}/samples",
        params={"format": "csv", "t0": 1.0, "t1": 2.0},
        headers=op,
    )
    assert csv.status_code == 200 and csv.text.startswith("t_s,pos_x")
    pqt = client.get(f"/api/v1/runs/{run['id']}/samples", params={"format": "parquet"}, headers=op)
    table = pq.read_table(io.BytesIO(pqt.content))
    assert table.num_rows == done["n_samples"]
    listed = client.get("/api/v1/runs", params={"operator": "virtual expert"}, headers=op).json()
    assert [x["id"] for x in listed] == [run["id"]]
    relabel = client.patch(f"/api/v1/runs/{run['id']}", json={"operator_label": "E1"}, headers=op)
    assert relabel.json()["operator_label"] == "E1"
    assert client.delete(f"/api/v1/runs/{run['id']}", headers=eng).status_code == 204
    assert client.get(f"/api/v1/runs/{run['id']}", headers=op).status_code == 404


def test_stop_protective_stop_reset_and_safety_events(server) -> None:
    client, keys, _ = server
    op = keys["operator"]
    body = {"surface": "chipboard", "virtual_operator": "expert", "cycles": 5}
    run = client.post("/api/v1/demonstrations", json=body, headers=op).json()
    # The stop comes to a run under way: some of it stored.
    poll(
        lambda: client.get(f"/api/v1/runs/{run['id']}", headers=op).json(),
        lambda r: r["n_samples"] > 0,
        "the demonstration's first samples",
    )
    stopped = client.post(f"/api/v1/runs/{run['id']}/stop", headers=op).json()
    assert stopped["status"] == "stopped"
    assert client.post(f"/api/v1/runs/{run['id']}/stop", headers=op).status_code == 409
    assert client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]).status_code == 200
    wait_mode(client, op, "fault", timeout_s=DEADLINE_S)
    r = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert r.status_code == 409
    assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
    wait_mode(client, op, "idle", timeout_s=DEADLINE_S)
    # Events reach the database with the recorder's next chunk (every 250 ms).
    events = wait_events(client, op, 1, timeout_s=DEADLINE_S)
    assert events and events[0]["reason"] == "protective_stop"
    # The stop's old path still stops (for clients written against it), and says it is old.
    assert client.post("/api/v1/safety/estop", headers=keys["viewer"]).status_code == 200
    wait_mode(client, op, "fault", timeout_s=DEADLINE_S)
    paths = client.get("/openapi.json").json()["paths"]
    assert paths["/api/v1/safety/estop"]["post"]["deprecated"] is True
    assert not paths["/api/v1/safety/protective-stop"]["post"].get("deprecated", False)
    events = wait_events(client, op, 2, timeout_s=DEADLINE_S)
    assert [e["reason"] for e in events[:2]] == ["protective_stop", "protective_stop"]


def test_a_hand_demonstration_after_a_virtual_one_records_until_it_is_stopped(server) -> None:
    """A virtual operator that finished its cycles stays attached to the simulated cell, done:
    a person's demonstration after it must not be ended as that operator's, after a few ticks."""
    client, keys, _ = server
    op = keys["operator"]
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
    first = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert first.status_code == 201, first.text
    ended = poll(
        lambda: client.get(f"/api/v1/runs/{first.json()['id']}", headers=op).json(),
        lambda r: r["status"] != "recording",
        "the expert's demonstration to end",
        timeout_s=DEADLINE_S,
    )
    assert ended["status"] == "completed", ended
    wait_mode(client, op, "idle", timeout_s=DEADLINE_S)
    hand = client.post(
        "/api/v1/demonstrations",
        json={"surface": "whiteboard", "operator_label": "A. Person"},
        headers=op,
    )
    assert hand.status_code == 201, hand.text
    run_id, rate = hand.json()["id"], hand.json()["sample_rate_hz"]
    # Two seconds of cell time recorded, and still recording: it ends when the person stops it.
    going = poll(
        lambda: client.get(f"/api/v1/runs/{run_id}", headers=op).json(),
        lambda r: r["status"] != "recording" or r["n_samples"] >= 2 * rate,
        "two seconds of the hand demonstration",
        timeout_s=DEADLINE_S,
    )
    assert going["status"] == "recording", going
    stopped = client.post(f"/api/v1/runs/{run_id}/stop", headers=op)
    assert stopped.status_code == 200 and stopped.json()["status"] == "stopped", stopped.text
    assert stopped.json()["n_samples"] >= 2 * rate


def test_the_safety_limits_are_the_controller_s(server) -> None:
    client, keys, _ = server
    assert client.get("/api/v1/safety/limits").status_code == 401
    r = client.get("/api/v1/safety/limits", headers=keys["viewer"])
    assert r.status_code == 200
    d = SafetyLimits()
    got = r.json()
    assert got["max_force_n"] == d.max_force_n == 80.0
    assert got["max_speed_m_s"] == d.max_speed_m_s == 0.2
    assert got == {k: list(v) if isinstance(v, tuple) else v for k, v in d.model_dump().items()}


def test_controller_params_are_validated_with_the_reason(server) -> None:
    client, keys, _ = server
    bad = {"mass_kg": [0.5, 3, 10], "damping_n_s_per_m": [30, 30, 400]}
    r = client.patch("/api/v1/controller/params", json=bad, headers=keys["engineer"])
    assert r.status_code == 409 and "below 1.5×" in r.json()["detail"]
    r = client.post(
        "/api/v1/sim/human-force",
        json={"force": [0, 0, -5], "duration_s": 0.5},
        headers=keys["operator"],
    )
    assert r.status_code == 200
    r = client.post(
        "/api/v1/sim/human-force",
        json={"force": [0, 0, 1e9], "duration_s": 0.5},
        headers=keys["operator"],
    )
    assert r.status_code == 422


def test_runs_left_recording_by_a_crash_are_marked_interrupted(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, pacing="headless", viewer=False)
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    seed_surfaces(engine)
    with Session(engine) as s:
        s.add(
            Run(
                kind="demonstration",
                surface_id=1,
                status=RunStatus.RECORDING.value,
                sample_rate_hz=500,
            )
        )
        s.commit()
    key = {"X-API-Key": create_key(engine, Role.VIEWER)}
    with TestClient(create_app(settings)) as client:
        runs = client.get("/api/v1/runs", headers=key).json()
    assert [r["status"] for r in runs] == ["interrupted"]


def test_telemetry_frames_carry_every_tick_and_events_report_modes(server) -> None:
    from app.services.telemetry import unpack_frame

    client, keys, _ = server
    op = keys["operator"]
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect), client.websocket_connect("/ws/telemetry"):
        pass  # no credentials: closed at once
    ticket = client.post("/api/v1/ws-ticket", headers=keys["viewer"]).json()["ticket"]
    ev_ticket = client.post("/api/v1/ws-ticket", headers=keys["viewer"]).json()["ticket"]
    with (
        client.websocket_connect(f"/ws/telemetry?ticket={ticket}") as ws,
        client.websocket_connect(f"/ws/events?ticket={ev_ticket}") as evs,
    ):
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
        assert client.post("/api/v1/demonstrations", json=body, headers=op).status_code == 201
        t_all = []
        for _ in range(10):
            msg, rows = unpack_frame(ws.receive_bytes())
            assert msg["columns"][0] == "t_s" and rows.shape[1] == len(msg["columns"])
            t_all.append(rows[:, 0])
        t = np.concatenate(t_all).astype(float)
        dt = np.diff(t)
        np.testing.assert_allclose(dt, 0.002, atol=1e-4)  # every tick, at the control rate
        import msgpack

        # The events come in the order they happen: the idle the socket met, then the run's start
        # and the mode it put the cell in, in either order.
        modes: list[dict] = []
        seen = 0  # every message: the cell's state comes between the modes
        while seen < 200 and not any(m.get("mode") == "demonstration" for m in modes):
            msg = msgpack.unpackb(evs.receive_bytes())
            seen += 1
            if msg.get("type") == "mode":
                modes.append(msg)
        assert any(m.get("mode") == "demonstration" for m in modes), modes
    # A ticket is single-use.
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(f"/ws/telemetry?ticket={ticket}") as ws2,
    ):
        ws2.receive_bytes()


def test_a_slow_client_loses_its_oldest_frames_only() -> None:
    import asyncio

    from app.services.telemetry import QUEUE_FRAMES, Client

    async def scenario() -> None:
        slow, fast = Client(), Client()
        for i in range(QUEUE_FRAMES * 3):
            frame = bytes([i])
            slow.offer(frame)
            fast.offer(frame)
            await fast.queue.get()  # the fast client keeps up
        assert slow.queue.qsize() == QUEUE_FRAMES and slow.dropped == QUEUE_FRAMES * 2
        first = await slow.queue.get()
        assert first == bytes([QUEUE_FRAMES * 2])  # the newest frames survive
        assert fast.dropped == 0

    asyncio.run(scenario())


def _train(client: TestClient, eng: dict[str, str], body: dict) -> dict:
    r = client.post("/api/v1/training-runs", json=body, headers=eng)
    assert r.status_code == 202, r.text
    tr_id = r.json()["id"]
    tr: dict = poll(
        lambda: client.get(f"/api/v1/training-runs/{tr_id}", headers=eng).json(),
        lambda tr: tr["status"] in ("completed", "failed", "cancelled"),
        f"training run {tr_id}",
        timeout_s=180,  # a training job's process starts, imports and trains
    )
    return tr


def test_end_to_end_demonstrate_train_activate_polish_and_fulfil_a_work_order(server) -> None:
    client, keys, _ = server
    op, eng = keys["operator"], keys["engineer"]
    run_ids = []
    for seed in (1, 2, 3):
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 2, "seed": seed}
        r = client.post("/api/v1/demonstrations", json=body, headers=op)
        assert r.status_code == 201, r.text
        done = wait_status(client, r.json()["id"], op, timeout_s=DEADLINE_S)
        assert done["status"] == "completed"
        assert len(done["cycle_stats"]["max_fh_n"]) == 2
        run_ids.append(done["id"])
    samples = client.get(f"/api/v1/runs/{run_ids[0]}/samples?format=json&every=50", headers=op)
    assert samples.status_code == 200 and len(samples.json()["rows"]) > 100
    body = {"run_ids": run_ids, "epochs": 40}  # the default feature set
    assert client.post("/api/v1/training-runs", json=body, headers=op).status_code == 403
    tr = _train(client, eng, body)
    assert tr["status"] == "completed", tr
    assert tr["features"] == "nocopy" and len(tr["progress"]["fold_rmse"]) == 3
    model_id = tr["model_id"]
    model = client.get(f"/api/v1/models/{model_id}", headers=op).json()
    assert model["lineage"] == [f"run{i}" for i in run_ids]
    assert model["alpha"] is None and model["beta"] is None  # nothing among its inputs to copy
    assert not model["fed_back"] and model["loop_gain"]["decision"] == "accepted"
    blob = client.get(f"/api/v1/models/{model_id}/download", headers=op)
    assert blob.status_code == 200 and blob.content[:2] == b"PK"
    r = client.post("/api/v1/autonomous", json={"surface": "whiteboard"}, headers=op)
    assert r.status_code == 409 and "no active model" in r.json()["detail"]
    r = client.post(
        f"/api/v1/models/{model_id}/activate", json={"surface": "whiteboard"}, headers=eng
    )
    assert r.status_code == 200 and r.json()["warnings"] == [], r.text
    # Autonomous: the surface's active model presses and moves like the expert did.
    r = client.post("/api/v1/sim/workpiece", json={"surface": "whiteboard"}, headers=op)
    assert r.status_code == 200, r.text
    r = client.post("/api/v1/autonomous", json={"surface": "whiteboard", "cycles": 2}, headers=op)
    assert r.status_code == 201, r.text
    auto = wait_status(client, r.json()["id"], op, timeout_s=DEADLINE_S)
    assert auto["status"] == "completed", auto
    meta = auto["meta"]
    assert meta["cycles_done"] >= 2.0 and meta["ink_removed"] > 0.3, meta
    expert = [
        client.get(f"/api/v1/runs/{i}", headers=op).json()["meta"]["mean_fenv_n"] for i in run_ids
    ]
    assert abs(meta["mean_fenv_n"] - sum(expert) / 3) < 0.3 * sum(expert) / 3, (meta, expert)
    assert client.get("/api/v1/safety/events", headers=op).json() == []
    # The MES's order runs the same way, on a new part, and reports its result.
    order = {"order_id": "WO-E2E-1", "surface": "whiteboard", "cycles": 2}
    r = client.post("/api/v1/work-orders", json=order, headers=op)
    assert r.status_code == 201, r.text
    o = poll(
        lambda: client.get("/api/v1/work-orders/WO-E2E-1", headers=op).json(),
        lambda o: o["state"] not in ("waiting", "running"),
        "work order WO-E2E-1",
    )
    assert o["state"] == "completed", o
    res = o["result"]
    assert res["run_status"] == "completed" and res["cycles"] >= 2.0
    assert res["ink_removed"] > 0.3 and res["ink_left"] < 0.7 and res["duration_s"] > 5
    assert abs(res["mean_fenv_n"] - meta["mean_fenv_n"]) < 2.0
    assert o["model_id"] == model_id


def test_activation_follows_the_loop_gain_rules_with_the_reason(server) -> None:
    """Whatever a model's α and β, activation follows the rules and says why."""
    client, keys, _ = server
    op, eng = keys["operator"], keys["engineer"]
    run_ids = []
    for seed in (1, 2):
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 2, "seed": seed}
        r = client.post("/api/v1/demonstrations", json=body, headers=op)
        run_ids.append(wait_status(client, r.json()["id"], op, timeout_s=DEADLINE_S)["id"])
    tr = _train(client, eng, {"run_ids": run_ids, "features": "thesis", "epochs": 200})
    assert tr["status"] == "completed", tr
    model = client.get(f"/api/v1/models/{tr['model_id']}", headers=op).json()
    assert 0.0 < model["alpha"] <= 1.2  # the thesis features follow the reaction, in part
    b_t = min(client.get("/api/v1/controller/params", headers=op).json()["damping_n_s_per_m"][:2])
    r = client.post(
        f"/api/v1/models/{model['id']}/activate", json={"surface": "whiteboard"}, headers=eng
    )
    if model["alpha"] >= 0.9 or model["beta"] >= 0.8 * b_t:
        assert r.status_code == 409 and "activation refused" in r.json()["detail"]
        auto = {"surface": "whiteboard", "model_id": model["id"]}
        r = client.post("/api/v1/autonomous", json=auto, headers=op)
        assert r.status_code == 409 and "may not drive the robot" in r.json()["detail"]
    else:
        assert r.status_code == 200, r.text
        warned = "amplified" in " ".join(r.json()["warnings"])
        assert warned == (model["alpha"] > 0.5), r.text
    bad = client.post("/api/v1/training-runs", json={"run_ids": [999]}, headers=eng)
    assert bad.status_code == 404
    both = client.post(
        "/api/v1/training-runs", json={"run_ids": run_ids, "surfaces": ["whiteboard"]}, headers=eng
    )
    assert both.status_code == 202  # named runs and a surface's runs, together


@BOTH_DATABASES  # an order id is unique: the same order again is the same job
def test_work_orders_are_idempotent_queued_and_fail_without_a_model(server) -> None:
    client, keys, _ = server
    op = keys["operator"]
    body = {"order_id": "WO-1001", "surface": "whiteboard", "cycles": 2}
    r = client.post("/api/v1/work-orders", json=body, headers=op)
    assert r.status_code == 201 and r.json()["state"] == "waiting"  # as queued
    again = client.post("/api/v1/work-orders", json=body, headers=op)
    assert again.status_code == 200 and again.json()["order_id"] == "WO-1001"
    other = client.post("/api/v1/work-orders", json={**body, "cycles": 3}, headers=op)
    assert other.status_code == 409
    assert len(client.get("/api/v1/work-orders", headers=op).json()) == 1

    def order(order_id: str) -> dict:
        got: dict = client.get(f"/api/v1/work-orders/{order_id}", headers=op).json()
        return got

    o = poll(lambda: order("WO-1001"), lambda o: o["state"] != "waiting", "WO-1001")
    assert o["state"] == "failed" and "no active model" in o["error"]
    c = client.post("/api/v1/work-orders/WO-1001/cancel", headers=op)
    assert c.status_code == 409 and "is failed" in c.json()["detail"]
    # While the cell is busy an order waits; cancelled then, it is aborted and never runs. The
    # demonstration is stopped by the test: long enough never to end by itself before.
    demo = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 20}
    run = client.post("/api/v1/demonstrations", json=demo, headers=op).json()
    r = client.post("/api/v1/work-orders", json={**body, "order_id": "WO-1002"}, headers=op)
    assert r.status_code == 201, r.text
    # The dispatcher looked after the order came, found the run in the way and left it waiting.
    o = poll(lambda: order("WO-1002"), lambda o: o["waiting_for"] is not None, "WO-1002")
    assert o["state"] == "waiting" and o["waiting_for"] == "a run is recording", o
    c = client.post("/api/v1/work-orders/WO-1002/cancel", headers=op)
    assert c.status_code == 200 and c.json()["state"] == "aborted", c.text
    assert client.post("/api/v1/work-orders/WO-1002/cancel", headers=op).status_code == 409
    assert client.post(f"/api/v1/runs/{run['id']}/stop", headers=op).status_code in STOPPED
    # The cell free again, the dispatcher takes the oldest waiting order: an order queued after
    # the aborted one is taken (and fails: no model) only once the aborted one was passed over.
    r = client.post("/api/v1/work-orders", json={**body, "order_id": "WO-1003"}, headers=op)
    assert r.status_code == 201, r.text
    o = poll(lambda: order("WO-1003"), lambda o: o["state"] != "waiting", "WO-1003")
    assert o["state"] == "failed" and "no active model" in o["error"], o
    got = order("WO-1002")
    assert got["state"] == "aborted" and got["run_id"] is None
    assert client.get("/api/v1/work-orders/WO-404", headers=op).status_code == 404


def test_events_report_run_start_and_end(server) -> None:
    import msgpack

    client, keys, _ = server
    op = keys["operator"]
    ticket = client.post("/api/v1/ws-ticket", headers=keys["viewer"]).json()["ticket"]
    with client.websocket_connect(f"/ws/events?ticket={ticket}") as evs:
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
        run_id = client.post("/api/v1/demonstrations", json=body, headers=op).json()["id"]
        seen = []
        deadline = time.monotonic() + DEADLINE_S
        completed = idle_after = False
        while time.monotonic() < deadline and not (completed and idle_after):
            msg = msgpack.unpackb(evs.receive_bytes())
            seen.append(msg)
            if msg.get("type") == "run" and msg.get("status") == "completed":
                completed = True
            # The run's end and the loop's return to idle come in either order.
            idle_after = idle_after or (
                msg.get("type") == "mode"
                and msg.get("mode") == "idle"
                and any(m.get("mode") == "demonstration" for m in seen)
            )
    runs = [m for m in seen if m.get("type") == "run" and m.get("run_id") == run_id]
    assert "recording" in [m["status"] for m in runs] and runs[-1]["status"] == "completed"
    assert runs[-1]["n_samples"] > 1000
    modes = [m["mode"] for m in seen if m.get("type") == "mode"]
    assert "demonstration" in modes and modes[-1] == "idle"


def test_after_a_stop_the_operator_retracts_and_jogs_the_tool_through_the_api(server) -> None:
    client, keys, _ = server
    op = keys["operator"]

    def cell() -> dict:
        return client.get("/api/v1/cell", headers=op).json()

    run = client.post(
        "/api/v1/demonstrations", json={"surface": "whiteboard", "operator_label": "p"}, headers=op
    ).json()
    push = {"force": [0, 0, -15], "duration_s": 2.0}
    assert client.post("/api/v1/sim/human-force", json=push, headers=op).status_code == 200
    poll(cell, lambda c: c["in_contact"], "the pad pressed on the part", DEADLINE_S)
    assert client.post("/api/v1/safety/protective-stop", headers=op).status_code == 200
    wait_mode(client, op, "fault", timeout_s=DEADLINE_S)
    r = client.post("/api/v1/motion/retract", headers=op)
    assert r.status_code == 409 and "reset it first" in r.json()["detail"], r.text
    assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
    wait_mode(client, op, "idle", timeout_s=DEADLINE_S)
    assert client.post("/api/v1/motion/retract", headers=keys["viewer"]).status_code == 403
    r = client.post("/api/v1/motion/retract", headers=op)
    assert r.status_code == 200 and r.json()["phase"] == "lift", r.text
    lifted = poll(
        cell,
        lambda c: c["phase"] == "none" and not c["in_contact"],
        "the retract to lift the pad off the part",
        DEADLINE_S,
    )
    assert lifted["mode"] == "idle"
    # Hold-to-run: the jog moves while held and stops when let go; a hold after it is a 409.
    for bad in ({"direction": "w+"}, {"direction": "z+", "speed": 1}, {}):
        assert client.post("/api/v1/motion/jog", json=bad, headers=op).status_code == 422
    r = client.post("/api/v1/motion/jog", json={"direction": "z+"}, headers=op)
    assert r.status_code == 200 and r.json()["phase"] == "jog" and r.json()["hold_ms"] == 200
    assert client.post("/api/v1/motion/jog/hold", headers=op).status_code in (200, 409)
    r = client.post("/api/v1/motion/jog/stop", headers=op)
    assert r.status_code == 200 and r.json()["phase"] == "none", r.text
    r = client.post("/api/v1/motion/jog/hold", headers=op)
    assert r.status_code == 409 and "no jog under way" in r.json()["detail"], r.text
    # A jog left alone stops by itself: its holds lapse.
    r = client.post("/api/v1/motion/jog", json={"direction": "x+"}, headers=op)
    assert r.status_code == 200, r.text
    poll(cell, lambda c: c["phase"] == "none", "the jog to stop when its holds lapse", DEADLINE_S)
    assert run["id"] > 0
    # The jog's start and stop are in the audit log; its hold messages are not.
    eng = keys["engineer"]
    entries = poll(
        lambda: client.get("/api/v1/audit", params={"action": "motion"}, headers=eng).json(),
        lambda e: sum("/motion/jog:" in x["action"] for x in e) >= 3,
        "the jogs in the audit log",
        DEADLINE_S,
    )
    actions = [x["action"] for x in entries]
    assert not any("jog/hold" in a for a in actions), actions
    assert any("/motion/jog/stop" in a for a in actions) and any("retract" in a for a in actions)


def test_a_demonstration_on_a_nearly_clean_board_is_said_at_its_start_and_flagged_in_training(
    server,
) -> None:
    client, keys, _ = server
    op, eng = keys["operator"], keys["engineer"]
    svc = client.app.state.service
    # A thin line of ink: one expert cycle takes nearly all of it.
    thin = InkSpec(thickness_um=0.02)
    svc.submit(SimSetWorkpiece(preset("whiteboard"), thin)).wait(DEADLINE_S)
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
    first = client.post("/api/v1/demonstrations", json=body, headers=op).json()
    assert "warning" not in first["meta"] and first["meta"]["ink_left_start"] > 0.99
    done = wait_status(client, first["id"], op, timeout_s=DEADLINE_S)
    assert done["meta"]["ink_left"] < 0.2, done["meta"]
    wait_mode(client, op, "idle", timeout_s=DEADLINE_S)
    second = client.post("/api/v1/demonstrations", json={**body, "seed": 1}, headers=op).json()
    assert second["meta"]["ink_left_start"] < 0.2
    assert "nearly clean" in second["meta"]["warning"], second["meta"]
    wait_status(client, second["id"], op, timeout_s=DEADLINE_S)
    r = client.post(
        "/api/v1/training-runs",
        json={"run_ids": [first["id"], second["id"]], "epochs": 1},
        headers=eng,
    )
    assert r.status_code == 202, r.text
    (warning,) = r.json()["warnings"]
    assert f"run {second['id']} started" in warning and "nearly clean board" in warning
    again = client.get(f"/api/v1/training-runs/{r.json()['id']}", headers=eng).json()
    assert again["warnings"] == [warning]


def test_the_feature_sets_say_before_training_what_their_models_meet_at_activation(server) -> None:
    client, keys, _ = server
    assert client.get("/api/v1/feature-sets").status_code == 401
    sets = client.get("/api/v1/feature-sets", headers=keys["viewer"]).json()
    assert [f["name"] for f in sets] == ["nocopy", "thesis"]  # the default first
    nocopy, thesis = sets
    assert nocopy["default"] and not thesis["default"]
    assert not nocopy["fed_back"] and thesis["fed_back"]
    assert "refused at activation" in thesis["activation"] and "α" in thesis["activation"]
    # The default training takes is the one listed as default.
    schema = client.get("/openapi.json").json()["components"]["schemas"]["TrainingCreate"]
    assert schema["properties"]["features"]["default"] == nocopy["name"]
