"""Cycle segmentation of a circular trial and per-cycle statistics (thesis Figs. 3.2b, 4.1).

A cycle is one full turn of the tool about the circle's centre, counted from the first contact
point by the unwrapped angle (direction-signed), over the samples in contact.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class CycleStats(NamedTuple):
    """Per-cycle maxima, each shape (n_cycles,)."""

    max_fh_n: np.ndarray  # normal human force, −F_h,z
    max_fh_t: np.ndarray  # tangential human force, |(F_h,x, F_h,y)|
    max_fenv_t: np.ndarray  # |(F_env,x, F_env,y)|
    max_speed: np.ndarray  # tangential speed
    max_mu: np.ndarray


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
    """Per-cycle maxima over the in-contact samples of a run's columns (workpiece frame).

    Only whole cycles count: a last partial turn shorter than `min_fraction` of a cycle is dropped.
    """
    contact = np.asarray(cols["in_contact"], dtype=bool)
    idx = np.flatnonzero(contact)
    if idx.size == 0:
        empty = np.zeros(0)
        return CycleStats(empty, empty, empty, empty, empty)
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
    out: list[list[float]] = [[], [], [], [], []]
    for c in range(n_full):
        m = (cyc == c) & keep
        if not m.any():
            continue
        for lst, arr in zip(out, (fh_n, fh_t, fenv_t, speed, mu), strict=True):
            lst.append(float(np.max(arr[m])))
    return CycleStats(*(np.asarray(v) for v in out))
