"""Force-reference sources for autonomous mode: what F_ref the robot presses and moves with.

A source sees the same processed state a learned model would and returns F_ref (3,), world frame,
DESIGN.md's signs (pressing down is F_ref,z < 0). The learned model plugs in behind this protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from controller.errors import ConfigError


def phase_bin(phase_rad: float | np.ndarray, bins: int) -> np.ndarray:
    """Which of `bins` equal bins of one cycle a phase falls in (any number of cycles, either
    sign): an int array of phase_rad's shape."""
    return ((np.mod(phase_rad, 2 * math.pi) / (2 * math.pi)) * bins).astype(int) % bins


@dataclass(frozen=True)
class ReferenceInput:
    """State handed to a source each tick (arrays (3,), world frame)."""

    t_s: float
    pos_rel_m: np.ndarray  # relative to the run's first contact point
    vel_m_s: np.ndarray
    f_env: np.ndarray
    mu: float
    phase_rad: float  # angle about the circle centre, unwrapped, from touchdown (direction-signed)


@runtime_checkable
class ForceReferenceSource(Protocol):
    name: str

    def reset(self) -> None: ...

    def reference(self, x: ReferenceInput) -> np.ndarray: ...


class ConstantSource:
    """A constant reference force, e.g. (0, 0, −10): press with 10 N."""

    def __init__(self, force_n: tuple[float, float, float] | np.ndarray) -> None:
        f = np.asarray(force_n, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ConfigError(f"constant reference must be 3 finite numbers, got {force_n!r}")
        self.force_n = f
        self.name = "constant"

    def reset(self) -> None:
        pass

    def reference(self, x: ReferenceInput) -> np.ndarray:
        return self.force_n


class ReplaySource:
    """Record-and-play: the mean recorded F_h as a function of phase along the circle.

    Built from a demonstration's contact samples: phase (rad, unwrapped from the first contact) and
    F_h (N, shape (n, 3)). Forces are binned by phase modulo one cycle and averaged.
    """

    def __init__(self, phase_rad: np.ndarray, f_h_n: np.ndarray, bins: int = 180) -> None:
        phase = np.asarray(phase_rad, dtype=float)
        f = np.asarray(f_h_n, dtype=float)
        if phase.ndim != 1 or f.shape != (phase.size, 3) or phase.size < bins:
            raise ConfigError(
                f"replay needs phase (n,) and F_h (n, 3) with n ≥ {bins}, "
                f"got {phase.shape}, {f.shape}"
            )
        idx = phase_bin(phase, bins)
        table = np.zeros((bins, 3))
        counts = np.bincount(idx, minlength=bins)
        for axis in range(3):
            table[:, axis] = np.bincount(idx, weights=f[:, axis], minlength=bins)
        filled = counts > 0
        if not filled.any():
            raise ConfigError("replay data cover no phase bin")
        table[filled] /= counts[filled, None]
        # Bins the demonstration never visited take their nearest visited neighbour's value.
        if not filled.all():
            centres = np.flatnonzero(filled)
            for b in np.flatnonzero(~filled):
                dist = np.minimum(np.abs(centres - b), bins - np.abs(centres - b))
                table[b] = table[centres[int(np.argmin(dist))]]
        self.table = table
        self.bins = bins
        self.name = "replay"

    def reset(self) -> None:
        pass

    def reference(self, x: ReferenceInput) -> np.ndarray:
        return self.table[int(phase_bin(x.phase_rad, self.bins))]
