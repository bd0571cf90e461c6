"""Child processes for jobs, one piece for every kind: spawn at a lower priority, watch, reap the
ones that died, cancel.

A job's child runs with one thread for numpy and torch and a nice level of 10, so the control
loop keeps its core. It never outlives its server: when the server is gone (killed, crashed), the
child ends at once, so it cannot write a result over what the next server decided about the job.
What a job writes (a database row, a status file) is the job's own business; this only knows the
processes.
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import os
import sys
import threading
from collections.abc import Callable
from typing import Any


def background_priority() -> None:
    """A child process's first step: one thread for numpy/torch, and yield the CPU to the loop."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        os.nice(10)
    except OSError:
        pass


ORPHANED_EXIT = 75  # a child's exit code when its server went away


def exit_with_parent() -> None:
    """End this child process as soon as its parent is gone.

    A spawned child holds the read end of a pipe whose write end only the parent holds: it reads
    end-of-file the moment the parent dies, however it died (SIGKILL too). A watcher thread waits
    for that and exits without cleaning up: the job's work has no one to report to."""
    parent = mp.parent_process()
    if parent is None:
        return
    sentinel = parent.sentinel

    def watch() -> None:
        multiprocessing.connection.wait([sentinel])
        print(f"job process {os.getpid()}: the server is gone, exiting", file=sys.stderr)
        os._exit(ORPHANED_EXIT)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _child(target: Callable[..., None], *args: Any) -> None:
    exit_with_parent()
    target(*args)


class Children:
    """The live child processes of one kind of job, by job id. Thread-safe."""

    def __init__(self) -> None:
        self._ctx = mp.get_context("spawn")
        self._procs: dict[int, Any] = {}
        self._lock = threading.Lock()

    def spawn(self, job_id: int, target: Callable[..., None], *args: Any) -> None:
        proc = self._ctx.Process(target=_child, args=(target, *args), daemon=True)
        proc.start()
        with self._lock:
            self._procs[job_id] = proc

    def alive(self) -> list[int]:
        """The jobs whose child is running."""
        with self._lock:
            return [i for i, p in self._procs.items() if p.is_alive()]

    def watched(self) -> list[int]:
        """The jobs with a child, running or exited and not yet reaped."""
        with self._lock:
            return list(self._procs)

    def is_alive(self, job_id: int) -> bool:
        with self._lock:
            proc = self._procs.get(job_id)
        return proc is not None and proc.is_alive()

    def reap(self) -> list[tuple[int, int | None]]:
        """Forget the children that exited; (job id, exit code) for each, for the job to judge
        whether it finished or died."""
        with self._lock:
            done = [(i, p) for i, p in self._procs.items() if not p.is_alive()]
            for i, _ in done:
                del self._procs[i]
        return [(i, p.exitcode) for i, p in done]

    def end(self, job_id: int, timeout_s: float = 5.0) -> bool:
        """Stop a running child for good (terminate, then kill) and forget it; False when it was
        not running."""
        with self._lock:
            proc = self._procs.pop(job_id, None)
        if proc is None:
            return False
        was_alive = bool(proc.is_alive())
        proc.terminate()
        proc.join(timeout_s)
        if proc.is_alive():
            proc.kill()
            proc.join()
        return was_alive

    def close(self, timeout_s: float = 2.0) -> list[int]:
        """End every child; the jobs that were still running."""
        ended = []
        for job_id in self.watched():
            if self.end(job_id, timeout_s):
                ended.append(job_id)
        return ended
