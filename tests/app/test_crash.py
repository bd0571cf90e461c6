"""Crash durability, with the server as a real process killed by SIGKILL (no shutdown of any kind)
and restarted on the same database: a real SQLite file, and PostgreSQL on 127.0.0.1:5432 (a fresh
database per test; skipped with the reason where it is absent).

- A demonstration recorded live keeps every sample the recorder had stored when the kill came (at
  least those the run reported stored just before it); the cell process outlives its server and
  holds the robot, and the restarted server attaches to it, stores the rows the old one never
  wrote, and marks the run interrupted; the database is intact.
- A training run killed with its server fails at the restart, saying why; its process did not
  outlive the server; a new training on the same runs completes.

The figures (rows kept, rows reported stored, the chunks) are printed; what is asserted counts
rows."""

from __future__ import annotations

import asyncio
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, col, select

from app.db import make_engine, upgrade
from app.jobs.training import SERVER_STOPPED
from app.services import load_rows, mark_interrupted, seed_surfaces
from app.tables import Run, RunStatus, SampleChunk, Surface, TrainingRun
from controller.modes import Mode
from controller.record import COL, N_COLUMNS
from models.geometry import CENTER_KEY, DIRECTION_KEY, RADIUS_KEY
from tests.app.conftest import _postgres_url
from tests.app.server_proc import ServerProcess, server_process

CONTROL_HZ = 500.0
CHUNK_S = 0.25  # the recorder's chunk length (Settings.chunk_s)
CHUNK_ROWS = int(CHUNK_S * CONTROL_HZ)
RECORD_TICKS = 2000  # how long the demonstration records before the kill (4 s of cell time)
HANG_S = 60.0  # a wait longer than this is a hang


@pytest.fixture(params=["sqlite", "postgresql"])
def database(
    request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> str:
    """Which database the server processes of this test use: the SQLite file in tmp_path, or a
    fresh PostgreSQL database (through POLISHCELL_DATABASE_URL, which the server processes
    inherit)."""
    if request.param == "postgresql":
        name = f"polishcell_crash_{abs(hash(request.node.nodeid)) % 10**8}_{os.getpid()}"
        monkeypatch.setenv("POLISHCELL_DATABASE_URL", _postgres_url(name))
    else:
        monkeypatch.delenv("POLISHCELL_DATABASE_URL", raising=False)
    return str(request.param)


def _kill(srv: ServerProcess) -> None:
    srv.proc.kill()  # SIGKILL: no lifespan shutdown, no recorder close, nothing flushed
    srv.proc.wait(HANG_S)


# --- a demonstration ------------------------------------------------------------------------


async def _record_then_kill(srv: ServerProcess) -> tuple[int, int]:
    """Start a live demonstration with a telemetry socket open, let it record RECORD_TICKS ticks
    and the recorder store at least as many, then SIGKILL the server while it still records. The
    run's id and the samples it said were stored just before the kill."""
    import websockets

    from app.services.telemetry import unpack_frame

    op = srv.keys["operator"]
    async with httpx.AsyncClient(base_url=srv.base, headers=op, timeout=HANG_S) as client:
        ticket = (await client.post("/api/v1/ws-ticket")).json()["ticket"]
        url = srv.base.replace("http", "ws") + f"/ws/telemetry?ticket={ticket}"
        async with websockets.connect(url, max_size=2**24) as ws:
            r = await client.post(
                "/api/v1/demonstrations",
                json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 5},
            )
            assert r.status_code == 201, r.text
            run_id = int(r.json()["id"])
            demo_ticks = 0
            deadline = time.monotonic() + HANG_S
            while demo_ticks < RECORD_TICKS:
                assert time.monotonic() < deadline, "the demonstration did not record"
                _, rows = unpack_frame(await asyncio.wait_for(ws.recv(), HANG_S))  # type: ignore[arg-type]
                if len(rows):
                    demo_ticks += int((rows[:, COL["mode"]] == float(Mode.DEMONSTRATION)).sum())
            # The recorder stores as the run goes: what was seen live is stored while it records.
            deadline = time.monotonic() + HANG_S
            while True:
                run = (await client.get(f"/api/v1/runs/{run_id}")).json()
                assert run["status"] == RunStatus.RECORDING.value, run
                stored = int(run["n_samples"])
                if stored >= RECORD_TICKS:
                    break
                assert time.monotonic() < deadline, f"{stored} samples stored, not {RECORD_TICKS}"
                await asyncio.sleep(0.05)
            _kill(srv)
    return run_id, stored


def _check_intact(db_url: str, run_id: int) -> tuple[list[SampleChunk], np.ndarray]:
    """The database after the kill: every chunk readable and numbered 0..n-1 once, the rows
    consecutive ticks; a second (run_id, seq) refused. The run's chunks and rows."""
    if db_url.startswith("sqlite:///"):
        with sqlite3.connect(db_url.removeprefix("sqlite:///")) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
    engine = make_engine(db_url)
    try:
        with Session(engine) as s:
            chunks = list(
                s.exec(
                    select(SampleChunk)
                    .where(SampleChunk.run_id == run_id)
                    .order_by(col(SampleChunk.seq))
                ).all()
            )
            assert [c.seq for c in chunks] == list(range(len(chunks))), "a chunk is missing"
            for c in chunks:
                assert c.n_cols == N_COLUMNS and len(c.data) == c.n_rows * c.n_cols * 8
            rows = load_rows(s, run_id)
            np.testing.assert_allclose(np.diff(rows[:, COL["t_s"]]), 1 / CONTROL_HZ, atol=1e-9)
            s.expunge_all()
        # The unique constraint holds: the chunk number 0 again is refused.
        with Session(engine) as s:
            first = chunks[0]
            s.add(
                SampleChunk(
                    run_id=run_id,
                    seq=0,
                    t0_s=first.t0_s,
                    t1_s=first.t1_s,
                    n_rows=first.n_rows,
                    n_cols=first.n_cols,
                    data=first.data,
                )
            )
            with pytest.raises(IntegrityError):
                s.commit()
        return chunks, rows
    finally:
        engine.dispose()


def test_a_killed_server_keeps_the_demonstration_up_to_its_last_chunk(
    database: str, tmp_path: Path
) -> None:
    with server_process(tmp_path) as srv:
        run_id, stored = asyncio.run(_record_then_kill(srv))
        db_url = srv.db_url
    assert srv.proc.returncode == -9
    chunks, rows = _check_intact(db_url, run_id)
    t = rows[:, COL["t_s"]]
    kept = len(rows)
    # What the kill can take is only what was not stored yet (the chunk being written, the ticks
    # since it was read): every sample the run said was stored is still there.
    assert kept >= stored >= RECORD_TICKS, (kept, stored)
    # How many rows were in flight depends on where the recorder's wall-clock cadence stood at
    # the kill: printed, not asserted.
    largest = max(c.n_rows for c in chunks)
    print(
        f"\n{database}: kept {kept} rows, {stored} reported stored before the kill; "
        f"{len(chunks)} chunks, median {int(np.median([c.n_rows for c in chunks]))} rows "
        f"({CHUNK_ROWS} at the recorder's pace), largest {largest}"
    )

    with server_process(tmp_path) as srv2:
        run = httpx.get(
            f"{srv2.base}/api/v1/runs/{run_id}", headers=srv2.keys["viewer"], timeout=HANG_S
        ).json()
        assert run["status"] == RunStatus.INTERRUPTED.value, run
        # The cell outlived its server and kept its ring: the new server attached to it and
        # stored the rows the old one never wrote, up to the tick where the cell held the robot.
        recovered = run["meta"]["recovered_rows"]
        assert recovered > 0 and run["n_samples"] == kept + recovered, (run["meta"], kept)
        chunks2, rows2 = _check_intact(db_url, run_id)
        np.testing.assert_array_equal(rows2[:kept], rows)  # what was stored stays as it was
        assert rows2[-1, COL["mode"]] == float(Mode.FAULT)
        assert run["ended_at"] is not None and run["meta"]["duration_s"] == pytest.approx(
            rows2[-1, COL["t_s"]] - t[0]
        )
        # The cell latched the lost server; once reset, a new demonstration starts.
        r = httpx.post(
            f"{srv2.base}/api/v1/safety/reset", headers=srv2.keys["operator"], timeout=HANG_S
        )
        assert r.status_code == 200, r.text
        r = httpx.post(
            f"{srv2.base}/api/v1/demonstrations",
            json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1},
            headers=srv2.keys["operator"],
            timeout=HANG_S,
        )
        assert r.status_code == 201, r.text
    _check_intact(db_url, run_id)  # and still intact after the restart and a clean stop


# --- a training run -------------------------------------------------------------------------


def _children_of(pid: int) -> list[int]:
    """The job processes (multiprocessing spawn children) whose parent is `pid`."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid and b"spawn_main" in cmdline:
            found.append(int(entry))
    return found


def _gone(pid: int) -> bool:
    """The process has ended (no longer exists, or is a zombie nobody has reaped yet)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state in ("Z", "X")


def _wait_gone(pid: int) -> None:
    deadline = time.monotonic() + HANG_S
    while not _gone(pid):
        assert time.monotonic() < deadline, f"the training process {pid} outlived its server"
        time.sleep(0.1)


def _demonstrations(srv: ServerProcess, n: int) -> list[int]:
    ids = []
    for seed in range(1, n + 1):
        r = httpx.post(
            f"{srv.base}/api/v1/demonstrations",
            json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1, "seed": seed},
            headers=srv.keys["operator"],
            timeout=HANG_S,
        )
        assert r.status_code == 201, r.text
        run = _wait_run(srv, int(r.json()["id"]))
        assert run["status"] == "completed", run
        ids.append(run["id"])
    return ids


def _wait_run(srv: ServerProcess, run_id: int) -> dict[str, Any]:
    deadline = time.monotonic() + HANG_S * 3
    while time.monotonic() < deadline:
        run = httpx.get(
            f"{srv.base}/api/v1/runs/{run_id}", headers=srv.keys["viewer"], timeout=HANG_S
        ).json()
        if run["status"] != "recording":
            return dict(run)
        time.sleep(0.1)
    raise AssertionError(f"run {run_id} still recording")


def _train(srv: ServerProcess, run_ids: list[int], epochs: int) -> int:
    r = httpx.post(
        f"{srv.base}/api/v1/training-runs",
        json={"run_ids": run_ids, "epochs": epochs},
        headers=srv.keys["engineer"],
        timeout=HANG_S,
    )
    assert r.status_code == 202, r.text
    return int(r.json()["id"])


def _wait_training(srv: ServerProcess, tr_id: int, until: Any) -> dict[str, Any]:
    deadline = time.monotonic() + HANG_S * 3
    tr: dict[str, Any] = {}
    while time.monotonic() < deadline:
        tr = httpx.get(
            f"{srv.base}/api/v1/training-runs/{tr_id}", headers=srv.keys["viewer"], timeout=HANG_S
        ).json()
        if until(tr):
            return tr
        time.sleep(0.2)
    raise AssertionError(f"training run {tr_id}: {tr}")


def _training_row(db_url: str, tr_id: int) -> TrainingRun:
    engine = make_engine(db_url)
    try:
        with Session(engine) as s:
            tr = s.get(TrainingRun, tr_id)
            assert tr is not None
            s.expunge(tr)
            return tr
    finally:
        engine.dispose()


def _training_underway(tr: dict[str, Any]) -> bool:
    return tr["status"] == "running" and int(tr["progress"].get("epoch") or 0) > 0


def test_a_training_run_dies_with_its_server_and_fails_at_the_restart(
    database: str, tmp_path: Path
) -> None:
    # Headless pacing: the demonstrations take seconds, not their minute of wall time.
    with server_process(tmp_path, pacing="headless") as srv:
        run_ids = _demonstrations(srv, 2)
        tr_id = _train(srv, run_ids, epochs=5000)  # far longer than the test waits
        _wait_training(srv, tr_id, _training_underway)
        children = _children_of(srv.proc.pid)
        assert len(children) == 1, children
        _kill(srv)
        _wait_gone(children[0])
        db_url = srv.db_url
    # Nothing ran to finish the row: the killed server left it running.
    assert _training_row(db_url, tr_id).status == "running"

    with server_process(tmp_path, pacing="headless") as srv2:
        tr = _wait_training(srv2, tr_id, lambda tr: True)
        assert tr["status"] == "failed" and SERVER_STOPPED in tr["error"], tr
        assert tr["ended_at"] is not None and tr["model_id"] is None
        # A new training on the same runs starts and completes.
        again = _wait_training(
            srv2,
            _train(srv2, run_ids, epochs=5),
            lambda tr: tr["status"] not in ("queued", "running"),
        )
        assert again["status"] == "completed" and again["model_id"] is not None, again
        # A training the server is stopped during (SIGTERM) fails as the server stops.
        tr_id3 = _train(srv2, run_ids, epochs=5000)
        _wait_training(srv2, tr_id3, _training_underway)
        children = _children_of(srv2.proc.pid)
        assert len(children) == 1, children
        srv2.terminate(timeout_s=HANG_S * 2)  # how long it took is no concern of this test
        # uvicorn re-raises SIGTERM once its shutdown is complete
        assert "Application shutdown complete" in srv2.log.read_text()
        _wait_gone(children[0])
    stopped = _training_row(db_url, tr_id3)
    assert stopped.status == "failed" and stopped.error == SERVER_STOPPED, stopped


# --- the restart's bookkeeping --------------------------------------------------------------


def test_a_run_whose_facts_cannot_be_computed_is_still_marked_interrupted(tmp_path: Path) -> None:
    """One run with nonsense metadata must not keep the server from starting."""
    url = f"sqlite:///{tmp_path / 'crash.db'}"
    upgrade(url)
    engine = make_engine(url)
    try:
        seed_surfaces(engine)
        rows = np.zeros((10, N_COLUMNS))
        rows[:, COL["t_s"]] = np.arange(10) / CONTROL_HZ
        with Session(engine) as s:
            surface = s.exec(select(Surface)).first()
            assert surface is not None
            ids = []
            for meta in ({CENTER_KEY: "nonsense", RADIUS_KEY: 0.1, DIRECTION_KEY: 1}, {}):
                run = Run(
                    kind="demonstration",
                    surface_id=int(surface.id or 0),
                    status=RunStatus.RECORDING.value,
                    sample_rate_hz=CONTROL_HZ,
                    n_samples=10,
                    meta=meta,
                )
                s.add(run)
                s.flush()
                s.add(
                    SampleChunk(
                        run_id=int(run.id or 0),
                        seq=0,
                        t0_s=0.0,
                        t1_s=float(rows[-1, 0]),
                        n_rows=10,
                        n_cols=N_COLUMNS,
                        data=rows.astype("<f8").tobytes(),
                    )
                )
                ids.append(int(run.id or 0))
            s.commit()
        assert mark_interrupted(engine) == 2
        with Session(engine) as s:
            bad, good = (s.get(Run, i) for i in ids)
            assert bad is not None and good is not None
            assert bad.status == good.status == RunStatus.INTERRUPTED.value
            assert bad.n_samples == good.n_samples == 10
            assert CENTER_KEY in bad.meta["finish_error"], bad.meta
            assert "finish_error" not in good.meta and good.meta["duration_s"] == pytest.approx(
                9 / CONTROL_HZ
            )
    finally:
        engine.dispose()
