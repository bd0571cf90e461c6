"""Use-case reports started from the server: a child process runs `polishcell usecases` into
`<data dir>/reports/<id>/`, reporting progress in that directory's status.json.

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

STATUS = "status.json"
LOCK = ".status.lock"
ACTIVE = ("queued", "running")


class Busy(Exception):
    """A report job is already running."""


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
        write_status(out, status="running", started_at=_now(), pid=os.getpid())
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


class ReportManager:
    """Starts, lists, watches and cancels use-case report jobs (one at a time)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._children = Children()
        self._lock = threading.Lock()  # one start at a time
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

    def start(self, quick: bool, seed: int) -> dict[str, Any]:
        """Start a job; Busy when one is running."""
        self.reap()
        with self._lock:
            alive = self._children.alive()
            if alive:
                raise Busy(f"use-case report {alive[0]} is still running; one at a time")
            job_id = max(self.ids(), default=0) + 1
            while True:  # another server on the same data directory may have taken the number
                try:
                    self.dir(job_id).mkdir()
                    break
                except FileExistsError:
                    job_id += 1
            job = self.dir(job_id)
            status = write_status(
                job,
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
            self._children.spawn(job_id, child_main, str(job), quick, seed, os.getpid())
        assert status is not None
        return status

    def status(self, job_id: int) -> dict[str, Any] | None:
        self.reap()
        return read_status(self.dir(job_id)) if job_id in self.ids() else None

    def cancel(self, job_id: int) -> bool:
        """Cancel a running job; False when it is not running (or has just finished)."""
        if not self._children.is_alive(job_id):
            return False
        # Mark it first: the child stops writing once it is no longer active, and a job that
        # completed a moment ago keeps its result.
        marked = write_status(self.dir(job_id), True, status="cancelled", ended_at=_now())
        self._children.end(job_id)
        return marked is not None

    def reap(self) -> None:
        for job_id, code in self._children.reap():
            write_status(
                self.dir(job_id),
                True,
                status="failed",
                ended_at=_now(),
                error=f"the report process exited with code {code}",
            )

    def close(self) -> None:
        for job_id in self._children.alive():
            write_status(self.dir(job_id), True, status="cancelled", ended_at=_now())
        self._children.close()
