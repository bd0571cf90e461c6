"""The control thread never dies silently: any error in a tick latches a fault, stops motion and
the spindle, emits one safety event, and the loop goes on ticking."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from controller.cell import Cell, CellReading
from controller.commands import ProtectiveStop, Reset, SetSpindle, StartAutonomous, Stop
from controller.config import AutonomousPlan
from controller.loop import ControlLoop
from controller.modes import Mode
from controller.reference import ReferenceInput
from controller.safety import SafetyEvent, TripReason
from sim.cell import MujocoCell
from tests.fakes import FlakyCell
from tests.helpers import session


class RaisingSource:
    """A force-reference source that fails after some ticks, as a broken model would."""

    name = "raising"

    def __init__(self, after: int) -> None:
        self.after = after
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def reference(self, x: ReferenceInput) -> np.ndarray:
        self.calls += 1
        if self.calls > self.after:
            raise ZeroDivisionError("model blew up")
        return np.array([0.0, 0.0, -8.0])


def _flaky_loop() -> tuple[ControlLoop, FlakyCell, list[SafetyEvent]]:
    s = session()
    cell = FlakyCell(s.cell)
    assert isinstance(cell, Cell)
    loop = ControlLoop(cell, s.loop.config)
    events: list[SafetyEvent] = []
    loop.on_safety_event(events.append)
    loop.run_for(0.3)  # tared, idle
    return loop, cell, events


def test_a_cell_that_raises_in_send_latches_a_fault_and_the_loop_keeps_ticking() -> None:
    loop, cell, events = _flaky_loop()
    loop.submit(SetSpindle(True))
    loop.tick()
    assert loop.snapshot is not None and loop.snapshot.spindle_on
    cell.fail_send = RuntimeError("socket closed")
    seq0 = loop.snapshot.seq
    for _ in range(20):
        loop.tick()  # never raises
    snap = loop.snapshot
    assert snap.mode is Mode.FAULT and snap.seq == seq0 + 20
    assert snap.tripped is not None and snap.tripped.reason is TripReason.CONTROL
    assert "RuntimeError: socket closed" in snap.tripped.detail
    assert cell.stop_motion_calls >= 1 and cell.spindle_off_calls >= 1
    assert not snap.spindle_on and not cell.inner.read().spindle_on
    # One event for the failure, not one per tick.
    assert [e.reason for e in events] == [TripReason.CONTROL]
    assert loop.health.failed_ticks == 20


def test_the_protective_stop_and_reset_still_work_after_a_tick_failed() -> None:
    loop, cell, events = _flaky_loop()
    cell.fail_send = ValueError("bad frame")
    loop.tick()
    t = loop.submit(ProtectiveStop())
    loop.tick()
    assert t.wait(0).reason is TripReason.PROTECTIVE_STOP
    cell.fail_send = None
    t = loop.submit(Reset())
    loop.tick()
    assert t.wait(0) is Mode.IDLE
    loop.run_for(0.1)
    assert loop.snapshot.mode is Mode.IDLE and loop.snapshot.tripped is None
    assert [e.reason for e in events] == [TripReason.CONTROL, TripReason.PROTECTIVE_STOP]


def test_a_force_reference_source_that_raises_faults_the_run_and_stops_motion() -> None:
    s = session()
    cell = FlakyCell(s.cell)
    loop = ControlLoop(cell, s.loop.config)
    events: list[SafetyEvent] = []
    loop.on_safety_event(events.append)
    loop.run_for(0.3)
    origin, start = s.cell.workpiece_origin, s.cell.home_tcp
    plan = AutonomousPlan(
        start_point_m=(float(start[0]), float(start[1]), float(origin[2])),
        circle_center_m=tuple(float(v) for v in s.cell.circle_center_world),
        radius_m=0.1,
        cycles=2,
    )
    source = RaisingSource(after=50)
    loop.submit(StartAutonomous(plan, source))
    loop.submit(SetSpindle(True))
    # The source is asked once the pad is down; it fails 50 ticks later.
    snap = loop.run_until(lambda sn: sn.mode is not Mode.AUTONOMOUS, timeout_s=20.0)
    assert source.calls == 51
    assert snap.mode is Mode.FAULT
    assert snap.tripped is not None and "ZeroDivisionError: model blew up" in snap.tripped.detail
    assert [e.reason for e in events] == [TripReason.CONTROL]
    assert cell.stop_motion_calls >= 1 and not cell.inner.read().spindle_on
    # The loop goes on reading the cell after the fault: the tool is held at rest.
    seq = snap.seq
    loop.run_for(0.2)
    assert loop.snapshot.seq == seq + 100 and loop.snapshot.mode is Mode.FAULT
    assert float(np.linalg.norm(loop.snapshot.v_cmd)) == 0.0
    t = loop.submit(Stop())
    loop.tick()
    assert t.done  # refused in fault, but answered


def _until(cond: Callable[[], bool], what: str, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_a_live_loop_survives_a_raising_cell_and_health_shows_it_stale() -> None:
    loop, cell, events = _flaky_loop()
    t0 = loop.snapshot.t_s
    loop.start_live()
    try:
        # Ticking live: the cell's time moves on with every tick that read it.
        _until(lambda: loop.snapshot.t_s > t0, "no tick read the cell")
        h = loop.health
        assert h.running and h.last_tick_age_s is not None and not h.failing
        assert not h.stale(after_s=60.0, expect_ticks=True)
        cell.fail_read = OSError("sensor cable pulled")
        _until(lambda: loop.health.failed_ticks > 10, "the reads never failed")
        t_read = loop.snapshot.t_s  # the last reading's time; failed ticks publish no new one
        # Still ticking (the thread is alive, the fault latched) but nothing read since: the
        # failed ticks go on while the last reading's age grows past the stale limit.
        failed = loop.health.failed_ticks
        _until(
            lambda: (
                loop.health.failed_ticks > failed + 10
                and (loop.health.last_tick_age_s or 0.0) > 0.3
            ),
            "the failed ticks stopped, or the last reading stayed fresh",
        )
        h = loop.health
        assert h.running and h.mode is Mode.FAULT and h.failing
        assert h.stale(after_s=0.3, expect_ticks=True)
        assert h.last_failure is not None and "sensor cable pulled" in h.last_failure
        assert loop.snapshot.t_s == t_read
        t = loop.submit(ProtectiveStop())
        assert t.wait(60.0).reason is TripReason.PROTECTIVE_STOP
        cell.fail_read = None
        # Reading again: a new reading's time, and the failures no longer the latest news.
        _until(lambda: loop.snapshot.t_s > t_read and not loop.health.failing, "no new reading")
        assert not loop.health.stale(after_s=60.0, expect_ticks=True)
    finally:
        loop.stop_live()
    assert [e.reason for e in events][:1] == [TripReason.CONTROL]


class StallingCell(FlakyCell):
    """A cell whose read can be held (a driver stuck in a call): the loop's thread stays in its
    tick until the test lets it go."""

    def __init__(self, inner: MujocoCell) -> None:
        super().__init__(inner)
        self.release = threading.Event()
        self.release.set()
        self.stalled = threading.Event()

    def read(self) -> CellReading:
        if not self.release.is_set():
            self.stalled.set()
            self.release.wait(120)
        return super().read()


def _loop_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "control-loop" and t.is_alive()]


def test_a_thread_still_in_its_tick_stays_the_loops_and_no_second_one_starts_beside_it() -> None:
    s = session()
    cell = StallingCell(s.cell)
    loop = ControlLoop(cell, s.loop.config)
    loop.run_for(0.3)
    before = len(_loop_threads())
    cell.release.clear()
    loop.start_live()
    assert cell.stalled.wait(60)
    # Asked to stop while stuck in its tick: not ended, and still the loop's.
    assert loop.stop_live(timeout_s=0.01) is False
    assert loop.running
    # A start meanwhile waits for the old thread to end instead of starting a second one.
    starter = threading.Thread(target=loop.start_live)
    starter.start()
    cell.release.set()
    starter.join(60)
    assert not starter.is_alive()
    assert loop.running and len(_loop_threads()) == before + 1
    assert loop.stop_live(timeout_s=60) is True
    assert not loop.running and len(_loop_threads()) == before
