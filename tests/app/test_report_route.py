"""The use-case report started from the server, in a child process, and served by it."""

from __future__ import annotations

import time

import pytest

from app.usecases.results import UsecaseReport

# A quick report runs at nice 10 (the control loop first): beside a process that keeps both
# cores busy at nice 0 it gets about a tenth of a core, and took 13 min and more. The deadline
# is the browser's report test's (tests/app/test_frontend.py REPORT_S): a wait, not a timing.
REPORT_S = 2400.0
pytestmark = pytest.mark.timeout(REPORT_S + 300)


def _wait(client, headers, job_id: int, timeout_s: float = REPORT_S) -> dict:
    """The job once it has ended."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        st = client.get(f"/api/v1/usecase-reports/{job_id}", headers=headers).json()
        if st["status"] not in ("queued", "running"):
            return st
        time.sleep(1.0)
    raise AssertionError(f"report {job_id} still {st['status']} after {timeout_s} s")


def test_an_engineer_runs_the_report_in_the_background_and_anyone_reads_it(server) -> None:
    client, keys, settings = server
    eng, viewer = keys["engineer"], keys["viewer"]
    r = client.post("/api/v1/usecase-reports", headers=eng, json={"quick": True})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] in ("queued", "running") and job["quick"] is True
    # One at a time: a second start waits in the queue, and leaves it when cancelled.
    again = client.post("/api/v1/usecase-reports", headers=eng, json={})
    assert again.status_code == 202 and again.json()["status"] == "queued", again.text
    r = client.post(f"/api/v1/usecase-reports/{again.json()['id']}/cancel", headers=eng)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    # Files are not there before it completes.
    early = client.get(f"/api/v1/usecase-reports/{job['id']}/files/report.json", headers=viewer)
    assert early.status_code == 409
    # The cell stays usable meanwhile: the control loop is not the report's.
    assert client.get("/api/v1/cell", headers=viewer).status_code == 200
    st = _wait(client, viewer, job["id"])
    assert st["status"] == "completed", st
    assert st["steps_done"] == st["steps_total"] > 0
    base = f"/api/v1/usecase-reports/{job['id']}/files"
    rep = client.get(f"{base}/report.json", headers=viewer)
    assert rep.status_code == 200
    # The counts are the report's own: a target the virtual operators miss is a failed check,
    # named in the report, never hidden.
    checks = rep.json()["checks"]
    assert st["checks_total"] == len(checks) > 0
    assert st["checks_passed"] == sum(c["passed"] for c in checks), st
    md = client.get(f"{base}/report.md", headers=viewer).text
    assert all(c["name"] in md for c in checks if not c["passed"])
    assert UsecaseReport.model_validate(rep.json()).uc1.expert.ink_removed > 0.5
    page = client.get(f"{base}/report.html", headers=viewer)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    png = client.get(f"{base}/fig4_3.png", headers=viewer)
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    assert client.get(f"{base}/nothere.png", headers=viewer).status_code == 404
    assert client.get(f"{base}/..%2Fstatus.json", headers=viewer).status_code in (404, 422)
    listed = client.get("/api/v1/usecase-reports", headers=viewer).json()
    assert [j["id"] for j in listed] == [job["id"], again.json()["id"]]
    # The files are on disk under the data directory.
    assert (settings.data_dir / "reports" / str(job["id"]) / "report.md").exists()


def test_a_running_report_can_be_cancelled(server) -> None:
    client, keys, _ = server
    eng = keys["engineer"]
    job = client.post("/api/v1/usecase-reports", headers=eng, json={"quick": True}).json()
    r = client.post(f"/api/v1/usecase-reports/{job['id']}/cancel", headers=eng)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    again = client.post(f"/api/v1/usecase-reports/{job['id']}/cancel", headers=eng)
    assert again.status_code == 409
    assert client.get("/api/v1/usecase-reports/999", headers=eng).status_code == 404
    bad = client.post("/api/v1/usecase-reports", headers=eng, json={"quick": "maybe"})
    assert bad.status_code == 422
