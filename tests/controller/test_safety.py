"""Every safety limit trips on the simulated cell, latches, backs off where it should, and needs a
reset."""

import numpy as np
import pytest

from app.usecases.headless import Recorder
from controller.commands import (
    ProtectiveStop,
    Reset,
    SetSafetyLimits,
    SetSpindle,
    StartDemonstration,
)
from controller.errors import ModeError
from controller.modes import Mode, Phase
from controller.safety import SafetyLimits, TripReason
from sim.commands import SimPush, SimSensorFault
from tests.helpers import col, press_down, push, session


def _tripped(s, reason: TripReason) -> bool:
    snap = s.loop.snapshot
    return snap.tripped is not None and snap.tripped.reason is reason


def _assert_latched_until_reset(s) -> None:
    s.loop.run_for(0.3)
    assert s.loop.snapshot.mode is Mode.FAULT
    t = s.loop.submit(StartDemonstration())
    s.loop.tick()
    with pytest.raises(ModeError, match="fault"):
        t.wait(0)
    r = s.loop.submit(Reset())
    s.loop.tick()
    assert r.wait(0) is Mode.IDLE
    s.loop.run_for(0.05)
    assert s.loop.snapshot.mode is Mode.IDLE and s.loop.snapshot.tripped is None


def test_force_limit_trips_backs_off_the_surface_and_latches() -> None:
    s = session()
    s.loop.submit(SetSafetyLimits(SafetyLimits(max_force_n=40.0, backoff_m=0.005)))
    rec = press_down(s, 10.0, hold_s=2.5)
    s.loop.submit(SetSpindle(True))
    z_press = float(s.loop.snapshot.pos_wp_m[2])
    s.loop.submit(SimPush((0.0, 0.0, -45.0), 0.5))  # a person leans on the handle
    s.loop.run_until(lambda snap: snap.mode is Mode.FAULT, timeout_s=1.0)
    snap = s.loop.snapshot
    assert snap.tripped is not None and snap.tripped.reason is TripReason.FORCE
    assert snap.tripped.backoff and "over 40 N" in snap.tripped.detail
    assert snap.phase is Phase.BACKOFF
    s.loop.run_for(1.0)  # the push ends; the tool has risen off the surface and stopped
    rows = rec.rows()
    assert not bool(col(rows, "spindle")[-1]), "a fault turns the spindle off"
    z_end = float(col(rows, "pos_z")[-1])
    assert z_end >= z_press + 0.004
    assert abs(float(col(rows, "vel_z")[-1])) < 1e-3
    assert s.loop.snapshot.phase is Phase.NONE
    _assert_latched_until_reset(s)


def test_velocity_is_clamped_and_overspeed_trips() -> None:
    s = session()
    rec = Recorder(s.loop)
    s.loop.submit(StartDemonstration())
    push(s, (-20.0, 0.0, 0.0), 0.6)  # b_x = 30: the admittance asks for 0.67 m/s
    s.loop.run_for(0.5)
    rows = rec.rows()
    v_cmd = np.hypot(col(rows, "vcmd_x"), col(rows, "vcmd_y"))
    assert float(np.max(v_cmd)) <= 0.2 + 1e-9
    assert float(np.max(np.abs(col(rows, "vel_x")))) < 0.2 * 1.05
    assert s.loop.snapshot.mode is Mode.DEMONSTRATION
    # Lower the limit below the speed the tool already has: the measured speed trips it.
    s.loop.submit(SetSafetyLimits(SafetyLimits(max_speed_m_s=0.05, overspeed_factor=1.5)))
    s.loop.run_for(0.02)
    assert _tripped(s, TripReason.OVERSPEED)
    _assert_latched_until_reset(s)


def test_workspace_box_trips() -> None:
    s = session()
    z_now = float(s.loop.snapshot.pos_m[2])
    limits = SafetyLimits(workspace_max_m=(0.7, 0.35, z_now + 0.003))
    s.loop.submit(SetSafetyLimits(limits))
    s.loop.submit(StartDemonstration())
    push(s, (0.0, 0.0, 10.0), 1.0)  # lift towards the ceiling of the box
    s.loop.run_for(0.6)
    z_max = float(s.loop.snapshot.pos_m[2])
    # The clamp stops motion at the box; the box itself is never left by more than a hair.
    assert z_max <= z_now + 0.003 + 0.001
    # Moving the box under the tool trips the check.
    s.loop.submit(SetSafetyLimits(SafetyLimits(workspace_max_m=(0.7, 0.35, z_now - 0.01))))
    s.loop.run_for(0.01)
    assert _tripped(s, TripReason.WORKSPACE)
    assert "left the workspace box" in s.loop.snapshot.tripped.detail
    # A reset while the tool is still outside the box trips again at once.
    s.loop.submit(Reset())
    s.loop.run_for(0.01)
    assert _tripped(s, TripReason.WORKSPACE)
    s.loop.submit(SetSafetyLimits(SafetyLimits()))
    _assert_latched_until_reset(s)


def test_travel_below_the_first_contact_point_trips_and_backs_off() -> None:
    s = session()
    s.loop.submit(SetSafetyLimits(SafetyLimits(max_travel_below_contact_m=0.0008)))
    press_down(s, 5.0, hold_s=10.0)
    contact_z = float(s.loop.snapshot.contact_point_m[2])
    # Pressing harder sinks the pad deeper than the limit allows (as a removed or soft part would).
    s.loop.submit(SimPush((0.0, 0.0, -25.0), 2.0))
    s.loop.run_until(lambda snap: snap.mode is Mode.FAULT, timeout_s=2.0)
    snap = s.loop.snapshot
    assert snap.tripped.reason is TripReason.TRAVEL_BELOW_CONTACT
    assert snap.tripped.backoff
    assert float(snap.pos_m[2]) < contact_z - 0.0008
    _assert_latched_until_reset(s)


@pytest.mark.parametrize("which", ["handle", "flange"])
def test_sensor_watchdog_trips_on_a_silent_sensor(which: str) -> None:
    s = session()
    s.loop.submit(StartDemonstration())
    s.loop.run_for(0.1)
    s.loop.submit(SimSensorFault(which, "freeze"))
    s.loop.run_for(0.004)
    assert s.loop.snapshot.mode is Mode.DEMONSTRATION  # a sample or two late is not yet stale
    s.loop.run_for(0.02)
    assert _tripped(s, TripReason.WATCHDOG)
    assert which in s.loop.snapshot.tripped.detail
    s.loop.submit(SimSensorFault(which, "none"))
    _assert_latched_until_reset(s)


def test_nan_reading_trips() -> None:
    s = session()
    s.loop.submit(StartDemonstration())
    s.loop.run_for(0.05)
    s.loop.submit(SimSensorFault("flange", "nan"))
    s.loop.run_for(0.01)
    assert _tripped(s, TripReason.NAN)
    assert "flange sensor reading is not finite" in s.loop.snapshot.tripped.detail
    s.loop.submit(SimSensorFault("flange", "none"))
    _assert_latched_until_reset(s)


def test_protective_stop_latches_stops_the_spindle_and_needs_a_reset() -> None:
    s = session()
    s.loop.submit(StartDemonstration())
    s.loop.submit(SetSpindle(True))
    push(s, (5.0, 0.0, 0.0), 2.0)
    s.loop.run_for(0.3)
    assert s.loop.snapshot.spindle_on
    s.loop.submit(ProtectiveStop())
    s.loop.run_for(0.2)
    snap = s.loop.snapshot
    assert snap.mode is Mode.FAULT and snap.tripped.reason is TripReason.PROTECTIVE_STOP
    assert not snap.spindle_on
    assert float(np.linalg.norm(snap.vel_m_s)) < 0.005  # the robot stopped although pushed
    t = s.loop.submit(SetSpindle(True))
    s.loop.tick()
    with pytest.raises(ModeError):
        t.wait(0)
    _assert_latched_until_reset(s)


def test_one_event_per_condition_while_latched() -> None:
    """A second STOP while the first is latched raises no second event (one alarm per
    condition); after a reset the STOP is a new one."""
    s = session()
    s.loop.submit(StartDemonstration())
    s.loop.run_for(0.05)
    s.loop.submit(ProtectiveStop(by="A"))
    s.loop.run_for(0.02)
    s.loop.submit(ProtectiveStop(by="B"))
    s.loop.run_for(0.02)
    stops = [e for e in s.loop.events if e.reason is TripReason.PROTECTIVE_STOP]
    assert len(stops) == 1 and stops[0].detail == "protective stop pressed by A", stops
    assert [e.reason for e in s.loop.events] == [TripReason.PROTECTIVE_STOP]
    s.loop.submit(Reset())
    s.loop.run_for(0.02)
    s.loop.submit(ProtectiveStop(by="C"))
    s.loop.run_for(0.02)
    assert [e.detail for e in s.loop.events if e.reason is TripReason.PROTECTIVE_STOP] == [
        "protective stop pressed by A",
        "protective stop pressed by C",
    ]


def test_the_monitor_latches_the_first_trip_and_each_condition_once() -> None:
    from controller.safety import SafetyMonitor

    m = SafetyMonitor(SafetyLimits(), 500.0, 500.0)
    first = m.trip(1.0, TripReason.PROTECTIVE_STOP, "pressed by A")
    assert m.trip(1.1, TripReason.PROTECTIVE_STOP, "pressed by B") is first
    force = m.trip(1.2, TripReason.FORCE, "over 80 N")
    assert m.tripped is first and m.events == [first, force]
    m.reset()
    again = m.trip(2.0, TripReason.PROTECTIVE_STOP, "pressed by C")
    assert again is not first and m.tripped is again and m.events == [first, force, again]


def test_a_cell_fault_repeated_while_latched_is_one_event() -> None:
    """The cell's own faults (a lost server, a refused command) while latched by the same
    condition raise no second event either."""
    s = session()
    s.loop.run_for(0.02)
    s.loop.fault("the server was lost (no heartbeat for 251 ms)")
    s.loop.run_for(0.02)
    s.loop.fault("the server was lost (no heartbeat for 260 ms)")
    s.loop.run_for(0.02)
    cells = [e for e in s.loop.events if e.reason is TripReason.CELL]
    assert [e.detail for e in cells] == ["the server was lost (no heartbeat for 251 ms)"]
