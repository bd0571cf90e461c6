"""`polishcell bench viewer`: the control loop's lag and rate with three 3D views open.

The server runs in its own process (`polishcell serve`, live pacing, the 3D view on, a fresh
SQLite file) and a virtual expert polishes; this process signs in as a browser does (the session
cookie) and opens `n_views` views through the app's proxy (`/viewer`), in three phases of
`seconds` each: without views, with them, without again. Each view is a viser websocket client
that reads everything viser sends (the scene, then its ~30 Hz updates) and sends the camera's pose
as a browser does; with `browsers=True` each view is a headless Chromium page instead (Debian's
`/usr/bin/chromium` through Playwright, WebGL in software), which also puts the browsers' own
rendering on this machine's CPUs. The loop's lag is sampled from GET /api/v1/cell ten times a
second; the achieved rate is the simulated ticks per wall second of each phase.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.serving import free_port, served

CONTROL_HZ = 500.0
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Views:
    """`n` views of the cell through /viewer, counting what viser sends them."""

    def __init__(self, base: str, cookie: str, n: int) -> None:
        self.base, self.cookie, self.n = base, cookie, n
        self.frames = [0] * n
        self.bytes = [0] * n
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []

    async def open(self) -> None:
        import msgpack
        import viser
        import websockets

        url = self.base.replace("http://", "ws://") + "/viewer"
        camera = msgpack.packb(
            {
                "type": "ViewerCameraMessage",
                "wxyz": [1.0, 0.0, 0.0, 0.0],
                "position": [1.3, -1.2, 0.9],
                "image_height": 800,
                "image_width": 1280,
                "fov": 0.87,
                "near": 0.01,
                "far": 1000.0,
                "look_at": [0.2, 0.05, 0.2],
                "up_direction": [0.0, 0.0, 1.0],
            }
        )
        opened = asyncio.Event()
        count = 0

        async def view(i: int) -> None:
            nonlocal count
            async with websockets.connect(
                url,
                subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
                additional_headers={"Cookie": self.cookie, "Origin": self.base},
                max_size=None,  # a browser takes viser's 50 MB messages too
            ) as ws:
                await ws.send(camera)
                count += 1
                if count == self.n:
                    opened.set()
                while not self._stop.is_set():
                    try:
                        frame = await asyncio.wait_for(ws.recv(), timeout=0.5)
                    except TimeoutError:
                        continue
                    self.frames[i] += 1
                    self.bytes[i] += len(frame)

        self._tasks = [asyncio.create_task(view(i)) for i in range(self.n)]
        await asyncio.wait_for(opened.wait(), timeout=30)

    async def close(self) -> None:
        self._stop.set()
        await asyncio.gather(*self._tasks, return_exceptions=True)


class _Browsers:
    """`n` headless Chromium pages on /viewer/, in a thread of their own (Playwright's sync API).
    viser's client talks from a web worker, whose frames Playwright does not report: no counts."""

    def __init__(self, base: str, key: str, n: int) -> None:
        self.base, self.key, self.n = base, key, n
        self.frames: list[int] = []
        self.bytes: list[int] = []
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            from playwright.sync_api import sync_playwright

            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                context = browser.new_context(viewport={"width": 1280, "height": 800})
                context.request.post(f"{self.base}/api/v1/session", data={"api_key": self.key})
                pages = []
                for _ in range(self.n):
                    page = context.new_page()
                    page.goto(f"{self.base}/viewer/")
                    pages.append(page)
                for page in pages:
                    page.get_by_text("Connected").first.wait_for(timeout=60_000)
                self._ready.set()
                while not self._stop.is_set():
                    pages[0].wait_for_timeout(200)  # Playwright's events run while it waits
                browser.close()
        except BaseException as exc:  # reported by open()
            self._error = exc
            self._ready.set()

    async def open(self) -> None:
        self._thread.start()
        await asyncio.to_thread(self._ready.wait, 120)
        if self._error is not None:
            raise RuntimeError(f"chromium: {self._error!r}") from self._error

    async def close(self) -> None:
        self._stop.set()
        await asyncio.to_thread(self._thread.join, 30)


async def _measure(base: str, key: str, pid: int, seconds: float, n: int, browsers: bool) -> Any:
    import httpx

    phases: list[dict[str, Any]] = []
    async with httpx.AsyncClient(base_url=base, timeout=10) as client:
        r = await client.post("/api/v1/session", json={"api_key": key})
        r.raise_for_status()
        cookie = "; ".join(f"{k}={v}" for k, v in client.cookies.items())
        headers = {"X-API-Key": key}

        async def demonstration() -> None:
            # A virtual expert keeps the cell busy (contact, friction, ink, the path moving).
            cell = (await client.get("/api/v1/cell", headers=headers)).json()
            if cell["mode"] == "idle":
                await client.post(
                    "/api/v1/demonstrations",
                    json={"surface": "whiteboard", "virtual_operator": "expert", "cycles": 40},
                    headers=headers,
                )

        async def phase(name: str, views: Any) -> None:
            await demonstration()
            if views is not None:
                await views.open()
            lags: list[float] = []
            first = (await client.get("/api/v1/cell", headers=headers)).json()
            wall0, cpu0 = time.perf_counter(), _cpu_s(pid)
            frames0 = list(views.frames) if views is not None else []
            bytes0 = list(views.bytes) if views is not None else []
            modes = set()
            while time.perf_counter() - wall0 < seconds:
                await asyncio.sleep(0.1)
                cell = (await client.get("/api/v1/cell", headers=headers)).json()
                lags.append(float(cell["lag_ms"]))
                modes.add(cell["mode"])
            last = (await client.get("/api/v1/cell", headers=headers)).json()
            wall, cpu = time.perf_counter() - wall0, _cpu_s(pid) - cpu0
            row: dict[str, Any] = {
                "phase": name,
                "seconds": wall,
                "lag_p50_ms": float(np.percentile(lags, 50)),
                "lag_p99_ms": float(np.percentile(lags, 99)),
                "lag_max_ms": float(max(lags)),
                "loop_lag_p99_ms": float(last["lag_p99_ms"]),  # the loop's own, last ~10 s
                "rate_hz": (last["t_s"] - first["t_s"]) * CONTROL_HZ / wall,
                "late_ticks": int(last["late_ticks"]) - int(first["late_ticks"]),
                "server_cpu": cpu / wall,
                "modes": sorted(modes),
            }
            if views is not None and views.frames:
                row["views_fps"] = [
                    (f - f0) / wall for f, f0 in zip(views.frames, frames0, strict=True)
                ]
                row["views_kb_s"] = [
                    (b - b0) / wall / 1e3 for b, b0 in zip(views.bytes, bytes0, strict=True)
                ]
            if views is not None:
                await views.close()
            phases.append(row)

        def views() -> Any:
            return _Browsers(base, key, n) if browsers else _Views(base, cookie, n)

        await phase("without views", None)
        await phase(f"{n} views open", views())
        await phase("without views, again", None)
    return phases


def run(seconds: float = 20.0, n_views: int = 3, browsers: bool = False) -> dict[str, Any]:
    if browsers and not Path(CHROMIUM).exists():
        raise RuntimeError(f"no {CHROMIUM}: install Debian's chromium, or measure with websockets")
    settings = {"pacing": "live", "control_hz": str(CONTROL_HZ), "viewer": "true"}
    with served(**settings, viewer_port=str(free_port())) as srv:
        phases = asyncio.run(_measure(srv.base, srv.key, srv.pid, seconds, n_views, browsers))
    kind = "headless Chromium pages" if browsers else "viser websocket clients"
    lines = [
        f"server live at {CONTROL_HZ:g} Hz, a virtual expert polishing; {n_views} {kind} "
        f"through /viewer; {os.cpu_count()} CPUs; {seconds:g} s per phase",
    ]
    for p in phases:
        line = (
            f"{p['phase']:>22}: lag p50 {p['lag_p50_ms']:.1f} ms, p99 {p['lag_p99_ms']:.1f} ms, "
            f"max {p['lag_max_ms']:.1f} ms (loop's own p99 {p['loop_lag_p99_ms']:.1f} ms); "
            f"{p['rate_hz']:.0f} ticks/s, {p['late_ticks']} skipped; "
            f"server CPU {p['server_cpu'] * 100:.0f} %"
        )
        if "views_fps" in p:
            line += (
                f"; per view {min(p['views_fps']):.0f}-{max(p['views_fps']):.0f} frames/s, "
                f"{np.mean(p['views_kb_s']):.0f} kB/s"
            )
        lines.append(line)
    return {
        "phases": phases,
        "n_views": n_views,
        "browsers": browsers,
        "chromium": shutil.which("chromium"),
        "text": "\n".join(lines),
    }
