"""The measures of the use-case report, computed from the recorded runs."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from app.usecases.results import AutoMeasures, MeanStd, OperatorBlock, UC3Block
from app.usecases.traces import AutoRun, Demo
from controller.modes import Phase
from models.cycles import cycle_stats
from models.geometry import WorkpieceCircle

DENSE_ARC_DEG = (45.0, 135.0)
POLISH, RETRACT = Phase.POLISH.name.lower(), Phase.RETRACT.name.lower()  # as run files name them


def mean_std(values: ArrayLike) -> MeanStd | None:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return MeanStd(float(a.mean()), float(a.std()))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def in_contact(cols: dict[str, np.ndarray]) -> np.ndarray:
    return np.asarray(cols["in_contact"]) > 0.5


def normal_impulse(cols: dict[str, np.ndarray]) -> float:
    """∫ F_env,n dt over the samples in contact (N·s)."""
    t = np.asarray(cols["t_s"])
    if t.size < 2:
        return 0.0
    dt = float(np.median(np.diff(t)))
    fn = -np.asarray(cols["fenv_z"])
    return float(np.sum(np.clip(fn, 0.0, None)[in_contact(cols)]) * dt)


def auto_measures(run: AutoRun, expert_fenv_n: MeanStd | None) -> AutoMeasures:
    """The AUTO block of report.json for one autonomous run."""
    cols, meta = run.cols, run.meta
    phase = np.asarray(cols["phase"])
    contact = in_contact(cols)
    idx = np.flatnonzero(contact)
    if idx.size:
        # From touchdown (first contact) to the start of the retract (or the end of the run).
        retract = np.flatnonzero(phase == RETRACT)
        end = int(retract[0]) if retract.size else len(phase)
        window = contact[idx[0] : max(end, idx[0] + 1)]
        contact_fraction = float(window.mean())
    else:
        contact_fraction = 0.0
    polish = phase == POLISH
    fn = -np.asarray(cols["fenv_z"])
    fdelta = -np.asarray(cols["fdelta_z"])
    cx, cy = run.circle.center_xy
    r = np.hypot(np.asarray(cols["pos_x"]) - cx, np.asarray(cols["pos_y"]) - cy)
    path_err = np.abs(r - run.circle.radius_m)[polish]
    return AutoMeasures(
        ink_removed=float(meta["ink_removed"]),
        contact_fraction=contact_fraction,
        fenv_n=mean_std(fn[polish & contact]),
        expert_fenv_n=expert_fenv_n,
        fdelta_n=mean_std(fdelta[polish]),
        alpha=float(meta["alpha"]),
        path_error_m=float(path_err.mean()) if path_err.size else None,
        cycles=int(math.floor(float(meta["cycles"]) + 1e-6)),
        safety_trips=len(meta["safety_events"]),
    )


def _in_arc(cols: dict[str, np.ndarray], circle: WorkpieceCircle) -> np.ndarray:
    cx, cy = circle.center_xy
    ang = np.degrees(np.arctan2(cols["pos_y"] - cy, cols["pos_x"] - cx)) % 360.0
    a0, a1 = DENSE_ARC_DEG
    polish = np.asarray(cols["phase"]) == POLISH
    return polish & in_contact(cols) & ((ang - a0) % 360.0 <= (a1 - a0) % 360.0)


def uc3_measures(alone: AutoRun, pushed: AutoRun, push_n: float) -> UC3Block:
    """The UC3 block: ink left in the dense arc, and how much of the push reached the surface."""
    fa = -alone.cols["fenv_z"][_in_arc(alone.cols, alone.circle)]
    fp = -pushed.cols["fenv_z"][_in_arc(pushed.cols, pushed.circle)]
    amp = (float(fp.mean()) - float(fa.mean())) / push_n if fa.size and fp.size else math.nan
    return UC3Block(
        dense_ink_left_alone=_finite(alone.dense_left),
        dense_ink_left_with_intervention=_finite(pushed.dense_left),
        push_amplification=_finite(amp),
        safety_trips=len(alone.meta["safety_events"]) + len(pushed.meta["safety_events"]),
    )


def cycle_block(demos: list[Demo]) -> dict[str, np.ndarray]:
    keys = ("max_fh_n", "max_fh_t", "max_fenv_t", "max_speed", "max_mu")
    acc: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for d in demos:
        cs = cycle_stats(d.cols, d.circle.center_xy, d.circle.direction)
        for k in keys:
            acc[k].append(getattr(cs, k))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in acc.items()}


def uc1_block(demos: list[Demo], stats: dict[str, np.ndarray]) -> OperatorBlock:
    removed = [float(d.meta["ink_removed"]) for d in demos]
    per_impulse = [float(d.meta["ink_removed"]) / max(normal_impulse(d.cols), 1e-9) for d in demos]
    return OperatorBlock(
        max_fh_n=mean_std(stats["max_fh_n"]),
        max_fh_t=mean_std(stats["max_fh_t"]),
        ink_removed=float(np.mean(removed)),
        ink_per_impulse=float(np.mean(per_impulse)),
        ink_uniformity=float(np.mean([d.ink_uniformity for d in demos])),
    )


def expert_fenv_n(demos: list[Demo]) -> MeanStd | None:
    """The expert's pressing force on a surface: F_env,n in contact, over all its trials."""
    fn = [-d.cols["fenv_z"][in_contact(d.cols)] for d in demos]
    return mean_std(np.concatenate(fn)) if fn else None
