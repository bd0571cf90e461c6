"""Per-tick records and the bounded buffer recorders drain.

Every tick is one row of float64 columns (below). The buffer is a ring: a reader that falls more
than its capacity behind loses the oldest rows and is told how many.
"""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

if TYPE_CHECKING:
    from controller.cell import CellReading
    from controller.core import TickOutput

COLUMNS: tuple[str, ...] = (
    "t_s",
    "pos_x", "pos_y", "pos_z",  # workpiece frame
    "rel_x", "rel_y", "rel_z",  # relative to the first contact point (NaN before it)
    "vel_x", "vel_y", "vel_z",
    "fh_x", "fh_y", "fh_z",
    "fint_x", "fint_y", "fint_z",
    "fenv_x", "fenv_y", "fenv_z",
    "mu",
    "in_contact",
    "mode",
    "phase",
    "ink_removed",
    "fref_x", "fref_y", "fref_z",
    "fdelta_x", "fdelta_y", "fdelta_z",
    "vcmd_x", "vcmd_y", "vcmd_z",
    "cycles",
    "spindle",
    "hand_x", "hand_y", "hand_z",  # sim truth: force the (virtual) hand put on the handle
    "contact_fx", "contact_fy", "contact_fz",  # sim truth: MuJoCo's force of pad on workpiece
    "local_mu",  # sim truth: the surface's friction coefficient under the pad
)  # fmt: skip
COL = {name: i for i, name in enumerate(COLUMNS)}
N_COLUMNS = len(COLUMNS)


class Drained(NamedTuple):
    rows: np.ndarray  # (n, N_COLUMNS) copy
    cursor: int  # pass back next time
    dropped: int  # rows lost because the reader fell behind


class Rows(Protocol):
    """Where the loop puts its rows: this process's `TickBuffer`, or the cell process's ring in
    shared memory (app/cellproc/ring.py)."""

    @property
    def written(self) -> int: ...

    def append(self, row: np.ndarray) -> None: ...

    def drain(self, cursor: int) -> Drained: ...


class TickBuffer:
    def __init__(self, capacity: int = 1 << 16) -> None:
        # Zeroed pages become resident only as rows first reach them (see `prefault`).
        self._buf = np.zeros((capacity, N_COLUMNS))
        self._cap = capacity
        self._written = 0  # total rows ever written
        self._lock = threading.Lock()

    def prefault(self) -> None:
        """Write every page of the ring now, so that it is resident from the start: a live loop
        then takes no page fault as its ticks first reach them, and the process's memory does
        not grow by the ring's size over its first minutes (44 MB with the loop's default
        capacity, 262 s of ticks at 500 Hz). Headless runs skip it: they are short, and many of
        them share one process."""
        with self._lock:
            if self._written < self._cap:  # rows not yet written: zeros already, touched now
                self._buf[self._written :] = 0.0

    @property
    def written(self) -> int:
        return self._written

    def append(self, row: np.ndarray) -> None:
        with self._lock:
            self._buf[self._written % self._cap] = row
            self._written += 1

    def drain(self, cursor: int) -> Drained:
        with self._lock:
            end = self._written
            start = max(cursor, end - self._cap)
            dropped = start - cursor if cursor < start else 0
            n = end - start
            if n <= 0:
                return Drained(np.zeros((0, N_COLUMNS)), end, 0)
            i0 = start % self._cap
            i1 = i0 + n
            if i1 <= self._cap:
                rows = self._buf[i0:i1].copy()
            else:
                rows = np.concatenate([self._buf[i0:], self._buf[: i1 - self._cap]])
        return Drained(rows, end, dropped)


def tick_row(
    reading: CellReading,
    out: TickOutput,
    v_applied: np.ndarray,
    origin_m: np.ndarray,
    contact_point_m: np.ndarray | None,
) -> np.ndarray:
    """One tick's record row (`COLUMNS`): positions in the workpiece frame, the processed wrench,
    what the controller decided, what the cell applied, and the simulator's truth (NaN on
    hardware)."""
    w = out.wrench
    px, py, pz = reading.tcp_pos_m.tolist()
    ox, oy, oz = origin_m.tolist()
    if contact_point_m is not None:
        cx, cy, cz = contact_point_m.tolist()
        rel = [px - cx, py - cy, pz - cz]
    else:
        rel = [math.nan, math.nan, math.nan]
    truth = reading.truth
    values = [reading.t_s, px - ox, py - oy, pz - oz, *rel]
    values += reading.tcp_vel_m_s.tolist()
    values += w.f_h.tolist()
    values += w.f_int.tolist()
    values += w.f_env.tolist()
    values += [
        w.mu,
        1.0 if w.in_contact else 0.0,
        float(out.mode),
        float(out.phase),
        truth.ink_removed if truth is not None else math.nan,
    ]
    values += out.f_ref.tolist()
    values += out.f_delta.tolist()
    values += v_applied.tolist()
    values += [out.cycles, 1.0 if reading.spindle_on else 0.0]
    if truth is not None:
        values += truth.hand_force_n.tolist()
        values += truth.contact.force_n.tolist()
        values.append(truth.contact.mu)
    else:
        values += [math.nan] * 7
    return np.array(values)
