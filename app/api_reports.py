"""Routes for the use-case report: an engineer starts it in the background; anyone who may read
sees its progress, its report.json, its HTML and Markdown report and its figures."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Request
from fastapi import Path as FastPath
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from app.api import ERRORS, Engineer, Id, Viewer
from app.report_jobs import Busy, ReportManager

router = APIRouter(prefix="/api/v1")
FileName = Annotated[
    str, FastPath(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*$")
]
MEDIA = {".png": "image/png", ".html": "text/html", ".md": "text/markdown",
         ".json": "application/json"}  # fmt: skip


class ReportCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    quick: bool = Field(default=True, description="fewer training epochs (about a minute)")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class ReportPublic(BaseModel):
    id: int
    status: str = Field(description="queued, running, completed, failed or cancelled")
    quick: bool
    seed: int
    created_at: str
    started_at: str | None = None
    ended_at: str | None = None
    error: str = ""
    step: str = ""
    steps_done: int = 0
    steps_total: int = 0
    checks_passed: int | None = None
    checks_total: int | None = None
    files: list[str] = []


def _manager(request: Request) -> ReportManager:
    mgr: ReportManager = request.app.state.reports
    return mgr


def _status(request: Request, job_id: int) -> dict[str, Any]:
    st = _manager(request).status(job_id)
    if st is None:
        raise HTTPException(404, f"no use-case report {job_id}")
    return st


def _public(st: dict[str, Any]) -> ReportPublic:
    fields = ReportPublic.model_fields
    return ReportPublic.model_validate({k: v for k, v in st.items() if k in fields})


@router.post("/usecase-reports", response_model=ReportPublic, status_code=202, responses=ERRORS)
def start_report(body: ReportCreate, request: Request, _: Engineer) -> ReportPublic:
    try:
        return _public(_manager(request).start(body.quick, body.seed))
    except Busy as exc:
        raise HTTPException(409, str(exc)) from None


@router.get("/usecase-reports", response_model=list[ReportPublic], responses=ERRORS)
def list_reports(request: Request, _: Viewer) -> list[ReportPublic]:
    mgr = _manager(request)
    out = []
    for job_id in mgr.ids():
        st = mgr.status(job_id)
        if st is not None:
            out.append(_public(st))
    return out


@router.get("/usecase-reports/{job_id}", response_model=ReportPublic, responses=ERRORS)
def get_report(job_id: Id, request: Request, _: Viewer) -> ReportPublic:
    return _public(_status(request, job_id))


@router.post("/usecase-reports/{job_id}/cancel", response_model=ReportPublic, responses=ERRORS)
def cancel_report(job_id: Id, request: Request, _: Engineer) -> ReportPublic:
    st = _status(request, job_id)
    if not _manager(request).cancel(job_id):
        raise HTTPException(409, f"use-case report {job_id} is {st['status']}, not running")
    return _public(_status(request, job_id))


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
def report_file(job_id: Id, name: FileName, request: Request, _: Viewer) -> FileResponse:
    st = _status(request, job_id)
    if st.get("status") != "completed":
        raise HTTPException(409, f"use-case report {job_id} is {st.get('status')}, not completed")
    if name not in st.get("files", []):
        raise HTTPException(404, f"use-case report {job_id} has no file {name!r}")
    suffix = name[name.rfind(".") :]
    path = _manager(request).dir(job_id) / name
    if not path.is_file():
        raise HTTPException(404, f"use-case report {job_id}'s file {name!r} is gone from disk")
    return FileResponse(path, media_type=MEDIA.get(suffix, "application/octet-stream"))
