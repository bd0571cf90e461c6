"""Use-case reports started from the server: a child process runs `polishcell usecases` into
`<data dir>/reports/<id>/`, reporting progress in that directory's status.json. One runs at a
time; the others wait in a bounded queue (app/jobs/queue.py), and a start beyond it is refused.

The child runs its own simulated cells (never the server's), at a lower priority; the control loop
keeps its core. A child that exits without finishing its status is marked failed; one whose server
has gone ends at once, however the server died (`app/jobs/child.py`: it watches a pipe only the
server holds open), and a report a stopped server left unfinished is marked failed when the next
server starts.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import tempfile
import threading
import traceback
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.jobs.child import Children, background_priority
from app.jobs.queue import JobQueue, QueueFull, retry_after

STATUS = "status.json"
LOCK = ".status.lock"
ACTIVE = ("queued", "running")


def _now() -> str:
    return datetime.now(UTC).isoformat()


@contextlib.contextmanager
def _locked(job_dir: Path) -> Iterator[None]:
    """One writer at a time across processes (the server and its child)."""
    with open(job_dir / LOCK, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_status(
    job_dir: Path, only_if_active: bool = False, **values: Any
) -> dict[str, Any] | None:
    """Merge values into the job's status.json: under a lock, replaced whole, so readers never see
    half a file and writers never lose each other's values. With `only_if_active`, nothing is
    written once the job has ended (returns None)."""
    with _locked(job_dir):
        status = read_status(job_dir) or {}
        if only_if_active and status.get("status") not in ACTIVE:
            return None
        status.update(values)
        fd, tmp = tempfile.mkstemp(dir=job_dir, prefix=".status-", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(status, fh)
        os.replace(tmp, job_dir / STATUS)
        return status


def read_status(job_dir: Path) -> dict[str, Any] | None:
    try:
        data: dict[str, Any] = json.loads((job_dir / STATUS).read_text())
        return data
    except (OSError, ValueError):
        return None


def child_main(job_dir: str, quick: bool, seed: int, parent_pid: int) -> None:
    """Entry point of the report process."""
    background_priority()
    from app.usecases.report import write_report
    from app.usecases.runner import UsecaseConfig, plan_steps

    out = Path(job_dir)
    cfg = UsecaseConfig(quick=quick, seed=seed)
    total = plan_steps(cfg) + 1
    done = 0

    def progress(step: str) -> None:
        nonlocal done
        if os.getppid() != parent_pid:  # the server is gone: nobody will read this report
            raise SystemExit(1)
        if write_status(out, True, step=step, steps_done=done, steps_total=total) is None:
            raise SystemExit(0)  # cancelled meanwhile
        done += 1

    try:
        if write_status(out, True, status="running", started_at=_now(), pid=os.getpid()) is None:
            return  # cancelled before it began
        report = write_report(out, cfg, progress)
        passed = sum(1 for c in report.checks if c.passed)
        write_status(
            out,
            True,
            status="completed",
            ended_at=_now(),
            steps_done=total,
            checks_passed=passed,
            checks_total=len(report.checks),
            files=["report.json", "report.html", "report.md", *report.figures],
        )
    except Exception as exc:
        write_status(
            out, True, status="failed", ended_at=_now(), error=f"{type(exc).__name__}: {exc}"
        )
        traceback.print_exc()


WATCH_S = 0.5  # how often the watcher looks for a job that has ended


class ReportManager:
    """Starts, lists, watches and cancels use-case report jobs: one runs at a time, and the ones
    started meanwhile wait their turn in a bounded queue (`Settings.report_queue`), each "queued"
    until its process starts. A watcher thread notices a job's end and starts the next."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._children = Children()
        self.queue = JobQueue(self._spawn, self._not_started)
        self._params: dict[int, tuple[bool, int]] = {}  # a queued job's (quick, seed)
        self._lock = threading.Lock()  # one start at a time (its check, directory and place)
        self._closing = threading.Event()
        self._watcher: threading.Thread | None = None
        for job_id in self.ids():  # a job left running by a server that stopped
            write_status(
                self.dir(job_id),
                True,
                status="failed",
                ended_at=_now(),
                error="interrupted: the server stopped while it ran",
            )

    def dir(self, job_id: int) -> Path:
        return self.root / str(job_id)

    def ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.root.iterdir() if p.name.isdigit() and p.is_dir())

    def running(self) -> int | None:
        self.reap()
        alive = self._children.alive()
        return alive[0] if alive else None

    def start(self, quick: bool, seed: int, limit: int) -> dict[str, Any]:
        """Start a job, or queue it behind the one that runs; QueueFull, with nothing made, when
        one runs and `limit` wait. Starts are made one at a time: the queue's order is the ids'."""
        self.reap()
        with self._lock:
            full = self.queue.full(limit)
            if full is not None:
                eta = retry_after(self._eta_of(self.queue.occupancy().running))
                raise QueueFull("use-case report", *full, "POLISHCELL_REPORT_QUEUE", eta)
            job_id, status = self._record(quick, seed)
            self._params[job_id] = (quick, seed)
            started = self.queue.add(job_id)
        self._watch()
        if started:
            status = self._mark_running(job_id) or status
        return status

    def _record(self, quick: bool, seed: int) -> tuple[int, dict[str, Any]]:
        job_id = max(self.ids(), default=0) + 1
        while True:  # another server on the same data directory may have taken the number
            try:
                self.dir(job_id).mkdir()
                break
            except FileExistsError:
                job_id += 1
        status = write_status(
            self.dir(job_id),
            id=job_id,
            status="queued",
            quick=quick,
            seed=seed,
            created_at=_now(),
            ended_at=None,
            error="",
            step="",
            steps_done=0,
            steps_total=0,
            checks_passed=None,
            checks_total=None,
            files=[],
        )
        if status is None:  # written unconditionally: never None
            raise RuntimeError(f"use-case report {job_id}: its status was not written")
        return job_id, status

    def status(self, job_id: int) -> dict[str, Any] | None:
        self.reap()
        return read_status(self.dir(job_id)) if job_id in self.ids() else None

    def cancel(self, job_id: int) -> bool:
        """Cancel a queued job (it leaves the queue) or a running one (its process ends, the next
        starts); False when it is neither (or has just finished)."""
        if self.queue.remove(job_id):
            self._params.pop(job_id, None)
            return (
                write_status(self.dir(job_id), True, status="cancelled", ended_at=_now())
                is not None
            )
        if not self._children.is_alive(job_id):
            return False
        # Mark it first: the child stops writing once it is no longer active, and a job that
        # completed a moment ago keeps its result.
        marked = write_status(self.dir(job_id), True, status="cancelled", ended_at=_now())
        self._children.end(job_id)
        self._next_after(job_id)
        return marked is not None

    def progress_key(self) -> tuple[Any, ...]:
        """What changes whenever a job moves on: the jobs that run and wait, and when the one
        that runs last wrote its status (its progress). The server's watcher pushes a change of
        it to the events socket, so that no console polls the reports."""
        occ = self.queue.occupancy()
        written = None
        if occ.running is not None:
            try:
                written = (self.dir(occ.running) / STATUS).stat().st_mtime_ns
            except OSError:  # not written yet, or being replaced
                written = None
        return occ.running, occ.waiting, written

    def reap(self) -> None:
        """A child that exited without finishing its status has failed; either way the next
        queued job starts."""
        for job_id, code in self._children.reap():
            write_status(
                self.dir(job_id),
                True,
                status="failed",
                ended_at=_now(),
                error=f"the report process exited with code {code}",
            )
            self._next_after(job_id)

    def close(self) -> None:
        self._closing.set()
        if self._watcher is not None:
            self._watcher.join()
        for job_id in self.queue.clear():
            write_status(
                self.dir(job_id),
                True,
                status="cancelled",
                ended_at=_now(),
                error="the server stopped before it started",
            )
        for job_id in self._children.alive():
            write_status(self.dir(job_id), True, status="cancelled", ended_at=_now())
        self._children.close()

    def _spawn(self, job_id: int) -> None:
        quick, seed = self._params.pop(job_id)
        self._children.spawn(job_id, child_main, str(self.dir(job_id)), quick, seed, os.getpid())

    def _not_started(self, job_id: int, exc: Exception) -> None:
        error = f"the report process did not start: {exc}"
        write_status(self.dir(job_id), True, status="failed", ended_at=_now(), error=error)

    def _mark_running(self, job_id: int) -> dict[str, Any] | None:
        """Its process is started: "running" from now (a job that has ended meanwhile keeps its
        state)."""
        return write_status(self.dir(job_id), True, status="running")

    def _next_after(self, job_id: int) -> None:
        nxt = self.queue.ended(job_id)
        if nxt is not None:
            self._mark_running(nxt)

    def _eta_of(self, job_id: int | None) -> float | None:
        """The seconds a running job has left, from its pace so far; None until it has one."""
        st = read_status(self.dir(job_id)) if job_id is not None else None
        if not st or not st.get("started_at"):
            return None
        done, total = int(st.get("steps_done") or 0), int(st.get("steps_total") or 0)
        if done <= 0 or total <= done:
            return None
        elapsed = (datetime.now(UTC) - datetime.fromisoformat(st["started_at"])).total_seconds()
        return elapsed * (total - done) / done

    def _watch(self) -> None:
        """The watcher, from the first job on: nothing else notices a job's end while nobody
        asks the API."""
        with self._lock:
            if self._watcher is not None or self._closing.is_set():
                return
            self._watcher = threading.Thread(
                target=self._watch_loop, name="report-queue", daemon=True
            )
            self._watcher.start()

    def _watch_loop(self) -> None:
        while not self._closing.wait(WATCH_S):
            try:
                self.reap()
            except Exception as exc:  # a full disk, say: look again next time, and say so
                print(f"report watcher: {exc!r}", flush=True)
