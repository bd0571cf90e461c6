"""The trends' normal bands: where a signal normally lies on a surface, from the runs that taught
the surface's active model (the demonstrations its skill came from), or, before any model is
active there, from the surface's completed demonstrations. The console draws them behind the
live trends; they are not limits (those are the safety layer's, GET /api/v1/safety/limits).

Rules, over those runs:
- forces: ± 125 % of the largest human force of any cycle, normal or tangential;
- F_env,n: from 75 % of the lowest to 125 % of the highest run's mean pressing force;
- speed: from 70 % of the slowest to 130 % of the fastest run's mean speed along the circle
  (2π r × cycles done / duration);
- μ: the surface's friction, mean ± max(3σ, 10 % of the mean), from the surface itself.

Blocking: call from a worker thread, never from the event loop."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from sqlmodel import Session, col, select

from app.services.learning import model_row, trained_on
from app.services.runs import surface_named
from app.tables import Run, RunKind, RunStatus

FORCE_MARGIN = 1.25
FENV_LOW, FENV_HIGH = 0.75, 1.25
SPEED_LOW, SPEED_HIGH = 0.7, 1.3
MU_SIGMAS, MU_SHARE = 3.0, 0.1

# Each rule in words, for the trends' notes.
RULES = {
    "forces": f"±{FORCE_MARGIN:.0%} of the largest human force of a cycle (normal or tangential)",
    "fenv_n": f"{FENV_LOW:.0%} of the lowest to {FENV_HIGH:.0%} of the highest run's mean F_env,n",
    "speed": f"{SPEED_LOW:.0%} of the slowest to {SPEED_HIGH:.0%} of the fastest run's mean "
    "speed along the circle",
    "mu": f"the surface's friction, mean ± max({MU_SIGMAS:g}σ, {MU_SHARE:.0%})",
}

Band = tuple[float, float] | None


class Bands(NamedTuple):
    surface: str
    model_id: int | None  # whose training runs the bands come from; None: the demonstrations
    run_ids: list[int]
    source: str  # in words, for the trends' notes
    forces: Band
    fenv_n: Band
    speed: Band
    mu: Band


def _finite(values: list[Any]) -> list[float]:
    out = []
    for v in values:
        if isinstance(v, int | float) and math.isfinite(float(v)):
            out.append(float(v))
    return out


def _speed(r: Run) -> float | None:
    m = r.meta or {}
    radius, cycles, duration = m.get("circle_radius_m"), m.get("cycles_done"), m.get("duration_s")
    if not all(isinstance(v, int | float) for v in (radius, cycles, duration)):
        return None
    if not (duration and duration > 0 and cycles and cycles > 0 and radius and radius > 0):
        return None
    return 2.0 * math.pi * float(radius) * float(cycles) / float(duration)


def bands_from(runs: list[Run]) -> tuple[Band, Band, Band]:
    """forces, F_env,n and speed over the runs (None where none of them says)."""
    peaks = _finite(
        [
            v
            for r in runs
            for k in ("max_fh_n", "max_fh_t")
            for v in ((r.cycle_stats or {}).get(k) or [])
        ]
    )
    hi = FORCE_MARGIN * max(peaks) if peaks else None
    forces = None if hi is None else (-hi, hi)
    fenv = _finite([(r.meta or {}).get("mean_fenv_n") for r in runs])
    fenv_n = (FENV_LOW * min(fenv), FENV_HIGH * max(fenv)) if fenv else None
    v = [s for s in (_speed(r) for r in runs) if s is not None]
    speed = (SPEED_LOW * min(v), SPEED_HIGH * max(v)) if v else None
    return forces, fenv_n, speed


def bands(db: Session, surface_name: str) -> Bands:
    surface = surface_named(db, surface_name)
    model_id = surface.active_model_id
    runs: list[Run] = []
    if model_id is not None:
        ids = trained_on(db, model_row(db, model_id))
        if ids:
            runs = list(db.exec(select(Run).where(col(Run.id).in_(ids)).order_by(col(Run.id))))
        source = (
            f"the {len(runs)} run(s) that trained model {model_id}, active here"
            if runs
            else f"model {model_id} is active here, but the runs that trained it are not stored"
        )
    else:
        runs = list(
            db.exec(
                select(Run)
                .where(Run.surface_id == surface.id)
                .where(Run.kind == RunKind.DEMONSTRATION.value)
                .where(Run.status == RunStatus.COMPLETED.value)
                .order_by(col(Run.id))
            )
        )
        source = (
            f"the {len(runs)} completed demonstration(s) here (no model is active here)"
            if runs
            else "no completed demonstration here yet"
        )
    forces, fenv_n, speed = bands_from(runs)
    w = max(MU_SIGMAS * surface.friction_std, MU_SHARE * surface.friction_mean)
    mu = (max(0.0, surface.friction_mean - w), surface.friction_mean + w)
    return Bands(
        surface.name, model_id, [int(r.id or 0) for r in runs], source, forces, fenv_n, speed, mu
    )
