"""The engineer's workspace API, on a real SQLite file through the app (and PostgreSQL where the
test says so): runs paged and filtered, decimated samples, the contact path, exports, ink before
and after a run, training results, models and their activation history, events, and migration
0006 on a database that already holds data."""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import msgpack
import numpy as np
import pyarrow as pa
import pyarrow.csv as pv
import pyarrow.parquet as pq
import pytest
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import text
from sqlmodel import Session, col, select

from app.db import alembic_config, make_engine, upgrade
from app.main import create_app
from app.services.auth import create_key
from app.settings import Settings
from app.tables import (
    ModelActivation,
    ModelRow,
    Role,
    Run,
    RunInk,
    SafetyEventRow,
    SampleChunk,
)
from controller.modes import Mode, Phase
from controller.record import COL, COLUMNS, N_COLUMNS
from tests.app.conftest import _postgres_url
from tests.app.databases import BOTH_DATABASES
from tests.app.waits import wait_status

Client = tuple[TestClient, dict[str, dict[str, str]], Settings]


@pytest.fixture
def sqlite_server(tmp_path: Path) -> Iterator[Client]:
    """The server on the simulated cell (headless) with a real SQLite file, a key per role."""
    settings = Settings(data_dir=tmp_path, pacing="headless", viewer=False)
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    keys = {
        r.name.lower(): {"X-API-Key": create_key(engine, r, f"{r.name.lower()}-key")} for r in Role
    }
    engine.dispose()
    with TestClient(create_app(settings)) as client:
        yield client, keys, settings


def _session(settings: Settings) -> Iterator[Session]:
    engine = make_engine(settings.db_url())
    try:
        with Session(engine) as s:
            yield s
    finally:
        engine.dispose()


def _url(backend: str, tmp_path: Path, name: str) -> str:
    if backend == "postgresql":
        return _postgres_url(name)
    return f"sqlite:///{tmp_path / 'polishcell.db'}"


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_migration_0006_applies_on_a_database_with_data(backend: str, tmp_path: Path) -> None:
    # The process id in the name: two test runs on one PostgreSQL never drop each other's.
    url = _url(backend, tmp_path, f"polishcell_test_migration_0006_{os.getpid()}")
    command.upgrade(alembic_config(url), "0005")
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO surface (name, label, friction_mean, friction_std,"
                    " friction_scale_m, friction_seed, contact_stiffness_n_per_m,"
                    " ink_removal_per_pa, created_at) VALUES"
                    " ('oak', '', 0.5, 0.0, 0.03, 0, 20000, 1e-9, '2026-12-01 08:00:00')"
                )
            )
            conn.execute(
                text(
                    "INSERT INTO run (kind, surface_id, operator_label, status, started_at,"
                    " sample_rate_hz, n_samples, meta, cycle_stats) VALUES ('demonstration',"
                    " 1, 'ann', 'completed', '2026-12-01 09:00:00', 500, 0, '{}', '{}')"
                )
            )
            conn.execute(
                text(
                    "INSERT INTO training_run (status, features, settings, run_ids, progress,"
                    " cv, error, created_at) VALUES ('completed', 'nocopy', '{}', '[1]', '{}',"
                    " '{}', '', '2026-12-01 10:00:00')"
                )
            )
        upgrade(url)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT operator_label FROM run")).one()[0] == "ann"
            assert conn.execute(text("SELECT predictions FROM training_run")).one()[0] is None
        # The new tables take rows, reserved-word columns included.
        with Session(engine) as s:
            s.add(RunInk(run_id=1, when="before", t_s=1.0, resolution_m=1e-3, n_cells=0, data=b""))
            s.add(ModelActivation(surface_id=1, action="deactivate", by="ann (engineer)"))
            s.commit()
        with engine.connect() as conn:
            act = conn.execute(text('SELECT "by", action FROM model_activation')).one()
            assert tuple(act) == ("ann (engineer)", "deactivate")
        # Down and up again: the migration is reversible.
        command.downgrade(alembic_config(url), "0005")
        upgrade(url)
    finally:
        engine.dispose()


# --- 1. the runs table, paged by the server ------------------------------------------------------
T0 = datetime(2026, 12, 1, 8, 0, tzinfo=UTC)
KINDS = ("demonstration", "autonomous")
STATUSES = ("completed", "stopped", "faulted", "interrupted")
OPERATORS = ("ann", "bob", "", "cy")


def _insert_runs(settings: Settings, n: int) -> list[dict]:
    """n runs straight into the database, one a minute from T0; what each is, for the checks."""
    facts = []
    for i in range(n):
        facts.append(
            {
                "kind": KINDS[i % 2],
                "surface_id": 1 + (i // 2) % 2,  # whiteboard, chipboard (seeded in that order)
                "operator_label": OPERATORS[i % 4],
                "status": STATUSES[i % 3],
                "started_at": T0 + timedelta(minutes=i),
            }
        )
    for s in _session(settings):
        s.add_all([Run(sample_rate_hz=500.0, **f) for f in facts])
        s.commit()
        ids = [int(i or 0) for i in s.exec(select(Run.id).order_by(col(Run.id))).all()]
    for f, run_id in zip(facts, ids, strict=True):
        f["id"] = run_id
    return facts


def _page(client: TestClient, key: dict[str, str], **params: object) -> tuple[list[int], int]:
    r = client.get("/api/v1/runs", params=params, headers=key)
    assert r.status_code == 200, r.text
    return [run["id"] for run in r.json()], int(r.headers["X-Total-Count"])


@BOTH_DATABASES
def test_runs_are_paged_and_filtered_by_the_server_with_the_total(server) -> None:
    client, keys, settings = server
    viewer = keys["viewer"]
    facts = _insert_runs(settings, 1000)
    ids = [f["id"] for f in facts]
    assert _page(client, viewer) == (ids, 1000)  # the default page holds them all
    assert _page(client, viewer, limit=50, offset=100) == (ids[100:150], 1000)
    assert _page(client, viewer, limit=10, order="desc") == (ids[::-1][:10], 1000)
    assert _page(client, viewer, offset=995, limit=20) == (ids[995:], 1000)
    assert _page(client, viewer, offset=5000) == ([], 1000)
    # Filters combine, the total counts them before paging.
    since, until = T0 + timedelta(minutes=100), T0 + timedelta(minutes=700)
    want = [
        f["id"]
        for f in facts
        if f["kind"] == "autonomous"
        and f["status"] == "faulted"
        and f["surface_id"] == 2
        and since <= f["started_at"] <= until
    ]
    assert len(want) > 20
    got = _page(
        client,
        viewer,
        kind="autonomous",
        status="faulted",
        surface="chipboard",
        since=since.isoformat(),
        until=until.isoformat(),
        limit=10,
        offset=5,
        order="desc",
    )
    assert got == (want[::-1][5:15], len(want))
    # The same instant written in another zone, and naive (taken as UTC), bound the same.
    local = since.astimezone(timezone(timedelta(hours=2))).isoformat()
    naive = since.replace(tzinfo=None).isoformat()
    n_since = sum(f["started_at"] >= since for f in facts)
    assert _page(client, viewer, since=local, limit=1)[1] == n_since
    assert _page(client, viewer, since=naive, limit=1)[1] == n_since
    # Instants past the calendar's ends once in UTC are held there, not an error.
    assert _page(client, viewer, since="0001-01-01T00:00:00+05:00", limit=1)[1] == 1000
    assert _page(client, viewer, until="9999-12-31T23:00:00-05:00", limit=1)[1] == 1000
    # A bound is a date and a time of day, as the schema's date-time says: not seconds since
    # 1970, not a bare date (pydantic alone would take both), on runs and events alike.
    for route in ("/api/v1/runs", "/api/v1/events"):
        for bad in ("0.5", "1700000000", "2026-12-18", "yesterday"):
            r = client.get(route, params={"until": bad}, headers=viewer)
            assert r.status_code == 422, (route, bad, r.text)
            assert r.json()["detail"][0]["loc"] == ["query", "until"], r.text
            assert "ISO 8601 date and time" in r.json()["detail"][0]["msg"], r.text
    want_op = [f["id"] for f in facts if f["operator_label"] == "bob" and f["status"] == "stopped"]
    assert _page(client, viewer, operator="bob", status="stopped") == (want_op, len(want_op))
    # The facets: what the runs hold, blank operator labels left out.
    facets = client.get("/api/v1/runs/facets", headers=viewer).json()
    assert facets == {
        "surfaces": ["chipboard", "whiteboard"],
        "operators": ["ann", "bob", "cy"],
        "kinds": ["autonomous", "demonstration"],
        "statuses": ["completed", "faulted", "stopped"],
    }
    # Bad input: 422 naming the parameter; an unknown surface: 404 naming it.
    bad_params: list[dict[str, object]] = [
        {"status": "lost"},
        {"limit": 0},
        {"limit": 1001},
        {"offset": -1},
        {"order": "up"},
        {"since": "yesterday"},
    ]
    for bad in bad_params:
        r = client.get("/api/v1/runs", params=bad, headers=viewer)
        assert r.status_code == 422 and next(iter(bad)) in str(r.json()["detail"]), (bad, r.text)
    r = client.get("/api/v1/runs", params={"surface": "glass"}, headers=viewer)
    assert r.status_code == 404 and "glass" in r.json()["detail"]


# --- samples: synthetic runs stored as the recorder stores them -----------------------------------
def _rows(n: int, t0: float = 10.0, rate_hz: float = 500.0) -> np.ndarray:
    """n recorded ticks: smooth forces, in contact from the 100th on, ink rising."""
    rng = np.random.default_rng(3)
    rows = np.zeros((n, N_COLUMNS))
    t = t0 + np.arange(n) / rate_hz
    rows[:, COL["t_s"]] = t
    ang = 2 * np.pi * 0.2 * (t - t0)
    rows[:, COL["pos_x"]] = 0.1 * np.cos(ang)
    rows[:, COL["pos_y"]] = 0.1 * np.sin(ang)
    rows[:, COL["vel_x"]] = -0.1 * np.sin(ang)
    rows[:, COL["vel_y"]] = 0.1 * np.cos(ang)
    rows[:, COL["fh_x"]] = 2.0 + 0.1 * rng.standard_normal(n)
    rows[:, COL["fh_y"]] = 1.0
    rows[:, COL["fh_z"]] = -10.0 - np.sin(ang)
    rows[:, COL["fenv_z"]] = -8.0 - np.sin(ang)
    rows[:, COL["in_contact"]] = np.arange(n) >= 100
    rows[:, COL["ink_removed"]] = np.linspace(0.0, 0.5, n)
    rows[:, COL["rel_x"]] = np.nan  # before the first contact, as recorded
    return rows


def _store_run(settings: Settings, rows: np.ndarray, chunk: int = 125, **fields: object) -> int:
    for s in _session(settings):
        run = Run(
            kind=str(fields.pop("kind", "demonstration")),
            surface_id=1,
            status=str(fields.pop("status", "completed")),
            sample_rate_hz=500.0,
            n_samples=len(rows),
            **fields,  # type: ignore[arg-type]
        )
        s.add(run)
        s.commit()
        s.refresh(run)
        for seq, i in enumerate(range(0, len(rows), chunk)):
            part = rows[i : i + chunk]
            s.add(
                SampleChunk(
                    run_id=run.id,
                    seq=seq,
                    t0_s=float(part[0, 0]),
                    t1_s=float(part[-1, 0]),
                    n_rows=len(part),
                    n_cols=part.shape[1],
                    data=np.ascontiguousarray(part, dtype="<f8").tobytes(),
                )
            )
        s.commit()
        return int(run.id or 0)
    raise AssertionError("no session")


# --- 3. decimated samples ---------------------------------------------------------------------
def test_the_envelope_keeps_a_one_sample_spike_in_coarse_buckets(sqlite_server: Client) -> None:
    client, keys, settings = sqlite_server
    viewer = keys["viewer"]
    rows = _rows(20_000)
    spike = 12_345
    rows[spike, COL["fh_z"]] = -75.0  # one tick of a hard push: fh_n 75 N
    rows[spike + 7, COL["fh_z"]] = np.nan  # a NaN sample is skipped, not spread
    run_id = _store_run(settings, rows)
    url = f"/api/v1/runs/{run_id}/envelope"
    r = client.get(url, params={"buckets": 7, "columns": "fh_n,fh_z,speed"}, headers=viewer)
    assert r.status_code == 200, r.text
    env = r.json()
    t = rows[:, COL["t_s"]]
    assert env["run_id"] == run_id and env["columns"] == ["fh_n", "fh_z", "speed"]
    assert env["t0"] == t[0] and env["t1"] == t[-1] and env["buckets"] == 7
    assert env["rows_in_range"] == 20_000 and not env["full_rate"]
    width = (t[-1] - t[0]) / 7
    np.testing.assert_allclose(env["t"], t[0] + width * np.arange(7))
    b = int((t[spike] - t[0]) // width)
    assert env["max"]["fh_n"][b] == 75.0 and env["min"]["fh_z"][b] == -75.0
    others = [v for i, v in enumerate(env["max"]["fh_n"]) if i != b]
    assert max(others) <= 11.0  # the spike is in its bucket only
    # Against numpy, bucket by bucket.
    idx = np.minimum(((t - t[0]) / width).astype(int), 6)
    fh_n = -rows[:, COL["fh_z"]]
    for i in range(7):
        assert env["max"]["fh_n"][i] == np.nanmax(fh_n[idx == i])
        assert env["min"]["fh_n"][i] == np.nanmin(fh_n[idx == i])
    speed = np.linalg.norm(rows[:, COL["vel_x"] : COL["vel_z"] + 1], axis=1)
    assert env["max"]["speed"][0] == pytest.approx(speed[idx == 0].max())
    # A window past the run's end: only its samples, empty buckets null, NaN samples null; the
    # default columns are the stored ones.
    w0, w1 = float(t[-1] - 1.0), float(t[-1] + 1.0)
    r = client.get(url, params={"t0": w0, "t1": w1, "buckets": 400}, headers=viewer)
    env = r.json()
    assert env["columns"] == list(COLUMNS) and env["rows_in_range"] == 501
    assert not env["full_rate"] and len(env["t"]) == 400
    filled = [v is not None for v in env["max"]["fh_z"]]
    assert filled == [True] * 201 + [False] * 199  # the last sample starts bucket 200
    assert env["min"]["rel_x"] == [None] * 400  # NaN in every sample
    w0, w1 = float(t[1000]), float(t[1000] + 1.0)
    # No more samples than buckets: the samples themselves, min == max.
    r = client.get(
        url, params={"t0": w0, "t1": w1, "buckets": 600, "columns": "fh_z"}, headers=viewer
    )
    env = r.json()
    assert env["full_rate"] and env["rows_in_range"] == 501
    assert env["t"] == t[1000:1501].tolist()
    assert env["min"]["fh_z"] == env["max"]["fh_z"] == rows[1000:1501, COL["fh_z"]].tolist()


def test_the_envelope_refuses_what_it_cannot_answer_with_the_reason(
    sqlite_server: Client,
) -> None:
    client, keys, settings = sqlite_server
    viewer = keys["viewer"]
    run_id = _store_run(settings, _rows(300))
    url = f"/api/v1/runs/{run_id}/envelope"
    r = client.get(url, params={"columns": "fh_z,torque_q"}, headers=viewer)
    assert r.status_code == 422 and "torque_q" in r.json()["detail"], r.text
    r = client.get(url, params={"columns": ","}, headers=viewer)
    assert r.status_code == 422 and "no column" in r.json()["detail"]
    # A window that ends before it starts holds nothing.
    env = client.get(url, params={"t0": 10.2, "t1": 10.1}, headers=viewer).json()
    assert env["rows_in_range"] == 0 and env["t"] == [] and env["t0"] == 10.2
    for bad in ({"buckets": 0}, {"buckets": 5001}, {"t0": -1}):
        assert client.get(url, params=bad, headers=viewer).status_code == 422, bad
    r = client.get("/api/v1/runs/999/envelope", headers=viewer)
    assert r.status_code == 404 and "no run 999" in r.json()["detail"]
    # A run without samples: an empty answer, not an error.
    empty = _store_run(settings, np.zeros((0, N_COLUMNS)))
    env = client.get(f"/api/v1/runs/{empty}/envelope?columns=fh_n", headers=viewer).json()
    assert env["rows_in_range"] == 0 and env["full_rate"] and env["t"] == []
    assert env["min"] == {"fh_n": []}


# --- 4. the path for the colormap ---------------------------------------------------------------
def test_the_contact_path_keeps_each_group_s_strongest_press(sqlite_server: Client) -> None:
    client, keys, settings = sqlite_server
    viewer = keys["viewer"]
    rows = _rows(10_100)  # in contact from the 100th: 10,000 samples
    rows[5_000, COL["fenv_z"]] = -60.0  # one hard press
    rows[5_001, COL["pos_x"]] = np.nan  # a hole in the position: it still counts as a sample
    run_id = _store_run(settings, rows)
    r = client.get(f"/api/v1/runs/{run_id}/path", params={"buckets": 100}, headers=viewer)
    assert r.status_code == 200, r.text
    path = r.json()
    assert path["run_id"] == run_id and path["n_contact"] == 10_000
    assert len(path["x_m"]) == len(path["y_m"]) == len(path["fenv_n"]) == 100
    contact = rows[100:]
    fn = -contact[:, COL["fenv_z"]]
    # Groups of 100 consecutive samples: each one's strongest press, with its position.
    for g in range(100):
        i = 100 * g + int(np.argmax(fn[100 * g : 100 * (g + 1)]))
        assert path["fenv_n"][g] == fn[i]
        assert path["x_m"][g] == contact[i, COL["pos_x"]]
        assert path["y_m"][g] == contact[i, COL["pos_y"]]
    assert max(path["fenv_n"]) == 60.0
    # The default: 6,000 groups; a position that is NaN is null.
    full = client.get(f"/api/v1/runs/{run_id}/path", headers=viewer).json()
    assert full["n_contact"] == 10_000 and len(full["fenv_n"]) == 6000
    assert max(full["fenv_n"]) == 60.0
    # No more samples in contact than buckets: all of them, in order.
    every = client.get(f"/api/v1/runs/{run_id}/path?buckets=20000", headers=viewer).json()
    assert every["fenv_n"] == fn.tolist() and every["y_m"] == contact[:, COL["pos_y"]].tolist()
    assert every["x_m"][4901] is None
    assert client.get(f"/api/v1/runs/{run_id}/path?buckets=0", headers=viewer).status_code == 422
    assert client.get("/api/v1/runs/999/path", headers=viewer).status_code == 404


# --- 5. the samples export ----------------------------------------------------------------------
def _as_stored(table: pa.Table, names: list[str]) -> np.ndarray:
    """A read-back table as record rows: mode and phase names to their numbers, booleans to 0/1,
    nulls to NaN."""
    out = np.empty((table.num_rows, len(names)))
    for j, name in enumerate(names):
        values = table.column(name).to_pylist()
        if name == "mode":
            values = [Mode[v.upper()].value for v in values]
        elif name == "phase":
            values = [Phase[v.upper()].value for v in values]
        out[:, j] = [np.nan if v is None else float(v) for v in values]
    return out


def test_csv_and_parquet_exports_read_back_equal_to_the_stored_rows(
    sqlite_server: Client,
) -> None:
    client, keys, settings = sqlite_server
    viewer = keys["viewer"]
    rows = _rows(1_000)
    rows[:, COL["mode"]] = Mode.DEMONSTRATION.value
    rows[500:, COL["phase"]] = Phase.POLISH.value
    run_id = _store_run(settings, rows, meta={"surface": "whiteboard", "seed": 4})
    url = f"/api/v1/runs/{run_id}/samples"
    for fmt in ("csv", "parquet"):
        r = client.get(url, params={"format": fmt}, headers=viewer)
        assert r.status_code == 200, r.text
        assert r.headers["content-disposition"] == f'attachment; filename="run-{run_id}.{fmt}"'
        data = io.BytesIO(r.content)
        table = pv.read_csv(data) if fmt == "csv" else pq.read_table(data)
        assert table.column_names == list(COLUMNS)
        got = _as_stored(table, list(COLUMNS))
        np.testing.assert_array_equal(got, rows)  # NaN where NaN, every float exactly
        if fmt == "parquet":
            meta = json.loads(table.schema.metadata[b"polishcell"])
            assert meta["seed"] == 4 and meta["columns"] == list(COLUMNS)
    # Some columns, in the order asked, in every format.
    names = ["t_s", "fh_z", "mode", "in_contact"]
    picked = rows[:, [COL[n] for n in names]]
    r = client.get(url, params={"format": "parquet", "columns": ",".join(names)}, headers=viewer)
    table = pq.read_table(io.BytesIO(r.content))
    assert table.column_names == names
    np.testing.assert_array_equal(_as_stored(table, names), picked)
    r = client.get(url, params={"format": "csv", "columns": "fh_z,t_s"}, headers=viewer)
    assert r.text.splitlines()[0] == "fh_z,t_s"
    body = client.get(url, params={"columns": ",".join(names), "every": 10}, headers=viewer).json()
    assert body["columns"] == names
    np.testing.assert_array_equal(np.array(body["rows"], dtype=float), picked[::10])
    # Only stored columns: a derived one is named as such.
    r = client.get(url, params={"columns": "t_s,fenv_n"}, headers=viewer)
    assert r.status_code == 422 and "fenv_n: derived, not stored" in r.json()["detail"], r.text


# --- 6. ink before and after a run --------------------------------------------------------------
def _wait_ink(client: TestClient, key: dict[str, str], run_id: int, when: str) -> dict:
    deadline = time.monotonic() + 60
    while True:
        r = client.get(f"/api/v1/runs/{run_id}/ink", params={"when": when}, headers=key)
        if r.status_code == 200:
            return r.json()
        assert r.status_code == 404 and time.monotonic() < deadline, r.text
        time.sleep(0.02)


def test_a_run_keeps_the_ink_map_it_started_and_ended_on(sqlite_server: Client) -> None:
    client, keys, settings = sqlite_server
    viewer, op = keys["viewer"], keys["operator"]
    # A freshly marked part, then a demonstration of one cycle on it.
    r = client.post("/api/v1/sim/workpiece", json={"surface": "whiteboard"}, headers=op)
    assert r.status_code == 200, r.text
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1, "seed": 2}
    r = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    r = client.get(f"/api/v1/runs/{run_id}/ink", params={"when": "after"}, headers=viewer)
    if r.status_code == 404:  # while it records (a quick run may have ended already)
        assert "still recording" in r.json()["detail"], r.text
    before = _wait_ink(client, viewer, run_id, "before")
    run = wait_status(client, run_id, op)
    assert run["status"] == "completed", run
    after = _wait_ink(client, viewer, run_id, "after")
    now = client.get("/api/v1/cell/ink", headers=viewer).json()
    # The same shape as GET /cell/ink, the same cells.
    assert set(before) == set(after) == set(now)
    assert before["x_m"] == after["x_m"] == now["x_m"] and before["y_m"] == now["y_m"]
    assert before["resolution_m"] == 0.001 and len(before["left"]) > 1000
    assert set(before["left"]) == {1.0}  # the fresh part, before any pass
    assert before["t_s"] <= after["t_s"] <= now["t_s"]
    left = np.array(after["left"])
    # The polished ring: much less ink, by what the run says it removed (the map weighs each
    # cell alike, the run by the ink's thickness, ±15 %).
    assert 1.0 - left.mean() == pytest.approx(run["meta"]["ink_removed"], abs=0.05)
    assert left.sum() < 0.8 * len(left)
    if now["t_s"] == after["t_s"]:  # the loop has not ticked since: the same map exactly
        assert now["left"] == after["left"]
    # The run's cycle statistics carry what each cycle removed and its mean speed.
    stats = run["cycle_stats"]
    assert len(stats["ink_removed"]) == len(stats["mean_speed"]) == len(stats["max_fh_n"]) == 1
    assert 0.0 < stats["ink_removed"][0] <= run["meta"]["ink_removed"] + 1e-9
    assert 0.02 < stats["mean_speed"][0] <= stats["max_speed"][0]
    # A run recorded before ink maps were kept: 404 that says so; a bad `when`: 422.
    old = _store_run(settings, _rows(10))
    r = client.get(f"/api/v1/runs/{old}/ink", params={"when": "before"}, headers=viewer)
    assert r.status_code == 404 and "recorded before ink maps were kept" in r.json()["detail"]
    r = client.get(f"/api/v1/runs/{run_id}/ink", params={"when": "during"}, headers=viewer)
    assert r.status_code == 422
    assert client.get("/api/v1/runs/999/ink?when=after", headers=viewer).status_code == 404
    # Deleting the run deletes its ink maps too.
    assert client.delete(f"/api/v1/runs/{run_id}", headers=keys["engineer"]).status_code == 204
    for s in _session(settings):
        assert s.exec(select(RunInk).where(RunInk.run_id == run_id)).all() == []


# --- 7. training results for the page -----------------------------------------------------------
@pytest.fixture(scope="module")
def demos() -> list[tuple[np.ndarray, dict]]:
    """Three one-cycle demonstrations of the virtual expert on whiteboard, headless."""
    from app.assembly import assemble
    from app.usecases.headless import run_demonstration

    return [
        run_demonstration(assemble("whiteboard", seed=seed), "expert", 1, seed=seed)
        for seed in (1, 2, 3)
    ]


def _store_demos(settings: Settings, demos: list[tuple[np.ndarray, dict]]) -> list[int]:
    from app.services.runs import outcome

    return [_store_run(settings, rows, meta={**meta, **outcome(rows)}) for rows, meta in demos]


def _wait_training(client: TestClient, key: dict[str, str], tr_id: int) -> tuple[dict, list]:
    """The training run once it has ended, and every progress seen on the way."""
    seen = []
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        tr = client.get(f"/api/v1/training-runs/{tr_id}", headers=key).json()
        seen.append(tr["progress"])
        if tr["status"] not in ("queued", "running"):
            return tr, seen
        time.sleep(0.05)
    raise AssertionError(f"training run {tr_id} still {tr['status']}")


PROGRESS = {"stage", "fold", "folds", "epoch", "epochs", "fraction", "eta_s"}


def test_training_reports_progress_folds_beside_baselines_and_predictions(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    client, keys, settings = sqlite_server
    eng, viewer = keys["engineer"], keys["viewer"]
    run_ids = _store_demos(settings, demos)
    ticket = client.post("/api/v1/ws-ticket", headers=viewer).json()["ticket"]
    with client.websocket_connect(f"/ws/events?ticket={ticket}") as events:
        body = {"run_ids": run_ids, "epochs": 30}
        r = client.post("/api/v1/training-runs", json=body, headers=eng)
        assert r.status_code == 202, r.text
        tr_id = r.json()["id"]
        assert PROGRESS <= set(r.json()["progress"]) and r.json()["progress"]["fraction"] == 0
        r = client.get(f"/api/v1/training-runs/{tr_id}/predictions", headers=viewer)
        assert r.status_code == 404 and "when it completes" in r.json()["detail"], r.text
        tr, seen = _wait_training(client, viewer, tr_id)
        messages = []
        while not messages or messages[-1]["status"] != "completed":
            msg = msgpack.unpackb(events.receive_bytes())
            if msg.get("type") == "training":
                messages.append(msg)
    assert tr["status"] == "completed", tr
    # Progress always carries its keys; the fraction only grows, to 1 at the end.
    for p in seen:
        assert PROGRESS <= set(p), p
        assert 0.0 <= p["fraction"] <= 1.0 and (p["eta_s"] is None or p["eta_s"] >= 0)
        assert p["folds"] == 3 and p["fold"] is None
    fractions = [p["fraction"] for p in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert tr["progress"]["stage"] == "done" and tr["progress"]["eta_s"] == 0.0
    stages = {p["stage"] for p in seen}
    assert stages <= {"queued", "loading", "cross-validation", "final fit", "done"}
    # The events socket says the same.
    for m in messages:
        assert PROGRESS <= set(m) and m["training_run_id"] == tr_id, m
    assert messages[-1]["fraction"] == 1.0 and messages[-1]["stage"] == "done"
    # The folds: numbered, the run each held out, the model beside both baselines; what was
    # there before stays.
    folds = tr["cv"]["folds"]
    assert [f["fold"] for f in folds] == [1, 2, 3]
    assert [f["held_out"] for f in folds] == [[i] for i in run_ids]
    for f in folds:
        assert set(f["rmse"]) >= {"model", "constant", "replay"}
        assert all(len(f["rmse"][k]) == 3 for k in ("model", "constant", "replay"))
        assert f["rmse"]["model"] == f["rmse"]["mlp"]
        assert f["test_run"] == f"run{f['held_out'][0]}"
    assert set(tr["cv"]["per_surface"]) == {"whiteboard"}
    assert "predictions" not in tr
    # Predicted against measured F_h,n of each held-out trial, by fold.
    r = client.get(f"/api/v1/training-runs/{tr_id}/predictions", headers=viewer)
    assert r.status_code == 200, r.text
    pred = r.json()
    assert pred["training_run_id"] == tr_id
    assert [(t["run_id"], t["fold"]) for t in pred["trials"]] == [
        (i, k + 1) for k, i in enumerate(run_ids)
    ]
    for trial, fold, (rows, _) in zip(pred["trials"], folds, demos, strict=True):
        n = len(trial["t_s"])
        assert 100 < n <= 3000 and len(trial["measured_fh_n"]) == len(trial["predicted_fh_n"]) == n
        t = np.array(trial["t_s"])
        assert np.all(np.diff(t) > 0) and rows[0, 0] <= t[0] and t[-1] <= rows[-1, 0]
        # At the training rate (fewer points than the cap): the fold's RMSE along z exactly.
        err = np.array(trial["predicted_fh_n"]) - np.array(trial["measured_fh_n"])
        assert float(np.sqrt(np.mean(err**2))) == pytest.approx(fold["rmse"]["model"][2], abs=1e-3)


def test_two_runs_train_without_cross_validation_and_say_so(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    client, keys, settings = sqlite_server
    eng = keys["engineer"]
    run_ids = _store_demos(settings, demos[:2])
    r = client.post("/api/v1/training-runs", json={"run_ids": run_ids, "epochs": 5}, headers=eng)
    tr, seen = _wait_training(client, eng, r.json()["id"])
    assert tr["status"] == "completed" and tr["cv"] == {}, tr
    assert all(PROGRESS <= set(p) and p["folds"] == 0 for p in seen)
    r = client.get(f"/api/v1/training-runs/{tr['id']}/predictions", headers=eng)
    assert r.status_code == 404 and "at least 3" in r.json()["detail"], r.text
    assert client.get("/api/v1/training-runs/999/predictions", headers=eng).status_code == 404


def test_bucket_means_and_the_progress_meter() -> None:
    from app.jobs.training import ProgressMeter, bucket_means

    t = np.arange(7000) * 0.008
    v = np.sin(t)
    tb, (vb,) = bucket_means(t, [v], 3000)
    assert len(tb) == 2334  # groups of 3, the last of 1
    assert tb[0] == pytest.approx(t[:3].mean()) and vb[-1] == v[-1]
    assert vb[100] == pytest.approx(v[300:303].mean())
    same, (v2,) = bucket_means(t[:3000], [v[:3000]], 3000)
    assert same is t[:3000] or np.array_equal(same, t[:3000])
    meter = ProgressMeter.for_trials([1000, 1200, 800], epochs=200, batch=32)
    cv_end, _ = meter.at("cross-validation", 200)
    assert 0.0 < meter.at("cross-validation", 5)[0] < cv_end < meter.at("final fit", 5)[0] < 1.0
    assert meter.at("final fit", 200)[0] == 1.0
    assert ProgressMeter.for_trials([1000, 1200], epochs=10, batch=32).at("final fit", 5)[0] == 0.5


# --- 8. models and their activation history ----------------------------------------------------
def _trained_model(client: TestClient, key: dict[str, str], body: dict) -> tuple[int, int]:
    r = client.post("/api/v1/training-runs", json=body, headers=key)
    assert r.status_code == 202, r.text
    tr, _ = _wait_training(client, key, r.json()["id"])
    assert tr["status"] == "completed", tr
    return tr["id"], tr["model_id"]


def test_models_say_where_they_came_from_and_whether_they_may_drive(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    client, keys, settings = sqlite_server
    eng, viewer = keys["engineer"], keys["viewer"]
    run_ids = _store_demos(settings, demos[:2])
    tr_a, a = _trained_model(client, eng, {"run_ids": run_ids, "epochs": 5})
    model = client.get(f"/api/v1/models/{a}", headers=viewer).json()
    assert model["training_run_id"] == tr_a and model["run_ids"] == run_ids
    admittance = demos[0][1]["admittance"]
    assert model["admittance"] == {
        "mass_kg": list(admittance["mass_kg"]),
        "damping_n_s_per_m": list(admittance["damping_n_s_per_m"]),
    }
    # nocopy feeds nothing back: no α, no β, accepted.
    assert model["features"] == "nocopy" and not model["fed_back"]
    # what it is fed, in order: the stored model's own feature names
    assert model["inputs"][:5] == ["rel_x", "rel_y", "phase_cos", "phase_sin", "passes"]
    assert model["inputs"][5:] == ["surface_whiteboard"]
    assert model["alpha"] is None and model["beta"] is None
    assert model["loop_gain"] == {
        "decision": "accepted",
        "reason": "no fed-back inputs: nothing the closed loop could amplify",
    }
    # Under another admittance than its demonstrations': refused, with the reason.
    params = client.get("/api/v1/controller/params", headers=viewer).json()
    other = {**params, "mass_kg": [4.0, 4.0, 10.0]}
    assert client.patch("/api/v1/controller/params", json=other, headers=eng).status_code == 200
    gain = client.get(f"/api/v1/models/{a}", headers=viewer).json()["loop_gain"]
    assert gain["decision"] == "refused" and "trained under admittance" in gain["reason"]
    r = client.post(f"/api/v1/models/{a}/activate", json={"surface": "whiteboard"}, headers=eng)
    assert r.status_code == 409 and "trained under admittance" in r.json()["detail"]
    assert client.patch("/api/v1/controller/params", json=params, headers=eng).status_code == 200
    # The thesis set feeds the reaction back: α and β are numbers, the verdict follows them.
    _, t = _trained_model(client, eng, {"run_ids": run_ids, "epochs": 5, "features": "thesis"})
    thesis = client.get(f"/api/v1/models/{t}", headers=viewer).json()
    assert thesis["fed_back"] and isinstance(thesis["alpha"], float)
    b_t = min(params["damping_n_s_per_m"][:2])
    refused = thesis["alpha"] >= 0.9 or thesis["beta"] >= 0.8 * b_t
    want = "refused" if refused else "warned" if thesis["alpha"] > 0.5 else "accepted"
    assert thesis["loop_gain"]["decision"] == want, thesis
    listed = client.get("/api/v1/models", headers=viewer).json()
    assert [m["id"] for m in listed] == [a, t] and listed[0] == model


def test_activation_history_deactivate_and_rollback(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    client, keys, settings = sqlite_server
    eng, op, viewer = keys["engineer"], keys["operator"], keys["viewer"]
    run_ids = _store_demos(settings, demos[:2])
    _, a = _trained_model(client, eng, {"run_ids": run_ids, "epochs": 5})
    _, b = _trained_model(client, eng, {"run_ids": run_ids, "epochs": 5, "seed": 1})
    wb = "/api/v1/surfaces/whiteboard"

    def activate(model_id: int) -> dict:
        r = client.post(
            f"/api/v1/models/{model_id}/activate", json={"surface": "whiteboard"}, headers=eng
        )
        assert r.status_code == 200, r.text
        return r.json()

    r = client.post(f"{wb}/rollback", headers=eng)
    assert r.status_code == 409 and "no other model was active before" in r.json()["detail"]
    first = activate(a)
    assert first["previous_model_id"] is None and first["decision"] == "accepted"
    assert first["reason"] and first["warnings"] == [] and first["model_id"] == a
    assert activate(b)["previous_model_id"] == a
    # Rollback: the model active before the current one, and back again.
    back = client.post(f"{wb}/rollback", headers=eng).json()
    assert (back["model_id"], back["previous_model_id"], back["surface"]) == (a, b, "whiteboard")
    assert client.post(f"{wb}/rollback", headers=eng).json()["model_id"] == b
    # Deactivate, from the cell's screen (the session cookie).
    r = client.post("/api/v1/session", json={"api_key": eng["X-API-Key"]})
    assert r.status_code == 200, r.text
    r = client.post(f"{wb}/deactivate")
    assert r.json() == {"surface": "whiteboard", "model_id": None, "previous_model_id": b}
    assert client.get(f"/api/v1/models/{b}", headers=viewer).json()["active_for"] == []
    r = client.post(f"{wb}/deactivate", headers=eng)
    assert r.status_code == 409 and "no active model" in r.json()["detail"]
    # After a deactivation a rollback brings back the one deactivated.
    assert client.post(f"{wb}/rollback", headers=eng).json()["model_id"] == b
    history = client.get(f"{wb}/activations", headers=viewer).json()
    assert [(h["model_id"], h["action"]) for h in history] == [
        (b, "rollback"),
        (None, "deactivate"),
        (b, "rollback"),
        (a, "rollback"),
        (b, "activate"),
        (a, "activate"),
    ]
    by = [h["by"] for h in history]
    # The session made from the key belongs to the same person: every entry names it.
    assert set(by) == {"engineer-key (engineer)"}
    ats = [datetime.fromisoformat(h["at"]) for h in history]
    assert ats == sorted(ats, reverse=True)
    # Roles: an operator reads but does not change; unknown surfaces are 404.
    for path in ("deactivate", "rollback"):
        assert client.post(f"{wb}/{path}", headers=op).status_code == 403
    assert client.get(f"{wb}/activations", headers=viewer).status_code == 200
    r = client.post("/api/v1/surfaces/glass/rollback", headers=eng)
    assert r.status_code == 404 and "glass" in r.json()["detail"]
    assert client.get("/api/v1/surfaces/glass/activations", headers=viewer).status_code == 404


def _force_rmse(folds: list[dict], name: str) -> tuple[float, float]:
    """Mean and std over the folds of the force vector's RMSE, from the folds' per-axis RMSEs."""
    per_fold = [float(np.sqrt(np.sum(np.square(f["rmse"][name])))) for f in folds]
    return float(np.mean(per_fold)), float(np.std(per_fold))


def test_a_model_that_beats_neither_baseline_is_refused_unless_an_engineer_writes_why(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    client, keys, settings = sqlite_server
    eng, viewer = keys["engineer"], keys["viewer"]
    run_ids = _store_demos(settings, demos)
    tr_id, m = _trained_model(client, eng, {"run_ids": run_ids, "epochs": 3})
    folds = client.get(f"/api/v1/training-runs/{tr_id}", headers=viewer).json()["cv"]["folds"]
    # Its verdict on the surface it was trained on: the force RMSE, mean ± std over the folds,
    # of the model and of both baselines, as the training run's folds give them.
    (wb,) = client.get(f"/api/v1/models/{m}", headers=viewer).json()["baselines"]
    assert wb["surface"] == "whiteboard" and wb["folds"] == 3, wb
    for name, key in (("mlp", "model"), ("constant", "constant"), ("replay", "replay")):
        assert wb["rmse"][key] == pytest.approx(_force_rmse(folds, name), abs=1e-9), key
    means = {k: v[0] for k, v in wb["rmse"].items()}
    assert wb["beats"] == [b for b in ("constant", "replay") if means["model"] < means[b]]
    assert wb["beats_neither"] == (wb["beats"] == [])
    assert f"model {means['model']:.2f} ± {wb['rmse']['model'][1]:.2f} N" in wb["text"], wb
    # The same model as one that beats neither (its stored figures above both baselines').
    engine = make_engine(settings.db_url())
    with Session(engine) as s:
        row = s.get(ModelRow, m)
        assert row is not None
        meta = json.loads(json.dumps(row.meta))
        worst = max(means["constant"], means["replay"])
        meta["metrics"]["cv_force"]["whiteboard"]["mlp"] = [worst + 1.0, 0.25]
        row.meta = meta
        s.add(row)
        s.commit()
    engine.dispose()
    (wb,) = client.get(f"/api/v1/models/{m}", headers=viewer).json()["baselines"]
    assert wb["beats"] == [] and wb["beats_neither"], wb
    assert wb["text"].endswith("beats neither baseline"), wb
    assert f"model {worst + 1.0:.2f} ± 0.25 N" in wb["text"], wb
    # A model stored before the force figures were kept: judged on its per-axis means.
    old = json.loads(json.dumps(meta))
    del old["metrics"]["cv_force"]
    axes = old["metrics"]["cv"]["whiteboard"]
    engine = make_engine(settings.db_url())
    with Session(engine) as s:
        twin = ModelRow(features="nocopy", meta=old, artifact=s.get(ModelRow, m).artifact)
        s.add(twin)
        s.commit()
        s.refresh(twin)
        twin_id = int(twin.id or 0)
    engine.dispose()
    (tw,) = client.get(f"/api/v1/models/{twin_id}", headers=viewer).json()["baselines"]
    vec = {k: float(np.sqrt(sum(v[0] ** 2 for v in axes[k].values()))) for k in axes}
    assert tw["folds"] == -1 and tw["rmse"]["model"] == [pytest.approx(vec["mlp"]), None], tw
    assert tw["beats"] == [b for b in ("constant", "replay") if vec["mlp"] < vec[b]], tw
    assert "per-axis means" in tw["text"], tw
    url = f"/api/v1/models/{m}/activate"
    r = client.post(url, json={"surface": "whiteboard"}, headers=eng)
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert "beats neither baseline" in detail and "override_reason" in detail, detail
    # A reason must say something; an operator may not override at all.
    for blank in ("", "   ", "x" * 301):
        body = {"surface": "whiteboard", "override_reason": blank}
        assert client.post(url, json=body, headers=eng).status_code == 422, blank
    body = {"surface": "whiteboard", "override_reason": "  trial on a worn pad, compare it  "}
    assert client.post(url, json=body, headers=keys["operator"]).status_code == 403
    assert client.get(f"/api/v1/models/{m}", headers=viewer).json()["active_for"] == []
    r = client.post(url, json=body, headers=eng)
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["decision"] == "warned" and got["baselines"]["beats_neither"], got
    (warning,) = got["warnings"]
    assert "beats neither baseline" in warning and "trial on a worn pad, compare it" in warning
    history = client.get("/api/v1/surfaces/whiteboard/activations", headers=viewer).json()
    assert history[0]["override_reason"] == "trial on a worn pad, compare it", history[0]
    # A model that was not cross-validated (two runs) is judged on nothing and not refused.
    _, two = _trained_model(client, eng, {"run_ids": run_ids[:2], "epochs": 3})
    (nothing,) = client.get(f"/api/v1/models/{two}", headers=viewer).json()["baselines"]
    assert nothing["folds"] == 0 and not nothing["beats_neither"], nothing
    assert nothing["text"].startswith("not cross-validated on whiteboard"), nothing
    r = client.post(
        f"/api/v1/models/{two}/activate",
        json={"surface": "whiteboard", "override_reason": "nothing to override"},
        headers=eng,
    )
    assert r.status_code == 200 and r.json()["warnings"] == [], r.text
    history = client.get("/api/v1/surfaces/whiteboard/activations", headers=viewer).json()
    assert history[0]["override_reason"] is None  # nothing was overridden: nothing kept
    # Rolled back, the overridden model comes back with the reason it was overridden for.
    r = client.post("/api/v1/surfaces/whiteboard/rollback", headers=eng)
    assert r.status_code == 200 and r.json()["model_id"] == m, r.text
    history = client.get("/api/v1/surfaces/whiteboard/activations", headers=viewer).json()
    assert (history[0]["action"], history[0]["override_reason"]) == (
        "rollback",
        "trial on a worn pad, compare it",
    )


def test_normal_bands_come_from_the_runs_that_trained_the_active_model(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    from app.services.runs import finish_run
    from app.tables import RunStatus

    client, keys, settings = sqlite_server
    eng, viewer = keys["engineer"], keys["viewer"]
    # Three expert demonstrations, ended through the server's own path (cycle statistics and
    # the outcome written as the recorder writes them).
    ids = [
        _store_run(settings, rows, status="recording", meta=dict(meta), virtual_operator="expert")
        for rows, meta in demos
    ]
    for s in _session(settings):
        for i in ids:
            finish_run(s, i, RunStatus.COMPLETED)
    runs = {i: client.get(f"/api/v1/runs/{i}", headers=viewer).json() for i in ids}

    def expected(chosen: list[int]) -> dict[str, list[float]]:
        rs = [runs[i] for i in chosen]
        peaks = [v for r in rs for k in ("max_fh_n", "max_fh_t") for v in r["cycle_stats"][k]]
        fenv = [r["meta"]["mean_fenv_n"] for r in rs]
        speed = [
            2
            * np.pi
            * r["meta"]["circle_radius_m"]
            * r["meta"]["cycles_done"]
            / r["meta"]["duration_s"]
            for r in rs
        ]
        assert all(v > 0 for v in speed), speed  # demonstrations count their cycles
        return {
            "forces": [-1.25 * max(peaks), 1.25 * max(peaks)],
            "fenv_n": [0.75 * min(fenv), 1.25 * max(fenv)],
            "speed": [0.7 * min(speed), 1.3 * max(speed)],
        }

    def got() -> dict:
        r = client.get("/api/v1/safety/bands", params={"surface": "whiteboard"}, headers=viewer)
        assert r.status_code == 200, r.text
        return r.json()

    # No model active: every completed demonstration here.
    b = got()
    assert b["model_id"] is None and b["run_ids"] == ids, b
    assert "completed demonstration(s) here" in b["source"], b
    for k, v in expected(ids).items():
        assert b[k] == pytest.approx(v), k
    listed = client.get("/api/v1/surfaces", headers=viewer).json()
    surface = next(x for x in listed if x["name"] == "whiteboard")
    w = max(3 * surface["friction_std"], 0.1 * surface["friction_mean"])
    assert b["mu"] == pytest.approx([surface["friction_mean"] - w, surface["friction_mean"] + w])
    assert set(b["rules"]) == {"forces", "fenv_n", "speed", "mu"}
    # A model trained on two of them, active: the bands are those two runs' only.
    _, m = _trained_model(client, eng, {"run_ids": ids[:2], "epochs": 3})
    r = client.post(f"/api/v1/models/{m}/activate", json={"surface": "whiteboard"}, headers=eng)
    assert r.status_code == 200, r.text
    b = got()
    assert b["model_id"] == m and b["run_ids"] == ids[:2], b
    assert f"trained model {m}" in b["source"], b
    for k, v in expected(ids[:2]).items():
        assert b[k] == pytest.approx(v), k
    assert expected(ids[:2]) != expected(ids)  # the third run changes them: the choice shows
    # Unknown surface: 404; none named: 422.
    r = client.get("/api/v1/safety/bands", params={"surface": "glass"}, headers=viewer)
    assert r.status_code == 404 and "glass" in r.json()["detail"]
    assert client.get("/api/v1/safety/bands", headers=viewer).status_code == 422


def test_runs_on_the_cycle_axis_are_aligned_by_cycle_with_their_envelope_at_every_zoom(
    sqlite_server: Client, demos: list[tuple[np.ndarray, dict]]
) -> None:
    client, keys, settings = sqlite_server
    viewer = keys["viewer"]
    rows, meta = demos[0]
    run_id = _store_run(settings, rows, meta=dict(meta))
    url = f"/api/v1/runs/{run_id}/envelope"
    # Against numpy: each sample's turns about the circle's centre from the first contact.
    from models.geometry import WorkpieceCircle

    circle = WorkpieceCircle.from_meta(meta)
    first = int(np.flatnonzero(rows[:, COL["in_contact"]] > 0.5)[0])
    ang = np.unwrap(
        np.arctan2(
            rows[first:, COL["pos_y"]] - circle.center_wp_m[1],
            rows[first:, COL["pos_x"]] - circle.center_wp_m[0],
        )
    )
    along = circle.direction * (ang - ang[0]) / (2 * np.pi)
    env = client.get(
        url, params={"x": "cycle", "buckets": 50, "columns": "fenv_n,fint_n"}, headers=viewer
    ).json()
    assert env["x"] == "cycle" and env["t_start"] == rows[0, COL["t_s"]]
    assert env["t0"] == pytest.approx(along.min()) and env["t1"] == pytest.approx(along.max())
    assert 0.9 < env["t1"] < 1.3, env["t1"]  # one cycle was demonstrated
    assert env["rows_in_range"] == len(rows) - first and not env["full_rate"]
    width = (env["t1"] - env["t0"]) / 50
    idx = np.minimum(((along - env["t0"]) / width).astype(int), 49)
    fenv_n = -rows[first:, COL["fenv_z"]]
    for i in (0, 10, 25, 49):
        assert env["max"]["fenv_n"][i] == pytest.approx(fenv_n[idx == i].max())
        assert env["min"]["fenv_n"][i] == pytest.approx(fenv_n[idx == i].min())
    assert env["max"]["fint_n"][10] == pytest.approx(-rows[first:, COL["fint_z"]][idx == 10].min())
    # Zoomed to a tenth of a cycle: the same rule in the window, down to the samples themselves,
    # sorted along the axis.
    r = client.get(
        url,
        params={"x": "cycle", "x0": 0.5, "x1": 0.52, "buckets": 5000, "columns": "fenv_n"},
        headers=viewer,
    )
    env = r.json()
    inside = (along >= 0.5) & (along <= 0.52)
    assert env["full_rate"] and env["rows_in_range"] == int(inside.sum()) > 0
    assert env["t"] == sorted(env["t"]) and env["t"] == pytest.approx(np.sort(along[inside]))
    # Cell time takes its range as x0, x1 too; time from the run's start is cell time shifted
    # by the run's first sample, range and answer alike.
    t = rows[:, COL["t_s"]]
    env = client.get(
        url, params={"x0": float(t[100]), "x1": float(t[199]), "columns": "fh_n"}, headers=viewer
    ).json()
    assert env["x"] == "t" and env["rows_in_range"] == 100 and env["t"] == t[100:200].tolist()
    rel = client.get(
        url,
        params={
            "x": "start",
            "x0": float(t[100] - t[0]),
            "x1": float(t[199] - t[0]),
            "columns": "fh_n",
        },
        headers=viewer,
    ).json()
    assert rel["x"] == "start" and rel["rows_in_range"] == 100, rel["rows_in_range"]
    assert rel["t"] == pytest.approx((t[100:200] - t[0]).tolist())
    assert rel["min"] == env["min"] and rel["t0"] == pytest.approx(t[100] - t[0])
    whole = client.get(url, params={"x": "start", "columns": "fh_n"}, headers=viewer).json()
    assert whole["t0"] == 0.0 and whole["t1"] == pytest.approx(t[-1] - t[0])
    r = client.get(url, params={"x": "start", "t0": 1.0}, headers=viewer)
    assert r.status_code == 422 and "x0 and x1" in r.json()["detail"]
    # The cycle axis asks for a circle, and its own range.
    r = client.get(url, params={"x": "cycle", "t0": 1.0}, headers=viewer)
    assert r.status_code == 422 and "x0 and x1" in r.json()["detail"]
    bare = _store_run(settings, _rows(100))
    r = client.get(f"/api/v1/runs/{bare}/envelope", params={"x": "cycle"}, headers=viewer)
    assert r.status_code == 409 and "no cycle axis" in r.json()["detail"], r.text
    r = client.get(url, params={"x": "phase"}, headers=viewer)
    assert r.status_code == 422
    r = client.get(url, params={"t0": 1.0, "x0": 2.0}, headers=viewer)
    assert r.status_code == 422 and "not both" in r.json()["detail"]
    # A position the cell could not read (NaN) leaves that sample off the axis, not the rest.
    holed = rows.copy()
    holed[first + 100, COL["pos_x"]] = np.nan
    holed_id = _store_run(settings, holed, meta=dict(meta))
    env = client.get(
        f"/api/v1/runs/{holed_id}/envelope",
        params={"x": "cycle", "buckets": 5000, "columns": "fenv_n"},
        headers=viewer,
    ).json()
    assert env["rows_in_range"] == len(rows) - first - 1, env["rows_in_range"]
    assert env["t1"] == pytest.approx(along.max())


# --- 9. events -----------------------------------------------------------------------------------
@BOTH_DATABASES
def test_events_merge_safety_events_with_run_starts_and_ends(server) -> None:
    client, keys, settings = server
    viewer = keys["viewer"]
    at = [T0 + timedelta(seconds=s) for s in range(400)]
    for s in _session(settings):
        runs = [
            Run(
                kind="demonstration",
                surface_id=1,
                operator_label="ann",
                status="completed",
                sample_rate_hz=500.0,
                n_samples=30_000,
                started_at=at[0],
                ended_at=at[60],
                meta={"duration_s": 60.0, "ink_removed": 0.25},
            ),
            Run(
                kind="autonomous",
                surface_id=2,
                operator_label="model 1",
                status="faulted",
                sample_rate_hz=500.0,
                started_at=at[120],
                ended_at=at[150],
            ),
            Run(kind="demonstration", surface_id=1, status="recording", sample_rate_hz=500.0),
        ]
        runs[2].started_at = at[200]
        s.add_all(runs)
        s.commit()
        r1, r2, r3 = (int(r.id or 0) for r in runs)
        trip = SafetyEventRow(
            at=at[140],
            cell_t_s=1.0,
            reason="force_limit",
            detail="|F_h| = 90 N over 80 N",
            run_id=r2,
        )
        stop = SafetyEventRow(
            at=at[300], cell_t_s=2.0, reason="protective_stop", detail="STOP pressed"
        )
        s.add_all([trip, stop])
        s.commit()
        e1, e2 = int(trip.id or 0), int(stop.id or 0)

    def events(**params: object) -> tuple[list[dict], int]:
        r = client.get("/api/v1/events", params=params, headers=viewer)
        assert r.status_code == 200, r.text
        return r.json(), int(r.headers["X-Total-Count"])

    got, total = events()
    assert total == 7
    assert [e["id"] for e in got] == [
        f"safety-{e2}",
        f"run-{r3}-start",
        f"run-{r2}-end",
        f"safety-{e1}",
        f"run-{r2}-start",
        f"run-{r1}-end",
        f"run-{r1}-start",
    ]
    by_id = {e["id"]: e for e in got}
    assert by_id[f"safety-{e1}"] == {
        "id": f"safety-{e1}",
        "at": by_id[f"safety-{e1}"]["at"],
        "kind": "safety",
        "what": "force_limit",
        "detail": "|F_h| = 90 N over 80 N",
        "run_id": r2,
    }
    assert datetime.fromisoformat(by_id[f"safety-{e1}"]["at"]) == at[140]
    start = by_id[f"run-{r1}-start"]
    assert start["kind"] == "run" and start["what"] == "demonstration started"
    assert start["detail"] == f"run {r1} on whiteboard by ann" and start["run_id"] == r1
    end = by_id[f"run-{r1}-end"]
    assert end["what"] == "demonstration completed"
    assert "60.0 s" in end["detail"] and "25% of the ink removed" in end["detail"]
    assert by_id[f"run-{r2}-end"]["what"] == "autonomous faulted"
    assert datetime.fromisoformat(by_id[f"run-{r2}-end"]["at"]) == at[150]
    # Filters combine; the total counts before paging.
    assert events(kind="safety")[1] == 2 and events(kind="run")[1] == 5
    assert [e["id"] for e in events(reason="force_limit")[0]] == [f"safety-{e1}"]
    assert events(reason="force_limit", kind="run") == ([], 0)
    ids = [e["id"] for e in events(run_id=r2)[0]]
    assert ids == [f"run-{r2}-end", f"safety-{e1}", f"run-{r2}-start"]
    window = events(since=at[100].isoformat(), until=at[200].isoformat())
    assert [e["id"] for e in window[0]] == [
        f"run-{r3}-start",
        f"run-{r2}-end",
        f"safety-{e1}",
        f"run-{r2}-start",
    ]
    page, total = events(limit=2, offset=1)
    assert [e["id"] for e in page] == [f"run-{r3}-start", f"run-{r2}-end"] and total == 7
    assert events(offset=10) == ([], 7)
    for bad in ({"kind": "alarm"}, {"limit": 0}, {"limit": 1001}, {"run_id": 0}):
        assert client.get("/api/v1/events", params=bad, headers=viewer).status_code == 422, bad


# --- 10. work orders ------------------------------------------------------------------------------
def test_a_completed_work_order_reports_ink_pressing_force_and_duration(
    sqlite_server: Client,
) -> None:
    from app.tables import WorkOrder

    client, keys, settings = sqlite_server
    viewer = keys["viewer"]
    meta = {
        "ink_removed": 0.62,
        "ink_left": 0.38,
        "mean_fenv_n": 11.5,
        "max_fenv_n": 19.0,
        "duration_s": 31.5,
        "cycles_done": 5.0,
    }
    for s in _session(settings):
        run = Run(
            kind="autonomous",
            surface_id=1,
            status="completed",
            sample_rate_hz=500.0,
            ended_at=T0,
            meta=meta,
        )
        s.add(run)
        s.commit()
        s.refresh(run)
        s.add(WorkOrder(order_id="WO-77", surface_id=1, cycles=5.0, state="running", run_id=run.id))
        s.commit()
    deadline = time.monotonic() + 60
    while (o := client.get("/api/v1/work-orders/WO-77", headers=viewer).json())[
        "state"
    ] == "running":
        assert time.monotonic() < deadline, o
        time.sleep(0.05)
    assert o["state"] == "completed", o
    assert o["result"] == {
        "run_status": "completed",
        "ink_removed": 0.62,
        "ink_left": 0.38,
        "mean_fenv_n": 11.5,
        "max_fenv_n": 19.0,
        "duration_s": 31.5,
        "cycles": 5.0,
    }
