"""The loop's clock: time per tick section, how late the loop runs (lag), ticks skipped, and the
`LoopTiming` the snapshot carries."""

from __future__ import annotations

import collections
import time

import numpy as np

from controller.snapshot import LoopTiming

SECTIONS = ("commands", "read", "control", "send", "step", "publish")
TIMING_EVERY = 16  # recompute the published timing every this many ticks (the percentile costs)


class CycleTimer:
    def __init__(self) -> None:
        self._sections = [0.0] * len(SECTIONS)  # summed time per section since start
        self.compute_last_s = 0.0
        self.compute_sum_s = 0.0
        self.late = 0  # ticks dropped because the loop fell too far behind (live)
        self.lag_s = 0.0  # wall time ahead of cell time (live)
        self._lags: collections.deque[float] = collections.deque(maxlen=2000)  # ~10 s of wakes
        self._wall0: float | None = None
        self._cell_t0 = 0.0
        self._timing: LoopTiming | None = None

    @property
    def section_s(self) -> np.ndarray:
        """Summed time per section since start (s), a copy."""
        return np.array(self._sections)

    def tick_done(self, marks: tuple[float, ...]) -> None:
        """A tick's section boundaries (perf_counter values, one more than SECTIONS)."""
        # Python floats: numpy's element updates cost more than the arithmetic, every tick.
        m0, m1, m2, m3, m4, m5, m6 = marks
        sec = self._sections
        sec[0] += m1 - m0
        sec[1] += m2 - m1
        sec[2] += m3 - m2
        sec[3] += m4 - m3
        sec[4] += m5 - m4
        sec[5] += m6 - m5
        self.compute_last_s = m6 - m0
        self.compute_sum_s += self.compute_last_s

    def lag(self, lag_s: float) -> None:
        self.lag_s = lag_s
        self._lags.append(lag_s)

    def timing(self, ticks: int, t_s: float) -> LoopTiming:
        """The timing to publish with tick `ticks` at cell time `t_s` (refreshed every few
        ticks)."""
        if self._timing is None or ticks % TIMING_EVERY == 1:
            wall = time.perf_counter()  # read only when the timing is remade
            if self._wall0 is None:
                self._wall0, self._cell_t0 = wall, t_s
            self._timing = self._make(ticks, t_s, wall)
        return self._timing

    def last(self, ticks: int) -> LoopTiming:
        return self._timing or self._make(ticks, self._cell_t0, time.perf_counter())

    def _make(self, ticks: int, t_s: float, wall: float) -> LoopTiming:
        elapsed = wall - (self._wall0 or wall)
        cell_elapsed = t_s - self._cell_t0
        return LoopTiming(
            ticks=ticks,
            tick_compute_us_last=self.compute_last_s * 1e6,
            tick_compute_us_mean=self.compute_sum_s / max(ticks, 1) * 1e6,
            achieved_hz=ticks / elapsed if elapsed > 0 else 0.0,
            lag_ms=self.lag_s * 1e3,
            lag_p99_ms=float(np.percentile(self._lags, 99)) * 1e3 if self._lags else 0.0,
            late_ticks=self.late,
            rtf=cell_elapsed / elapsed if elapsed > 0 else 0.0,
        )

    def breakdown_us(self, ticks: int) -> dict[str, float]:
        """Mean time per tick of each section since start (µs)."""
        n = max(ticks, 1)
        return {name: v / n * 1e6 for name, v in zip(SECTIONS, self._sections, strict=True)}
