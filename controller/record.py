"""Per-tick records and the bounded buffer recorders drain.

Every tick is one row of float64 columns (below). The buffer is a ring: a reader that falls more
than its capacity behind loses the oldest rows and is told how many.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

import numpy as np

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


class TickBuffer:
    def __init__(self, capacity: int = 1 << 16) -> None:
        self._buf = np.zeros((capacity, N_COLUMNS))
        self._cap = capacity
        self._written = 0  # total rows ever written
        self._lock = threading.Lock()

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
