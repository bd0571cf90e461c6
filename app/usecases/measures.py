"""The measures of the use-case report, computed from the recorded runs."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from app.usecases.results import AutoMeasures, MeanStd, OperatorBlock, Shares, UC3Block
from app.usecases.traces import AutoRun, Demo
from controller.modes import Phase
from models.cycles import cycle_stats
from models.geometry import WorkpieceCircle
from sim.operators import variance_shares

DENSE_ARC_DEG = (45.0, 135.0)
PROFILE_BINS = 36  # phase bins of the pressing-force profile (10° each)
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


def fenv_n_profile(
    cols: dict[str, np.ndarray],
    circle: WorkpieceCircle,
    polish_only: bool = False,
    bins: int = PROFILE_BINS,
) -> np.ndarray:
    """Mean F_env,n (N) in contact by phase along the circle (bins,), NaN where a bin is empty.

    The phase is the angle about the circle's centre in its direction of travel. With
    `polish_only` (an autonomous run) only its polish phase counts."""
    mask = in_contact(cols)
    if polish_only:
        mask = mask & (np.asarray(cols["phase"]) == POLISH)
    cx, cy = circle.center_xy
    ang = np.arctan2(np.asarray(cols["pos_y"]) - cy, np.asarray(cols["pos_x"]) - cx)
    b = np.floor(((circle.direction * ang) % (2 * math.pi)) / (2 * math.pi) * bins).astype(int)
    b = np.minimum(b, bins - 1)[mask]
    fn = -np.asarray(cols["fenv_z"])[mask]
    n = np.bincount(b, minlength=bins)
    total = np.bincount(b, weights=fn, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        out: np.ndarray = np.where(n > 0, total / np.maximum(n, 1), np.nan)
    return out


def demos_profile(demos: list[Demo]) -> np.ndarray:
    """The demonstrations' mean F_env,n by phase: each trial's profile, averaged."""
    if not demos:
        return np.full(PROFILE_BINS, np.nan)
    return np.nanmean(np.stack([fenv_n_profile(d.cols, d.circle) for d in demos]), axis=0)


def profile_corr(run: AutoRun, reference: np.ndarray | None) -> float:
    """Pearson r between an autonomous run's F_env,n by phase and a reference profile."""
    if reference is None:
        return math.nan
    a = fenv_n_profile(run.cols, run.circle, polish_only=True)
    ok = np.isfinite(a) & np.isfinite(reference)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(reference[ok]) == 0:
        return math.nan
    return float(np.corrcoef(a[ok], reference[ok])[0, 1])


def auto_measures(
    run: AutoRun, expert_fenv_n: MeanStd | None, expert_profile: np.ndarray | None = None
) -> AutoMeasures:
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
        profile_corr=_finite(profile_corr(run, expert_profile)),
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
        variance_shares=_shares(demos, per_cycle_max=False),
        variance_shares_max_fh_n=_shares(demos, per_cycle_max=True),
    )


def _shares(demos: list[Demo], per_cycle_max: bool) -> Shares:
    logs = [d.habits for d in demos if d.habits is not None]
    v = variance_shares(logs, per_cycle_max=per_cycle_max)
    return Shares(posture=v.posture, sight=v.sight, noise=v.noise)


def expert_fenv_n(demos: list[Demo]) -> MeanStd | None:
    """The expert's pressing force on a surface: F_env,n in contact, over all its trials."""
    fn = [-d.cols["fenv_z"][in_contact(d.cols)] for d in demos]
    return mean_std(np.concatenate(fn)) if fn else None
