"""The deadline pacer against a fake clock (exact, no wall time), its histogram, and one run on the
real clock that checks only structure."""

from __future__ import annotations

import time

import pytest

from controller.deadline import DeadlinePacer, PeriodStats

P = 1_000_000  # a 1 ms period, in ns
SPIN = 200_000  # the default spin window, in ns


class FakeTime:
    """A clock that moves `read_ns` at every reading, and a sleep that moves it by the time asked
    (times `wake_fraction`, plus `oversleep_ns`). It records the sleeps asked for."""

    def __init__(self, read_ns: int = 100) -> None:
        self.now_ns = 0
        self.read_ns = read_ns
        self.reads = 0
        self.sleeps: list[float] = []
        self.wake_fraction = 1.0
        self.oversleep_ns = 0

    def clock(self) -> int:
        t = self.now_ns
        self.now_ns += self.read_ns
        self.reads += 1
        return t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now_ns += round(s * 1e9 * self.wake_fraction) + self.oversleep_ns

    @property
    def last_read_ns(self) -> int:
        return self.now_ns - self.read_ns


def _pacer(ft: FakeTime, spin_s: float = SPIN / 1e9) -> DeadlinePacer:
    pacer = DeadlinePacer(1e-3, spin_s=spin_s, clock=ft.clock, sleep=ft.sleep)
    pacer.start(now_ns=0)
    assert pacer.wait() == 0  # the first deadline is the start: due at once
    return pacer


def test_the_first_tick_is_due_at_start_without_sleeping() -> None:
    ft = FakeTime()
    ft.now_ns = 5_000
    pacer = DeadlinePacer(1e-3, clock=ft.clock, sleep=ft.sleep)
    pacer.start()  # from the clock
    assert pacer.wait() == 5_000
    assert ft.sleeps == [] and pacer.ticks == 1 and pacer.period_ns == P


def test_it_sleeps_until_spin_before_the_deadline_then_spins_on_the_clock() -> None:
    ft = FakeTime(read_ns=100)
    pacer = _pacer(ft)
    ft.now_ns = 300_000  # the tick's work took 0.3 ms
    reads0 = ft.reads
    assert pacer.wait() == P
    assert ft.sleeps == [pytest.approx((P - SPIN - 300_000) / 1e9, abs=1e-12)]
    # After the sleep it read the clock across the whole spin window, and started on time.
    assert ft.reads - reads0 >= SPIN // ft.read_ns
    assert P <= ft.last_read_ns < P + ft.read_ns
    assert 0 <= pacer.stats.max_ns < ft.read_ns and pacer.stats.late == 0


def test_without_a_spin_window_it_sleeps_right_up_to_the_deadline() -> None:
    ft = FakeTime()
    pacer = _pacer(ft, spin_s=0.0)
    ft.now_ns = 250_000
    assert pacer.wait() == P
    assert ft.sleeps == [pytest.approx((P - 250_000) / 1e9, abs=1e-12)]
    assert P <= ft.last_read_ns <= P + ft.read_ns  # the clock read before the sleep cost one step


def test_an_early_wake_sleeps_again_and_never_starts_a_tick_before_its_deadline() -> None:
    ft = FakeTime()
    ft.wake_fraction = 0.5  # every sleep ends halfway
    pacer = _pacer(ft)
    for k in range(1, 4):
        n_sleeps = len(ft.sleeps)
        assert pacer.wait() == k * P
        assert len(ft.sleeps) - n_sleeps > 1
        assert k * P <= ft.last_read_ns < k * P + ft.read_ns
    assert pacer.stats.late == 0


def test_a_sleep_that_overshoots_the_deadline_starts_at_once_and_records_the_error() -> None:
    ft = FakeTime()
    ft.oversleep_ns = 300_000
    pacer = _pacer(ft)
    assert pacer.wait() == P
    start = ft.last_read_ns
    assert start > P
    assert pacer.stats.max_ns == start - P  # not late: under half a period
    assert pacer.stats.late == 0 and pacer.skipped == 0


def test_a_tick_exactly_half_a_period_late_is_on_time_and_one_ns_more_is_late() -> None:
    ft = FakeTime()
    pacer = _pacer(ft)
    ft.now_ns = P + P // 2
    assert pacer.wait() == P
    assert pacer.stats.late == 0 and pacer.stats.max_ns == P // 2
    assert pacer.slack_ns() == P // 2 - ft.read_ns  # the next deadline stays on the grid: 2P
    ft.now_ns = 2 * P + P // 2 + 1
    assert pacer.wait() == 2 * P
    assert pacer.stats.late == 1 and pacer.skipped == 0
    assert pacer.wait() == 3 * P  # nothing on the grid was passed over
    assert pacer.ticks == 4 and pacer.stats.count == 4


def test_a_late_tick_runs_once_and_the_grid_points_it_passed_are_skipped() -> None:
    ft = FakeTime()
    pacer = _pacer(ft)
    ft.now_ns = 3 * P + 700_000  # the tick due at P starts 2.7 periods late
    assert pacer.wait() == P
    assert pacer.stats.late == 1 and pacer.skipped == 2  # 2P and 3P are gone
    n_sleeps = len(ft.sleeps)
    assert pacer.wait() == 4 * P  # the first grid point still ahead, after a sleep
    assert len(ft.sleeps) == n_sleeps + 1
    assert pacer.ticks == 3 and pacer.stats.late == 1


def test_after_a_long_stall_there_is_no_burst_of_catch_up_ticks() -> None:
    ft = FakeTime()
    pacer = _pacer(ft)
    ft.now_ns = 50 * P + 250_000  # a stall of fifty periods
    assert pacer.wait() == P
    assert pacer.skipped == 49
    deadlines = []
    for _ in range(10):
        n_sleeps = len(ft.sleeps)
        ft.now_ns += 100_000  # each tick's work
        deadlines.append(pacer.wait())
        assert len(ft.sleeps) == n_sleeps + 1, "every tick after the stall waited for its deadline"
        assert ft.last_read_ns >= deadlines[-1]
    assert deadlines == [(51 + i) * P for i in range(10)]
    assert pacer.stats.late == 1 and pacer.skipped == 49


def test_a_tick_behind_by_less_than_half_a_period_runs_at_once_and_stays_on_the_grid() -> None:
    ft = FakeTime()
    pacer = _pacer(ft)
    ft.now_ns = P + 300_000  # the last tick's work overran its period by 0.3 ms
    n_sleeps = len(ft.sleeps)
    assert pacer.wait() == P
    assert len(ft.sleeps) == n_sleeps  # no sleep: it was already due
    assert pacer.stats.late == 0
    assert pacer.wait() == 2 * P


def test_slack_is_negative_once_the_next_deadline_has_passed() -> None:
    ft = FakeTime()
    pacer = _pacer(ft)
    assert pacer.slack_ns() == P - ft.read_ns  # one reading since the tick at 0
    ft.now_ns = P + 40_000
    assert pacer.slack_ns() == -40_000


def test_start_again_reanchors_the_grid_and_keeps_the_counters() -> None:
    ft = FakeTime()
    pacer = _pacer(ft)
    ft.now_ns = 7_777_777
    pacer.start()
    assert pacer.wait() == 7_777_777
    assert pacer.wait() == 7_777_777 + P
    assert pacer.ticks == 3 and pacer.stats.late == 0 and pacer.skipped == 0


def test_waiting_before_start_and_bad_arguments_are_refused() -> None:
    ft = FakeTime()
    pacer = DeadlinePacer(1e-3, clock=ft.clock, sleep=ft.sleep)
    with pytest.raises(RuntimeError, match="start"):
        pacer.wait()
    with pytest.raises(RuntimeError, match="start"):
        pacer.slack_ns()
    for period_s in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="period_s"):
            DeadlinePacer(period_s)
    with pytest.raises(ValueError, match="spin_s"):
        DeadlinePacer(1e-3, spin_s=-1e-6)


# --- the histogram ----------------------------------------------------------------------------


def test_quantiles_come_from_one_microsecond_bins() -> None:
    stats = PeriodStats()
    for i in range(1000):
        stats.add(i * 1_000 + 500)  # 0.5 µs, 1.5 µs, ... 999.5 µs
    # Nearest rank, reported as the upper edge of its bin.
    assert stats.quantile_ns(0.5) == 500_000.0
    assert stats.quantile_ns(0.99) == 990_000.0
    assert stats.quantile_ns(0.999) == 999_000.0
    assert stats.quantile_ns(0.0) == 1_000.0
    assert stats.quantile_ns(1.0) == 999_500.0  # capped at the maximum seen
    assert stats.summary() == {
        "ticks": 1000.0,
        "late": 0.0,
        "p50_us": 500.0,
        "p99_us": 990.0,
        "p999_us": 999.0,
        "max_us": 999.5,
    }


def test_a_quantile_is_never_above_the_maximum_seen() -> None:
    stats = PeriodStats()
    for _ in range(10):
        stats.add(3_500)
    assert stats.quantile_ns(0.5) == 3_500.0  # its bin's edge would be 4 µs
    assert stats.max_ns == 3_500


def test_errors_beyond_the_range_share_an_overflow_bin_reported_as_the_maximum() -> None:
    stats = PeriodStats()
    for _ in range(98):
        stats.add(1_200)
    stats.add(25_000_000)
    stats.add(31_000_000)
    assert stats.quantile_ns(0.5) == 2_000.0
    assert stats.quantile_ns(0.99) == 31_000_000.0
    assert stats.summary()["max_us"] == 31_000.0
    # The last binned error, just under 20 ms, still has its own bin.
    edge = PeriodStats()
    edge.add(19_999_999)
    edge.add(40_000_000)
    assert edge.quantile_ns(0.5) == 20_000_000.0  # its bin's edge, not the overflow's 40 ms
    assert edge.quantile_ns(1.0) == 40_000_000.0


def test_a_negative_error_counts_as_on_time() -> None:
    stats = PeriodStats()
    stats.add(-5_000)
    stats.add(-1)
    assert stats.count == 2 and stats.max_ns == 0
    assert stats.quantile_ns(1.0) == 0.0


def test_an_empty_window_and_a_reset_one_report_zeros() -> None:
    stats = PeriodStats()
    assert stats.summary() == dict.fromkeys(
        ("ticks", "late", "p50_us", "p99_us", "p999_us", "max_us"), 0.0
    )
    for e in (1_500, 1_500, 1_500, 30_000_000):
        stats.add(e)
    stats.late = 2
    stats.reset()
    assert stats.count == 0 and stats.late == 0 and stats.max_ns == 0
    assert stats.quantile_ns(0.99) == 0.0
    stats.add(7_500)  # the bins were emptied, not only the counters: no 1.5 µs left below it
    assert stats.quantile_ns(0.0) == 7_500.0 and stats.quantile_ns(1.0) == 7_500.0


def test_a_quantile_outside_zero_to_one_is_refused() -> None:
    stats = PeriodStats()
    stats.add(1)
    for q in (-0.1, 1.5):
        with pytest.raises(ValueError, match="quantile"):
            stats.quantile_ns(q)


# --- the real clock ---------------------------------------------------------------------------


def test_on_the_real_clock_every_tick_is_counted_on_the_grid_and_never_early() -> None:
    pacer = DeadlinePacer(1e-3)
    pacer.start()
    deadlines = []
    skipped_before = 0
    for _ in range(200):
        # A late tick counts the grid points after its own deadline that it skips: those the
        # last wait counted lie beyond the last deadline seen here.
        skipped_before = pacer.skipped
        deadline = pacer.wait()
        assert time.monotonic_ns() >= deadline
        deadlines.append(deadline)
    assert pacer.ticks == 200 and pacer.stats.count == 200
    steps = [(b - a) // pacer.period_ns for a, b in zip(deadlines, deadlines[1:], strict=False)]
    assert all((d - deadlines[0]) % pacer.period_ns == 0 for d in deadlines)
    assert all(s >= 1 for s in steps), "never the same deadline twice, never backwards"
    # Every grid point from the first deadline to the last was either run or skipped.
    assert (deadlines[-1] - deadlines[0]) // pacer.period_ns == 199 + skipped_before
    assert pacer.skipped == 0 or pacer.stats.late > 0, "only a late tick skips"
