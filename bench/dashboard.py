"""`polishcell bench dashboard`: does the operator console keep up with 500 Hz telemetry?

The server runs in its own process (`polishcell serve`, live pacing, a fresh SQLite file) with a
virtual-expert demonstration recording (a new one whenever the last ends). Debian's Chromium,
headless, opens the console at 1920×1080 and signs in; the Operate view draws every tick. The
page's Performance API gives, for `seconds`:

- main-thread script time per animation frame (the telemetry handlers since the last frame plus
  the frame's drawing), p50 and p95, and the interval between animation frames;
- long animation frames (the Long Animation Frames API: frames over 50 ms, layout and paint
  included);
- frames lost: gaps in the telemetry frames' `seq` numbers, and ticks the server dropped;
- the JS heap over the run (after a forced collection at the start and at the end, and sampled
  every 5 s without one): flat when the ring buffers are bounded.
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from typing import Any

import numpy as np

from bench.serving import free_port, served

# No `--use-angle=swiftshader` here: it puts 2D canvases on SwiftShader's software GL, which
# measured ~600 ms per animation frame on this 2-core machine against ~17 ms with Skia's own
# software raster. The console draws only 2D canvases; the 3D view (WebGL) is not opened.
CHROMIUM_ARGS = ["--no-sandbox"]
SAMPLE_S = 5.0
WARMUP_S = 10.0

# Long animation frames, counted in the page from its start.
LOAF_SCRIPT = """
window.__loaf = [];
try {
  new PerformanceObserver((list) => {
    for (const e of list.getEntries()) window.__loaf.push(e.duration);
  }).observe({ type: "long-animation-frame", buffered: true });
} catch (e) { window.__loaf = null; }
"""


def _keep_demonstrating(base: str, key: str, stop: threading.Event, starts: list[int]) -> None:
    """A virtual expert's demonstration, always: a new one whenever the last has ended."""
    import httpx

    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 100}
    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=10) as client:
        while not stop.is_set():
            try:
                cell = client.get("/api/v1/cell").json()
                if cell.get("mode") == "idle":
                    r = client.post("/api/v1/demonstrations", json=body)
                    if r.status_code == 201:
                        starts.append(int(r.json()["id"]))
            except httpx.HTTPError:
                pass
            stop.wait(2.0)


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(a, q)) if a else float("nan")


def run(seconds: float = 60.0, chromium: str | None = None) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    exe = chromium or shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.exists(exe):
        raise RuntimeError(f"no chromium at {exe}: apt-get install chromium")
    with served(viewer_port=str(free_port())) as srv:
        base, key = srv.base, srv.key
        stop = threading.Event()
        starts: list[int] = []
        try:
            demo = threading.Thread(
                target=_keep_demonstrating, args=(base, key, stop, starts), daemon=True
            )
            demo.start()
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1920, "height": 1080})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.add_init_script(LOAF_SCRIPT)
                page.goto(f"{base}/")
                page.fill("#key", key)
                page.click("#signin button[type=submit]")
                page.wait_for_selector("#app", state="visible", timeout=15000)
                cdp = page.context.new_cdp_session(page)

                def heap(collect: bool) -> float:
                    if collect:
                        cdp.send("HeapProfiler.collectGarbage")
                    return float(cdp.send("Runtime.getHeapUsage")["usedSize"]) / 2**20

                time.sleep(WARMUP_S)
                page.evaluate("window.__console.perf.take()")
                s0 = page.evaluate(
                    "(() => { const s = window.__console.stats;"
                    " return {frames: s.frames, lost: s.lost, dropped: s.droppedTicks,"
                    " ticks: s.ticks, loaf: window.__loaf ? window.__loaf.length : -1}; })()"
                )
                heap0 = heap(True)
                heaps: list[float] = []
                work: list[float] = []
                interval: list[float] = []
                t0 = time.monotonic()
                while time.monotonic() - t0 < seconds:
                    time.sleep(min(SAMPLE_S, max(0.0, seconds - (time.monotonic() - t0))))
                    got = page.evaluate("window.__console.perf.take()")
                    work += got["work"]
                    interval += got["interval"]
                    heaps.append(heap(False))
                wall = time.monotonic() - t0
                s1 = page.evaluate(
                    "(() => { const s = window.__console.stats;"
                    " return {frames: s.frames, lost: s.lost, dropped: s.droppedTicks,"
                    " ticks: s.ticks, ring: window.__console.ring.size,"
                    " loaf: window.__loaf ? window.__loaf.slice() : null}; })()"
                )
                heap1 = heap(True)
                cell = page.evaluate("fetch('/api/v1/cell').then((r) => r.json())")
                browser.close()
        finally:
            stop.set()
    loaf = s1["loaf"]
    long_frames = loaf[s0["loaf"] :] if loaf is not None and s0["loaf"] >= 0 else None
    res: dict[str, Any] = {
        "seconds": wall,
        "frames_drawn": len(work),
        "work_p50_ms": _pct(work, 50),
        "work_p95_ms": _pct(work, 95),
        "work_max_ms": max(work) if work else float("nan"),
        "interval_p50_ms": _pct(interval, 50),
        "interval_p95_ms": _pct(interval, 95),
        "long_frames": None if long_frames is None else len(long_frames),
        "long_frame_max_ms": max(long_frames) if long_frames else 0.0,
        "telemetry_frames": s1["frames"] - s0["frames"],
        "telemetry_ticks_per_s": (s1["ticks"] - s0["ticks"]) / wall,
        "frames_lost": s1["lost"] - s0["lost"],
        "ticks_dropped": s1["dropped"] - s0["dropped"],
        "ring_ticks": s1["ring"],
        "heap_mb_start": heap0,
        "heap_mb_end": heap1,
        "heap_mb_min": min(heaps) if heaps else float("nan"),
        "heap_mb_max": max(heaps) if heaps else float("nan"),
        "demonstrations": len(starts),
        "page_errors": errors,
        "loop_hz": cell.get("loop_hz"),
        "rtf": cell.get("rtf"),
        "lag_p99_ms": cell.get("lag_p99_ms"),
    }
    lf = "n/a" if res["long_frames"] is None else str(res["long_frames"])
    res["text"] = "\n".join(
        [
            f"console in headless Chromium at 1920x1080, server live at 500 Hz, a virtual "
            f"expert demonstrating; {wall:.0f} s measured after {WARMUP_S:.0f} s of warm-up",
            f"main-thread script per animation frame: p50 {res['work_p50_ms']:.2f} ms, "
            f"p95 {res['work_p95_ms']:.2f} ms (target p95 <= 16 ms), max "
            f"{res['work_max_ms']:.1f} ms over {res['frames_drawn']} frames",
            f"animation frame interval: p50 {res['interval_p50_ms']:.1f} ms, "
            f"p95 {res['interval_p95_ms']:.1f} ms; long animation frames (> 50 ms): {lf}, "
            f"longest {res['long_frame_max_ms']:.0f} ms",
            f"telemetry: {res['telemetry_frames']} frames, "
            f"{res['telemetry_ticks_per_s']:.0f} ticks/s received; frames lost (seq gaps): "
            f"{res['frames_lost']}; ticks dropped by the server: {res['ticks_dropped']}",
            f"JS heap after collection: {heap0:.1f} MB at the start, {heap1:.1f} MB at the end; "
            f"sampled every {SAMPLE_S:g} s: {res['heap_mb_min']:.1f}-{res['heap_mb_max']:.1f} MB "
            f"(ring buffer: {res['ring_ticks']} ticks kept)",
            f"server loop at the end: {res['loop_hz']:.0f} Hz, real-time factor "
            f"{res['rtf']:.3f}, lag p99 {res['lag_p99_ms']:.1f} ms; page errors: "
            f"{len(errors)}",
        ]
    )
    return res
