"""The control loop on the simulated cell: commands, snapshots, recording, autonomous phases."""

import math
import time

import numpy as np
import pytest

from app.assembly import assemble
from app.usecases.headless import Recorder, run_demonstration
from app.usecases.runfile import to_columns
from controller.cell import Cell, Extensible
from controller.commands import SetSpindle, StartAutonomous, StartDemonstration, Stop, Tare
from controller.config import AutonomousPlan
from controller.errors import CellError, ModeError
from controller.loop import ControlLoop
from controller.modes import Mode, Phase
from controller.record import COL, N_COLUMNS, TickBuffer
from controller.reference import ConstantSource, ReplaySource
from controller.safety import SafetyLimits
from models.cycles import unwrapped_angle
from sim.commands import SimPush
from tests.fakes import HardwareLikeCell
from tests.helpers import press_down, session


def test_submit_never_blocks_and_the_ticket_carries_the_result_or_error() -> None:
    s = session()
    seq = s.loop.snapshot.seq
    # Nothing ticks this loop but the test: a submit that waited for a tick would never return.
    ticket = s.loop.submit(StartDemonstration())
    assert not ticket.done and s.loop.snapshot.seq == seq
    s.loop.tick()
    assert ticket.wait(0) is Mode.DEMONSTRATION
    bad = s.loop.submit(StartAutonomous(_plan(s), ConstantSource((0, 0, -5))))
    s.loop.tick()
    with pytest.raises(ModeError, match="cannot go from demonstration to autonomous"):
        bad.wait(0)


def test_snapshot_is_immutable_and_numbered() -> None:
    s = session()
    a = s.loop.tick()
    b = s.loop.tick()
    assert b.seq == a.seq + 1 and b.t_s > a.t_s
    with pytest.raises(ValueError):
        a.f_h[0] = 1.0
    assert a.timing.ticks >= 1


def test_tick_buffer_keeps_order_and_reports_what_a_slow_reader_lost() -> None:
    buf = TickBuffer(capacity=8)
    for i in range(20):
        row = np.zeros(len(COL))
        row[0] = i
        buf.append(row)
    d = buf.drain(0)
    assert d.dropped == 12 and list(d.rows[:, 0]) == list(range(12, 20))
    assert buf.drain(d.cursor).rows.shape[0] == 0


def test_tare_is_refused_in_contact() -> None:
    s = session()
    press_down(s, 8.0)
    s.loop.submit(Stop())
    t = s.loop.submit(Tare())
    s.loop.tick()
    with pytest.raises(ModeError, match="in contact"):
        t.wait(0)


def test_a_simulation_command_on_a_cell_without_simulation_is_refused() -> None:
    s = session()
    cell = HardwareLikeCell(s.cell)
    assert isinstance(cell, Cell) and not isinstance(cell, Extensible)
    loop = ControlLoop(cell, s.loop.config)
    t = loop.submit(SimPush((0, 0, 1), 1.0))
    loop.tick()
    with pytest.raises(CellError, match="SimPush is not a command the hardware-like cell knows"):
        t.wait(0)
    assert loop.snapshot.mode is Mode.IDLE, "a refusal latches nothing"


def test_a_cell_without_simulator_truth_records_none_of_it() -> None:
    s = session()
    loop = ControlLoop(HardwareLikeCell(s.cell), s.loop.config)
    rec = Recorder(loop)
    snap = loop.run_for(0.2)
    assert snap.truth is None and math.isnan(snap.ink_removed)
    rows = rec.rows()
    truth_cols = [COL[n] for n in ("ink_removed", "hand_x", "contact_fz", "local_mu")]
    assert np.isnan(rows[:, truth_cols]).all()
    assert np.isfinite(rows[:, COL["fh_x"] : COL["fenv_z"] + 1]).all()
    # The simulated cell itself reports its truth (no virtual operator holds the handle here).
    truth = s.cell.read().truth
    assert truth is not None and truth.operator_phase is None and not truth.pushing


def _plan(s, cycles: float = 1.5, ramp_s: float = 0.3) -> AutonomousPlan:
    origin = s.cell.workpiece_origin
    start = s.cell.home_tcp
    return AutonomousPlan(
        start_point_m=(float(start[0]), float(start[1]), float(origin[2])),
        circle_center_m=tuple(float(v) for v in s.cell.circle_center_world),
        radius_m=0.1,
        cycles=cycles,
        ramp_s=ramp_s,
    )


def test_autonomous_replay_run_goes_through_every_phase_and_counts_cycles() -> None:
    demo_session = assemble("whiteboard", seed=2)
    rows, _ = run_demonstration(demo_session, "expert", 3, seed=2)
    cols = to_columns(rows)
    contact = cols["in_contact"]
    phase = unwrapped_angle(cols["pos_x"][contact], cols["pos_y"][contact], (0.0, 0.0))
    f_h = np.stack([cols["fh_x"], cols["fh_y"], cols["fh_z"]], axis=1)[contact]
    source = ReplaySource(phase, f_h)

    s = assemble("whiteboard", seed=3)
    rec = Recorder(s.loop)
    s.loop.submit(StartAutonomous(_plan(s, cycles=1.5), source))
    s.loop.submit(SetSpindle(True))
    s.loop.run_until(lambda snap: snap.mode is Mode.IDLE and snap.seq > 10, timeout_s=60.0)
    out = rec.rows()
    phases = [Phase(int(p)) for p in out[:, COL["phase"]]]
    seen = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert seen[:5] == [Phase.APPROACH, Phase.TOUCHDOWN, Phase.POLISH, Phase.RETRACT, Phase.NONE]
    assert not s.loop.events
    polish = out[out[:, COL["phase"]] == int(Phase.POLISH)]
    assert float(polish[-1, COL["cycles"]]) == pytest.approx(1.5, abs=0.02)
    # Touchdown never faster than 25 mm/s; pressing while polishing; retract lifts clear.
    approach = out[out[:, COL["phase"]] == int(Phase.APPROACH)]
    descent = approach[approach[:, COL["pos_z"]] < 0.019]  # below the 20 mm approach height
    assert len(descent) > 100
    assert float(np.min(descent[:, COL["vel_z"]])) >= -0.0255
    assert float(np.mean(-polish[:, COL["contact_fz"]])) > 3.0
    assert float(out[-1, COL["pos_z"]]) > 0.015
    assert 0.0 < float(out[-1, COL["ink_removed"]]) < 1.0


def test_constant_source_presses_with_its_force_and_stop_ends_the_run() -> None:
    s = assemble("whiteboard", seed=0)
    rec = Recorder(s.loop)
    s.loop.submit(StartAutonomous(_plan(s, cycles=100), ConstantSource((0.0, 0.0, -12.0))))
    s.loop.run_until(lambda snap: snap.phase is Phase.POLISH, timeout_s=10.0)
    s.loop.run_for(1.0)
    w = rec.rows()[-200:]
    assert float(np.mean(-w[:, COL["fenv_z"]])) == pytest.approx(12.0, abs=0.3)
    assert float(np.mean(w[:, COL["fdelta_z"]])) == pytest.approx(0.0, abs=0.1)
    s.loop.submit(Stop())
    s.loop.tick()
    assert s.loop.snapshot.mode is Mode.IDLE


def test_live_pacing_tracks_wall_time() -> None:
    s = session()
    loop: ControlLoop = s.loop
    t_cell0 = loop.snapshot.t_s
    wall0 = time.perf_counter()
    loop.start_live()
    try:
        with pytest.raises(ModeError, match="running live"):
            loop.run_for(0.1)
        # Half a second of cell time, however slowly a busy machine lets it come.
        deadline = time.monotonic() + 120
        while loop.snapshot.t_s - t_cell0 < 0.5:
            assert time.monotonic() < deadline, loop.snapshot.timing
            time.sleep(0.01)
    finally:
        loop.stop_live()
    wall = time.perf_counter() - wall0
    sim = loop.snapshot.t_s - t_cell0
    # Paced to the wall clock: never ahead of it (headless, it runs many times faster). How far
    # behind a loaded machine lets it fall is `polishcell bench sim`'s figure, not a test's.
    assert sim <= wall + 0.02, (sim, wall)
    assert not math.isnan(loop.snapshot.timing.rtf)


def test_the_path_guide_pulls_toward_the_circle_and_the_demonstrated_speed_in_plane() -> None:
    from controller.core import Controller

    plan = AutonomousPlan(
        start_point_m=(0.1, 0.0, 0.0), circle_center_m=(0.0, 0.0, 0.0), radius_m=0.1
    )
    still = np.zeros(3)
    kr = plan.path_stiffness_n_per_m
    out = Controller._path_force(np.array([0.0, 0.11, -0.001]), still, plan)  # 10 mm out, at 90°
    np.testing.assert_allclose(out, [0.0, -kr * 0.01, 0.0], atol=1e-12)
    inside = Controller._path_force(np.array([-0.095, 0.0, 0.0]), still, plan)  # 5 mm in, 180°
    assert inside[0] < 0.0 and inside[1] == 0.0 and inside[2] == 0.0
    on = Controller._path_force(np.array([0.0, -0.1, 0.0]), still, plan)
    np.testing.assert_allclose(on, 0.0, atol=1e-12)
    off = plan.model_copy(update={"path_stiffness_n_per_m": 0.0})
    np.testing.assert_array_equal(Controller._path_force(np.array([0.0, 0.2, 0.0]), still, off), 0)
    # With the demonstrated speed: at 0° counter-clockwise the path runs along +y.
    fast = plan.model_copy(update={"speed_m_s": 0.1})
    kv = fast.speed_gain_n_s_per_m
    at0 = np.array([0.1, 0.0, 0.0])
    np.testing.assert_allclose(Controller._path_force(at0, still, fast), [0, kv * 0.1, 0])
    on_pace = Controller._path_force(at0, np.array([0.0, 0.1, 0.0]), fast)
    np.testing.assert_allclose(on_pace, 0.0, atol=1e-12)
    radial = Controller._path_force(at0, np.array([0.05, 0.1, -0.02]), fast)  # no v_r, v_z term
    np.testing.assert_allclose(radial, 0.0, atol=1e-12)
    cw = fast.model_copy(update={"direction": -1})
    np.testing.assert_allclose(Controller._path_force(at0, still, cw), [0, -kv * 0.1, 0])


def test_the_recorded_f_delta_is_what_drove_the_admittance_path_guide_included() -> None:
    from controller.admittance import Admittance
    from controller.core import Controller

    s = assemble("whiteboard", seed=0)
    plan = _plan(s, cycles=100).model_copy(update={"speed_m_s": 0.1})
    rec = Recorder(s.loop)
    s.loop.submit(StartAutonomous(plan, ConstantSource((0.0, 0.0, -10.0))))
    s.loop.run_until(lambda snap: snap.phase is Phase.POLISH, timeout_s=10.0)
    s.loop.run_for(1.5)
    rows = rec.rows()
    phase = rows[:, COL["phase"]]

    def xyz(name: str) -> np.ndarray:
        return rows[:, COL[f"{name}_x"] : COL[f"{name}_x"] + 3]

    # In polish: F_Δ = F_ref + F_int + the path guide, which ramps in with the reference.
    polish = np.flatnonzero(phase == int(Phase.POLISH))
    t = rows[:, COL["t_s"]]
    k = np.minimum((t[polish] - t[polish[0]]) / plan.ramp_s, 1.0)
    origin = s.cell.info.workpiece_origin_m
    path = np.array(
        [
            ki * Controller._path_force(p + origin, v, plan)
            for ki, p, v in zip(k, xyz("pos")[polish], xyz("vel")[polish], strict=True)
        ]
    )
    assert float(np.abs(path[:, :2]).max()) > 1.0  # the guide does pull here
    np.testing.assert_allclose(
        xyz("fdelta")[polish], xyz("fref")[polish] + xyz("fint")[polish] + path, atol=1e-9
    )
    # The admittance, run on the recorded F_Δ from its reset at the start of the descent, gives
    # the velocity sent wherever the safety clamp left it alone.
    descent = np.flatnonzero((phase == int(Phase.APPROACH)) & (rows[:, COL["fref_z"]] != 0.0))
    run = slice(int(descent[0]), int(polish[-1]) + 1)
    adm = Admittance(s.loop.config.admittance, s.loop.period_s)
    v = np.array([adm.update(f).copy() for f in xyz("fdelta")[run]])
    vcmd = xyz("vcmd")[run]
    free = np.linalg.norm(v, axis=1) < 0.9 * SafetyLimits().max_speed_m_s
    assert free.mean() > 0.95
    np.testing.assert_allclose(vcmd[free], v[free], rtol=0, atol=1e-12)


def test_the_tick_ring_is_made_resident_without_losing_a_row() -> None:
    from pathlib import Path

    status = Path("/proc/self/status")
    if not status.exists():
        pytest.skip("resident memory is read from /proc/self/status (Linux)")

    def rss() -> int:
        line = next(x for x in status.read_text().splitlines() if x.startswith("VmRSS:"))
        return int(line.split()[1]) * 1024

    buf = TickBuffer(capacity=1 << 17)  # the loop's default: 44 MB of zeroed, untouched pages
    row = np.arange(float(N_COLUMNS))
    for _ in range(3):
        buf.append(row)
    before = rss()
    buf.prefault()
    size = (1 << 17) * N_COLUMNS * 8
    assert rss() - before >= 0.9 * size  # resident now, not as ticks first reach it
    buf.append(row * 2)
    drained = buf.drain(0)
    assert drained.rows.shape == (4, N_COLUMNS) and drained.dropped == 0
    assert np.array_equal(drained.rows[:3], np.tile(row, (3, 1)))
    assert np.array_equal(drained.rows[3], row * 2)
