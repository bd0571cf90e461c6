"""Run records in the database: surfaces seeded, samples loaded, a run's facts written when it ends
(by the recorder, or at start-up for runs a crash left recording). Blocking: call from a worker
thread, never from the event loop."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from typing import Any, Literal

import numpy as np
from sqlalchemy import Engine, func
from sqlmodel import Session, col, select

from app.services.errors import Conflict, NotFound
from app.services.inkmaps import InkMap, decode
from app.tables import (
    InkWhen,
    Run,
    RunInk,
    RunKind,
    RunStatus,
    SafetyEventRow,
    SampleChunk,
    Surface,
)
from app.usecases.runfile import to_columns
from controller.record import COL, N_COLUMNS
from models.cycles import cycle_stats, unwrapped_angle
from models.geometry import CENTER_KEY, WorkpieceCircle
from sim.surfaces import PRESETS, SurfaceSpec

# A demonstration that started with less than this share of the ink left polished a clean board:
# its forces are not the ones the marked board needs. Trained on, but flagged.
CLEAN_BOARD_SHARE = 0.2


def ink_left_at_start(r: Run) -> float | None:
    v = (r.meta or {}).get("ink_left_start")
    return float(v) if isinstance(v, int | float) else None


def clean_board_warning(ink_left: float | None) -> str | None:
    """What to tell whoever starts, or trains on, a run on a board with this much ink left."""
    if ink_left is None or ink_left >= CLEAN_BOARD_SHARE:
        return None
    return (
        f"{ink_left:.0%} of the ink is left, less than {CLEAN_BOARD_SHARE:.0%}: the board is "
        "nearly clean; start on a fresh workpiece to demonstrate what the marked board needs"
    )


def surface_spec(row: Surface) -> SurfaceSpec:
    return SurfaceSpec(
        name=row.name,
        label=row.label,
        friction_mean=row.friction_mean,
        friction_std=row.friction_std,
        friction_scale_m=row.friction_scale_m,
        friction_seed=row.friction_seed,
        contact_stiffness_n_per_m=row.contact_stiffness_n_per_m,
        ink_removal_per_pa=row.ink_removal_per_pa,
    )


def seed_surfaces(engine: Engine) -> None:
    with Session(engine) as s:
        existing = {r.name for r in s.exec(select(Surface)).all()}
        for spec in PRESETS.values():
            if spec.name not in existing:
                s.add(Surface(**spec.model_dump()))
        s.commit()


def surface_named(s: Session, name: str) -> Surface:
    row = s.exec(select(Surface).where(Surface.name == name)).first()
    if row is None:
        raise NotFound(f"no surface named {name!r}")
    return row


def utc(dt: datetime) -> datetime:
    """A datetime as UTC; a naive one is taken to be UTC already. One beyond the calendar's ends
    once shifted to UTC is held at the end it passed."""
    if dt.tzinfo is None:
        return dt.replace(tzinfo=UTC)
    try:
        return dt.astimezone(UTC)
    except OverflowError:
        return (datetime.min if dt.year == datetime.min.year else datetime.max).replace(tzinfo=UTC)


def list_runs(
    s: Session,
    *,
    surface: str | None = None,
    operator: str | None = None,
    kind: RunKind | None = None,
    status: RunStatus | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
    limit: int = 1000,
    offset: int = 0,
    order: Literal["asc", "desc"] = "asc",
) -> tuple[list[Run], int]:
    """One page of the runs matching every filter given (by id, `order`), and how many match in
    all. `since` and `until` bound `started_at`, both inclusive."""
    where: list[Any] = []
    if surface is not None:
        where.append(Run.surface_id == surface_named(s, surface).id)
    if operator is not None:
        where.append(Run.operator_label == operator)
    if kind is not None:
        where.append(Run.kind == kind.value)
    if status is not None:
        where.append(Run.status == status.value)
    if since is not None:
        where.append(col(Run.started_at) >= utc(since))
    if until is not None:
        where.append(col(Run.started_at) <= utc(until))
    total = s.exec(select(func.count()).select_from(Run).where(*where)).one()
    by_id = col(Run.id).desc() if order == "desc" else col(Run.id)
    page = s.exec(select(Run).where(*where).order_by(by_id).offset(offset).limit(limit)).all()
    return list(page), int(total)


def run_facets(s: Session) -> dict[str, list[str]]:
    """The distinct values the runs hold, to filter by: surfaces (by name), operators (the
    labels given, blank ones left out), kinds and statuses; each sorted."""

    def distinct(column: Any, *where: Any) -> list[str]:
        q = select(column).where(*where).distinct().order_by(column)
        return [str(v) for v in s.exec(q).all()]

    return {
        "surfaces": distinct(
            col(Surface.name), col(Surface.id).in_(select(Run.surface_id).distinct())
        ),
        "operators": distinct(col(Run.operator_label), col(Run.operator_label) != ""),
        "kinds": distinct(col(Run.kind)),
        "statuses": distinct(col(Run.status)),
    }


def delete_run(s: Session, run_id: int) -> None:
    """Delete a run, its samples and ink maps; its safety events stay, no longer linked to it."""
    run = s.get(Run, run_id)
    if run is None:
        raise NotFound(f"no run {run_id}")
    if run.status == RunStatus.RECORDING.value:
        raise Conflict(f"run {run_id} is recording; stop it first")
    for c in s.exec(select(SampleChunk).where(SampleChunk.run_id == run_id)).all():
        s.delete(c)
    for m in s.exec(select(RunInk).where(RunInk.run_id == run_id)).all():
        s.delete(m)
    for e in s.exec(select(SafetyEventRow).where(SafetyEventRow.run_id == run_id)).all():
        e.run_id = None
        s.add(e)
    s.delete(run)
    s.commit()


def load_rows(s: Session, run_id: int) -> np.ndarray:
    """Every row of a run, in tick order (the chunks' bytes, not ORM objects)."""
    chunks = s.exec(
        select(SampleChunk.n_rows, SampleChunk.n_cols, SampleChunk.data)
        .where(SampleChunk.run_id == run_id)
        .order_by(col(SampleChunk.seq))
    ).all()
    if not chunks:
        return np.zeros((0, N_COLUMNS))
    return np.concatenate([np.frombuffer(d, dtype="<f8").reshape(n, m) for n, m, d in chunks])


def sample_span(s: Session, run_id: int) -> tuple[float, float] | None:
    """The cell times of a run's first and last sample; None without samples."""
    t0, t1 = s.exec(
        select(func.min(SampleChunk.t0_s), func.max(SampleChunk.t1_s)).where(
            SampleChunk.run_id == run_id
        )
    ).one()
    return None if t0 is None else (float(t0), float(t1))


def load_rows_between(s: Session, run_id: int, t0: float, t1: float) -> np.ndarray:
    """A run's rows with t0 ≤ t_s ≤ t1, reading only the chunks that overlap (their bytes, not
    ORM objects)."""
    chunks = s.exec(
        select(SampleChunk.n_rows, SampleChunk.n_cols, SampleChunk.data)
        .where(SampleChunk.run_id == run_id)
        .where(col(SampleChunk.t1_s) >= t0)
        .where(col(SampleChunk.t0_s) <= t1)
        .order_by(col(SampleChunk.seq))
    ).all()
    if not chunks:
        return np.zeros((0, N_COLUMNS))
    rows = np.concatenate([np.frombuffer(d, dtype="<f8").reshape(n, m) for n, m, d in chunks])
    t = rows[:, COL["t_s"]]
    # In tick order: the range is one slice (a view).
    return rows[int(np.searchsorted(t, t0, "left")) : int(np.searchsorted(t, t1, "right"))]


def run_ink(s: Session, run_id: int, when: InkWhen) -> InkMap:
    """The workpiece's ink map as run `run_id` started (before) or ended (after)."""
    run = s.get(Run, run_id)
    if run is None:
        raise NotFound(f"no run {run_id}")
    row = s.exec(
        select(RunInk).where(RunInk.run_id == run_id).where(RunInk.when == when.value)
    ).first()
    if row is None:
        if when is InkWhen.AFTER and run.status == RunStatus.RECORDING.value:
            raise NotFound(f"run {run_id} is still recording: its ink map after comes as it ends")
        raise NotFound(
            f"run {run_id} has no ink map {when.value} it: it was recorded before ink maps were "
            "kept with runs, or on a cell without an ink map"
        )
    return decode(row.t_s, row.resolution_m, row.n_cells, row.data)


def finish_run(
    s: Session, run_id: int, status: RunStatus, ended_at: datetime | None = None
) -> Run | None:
    """Write a run's end: status, end time, cycle statistics and the outcome in `meta`.

    `ended_at` defaults to now; for a run a crash interrupted, pass the time of its last sample."""
    run = s.get(Run, run_id)
    if run is None:
        return None
    rows = load_rows(s, run_id)
    run.status = status.value
    run.ended_at = ended_at or datetime.now(UTC)
    run.n_samples = int(rows.shape[0])
    run.cycle_stats = _stats(rows, run.meta)
    run.meta = {**dict(run.meta or {}), **outcome(rows, run.meta)}
    s.add(run)
    s.commit()
    s.refresh(run)
    return run


def outcome(rows: np.ndarray, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a run did, from its rows: first contact, the ink left at its start and end and what
    it removed, duration, cycles, forces. `meta`: the run's, whose circle counts the cycles of a
    demonstration (the controller counts an autonomous run's only)."""
    out: dict[str, Any] = {}
    if not len(rows):
        return out
    contact = rows[rows[:, COL["in_contact"]] > 0]
    if len(contact):
        out["first_contact_wp_m"] = contact[0, 1:4].tolist()
    # What this run removed, as a fraction of the ink marked; and what was left, before and after.
    ink = rows[:, COL["ink_removed"]]
    if np.isfinite(ink[0]) and np.isfinite(ink[-1]):
        out["ink_removed"] = float(ink[-1] - ink[0])
        out["ink_left_start"] = float(1.0 - ink[0])
        out["ink_left"] = float(1.0 - ink[-1])
    out["duration_s"] = float(rows[-1, 0] - rows[0, 0])
    out["cycles_done"] = float(rows[-1, COL["cycles"]])
    if out["cycles_done"] == 0.0 and len(contact) and meta and CENTER_KEY in meta:
        # Turns about the circle's centre while in contact, in the run's direction.
        circle = WorkpieceCircle.from_meta(meta, "the run's metadata")
        phase = unwrapped_angle(
            contact[:, COL["pos_x"]], contact[:, COL["pos_y"]], circle.center_xy
        )
        turns = float(np.max(circle.direction * phase)) / (2 * math.pi)
        out["cycles_done"] = max(turns, 0.0)
    if len(contact):
        fn = -contact[:, COL["fenv_z"]]
        out["mean_fenv_n"] = float(fn.mean())
        out["max_fenv_n"] = float(fn.max())
    return out


def _stats(rows: np.ndarray, meta: dict[str, Any]) -> dict[str, Any]:
    """Per-cycle statistics about the run's circle; none for a run that has no circle (a run
    stored without one, by hand)."""
    if not len(rows) or CENTER_KEY not in meta:
        return {}
    circle = WorkpieceCircle.from_meta(meta, "the run's metadata")
    st = cycle_stats(to_columns(rows), circle.center_xy, circle.direction)
    # JSON has no NaN: a value the run cannot give (no ink model) is null.
    return {
        k: [v if math.isfinite(v) else None for v in getattr(st, k).tolist()] for k in st._fields
    }


def mark_interrupted(engine: Engine) -> int:
    """Runs a crash left recording are marked interrupted, with their facts: they end at their last
    sample (start time plus the cell time they span), with cycle statistics and duration.

    A run whose facts cannot be computed from what it stored (its metadata or rows do not make
    sense) is still marked interrupted, with its sample count and the reason in `meta`: one bad run
    must not keep the server from starting."""
    with Session(engine) as s:
        ids = [
            int(r.id or 0)
            for r in s.exec(select(Run).where(Run.status == RunStatus.RECORDING.value)).all()
        ]
    for run_id in ids:
        with Session(engine) as s:
            run = s.get(Run, run_id)
            if run is None:
                continue
            span = s.exec(
                select(
                    func.min(SampleChunk.t0_s),
                    func.max(SampleChunk.t1_s),
                    func.sum(SampleChunk.n_rows),
                ).where(SampleChunk.run_id == run_id)
            ).one()
            started = run.started_at
            if started.tzinfo is None:
                started = started.replace(tzinfo=UTC)
            t0, t1, n_rows = span
            ended = started + timedelta(seconds=float(t1 - t0)) if t0 is not None else started
            try:
                finish_run(s, run_id, RunStatus.INTERRUPTED, ended_at=ended)
            except ValueError as exc:  # its rows or metadata do not make sense (DataError too)
                s.rollback()
                run = s.get(Run, run_id)
                if run is None:
                    continue
                run.status = RunStatus.INTERRUPTED.value
                run.ended_at = ended
                run.n_samples = int(n_rows or 0)
                run.meta = {**dict(run.meta or {}), "finish_error": f"{type(exc).__name__}: {exc}"}
                s.add(run)
                s.commit()
    return len(ids)
