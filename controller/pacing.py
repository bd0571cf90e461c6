"""How the loop's thread paces ticks: live (cell time tracks the wall clock; a simulated plant
may catch up in small batches) or headless (as fast as the CPU allows while anything happens).
Either way an error outside a tick goes to the same guard as one inside, and the thread goes on."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from controller.loop import ControlLoop

MAX_CATCH_UP_S = 0.05  # never try to catch up more than this much cell time at once


def run_headless(
    loop: ControlLoop, running: threading.Event, idle_sleep_s: float, batch: int
) -> None:
    while running.is_set():
        loop.beat()
        try:
            if loop.busy():
                for _ in range(batch):
                    loop.tick()
            else:
                time.sleep(idle_sleep_s)
        except Exception as exc:  # outside a tick: still never die silently
            loop.failed_outside_tick(exc)
            time.sleep(idle_sleep_s)


def run_live(loop: ControlLoop, running: threading.Event, wake_s: float) -> None:
    period = loop.period_s
    snap = loop.snapshot
    sim_start = snap.t_s if snap is not None else 0.0
    wall0 = time.perf_counter()
    ticks = 0
    simulated = loop.cell.info.simulated
    max_batch = max(1, int(MAX_CATCH_UP_S / period))
    while running.is_set():
        loop.beat()
        try:
            due = int((time.perf_counter() - wall0) / period) - ticks
            if due > max_batch:
                # Too far behind to catch up: drop those ticks (counted late) and move the
                # schedule on, so the lag says how late the loop runs now, not what it once lost.
                skipped = due - max_batch
                loop.clock.late += skipped
                wall0 += skipped * period
                due = max_batch
            for _ in range(due):
                loop.tick()
                ticks += 1
            snap = loop.snapshot
            if snap is not None:
                loop.clock.lag((time.perf_counter() - wall0) - (snap.t_s - sim_start))
            if simulated:
                time.sleep(wake_s)
            else:
                delay = wall0 + (ticks + 1) * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        except Exception as exc:  # outside a tick (pacing, timing): still never die silently
            loop.failed_outside_tick(exc)
            time.sleep(wake_s)
