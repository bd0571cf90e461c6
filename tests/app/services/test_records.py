"""Nothing recorded is lost: every safety event stored, chunks numbered once, training only on
completed runs, interrupted runs with their facts, and a loop whose ticks fail reported stale."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session

from app.db import make_engine, upgrade
from app.main import create_app
from app.services import seed_surfaces
from app.services.auth import create_key
from app.settings import Settings
from app.tables import Role, Run, RunStatus, SampleChunk
from controller.record import COL
from tests.app.databases import BOTH_DATABASES
from tests.app.waits import wait_events, wait_mode


@BOTH_DATABASES
def test_every_safety_event_is_stored_three_protective_stops_and_a_force_limit(server) -> None:
    client, keys, _ = server
    op, viewer = keys["operator"], keys["viewer"]
    for i in range(3):
        assert client.post("/api/v1/safety/protective-stop", headers=viewer).status_code == 200
        wait_mode(client, op, "fault", timeout_s=60)
        assert client.post("/api/v1/safety/reset", headers=op).status_code == 200
        wait_mode(client, op, "idle", timeout_s=60)
        # Each stored before the next is raised: one recorder step per event, not one for all.
        assert len(wait_events(client, op, i + 1, timeout_s=60)) == i + 1
    # A person yanks the handle during a demonstration: the force limit trips.
    body = {"surface": "whiteboard", "operator_label": "tester"}
    run = client.post("/api/v1/demonstrations", json=body, headers=op).json()
    r = client.post(
        "/api/v1/sim/human-force", json={"force": [0, 0, -150], "duration_s": 1.0}, headers=op
    )
    assert r.status_code == 200
    wait_mode(client, op, "fault", timeout_s=60)
    events = wait_events(client, op, 4, timeout_s=60)
    reasons = [e["reason"] for e in reversed(events)]  # oldest first
    assert reasons == ["protective_stop", "protective_stop", "protective_stop", "force_limit"], (
        events
    )
    limit = next(e for e in events if e["reason"] == "force_limit")
    assert limit["run_id"] == run["id"] and "over 80 N" in limit["detail"]
    deadline = time.monotonic() + 60
    while client.get(f"/api/v1/runs/{run['id']}", headers=op).json()["status"] == "recording":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert client.get(f"/api/v1/runs/{run['id']}", headers=op).json()["status"] == "faulted"


@BOTH_DATABASES
def test_the_database_refuses_a_second_chunk_with_the_same_number(server) -> None:
    client, keys, settings = server
    engine = make_engine(settings.db_url())
    try:
        with Session(engine) as s:
            run = Run(kind="demonstration", surface_id=1, status="completed", sample_rate_hz=500)
            s.add(run)
            s.commit()
            s.refresh(run)
            chunk = {"t0_s": 0.0, "t1_s": 0.1, "n_rows": 1, "n_cols": 1, "data": b"\0" * 8}
            s.add(SampleChunk(run_id=run.id, seq=0, **chunk))
            s.commit()
            s.add(SampleChunk(run_id=run.id, seq=0, **chunk))
            with pytest.raises(IntegrityError):
                s.commit()
            s.rollback()
            s.add(SampleChunk(run_id=run.id, seq=1, **chunk))
            s.commit()  # the next number is fine
    finally:
        engine.dispose()


def _run_row(settings: Settings, status: RunStatus, **kw) -> int:
    engine = make_engine(settings.db_url())
    kw.setdefault("n_samples", 5000)  # 10 s at 500 Hz
    with Session(engine) as s:
        run = Run(kind="demonstration", surface_id=1, status=status.value, sample_rate_hz=500, **kw)
        s.add(run)
        s.commit()
        s.refresh(run)
        run_id = int(run.id or 0)
    engine.dispose()
    return run_id


def test_training_takes_completed_runs_only_and_says_which_and_why(server) -> None:
    client, keys, settings = server
    eng = keys["engineer"]
    done = [_run_row(settings, RunStatus.COMPLETED) for _ in range(2)]
    interrupted = _run_row(settings, RunStatus.INTERRUPTED)
    faulted = _run_row(settings, RunStatus.FAULTED)
    stopped = _run_row(settings, RunStatus.STOPPED)
    r = client.post("/api/v1/training-runs", json={"run_ids": [interrupted, faulted]}, headers=eng)
    assert r.status_code == 409
    detail = r.json()["detail"]
    assert f"run [{interrupted}] interrupted" in detail and f"run [{faulted}] faulted" in detail
    r = client.post("/api/v1/training-runs", json={"run_ids": [*done, faulted]}, headers=eng)
    assert r.status_code == 409 and str(faulted) in r.json()["detail"]
    assert client.get("/api/v1/training-runs", headers=eng).json() == []  # nothing started
    # A stopped run, named: allowed. By surface, only completed runs are taken.
    r = client.post("/api/v1/training-runs", json={"run_ids": [done[0], stopped]}, headers=eng)
    assert r.status_code == 202, r.text
    assert r.json()["run_ids"] == [done[0], stopped]
    # A demonstration ended at its start (8 samples): refused by name, left out by surface.
    short = _run_row(settings, RunStatus.COMPLETED, n_samples=8)
    r = client.post("/api/v1/training-runs", json={"run_ids": [*done, short]}, headers=eng)
    assert r.status_code == 409 and f"run [{short}] shorter than 2 s" in r.json()["detail"]
    r = client.post("/api/v1/training-runs", json={"surfaces": ["whiteboard"]}, headers=eng)
    assert r.status_code == 202 and r.json()["run_ids"] == done
    client.post(f"/api/v1/training-runs/{r.json()['id']}/cancel", headers=eng)


def test_an_interrupted_run_ends_at_its_last_sample_with_its_statistics(tmp_path: Path) -> None:
    from app.assembly import assemble
    from app.usecases.headless import run_demonstration

    rows, meta = run_demonstration(assemble("whiteboard", seed=1), "expert", 2, seed=1)
    settings = Settings(data_dir=tmp_path, pacing="headless", viewer=False)
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    seed_surfaces(engine)
    started = datetime(2026, 12, 1, 8, 0, 0, tzinfo=UTC)
    with Session(engine) as s:
        run = Run(
            kind="demonstration",
            surface_id=1,
            status=RunStatus.RECORDING.value,
            sample_rate_hz=500,
            started_at=started,
            meta=meta,
        )
        s.add(run)
        s.commit()
        s.refresh(run)
        run_id = run.id
        for seq, part in enumerate(np.array_split(rows, 7)):
            s.add(
                SampleChunk(
                    run_id=run_id,
                    seq=seq,
                    t0_s=float(part[0, 0]),
                    t1_s=float(part[-1, 0]),
                    n_rows=len(part),
                    n_cols=part.shape[1],
                    data=np.ascontiguousarray(part, dtype="<f8").tobytes(),
                )
            )
        s.commit()
    key = {"X-API-Key": create_key(engine, Role.VIEWER)}
    engine.dispose()
    with TestClient(create_app(settings)) as client:
        got = client.get(f"/api/v1/runs/{run_id}", headers=key).json()
    span = float(rows[-1, COL["t_s"]] - rows[0, COL["t_s"]])
    assert got["status"] == "interrupted"
    ended = datetime.fromisoformat(got["ended_at"]).replace(tzinfo=UTC)
    assert abs((ended - started) - timedelta(seconds=span)) < timedelta(milliseconds=1)
    assert got["n_samples"] == len(rows)
    assert got["meta"]["duration_s"] == pytest.approx(span)
    assert len(got["cycle_stats"]["max_fh_n"]) == 2


def test_health_answers_503_when_the_loop_cannot_read_the_cell(flaky_cell) -> None:
    from tests.fakes import FailReads

    client, keys, _ = flaky_cell
    svc = client.app.state.service  # type: ignore[attr-defined]
    assert client.get("/api/v1/health").status_code == 200
    svc.submit(FailReads("sensor cable pulled")).wait(60)
    # Paced headless, an idle loop reads nothing; asking for a tare makes it read the cell.
    client.post("/api/v1/sensors/tare", headers=keys["operator"])
    deadline = time.monotonic() + 60
    r = client.get("/api/v1/health")
    while r.status_code != 503 and time.monotonic() < deadline:
        time.sleep(0.05)
        r = client.get("/api/v1/health")
    h = r.json()
    assert r.status_code == 503 and h["status"] == "stale", h
    assert h["loop"]["mode"] == "fault" and "sensor cable pulled" in h["loop"]["last_failure"]
    assert h["loop"]["running"] and h["loop"]["failed_ticks"] > 0
    # The cell's state and the e-stop still answer.
    cell = client.get("/api/v1/cell", headers=keys["viewer"]).json()
    assert cell["mode"] == "fault" and "sensor cable pulled" in cell["tripped"]
    assert client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]).status_code == 200
    events = wait_events(client, keys["viewer"], 2, timeout_s=60)
    assert [e["reason"] for e in events][-1] == "control_error"
    svc.submit(FailReads(None)).wait(60)
    assert client.post("/api/v1/safety/reset", headers=keys["operator"]).status_code == 200
    deadline = time.monotonic() + 60
    while client.get("/api/v1/health").status_code != 200:
        assert time.monotonic() < deadline
        time.sleep(0.05)
