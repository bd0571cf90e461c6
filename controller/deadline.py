"""Pacing on absolute deadlines for a loop that owns its thread (the cell process).

Tick n is due at `t0 + n·period` on a fixed grid, so a late tick never shifts the ticks after it
(a relative `sleep(period)` would drift by every wake-up delay). The pacer sleeps until shortly
before a deadline and spins on the clock for the rest, because a sleep's wake-up jitter is tens of
microseconds at best while reading the clock costs well under one. A tick that starts more than
half a period late is run once and the grid points already passed are skipped: a burst of
catch-up ticks would only hand the plant commands computed for moments already gone.

Each tick's start error (start minus deadline) goes into a histogram sized once, so the loop
records its own jitter without growing anything per tick. Clock and sleep are injectable so the
behaviour can be checked exactly, without wall time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

BIN_NS = 1_000  # histogram resolution: 1 µs
RANGE_NS = 20_000_000  # errors up to 20 ms are binned; beyond that they share the overflow bin


class PeriodStats:
    """Start-time error of each tick against its deadline, in a fixed histogram (no allocation per
    tick).

    `bin_ns`-wide bins cover [0, range_ns); one overflow bin holds the rest, whose quantiles are
    reported as the maximum seen. A negative error (a clock read before the deadline) counts as on
    time, in the first bin.
    """

    def __init__(self, bin_ns: int = BIN_NS, range_ns: int = RANGE_NS) -> None:
        if bin_ns <= 0 or range_ns < bin_ns:
            raise ValueError(
                f"need 0 < bin_ns <= range_ns, got bin_ns={bin_ns}, range_ns={range_ns}"
            )
        self.bin_ns = bin_ns
        self._n_bins = range_ns // bin_ns  # the overflow bin is index _n_bins
        self._bins = [0] * (self._n_bins + 1)
        self.count = 0  # errors added since the last reset
        self.late = 0  # ticks the pacer found late (it sets this, not `add`)
        self.max_ns = 0

    def add(self, error_ns: int) -> None:
        i = error_ns // self.bin_ns if error_ns > 0 else 0
        if i > self._n_bins:
            i = self._n_bins
        self._bins[i] += 1
        self.count += 1
        if error_ns > self.max_ns:
            self.max_ns = error_ns

    def quantile_ns(self, q: float) -> float:
        """The q-quantile (nearest rank) of the errors, as the upper edge of the bin holding it and
        never above the maximum seen; 0 with nothing added."""
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"quantile must be in [0, 1], got {q}")
        if self.count == 0:
            return 0.0
        # The tolerance keeps q·count that should be whole (0.99 · 1000) from rounding up a rank.
        rank = max(1, math.ceil(q * self.count - 1e-9))
        seen = 0
        for i, n in enumerate(self._bins):
            seen += n
            if seen >= rank:
                if i == self._n_bins:
                    return float(self.max_ns)
                return float(min((i + 1) * self.bin_ns, self.max_ns))
        return float(self.max_ns)  # not reached: the bins sum to count

    def summary(self) -> dict[str, float]:
        """{"ticks", "late", "p50_us", "p99_us", "p999_us", "max_us"}: errors in µs."""
        return {
            "ticks": float(self.count),
            "late": float(self.late),
            "p50_us": self.quantile_ns(0.5) / 1e3,
            "p99_us": self.quantile_ns(0.99) / 1e3,
            "p999_us": self.quantile_ns(0.999) / 1e3,
            "max_us": self.max_ns / 1e3,
        }

    def reset(self) -> None:
        """Start a new window: zero the bins in place, the count, the late ticks and the maximum."""
        bins = self._bins
        for i in range(len(bins)):
            bins[i] = 0
        self.count = 0
        self.late = 0
        self.max_ns = 0


class DeadlinePacer:
    """Blocks a loop until each deadline on a grid of `period_s`, then lets it run one tick.

    `ticks` and `skipped` count over the pacer's life; `stats` is a window the caller may reset.
    """

    def __init__(
        self,
        period_s: float,
        spin_s: float = 200e-6,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        if not spin_s >= 0:
            raise ValueError(f"spin_s must be zero or positive, got {spin_s}")
        self.period_ns = round(period_s * 1e9)
        if self.period_ns <= 0:
            raise ValueError(f"period_s {period_s} is below a nanosecond")
        self.spin_ns = round(spin_s * 1e9)
        self._clock = clock
        self._sleep = sleep
        self._next: int | None = None  # the deadline of the next tick; None before start
        self.ticks = 0  # ticks returned by wait
        self.skipped = 0  # grid points passed over after late ticks, never run
        self.stats = PeriodStats()

    def start(self, now_ns: int | None = None) -> None:
        """Anchor the grid: the first deadline is `now_ns` (default: the clock now). Calling it
        again re-anchors the grid (after a pause) and keeps the counters."""
        self._next = self._clock() if now_ns is None else now_ns

    def wait(self) -> int:
        """Block until the next deadline: sleep until about spin_s before it, then spin on the
        clock.

        Returns the deadline (ns) of the tick to run now. Records the start error (now - deadline)
        in `stats`. A tick that starts more than half a period after its deadline is late: counted
        (`stats.late`), run once (never twice), and the schedule moves on to the next deadline on
        the grid that is still ahead (missed grid points are skipped, counted in `skipped`).
        """
        deadline = self._next
        if deadline is None:
            raise RuntimeError("DeadlinePacer.wait() before start()")
        clock = self._clock
        # A loop, not one sleep: a wake-up that comes early (a signal, a coarse timer) sleeps again.
        now = clock()
        while deadline - now > self.spin_ns:
            self._sleep((deadline - now - self.spin_ns) / 1e9)
            now = clock()
        while now < deadline:
            now = clock()
        error = now - deadline
        self.stats.add(error)
        self.ticks += 1
        period = self.period_ns
        if 2 * error > period:
            self.stats.late += 1
            # The first grid point strictly after now; those in between are dropped, not run.
            ahead = error // period + 1
            self.skipped += ahead - 1
            self._next = deadline + ahead * period
        else:
            self._next = deadline + period
        return deadline

    def slack_ns(self) -> int:
        """Time left until the next deadline (negative if already late)."""
        if self._next is None:
            raise RuntimeError("DeadlinePacer.slack_ns() before start()")
        return self._next - self._clock()
