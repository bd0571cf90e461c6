import numpy as np
import pytest

from models.errors import DataError
from models.geometry import WorkpieceCircle
from models.preprocess import butter2_zero_phase, hampel, trial_from_columns


def test_hampel_removes_spikes_and_keeps_the_signal() -> None:
    rng = np.random.default_rng(0)
    x = np.sin(np.linspace(0, 6, 2000)) + 0.01 * rng.standard_normal(2000)
    spiked = x.copy()
    spiked[[100, 700, 1500]] += [8.0, -8.0, 8.0]
    clean = hampel(spiked)
    assert np.max(np.abs(clean - x)) < 0.1
    assert np.max(np.abs(hampel(x) - x)) < 0.05


def test_zero_phase_filter_has_no_lag() -> None:
    t = np.arange(0, 2, 1 / 500)
    x = np.sin(2 * np.pi * 2 * t)
    y = butter2_zero_phase(x, 25.0, 500.0)
    lag = np.argmax(np.correlate(y, x, "full")) - (len(x) - 1)
    assert lag == 0
    with pytest.raises(DataError, match="Nyquist"):
        butter2_zero_phase(x, 300.0, 500.0)


def test_trial_is_the_contact_interval_at_the_training_rate(expert_runs) -> None:
    run_id, cols, meta, _ = expert_runs[0]
    trial = trial_from_columns(cols, meta, run_id, rate_hz=125.0)
    np.testing.assert_allclose(np.diff(trial.t_s), 1 / 125.0, atol=1e-9)
    contact = np.asarray(cols["in_contact"], dtype=bool)
    t_contact = cols["t_s"][contact]
    assert trial.t_s[0] == pytest.approx(t_contact[0])
    assert trial.t_s[-1] == pytest.approx(t_contact[-1], abs=1 / 125.0)
    np.testing.assert_allclose(trial.pos_rel_m[0], 0.0, atol=1e-12)  # relative to first contact
    assert trial.phase_rad[-1] == pytest.approx(2 * np.pi * 3, abs=0.3)  # three cycles
    assert trial.f_h_n[:, 2].mean() < 0 and trial.f_env_n[:, 2].mean() < 0
    with pytest.raises(DataError, match="below the training rate"):
        trial_from_columns(cols, meta, run_id, rate_hz=1000.0)
    # A rate that is not a whole fraction of the recording is interpolated onto its grid.
    odd = trial_from_columns(cols, meta, run_id, rate_hz=150.0)
    np.testing.assert_allclose(np.diff(odd.t_s), 1 / 150.0, atol=1e-9)
    assert odd.f_h_n.shape == (len(odd), 3)


def test_the_circle_is_read_from_metadata_once_and_a_missing_field_is_an_error(
    expert_runs,
) -> None:
    run_id, cols, meta, _ = expert_runs[0]
    circle = trial_from_columns(cols, meta, run_id).circle
    assert circle == WorkpieceCircle.from_meta(meta)
    assert circle.radius_m == meta["circle_radius_m"] and circle.direction == 1
    assert WorkpieceCircle.from_meta(circle.to_meta()) == circle
    for key in ("circle_center_wp_m", "circle_radius_m", "circle_direction"):
        partial = {k: v for k, v in meta.items() if k != key}
        with pytest.raises(DataError, match=f"run {run_id} has no {key}"):
            trial_from_columns(cols, partial, run_id)
    with pytest.raises(DataError, match="must be \\+1 or -1"):
        WorkpieceCircle.from_meta({**meta, "circle_direction": 0})
    with pytest.raises(DataError, match="3 numbers"):
        WorkpieceCircle.from_meta({**meta, "circle_center_wp_m": [0.0, 0.0]})
