"""A bounded queue of jobs of one kind: one runs at a time, at most `limit` wait behind it, first
come first served, and a start beyond that is refused (`QueueFull`).

Each job is a child process that competes with the control loop's process for the CPU and the
memory (a training job, a use-case report): started all at once, a burst of them raised the
loop's lag; queued, they cost nothing until their turn. The queue knows only job ids; its manager
owns the processes and the job's record, and hands in `spawn` to start one.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

RETRY_AFTER_UNKNOWN_S = 10  # Retry-After while the running job has no estimate of its end yet
RETRY_AFTER_MAX_S = 3600


class QueueFull(Exception):
    """A start refused: the queue of its kind is full. `retry_after_s` is when a place is
    expected to free (the running job's estimated end), for a 429's Retry-After."""

    def __init__(
        self, what: str, running: int, waiting: int, setting: str, retry_after_s: int
    ) -> None:
        self.what = what
        self.running = running
        self.waiting = waiting
        self.retry_after_s = retry_after_s
        super().__init__(
            f"the {what} queue is full: {running} running, {waiting} waiting ({setting})"
        )


def retry_after(eta_s: float | None) -> int:
    """Whole seconds for Retry-After from the running job's estimated time left (None: not known
    yet), at least 1."""
    if eta_s is None or not math.isfinite(eta_s):
        return RETRY_AFTER_UNKNOWN_S
    return int(min(max(1, math.ceil(eta_s)), RETRY_AFTER_MAX_S))


class Occupancy(NamedTuple):
    running: int | None  # the job whose process runs
    waiting: tuple[int, ...]  # in the order they will start


class JobQueue:
    """Which job runs and which wait. Thread-safe: starts come from the routes' worker threads,
    ends from the watcher. `spawn` is called under the queue's lock, so a job is never both
    waiting and started, nor cancelled halfway into its start; it must return quickly (starting
    a process does). A job whose process cannot start is handed to `failed`, and the next one
    goes ahead."""

    def __init__(
        self, spawn: Callable[[int], None], failed: Callable[[int, Exception], None]
    ) -> None:
        self._spawn = spawn
        self._failed = failed  # a job whose process could not start (called outside the lock)
        self._lock = threading.Lock()
        self._running: int | None = None
        self._waiting: deque[int] = deque()

    def occupancy(self) -> Occupancy:
        with self._lock:
            return Occupancy(self._running, tuple(self._waiting))

    def full(self, limit: int) -> tuple[int, int] | None:
        """(running, waiting) when one running and `limit` waiting leave no place; else None. Only
        a start adds to the queue: a manager checks and adds under its own start lock."""
        with self._lock:
            running = int(self._running is not None)
            if running + len(self._waiting) >= 1 + limit:
                return running, len(self._waiting)
            return None

    def add(self, job_id: int) -> bool:
        """Start the job now if nothing runs (True), else it waits its turn."""
        with self._lock:
            self._waiting.append(job_id)
            if self._running is not None or len(self._waiting) > 1:
                return False
            started, failures = self._next()
        self._report(failures)
        return started == job_id

    def remove(self, job_id: int) -> bool:
        """Take a waiting job out of the queue (it was cancelled); False if it was not waiting."""
        with self._lock:
            if job_id not in self._waiting:
                return False
            self._waiting.remove(job_id)
            return True

    def ended(self, job_id: int) -> int | None:
        """The running job has ended (finished, failed, cancelled): the next one starts. Returns
        it, or None; a job that was not the running one changes nothing."""
        with self._lock:
            if self._running != job_id:
                return None
            self._running = None
            started, failures = self._next()
        self._report(failures)
        return started

    def clear(self) -> list[int]:
        """Empty the queue (the server stops); the jobs that were waiting."""
        with self._lock:
            waiting = list(self._waiting)
            self._waiting.clear()
            return waiting

    def _next(self) -> tuple[int | None, list[tuple[int, Exception]]]:
        """Start the first waiting job whose process starts (under the lock); it, and the ones
        that could not start."""
        failures: list[tuple[int, Exception]] = []
        while self._waiting:
            job_id = self._waiting.popleft()
            try:
                self._spawn(job_id)
            except Exception as exc:  # out of processes, say: this job fails, the next may run
                failures.append((job_id, exc))
                continue
            self._running = job_id
            return job_id, failures
        return None, failures

    def _report(self, failures: list[tuple[int, Exception]]) -> None:
        for job_id, exc in failures:
            self._failed(job_id, exc)
