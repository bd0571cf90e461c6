"""`polishcell bench loop`: how well the cell process keeps its deadlines while the server is
loaded, and how fast a STOP takes effect.

The server runs in its own process (`polishcell serve`, live pacing, the cell process's real-time
set-up at its default) while this process plays the load for a window of `minutes`:

- `idle`: only a demonstration with the virtual expert, which keeps the robot moving all along
  (restarted whenever it ends);
- `clients`: that, plus 50 telemetry websocket clients and 50 REST requests a second (the
  server's bounds on sockets per key and in all are raised for the run to let them all in);
- `full`: that, plus two training jobs started as the window opens (on two short demonstrations
  recorded before it) and a flood of 200 concurrent requests with a wrong API key, repeated
  through the window (the server holds each refusal a while: that holding is the load).

The cell's own figures come from the cell process (`POST /api/v1/cell/timing/window` as the window
opens, `GET /api/v1/cell/timing` as it closes): each tick's start error against its deadline, late
and skipped ticks, the sensor data's age, the real-time set-up it got. The STOP is pressed several
times over the window while the robot moves (reset and the demonstration restarted in between):
its latency is measured from the client (the round trip of
`POST /api/v1/safety/protective-stop`, which answers once the cell has taken it) and inside the
cell (ticks from taking it to the first zero command). What the host stole from this machine's
CPUs comes from /proc/stat.

A server from before the cell process (`repo`, another checkout) has no timing route: its run
reports what `GET /api/v1/cell` says (achieved rate, late ticks, lag, real-time factor) and null
where the cell's own figures would be. Targets are reported as met or not; nothing fails.
"""

from __future__ import annotations

import asyncio
import statistics
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from bench.serving import at_rate, served, telemetry

LOADS = ("idle", "clients", "full")
# The longest demonstration the route takes (cycles <= 100: a quarter of an hour of cell time);
# the bench starts another whenever one ends.
DEMO = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 100}
RECORDED = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1}
WRONG_KEY = "not-a-key-of-this-server"
POLL_S = 0.05  # how often a condition on the server is read again
MOVING_WAIT_S = 20.0  # a demonstration restarted after a STOP reaches the surface well within this
ANSWER_WAIT_S = 10.0  # a STOP's figures, a reset, a demonstration's start
RECORD_WAIT_S = 180.0  # one short demonstration recorded before the window
FIRST_FRAME_WAIT_S = 60.0
TRAINING_START_S = 120.0
STOP_EVERY_S = 6.0  # the window's length per STOP, at the least

# The targets at 500 Hz under `full` (reported for every run; `applies` says whether this run is
# the one they are set for).
TARGET_LATE_PCT = 0.1
TARGET_P99_US = 500.0
TARGET_STOP_TICKS = 2
TARGET_FPS = 25.0

STOP_PATH = "/api/v1/safety/protective-stop"
OLD_STOP_PATH = "/api/v1/safety/estop"  # its path before, which older servers have


@dataclass(frozen=True)
class CpuTimes:
    """The `cpu` line of /proc/stat, in clock ticks: all of it, and what the host stole."""

    total: int
    steal: int


def parse_cpu_line(text: str) -> CpuTimes:
    """The aggregate `cpu` line of a /proc/stat text. Its columns are user, nice, system, idle,
    iowait, irq, softirq, steal, guest, guest_nice; guest time is already counted in user and
    nice, so the total leaves the last two out."""
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "cpu":
            values = [int(v) for v in parts[1:]]
            steal = values[7] if len(values) > 7 else 0
            return CpuTimes(total=sum(values[:8]), steal=steal)
    raise ValueError("no aggregate cpu line in /proc/stat")


def read_cpu() -> CpuTimes | None:
    try:
        return parse_cpu_line(Path("/proc/stat").read_text())
    except (OSError, ValueError):  # not Linux
        return None


def steal_fraction(before: CpuTimes | None, after: CpuTimes | None) -> float | None:
    """The share of all CPU time between two readings that the host stole; None if unknown."""
    if before is None or after is None or after.total <= before.total:
        return None
    return (after.steal - before.steal) / (after.total - before.total)


def _utc(text: str) -> datetime:
    """An ISO time from the API; one without a zone is UTC, as the server stores it."""
    at = datetime.fromisoformat(text.replace("Z", "+00:00"))
    return at if at.tzinfo is not None else at.replace(tzinfo=UTC)


def _met(value: float | None, limit: float, below: bool = True) -> bool | None:
    if value is None:
        return None
    return value <= limit if below else value >= limit


def targets(res: dict[str, Any]) -> dict[str, Any]:
    """Each target with the run's value and whether it was met (None: not measured)."""
    late = res["late"]["percent"]
    p99 = None if res["period_error_us"] is None else res["period_error_us"]["p99"]
    stop_ticks = res["stop"]["cell_ticks_max"]
    fps = res["telemetry"]["fps_min"]
    return {
        "applies": res["control_hz"] == 500.0 and res["load"] == "full",
        "late_pct": {"limit": TARGET_LATE_PCT, "value": late, "met": _met(late, TARGET_LATE_PCT)},
        "period_error_p99_us": {"limit": TARGET_P99_US, "value": p99, "met": _met(p99, 500.0)},
        "stop_ticks": {
            "limit": TARGET_STOP_TICKS,
            "value": stop_ticks,
            "met": _met(stop_ticks, TARGET_STOP_TICKS),
        },
        "telemetry_fps_min": {
            "limit": TARGET_FPS,
            "value": fps,
            "met": _met(fps, TARGET_FPS, below=False),
        },
    }


@dataclass
class _Load:
    """What the clients saw, counted from the window's start."""

    frames: list[int]
    frames_at_open: list[int] = field(default_factory=list)
    ws_refused: dict[int, str] = field(default_factory=dict)  # client → why it ended early
    rest_ms: list[float] = field(default_factory=list)
    rest_errors: int = 0
    flood: Counter[str] = field(default_factory=Counter)
    demos_started: int = 0
    demo_refusals: Counter[str] = field(default_factory=Counter)  # by status
    demo_refused_why: str = ""
    faults_reset: list[str] = field(default_factory=list)  # trips the bench did not cause


async def _wait_for(
    what: str,
    check: Callable[[], Awaitable[bool]],
    timeout_s: float,
    notes: list[str],
    poll_s: float = POLL_S,
) -> bool:
    """Read a condition on the server until it holds; once `timeout_s` is over, False and a note
    (never an exception), so that a bench reports what it got."""
    deadline = time.monotonic() + timeout_s
    while True:
        if await check():
            return True
        if time.monotonic() > deadline:
            notes.append(f"gave up waiting {timeout_s:g} s for {what}")
            return False
        await asyncio.sleep(poll_s)


async def _bench(
    base: str,
    key: str,
    load: str,
    window_s: float,
    n_ws: int,
    rps: float,
    flood: int,
    stops: int,
) -> dict[str, Any]:
    import httpx
    import websockets

    headers = {"X-API-Key": key}
    clients_on = load in ("clients", "full")
    n_ws = n_ws if clients_on else 0
    got = _Load(frames=[0] * n_ws)
    done = asyncio.Event()  # the window is over: every load stops
    demo_lock = asyncio.Lock()  # a STOP's press-reset-restart and the demonstration keeper
    notes: list[str] = []

    # Separate pools: the STOP and the timing reads never queue behind the REST load or the
    # flood's held connections.
    ctl = httpx.AsyncClient(base_url=base, headers=headers, timeout=30)
    rest = httpx.AsyncClient(base_url=base, headers=headers, timeout=10)
    bad = httpx.AsyncClient(
        base_url=base,
        headers={"X-API-Key": WRONG_KEY},
        timeout=60,
        limits=httpx.Limits(max_connections=max(flood, 1), max_keepalive_connections=flood),
    )

    async def cell() -> dict[str, Any]:
        r = await ctl.get("/api/v1/cell")
        r.raise_for_status()
        body: dict[str, Any] = r.json()
        return body

    async def start_demo(body: dict[str, Any]) -> int | None:
        """Start a demonstration; the cell refuses (409) until the last run's end is written
        and the cell is idle, so a refusal is tried again for a while."""
        result: list[int] = []

        async def started() -> bool:
            try:
                r = await ctl.post("/api/v1/demonstrations", json=body)
            except httpx.HTTPError as exc:
                got.demo_refusals[type(exc).__name__] += 1
                return False
            if r.status_code == 201:
                result.append(int(r.json()["id"]))
                return True
            # Expected while the last run's end is written: counted, with the last reason.
            got.demo_refusals[str(r.status_code)] += 1
            got.demo_refused_why = r.text[:200]
            return False

        if await _wait_for("a demonstration to start", started, ANSWER_WAIT_S, notes):
            got.demos_started += 1
            return result[0]
        return None

    async def moving() -> bool:
        try:
            c = await cell()
        except httpx.HTTPError:
            return False
        return bool(c["mode"] == "demonstration" and c["in_contact"])

    async def recover() -> None:
        """Keep the cell moving: a demonstration that ended is started again, and a fault the
        bench did not cause (its STOPs hold the lock, which the callers hold) is reset first, as
        an operator would, so that the load goes on."""
        c = await cell()
        if c["mode"] == "fault":
            got.faults_reset.append(str(c["tripped"]))
            r = await ctl.post("/api/v1/safety/reset")
            if r.status_code != 200:
                notes.append(f"reset of a fault: {r.status_code} {r.text[:160]}")
                return
            c = await cell()
        if c["mode"] == "idle" and not done.is_set():
            await start_demo(DEMO)

    async def moving_again() -> bool:
        # While a STOP holds the lock the keeper waits: the cell is kept moving from here.
        try:
            await recover()
        except httpx.HTTPError:
            return False
        return await moving()

    async def keep_demo() -> None:
        # A STOP's own press, reset and restart hold the lock, so the two never race.
        while not done.is_set():
            async with demo_lock:
                try:
                    await recover()
                except httpx.HTTPError as exc:
                    notes.append(f"demonstration keeper: {exc!r}")
            try:
                await asyncio.wait_for(done.wait(), 0.5)
            except TimeoutError:
                pass

    async def ws_client(i: int) -> None:
        def on_frame(rows: np.ndarray) -> None:
            got.frames[i] += 1

        try:
            await telemetry(ctl, base, done, on_frame)
        except (OSError, KeyError, httpx.HTTPError, websockets.WebSocketException) as exc:
            if not done.is_set():
                got.ws_refused[i] = repr(exc)

    async def one_rest() -> None:
        t0 = time.perf_counter()
        try:
            r = await rest.get("/api/v1/cell")
            got.rest_errors += r.status_code != 200
        except httpx.HTTPError:  # a timeout counts, at its full wait
            got.rest_errors += 1
        got.rest_ms.append((time.perf_counter() - t0) * 1e3)

    async def flood_worker() -> None:
        while not done.is_set():
            try:
                r = await bad.get("/api/v1/cell")
                got.flood[str(r.status_code)] += 1
            except httpx.HTTPError as exc:
                got.flood[type(exc).__name__] += 1

    async def timing(path: str, post: bool = False) -> dict[str, Any] | None:
        r = await (ctl.post(path) if post else ctl.get(path))
        if r.status_code in (404, 405):  # a server from before the cell process
            return None
        r.raise_for_status()
        body: dict[str, Any] = r.json()
        return body

    async def timing_or_why(path: str, post: bool = False) -> tuple[dict[str, Any] | None, str]:
        """The cell's timing, or why there is none: no such route (an older server), or no
        answer (a cell that was lost answers 409; a server that hangs, not at all)."""
        try:
            body = await timing(path, post)
        except httpx.HTTPStatusError as exc:
            return None, f"{path}: {exc.response.status_code} {exc.response.text[:200]}"
        except httpx.HTTPError as exc:
            return None, f"{path}: {exc!r}"
        return body, "" if body is not None else "no /cell/timing on this server"

    async def safety_events(since: datetime) -> dict[str, Any] | None:
        """The safety log since `since`: how many of each reason, and the cell processes that
        ended (the server lost its cell: a reset then starts a new one)."""
        try:
            r = await ctl.get("/api/v1/safety/events", params={"limit": 1000})
            r.raise_for_status()
            rows = r.json()
        except (httpx.HTTPError, ValueError) as exc:
            notes.append(f"GET /api/v1/safety/events: {exc!r}")
            return None
        mine = [e for e in rows if _utc(e["at"]) >= since]
        return {
            "reasons": dict(Counter(e["reason"] for e in mine)),
            "cell_ended": [
                e["detail"] for e in mine if e["detail"].startswith("the cell process ended")
            ],
        }

    async def health() -> dict[str, Any] | None:
        try:
            r = await ctl.get("/api/v1/health")
            loop: dict[str, Any] = r.json()["loop"]
            return {"status": r.status_code, **loop}
        except (httpx.HTTPError, ValueError, KeyError) as exc:
            notes.append(f"GET /api/v1/health: {exc!r}")
            return None

    async def press(k: int, t_open: float) -> dict[str, Any]:
        """One STOP while the robot moves, its two latencies, then reset and move again."""
        out: dict[str, Any] = {
            "at_s": None,
            "moving": False,
            "status": None,
            "client_ms": None,
            "cell_ticks": None,
            "restarted": False,
        }
        async with demo_lock:
            try:
                out["moving"] = await _wait_for(
                    "the robot to move", moving_again, MOVING_WAIT_S, notes
                )
                before, _ = await timing_or_why("/api/v1/cell/timing")
                taken0 = None if before is None else before["stop"]["taken"]
                t0 = time.perf_counter()
                out["at_s"] = round(t0 - t_open, 3)
                r = await ctl.post(STOP_PATH)
                if r.status_code == 404:  # a server from before the stop had its name
                    t0 = time.perf_counter()
                    r = await ctl.post(OLD_STOP_PATH)
                out["client_ms"] = (time.perf_counter() - t0) * 1e3
                out["status"] = r.status_code

                async def cell_took_it() -> bool:
                    t, _ = await timing_or_why("/api/v1/cell/timing")
                    if t is None:
                        return False
                    s = t["stop"]
                    if s["taken"] != taken0 and s["ticks_to_zero_command"] is not None:
                        out["cell_ticks"] = int(s["ticks_to_zero_command"])
                        return True
                    return False

                if taken0 is not None:
                    await _wait_for("the STOP's figures", cell_took_it, ANSWER_WAIT_S, notes)
                reset = await ctl.post("/api/v1/safety/reset")
                if reset.status_code != 200:
                    notes.append(
                        f"reset after STOP {k + 1}: {reset.status_code} {reset.text[:160]}"
                    )
                out["restarted"] = await start_demo(DEMO) is not None
            except httpx.HTTPError as exc:
                out["error"] = repr(exc)
        return out

    presses: list[dict[str, Any]] = []

    async def press_stops(t_open: float) -> None:
        # Spread over the window, the last one near its end.
        for k in range(stops):
            at = t_open + window_s * (k + 0.9) / stops
            await asyncio.sleep(max(0.0, at - time.perf_counter()))
            if time.perf_counter() > t_open + window_s:
                # The presses before took so long that the window is over: it is not stretched.
                notes.append(f"{stops - k} STOP(s) not pressed: the window was over")
                return
            presses.append(await press(k, t_open))

    training: dict[str, Any] = {
        "demonstrations": [],
        "started": [],
        "start_ms": [],
        "refused": [],
        "end": [],
    }

    async def start_training() -> None:
        # A task of its own: a start can take long on a loaded server (it records the run and
        # spawns its process), and the rest of the window's load begins meanwhile.
        ids = [d["id"] for d in training["demonstrations"] if d["status"] == "completed"]
        for _ in range(2):
            t0 = time.perf_counter()
            try:
                r = await ctl.post(
                    "/api/v1/training-runs", json={"run_ids": ids}, timeout=TRAINING_START_S
                )
            except httpx.HTTPError as exc:
                training["refused"].append(f"no answer in {TRAINING_START_S:g} s: {exc!r}")
                continue
            training["start_ms"].append((time.perf_counter() - t0) * 1e3)
            if r.status_code == 202:
                training["started"].append(int(r.json()["id"]))
            else:
                training["refused"].append(f"{r.status_code}: {r.text[:300]}")

    tasks: list[asyncio.Task[Any]] = []
    try:
        info0 = await cell()
        if load == "full":
            # Training needs completed demonstrations: two short ones, recorded before the window.
            for _ in range(2):
                rid = await start_demo(RECORDED)
                if rid is None:
                    continue

                seen = ["recording"]  # the run's status as last read

                async def recorded(rid: int = rid, seen: list[str] = seen) -> bool:
                    try:
                        r = await ctl.get(f"/api/v1/runs/{rid}")
                    except httpx.HTTPError:
                        return False
                    if r.status_code == 200:
                        seen[0] = r.json()["status"]
                    return seen[0] != "recording"

                await _wait_for("a short demonstration", recorded, RECORD_WAIT_S, notes, 0.5)
                training["demonstrations"].append({"id": rid, "status": seen[0]})
        tasks.append(asyncio.create_task(keep_demo()))
        await _wait_for("the robot to move", moving, MOVING_WAIT_S, notes)
        tasks += [asyncio.create_task(ws_client(i)) for i in range(n_ws)]

        async def all_streaming() -> bool:
            return all(f > 0 or i in got.ws_refused for i, f in enumerate(got.frames))

        await _wait_for(
            "every telemetry client's first frame", all_streaming, FIRST_FRAME_WAIT_S, notes
        )

        # The window. Each reading on the server is timed at its request's midpoint.
        cpu0 = read_cpu()
        wall_open = datetime.now(UTC)
        t = time.perf_counter()
        cell0: dict[str, Any] | None = None
        try:
            cell0 = await cell()
        except httpx.HTTPError as exc:
            notes.append(f"GET /api/v1/cell at the window's start: {exc!r}")
        t_cell0 = (t + time.perf_counter()) / 2
        t_open0 = time.perf_counter()
        start, why_start = await timing_or_why("/api/v1/cell/timing/window", post=True)
        t_open1 = time.perf_counter()
        t_open = (t_open0 + t_open1) / 2
        got.frames_at_open = list(got.frames)
        if clients_on:
            tasks.append(asyncio.create_task(at_rate(rps, done, one_rest)))
        if load == "full":
            tasks.append(asyncio.create_task(start_training()))
            tasks += [asyncio.create_task(flood_worker()) for _ in range(flood)]
        stopper = asyncio.create_task(press_stops(t_open))
        tasks.append(stopper)
        await asyncio.sleep(max(0.0, t_open + window_s - time.perf_counter()))
        # The last STOP, pressed near the end, finishes inside the window; each of its waits is
        # bounded, and so is this.
        await asyncio.wait({stopper}, timeout=MOVING_WAIT_S + 4 * ANSWER_WAIT_S)
        if not stopper.done():
            notes.append(f"the STOPs did not finish with the window: {len(presses)} pressed")
        t_close0 = time.perf_counter()
        end, why_end = await timing_or_why("/api/v1/cell/timing")
        t_close1 = time.perf_counter()
        t_close = (t_close0 + t_close1) / 2
        cpu1 = read_cpu()
        t = time.perf_counter()
        cell1: dict[str, Any] | None = None
        try:
            cell1 = await cell()
        except httpx.HTTPError as exc:
            notes.append(f"GET /api/v1/cell at the window's end: {exc!r}")
        t_cell1 = (t + time.perf_counter()) / 2
        health_end = await health()
        frames = [f - f0 for f, f0 in zip(got.frames, got.frames_at_open, strict=True)]
        rest_ms = list(got.rest_ms)
        flood_answers = dict(got.flood)
    finally:
        done.set()
        for task in tasks:
            if not task.done():
                task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    events = await safety_events(wall_open)
    for tr_id in training["started"]:
        try:
            r = await ctl.get(f"/api/v1/training-runs/{tr_id}")
            status = r.json()["status"] if r.status_code == 200 else f"http {r.status_code}"
            if status in ("running", "queued"):
                await ctl.post(f"/api/v1/training-runs/{tr_id}/cancel")  # bounded by the window
        except httpx.HTTPError as exc:
            status = repr(exc)
        training["end"].append({"id": tr_id, "status_at_window_end": status})
    for c in (ctl, rest, bad):
        await c.aclose()

    wall = t_close - t_open
    res: dict[str, Any] = {
        "control_hz": float(info0["control_hz"]),
        "load": load,
        "window_s": wall,
        "timing_route": start is not None,
    }
    if start is not None and end is None:
        notes.append(f"the cell's timing at the window's end: {why_end}")
    if start is None and why_start != "no /cell/timing on this server":
        notes.append(f"the cell's timing at the window's start: {why_start}")
    # A cell that was lost during the window (its server's heartbeat missed, its process gone)
    # and started anew by a reset counts its ticks from zero again: its timing then covers only
    # the new process, and the rate comes from /cell.
    replaced = bool(events and events["cell_ended"]) or (
        start is not None and end is not None and int(end["ticks"]) < int(start["ticks"])
    )
    res["cell_replaced"] = replaced
    res["safety_events"] = events
    if replaced:
        notes.append(
            "the cell process was replaced during the window: its timing covers the new one only"
        )
        notes += [f"safety log: {d}" for d in (events or {}).get("cell_ended", [])]
    if start is not None and end is not None and not replaced:
        ticks = int(end["ticks"]) - int(start["ticks"])
        late = int(end["late"])
        res["rate_hz"] = ticks / wall
        # The cell counted somewhere inside each request's round trip: the rate lies within these.
        res["rate_hz_bounds"] = [ticks / (t_close1 - t_open0), ticks / (t_close0 - t_open1)]
        res["rate_from"] = "cell/timing ticks over the window"
        res["ticks"] = ticks
        res["period_error_us"] = {
            "p50": end["p50_us"],
            "p99": end["p99_us"],
            "p999": end["p999_us"],
            "max": end["max_us"],
        }
        res["late"] = {"count": late, "percent": 100.0 * late / ticks if ticks else None}
        res["skipped"] = int(end["skipped"])
        age = end["sensor_age"]
        res["sensor_age_us"] = {
            "ticks": int(age["ticks"]),
            "p50": age["p50_us"],
            "p99": age["p99_us"],
            "p999": age["p999_us"],
            "max": age["max_us"],
        }
        res["realtime"] = end["realtime"]
        res["python_threads"] = end.get("python_threads")  # in the cell process
        res["stop_at_window_end"] = end["stop"]
    else:
        res["rate_hz"] = None if cell1 is None else float(cell1["loop_hz"])
        res["rate_hz_bounds"] = None
        res["rate_from"] = "cell loop_hz"
        res["ticks"] = None
        res["period_error_us"] = None
        res["late"] = {"count": None, "percent": None}
        res["skipped"] = None
        res["sensor_age_us"] = None
        res["realtime"] = None
        res["python_threads"] = None
        res["stop_at_window_end"] = None
        if replaced and end is not None:
            res["new_cell_timing"] = end
    if replaced:
        cell0 = None  # the counts and the cell time started again with the new process
    res["cell"] = (
        None
        if cell1 is None
        else {
            "loop_hz": cell1["loop_hz"],
            "late_ticks": None if cell0 is None else cell1["late_ticks"] - cell0["late_ticks"],
            "lag_p99_ms": cell1["lag_p99_ms"],
            "rtf": cell1["rtf"],
            "sim_over_wall": None
            if cell0 is None
            else (cell1["t_s"] - cell0["t_s"]) / (t_cell1 - t_cell0),
            "mode": cell1["mode"],
            "tripped": cell1["tripped"],
        }
    )
    # A cell the server lost (its heartbeat missed, the process gone) says so here.
    res["health_at_end"] = health_end
    res["steal_fraction"] = steal_fraction(cpu0, cpu1)
    client_ms = [p["client_ms"] for p in presses if p["client_ms"] is not None]
    cell_ticks = [p["cell_ticks"] for p in presses if p["cell_ticks"] is not None]
    res["stop"] = {
        "planned": stops,
        "presses": presses,
        "client_ms_max": max(client_ms) if client_ms else None,
        "cell_ticks_max": max(cell_ticks) if cell_ticks else None,
    }
    fps = [f / wall for f in frames]
    res["telemetry"] = {
        "clients": n_ws,
        "fps": fps,
        "fps_min": min(fps) if fps else None,
        "fps_median": statistics.median(fps) if fps else None,
        "refused": [f"client {i}: {why}" for i, why in sorted(got.ws_refused.items())],
    }
    lat = np.asarray(rest_ms)
    res["rest"] = {
        "rps": rps if clients_on else 0.0,
        "requests": int(lat.size),
        "errors": got.rest_errors,
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
    }
    res["flood"] = {
        "concurrent": flood if load == "full" else 0,
        "answers": flood_answers,
    }
    res["training"] = training if load == "full" else None
    res["demonstrations_started"] = got.demos_started
    res["demonstration_refusals"] = dict(got.demo_refusals)
    res["demonstration_refused_last"] = got.demo_refused_why or None
    res["faults_reset"] = got.faults_reset
    res["notes"] = notes
    res["targets"] = targets(res)
    return res


def _fmt(v: float | None, spec: str = ".1f") -> str:
    return "n/a" if v is None else format(v, spec)


def _text(res: dict[str, Any], repo: str | None) -> str:
    pe = res["period_error_us"]
    late = res["late"]
    stop = res["stop"]
    tel = res["telemetry"]
    rt = res["realtime"]
    tg = res["targets"]
    cell = res["cell"]
    age = res["sensor_age_us"]
    steal = None if res["steal_fraction"] is None else 100.0 * res["steal_fraction"]

    def verdict(name: str) -> str:
        met = tg[name]["met"]
        return "n/a" if met is None else ("met" if met else "NOT met")

    cell_ticks = [p["cell_ticks"] for p in stop["presses"]]
    client_ms = ", ".join(_fmt(p["client_ms"]) for p in stop["presses"])
    lines = [
        f"cell at {res['control_hz']:g} Hz under load {res['load']!r} for {res['window_s']:.0f} s"
        + (f" (server of {repo})" if repo else ""),
        f"rate: {_fmt(res['rate_hz'])} Hz ({res['rate_from']})"
        + ("" if cell is None else f"; sim/wall {_fmt(cell['sim_over_wall'], '.3f')}"),
        "period error: "
        + (
            "n/a"
            if pe is None
            else f"p50 {pe['p50']:.0f} µs, p99 {pe['p99']:.0f} µs, p99.9 {pe['p999']:.0f} µs, "
            f"max {pe['max']:.0f} µs"
        ),
        f"late ticks: {late['count'] if late['count'] is not None else 'n/a'} "
        f"({_fmt(late['percent'], '.3f')} %), skipped {res['skipped']}"
        + (
            ""
            if cell is None
            else f"; /cell: {_fmt(cell['late_ticks'], 'd')} late, lag p99 "
            f"{cell['lag_p99_ms']:.1f} ms, rtf {cell['rtf']:.3f}"
        ),
        f"CPU stolen by the host: {_fmt(steal, '.2f')} %",
        "sensor age: "
        + (
            "n/a"
            if age is None
            else f"p50 {age['p50']:.0f} µs, p99 {age['p99']:.0f} µs, max {age['max']:.0f} µs"
        ),
        f"STOP x{len(stop['presses'])}: in the cell {cell_ticks} ticks (max "
        f"{stop['cell_ticks_max']}); from the client {client_ms} ms (max "
        f"{_fmt(stop['client_ms_max'])} ms)",
        f"telemetry: {tel['clients']} clients, frames/s min {_fmt(tel['fps_min'])}, median "
        f"{_fmt(tel['fps_median'])}"
        + (f", {len(tel['refused'])} refused" if tel["refused"] else ""),
        "real-time: "
        + (
            "n/a"
            if rt is None
            else f"{rt['policy']} prio {rt['priority']}, cpus {rt['cpus']}, rttime "
            f"{rt['rttime_us']} µs, gc {rt['gc']}, BLAS threads {rt['blas_threads']}"
            + (f", warnings: {'; '.join(rt['warnings'])}" if rt["warnings"] else "")
        ),
        f"targets (set for 500 Hz under 'full'{'' if tg['applies'] else '; not this run'}): "
        f"late <= {TARGET_LATE_PCT} % {verdict('late_pct')}, p99 <= {TARGET_P99_US:.0f} µs "
        f"{verdict('period_error_p99_us')}, STOP <= {TARGET_STOP_TICKS} ticks "
        f"{verdict('stop_ticks')}, telemetry >= {TARGET_FPS:.0f} frames/s "
        f"{verdict('telemetry_fps_min')}",
    ]
    if res["training"] is not None:
        tr = res["training"]
        lines.append(
            f"training: {len(tr['started'])} started"
            + (f", refused: {'; '.join(tr['refused'])}" if tr["refused"] else "")
        )
    h = res["health_at_end"]
    if h is not None and (h["status"] != 200 or h.get("last_failure")):
        lines.append(f"health at the end: {h['status']}, {h.get('last_failure')}")
    lines += [f"note: {n}" for n in res["notes"]]
    return "\n".join(lines)


def run(
    control_hz: float = 500.0,
    load: str = "idle",
    minutes: float = 2.0,
    repo: str | Path | None = None,
    n_ws: int = 50,
    rps: float = 50.0,
    flood: int = 200,
    stops: int = 5,
) -> dict[str, Any]:
    """One window of `minutes` under `load`; `repo`, another checkout's server to measure. The
    counts after `repo` are the load's sizes (smaller in a test)."""
    if load not in LOADS:
        raise ValueError(f"load must be one of {LOADS}, got {load!r}")
    if not minutes > 0:
        raise ValueError(f"minutes must be positive, got {minutes}")
    if stops < 1:
        raise ValueError(f"stops must be at least 1, got {stops}")
    # Each STOP is a press, a reset and a demonstration that has to reach the surface again
    # (a few seconds of cell time): a short window holds fewer of them, or it would stretch.
    stops = min(stops, max(1, int(minutes * 60.0 / STOP_EVERY_S)))
    # Each telemetry client holds a socket on the one admin key: the bounds must let all in.
    ws = str(max(n_ws + 8, 32))
    with served(
        cwd=repo,
        control_hz=f"{control_hz:g}",
        pacing="live",
        ws_clients_max=ws,
        ws_clients_per_key=ws,
    ) as srv:
        res = asyncio.run(_bench(srv.base, srv.key, load, minutes * 60.0, n_ws, rps, flood, stops))
    res["repo"] = None if repo is None else str(Path(repo).resolve())
    res["text"] = _text(res, res["repo"])
    return res
