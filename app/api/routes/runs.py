"""Runs: demonstrations started, listed, stopped, relabelled, deleted, and their samples."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse
from sqlmodel import Session

from app.api.deps import (
    ERRORS,
    DateTime,
    Db,
    DbEngine,
    Engineer,
    Id,
    Operator,
    OperatorInControl,
    Service,
    Viewer,
    get_or_404,
    in_session,
)
from app.api.schemas import (
    ContactPathPublic,
    DemonstrationCreate,
    EnvelopePublic,
    InkMapPublic,
    RunColumnsPublic,
    RunFacets,
    RunPublic,
    RunUpdate,
    Samples,
    run_public,
)
from app.db import run_blocking
from app.services import load_rows, samples
from app.services import runs as records
from app.services.runs import delete_run as delete_run_record
from app.tables import InkWhen, Run, RunKind, RunStatus
from controller.record import COL, COLUMNS
from models.errors import DataError
from models.geometry import WorkpieceCircle

router = APIRouter(prefix="/api/v1")

CellTime = Annotated[float | None, Query(ge=0.0, le=1e7, description="cell time (s)")]


def _names_pattern(names: list[str]) -> str:
    one = "|".join(names)
    return f"^({one})(,({one}))*$"


# The pattern is documented, not enforced by FastAPI: an unknown column gets a 422 naming it.
StoredColumns = Annotated[
    str | None,
    Query(
        max_length=2000,
        description="comma list of stored columns (controller/record.py); default: all",
        json_schema_extra={"pattern": _names_pattern(list(COLUMNS))},
    ),
]
AnyColumns = Annotated[
    str | None,
    Query(
        max_length=2000,
        description="comma list of stored columns and the derived fenv_n, fh_n, fh_t, speed; "
        "default: every stored one",
        json_schema_extra={"pattern": _names_pattern([*COLUMNS, *samples.DERIVED])},
    ),
]


def _columns(text: str | None, derived: bool) -> list[str]:
    try:
        return samples.parse_columns(text, derived)
    except samples.ColumnError as exc:
        raise HTTPException(422, str(exc)) from None


@router.post("/demonstrations", response_model=RunPublic, status_code=201, responses=ERRORS)
async def start_demonstration(
    body: DemonstrationCreate, engine: DbEngine, svc: Service, _: OperatorInControl
) -> RunPublic:
    run = await svc.start_demonstration(
        body.surface, body.operator_label, body.virtual_operator, body.cycles, body.seed
    )
    return await run_blocking(in_session, engine, run_public, run)


TOTAL_COUNT = {
    "X-Total-Count": {
        "description": "how many match the filters, before paging",
        "schema": {"type": "integer"},
    }
}


@router.get(
    "/runs",
    response_model=list[RunPublic],
    responses={**ERRORS, 200: {"headers": TOTAL_COUNT}},
)
def list_runs(
    db: Db,
    response: Response,
    _: Viewer,
    surface: str | None = None,
    operator: str | None = None,
    kind: Literal["demonstration", "autonomous"] | None = None,
    status: RunStatus | None = None,
    since: Annotated[DateTime | None, Query(description="started at or after (ISO)")] = None,
    until: Annotated[DateTime | None, Query(description="started at or before (ISO)")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
    order: Literal["asc", "desc"] = "asc",
) -> list[RunPublic]:
    """The runs matching every filter given, a page of them by id; `X-Total-Count` says how many
    match in all. A naive datetime is UTC."""
    page, total = records.list_runs(
        db,
        surface=surface,
        operator=operator,
        kind=None if kind is None else RunKind(kind),
        status=status,
        since=since,
        until=until,
        limit=limit,
        offset=offset,
        order=order,
    )
    response.headers["X-Total-Count"] = str(total)
    return [run_public(db, r) for r in page]


@router.get("/runs/facets", response_model=RunFacets, responses=ERRORS)
def run_facets(db: Db, _: Viewer) -> RunFacets:
    """The distinct surfaces, operators, kinds and statuses the runs hold."""
    return RunFacets(**records.run_facets(db))


@router.get("/runs/columns", response_model=RunColumnsPublic, responses=ERRORS)
def run_columns(_: Viewer) -> RunColumnsPublic:
    """Every column a plot or an export may ask for, stored and derived, with its unit."""
    names = [*COLUMNS, *samples.DERIVED]
    return RunColumnsPublic(
        stored=list(COLUMNS),
        derived=list(samples.DERIVED),
        units={n: samples.unit(n) for n in names},
    )


def _get_run(db: Session, run_id: int) -> Run:
    return get_or_404(db, Run, run_id, "run")


def _run_by_id(db: Session, run_id: int) -> RunPublic:
    return run_public(db, _get_run(db, run_id))


@router.get("/runs/{run_id:int}", response_model=RunPublic, responses=ERRORS)
def get_run(run_id: Id, db: Db, _: Viewer) -> RunPublic:
    return _run_by_id(db, run_id)


@router.post(
    "/runs/{run_id:int}/stop",
    response_model=RunPublic,
    responses={
        **ERRORS,
        202: {
            "model": RunPublic,
            "description": "the robot stopped; the run's end is still being written (a busy "
            "machine): the run as it stands, and a run event on /ws/events when it has ended",
        },
    },
)
async def stop_run(run_id: Id, engine: DbEngine, svc: Service, _: Operator) -> Any:
    """Never waits for a run being started: it goes onto the loop's queue at once."""
    if svc.active_run != run_id:
        await run_blocking(in_session, engine, _get_run, run_id)  # 404 for a run that never was
    ended = await svc.stop_run(run_id)
    run = await run_blocking(in_session, engine, _run_by_id, run_id)
    if ended is None:
        return JSONResponse(status_code=202, content=jsonable_encoder(run))
    return run


@router.patch("/runs/{run_id:int}", response_model=RunPublic, responses=ERRORS)
def relabel_run(run_id: Id, body: RunUpdate, db: Db, _: Operator) -> RunPublic:
    run = _get_run(db, run_id)
    run.operator_label = body.operator_label
    db.add(run)
    db.commit()
    db.refresh(run)
    return run_public(db, run)


@router.delete("/runs/{run_id:int}", status_code=204, responses=ERRORS)
def delete_run(run_id: Id, db: Db, _: Engineer) -> Response:
    """Engineers only: a recording and its samples are gone for good."""
    delete_run_record(db, run_id)
    return Response(status_code=204)


@router.get(
    "/runs/{run_id:int}/samples",
    response_model=Samples,
    responses={
        **ERRORS,
        200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}}},
    },
)
def run_samples(
    run_id: Id,
    db: Db,
    _: Viewer,
    format: Literal["json", "csv", "parquet"] = "json",
    t0: Annotated[float | None, Query(ge=0.0, le=1e7)] = None,
    t1: Annotated[float | None, Query(ge=0.0, le=1e7)] = None,
    every: Annotated[int, Query(ge=1, le=100000, description="keep every n-th row")] = 1,
    columns: StoredColumns = None,
) -> Any:
    """The run's rows (stored columns only: all, or those named); CSV and Parquet as a download
    named run-{id}.csv / .parquet."""
    names = _columns(columns, derived=False)
    run = _get_run(db, run_id)
    rows = load_rows(db, int(run.id or 0))
    if t0 is not None:
        rows = rows[rows[:, 0] >= t0]
    if t1 is not None:
        rows = rows[rows[:, 0] <= t1]
    rows = rows[::every]
    if format == "json":
        picked = rows[:, [COL[n] for n in names]]
        out = [[None if not math.isfinite(v) else v for v in r] for r in picked.tolist()]
        return Samples(columns=names, rows=out)
    from app.usecases.runfile import write_run_bytes

    data, media = write_run_bytes(rows, dict(run.meta or {}), format, names)
    return Response(
        content=data,
        media_type=media,
        headers={"Content-Disposition": f'attachment; filename="run-{run_id}.{format}"'},
    )


@router.get("/runs/{run_id:int}/envelope", response_model=EnvelopePublic, responses=ERRORS)
def run_envelope(
    run_id: Id,
    db: Db,
    _: Viewer,
    t0: CellTime = None,
    t1: CellTime = None,
    buckets: Annotated[int, Query(ge=1, le=5000)] = 600,
    columns: AnyColumns = None,
    x: Annotated[
        Literal["t", "start", "cycle"],
        Query(
            description="the axis: cell time (s), time from the run's first sample (s), or "
            "cycles along the circle from first contact"
        ),
    ] = "t",
    x0: Annotated[float | None, Query(ge=-1e7, le=1e7, description="the x range's start")] = None,
    x1: Annotated[float | None, Query(ge=-1e7, le=1e7, description="the x range's end")] = None,
) -> EnvelopePublic:
    """Min and max per equal bucket of [t0, t1] (default: the run's whole span) for each
    column: stored ones (controller/record.py) and the derived fenv_n (−fenv_z), fh_n (−fh_z),
    fint_n (−fint_z), fh_t (|(fh_x, fh_y)|), fenv_t (|(fenv_x, fenv_y)|) and speed (|v|). With
    x=cycle the buckets are equal in cycles along the run's circle (0 at its first contact), over
    [x0, x1] (default: every cycle): runs on this axis are aligned by cycle. A window that ends
    before it starts holds nothing."""
    names = _columns(columns, derived=True)
    run = _get_run(db, run_id)
    span = records.sample_span(db, run_id) or (0.0, 0.0)
    if x == "cycle":
        if t0 is not None or t1 is not None:
            raise HTTPException(422, "on the cycle axis give its range as x0 and x1, not t0, t1")
        try:
            circle = WorkpieceCircle.from_meta(run.meta or {}, f"run {run_id}'s metadata")
        except DataError as exc:
            raise HTTPException(409, f"no cycle axis: {exc}") from None
        rows = load_rows(db, run_id)
        along = samples.cycle_axis(rows, circle.center_wp_m[:2], circle.direction)
        finite = along[np.isfinite(along)]
        lo = (float(finite.min()) if finite.size else 0.0) if x0 is None else x0
        hi = (max(float(finite.max()), lo) if finite.size else lo) if x1 is None else x1
        env = samples.envelope_over(along, rows, names, lo, hi, buckets)
    else:
        if (t0 is not None and x0 is not None) or (t1 is not None and x1 is not None):
            raise HTTPException(422, "give the time range as t0, t1 or as x0, x1, not both")
        if x == "start" and (t0 is not None or t1 is not None):
            raise HTTPException(422, "from the run's start give its range as x0 and x1")
        # From the run's start: the same buckets on cell time, the axis shifted by its start.
        off = span[0] if x == "start" else 0.0
        start = t0 if x0 is None else x0 + off
        end = t1 if x1 is None else x1 + off
        lo = span[0] if start is None else start
        hi = max(span[1], lo) if end is None else end
        rows = records.load_rows_between(db, run_id, lo, hi)
        env = samples.envelope(rows, names, lo, hi, buckets)
        if off:
            env = env._replace(t0=env.t0 - off, t1=env.t1 - off, t_s=env.t_s - off)
    return EnvelopePublic(
        run_id=run_id,
        x=x,
        t_start=span[0],
        columns=names,
        t0=env.t0,
        t1=env.t1,
        buckets=env.buckets,
        rows_in_range=env.rows_in_range,
        full_rate=env.full_rate,
        t=env.t_s.tolist(),
        min={c: samples.finite_list(v) for c, v in env.lo.items()},
        max={c: samples.finite_list(v) for c, v in env.hi.items()},
    )


@router.get("/runs/{run_id:int}/path", response_model=ContactPathPublic, responses=ERRORS)
def run_path(
    run_id: Id,
    db: Db,
    _: Viewer,
    buckets: Annotated[int, Query(ge=1, le=100_000)] = 6000,
) -> ContactPathPublic:
    """The pad's path in contact for the force colormap: the in-contact samples in `buckets`
    consecutive groups, from each the sample with the largest F_env,n (so spikes survive); x, y
    are pos_x, pos_y (workpiece frame), as the console's live map draws them."""
    _get_run(db, run_id)
    path = samples.contact_path(load_rows(db, run_id), buckets)
    return ContactPathPublic(
        run_id=run_id,
        n_contact=path.n_contact,
        x_m=samples.finite_list(path.x_m),
        y_m=samples.finite_list(path.y_m),
        fenv_n=samples.finite_list(path.fenv_n),
    )


@router.get("/runs/{run_id:int}/ink", response_model=InkMapPublic, responses=ERRORS)
def run_ink(run_id: Id, when: InkWhen, db: Db, _: Viewer) -> InkMapPublic:
    """The workpiece's ink map as the run started (before: as the loop took the start, the
    spindle still off) or ended (after), the same shape as GET /cell/ink; 404 for a run recorded
    before ink maps were kept, or on a cell without one."""
    ink = records.run_ink(db, run_id, when)
    return InkMapPublic(
        t_s=ink.t_s,
        resolution_m=ink.resolution_m,
        x_m=ink.x_m.tolist(),
        y_m=ink.y_m.tolist(),
        left=ink.left.tolist(),
    )
