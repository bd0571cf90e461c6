"""Waiting for the server's state through its API, with a deadline (a test client or httpx)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

# A run's stop answered: 200 with the run ended, or 202 when the robot stopped but the run's end
# was still being written (a busy machine); the tests then wait for its status.
STOPPED = (200, 202)


def wait_status(client: Any, run_id: int, headers: dict[str, str], timeout_s: float = 60) -> dict:
    """The run once it is no longer recording."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        run = client.get(f"/api/v1/runs/{run_id}", headers=headers).json()
        if run["status"] != "recording":
            return run
        time.sleep(0.05)
    raise AssertionError(f"run {run_id} still recording after {timeout_s} s")


def wait_mode(client: Any, headers: dict[str, str], mode: str, timeout_s: float = 20) -> dict:
    """The cell's state once it is in `mode`."""
    deadline = time.monotonic() + timeout_s
    cell: dict = {}
    while time.monotonic() < deadline:
        cell = client.get("/api/v1/cell", headers=headers).json()
        if cell["mode"] == mode:
            return cell
        time.sleep(0.02)
    raise AssertionError(f"the cell stayed {cell.get('mode')} ({cell.get('tripped')})")


def wait_events(client: Any, headers: dict[str, str], n: int, timeout_s: float = 10) -> list:
    """The safety log once it holds at least `n` events (or as it is at the deadline)."""
    deadline = time.monotonic() + timeout_s
    events: list = []
    while time.monotonic() < deadline:
        events = client.get("/api/v1/safety/events", headers=headers).json()
        if len(events) >= n:
            return events
        time.sleep(0.05)
    return events


def poll(
    get: Callable[[], Any],
    until: Callable[[Any], bool],
    what: str,
    timeout_s: float = 120.0,
    every_s: float = 0.05,
) -> Any:
    """What `get` returns once `until` holds of it; fails naming `what` and the last answer."""
    deadline = time.monotonic() + timeout_s
    got = get()
    while not until(got):
        assert time.monotonic() < deadline, f"{what}: still {got} after {timeout_s:g} s"
        time.sleep(every_s)
        got = get()
    return got
