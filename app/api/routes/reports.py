"""Use-case reports: an engineer starts one in the background; anyone who may read sees its
progress, its report.json, its HTML and Markdown report and its figures."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse

from app.api.deps import ERRORS, Engineer, FileName, Id, Reports, Viewer
from app.api.limits import BUSY, queue_full
from app.api.schemas import ReportCreate, ReportPublic, report_public
from app.jobs.queue import QueueFull
from app.jobs.reports import ReportManager

router = APIRouter(prefix="/api/v1")
MEDIA = {".png": "image/png", ".html": "text/html", ".md": "text/markdown",
         ".json": "application/json"}  # fmt: skip


def _status(reports: ReportManager, job_id: int) -> dict[str, Any]:
    st = reports.status(job_id)
    if st is None:
        raise HTTPException(404, f"no use-case report {job_id}")
    return st


@router.post(
    "/usecase-reports",
    response_model=ReportPublic,
    status_code=202,
    responses={**ERRORS, **BUSY},
)
def start_report(
    body: ReportCreate, request: Request, reports: Reports, _: Engineer
) -> ReportPublic:
    """Run now, or wait in the queue behind the report that runs (status "queued"); 429 with
    Retry-After when the queue is full."""
    try:
        limit = request.app.state.settings.report_queue
        return report_public(reports.start(body.quick, body.seed, limit))
    except QueueFull as exc:
        raise queue_full(exc) from None


@router.get("/usecase-reports", response_model=list[ReportPublic], responses=ERRORS)
def list_reports(reports: Reports, _: Viewer) -> list[ReportPublic]:
    out = []
    for job_id in reports.ids():
        st = reports.status(job_id)
        if st is not None:
            out.append(report_public(st))
    return out


@router.get("/usecase-reports/{job_id}", response_model=ReportPublic, responses=ERRORS)
def get_report(job_id: Id, reports: Reports, _: Viewer) -> ReportPublic:
    return report_public(_status(reports, job_id))


@router.post("/usecase-reports/{job_id}/cancel", response_model=ReportPublic, responses=ERRORS)
def cancel_report(job_id: Id, reports: Reports, _: Engineer) -> ReportPublic:
    st = _status(reports, job_id)
    if not reports.cancel(job_id):
        raise HTTPException(
            409, f"use-case report {job_id} is {st['status']}, neither queued nor running"
        )
    return report_public(_status(reports, job_id))


@router.get(
    "/usecase-reports/{job_id}/files/{name}",
    response_class=FileResponse,
    responses={
        **ERRORS,
        200: {
            "description": "report.json, report.html, report.md or a PNG figure",
            "content": {m: {} for m in MEDIA.values()},
        },
    },
)
def report_file(job_id: Id, name: FileName, reports: Reports, _: Viewer) -> FileResponse:
    st = _status(reports, job_id)
    if st.get("status") != "completed":
        raise HTTPException(409, f"use-case report {job_id} is {st.get('status')}, not completed")
    if name not in st.get("files", []):
        raise HTTPException(404, f"use-case report {job_id} has no file {name!r}")
    suffix = name[name.rfind(".") :]
    path = reports.dir(job_id) / name
    if not path.is_file():
        raise HTTPException(404, f"use-case report {job_id}'s file {name!r} is gone from disk")
    return FileResponse(path, media_type=MEDIA.get(suffix, "application/octet-stream"))
