"""`polishcell bench soak`: the server as a shop floor meets it for a while, and what it kept.

The server runs in its own process (`polishcell serve`, live pacing, a fresh SQLite file) with the
cell recording virtual-expert demonstrations back to back (a new one when the last ends). This
process plays, for `seconds` of wall time:

- `clients` dashboards as the console is one: signed in with an API key for a session cookie,
  then a single-use ticket for each socket, `/ws/telemetry` (every frame decoded, frames lost by
  their sequence number counted) and `/ws/events`, each reconnecting with a fresh ticket if lost;
- an MES polling at `rps` requests a second, open loop (it does not wait for an answer before the
  next request), in turn GET /api/v1/cell, /runs, /work-orders, /alarms and /health;
- every 5 s, the server's resident memory (psutil if installed, else /proc/PID/status) and the
  loop's own lag p99 over its last ~10 s (GET /api/v1/cell). Memory is judged flat on its growth
  over the last half of the soak (the live loop makes its tick ring resident as it starts, so the
  ring adds nothing as it fills).

Then every run recorded during the soak is read back from the database: its chunks numbered
0..n-1 with no gap, its rows consecutive ticks (t_s spacing 1/rate), its n_samples the rows stored.
It prints the figures and the targets, each PASS or FAIL.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.serving import served

DEMONSTRATION = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 2}
MES_ROUTES = (
    "/api/v1/cell",
    "/api/v1/runs",
    "/api/v1/work-orders",
    "/api/v1/alarms",
    "/api/v1/health",
)
SAMPLE_EVERY_S = 5.0
SLICE_S = 10.0  # REST latency is also given per slice of this length
LAG_WINDOW_S = 10.0  # what the server's lag p99 covers (its last 2000 wakes, one per ~5 ms)
REST_P99_TARGET_MS = 100.0
LAG_P99_TARGET_MS = 20.0
RSS_FLAT_FRACTION = 0.02  # "flat": over the last half, growth within 2 % of the RSS at the middle
CONNECT_TIMEOUT_S = 30.0  # every dashboard's two sockets open before the soak's clock starts
ANSWER_TIMEOUT_S = 10.0  # an MES request unanswered this long counts as no answer (status 0)
END_TIMEOUT_S = 60.0  # the figures read at the end wait this long


def rss_bytes(pid: int) -> int:
    """Resident memory of process `pid` (bytes)."""
    try:
        import psutil
    except ImportError:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024  # kB
        raise RuntimeError(f"no VmRSS for process {pid}") from None
    return int(psutil.Process(pid).memory_info().rss)


@dataclass
class _Dashboard:
    frames: int = 0
    ticks: int = 0
    frames_lost: int = 0  # gaps in the telemetry frames' sequence numbers (its queue dropped them)
    ticks_dropped: int = 0  # ticks the hub itself could not read in time (in the frames)
    events: int = 0
    reconnects: int = 0


@dataclass
class _Tally:
    statuses: Counter[int] = field(default_factory=Counter)  # every answer; 0: none in time
    failed: Counter[str] = field(default_factory=Counter)  # "status method path" of non-2xx
    mes_s: list[float] = field(default_factory=list)
    mes_sent_s: list[float] = field(default_factory=list)  # when each was sent, s since start
    mes_route_s: dict[str, list[float]] = field(default_factory=dict)
    cell_lag_ms: list[float] = field(default_factory=list)  # lag_ms of each MES /cell answer
    # (s since start, the loop's lag p99 over its last ~10 s of wakes) at each sample
    lag_windows_ms: list[tuple[float, float]] = field(default_factory=list)
    # (s since start, the server's resident bytes)
    rss: list[tuple[float, int]] = field(default_factory=list)
    dashboards: list[_Dashboard] = field(default_factory=list)
    runs_started: list[int] = field(default_factory=list)
    starts_refused: int = 0  # 409: the cell still busy ending the last run (retried)
    resets: int = 0


async def _soak(base: str, key: str, pid: int, seconds: float, clients: int, rps: float) -> dict:
    import httpx
    import msgpack
    import websockets

    from app.services.telemetry import unpack_frame

    tally = _Tally(dashboards=[_Dashboard() for _ in range(clients)])
    stop = asyncio.Event()
    opened: set[tuple[int, str]] = set()  # (dashboard, path) of the sockets open at least once
    all_open = asyncio.Event()
    ws_base = base.replace("http", "ws", 1)

    def answered(r: httpx.Response) -> httpx.Response:
        tally.statuses[r.status_code] += 1
        if not 200 <= r.status_code < 300:
            tally.failed[f"{r.status_code} {r.request.method} {r.request.url.path}"] += 1
        return r

    async def ask(method: str, url: str, **kw: Any) -> httpx.Response | None:
        """An MES request, its answer counted by status; None (status 0) for no answer."""
        try:
            return answered(await mes.request(method, url, **kw))
        except httpx.HTTPError:
            tally.statuses[0] += 1
            return None

    async with httpx.AsyncClient(
        base_url=base, headers={"X-API-Key": key}, timeout=ANSWER_TIMEOUT_S
    ) as mes:

        async def sockets(web: httpx.AsyncClient, path: str, d: _Dashboard, i: int) -> None:
            last_seq: int | None = None
            first = True
            while not stop.is_set():
                if not first:
                    d.reconnects += 1
                    await asyncio.sleep(0.25)
                first = False
                try:
                    r = answered(await web.post("/api/v1/ws-ticket"))
                    if r.status_code != 200:
                        continue
                    url = f"{ws_base}{path}?ticket={r.json()['ticket']}"
                    async with websockets.connect(url, max_size=2**24) as ws:
                        opened.add((i, path))
                        if len(opened) == 2 * clients:
                            all_open.set()
                        while not stop.is_set():
                            try:
                                data = await asyncio.wait_for(ws.recv(), timeout=1.0)
                            except TimeoutError:
                                continue
                            if not isinstance(data, bytes):
                                continue  # the server sends binary frames only
                            if path == "/ws/events":
                                msgpack.unpackb(data)
                                d.events += 1
                                continue
                            msg, rows = unpack_frame(data)
                            seq = int(msg["seq"])
                            if last_seq is not None and seq > last_seq + 1:
                                d.frames_lost += seq - last_seq - 1
                            last_seq = seq
                            d.frames += 1
                            d.ticks += int(rows.shape[0])
                            d.ticks_dropped += int(msg.get("dropped_ticks", 0))
                except (httpx.HTTPError, websockets.ConnectionClosed, OSError):
                    pass  # lost: counted as a reconnect on the next turn

        async def dashboard(d: _Dashboard, i: int) -> None:
            # As the console: an API key for a session cookie, then tickets by that cookie.
            async with httpx.AsyncClient(base_url=base, timeout=ANSWER_TIMEOUT_S) as web:
                r = answered(await web.post("/api/v1/session", json={"api_key": key}))
                if r.status_code != 200:
                    raise RuntimeError(f"signing in was refused: {r.status_code} {r.text}")
                await asyncio.gather(
                    sockets(web, "/ws/telemetry", d, i), sockets(web, "/ws/events", d, i)
                )

        async def poll(t_start: float) -> None:
            pending: set[asyncio.Task[None]] = set()

            async def one(route: str) -> None:
                t0 = time.perf_counter()
                r = await ask("GET", route)
                dt = time.perf_counter() - t0
                tally.mes_s.append(dt)
                tally.mes_sent_s.append(t0 - t_start)
                tally.mes_route_s.setdefault(route, []).append(dt)
                if r is not None and r.status_code == 200 and route == "/api/v1/cell":
                    tally.cell_lag_ms.append(float(r.json()["lag_ms"]))

            next_t = time.perf_counter()
            i = 0
            while not stop.is_set():
                task = asyncio.create_task(one(MES_ROUTES[i % len(MES_ROUTES)]))
                pending.add(task)
                task.add_done_callback(pending.discard)
                i += 1
                next_t += 1.0 / rps
                await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
            await asyncio.gather(*pending, return_exceptions=True)

        async def demonstrations() -> None:
            current: int | None = None
            stopping = False
            while True:
                if current is None:
                    if stop.is_set():
                        return
                    try:
                        r = await mes.post("/api/v1/demonstrations", json=DEMONSTRATION)
                    except httpx.HTTPError:
                        tally.statuses[0] += 1
                        r = None
                    if r is None:
                        pass
                    elif r.status_code == 201:
                        tally.statuses[201] += 1
                        current = int(r.json()["id"])
                        tally.runs_started.append(current)
                    elif r.status_code == 409:  # not counted: the cell is still ending a run
                        tally.starts_refused += 1
                        cell = await ask("GET", "/api/v1/cell")
                        if cell is not None and cell.json().get("mode") == "fault":
                            await ask("POST", "/api/v1/safety/reset")  # a trip ended the run
                            tally.resets += 1
                    else:
                        answered(r)
                else:
                    if stop.is_set() and not stopping:  # the soak is over: end the run
                        await ask("POST", f"/api/v1/runs/{current}/stop")
                        stopping = True
                    run = await ask("GET", f"/api/v1/runs/{current}")
                    if run is not None and run.json()["status"] != "recording":
                        current = None
                        continue
                await asyncio.sleep(0.25)

        async def sample(t_start: float) -> None:
            while True:
                elapsed = time.perf_counter() - t_start
                cell = await ask("GET", "/api/v1/cell")
                rss = await asyncio.to_thread(rss_bytes, pid)
                if cell is not None and cell.status_code == 200:
                    state = cell.json()
                    tally.lag_windows_ms.append((elapsed, float(state["lag_p99_ms"])))
                tally.rss.append((elapsed, rss))
                if stop.is_set():
                    return
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), SAMPLE_EVERY_S)

        known = {int(r["id"]) for r in (await mes.get("/api/v1/runs")).json()}
        # The dashboards first, as the cell's screens are open before work starts: they see
        # every event of the soak.
        tasks = [asyncio.create_task(dashboard(d, i)) for i, d in enumerate(tally.dashboards)]
        opening = asyncio.create_task(all_open.wait())
        done, _ = await asyncio.wait(
            [opening, *tasks], timeout=CONNECT_TIMEOUT_S, return_when=asyncio.FIRST_COMPLETED
        )
        if not all_open.is_set():
            stop.set()
            opening.cancel()
            for task in done:
                task.result()  # a dashboard's own error
            raise RuntimeError(
                f"{2 * clients - len(opened)} dashboard sockets did not open in "
                f"{CONNECT_TIMEOUT_S:g} s"
            )
        before = (await mes.get("/api/v1/cell")).json()
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        for d in tally.dashboards:  # what they receive from here on
            d.frames = d.ticks = d.frames_lost = d.ticks_dropped = d.events = 0
        driver = asyncio.create_task(demonstrations())
        sampler = asyncio.create_task(sample(t0))
        tasks.append(asyncio.create_task(poll(t0)))
        await asyncio.sleep(seconds)
        stop.set()
        await asyncio.gather(*tasks)
        wall = time.perf_counter() - t0
        await sampler  # the last sample, at the end
        after = (await mes.get("/api/v1/cell", timeout=END_TIMEOUT_S)).json()
        await asyncio.wait_for(driver, END_TIMEOUT_S)  # the last run stopped and written
        runs = [int(r["id"]) for r in (await mes.get("/api/v1/runs", timeout=END_TIMEOUT_S)).json()]
    return {
        "tally": tally,
        "wall_s": wall,
        "before": before,
        "after": after,
        "load": (load0, os.getloadavg()[0]),
        "run_ids": sorted(set(runs) - known),
    }


def check_recordings(db_url: str, run_ids: list[int]) -> list[dict[str, Any]]:
    """What each run stored: its chunks numbered 0..n-1 with no gap, its rows consecutive ticks
    (t_s spacing 1/rate), n_samples the rows stored. One dict per run."""
    from sqlmodel import Session, col, select

    from app.db import make_engine
    from app.services import load_rows
    from app.tables import Run, SampleChunk

    engine = make_engine(db_url)
    out = []
    try:
        with Session(engine) as s:
            for run_id in run_ids:
                run = s.get(Run, run_id)
                if run is None:
                    continue
                seqs = list(
                    s.exec(
                        select(SampleChunk.seq)
                        .where(SampleChunk.run_id == run_id)
                        .order_by(col(SampleChunk.seq))
                    ).all()
                )
                rows = load_rows(s, run_id)
                period = 1.0 / run.sample_rate_hz
                dt = np.diff(rows[:, 0])
                steps = np.round(dt / period)
                out.append(
                    {
                        "run_id": run_id,
                        "status": run.status,
                        "chunks": len(seqs),
                        "chunk_gaps": len(set(range(len(seqs))) ^ set(seqs)),
                        "rows": int(len(rows)),
                        "n_samples": int(run.n_samples),
                        "missing_ticks": int(np.maximum(steps - 1, 0).sum()),
                        # a tick stored twice or out of order, or a spacing off the rate
                        "bad_steps": int(
                            ((steps < 1) | (np.abs(dt - steps * period) > 1e-9)).sum()
                        ),
                        "dropped_rows": int((run.meta or {}).get("dropped_rows", 0)),
                    }
                )
    finally:
        engine.dispose()
    return out


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _by_slice(sent_s: list[float], ms: list[float], slice_s: float) -> list[float]:
    """p99 of the requests sent in each `slice_s` of the soak, in order: does it degrade?"""
    sent, lat = np.asarray(sent_s), np.asarray(ms)
    out = []
    for k in range(int(sent.max() // slice_s) + 1 if sent.size else 0):
        m = (sent >= k * slice_s) & (sent < (k + 1) * slice_s)
        out.append(float(np.percentile(lat[m], 99)) if m.any() else float("nan"))
    return out


def _summary(res: dict[str, Any], runs: list[dict[str, Any]], clients: int, rps: float) -> dict:
    tally: _Tally = res["tally"]
    wall = res["wall_s"]
    before, after = res["before"], res["after"]
    mes_ms = [v * 1e3 for v in tally.mes_s]
    five = sum(n for code, n in tally.statuses.items() if code >= 500)
    other = {
        code: n
        for code, n in sorted(tally.statuses.items())
        if not 200 <= code < 300 and code < 500
    }
    missing = sum(
        r["missing_ticks"] + abs(r["n_samples"] - r["rows"]) + r["dropped_rows"] for r in runs
    )
    faults = sum(r["chunk_gaps"] + r["bad_steps"] for r in runs)
    (t_first, rss_first), (t_last, rss_last) = tally.rss[0], tally.rss[-1]
    middle = min(tally.rss, key=lambda p: abs(p[0] - (t_first + t_last) / 2))
    half_growth = rss_last - middle[1]
    # The windows wholly inside the soak judge it. A soak shorter than one window has none: it is
    # judged on those sampled after its start (the first one is wholly before the load began).
    inside = [w for t, w in tally.lag_windows_ms if t >= LAG_WINDOW_S]
    judged = inside or [w for _, w in tally.lag_windows_ms[1:]] or [np.nan]
    lag_p99 = float(max(judged))
    rest_p99 = _pct(mes_ms, 99)
    d = tally.dashboards
    return {
        "seconds": wall,
        "clients": clients,
        "rps": rps,
        "mes_requests": len(mes_ms),
        "mes_rps": len(mes_ms) / wall,
        "statuses": {str(k): v for k, v in sorted(tally.statuses.items())},
        "errors_5xx": five,
        "other_non_2xx": {str(k): v for k, v in other.items()},
        "non_2xx_by_route": dict(tally.failed.most_common()),
        "starts_refused_busy": tally.starts_refused,
        "resets": tally.resets,
        "runs": runs,
        "samples_missing": missing,
        "record_faults": faults,
        "rows_stored": sum(r["rows"] for r in runs),
        "rest_ms": {
            "p50": _pct(mes_ms, 50),
            "p95": _pct(mes_ms, 95),
            "p99": rest_p99,
            "max": max(mes_ms) if mes_ms else float("nan"),
        },
        "rest_p99_by_slice_ms": _by_slice(tally.mes_sent_s, mes_ms, SLICE_S),
        "rest_p99_by_route_ms": {
            route.removeprefix("/api/v1"): _pct([v * 1e3 for v in vals], 99)
            for route, vals in tally.mes_route_s.items()
        },
        "lag_p99_ms": lag_p99,
        "lag_p99_windows_ms": tally.lag_windows_ms,
        "lag_windows_judged": len(judged),
        "lag_windows_inside": bool(inside),
        "lag_seen_ms": {
            "p50": _pct(tally.cell_lag_ms, 50),
            "p99": _pct(tally.cell_lag_ms, 99),
            "max": max(tally.cell_lag_ms) if tally.cell_lag_ms else float("nan"),
            "n": len(tally.cell_lag_ms),
        },
        "late_ticks": int(after["late_ticks"] - before["late_ticks"]),
        "loop_hz": after["loop_hz"],
        "sim_over_wall": (after["t_s"] - before["t_s"]) / wall,
        "ws_fps": [x.frames / wall for x in d],
        "ws_ticks_per_s": [x.ticks / wall for x in d],
        "ws_frames_lost": sum(x.frames_lost for x in d),
        "ws_ticks_dropped": sum(x.ticks_dropped for x in d),
        "ws_events": [x.events for x in d],
        "ws_reconnects": sum(x.reconnects for x in d),
        "rss_mb": [(t, b / 2**20) for t, b in tally.rss],
        "rss_start_mb": rss_first / 2**20,
        "rss_end_mb": rss_last / 2**20,
        "rss_growth_mb": (rss_last - rss_first) / 2**20,
        "rss_last_half_growth_mb": half_growth / 2**20,
        "rss_middle_mb": middle[1] / 2**20,
        "load_average": res["load"],
        "cpus": os.cpu_count(),
        "targets": {  # name: (met, the figure it judged)
            "no 5xx": (five == 0, f"{five}"),
            "no sample missing": (missing == 0 and faults == 0 and bool(runs), f"{missing}"),
            f"REST p99 <= {REST_P99_TARGET_MS:g} ms": (
                rest_p99 <= REST_P99_TARGET_MS,
                f"{rest_p99:.1f} ms",
            ),
            f"loop lag p99 <= {LAG_P99_TARGET_MS:g} ms": (
                lag_p99 <= LAG_P99_TARGET_MS,
                f"{lag_p99:.1f} ms",
            ),
            "memory flat": (
                half_growth <= RSS_FLAT_FRACTION * middle[1],
                f"{half_growth / 2**20:+.1f} MB over the last half",
            ),
        },
    }


def _text(r: dict[str, Any]) -> str:
    def ms(v: float) -> str:
        return f"{v:.1f} ms"

    statuses = Counter({int(k): v for k, v in r["statuses"].items()})
    other = ", ".join(f"{k} x{v}" for k, v in r["other_non_2xx"].items()) or "none"
    failed_by = "; ".join(f"{k} x{v}" for k, v in r["non_2xx_by_route"].items())
    kinds = Counter(x["status"] for x in r["runs"])
    bad_runs = [
        x["run_id"]
        for x in r["runs"]
        if x["chunk_gaps"] or x["bad_steps"] or x["missing_ticks"] or x["n_samples"] != x["rows"]
    ]
    rest = r["rest_ms"]
    by_route = ", ".join(f"{k} {v:.0f}" for k, v in r["rest_p99_by_route_ms"].items())
    by_slice = ", ".join(f"{v:.0f}" for v in r["rest_p99_by_slice_ms"])
    seen = r["lag_seen_ms"]
    windows = r["lag_p99_windows_ms"]
    listing = ", ".join(f"{w:.0f}" for _, w in windows)
    which = (
        "wholly inside the soak"
        if r["lag_windows_inside"]
        else "sampled after its start (none is wholly inside a soak this short)"
    )
    fps, tps = r["ws_fps"], r["ws_ticks_per_s"]
    load = r["load_average"]
    verdicts = "; ".join(
        f"{name}: {'PASS' if ok else 'FAIL'} ({figure})"
        for name, (ok, figure) in r["targets"].items()
    )
    return "\n".join(
        [
            f"soak: {r['seconds']:.0f} s against a live cell at 500 Hz recording expert "
            f"demonstrations back to back; {r['clients']} dashboards (session cookie, a ticket per "
            f"socket, /ws/telemetry + /ws/events), an MES at {r['rps']:g} requests/s "
            f"(cell, runs, work-orders, alarms, health); load average {load[0]:.1f} -> "
            f"{load[1]:.1f} on {r['cpus']} cores (shared with whatever else runs)",
            f"HTTP: {r['errors_5xx']} 5xx of {statuses.total()} answers; other non-2xx: {other}"
            f"{f' ({failed_by})' if failed_by else ''}"
            f"{' (0 = no answer in 10 s)' if 0 in statuses else ''}; "
            f"demonstration starts refused while the cell ended the last run: "
            f"{r['starts_refused_busy']}, resets after a trip: {r['resets']}",
            f"recordings: {len(r['runs'])} run{'' if len(r['runs']) == 1 else 's'} ("
            + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
            + f"), {r['rows_stored']} rows; samples missing: {r['samples_missing']} "
            f"(chunks 0..n-1 without a gap, ticks consecutive at 1/rate, n_samples = rows; "
            f"runs that fail it: {bad_runs or 'none'})",
            f"REST (MES, {r['mes_requests']} requests, {r['mes_rps']:.1f}/s): "
            f"p50 {ms(rest['p50'])}, p95 {ms(rest['p95'])}, p99 {ms(rest['p99'])}, "
            f"max {ms(rest['max'])}; p99 by route (ms): {by_route}; p99 by {SLICE_S:g} s of the "
            f"soak (ms): {by_slice}",
            f"loop: {r['loop_hz']:.0f} Hz achieved, sim/wall {r['sim_over_wall']:.3f}; "
            f"lag p99 {ms(r['lag_p99_ms'])} (the server's p99 over its last ~10 s, worst of "
            f"{r['lag_windows_judged']} windows "
            f"{which}; every {SAMPLE_EVERY_S:g} s: {listing} ms); "
            f"{r['late_ticks']} late ticks; lag as {seen['n']} /cell "
            f"answers saw it: p50 {ms(seen['p50'])}, p99 {ms(seen['p99'])}, "
            f"max {ms(seen['max'])}",
            f"telemetry: {min(fps, default=0):.1f}-{max(fps, default=0):.1f} frames/s per "
            f"dashboard, {np.mean(tps) if tps else 0:.0f} ticks/s each, "
            f"{r['ws_frames_lost']} frames lost by seq, {r['ws_ticks_dropped']} ticks dropped, "
            f"{r['ws_reconnects']} reconnects; events: {sum(r['ws_events'])} received",
            f"memory (server RSS every {SAMPLE_EVERY_S:g} s): start {r['rss_start_mb']:.1f} MB, "
            f"end {r['rss_end_mb']:.1f} MB, growth {r['rss_growth_mb']:+.1f} MB, over the last "
            f"half {r['rss_last_half_growth_mb']:+.1f} MB (flat: within {RSS_FLAT_FRACTION:.0%} "
            f"of {r['rss_middle_mb']:.0f} MB; the tick ring is resident from the start)",
            f"targets: {verdicts}",
        ]
    )


def run(seconds: float = 60.0, clients: int = 10, rps: float = 50.0) -> dict[str, Any]:
    from app.settings import Settings

    if seconds <= 0 or clients < 1 or rps <= 0:
        raise ValueError(
            f"a soak needs seconds > 0, clients >= 1 and rps > 0, got {seconds}, {clients}, {rps}"
        )
    with tempfile.TemporaryDirectory() as data:
        db_url = Settings(data_dir=Path(data)).db_url()
        with served(data_dir=data) as srv:
            res = asyncio.run(_soak(srv.base, srv.key, srv.pid, seconds, clients, rps))
        runs = check_recordings(db_url, res["run_ids"])
    report = _summary(res, runs, clients, rps)
    report["text"] = _text(report)
    return report
