"""Each injected fault meets the reaction sim/faults.py specifies: its kind (a latched stop or a
warning), the ticks it takes (from the first tick whose reading carries the fault to the tick that
latches), the spindle switched off, a 5 mm retraction or a hold in place, the event's reason, and
the run's samples kept up to the fault. The real loop on the MuJoCo cell, headless."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from pydantic import TypeAdapter

from app.assembly import SimSession
from app.usecases.headless import Recorder
from controller.commands import (
    Reset,
    SetSafetyLimits,
    SetSpindle,
    StartAutonomous,
    StartDemonstration,
)
from controller.config import AutonomousPlan
from controller.errors import ModeError
from controller.modes import Mode, Phase
from controller.record import COL
from controller.reference import ConstantSource
from controller.safety import SafetyEvent, SafetyLimits, TripReason
from sim.commands import SimClearFaults, SimInjectFault, SimPush, SimTickError
from sim.faults import ActiveFault, InjectableFault
from tests.helpers import col, press_down, session

HZ = 500.0
T = 1.0 / HZ
SENSOR_PERIOD_S = 1e-3  # the simulated sensors' default rate, 1 kHz
FAULT = TypeAdapter(InjectableFault)


def _inject(s: SimSession, **body: Any) -> ActiveFault:
    ticket = s.loop.submit(SimInjectFault(FAULT.validate_python(body)))
    s.loop.tick()
    fault: ActiveFault = ticket.wait(0)
    return fault


@dataclass
class Reaction:
    rows: np.ndarray  # every tick from before the fault to the end
    onset: int  # row of the first tick whose reading carries the fault
    latch: int  # row of the first tick in fault
    event: SafetyEvent  # the latched trip

    @property
    def ticks(self) -> int:
        return self.latch - self.onset

    def after(self, name: str) -> np.ndarray:
        return col(self.rows, name)[self.latch :]


def _react(s: SimSession, rec: Recorder, fault: ActiveFault, settle_s: float = 0.6) -> Reaction:
    s.loop.run_until(lambda sn: sn.mode is Mode.FAULT, timeout_s=10.0)
    s.loop.run_for(settle_s)  # what the robot does after the trip: retract and hold, or hold
    rows = rec.rows()
    onset_t = s.cell.faults.onsets[fault.id]
    (onset,) = np.flatnonzero(np.isclose(col(rows, "t_s"), onset_t, rtol=0.0, atol=1e-9))
    latch = int(np.flatnonzero(col(rows, "mode") == int(Mode.FAULT))[0])
    event = s.loop.controller.safety.tripped
    assert event is not None
    return Reaction(rows, int(onset), latch, event)


def _samples_kept(r: Reaction, run_mode: Mode, period_s: float = T) -> None:
    """The run's rows: every tick up to the fault, in the run's mode, ending with the tick that
    latched (what the recorder stores as the faulted run)."""
    run = r.rows[: r.latch]
    assert len(run) > 100 and (col(run, "mode") == int(run_mode)).all()
    np.testing.assert_allclose(np.diff(col(r.rows[: r.latch + 1], "t_s")), period_s, atol=1e-9)


def _spindle_off(s: SimSession, r: Reaction) -> None:
    assert col(r.rows, "spindle")[r.latch - 1] == 1.0, "the spindle ran until the fault"
    assert not r.after("spindle")[1:].any(), "every stop switches the spindle off"
    assert not s.cell.read().spindle_on


def _holds(r: Reaction) -> None:
    """Readings not trusted: no further motion is commanded; the tool stays where it was."""
    assert not np.abs(r.rows[r.latch :, COL["vcmd_x"] : COL["vcmd_z"] + 1]).any()
    pos = r.rows[r.latch :, COL["pos_x"] : COL["pos_z"] + 1]
    assert float(np.abs(pos - pos[0]).max()) < 0.5e-3
    assert float(np.abs(r.rows[-50:, COL["vel_x"] : COL["vel_z"] + 1]).max()) < 1e-3


def _retracts(r: Reaction, limits: SafetyLimits) -> None:
    """Readings trusted: up 5 mm in +z through the speed clamp, then held."""
    z = r.after("pos_z")
    rise = float(z.max() - z[0])
    assert 0.005 <= rise < 0.006, f"retracted {rise * 1e3:.2f} mm"
    vz = r.after("vcmd_z")
    assert float(vz.min()) >= 0.0 and not r.after("vcmd_x").any() and not r.after("vcmd_y").any()
    assert float(vz.max()) == pytest.approx(min(limits.backoff_speed_m_s, limits.max_speed_m_s))
    assert float(np.abs(r.rows[-50:, COL["vel_z"]]).max()) < 1e-3  # then it holds
    assert float(np.ptp(z[-50:])) < 1e-4


def _pressing(hz: float = HZ) -> tuple[SimSession, Recorder]:
    """A person presses the tool onto the workpiece in a demonstration, the spindle running.
    The recorder has every tick from the demonstration's start."""
    s = session(control_hz=hz)
    rec = press_down(s, 10.0)
    s.loop.submit(SetSpindle(True))
    s.loop.run_for(0.1)
    return s, rec


def _polishing(s: SimSession) -> Recorder:
    """An autonomous run pressing 15 N, well into its polishing phase, the spindle running.
    The recorder has every tick from the run's start."""
    rec = Recorder(s.loop)
    origin, start = s.cell.workpiece_origin, s.cell.home_tcp
    plan = AutonomousPlan(
        start_point_m=(float(start[0]), float(start[1]), float(origin[2])),
        circle_center_m=tuple(float(v) for v in s.cell.circle_center_world),
        radius_m=0.1,
        cycles=3,
        speed_m_s=0.05,
    )
    s.loop.submit(StartAutonomous(plan, ConstantSource((0.0, 0.0, -15.0))))
    s.loop.submit(SetSpindle(True))
    s.loop.run_until(lambda sn: sn.phase is Phase.POLISH, timeout_s=10.0)
    s.loop.run_for(0.5)
    return rec


# --- readings not trusted: a latched stop, holding in place ------------------------------------
@pytest.mark.parametrize(
    ("sensor", "hz", "ticks"),
    [("handle", 500.0, 1), ("flange", 500.0, 1), ("flange", 125.0, 0), ("flange", 1000.0, 3)],
)
def test_a_dropout_stops_within_three_sensor_periods_and_holds(
    sensor: str, hz: float, ticks: int
) -> None:
    s, rec = _pressing(hz)
    r = _react(s, rec, _inject(s, fault="dropout", sensor=sensor))
    assert r.event.reason is TripReason.WATCHDOG and sensor in r.event.detail
    assert not r.event.backoff
    t = col(r.rows, "t_s")
    assert t[r.latch] - t[r.onset] <= 3 * SENSOR_PERIOD_S + 1e-9
    # The first tick at which its last sample is more than 3 ms old.
    assert r.ticks == ticks
    _samples_kept(r, Mode.DEMONSTRATION, 1.0 / hz)
    _spindle_off(s, r)
    _holds(r)


def test_a_frozen_sensor_stops_at_its_second_repeated_sample_and_holds() -> None:
    s, rec = _pressing()
    r = _react(s, rec, _inject(s, fault="frozen", sensor="flange"))
    assert r.event.reason is TripReason.FROZEN
    assert "flange sensor frozen" in r.event.detail and "new sequence numbers" in r.event.detail
    assert r.ticks == 1
    t = col(r.rows, "t_s")
    assert t[r.latch] - t[r.onset] <= 3 * SENSOR_PERIOD_S + 1e-9
    _samples_kept(r, Mode.DEMONSTRATION)
    _spindle_off(s, r)
    _holds(r)


def test_nan_values_stop_in_the_tick_that_reads_them_and_hold() -> None:
    s, rec = _pressing()
    r = _react(s, rec, _inject(s, fault="nan", sensor="handle"))
    assert r.event.reason is TripReason.NAN
    assert "handle sensor reading is not finite" in r.event.detail
    assert r.ticks == 0
    _samples_kept(r, Mode.DEMONSTRATION)
    _spindle_off(s, r)
    _holds(r)


def test_a_drifting_bias_warns_then_stops_and_holds() -> None:
    # In the air, hands off: F_env there is the sensors' bias change since the tare.
    s = session()
    rec = Recorder(s.loop)
    s.loop.submit(StartDemonstration())
    s.loop.submit(SetSpindle(True))
    s.loop.run_for(0.2)
    rate = 4.0  # N/s
    fault = _inject(s, fault="drift", sensor="handle", rate_n_per_s=rate, axis="x")
    r = _react(s, rec, fault)
    assert r.event.reason is TripReason.DRIFT and "no longer trusted" in r.event.detail
    warnings = [e for e in s.loop.events if e.warning]
    assert [e.reason for e in warnings] == [TripReason.DRIFT_WARNING]
    # A first-order low-pass (0.5 s) of a ramp lags it by at most its time constant: the warning
    # comes once the bias is between 3 N and 3 N + 0.5 s of drift, the stop likewise at 10 N.
    t_on = col(r.rows, "t_s")[r.onset]
    assert 3.0 / rate <= warnings[0].t_s - t_on <= 3.0 / rate + 0.5
    assert 10.0 / rate <= r.event.t_s - t_on <= 10.0 / rate + 0.5
    assert r.ticks == round((r.event.t_s - t_on) / T)
    _samples_kept(r, Mode.DEMONSTRATION)
    _spindle_off(s, r)
    _holds(r)


def test_lost_commands_stop_once_the_tool_is_2_mm_from_where_they_put_it() -> None:
    s = session()
    s.loop.submit(StartDemonstration())
    s.loop.submit(SetSpindle(True))
    s.loop.run_for(0.2)
    rec = Recorder(s.loop)
    _inject(s, fault="lost_commands")
    s.loop.run_for(0.2)
    assert s.loop.snapshot.mode is Mode.DEMONSTRATION, "at rest, a lost zero is no harm"
    s.loop.submit(SimPush((15.0, 0.0, 0.0), 1.0))  # the hand asks for 0.15 m/s along +x
    s.loop.run_until(lambda sn: sn.mode is Mode.FAULT, timeout_s=2.0)
    s.loop.run_for(0.5)
    rows = rec.rows()
    push = int(np.flatnonzero(col(rows, "hand_x"))[0])  # the first tick the lost commands matter
    latch = int(np.flatnonzero(col(rows, "mode") == int(Mode.FAULT))[0])
    event = s.loop.controller.safety.tripped
    assert event is not None and event.reason is TripReason.FOLLOWING
    assert "not following its commands" in event.detail and not event.backoff
    # 2 mm asked for, none of it done: 0.15 m/s reached through the admittance's 30 ms.
    asked = float(np.sum(col(rows, "vcmd_x")[push:latch])) * T
    moved = float(col(rows, "pos_x")[latch] - col(rows, "pos_x")[push])
    assert 0.002 <= asked < 0.0026 and abs(moved) < 1e-4
    assert latch - push <= 30
    r = Reaction(rows, push, latch, event)
    _spindle_off(s, r)
    _holds(r)


def test_a_fraction_of_lost_commands_is_followed_closely_enough_to_go_on() -> None:
    s = session()
    s.loop.submit(StartDemonstration())
    s.loop.run_for(0.2)
    rec = Recorder(s.loop)
    _inject(s, fault="lost_commands", fraction=0.5)
    s.loop.submit(SimPush((15.0, 0.0, 0.0), 1.0))
    s.loop.run_for(1.0)
    assert s.loop.snapshot.mode is Mode.DEMONSTRATION
    # At most warnings of the jerks a servo that skips set-points makes (the tool's inertia on
    # the flange sensor, for a sample or two); nothing latched.
    assert {e.reason for e in s.loop.events} <= {TripReason.SPIKE}
    rows = rec.rows()
    asked = float(np.sum(col(rows, "vcmd_x")[:-1])) * T
    moved = float(col(rows, "pos_x")[-1] - col(rows, "pos_x")[0])
    assert asked > 0.1 and moved == pytest.approx(asked, rel=0.02)
    assert s.loop.controller.safety.following_error_m < 0.001


def test_an_injected_control_error_latches_in_the_tick_that_raises_and_holds() -> None:
    s, rec = _pressing()
    seq = s.loop.snapshot.seq
    s.loop.submit(SimTickError())
    snap = s.loop.tick()  # the tick that takes it raises
    assert snap.seq == seq + 1 and snap.mode is Mode.FAULT and not snap.spindle_on
    assert snap.tripped is not None and snap.tripped.reason is TripReason.CONTROL
    assert "InjectedTickError: injected control error" in snap.tripped.detail
    s.loop.run_for(0.6)
    assert s.loop.health.failed_ticks == 1, "the ticks after it run normally"
    rows = rec.rows()
    latch = int(np.flatnonzero(col(rows, "mode") == int(Mode.FAULT))[0])
    # The raising tick recorded no row; every tick before it did.
    t = col(rows, "t_s")
    np.testing.assert_allclose(np.diff(t[:latch]), T, atol=1e-9)
    assert t[latch] - t[latch - 1] == pytest.approx(2 * T)
    r = Reaction(rows, latch, latch, snap.tripped)
    _spindle_off(s, r)
    _holds(r)


# --- readings trusted: a latched stop that retracts 5 mm first --------------------------------
@pytest.mark.parametrize(("hz", "ticks"), [(500.0, 1), (1000.0, 2)])
def test_a_yank_trips_the_force_limit_within_two_periods_and_retracts(
    hz: float, ticks: int
) -> None:
    s, rec = _pressing(hz)
    limits = SafetyLimits()
    r = _react(s, rec, _inject(s, fault="yank"))
    assert r.event.reason is TripReason.FORCE and r.event.backoff
    assert "|F_h|" in r.event.detail and "over 80 N" in r.event.detail
    # The spike gate holds back the first sample of the jump; then the limit trips.
    assert r.ticks == ticks <= 2
    _samples_kept(r, Mode.DEMONSTRATION, 1.0 / hz)
    _spindle_off(s, r)
    _retracts(r, limits)


def test_the_retraction_goes_through_the_speed_clamp() -> None:
    s, rec = _pressing()
    # A speed limit below the back-off speed (with room for the yank's own jolt of the arm).
    limits = SafetyLimits(max_speed_m_s=0.05, overspeed_factor=5.0, backoff_speed_m_s=0.1)
    s.loop.submit(SetSafetyLimits(limits))
    r = _react(s, rec, _inject(s, fault="yank", direction=(0.0, -1.0, 0.0)), settle_s=1.0)
    assert r.event.reason is TripReason.FORCE
    _retracts(r, limits)


def test_a_yank_while_polishing_autonomously_retracts_off_the_workpiece() -> None:
    s = session()
    rec = _polishing(s)
    r = _react(s, rec, _inject(s, fault="yank", magnitude_n=150.0, direction=(0, 0, 1)))
    assert r.event.reason is TripReason.FORCE and 0 < r.ticks <= 2
    _samples_kept(r, Mode.AUTONOMOUS)
    _spindle_off(s, r)
    _retracts(r, SafetyLimits())


def test_the_workpiece_removed_while_polishing_stops_4_mm_below_contact_and_retracts() -> None:
    s = session()
    rec = _polishing(s)
    r = _react(s, rec, _inject(s, fault="workpiece_removed"))
    assert r.event.reason is TripReason.TRAVEL_BELOW_CONTACT and r.event.backoff
    assert "workpiece missing" in r.event.detail
    # The first tick the tool is more than 4 mm below the first contact point latches.
    below = -col(r.rows, "rel_z")
    assert below[r.latch] > 0.004 and not (below[: r.latch] > 0.004).any()
    assert r.ticks <= 100  # 15 N pressing into nothing, b_z = 400 N·s/m: about 0.1 s
    _samples_kept(r, Mode.AUTONOMOUS)
    _spindle_off(s, r)
    _retracts(r, SafetyLimits())


# --- warnings: nothing latches ------------------------------------------------------------------
def test_one_sample_spikes_are_held_back_and_warned_of_once_a_second() -> None:
    s, rec = _pressing()
    fh_z = float(s.loop.snapshot.f_h[2])
    fault = _inject(s, fault="spikes", sensor="handle", magnitude_n=60.0, interval_s=0.25)
    s.loop.run_for(1.1)  # spikes at 0, 0.25, 0.5, 0.75 and 1.0 s
    assert s.loop.snapshot.mode is Mode.DEMONSTRATION and s.loop.snapshot.spindle_on
    warnings = s.loop.events
    assert [e.reason for e in warnings] == [TripReason.SPIKE, TripReason.SPIKE]
    assert all(e.warning and not e.backoff for e in warnings)
    assert "handle sensor: a one-sample outlier of 60." in warnings[0].detail
    assert warnings[1].detail.endswith("3 more since the last warning")
    # The warning comes the tick after the outlier, once the next sample has shown it alone.
    onset = s.cell.faults.onsets[fault.id]
    assert warnings[0].t_s == pytest.approx(onset + T)
    # The controller never saw them: the processed F_h stayed with the hand's press.
    rows = rec.rows()
    fh = col(rows, "fh_z")[col(rows, "t_s") >= onset - T]
    assert len(fh) > 500 and float(np.abs(fh - fh_z).max()) < 1.0


def test_a_spike_over_the_force_limit_is_still_one_sample_and_only_warned_of() -> None:
    s, rec = _pressing()
    _inject(s, fault="spikes", sensor="flange", magnitude_n=150.0, interval_s=1.0)
    s.loop.run_for(0.2)
    assert s.loop.snapshot.mode is Mode.DEMONSTRATION
    (w,) = s.loop.events
    assert w.reason is TripReason.SPIKE and "over the 80 N force limit" in w.detail


# --- the reset and what is still injected -------------------------------------------------------
def test_a_reset_is_refused_while_an_injected_fault_would_trip_it_again() -> None:
    s, _ = _pressing()
    _inject(s, fault="nan", sensor="flange")
    s.loop.run_for(0.05)
    assert s.loop.snapshot.mode is Mode.FAULT
    t = s.loop.submit(Reset())
    s.loop.tick()
    with pytest.raises(ModeError, match="reset refused: still injected, nan on the flange sensor"):
        t.wait(0)
    assert s.loop.snapshot.mode is Mode.FAULT
    s.loop.submit(SimClearFaults())
    s.loop.tick()  # the sensor's register still held a NaN sample until this tick's step
    t = s.loop.submit(Reset())
    s.loop.tick()
    assert t.wait(0) is Mode.IDLE
    s.loop.run_for(0.1)
    assert s.loop.snapshot.mode is Mode.IDLE


def test_a_reset_goes_ahead_with_a_fault_injected_that_does_not_trip_at_once() -> None:
    s, _ = _pressing()
    _inject(s, fault="workpiece_removed", after_s=10.0)  # waiting: nothing wrong yet
    _inject(s, fault="spikes", sensor="handle", magnitude_n=30.0)
    s.loop.submit(SimPush((0.0, 0.0, -120.0), 0.1))
    s.loop.run_until(lambda sn: sn.mode is Mode.FAULT, timeout_s=1.0)
    s.loop.run_for(0.6)
    t = s.loop.submit(Reset())
    s.loop.tick()
    assert t.wait(0) is Mode.IDLE
    s.loop.run_for(0.3)
    assert s.loop.snapshot.mode is Mode.IDLE
    assert len(s.cell.active_faults) == 2
