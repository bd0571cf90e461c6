import math

import numpy as np
import pytest

from controller.admittance import Admittance, AdmittanceParams, stability_limits, validate_params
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
    params = AdmittanceParams(mass_kg=(30.0, 30.0, 10.0))  # b_z = 400
    with pytest.raises(
        ConfigError, match=r"z: damping 400 N·s/m is too low .* need at least 640 N·s/m \(4·k·T\)"
    ):
        validate_params(params, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.008)
    lim = stability_limits(PAYLOAD, 2e4, 0.008)
    assert lim.min_normal_damping_n_s_per_m == pytest.approx(640.0)


def test_validator_refuses_light_tangential_mass_at_a_slow_rate() -> None:
    params = AdmittanceParams(mass_kg=(3.0, 3.0, 10.0), damping_n_s_per_m=(30.0, 30.0, 1200.0))
    with pytest.raises(ConfigError, match="limit cycle"):
        validate_params(params, payload_kg=PAYLOAD, contact_stiffness_n_per_m=2e4, period_s=0.008)
    ok = AdmittanceParams(mass_kg=(30.0, 30.0, 10.0), damping_n_s_per_m=(60.0, 60.0, 1200.0))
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
