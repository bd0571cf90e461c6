"""`polishcell bench soak`, short: a live server recording demonstrations, three dashboards and an
MES at 10 requests/s for 8 s. Only correctness is asserted (no 5xx, no sample missing, every
figure in the report), never timing: the figures and the timing targets' verdicts are printed."""

from __future__ import annotations

import asyncio
import re
import time
from collections import Counter
from pathlib import Path

import httpx

from bench.soak import run
from tests.app.server_proc import server_process

BURST = 60  # requests at once: four times the engine's connections
# The health check's own verdict on a live loop left without a tick for half a second, which a
# busy machine causes by itself: a timing figure, not a failure of the server.
STALE = "503 GET /api/v1/health"


def test_a_short_soak_loses_no_sample_answers_no_5xx_and_reports_every_figure() -> None:
    r = run(seconds=8.0, clients=3, rps=10.0)
    print("\n" + r["text"])

    # Correctness under the load.
    failed = {k: n for k, n in r["non_2xx_by_route"].items() if k.startswith("5") and k != STALE}
    assert not failed, r["non_2xx_by_route"]
    assert r["errors_5xx"] == r["non_2xx_by_route"].get(STALE, 0), r["statuses"]
    assert r["mes_requests"] > 0 and r["statuses"].get("200", 0) > 0
    assert r["runs"], "no run was recorded during the soak"
    for run_ in r["runs"]:
        assert run_["status"] != "recording", run_  # the soak ends the run it was recording
        assert run_["chunks"] > 0 and run_["chunk_gaps"] == 0, run_
        assert run_["missing_ticks"] == 0 and run_["bad_steps"] == 0, run_
        assert run_["n_samples"] == run_["rows"] > 0, run_
    assert r["samples_missing"] == 0 and r["record_faults"] == 0
    assert r["targets"]["no sample missing"][0]
    assert r["targets"]["no 5xx"][0] == (r["errors_5xx"] == 0)  # its verdict agrees with its count
    # Every dashboard was live on both sockets: telemetry frames and at least the event of the
    # demonstration's start.
    assert all(f > 0 for f in r["ws_fps"]) and all(n > 0 for n in r["ws_events"]), r
    assert len(r["rss_mb"]) >= 2  # at the start and at the end, at least

    # The printed report has every figure.
    text = r["text"]
    for pattern in (
        r"\d+ 5xx of \d+ answers; other non-2xx: ",
        r"samples missing: \d+ \(chunks 0\.\.n-1 without a gap, ticks consecutive",
        r"REST \(MES, \d+ requests, [\d.]+/s\): p50 [\d.]+ ms, p95 [\d.]+ ms, p99 [\d.]+ ms, "
        r"max [\d.]+ ms",
        r"lag p99 [\d.]+ ms",
        r"\d+ late ticks",
        r"memory \(server RSS every 5 s\): start [\d.]+ MB, end [\d.]+ MB, growth [+-][\d.]+ MB, "
        r"over the last half [+-][\d.]+ MB",
        r"no 5xx: (PASS|FAIL)",
        r"no sample missing: (PASS|FAIL)",
        r"REST p99 <= 100 ms: (PASS|FAIL) \([\d.]+ ms\)",
        r"loop lag p99 <= 20 ms: (PASS|FAIL) \([\d.]+ ms\)",
        r"memory flat: (PASS|FAIL)",
    ):
        assert re.search(pattern, text), f"{pattern!r} not in the report:\n{text}"


def test_a_burst_of_database_requests_is_answered_not_deadlocked(tmp_path: Path) -> None:
    """More requests on database routes at once than the engine has connections (15): each is
    answered. (Sync routes' sessions used to keep their connections while they waited for a
    worker thread to serialize the answer, and the threads waited for connections: every such
    route stuck until the pool's 30 s timeout, then 500s.)"""
    routes = ["/api/v1/work-orders", "/api/v1/runs", "/api/v1/alarms", "/api/v1/surfaces"]

    async def burst(base: str, headers: dict[str, str]) -> Counter[int | str]:
        limits = httpx.Limits(max_connections=BURST)
        async with httpx.AsyncClient(
            base_url=base, headers=headers, timeout=60.0, limits=limits
        ) as client:
            answers = await asyncio.gather(
                *(client.get(routes[i % len(routes)]) for i in range(BURST)),
                return_exceptions=True,
            )
        return Counter(
            a.status_code if isinstance(a, httpx.Response) else type(a).__name__ for a in answers
        )

    with server_process(tmp_path) as srv:
        for _ in range(3):
            assert asyncio.run(burst(srv.base, srv.keys["viewer"])) == {200: BURST}
        # Still serving: the health check answers, healthy once the loop has come round (a busy
        # machine may leave it without a tick for the check's half second: 503, stale).
        deadline = time.monotonic() + 60
        while (h := httpx.get(f"{srv.base}/api/v1/health", timeout=60)).status_code != 200:
            assert h.status_code == 503 and h.json()["status"] == "stale", h.text
            assert time.monotonic() < deadline, h.text
            time.sleep(0.1)
