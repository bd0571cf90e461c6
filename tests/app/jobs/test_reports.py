"""The report job's status file: many writers, ended jobs kept as they ended, restarts."""

from __future__ import annotations

import json
import threading
from pathlib import Path

from app.jobs.reports import ReportManager, read_status, write_status


def test_concurrent_writers_never_fail_and_never_lose_a_value(tmp_path: Path) -> None:
    write_status(tmp_path, status="running")
    errors: list[BaseException] = []

    def writer(name: str) -> None:
        try:
            for i in range(200):
                write_status(tmp_path, **{name: i})
        except BaseException as exc:  # noqa: BLE001 - any failure is the finding
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(f"w{k}",)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    final = json.loads((tmp_path / "status.json").read_text())
    assert final == {"status": "running", "w0": 199, "w1": 199, "w2": 199, "w3": 199}
    assert not list(tmp_path.glob(".status-*.tmp"))  # no temporary file left behind


def test_an_ended_job_keeps_its_status_against_late_writers(tmp_path: Path) -> None:
    write_status(tmp_path, status="completed", files=["report.json"])
    assert write_status(tmp_path, True, status="cancelled") is None
    assert read_status(tmp_path) == {"status": "completed", "files": ["report.json"]}
    assert write_status(tmp_path, False, note="x") == {
        "status": "completed", "files": ["report.json"], "note": "x"
    }  # fmt: skip


def test_a_restart_fails_the_jobs_a_stopped_server_left_running(tmp_path: Path) -> None:
    for job_id, status in ((1, "completed"), (2, "running"), (3, "queued")):
        d = tmp_path / str(job_id)
        d.mkdir()
        write_status(d, id=job_id, status=status)
    (tmp_path / "notes").mkdir()  # not a job: ignored
    mgr = ReportManager(tmp_path)
    assert mgr.ids() == [1, 2, 3]
    assert mgr.status(1)["status"] == "completed"
    for job_id in (2, 3):
        st = mgr.status(job_id)
        assert st["status"] == "failed" and "interrupted" in st["error"]
    assert mgr.running() is None and mgr.cancel(2) is False
    assert mgr.status(99) is None
