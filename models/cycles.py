"""Cycle segmentation of a circular trial and per-cycle statistics (thesis Figs. 3.2b, 4.1).

A cycle is one full turn of the tool about the circle's centre, counted from the first contact
point by the unwrapped angle (direction-signed), over the samples in contact.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class CycleStats(NamedTuple):
    """Per-cycle statistics, each shape (n_cycles,): maxima and the mean speed over the cycle's
    samples in contact, and the ink it removed."""

    max_fh_n: np.ndarray  # normal human force, −F_h,z
    max_fh_t: np.ndarray  # tangential human force, |(F_h,x, F_h,y)|
    max_fenv_t: np.ndarray  # |(F_env,x, F_env,y)|
    max_speed: np.ndarray  # tangential speed
    max_mu: np.ndarray
    mean_speed: np.ndarray  # tangential speed (m/s)
    # Fraction of the workpiece's ink removed during the cycle (NaN without an `ink_removed`
    # column, or where it is NaN: a cell without an ink model).
    ink_removed: np.ndarray


def unwrapped_angle(x_m: np.ndarray, y_m: np.ndarray, center_xy: tuple[float, float]) -> np.ndarray:
    """Angle about the centre, unwrapped, starting at 0 at the first sample (rad)."""
    ang = np.unwrap(np.arctan2(y_m - center_xy[1], x_m - center_xy[0]))
    return ang - ang[0] if ang.size else ang


def cycle_index(phase_rad: np.ndarray, direction: int = 1) -> np.ndarray:
    """Which cycle (0, 1, …) each sample belongs to, from the unwrapped phase."""
    return np.floor(np.maximum(direction * phase_rad, 0.0) / (2 * math.pi)).astype(int)


def cycle_stats(
    cols: dict[str, np.ndarray],
    center_xy: tuple[float, float],
    direction: int = 1,
    min_fraction: float = 0.9,
) -> CycleStats:
    """Per-cycle statistics over the in-contact samples of a run's columns (workpiece frame); the
    ink a cycle removed is the rise of the cumulative `ink_removed` column from the cycle's
    beginning to its last sample.

    Only whole cycles count: a last partial turn shorter than `min_fraction` of a cycle is dropped.
    """
    contact = np.asarray(cols["in_contact"], dtype=bool)
    idx = np.flatnonzero(contact)
    if idx.size == 0:
        empty = np.zeros(0)
        return CycleStats(*(empty for _ in CycleStats._fields))
    sl = slice(idx[0], idx[-1] + 1)
    x, y = cols["pos_x"][sl], cols["pos_y"][sl]
    phase = unwrapped_angle(x, y, center_xy)
    cyc = cycle_index(phase, direction)
    total_turns = float(np.max(direction * phase)) / (2 * math.pi)
    n_full = int(total_turns)
    if total_turns - n_full >= min_fraction:
        n_full += 1
    keep = contact[sl]
    fh_n = -cols["fh_z"][sl]
    fh_t = np.hypot(cols["fh_x"][sl], cols["fh_y"][sl])
    fenv_t = np.hypot(cols["fenv_x"][sl], cols["fenv_y"][sl])
    speed = np.hypot(cols["vel_x"][sl], cols["vel_y"][sl])
    mu = cols["mu"][sl]
    # The cumulative fraction removed, from the sample before the first contact on (the ink the
    # first contact sample removed counts in cycle 0).
    start = max(idx[0] - 1, 0)
    ink_all = cols.get("ink_removed")
    ink = (
        np.full(sl.stop - start, math.nan)
        if ink_all is None
        else np.asarray(ink_all[start : sl.stop], dtype=float)
    )
    ink_before = ink[0]  # what was removed before the cycle began
    maxima: list[list[float]] = [[], [], [], [], []]
    means: list[float] = []
    removed: list[float] = []
    for c in range(n_full):
        in_cycle = np.flatnonzero(cyc == c)
        if not in_cycle.size:
            continue
        ink_after = ink[in_cycle[-1] + idx[0] - start]
        m = (cyc == c) & keep
        if m.any():
            for lst, arr in zip(maxima, (fh_n, fh_t, fenv_t, speed, mu), strict=True):
                lst.append(float(np.max(arr[m])))
            means.append(float(np.mean(speed[m])))
            removed.append(float(ink_after - ink_before))
        ink_before = ink_after
    return CycleStats(*(np.asarray(v) for v in (*maxima, means, removed)))
