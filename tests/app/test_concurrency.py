"""The server under concurrent clients, as a real process paced live: starts race, stops and
e-stops race a run's natural end, the e-stop is answered while a start is in flight, SIGTERM ends
it. Afterwards nothing hangs, the states agree, and every sample is stored exactly once.

Latencies are printed, never asserted (wall-clock figures are `polishcell bench server`'s); an
answer slower than HANG_S is taken for a hang. One server serves the racing tests in turn (its
start is the costly part); each test judges the runs and events it made."""

from __future__ import annotations

import asyncio
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlmodel import Session, col, func, select

from app.db import make_engine
from app.tables import ModelRow, Run, RunStatus, SafetyEventRow, SampleChunk, Surface
from controller.modes import Mode
from controller.record import COL
from tests.app.server_proc import ServerProcess, server_process

HANG_S = 60.0  # an answer slower than this is a hang, not a busy machine
PERIOD_S = 1 / 500
SEEN_TICKS = 1000  # the demonstration's ticks a dashboard sees before SIGTERM (2 s of cell time)


def _model_blob() -> tuple[bytes, dict[str, Any]]:
    """A real model of the expert (two short headless demonstrations, few epochs)."""
    from app.assembly import assemble
    from app.usecases.headless import run_demonstration
    from app.usecases.runfile import to_columns
    from models.artifact import save
    from models.features import FeatureSet
    from models.learn import load_trials, train_artifact
    from models.train import TrainSettings

    runs = []
    for seed in (1, 2):
        rows, meta = run_demonstration(assemble("whiteboard", seed=seed), "expert", 1, seed)
        runs.append((f"demo{seed}", to_columns(rows), meta))
    trials, metas = load_trials(runs)
    art = train_artifact(trials, metas, FeatureSet.NOCOPY, TrainSettings(epochs=10))
    with tempfile.TemporaryDirectory() as tmp:
        blob = save(art, Path(tmp) / "model.npz").read_bytes()
    return blob, art.metadata()


@pytest.fixture(scope="module")
def model_blob() -> tuple[bytes, dict[str, Any]]:
    return _model_blob()


@pytest.fixture(scope="module")
def racing_server(
    tmp_path_factory: pytest.TempPathFactory, model_blob: tuple[bytes, dict[str, Any]]
) -> Iterator[ServerProcess]:
    with server_process(tmp_path_factory.mktemp("server")) as server:
        blob, meta = model_blob
        engine = make_engine(server.db_url)
        with Session(engine) as s:
            m = ModelRow(features="nocopy", meta=meta, artifact=blob)
            s.add(m)
            s.commit()
            s.refresh(m)
            model_id = m.id
        engine.dispose()
        r = httpx.post(
            f"{server.base}/api/v1/models/{model_id}/activate",
            json={"surface": "whiteboard"},
            headers=server.keys["engineer"],
            timeout=HANG_S,
        )
        assert r.status_code == 200, r.text
        yield server


@dataclass(frozen=True)
class Cell:
    """The module's server, idle, and what it held before the test: the test's own runs and
    safety events are those with higher ids."""

    srv: ServerProcess
    last_run: int
    last_event: int


@pytest.fixture
def cell(racing_server: ServerProcess) -> Cell:
    server = racing_server

    async def idle() -> None:
        async with httpx.AsyncClient(base_url=server.base, timeout=HANG_S) as client:
            await _wait_idle(client, server.keys)

    asyncio.run(idle())
    engine = make_engine(server.db_url)
    try:
        with Session(engine) as s:
            last_run = s.exec(select(func.max(Run.id))).one() or 0
            last_event = s.exec(select(func.max(SafetyEventRow.id))).one() or 0
    finally:
        engine.dispose()
    return Cell(server, int(last_run), int(last_event))


async def _timed(
    client: httpx.AsyncClient, method: str, url: str, **kw: Any
) -> tuple[int, Any, float]:
    t0 = time.perf_counter()
    r = await client.request(method, url, **kw)
    dt = time.perf_counter() - t0
    try:
        body = r.json()
    except ValueError:
        body = r.text
    return r.status_code, body, dt


def _check_records(server: ServerProcess, after: int = 0) -> list[Run]:
    """The runs after run `after`: every one ended; each run's chunks are numbered 0..n-1 once,
    its sample count is the rows stored, and its rows are consecutive ticks (none twice, none
    skipped)."""
    from app.services import load_rows

    engine = make_engine(server.db_url)
    try:
        with Session(engine) as s:
            runs = list(s.exec(select(Run).where(col(Run.id) > after).order_by(col(Run.id))).all())
            for run in runs:
                assert run.status != RunStatus.RECORDING.value, f"run {run.id} still recording"
                chunks = s.exec(
                    select(SampleChunk)
                    .where(SampleChunk.run_id == run.id)
                    .order_by(col(SampleChunk.seq))
                ).all()
                assert [c.seq for c in chunks] == list(range(len(chunks)))
                rows = load_rows(s, int(run.id or 0))
                assert run.n_samples == len(rows) == sum(c.n_rows for c in chunks) > 0
                dt = np.diff(rows[:, COL["t_s"]])
                np.testing.assert_allclose(dt, PERIOD_S, atol=1e-9)
                # It starts in its own mode, and only its last row (the one that ended it) is not.
                want = Mode.DEMONSTRATION if run.kind == "demonstration" else Mode.AUTONOMOUS
                modes = rows[:, COL["mode"]]
                assert (modes[:-1] == float(want)).all()
                assert run.ended_at is not None and run.cycle_stats
            s.expunge_all()
            return runs
    finally:
        engine.dispose()


def _events_after(server: ServerProcess, after: int, reason: str) -> list[SafetyEventRow]:
    engine = make_engine(server.db_url)
    try:
        with Session(engine) as s:
            rows = s.exec(
                select(SafetyEventRow)
                .where(col(SafetyEventRow.id) > after, SafetyEventRow.reason == reason)
                .order_by(col(SafetyEventRow.id))
            ).all()
            s.expunge_all()
            return list(rows)
    finally:
        engine.dispose()


def _healthy_or_stale(code: int, body: Any) -> bool:
    """The health check's own answers: healthy, or stale (503), which a busy machine causes by
    leaving the live loop without a tick for half a second; a timing figure, not asserted."""
    return (code, body["status"]) in ((200, "ok"), (503, "stale"))


async def _wait_idle(client: httpx.AsyncClient, keys: dict[str, dict[str, str]]) -> dict[str, Any]:
    """The cell back to idle and free (resetting a fault), no run active."""
    deadline = time.monotonic() + HANG_S * 2
    cell: dict[str, Any] = {}
    while time.monotonic() < deadline:
        cell = (await client.get("/api/v1/cell", headers=keys["viewer"])).json()
        if cell["mode"] == "fault":
            await client.post("/api/v1/safety/reset", headers=keys["operator"])
        elif cell["mode"] == "idle" and cell["active_run"] is None:
            return cell
        await asyncio.sleep(0.05)
    raise AssertionError(f"the cell did not come back to idle: {cell}")


# First: its own server, while the racing tests' one is not up yet.
def test_sigterm_stops_the_cell_and_ends_the_recording_as_interrupted(tmp_path: Path) -> None:
    with server_process(tmp_path) as srv:
        r = httpx.post(
            f"{srv.base}/api/v1/demonstrations",
            json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 5},
            headers=srv.keys["operator"],
            timeout=HANG_S,
        )
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]

        async def watch_then_terminate() -> tuple[float, int]:
            # A dashboard's telemetry socket stays open through the shutdown.
            import websockets

            from app.services.telemetry import unpack_frame

            url = srv.base.replace("http", "ws") + "/ws/telemetry"
            async with websockets.connect(url, additional_headers=srv.keys["viewer"]) as ws:
                seen = 0  # the demonstration's ticks, as the dashboard got them
                deadline = time.monotonic() + HANG_S
                while seen < SEEN_TICKS:
                    assert time.monotonic() < deadline, f"{seen} ticks of the run seen"
                    _, rows = unpack_frame(await asyncio.wait_for(ws.recv(), timeout=HANG_S))  # type: ignore[arg-type]
                    seen += int((rows[:, COL["mode"]] == float(Mode.DEMONSTRATION)).sum())
                took = await asyncio.to_thread(srv.terminate, HANG_S * 2)
                return took, seen

        took, seen = asyncio.run(watch_then_terminate())
        print(f"\nSIGTERM to exit: {took:.2f} s")  # printed only: a busy machine sets it
        # uvicorn ends gracefully, then re-raises the signal: -15 is a clean exit here.
        log = srv.log.read_text()
        assert srv.proc.returncode in (0, -15) and "Application shutdown complete" in log, log
    engine = make_engine(srv.db_url)
    with Session(engine) as s:
        run = s.get(Run, run_id)
        assert run is not None and run.status == RunStatus.INTERRUPTED.value
        from app.services import load_rows

        rows = load_rows(s, run_id)
        assert run.n_samples == len(rows) > seen  # every tick the dashboard saw, and the stop
        # Motion and the spindle were stopped before the recording ended: its last row is the
        # tick that took the stop, idle, spindle off.
        assert rows[-1, COL["mode"]] == float(Mode.IDLE)
        assert rows[-1, COL["spindle"]] == 0.0
        assert (rows[:-1, COL["mode"]] == float(Mode.DEMONSTRATION)).all()
        assert run.ended_at is not None and run.meta["duration_s"] >= (seen - 1) * PERIOD_S
        surface = s.exec(select(Surface).where(Surface.name == "whiteboard")).one()
        assert surface.id == run.surface_id
    engine.dispose()


def test_twenty_simultaneous_starts_one_wins_and_the_server_stays_responsive(cell: Cell) -> None:
    srv, keys = cell.srv, cell.srv.keys

    async def main() -> dict[str, Any]:
        async with httpx.AsyncClient(base_url=srv.base, timeout=HANG_S) as client:
            # The winner is stopped by the test: runs long enough never to end by themselves first.
            demo = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 5}
            auto = {"surface": "whiteboard", "cycles": 5}
            order = {"order_id": "WO-race-1", "surface": "whiteboard", "cycles": 0.3}
            starts = [
                _timed(
                    client, "POST", "/api/v1/demonstrations", json=demo, headers=keys["operator"]
                )
                for _ in range(14)
            ] + [
                _timed(client, "POST", "/api/v1/autonomous", json=auto, headers=keys["operator"])
                for _ in range(6)
            ]
            others = [
                _timed(client, "POST", "/api/v1/work-orders", json=order, headers=keys["operator"]),
                _timed(client, "GET", "/api/v1/health"),
                _timed(client, "GET", "/api/v1/cell", headers=keys["viewer"]),
                _timed(client, "GET", "/api/v1/runs", headers=keys["viewer"]),
            ]
            results = await asyncio.gather(*starts, *others)
            start_results, other_results = results[:20], results[20:]
            health = [await _timed(client, "GET", "/api/v1/health") for _ in range(5)]
            # One start wins (or, rarely, the dispatcher took the cell for the work order first).
            # Stop the winner; then the work order gets the cell and completes.
            winner = [b for code, b, _ in start_results if code == 201]
            assert len(winner) <= 1, [(c, b) for c, b, _ in start_results]
            stop_dt = 0.0
            if winner:
                code, stopped, stop_dt = await _timed(
                    client, "POST", f"/api/v1/runs/{winner[0]['id']}/stop", headers=keys["operator"]
                )
                assert code == 200 and stopped["status"] == "stopped", stopped
            deadline = time.monotonic() + HANG_S * 2
            wo: dict[str, Any] = {}
            while time.monotonic() < deadline:
                wo = (
                    await client.get("/api/v1/work-orders/WO-race-1", headers=keys["viewer"])
                ).json()
                if wo["state"] not in ("waiting", "running"):
                    break
                await asyncio.sleep(0.2)
            await _wait_idle(client, keys)
            return {
                "starts": start_results,
                "others": other_results,
                "health": health,
                "stop_dt": stop_dt,
                "wo": wo,
                "won": bool(winner),
            }

    out = asyncio.run(main())
    codes = sorted(c for c, _, _ in out["starts"])
    assert codes == ([201] if out["won"] else []) + [409] * (19 if out["won"] else 20), codes
    for code, body, _ in out["starts"]:
        if code == 409:
            assert "busy" in body["detail"] or "being started" in body["detail"], body
    (order_code, _, _), health, (cell_code, _, _), (runs_code, _, _) = out["others"]
    assert [order_code, cell_code, runs_code] == [201, 200, 200]
    assert all(_healthy_or_stale(c, b) for c, b, _ in [health, *out["health"]])
    assert out["wo"]["state"] == "completed", out["wo"]
    runs = _check_records(srv, after=cell.last_run)
    assert [r.status for r in runs] == (["stopped", "completed"] if out["won"] else ["completed"])
    assert out["wo"]["run_id"] == runs[-1].id
    worst = max(dt for _, _, dt in out["starts"] + out["others"] + out["health"])
    print(
        f"\n20 racing starts: slowest answer {worst * 1e3:.0f} ms; "
        f"stop {out['stop_dt'] * 1e3:.0f} ms"
    )


def test_stops_and_protective_stops_racing_the_natural_end_of_runs(cell: Cell) -> None:
    srv, keys = cell.srv, cell.srv.keys

    async def one(client: httpx.AsyncClient, i: int) -> dict[str, Any]:
        # Alternate: autonomous runs (which end when their plan does) and demonstrations (which end
        # when the virtual operator is done); a stop, an e-stop or both at about that moment.
        if i % 2 == 0:
            code, run, _ = await _timed(
                client, "POST", "/api/v1/autonomous",
                json={"surface": "whiteboard", "cycles": 0.15}, headers=keys["operator"],
            )  # fmt: skip
        else:
            code, run, _ = await _timed(
                client, "POST", "/api/v1/demonstrations",
                json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1},
                headers=keys["operator"],
            )  # fmt: skip
        assert code == 201, run
        run_id = run["id"]
        # Wait for the end to come: the autonomous run's retract (its end follows within a
        # second), or the tick where the demonstration's operator was done (its records are being
        # written); then strike at once or a little later.
        deadline = time.monotonic() + HANG_S * 2
        while time.monotonic() < deadline:
            state = (await client.get("/api/v1/cell", headers=keys["viewer"])).json()
            if i % 2 == 0 and state["phase"] == "retract":
                break
            if state["mode"] != ("autonomous" if i % 2 == 0 else "demonstration"):
                break
            await asyncio.sleep(0.005)
        # Pacing, not a wait: where the strike lands against the end varies, and every outcome
        # (stopped, faulted, completed first) is checked for agreeing answers below.
        await asyncio.sleep(0.1 * (i // 2))
        actions = []
        if i % 3 != 1:
            actions.append(
                _timed(client, "POST", f"/api/v1/runs/{run_id}/stop", headers=keys["operator"])
            )
        if i % 3 != 0:
            actions.append(
                _timed(client, "POST", "/api/v1/safety/protective-stop", headers=keys["viewer"])
            )
        actions.append(_timed(client, "GET", "/api/v1/health"))
        answers = await asyncio.gather(*actions)
        await _wait_idle(client, keys)
        final = (await client.get(f"/api/v1/runs/{run_id}", headers=keys["viewer"])).json()
        return {"run_id": run_id, "answers": answers, "final": final}

    async def main() -> list[dict[str, Any]]:
        async with httpx.AsyncClient(base_url=srv.base, timeout=HANG_S) as client:
            return [await one(client, i) for i in range(6)]

    results = asyncio.run(main())
    runs = {r.id: r for r in _check_records(srv, after=cell.last_run)}
    worst = 0.0
    for res in results:
        final = res["final"]
        assert final["status"] == runs[res["run_id"]].status
        for code, body, dt in res["answers"]:
            worst = max(worst, dt)
            if isinstance(body, dict) and "kind" in body:  # a stop's answer: the run as it ended
                assert code == 200 and body["status"] == final["status"], (body, final)
                assert body["n_samples"] == final["n_samples"]
            elif isinstance(body, dict) and "status" in body and "loop" in body:
                assert _healthy_or_stale(code, body)
            elif code == 409:  # a stop that came after the run had ended by itself
                assert "not running" in body["detail"] and final["status"] == "completed"
            else:
                assert code == 200, body  # the e-stop is always taken
        assert final["status"] in ("stopped", "completed", "faulted")
    print(f"\nstop/e-stop/health racing run ends: slowest answer {worst * 1e3:.0f} ms")
    # Every e-stop stored, once (the recorder stores events on its own pace: wait for them).
    want = sum(1 for i in range(6) if i % 3 != 0)
    deadline = time.monotonic() + HANG_S
    while True:
        protective_stops = _events_after(srv, cell.last_event, "protective_stop")
        if len(protective_stops) >= want or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert len(protective_stops) == want, protective_stops


def test_protective_stop_is_answered_while_a_start_is_in_flight(cell: Cell) -> None:
    srv, keys = cell.srv, cell.srv.keys

    async def main() -> list[tuple[float, int, int]]:
        out = []
        async with httpx.AsyncClient(base_url=srv.base, timeout=HANG_S) as client:
            for delay_ms in (0, 1, 2, 5, 10, 20):
                start = asyncio.create_task(
                    _timed(
                        client,
                        "POST",
                        "/api/v1/demonstrations",
                        json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1},
                        headers=keys["operator"],
                    )  # fmt: skip
                )
                await asyncio.sleep(delay_ms / 1000)  # pacing: either outcome is checked
                code, _, dt = await _timed(
                    client, "POST", "/api/v1/safety/protective-stop", headers=keys["viewer"]
                )
                start_code, run, _ = await start
                assert code == 200
                out.append((dt, code, start_code))
                if start_code == 201:  # the run began before the e-stop: it ends faulted
                    deadline = time.monotonic() + HANG_S * 2
                    while time.monotonic() < deadline:
                        got = (
                            await client.get(f"/api/v1/runs/{run['id']}", headers=keys["viewer"])
                        ).json()
                        if got["status"] != "recording":
                            break
                        await asyncio.sleep(0.05)
                    assert got["status"] == "faulted", got
                else:
                    assert start_code == 409, run  # refused: the e-stop came first or in between
                state = await _wait_idle(client, keys)
                assert state["tripped"] is None
        return out

    out = asyncio.run(main())
    lat = [dt * 1e3 for dt, _, _ in out]
    print(f"\ne-stop while a start is in flight: {', '.join(f'{v:.1f}' for v in lat)} ms")
    if any(sc == 201 for _, _, sc in out):
        _check_records(srv, after=cell.last_run)
