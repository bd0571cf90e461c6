import math

import numpy as np
import pytest

from controller.admittance import (
    Admittance,
    AdmittanceLimits,
    AdmittanceParams,
    stability_limits,
    validate_params,
)
from controller.cell import CellInfo
from controller.config import ControllerConfig
from controller.core import Controller
from controller.errors import ConfigError

PAYLOAD = 1.9


def test_zoh_steady_velocity_and_time_constant_open_loop() -> None:
    params = AdmittanceParams(mass_kg=(3.0, 5.0, 10.0), damping_n_s_per_m=(30.0, 60.0, 400.0))
    period = 0.002
    adm = Admittance(params, period)
    force = np.array([10.0, -4.0, 7.0])
    n = 5000
    v = np.zeros((n, 3))
    for i in range(n):
        v[i] = adm.update(force)
    b = np.array(params.damping_n_s_per_m)
    m = np.array(params.mass_kg)
    np.testing.assert_allclose(v[-1], force / b, rtol=1e-4)
    # Exact ZOH: after k steps v = F/b · (1 − exp(−b·k·T/m)) at the sample instants.
    for k in (1, 10, 100):
        expected = force / b * (1 - np.exp(-b * k * period / m))
        np.testing.assert_allclose(v[k - 1], expected, rtol=1e-9)
    # Time constant m/b: the step reaches 1 − 1/e at t = m/b.
    for axis in range(3):
        tau = m[axis] / b[axis]
        k = tau / period
        frac = v[int(round(k)) - 1, axis] / (force[axis] / b[axis])
        assert abs(frac - (1 - math.exp(-round(k) * period / tau))) < 1e-9


def test_parameters_change_at_run_time_without_a_jump() -> None:
    adm = Admittance(AdmittanceParams(), 0.002)
    for _ in range(200):
        v_before = adm.update(np.array([5.0, 0.0, -3.0])).copy()
    new = AdmittanceParams(mass_kg=(6.0, 6.0, 20.0), damping_n_s_per_m=(60.0, 60.0, 800.0))
    adm.set_params(new)
    np.testing.assert_array_equal(adm.v, v_before)  # the state is kept: no jump
    v_after = adm.update(np.array([5.0, 0.0, -3.0]))
    m, b = np.array(new.mass_kg), np.array(new.damping_n_s_per_m)
    a = np.exp(-b * 0.002 / m)
    expected = a * v_before + (1 - a) / b * np.array([5.0, 0.0, -3.0])
    np.testing.assert_allclose(v_after, expected, rtol=1e-12)
    # One tick moves the velocity by a small step of the new dynamics, not to a new value.
    assert np.all(np.abs(v_after - v_before) <= 0.1 * np.abs(v_before) + 1e-12)


def test_validator_accepts_the_defaults_at_500_hz() -> None:
    validate_params(
        AdmittanceParams(), payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.002
    )


def test_validator_refuses_a_mass_below_one_and_a_half_payloads() -> None:
    bad = AdmittanceParams(mass_kg=(2.0, 3.0, 10.0))
    with pytest.raises(ConfigError, match=r"x: virtual mass 2 kg is below 1\.5× the 1\.9 kg"):
        validate_params(bad, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.002)


def test_validator_refuses_normal_damping_too_low_for_the_stiffness_and_period() -> None:
    params = AdmittanceParams(mass_kg=(30.0, 30.0, 20.0))  # b_z = 400
    with pytest.raises(
        ConfigError, match=r"z: damping 400 N·s/m is too low .* need at least 640 N·s/m \(4·k·T\)"
    ):
        validate_params(params, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.008)
    lim = stability_limits(PAYLOAD, 2e4, 0.008)
    assert lim.min_normal_damping_n_s_per_m == pytest.approx(640.0)


def test_validator_refuses_light_tangential_mass_at_a_slow_rate() -> None:
    params = AdmittanceParams(mass_kg=(3.0, 3.0, 40.0), damping_n_s_per_m=(60.0, 60.0, 1200.0))
    with pytest.raises(ConfigError, match="limit cycle"):
        validate_params(params, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.008)
    ok = AdmittanceParams(mass_kg=(30.0, 30.0, 40.0), damping_n_s_per_m=(60.0, 60.0, 1200.0))
    validate_params(ok, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.008)


@pytest.mark.parametrize("m,b", [(0.0, 30.0), (3.0, -1.0), (float("nan"), 30.0)])
def test_validator_refuses_non_positive_or_nan(m: float, b: float) -> None:
    params = AdmittanceParams(mass_kg=(m, 3.0, 10.0), damping_n_s_per_m=(b, 30.0, 400.0))
    with pytest.raises(ConfigError, match="must be positive"):
        validate_params(params, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.002)


def test_params_reject_unknown_keys() -> None:
    with pytest.raises(ValueError, match="extra"):
        AdmittanceParams.model_validate({"mass_kg": (3, 3, 10), "stiffness": 5})


@pytest.mark.parametrize("hz", [125, 200, 250, 500, 1000])
def test_rate_defaults_pass_the_validator_at_their_rate(hz: int) -> None:
    from controller.admittance import defaults_for_rate

    params = defaults_for_rate(hz)
    validate_params(params, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=1 / hz)
    if hz >= 500:
        assert params == AdmittanceParams()


def _check(params: AdmittanceParams, period_s: float = 0.002, **limits: float) -> None:
    validate_params(
        params,
        payload_kg=PAYLOAD,
        contact_stiffness_n_per_m=2e4,
        period_s=period_s,
        limits=AdmittanceLimits(**limits),
    )


DRIFT = (
    r"damping {b} N·s/m is below 50 N·s/m \(b ≥ F_res / v_drift: a residual force of 0\.5 N "
    r"would drift the tool faster than 10 mm/s\)"
)


@pytest.mark.parametrize("b", [1e-3, 1e-300, 49.9])
@pytest.mark.parametrize("axis", [0, 1])
def test_damping_that_would_let_a_residual_bias_drift_the_tool_is_refused(
    axis: int, b: float
) -> None:
    damping = [100.0, 100.0, 400.0]
    damping[axis] = b
    params = AdmittanceParams(damping_n_s_per_m=(damping[0], damping[1], damping[2]))
    name = "xy"[axis]
    with pytest.raises(ConfigError, match=f"^{name}: " + DRIFT.format(b=f"{b:g}")):
        _check(params)


def test_the_drift_bound_is_the_residual_force_over_the_drift_speed() -> None:
    assert stability_limits(PAYLOAD, 2e4, 0.002).min_damping_n_s_per_m == pytest.approx(50.0)
    _check(AdmittanceParams(damping_n_s_per_m=(50.0, 50.0, 400.0)))  # at the bound
    # Both numbers are settings: a worse bias, or a stricter drift, raises the bound.
    params = AdmittanceParams()  # b = 100 N·s/m on x and y
    with pytest.raises(
        ConfigError,
        match=r"x: damping 100 N·s/m is below 200 N·s/m .* 1 N would drift the tool faster "
        r"than 5 mm/s",
    ):
        _check(params, residual_force_n=1.0, max_drift_speed_m_s=0.005)
    _check(params, residual_force_n=1.0)  # 100 N·s/m: 1 N drifts 10 mm/s


def test_the_virtual_mass_is_held_to_the_tool_behind_the_sensor_by_a_set_factor() -> None:
    params = AdmittanceParams(mass_kg=(3.0, 3.0, 10.0))
    _check(params)  # 3 kg ≥ 1.5 × 1.9 kg
    with pytest.raises(
        ConfigError, match=r"x: virtual mass 3 kg is below 2× the 1\.9 kg .*3\.8 kg"
    ):
        _check(params, mass_per_payload=2.0)
    with pytest.raises(ValueError, match="greater than or equal to 1"):
        AdmittanceLimits(mass_per_payload=0.5)  # never below the tool's own mass


def test_a_time_constant_shorter_than_four_periods_is_refused() -> None:
    # z: 3 kg / 400 N·s/m = 7.5 ms < 4 × 2 ms.
    params = AdmittanceParams(mass_kg=(3.0, 3.0, 3.0))
    with pytest.raises(
        ConfigError,
        match=r"^z: time constant m/b = 7\.5 ms is below 8 ms \(m/b ≥ 4·T at a 2 ms period\): "
        r"raise the mass or lower the damping$",
    ):
        _check(params)
    _check(params, period_s=0.001)  # 4 ms at 1 kHz
    _check(params, time_constant_periods=3.0)
    assert stability_limits(PAYLOAD, 2e4, 0.008).min_time_constant_s == pytest.approx(0.032)


def _info() -> CellInfo:
    return CellInfo(
        backend="test",
        simulated=True,
        workpiece_origin_m=np.zeros(3),
        payload_flange_kg=PAYLOAD,
        payload_handle_kg=0.3,
        max_tcp_speed_m_s=1.0,
        handle_rate_hz=1000.0,
        flange_rate_hz=1000.0,
    )


def test_the_controller_validates_with_its_configured_limits() -> None:
    strict = AdmittanceLimits(max_drift_speed_m_s=0.001)  # 500 N·s/m
    with pytest.raises(ConfigError, match="below 500 N·s/m"):
        Controller(ControllerConfig(admittance_limits=strict), _info())
    controller = Controller(ControllerConfig(), _info())
    with pytest.raises(ConfigError, match="x: damping 0.001 N·s/m is below 50 N·s/m"):
        controller.set_admittance(AdmittanceParams(damping_n_s_per_m=(1e-3, 100.0, 400.0)))
    assert controller.admittance.params == AdmittanceParams()  # the refused set is not applied
