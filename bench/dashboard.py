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

After that, a Chromium trace (CDP tracing, a third of `seconds`, at most 20 s) gives the
main thread's whole time per animation frame: every task on the renderer's main thread between
two BeginMainThreadFrame events, so style, layout, paint and the compositor commit count beside
the script. The issue's target (p95 <= 16 ms) is read on this figure.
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
# software raster. The console draws only 2D canvases; the 3D view (WebGL) is opened only with
# `visit_3d`, and nothing is measured while it is.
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


TRACE_CATEGORIES = [
    "toplevel",
    "devtools.timeline",
    "disabled-by-default-devtools.timeline",
    "disabled-by-default-devtools.timeline.frame",
]


def main_thread_frames(trace: bytes | str) -> dict[str, Any]:
    """Main-thread time per animation frame from a Chromium trace: every top-level task on the
    renderer's main thread (CrRendererMain) is clipped to the frames it spans, a frame running
    from one BeginMainThreadFrame to the next, so script, style, layout, paint and the commit all
    count, not only our own script."""
    import json

    doc = json.loads(trace)
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    mains = {
        (e["pid"], e["tid"])
        for e in events
        if e.get("name") == "thread_name" and e.get("args", {}).get("name") == "CrRendererMain"
    }
    busiest: dict[tuple[int, int], list[tuple[float, float]]] = {m: [] for m in mains}
    frames: dict[tuple[int, int], list[float]] = {m: [] for m in mains}
    for e in events:
        where = (e.get("pid"), e.get("tid"))
        if where not in busiest:
            continue
        if e.get("name") == "ThreadControllerImpl::RunTask" and e.get("ph") == "X":
            busiest[where].append((float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0))))
        elif e.get("name") == "BeginMainThreadFrame":
            frames[where].append(float(e["ts"]))
    # The page's renderer is the main thread that drew the most frames.
    main = max(frames, key=lambda m: len(frames[m]), default=None)
    if main is None or len(frames[main]) < 2:
        return {"frames": 0}
    ts = np.array(sorted(busiest[main]) or [(0.0, 0.0)])
    edges = np.array(sorted(frames[main]))
    busy = np.array(
        [
            float((np.clip(ts[:, 1], a, b) - np.clip(ts[:, 0], a, b)).sum()) / 1000.0
            for a, b in zip(edges[:-1], edges[1:], strict=True)
        ]
    )
    interval = np.diff(edges) / 1000.0
    return {
        "frames": int(busy.size),
        "busy_p50_ms": float(np.percentile(busy, 50)),
        "busy_p95_ms": float(np.percentile(busy, 95)),
        "busy_max_ms": float(busy.max()),
        "interval_p50_ms": float(np.percentile(interval, 50)),
        "interval_p95_ms": float(np.percentile(interval, 95)),
        "busy_fraction": float(busy.sum() / interval.sum()),
        "seconds": float((edges[-1] - edges[0]) / 1e6),
    }


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(a, q)) if a else float("nan")


# With `visit_3d`: how long the 3D tab stays open once its scene has drawn (viser's WebGL, in
# software here: about 600 ms a frame, so nothing is measured while it is open), and how long
# after leaving it the measurement starts.
VISIT_3D_S = 5.0
AFTER_3D_S = 10.0
VIEWER_WAIT_S = 120.0


def _visit_3d(page: Any) -> dict[str, Any]:
    """Open the 3D tab, wait for viser's scene, stay a while, and go back to Operate."""
    t0 = time.monotonic()
    page.click(".tab[data-view=viewer3d]")
    page.frame_locator("#viewer-frame").locator("canvas").first.wait_for(
        timeout=VIEWER_WAIT_S * 1000
    )
    loaded = time.monotonic() - t0
    time.sleep(VISIT_3D_S)
    # A tap on the tab, without Playwright's wait for a "stable" element: with the scene drawn
    # in software the page paints about once a second, and that wait outlasts its timeout.
    page.evaluate("document.querySelector('.tab[data-view=operate]').click()")
    unloaded = page.evaluate(
        "document.getElementById('viewer-frame').getAttribute('src') === 'about:blank'"
    )
    time.sleep(AFTER_3D_S)
    return {"loaded_s": loaded, "open_s": VISIT_3D_S, "after_s": AFTER_3D_S, "unloaded": unloaded}


def run(
    seconds: float = 60.0,
    chromium: str | None = None,
    trace_s: float | None = None,
    visit_3d: bool = False,
) -> dict[str, Any]:
    """`trace_s`: how long the Chromium trace runs after the measurement (default a third of it,
    at most 20 s; 0 for none). The trace's own overhead is in what it measures. `visit_3d`: after
    the warm-up, the 3D tab is opened until its scene draws and left again, and the measurement
    starts `AFTER_3D_S` after leaving it (the page must be as fast as before)."""
    from playwright.sync_api import sync_playwright

    exe = chromium or shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.exists(exe):
        raise RuntimeError(f"no chromium at {exe}: apt-get install chromium")
    with served(viewer_port=str(free_port())) as srv:  # the 3D view on, as `make run` has it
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
                visited = _visit_3d(page) if visit_3d else None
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
                    " transit: s.transitStats(),"
                    " loaf: window.__loaf ? window.__loaf.slice() : null}; })()"
                )
                heap1 = heap(True)
                cell = page.evaluate("fetch('/api/v1/cell').then((r) => r.json())")
                tr_s = min(20.0, seconds / 3) if trace_s is None else trace_s
                traced: dict[str, Any] = {"frames": 0}
                if tr_s > 0:
                    browser.start_tracing(page=page, categories=TRACE_CATEGORIES)
                    time.sleep(tr_s)
                    traced = main_thread_frames(browser.stop_tracing())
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
        "trace": traced,
        "latency": s1.get("transit"),
        "visit_3d": visited,
    }
    lf = "n/a" if res["long_frames"] is None else str(res["long_frames"])
    res["text"] = "\n".join(
        [
            f"console in headless Chromium at 1920x1080, server live at 500 Hz, a virtual "
            f"expert demonstrating; {wall:.0f} s measured after {WARMUP_S:.0f} s of warm-up",
            f"main-thread script per animation frame: p50 {res['work_p50_ms']:.2f} ms, "
            f"p95 {res['work_p95_ms']:.2f} ms (target p95 <= 16 ms), max "
            f"{res['work_max_ms']:.1f} ms over {res['frames_drawn']} frames",
            _visit_line(visited),
            f"animation frame interval: p50 {res['interval_p50_ms']:.1f} ms, "
            f"p95 {res['interval_p95_ms']:.1f} ms (target p95 <= 20 ms); "
            f"long animation frames (> 50 ms): {lf}, "
            f"longest {res['long_frame_max_ms']:.0f} ms",
            f"telemetry: {res['telemetry_frames']} frames, "
            f"{res['telemetry_ticks_per_s']:.0f} ticks/s received; frames lost (seq gaps): "
            f"{res['frames_lost']}; ticks dropped by the server: {res['ticks_dropped']}",
            f"JS heap after collection: {heap0:.1f} MB at the start, {heap1:.1f} MB at the end; "
            f"sampled every {SAMPLE_S:g} s: {res['heap_mb_min']:.1f}-{res['heap_mb_max']:.1f} MB "
            f"(ring buffer: {res['ring_ticks']} ticks kept)",
            _trace_line(traced),
            _latency_line(res["latency"]),
            f"server loop at the end: {res['loop_hz']:.0f} Hz, real-time factor "
            f"{res['rtf']:.3f}, lag p99 {res['lag_p99_ms']:.1f} ms; page errors: "
            f"{len(errors)}",
        ]
    )
    return res


def _visit_line(v: dict[str, Any] | None) -> str:
    if v is None:
        return "3D tab: not visited (--visit-3d visits it before the measurement)"
    left = "unloaded" if v["unloaded"] else "NOT unloaded"
    return (
        f"3D tab visited before the measurement: its scene drew {v['loaded_s']:.1f} s after the "
        f"click, open {v['open_s']:g} s, then left ({left}); measured from {v['after_s']:g} s "
        "after leaving it"
    )


def _trace_line(t: dict[str, Any]) -> str:
    if not t.get("frames"):
        return "main-thread time per animation frame (trace): not traced"
    return (
        f"main-thread time per animation frame, all of it (a {t['seconds']:.0f} s Chromium trace: "
        f"script, style, layout, paint, commit): p50 {t['busy_p50_ms']:.2f} ms, "
        f"p95 {t['busy_p95_ms']:.2f} ms (target p95 <= 16 ms), max {t['busy_max_ms']:.1f} ms "
        f"over {t['frames']} frames; frame interval p50 {t['interval_p50_ms']:.1f} ms, "
        f"p95 {t['interval_p95_ms']:.1f} ms; main thread busy {100 * t['busy_fraction']:.0f} %"
    )


def _latency_line(t: dict[str, Any] | None) -> str:
    if not t:
        return "frame latency: not measured (no frame carried its send time)"
    return (
        f"frame latency, the server's send to the page's handler (last 10 s, {t['n']} frames): "
        f"p50 {t['p50']:.1f} ms, p95 {t['p95']:.1f} ms, max {t['max']:.1f} ms"
    )
