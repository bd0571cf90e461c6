"""Fault injection on the MuJoCo cell itself, read as the controller reads it: what each fault does
to the sensors, the servo and the workpiece, when it starts and ends, and how it is cleared."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from controller.cell import CellCommand, CellReading
from controller.errors import CellError
from sim.cell import MujocoCell, SimConfig
from sim.commands import SimFaults
from sim.faults import ActiveFault, FaultRequest, InjectableFault

PERIOD_S = 0.002
FAULT = TypeAdapter(InjectableFault)


def _cell(**config: object) -> MujocoCell:
    cell = MujocoCell(SimConfig(**config))  # type: ignore[arg-type]
    cell.connect(PERIOD_S)
    return cell


def _ticks(cell: MujocoCell, n: int, v: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list:
    """n control periods holding a velocity command; the reading after each."""
    out: list[CellReading] = []
    for _ in range(n):
        cell.send(CellCommand(np.array(v)))
        cell.step()
        out.append(cell.read())
    return out


def _inject(cell: MujocoCell, **body: object) -> ActiveFault:
    return cell.inject_fault(FAULT.validate_python(body))


def test_the_cell_offers_fault_injection_and_lists_what_it_holds() -> None:
    cell = _cell()
    assert isinstance(cell, SimFaults)
    assert cell.active_faults == ()
    f = _inject(cell, fault="nan", sensor="flange", duration_s=0.01)
    assert cell.active_faults == (f,) and f.on and f.until_t_s == pytest.approx(0.01)
    assert cell.faults_blocking_reset() == ["nan on the flange sensor"]
    _ticks(cell, 6)
    assert cell.active_faults == (), "a fault with a duration ends by itself"
    assert cell.faults.onsets[f.id] == pytest.approx(PERIOD_S)  # the first reading after it


def test_dropout_sends_no_new_samples_then_the_sequence_jumps_over_the_lost_ones() -> None:
    cell = _cell()
    before = _ticks(cell, 5)[-1]
    _inject(cell, fault="dropout", sensor="handle", duration_s=0.02)
    during = _ticks(cell, 10)
    assert {r.handle.seq for r in during} == {before.handle.seq}
    assert all(r.handle.wrench is before.handle.wrench for r in during)
    assert during[-1].flange.seq == before.flange.seq + 20  # the other sensor goes on
    after = _ticks(cell, 2)[-1]
    assert after.handle.seq == after.flange.seq  # numbered as if none had been lost


def test_a_frozen_sensor_repeats_its_sample_under_new_sequence_numbers() -> None:
    cell = _cell()
    before = _ticks(cell, 5)[-1]
    _inject(cell, fault="frozen", sensor="flange")
    during = _ticks(cell, 5)
    assert [r.flange.seq for r in during] == [before.flange.seq + 2 * (i + 1) for i in range(5)]
    for r in during:
        np.testing.assert_array_equal(r.flange.wrench, before.flange.wrench)
    assert not np.array_equal(during[0].handle.wrench, during[1].handle.wrench)  # noise, alive


def test_nan_values() -> None:
    cell = _cell()
    _inject(cell, fault="nan", sensor="handle")
    r = _ticks(cell, 2)[-1]
    assert np.isnan(r.handle.wrench).all() and np.isfinite(r.flange.wrench).all()


def test_spikes_are_single_samples_of_the_asked_size_at_the_asked_interval() -> None:
    cell = _cell()
    _ticks(cell, 5)
    f = _inject(cell, fault="spikes", sensor="handle", magnitude_n=60.0, axis="y", interval_s=0.02)
    fy = np.array([r.handle.wrench[1] for r in _ticks(cell, 50)])
    base = float(np.median(fy))
    high = np.flatnonzero(fy - base > 30.0)
    np.testing.assert_array_equal(high, np.arange(0, 50, 10))  # one every 10 ticks of 2 ms
    np.testing.assert_allclose(fy[high] - base, 60.0, atol=0.5)
    assert cell.faults.onsets[f.id] == pytest.approx(cell.read().t_s - 49 * PERIOD_S)


def test_drift_grows_the_bias_at_its_rate() -> None:
    cell = _cell(handle_sensor={"force_noise_n": 0.0, "spike_probability": 0.0})
    base = _ticks(cell, 5)[-1].handle.wrench[2]
    _inject(cell, fault="drift", sensor="handle", rate_n_per_s=-4.0)
    rs = _ticks(cell, 250)  # 0.5 s
    t = np.array([r.t_s for r in rs])
    fz = np.array([r.handle.wrench[2] for r in rs]) - base
    slope = np.polyfit(t, fz, 1)[0]
    assert slope == pytest.approx(-4.0, rel=0.01)
    assert fz[-1] == pytest.approx(-2.0, abs=0.05)


def test_lost_commands_leave_the_servo_on_its_last_set_point_and_the_driver_unaware() -> None:
    cell = _cell()
    moving = _ticks(cell, 60, v=(0.05, 0.0, 0.0))[-1]
    assert moving.tcp_vel_m_s[0] == pytest.approx(0.05, abs=0.002)
    _inject(cell, fault="lost_commands")
    sent = cell.send(CellCommand(np.zeros(3)))
    assert not sent.vel_m_s.any()  # the driver thinks the stop was applied
    cell.step()
    still = _ticks(cell, 50)
    assert min(r.tcp_vel_m_s[0] for r in still) > 0.045, "the robot goes on at the old speed"
    cell.clear_faults()
    stopped = _ticks(cell, 50)[-1]
    assert abs(stopped.tcp_vel_m_s[0]) < 1e-3


def test_a_fraction_of_lost_commands_is_that_fraction_on_average() -> None:
    cell = _cell(seed=3)
    _inject(cell, fault="lost_commands", fraction=0.3)
    lost = sum(cell.faults.command_lost() for _ in range(4000))
    assert 0.27 < lost / 4000 < 0.33


def test_the_workpiece_is_taken_away_and_comes_back_once_the_pad_is_above_it() -> None:
    cell = _cell()
    top = float(cell.workpiece_origin[2])
    # Down onto the workpiece until it pushes back.
    for _ in range(2000):
        _ticks(cell, 1, v=(0.0, 0.0, -0.02))
        if -cell.contact.force_n[2] > 5.0:
            break
    assert cell.contact.n_contacts > 0
    z_on = float(cell.read().tcp_pos_m[2])
    assert top - 0.001 < z_on < top + 0.001
    f = _inject(cell, fault="workpiece_removed")
    rs = _ticks(cell, 100, v=(0.0, 0.0, -0.02))
    assert cell.contact.n_contacts == 0 and -cell.contact.force_n[2] == 0.0
    assert float(rs[-1].tcp_pos_m[2]) < z_on - 0.003  # nothing under the pad
    assert cell.faults.onsets[f.id] == pytest.approx(rs[0].t_s)
    # Cleared with the pad below the top: it returns only once the pad is back above it.
    cell.clear_faults()
    _ticks(cell, 5)
    assert [a.note for a in cell.active_faults] == [
        "cleared: the workpiece returns once the pad is above it"
    ]
    _ticks(cell, 300, v=(0.0, 0.0, 0.02))
    assert cell.active_faults == ()
    for _ in range(2000):
        _ticks(cell, 1, v=(0.0, 0.0, -0.02))
        if cell.contact.n_contacts:
            break
    assert cell.contact.n_contacts > 0, "the workpiece is back"


def test_a_yank_is_a_large_hand_force_for_a_short_time() -> None:
    cell = _cell()
    f = _inject(cell, fault="yank", direction=(0.0, 2.0, 0.0))
    rs = _ticks(cell, 40)
    hand = np.array([r.truth.hand_force_n for r in rs])
    on = np.flatnonzero(np.abs(hand[:, 1] - 150.0) < 1e-9)
    assert len(on) == 25 and on[0] == 0  # 50 ms of 2 ms periods, from the next step on
    assert not hand[25:].any()
    assert cell.faults.onsets[f.id] == pytest.approx(rs[0].t_s)
    assert cell.active_faults == ()


def test_a_fault_can_wait_and_its_duration_counts_from_when_it_starts() -> None:
    cell = _cell()
    t0 = cell.read().t_s
    f = _inject(cell, fault="nan", sensor="flange", after_s=0.01, duration_s=0.01)
    assert not f.on and f.start_t_s == pytest.approx(t0 + 0.01)
    assert cell.faults_blocking_reset() == [], "nothing is wrong with the readings yet"
    rs = _ticks(cell, 12)
    bad = [i for i, r in enumerate(rs) if np.isnan(r.flange.wrench).any()]
    # On from 10 ms: the samples at the end of the periods from 10 to 20 ms.
    assert bad == [5, 6, 7, 8, 9]
    assert cell.faults.onsets[f.id] == pytest.approx(t0 + 0.012)


def test_clearing_switches_every_fault_off_and_a_new_one_replaces_its_kind() -> None:
    cell = _cell()
    a = _inject(cell, fault="spikes", sensor="handle", magnitude_n=10.0)
    b = _inject(cell, fault="spikes", sensor="handle", magnitude_n=20.0)
    c = _inject(cell, fault="spikes", sensor="flange", magnitude_n=20.0)
    assert [f.id for f in cell.active_faults] == [b.id, c.id] and a.id not in (b.id, c.id)
    _inject(cell, fault="dropout", sensor="handle")
    _inject(cell, fault="lost_commands")
    assert len(cell.clear_faults()) == 4
    assert cell.active_faults == () and cell.faults_blocking_reset() == []
    seq = cell.read().handle.seq
    r = _ticks(cell, 3)[-1]
    assert r.handle.seq == seq + 6 and np.isfinite(r.handle.wrench).all()


def test_the_sensor_fault_by_name_still_works() -> None:
    cell = _cell()
    cell.sensor_fault("flange", "freeze")
    seq = cell.read().flange.seq
    assert _ticks(cell, 3)[-1].flange.seq == seq
    cell.sensor_fault("flange", "none")
    assert _ticks(cell, 3)[-1].flange.seq > seq
    with pytest.raises(CellError, match="none|freeze|nan"):
        cell.sensor_fault("wrist", "nan")


def test_a_control_error_is_not_the_cells_to_inject() -> None:
    with pytest.raises(CellError, match="control loop"):
        _inject(_cell(), fault="control_error")


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ({"fault": "spikes", "sensor": "handle"}, "magnitude_n"),
        ({"fault": "spikes", "sensor": "wrist", "magnitude_n": 5}, "sensor"),
        ({"fault": "drift", "sensor": "handle", "rate_n_per_s": 0}, "rate_n_per_s"),
        ({"fault": "yank", "direction": [0, 0, 0]}, "direction"),
        ({"fault": "lost_commands", "fraction": 1.5}, "fraction"),
        ({"fault": "nan", "sensor": "flange", "duration_s": -1}, "duration_s"),
        ({"fault": "nan", "sensor": "flange", "colour": "red"}, "colour"),
        ({"fault": "melt"}, "fault"),
    ],
)
def test_a_bad_fault_is_refused_naming_the_field(body: dict[str, object], where: str) -> None:
    with pytest.raises(ValidationError) as err:
        TypeAdapter(FaultRequest).validate_python(body)
    assert where in str(err.value)
