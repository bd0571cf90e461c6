"""What the loop publishes each tick: an immutable snapshot of the tick's record row with its
timing, and the loop's health."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from controller.cell import SimTruth
from controller.modes import Mode, Phase
from controller.record import COL
from controller.safety import SafetyEvent


def _xyz(name: str) -> slice:
    """The record row's slice of a vector's columns: "pos" → pos_x, pos_y, pos_z."""
    i = COL[f"{name}_x"]
    return slice(i, i + 3)


_POS, _VEL, _FH, _FINT, _FENV, _FREF, _FDELTA, _VCMD = (
    _xyz(n) for n in ("pos", "vel", "fh", "fint", "fenv", "fref", "fdelta", "vcmd")
)


class LoopTiming(NamedTuple):
    ticks: int
    tick_compute_us_last: float
    tick_compute_us_mean: float
    achieved_hz: float
    lag_ms: float  # wall time ahead of cell time (live), 0 headless
    lag_p99_ms: float  # 99th percentile of the lag over the last ~10 s (live)
    late_ticks: int
    rtf: float  # cell time / wall time since start


class Snapshot(NamedTuple):
    """The loop's state after one tick. Arrays are read-only views of a private copy of the tick's
    record row (see `controller.record.COLUMNS`), so holding a snapshot never races the loop."""

    seq: int
    t_s: float
    mode: Mode
    phase: Phase
    row: np.ndarray  # (N_COLUMNS,) read-only
    origin_m: np.ndarray  # (3,) workpiece frame origin in the world
    in_contact: bool
    contact_point_m: np.ndarray | None
    spindle_on: bool
    tripped: SafetyEvent | None
    timing: LoopTiming
    truth: SimTruth | None  # the simulator's truth of this tick; None on hardware

    @property
    def pos_wp_m(self) -> np.ndarray:
        return self.row[_POS]

    @property
    def pos_m(self) -> np.ndarray:
        return self.row[_POS] + self.origin_m

    @property
    def vel_m_s(self) -> np.ndarray:
        return self.row[_VEL]

    @property
    def f_h(self) -> np.ndarray:
        return self.row[_FH]

    @property
    def f_int(self) -> np.ndarray:
        return self.row[_FINT]

    @property
    def f_env(self) -> np.ndarray:
        return self.row[_FENV]

    @property
    def f_env_n(self) -> float:
        return -float(self.row[COL["fenv_z"]])

    @property
    def mu(self) -> float:
        return float(self.row[COL["mu"]])

    @property
    def ink_removed(self) -> float:
        return float(self.row[COL["ink_removed"]])

    @property
    def f_ref(self) -> np.ndarray:
        return self.row[_FREF]

    @property
    def f_delta(self) -> np.ndarray:
        return self.row[_FDELTA]

    @property
    def v_cmd(self) -> np.ndarray:
        return self.row[_VCMD]

    @property
    def cycles(self) -> float:
        return float(self.row[COL["cycles"]])


class LoopHealth(NamedTuple):
    running: bool  # the loop's thread is alive (live or headless)
    mode: Mode | None  # None before the first tick
    last_tick_age_s: float | None  # wall time since the last tick that read the cell
    heartbeat_age_s: float | None  # wall time since the loop's thread last came round
    failed_ticks: int  # ticks that raised and were turned into a fault
    last_failure: str | None
    failing: bool  # ticks are being tried and fail

    def stale(self, after_s: float, expect_ticks: bool) -> bool:
        """The loop cannot be trusted to act: its thread is gone or stuck, ticks fail, or (paced
        live, where a tick is due every period) nothing has been read for `after_s`."""
        if not self.running or self.heartbeat_age_s is None or self.heartbeat_age_s > after_s:
            return True
        age = self.last_tick_age_s
        if self.failing and (age is None or age > after_s):
            return True
        return expect_ticks and (age is None or age > after_s)
