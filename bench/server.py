"""`polishcell bench server`: REST latency and telemetry frame rate under load, with the loop live.

The server runs in its own process (`polishcell serve`, live pacing, a fresh SQLite file) while
this process plays the clients: 50 REST requests a second (GET /api/v1/cell), 10 websocket
telemetry clients, and an engineer's screens on routes that read the database (the run list, the
running demonstration's samples, the safety log; each followed by GET /api/v1/health), for
`seconds`. The loop's own figures (achieved rate, lag, late ticks, real-time
factor) are read from the server at the end of the same run.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.serving import at_rate, served, telemetry


async def _load(
    base: str, key: str, seconds: float, rps: float, n_ws: int, db_rps: float
) -> dict[str, Any]:
    import httpx

    headers = {"X-API-Key": key}
    latencies: list[float] = []
    db_latencies: list[float] = []  # GET /runs and the running demonstration's samples
    health_latencies: list[float] = []
    lags: list[float] = []  # the loop's lag as each /cell answer reports it: the whole run
    errors = 0
    frames = [0] * n_ws
    ticks = [0] * n_ws
    refused: list[str] = []  # telemetry clients the server refused or dropped
    stop = asyncio.Event()

    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=10) as client:

        def counted(i: int) -> Callable[[np.ndarray], None]:
            def on_frame(rows: np.ndarray) -> None:
                frames[i] += 1
                ticks[i] += rows.shape[0]

            return on_frame

        async def one() -> None:
            nonlocal errors
            t0 = time.perf_counter()
            try:
                r = await client.get("/api/v1/cell")
            except httpx.HTTPError:  # a timeout counts, at its full wait
                latencies.append(time.perf_counter() - t0)
                errors += 1
                return
            latencies.append(time.perf_counter() - t0)
            if r.status_code != 200:
                errors += 1
            else:
                lags.append(float(r.json()["lag_ms"]))

        async def database(run_id: int) -> None:
            # An engineer's screens: the run list, the running demonstration's samples (decimated),
            # the safety log; and a health probe. Each waits for its answer.
            nonlocal errors
            urls = [
                "/api/v1/runs",
                f"/api/v1/runs/{run_id}/samples?every=25",
                "/api/v1/safety/events",
            ]

            async def timed(url: str, into: list[float]) -> None:
                nonlocal errors
                t0 = time.perf_counter()
                try:
                    r = await client.get(url)
                    errors += r.status_code != 200
                except httpx.HTTPError:
                    errors += 1
                into.append(time.perf_counter() - t0)

            i = 0
            while not stop.is_set():
                await timed(urls[i % len(urls)], db_latencies)
                await timed("/api/v1/health", health_latencies)
                i += 1
                await asyncio.sleep(1.0 / db_rps)

        # A demonstration keeps the cell busy (contact, friction, ink) during the measurement.
        demo = await client.post(
            "/api/v1/demonstrations",
            json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 20},
        )
        before = (await client.get("/api/v1/cell")).json()
        wall0 = time.perf_counter()

        async def ws_client(i: int) -> None:
            try:
                await telemetry(client, base, stop, counted(i))
            except Exception as exc:  # refused or dropped: its frames stop counting, and it is said
                refused.append(repr(exc))

        tasks = [asyncio.create_task(ws_client(i)) for i in range(n_ws)]
        tasks.append(asyncio.create_task(at_rate(rps, stop, one)))
        if db_rps > 0:
            tasks.append(asyncio.create_task(database(int(demo.json()["id"]))))
        await asyncio.sleep(seconds)
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        wall = time.perf_counter() - wall0
        after = (await client.get("/api/v1/cell")).json()
    lat = np.asarray(latencies) * 1e3
    db_lat = np.asarray(db_latencies) * 1e3
    h_lat = np.asarray(health_latencies) * 1e3

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if a.size else float("nan")

    sim = after["t_s"] - before["t_s"]
    return {
        "seconds": wall,
        "rest_requests": len(latencies),
        "rest_errors": errors,
        "rest_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "rest_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "db_requests": len(db_latencies),
        "db_p50_ms": pct(db_lat, 50),
        "db_p99_ms": pct(db_lat, 99),
        "health_p99_ms": pct(h_lat, 99),
        "health_max_ms": float(h_lat.max()) if h_lat.size else float("nan"),
        "ws_fps": [f / wall for f in frames],
        "ws_ticks_per_s": [t / wall for t in ticks],
        "ws_refused": refused,
        "sim_over_wall": sim / wall,
        "control_hz": after["control_hz"],
        "loop_hz": after["loop_hz"],
        "lag_ms": after["lag_ms"],
        "lag_p99_ms": after["lag_p99_ms"],
        "lag_sampled_ms": {
            "p50": float(np.percentile(lags, 50)) if lags else float("nan"),
            "p99": float(np.percentile(lags, 99)) if lags else float("nan"),
            "max": max(lags) if lags else float("nan"),
            "n": len(lags),
        },
        "late_ticks": after["late_ticks"] - before["late_ticks"],
        "rtf": after["rtf"],
    }


def run(
    seconds: float = 20.0,
    rps: float = 50.0,
    n_ws: int = 10,
    db_rps: float = 10.0,
    control_hz: float = 500.0,
) -> dict[str, Any]:
    # Every telemetry client holds a socket on the one admin key: the bounds must let all in.
    ws = str(max(n_ws + 8, 32))
    with served(control_hz=f"{control_hz:g}", ws_clients_max=ws, ws_clients_per_key=ws) as srv:
        res = asyncio.run(_load(srv.base, srv.key, seconds, rps, n_ws, db_rps))
    hz = res["control_hz"]  # the rate the server reports it was configured with
    fps = res["ws_fps"]
    lag = res["lag_sampled_ms"]
    res["text"] = "\n".join(
        [
            f"server live at {hz:g} Hz, a demonstration running; {n_ws} telemetry clients, "
            f"{rps:g} REST requests/s, {res['seconds']:.0f} s",
            f"REST GET /api/v1/cell: p50 {res['rest_p50_ms']:.1f} ms, "
            f"p99 {res['rest_p99_ms']:.1f} ms (target p99 <= 50 ms), "
            f"{res['rest_errors']} errors of {res['rest_requests']}",
            f"database routes (runs, samples of the running demonstration, safety log) at "
            f"{db_rps:g}/s: p50 {res['db_p50_ms']:.1f} ms, p99 {res['db_p99_ms']:.1f} ms "
            f"({res['db_requests']} requests); GET /api/v1/health p99 "
            f"{res['health_p99_ms']:.1f} ms, max {res['health_max_ms']:.1f} ms",
            f"telemetry: {min(fps):.1f}-{max(fps):.1f} frames/s per client, "
            f"{np.mean(res['ws_ticks_per_s']):.0f} ticks/s delivered per client, "
            f"{len(res['ws_refused'])} clients refused or dropped",
            f"loop: {res['loop_hz']:.0f} Hz achieved (target {hz:g}), "
            f"sim/wall {res['sim_over_wall']:.3f} (target within 1 %), "
            f"lag p99 {res['lag_p99_ms']:.1f} ms over the last 10 s (target <= 20 ms), "
            f"{res['late_ticks']} ticks skipped, real-time factor {res['rtf']:.3f}",
            f"lag over the whole run, as {lag['n']} REST answers saw it: p50 {lag['p50']:.1f} ms, "
            f"p99 {lag['p99']:.1f} ms, max {lag['max']:.1f} ms",
        ]
    )
    return res
