import math

import numpy as np
import pytest

from controller.errors import ConfigError
from controller.wrench import GRAVITY, LowPass, WrenchConfig, WrenchProcessor

PERIOD = 0.002
M_HANDLE, M_TOOL = 0.3, 1.9


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


TOOL_DOWN = np.diag([1.0, -1.0, -1.0])


def raw_reading(
    rot: np.ndarray, transmitted_n: np.ndarray, payload_kg: float, bias: np.ndarray
) -> np.ndarray:
    """What a sensor reports when its child side transmits `transmitted_n` (world) at rest:
    the parent-on-child force −(F + m·g) in the sensor frame, plus the bias."""
    parent_on_child = -(transmitted_n + payload_kg * GRAVITY)
    out = np.zeros(6)
    out[:3] = rot.T @ parent_on_child
    return out + bias


def processor(**kw: object) -> WrenchProcessor:
    cfg = WrenchConfig(**kw)  # type: ignore[arg-type]
    return WrenchProcessor(cfg, PERIOD, M_HANDLE, M_TOOL)


def settle(p: WrenchProcessor, h: np.ndarray, f: np.ndarray, rot: np.ndarray, n: int = 400):
    w = None
    for _ in range(n):
        w = p.update(h, f, rot, np.zeros(3))
    assert w is not None
    return w


def test_tare_then_gravity_is_removed_once_at_another_pose() -> None:
    bias_h = np.array([1.0, -2.0, 0.5, 0.01, 0.0, 0.0])
    bias_f = np.array([-0.7, 0.4, 1.5, 0.0, 0.02, 0.0])
    tare_rot = TOOL_DOWN @ rot_x(0.05)
    p = processor()
    p.tare(
        raw_reading(tare_rot, np.zeros(3), M_HANDLE, bias_h),
        raw_reading(tare_rot, np.zeros(3), M_TOOL, bias_f),
        tare_rot,
    )
    np.testing.assert_allclose(p.bias_handle, bias_h, atol=1e-12)
    np.testing.assert_allclose(p.bias_flange, bias_f, atol=1e-12)
    # At another orientation, hands off, nothing in contact: every force reads zero.
    rot = TOOL_DOWN @ rot_x(-0.1)
    w = settle(
        p,
        raw_reading(rot, np.zeros(3), M_HANDLE, bias_h),
        raw_reading(rot, np.zeros(3), M_TOOL, bias_f),
        rot,
    )
    np.testing.assert_allclose(w.f_h, 0.0, atol=1e-9)
    np.testing.assert_allclose(w.f_int, 0.0, atol=1e-9)
    assert not w.in_contact


def test_signs_of_a_hand_pressing_down_on_the_workpiece() -> None:
    p = processor()
    p.tare(
        raw_reading(TOOL_DOWN, np.zeros(3), M_HANDLE, np.zeros(6)),
        raw_reading(TOOL_DOWN, np.zeros(3), M_TOOL, np.zeros(6)),
        TOOL_DOWN,
    )
    f_h = np.array([2.0, 0.0, -10.0])  # pressing down, pushing +x
    f_env = np.array([1.5, 0.0, -9.5])  # the tool presses and rubs on the workpiece
    f_int = f_h - f_env
    w = settle(
        p,
        raw_reading(TOOL_DOWN, f_h, M_HANDLE, np.zeros(6)),
        raw_reading(TOOL_DOWN, f_int, M_TOOL, np.zeros(6)),
        TOOL_DOWN,
    )
    assert w.f_h[2] < 0 and w.f_env[2] < 0
    np.testing.assert_allclose(w.f_env, f_env, atol=1e-9)
    assert w.f_env_n == pytest.approx(9.5)
    assert w.mu == pytest.approx(1.5 / 9.5)
    assert w.in_contact


def test_mu_is_zero_below_the_contact_threshold() -> None:
    p = processor(contact_threshold_n=1.5)
    p.tare(
        raw_reading(TOOL_DOWN, np.zeros(3), M_HANDLE, np.zeros(6)),
        raw_reading(TOOL_DOWN, np.zeros(3), M_TOOL, np.zeros(6)),
        TOOL_DOWN,
    )
    w = settle(
        p,
        raw_reading(TOOL_DOWN, np.array([0.5, 0.0, -1.0]), M_HANDLE, np.zeros(6)),
        raw_reading(TOOL_DOWN, np.zeros(3), M_TOOL, np.zeros(6)),
        TOOL_DOWN,
    )
    assert w.mu == 0.0 and not w.in_contact


def test_a_single_sample_spike_is_held_back_and_a_real_step_passes() -> None:
    p = processor(cutoff_hz=200.0)
    zero_h = raw_reading(TOOL_DOWN, np.zeros(3), M_HANDLE, np.zeros(6))
    zero_f = raw_reading(TOOL_DOWN, np.zeros(3), M_TOOL, np.zeros(6))
    p.tare(zero_h, zero_f, TOOL_DOWN)
    settle(p, zero_h, zero_f, TOOL_DOWN, 50)
    spiked = zero_h.copy()
    spiked[2] += 30.0
    w_spike = p.update(spiked, zero_f, TOOL_DOWN, np.zeros(3))
    assert abs(w_spike.f_h[2]) < 1e-9  # held
    w_next = settle(p, zero_h, zero_f, TOOL_DOWN, 50)
    assert abs(w_next.f_h[2]) < 1e-6
    # A real step (both sensors, persisting) is delayed by one sample only.
    step_h = raw_reading(TOOL_DOWN, np.array([0.0, 0.0, -20.0]), M_HANDLE, np.zeros(6))
    step_f = raw_reading(TOOL_DOWN, np.array([0.0, 0.0, -20.0]), M_TOOL, np.zeros(6))
    w = settle(p, step_h, step_f, TOOL_DOWN, 100)
    assert w.f_h[2] == pytest.approx(-20.0, abs=1e-3)


def test_low_pass_is_causal_and_has_unit_gain() -> None:
    lp = LowPass(20.0, PERIOD)
    out = [lp.update(np.array([1.0, 0.0, -2.0]))[0] for _ in range(500)]
    assert out[-1] == pytest.approx(1.0, abs=1e-6)
    lp2 = LowPass(20.0, PERIOD)
    lp2.update(np.zeros(3))
    y = lp2.update(np.ones(3))  # first sample after a step: only b0 of it
    assert 0 < y[0] < 0.1
    with pytest.raises(ConfigError, match="Nyquist"):
        LowPass(300.0, PERIOD)


def test_nine_channel_low_pass_is_the_list_filter_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    a, b = LowPass(40.0, PERIOD, shape=(9,)), LowPass(40.0, PERIOD, shape=(9,))
    for _ in range(200):
        x = (rng.standard_normal(9) * 10).tolist()
        assert a.update9(x) == b.update_list(x)


def test_inertia_of_the_body_between_the_sensors_is_removed_from_f_env() -> None:
    # Hands off, the robot accelerates the tool at a = 2 m/s² along x: the tool pushes back on the
    # flange (F_int = −m_tool·a) and the handle on the housing (F_h = −m_h·a), so F_h − F_int =
    # m_between·a although nothing is touched; with compensation F_env reads zero.
    a = 2.0
    for comp, expected in ((True, 0.0), (False, (M_TOOL - M_HANDLE) * a)):
        p = processor(inertia_compensation=comp, cutoff_hz=100.0)
        p.tare(
            raw_reading(TOOL_DOWN, np.zeros(3), M_HANDLE, np.zeros(6)),
            raw_reading(TOOL_DOWN, np.zeros(3), M_TOOL, np.zeros(6)),
            TOOL_DOWN,
        )
        h = raw_reading(TOOL_DOWN, np.array([-M_HANDLE * a, 0, 0]), M_HANDLE, np.zeros(6))
        f = raw_reading(TOOL_DOWN, np.array([-M_TOOL * a, 0, 0]), M_TOOL, np.zeros(6))
        w = None
        for k in range(300):
            w = p.update(h, f, TOOL_DOWN, np.array([a * k * PERIOD, 0.0, 0.0]))
        assert w is not None
        assert w.f_env[0] == pytest.approx(expected, abs=1e-6)
