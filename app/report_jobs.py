"""Use-case reports started from the server: a child process runs `polishcell usecases` into
`<data dir>/reports/<id>/`, reporting progress in that directory's status.json.

The child runs its own simulated cells (never the server's), at a lower priority; the control loop
keeps its core. A child that exits without finishing its status is marked failed, and so is one
left running by a server that stopped.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
import traceback
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

STATUS = "status.json"


def _now() -> str:
    return datetime.now(UTC).isoformat()


def write_status(job_dir: Path, **values: Any) -> dict[str, Any]:
    """Merge values into the job's status.json (atomically: readers never see half a file)."""
    path = job_dir / STATUS
    status = read_status(job_dir) or {}
    status.update(values)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(status))
    os.replace(tmp, path)
    return status


def read_status(job_dir: Path) -> dict[str, Any] | None:
    try:
        data: dict[str, Any] = json.loads((job_dir / STATUS).read_text())
        return data
    except (OSError, ValueError):
        return None


def child_main(job_dir: str, quick: bool, seed: int) -> None:
    """Entry point of the report process."""
    from app.training import background_priority

    background_priority()
    from app.report import write_report
    from app.usecases import UsecaseConfig, plan_steps

    out = Path(job_dir)
    cfg = UsecaseConfig(quick=quick, seed=seed)
    total = plan_steps(cfg) + 1
    done = 0

    def progress(step: str) -> None:
        nonlocal done
        write_status(out, step=step, steps_done=done, steps_total=total)
        done += 1

    try:
        write_status(out, status="running", started_at=_now())
        report = write_report(out, cfg, progress)
        passed = sum(1 for c in report["checks"] if c["passed"])
        write_status(
            out,
            status="completed",
            ended_at=_now(),
            steps_done=total,
            checks_passed=passed,
            checks_total=len(report["checks"]),
            files=["report.json", "report.html", "report.md", *report["figures"]],
        )
    except Exception as exc:
        write_status(out, status="failed", ended_at=_now(), error=f"{type(exc).__name__}: {exc}")
        traceback.print_exc()


class ReportManager:
    """Starts, lists, watches and cancels use-case report jobs (one at a time)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._ctx = mp.get_context("spawn")
        self._procs: dict[int, Any] = {}
        self._lock = threading.Lock()
        for job_id in self.ids():  # a job left running by a server that stopped
            st = read_status(self.dir(job_id))
            if st and st.get("status") in ("queued", "running"):
                write_status(
                    self.dir(job_id),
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
        with self._lock:
            alive = [i for i, p in self._procs.items() if p.is_alive()]
        return alive[0] if alive else None

    def start(self, quick: bool, seed: int) -> dict[str, Any]:
        with self._lock:
            job_id = max(self.ids(), default=0) + 1
            job = self.dir(job_id)
            job.mkdir()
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
            proc = self._ctx.Process(
                target=child_main, args=(str(job), quick, seed), daemon=True
            )
            proc.start()
            self._procs[job_id] = proc
        return status

    def status(self, job_id: int) -> dict[str, Any] | None:
        self.reap()
        return read_status(self.dir(job_id)) if job_id in self.ids() else None

    def cancel(self, job_id: int) -> bool:
        with self._lock:
            proc = self._procs.pop(job_id, None)
        if proc is None or not proc.is_alive():
            return False
        proc.terminate()
        proc.join(5)
        write_status(self.dir(job_id), status="cancelled", ended_at=_now())
        return True

    def reap(self) -> None:
        with self._lock:
            done = [(i, p) for i, p in self._procs.items() if not p.is_alive()]
            for i, _ in done:
                del self._procs[i]
        for job_id, proc in done:
            st = read_status(self.dir(job_id)) or {}
            if st.get("status") in ("queued", "running"):
                write_status(
                    self.dir(job_id),
                    status="failed",
                    ended_at=_now(),
                    error=f"the report process exited with code {proc.exitcode}",
                )

    def close(self) -> None:
        with self._lock:
            procs = list(self._procs.items())
            self._procs.clear()
        for job_id, p in procs:
            if p.is_alive():
                p.terminate()
                p.join(2)
                write_status(self.dir(job_id), status="cancelled", ended_at=_now())
