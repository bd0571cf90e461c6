"""The ink map of the current workpiece, read from the loop's snapshot."""

from __future__ import annotations

import time

import numpy as np

from tests.app.waits import wait_status


def _ink(client, headers) -> dict:
    r = client.get("/api/v1/cell/ink", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()


def test_the_ink_map_is_the_marked_ring_and_a_demonstration_removes_ink(server) -> None:
    client, keys, _ = server
    viewer, op = keys["viewer"], keys["operator"]
    before = _ink(client, viewer)
    x, y, left = (np.array(before[k]) for k in ("x_m", "y_m", "left"))
    assert before["resolution_m"] == 0.001 and before["t_s"] >= 0.0
    assert len(x) == len(y) == len(left) > 1000
    # The marker circle: radius 100 mm, 6 mm wide, about the workpiece frame's origin.
    r = np.hypot(x, y)
    assert np.all(np.abs(r - 0.100) <= 0.003 + 1e-9), (r.min(), r.max())
    assert np.all((left >= 0.0) & (left <= 1.0)) and np.all(left == 1.0)  # freshly marked
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
    run = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert run.status_code == 201, run.text
    assert wait_status(client, run.json()["id"], op)["status"] == "completed"
    after = _ink(client, viewer)
    assert after["t_s"] > before["t_s"]
    assert after["x_m"] == before["x_m"] and after["y_m"] == before["y_m"]  # the same cells
    left_after = np.array(after["left"])
    assert np.all((left_after >= 0.0) & (left_after <= 1.0))
    assert left_after.sum() < 0.9 * left.sum()  # polished: less ink left
    assert np.all(np.round(left_after, 3) == left_after)  # 3 decimals
    # A new part is freshly marked again, from the loop's next snapshot on.
    r = client.post("/api/v1/sim/workpiece", json={"surface": "whiteboard"}, headers=op)
    assert r.status_code == 200, r.text
    deadline = time.monotonic() + 60
    while not np.all(np.array(_ink(client, viewer)["left"]) == 1.0):
        assert time.monotonic() < deadline, "the new part's ink map never showed"
        time.sleep(0.02)


def test_a_cell_without_an_ink_map_answers_409_with_the_reason(hardware_like) -> None:
    client, keys, _ = hardware_like
    r = client.get("/api/v1/cell/ink", headers=keys["viewer"])
    assert r.status_code == 409 and "no ink map" in r.json()["detail"], r.text
