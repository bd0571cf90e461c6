"""A server that dies while it records comes back to the same cell: the cell held the robot and
kept its ring, and the new server stores the rows the old one never wrote, then ends the run as
interrupted. Real `polishcell serve` processes, a real SIGKILL."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import httpx
import numpy as np

from app.cellproc import layout
from app.cellproc.ring import Vector
from controller.modes import Mode
from controller.record import COL
from tests.app.server_proc import server_process
from tests.app.waits import poll


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (any of its threads may have started them)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _cell_mode(cell_pid: int) -> Mode:
    """The cell's mode as its snapshot in shared memory says, read without its server."""
    vec = Vector.attach(layout.segments("cell-1", cell_pid)["snap"])
    try:
        got = vec.read()
        assert got is not None
        return Mode(int(got[1][layout.N_HEAD + COL["mode"]]))
    finally:
        vec.close()


def _samples(base: str, key: dict[str, str], run_id: int) -> np.ndarray:
    r = httpx.get(
        f"{base}/api/v1/runs/{run_id}/samples",
        params={"columns": "t_s,mode,spindle,vcmd_x,vcmd_y,vcmd_z"},
        headers=key,
        timeout=60,
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["columns"] == ["t_s", "mode", "spindle", "vcmd_x", "vcmd_y", "vcmd_z"]
    return np.array(body["rows"], dtype=float)


def test_a_server_killed_while_recording_comes_back_and_loses_no_row(tmp_path: Path) -> None:
    env = {"POLISHCELL_CELL_ORPHAN_S": "120"}
    with server_process(tmp_path, pacing="live", **env) as first:
        op = first.keys["operator"]
        cell_pid = None
        body = {"surface": "whiteboard", "operator_label": "t", "virtual_operator": "expert",
                "cycles": 50}  # fmt: skip
        r = httpx.post(f"{first.base}/api/v1/demonstrations", json=body, headers=op, timeout=60)
        assert r.status_code in (200, 201), r.text
        run_id = r.json()["id"]
        # Some chunks stored: the server is recording when it dies.
        poll(
            lambda: httpx.get(f"{first.base}/api/v1/runs/{run_id}", headers=op, timeout=60).json(),
            lambda run: run["n_samples"] > 500,
            "samples stored",
        )
        for child in _children(first.proc.pid):
            cmd = Path(f"/proc/{child}/cmdline").read_bytes()
            if b"cell" in cmd and b"--owned" in cmd:
                cell_pid = child
        assert cell_pid is not None, "the server started no cell process"
        os.kill(first.proc.pid, signal.SIGKILL)
        first.proc.wait(60)
        # The cell outlives its server (a session of its own) and holds the robot.
        assert Path(f"/proc/{cell_pid}").exists()

    with server_process(tmp_path, pacing="live", **env) as second:
        op = second.keys["operator"]
        run = poll(
            lambda: httpx.get(f"{second.base}/api/v1/runs/{run_id}", headers=op, timeout=60).json(),
            lambda run: run["status"] != "recording",
            "the run ended",
        )
        assert run["status"] == "interrupted", run
        assert run["meta"]["recovered_rows"] > 0, run["meta"]
        assert "dropped_rows" not in run["meta"]
        rows = _samples(second.base, op, run_id)
        assert len(rows) == run["n_samples"]
        # Every tick, once: one period apart from the first row to the last.
        steps = np.diff(rows[:, 0])
        assert np.allclose(steps, steps[0], atol=1e-9), np.unique(np.round(steps, 6))
        # The run's last tick is the cell's fault for the lost server (the ticks after it, the
        # robot held and the spindle off, belong to no run).
        assert rows[-1, 1] == float(Mode.FAULT)
        assert np.all(rows[:-1, 1] == float(Mode.DEMONSTRATION))
        # The same cell: the second server attached to it rather than starting its own.
        assert Path(f"/proc/{cell_pid}").exists()
        health = httpx.get(f"{second.base}/api/v1/health", timeout=60).json()
        assert health["loop"]["mode"] == "fault", health
        # The cell's fault, raised with no server attached, reaches the new server's log.
        poll(
            lambda: httpx.get(f"{second.base}/api/v1/safety/events", headers=op, timeout=60).json(),
            lambda events: any("server was lost" in e["detail"] for e in events),
            "the lost server's fault in the safety log",
        )


def test_a_server_that_stalls_past_its_heartbeat_attaches_again_to_the_held_cell(
    tmp_path: Path,
) -> None:
    """An overloaded or stopped server misses its heartbeat: the cell holds the robot and drops
    it; once the server runs again, it attaches to the same cell, which shows the latched
    fault until the operator resets it."""
    with server_process(tmp_path, pacing="live") as srv:
        op, viewer = srv.keys["operator"], srv.keys["viewer"]
        cell_pids = [p for p in _children(srv.proc.pid) if b"--owned" in _cmdline(p)]
        assert len(cell_pids) == 1
        body = {"surface": "whiteboard", "operator_label": "t", "virtual_operator": "expert",
                "cycles": 50}  # fmt: skip
        r = httpx.post(f"{srv.base}/api/v1/demonstrations", json=body, headers=op, timeout=60)
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        os.kill(srv.proc.pid, signal.SIGSTOP)
        try:
            # The cell notices the lapsed heartbeat and latches its fault by itself.
            poll(
                lambda: _cell_mode(cell_pids[0]),
                lambda mode: mode is Mode.FAULT,
                "the cell holding the robot for the stalled server",
            )
        finally:
            os.kill(srv.proc.pid, signal.SIGCONT)
        cell = poll(
            lambda: httpx.get(f"{srv.base}/api/v1/cell", headers=viewer, timeout=60),
            lambda r: r.status_code == 200 and "server was lost" in (r.json()["tripped"] or ""),
            "the server attached again, seeing the cell's fault",
        ).json()
        assert cell["mode"] == "fault" and "no heartbeat" in cell["tripped"], cell
        assert [p for p in _children(srv.proc.pid) if b"--owned" in _cmdline(p)] == cell_pids
        run = poll(
            lambda: httpx.get(f"{srv.base}/api/v1/runs/{run_id}", headers=op, timeout=60).json(),
            lambda run: run["status"] != "recording",
            "the run ended",
        )
        assert run["status"] == "faulted", run
        r = httpx.post(f"{srv.base}/api/v1/safety/reset", headers=op, timeout=60)
        assert r.status_code == 200, r.text
        assert (
            httpx.get(f"{srv.base}/api/v1/cell", headers=viewer, timeout=60).json()["mode"]
            == "idle"
        )
        r = httpx.post(f"{srv.base}/api/v1/demonstrations", json=body, headers=op, timeout=60)
        assert r.status_code == 201, r.text
