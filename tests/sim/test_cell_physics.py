"""The simulated cell under the admittance controller: free space, signs, contact, touchdown."""

import numpy as np
import pytest

from app.usecases.headless import Recorder, run_demonstration
from controller.admittance import AdmittanceParams, defaults_for_rate
from controller.commands import SetSafetyLimits, StartAutonomous, StartDemonstration
from controller.config import AutonomousPlan, ControllerConfig
from controller.record import COL
from controller.reference import ConstantSource
from controller.safety import SafetyLimits
from controller.wrench import WrenchConfig
from sim.surfaces import SurfaceSpec, preset
from tests.helpers import UNIFORM, col, press_down, push, session, window


def _fit_time_constant(t: np.ndarray, v: np.ndarray, v_ss: float) -> float:
    """τ from the slope of log(v_ss − v) over the exponential tail (insensitive to pure delays)."""
    err = v_ss - v
    keep = (err > 0.02 * v_ss) & (err < 0.5 * v_ss)
    slope = np.polyfit(t[keep], np.log(err[keep]), 1)[0]
    return -1.0 / slope


@pytest.mark.parametrize(
    "axis,params",
    [
        # z: 25 mm/s; τ = 55 ms. (With the default m_z = 10 kg, τ = 30 ms comes out ~3 % long:
        # about 1 ms of sensing and servo delay in the inertia the flange sensor feeds back.)
        (2, AdmittanceParams(mass_kg=(3.0, 3.0, 20.0), damping_n_s_per_m=(60.0, 60.0, 400.0))),
        # x: 0.1 m/s within the speed limit; τ = 69 ms.
        (0, AdmittanceParams(mass_kg=(5.0, 3.0, 10.0), damping_n_s_per_m=(100.0, 60.0, 400.0))),
    ],
)
def test_free_space_push_gives_f_over_b_and_the_loaded_time_constant(axis, params) -> None:
    s = session(controller=ControllerConfig(admittance=params))
    rec = Recorder(s.loop)
    s.loop.submit(StartDemonstration())
    force = np.zeros(3)
    force[axis] = 10.0
    t0 = s.loop.snapshot.t_s
    push(s, tuple(force), 1.0)
    s.loop.run_for(0.9)
    rows = rec.rows()
    t = col(rows, "t_s") - t0
    v = rows[:, COL["vel_x"] + axis]
    m = params.mass_kg[axis]
    b = params.damping_n_s_per_m[axis]
    payload = s.cell.info.payload_flange_kg
    v_ss = float(np.mean(v[(t > 0.7) & (t < 0.85)]))
    assert v_ss == pytest.approx(10.0 / b, rel=0.02)
    tau = _fit_time_constant(t[(t > 0) & (t < 0.85)], v[(t > 0) & (t < 0.85)], v_ss)
    assert tau == pytest.approx((m + payload) / b, rel=0.02)
    # Once settled, the other axes stay (nearly) still: the push moves the tool along itself.
    others = [COL["vel_x"] + i for i in range(3) if i != axis]
    steady = rows[(t > 0.5) & (t < 0.85)]
    assert np.max(np.abs(steady[:, others])) < 0.05 * 10.0 / b


def test_signs_of_a_hand_pressing_down_in_demonstration() -> None:
    s = session()
    rec = press_down(s, 10.0)
    s.loop.run_for(0.5)
    rows = window(rec.rows(), s.loop.snapshot.t_s - 0.4, s.loop.snapshot.t_s + 1)
    assert np.all(col(rows, "fh_z") < 0)
    assert np.all(col(rows, "fenv_z") < 0)
    assert float(np.mean(col(rows, "fh_z"))) == pytest.approx(-10.0, abs=0.3)
    assert float(np.max(np.abs(col(rows, "fint_z")))) < 0.5  # settled: the robot holds still
    assert np.all(col(rows, "in_contact") > 0)


def _slide(surface: SurfaceSpec, speed: float, press_n: float = 10.0):
    """Press, then slide along −x at a constant speed (the push includes the friction)."""
    s = session(surface)
    s.loop.submit(SetSafetyLimits(SafetyLimits(max_speed_m_s=0.3)))
    rec = press_down(s, press_n, hold_s=60.0)
    b_x = s.loop.config.admittance.damping_n_s_per_m[0]
    mu = surface.friction_mean
    push(s, (-(b_x * speed + mu * press_n), 0.0, 0.0), 30.0)
    t_start = s.loop.snapshot.t_s
    s.loop.run_for(1.05)
    # Steady sliding: after about three time constants (m + payload)/b ≈ 0.16 s.
    return s, window(rec.rows(), t_start + 0.5, t_start + 1.0)


@pytest.mark.parametrize("speed", [0.1, 0.2])
def test_sliding_pad_does_not_chatter_and_rubs_at_the_local_mu(speed: float) -> None:
    s, w = _slide(UNIFORM, speed)
    assert len(w) > 200
    assert not s.loop.events, s.loop.events
    v = np.hypot(col(w, "vel_x"), col(w, "vel_y"))
    assert float(np.mean(v)) == pytest.approx(speed, rel=0.05)
    fn_true = -col(w, "contact_fz")
    ft_true = np.hypot(col(w, "contact_fx"), col(w, "contact_fy"))
    assert float(np.mean(fn_true)) == pytest.approx(10.0, abs=0.5)
    assert float(np.std(fn_true)) <= 1.0  # the physics itself, not a filter
    ratio = ft_true / fn_true
    np.testing.assert_allclose(ratio, col(w, "local_mu"), rtol=0.05)


def test_sliding_on_a_varying_surface_follows_the_local_mu() -> None:
    _, w = _slide(preset("whiteboard"), 0.1)
    fn_true = -col(w, "contact_fz")
    ft_true = np.hypot(col(w, "contact_fx"), col(w, "contact_fy"))
    assert float(np.std(fn_true)) <= 1.0
    np.testing.assert_allclose(ft_true / fn_true, col(w, "local_mu"), rtol=0.05)


def test_static_press_f_env_matches_mujoco_contact_force() -> None:
    s = session(UNIFORM)
    rec = press_down(s, 12.0)
    s.loop.run_for(0.5)
    w = window(rec.rows(), s.loop.snapshot.t_s - 0.5, s.loop.snapshot.t_s + 1)
    for a in "xyz":
        assert float(np.mean(col(w, f"fenv_{a}"))) == pytest.approx(
            float(np.mean(col(w, f"contact_f{a}"))), abs=0.2
        )


def test_straight_slide_f_env_and_mu_match_the_physics() -> None:
    _, w = _slide(UNIFORM, 0.1)
    for a in "xyz":
        assert float(np.mean(col(w, f"fenv_{a}"))) == pytest.approx(
            float(np.mean(col(w, f"contact_f{a}"))), abs=0.2
        )
    assert float(np.mean(col(w, "mu"))) == pytest.approx(UNIFORM.friction_mean, rel=0.05)


TOUCHDOWN_PARAMS = {hz: defaults_for_rate(hz) for hz in (125, 500, 1000)}


@pytest.mark.parametrize("hz", [125, 500, 1000])
def test_touchdown_at_25_mm_s_then_a_10_n_press_settles_without_rebound(hz: int) -> None:
    s = session(control_hz=hz, controller=ControllerConfig(admittance=TOUCHDOWN_PARAMS[hz]))
    home = s.cell.home_tcp
    plan = AutonomousPlan(
        start_point_m=(float(home[0]), float(home[1]), float(s.cell.workpiece_origin[2])),
        circle_center_m=tuple(float(v) for v in s.cell.circle_center_world),
        radius_m=0.1,
        cycles=100,
        approach_height_m=0.01,
        descent_speed_m_s=0.025,
        touch_force_n=10.0,
        touchdown_s=0.0,
        ramp_s=0.0,
    )
    rec = Recorder(s.loop)
    s.loop.submit(StartAutonomous(plan, ConstantSource((0.0, 0.0, -10.0))))
    s.loop.run_until(lambda snap: snap.phase >= 2, timeout_s=10.0)
    s.loop.run_for(0.6)
    rows = rec.rows()
    phase = col(rows, "phase")
    i0 = int(np.argmax(phase >= 2))
    t = col(rows, "t_s")
    fn = -col(rows, "contact_fz")
    descent = rows[(t > t[i0] - 0.1) & (t < t[i0] - 0.01)]
    assert float(np.mean(col(descent, "vel_z"))) == pytest.approx(-0.025, abs=0.001)
    assert np.all(fn[i0:] > 0.5), "the pad lost contact after touchdown (rebound)"
    # m/b ≥ 4 periods: at 125 Hz the normal time constant is at least 32 ms.
    settled = fn[t >= t[i0] + max(0.1, 16 / hz)]
    assert float(np.max(np.abs(settled - 10.0))) <= 0.5
    assert not s.loop.events


def _expert_cycle(surface: str, seed: int, inertia: bool) -> tuple[np.ndarray, list]:
    """One expert cycle, F_env with or without the inertia of the tool body between the
    sensors. The robot moves the same either way: the admittance is driven by F_int alone."""
    wrench = WrenchConfig(inertia_compensation=inertia)
    s = session(surface, seed=seed, controller=ControllerConfig(wrench=wrench))
    rows, _ = run_demonstration(s, "expert", 1, seed)
    return rows, list(s.loop.events)


def test_every_recorded_row_has_f_env_equal_to_f_h_minus_f_int() -> None:
    rows, events = _expert_cycle("whiteboard", 1, WrenchConfig().inertia_compensation)
    assert not events and len(rows) > 1000
    for a in "xyz":
        np.testing.assert_array_equal(
            col(rows, f"fenv_{a}"), col(rows, f"fh_{a}") - col(rows, f"fint_{a}")
        )


def test_f_env_against_mujoco_contact_force_with_and_without_the_inertia_term() -> None:
    default = WrenchConfig().inertia_compensation
    figures = {}
    for inertia in (False, True):
        rows, events = _expert_cycle("whiteboard", 1, inertia)
        assert not events
        est, truth = -col(rows, "fenv_z"), -col(rows, "contact_fz")
        contact = col(rows, "in_contact") > 0.5
        rms = float(np.sqrt(np.mean((est - truth)[contact] ** 2)))
        # Touchdown: the first 0.3 s of MuJoCo's contact, and the sample of its peak force.
        i0 = int(np.argmax(truth > 0.5))
        td = slice(i0, i0 + int(0.3 / 0.002))
        k = i0 + int(np.argmax(truth[td]))
        figures[inertia] = (
            rms,
            abs(float(est[td].max() - truth[td].max())),
            abs(est[k] - truth[k]),
        )
        print(
            f"inertia term {'on ' if inertia else 'off'}: F_env,z RMS over the cycle {rms:.3f} N; "
            f"touchdown peak {truth[td].max():.2f} N, estimated {est[td].max():.2f} N, "
            f"error at the peak {figures[inertia][2]:.3f} N"
        )
    # Over the cycle (what training sees) the default is the better estimate, and so is its
    # height of the touchdown peak: the differentiated acceleration overshoots it...
    assert figures[default][0] <= figures[not default][0]
    assert figures[default][1] <= figures[not default][1]
    # ...though at the instant of the true peak, where the body decelerates hard, the term is
    # right: its error there is the smaller one.
    assert figures[True][2] < figures[False][2]


def test_a_jerk_of_the_hand_in_free_air_is_not_taken_for_contact() -> None:
    # This expert starts its descent with a jerk: m_b·a ≈ 3.6 N while nothing touches the pad.
    rows, events = _expert_cycle("chipboard", 3, WrenchConfig().inertia_compensation)
    assert not events
    first = int(np.argmax(col(rows, "in_contact") > 0.5))
    assert -col(rows, "contact_fz")[first] > 0.5  # detected once MuJoCo has the pad touching
