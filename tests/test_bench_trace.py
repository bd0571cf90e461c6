"""The dashboard benchmark's reading of a Chromium trace: the main thread's whole time per frame."""

from __future__ import annotations

import json

import pytest

from bench.dashboard import main_thread_frames


def _trace() -> str:
    main, other = (10, 10), (20, 20)
    ev: list[dict[str, object]] = [
        {
            "name": "thread_name",
            "ph": "M",
            "pid": 10,
            "tid": 10,
            "args": {"name": "CrRendererMain"},
        },
        {
            "name": "thread_name",
            "ph": "M",
            "pid": 20,
            "tid": 20,
            "args": {"name": "CrRendererMain"},
        },
    ]

    def task(where: tuple[int, int], ts: float, dur: float) -> None:
        pid, tid = where
        ev.append(
            {
                "name": "ThreadControllerImpl::RunTask",
                "ph": "X",
                "pid": pid,
                "tid": tid,
                "ts": ts,
                "dur": dur,
            }
        )

    # Frames every 16,000 µs on the page's renderer: 0, 16k, 32k, 48k.
    for ts in (0, 16000, 32000, 48000):
        ev.append({"name": "BeginMainThreadFrame", "ph": "I", "pid": 10, "tid": 10, "ts": ts})
    task(main, 1000, 4000)  # 4 ms in frame 0
    task(main, 14000, 6000)  # 2 ms in frame 0, 4 ms in frame 1
    task(main, 33000, 10000)  # 10 ms in frame 2
    # A background renderer with one frame: not the page.
    ev.append({"name": "BeginMainThreadFrame", "ph": "I", "pid": 20, "tid": 20, "ts": 0})
    task(other, 0, 50000)
    return json.dumps({"traceEvents": ev})


def test_tasks_are_clipped_to_the_frames_they_span_on_the_busiest_renderer() -> None:
    got = main_thread_frames(_trace())
    assert got["frames"] == 3
    assert got["busy_max_ms"] == pytest.approx(10.0)
    assert got["busy_p50_ms"] == pytest.approx(6.0)
    assert got["interval_p50_ms"] == pytest.approx(16.0)
    assert got["busy_fraction"] == pytest.approx(20.0 / 48.0)


def test_a_trace_without_frames_says_so() -> None:
    assert main_thread_frames(json.dumps([]))["frames"] == 0
