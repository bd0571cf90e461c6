import json

import numpy as np
import pytest

from models.cv import cross_validate, folds, make_job, surfaces_of
from models.features import FeatureSet, feature_names, trial_features
from models.mlp import MinMax
from models.train import TrainJob, TrainSettings, train_many
from tests.models.conftest import synthetic_trial


def test_mlp_learns_a_known_force_law_to_within_one_and_a_half_times_its_noise(
    synthetic_trials,
) -> None:
    noise = 0.2
    res = cross_validate(synthetic_trials, FeatureSet.THESIS, TrainSettings())
    for fold in res.folds:
        for rmse in fold.rmse.mlp:
            assert rmse <= 1.5 * noise, fold
        # …and both baselines cannot follow a law of the inputs.
        assert fold.rmse.constant[0] > 3 * noise
    # As JSON stores it: the same numbers, in plain dicts and lists.
    stored = res.as_dict()
    assert json.loads(json.dumps(stored)) == stored
    assert set(stored) == {"features", "settings", "rate_hz", "folds", "per_surface"}
    assert stored["features"] == "thesis" and stored["settings"] == TrainSettings().model_dump()
    first = stored["folds"][0]
    assert set(first) == {"test_run", "surface", "val_run", "train_runs", "best_epoch", "rmse"}
    assert first["rmse"]["mlp"] == list(res.folds[0].rmse.mlp)
    z = stored["per_surface"]["chipboard"]["replay"]["z"]
    assert z == list(res.per_surface["chipboard"].replay.z) and len(z) == 2


def test_folds_keep_the_test_trial_out_of_scaling_training_and_validation() -> None:
    rng = np.random.default_rng(1)
    trials = [synthetic_trial(f"t{i}", "whiteboard", rng, n=400) for i in range(5)]
    # Make the test trial of fold 0 unmistakable: forces far outside the others'.
    poisoned = trials[0].f_h_n + 1000.0
    object.__setattr__(trials[0], "f_h_n", poisoned)
    surfaces = surfaces_of(trials)
    for f in folds(len(trials)):
        assert f.test not in f.train and f.test != f.val and f.val not in f.train
        job = make_job(trials, f, FeatureSet.THESIS, surfaces)
        if f.test == 0:
            assert job.y_train.max() < 500 and job.y_val.max() < 500
            scale = MinMax.fit(job.y_train)
            assert scale.hi.max() < 500  # the scaler never saw the test trial
        else:
            assert job.y_train.max() > 500 or job.y_val.max() > 500


def test_same_seed_same_model_different_seed_different_model(synthetic_trials) -> None:
    job = make_job(synthetic_trials, folds(6)[0], FeatureSet.THESIS, surfaces_of(synthetic_trials))
    a = train_many([job], TrainSettings(epochs=3, seed=5))[0].model
    b = train_many([job], TrainSettings(epochs=3, seed=5))[0].model
    c = train_many([job], TrainSettings(epochs=3, seed=6))[0].model
    for name, arr in a.weights.arrays().items():
        np.testing.assert_array_equal(arr, b.weights.arrays()[name])
    assert not np.allclose(a.weights.w1, c.weights.w1)


def test_batched_folds_equal_training_each_fold_alone(synthetic_trials) -> None:
    surfaces = surfaces_of(synthetic_trials)
    jobs = [make_job(synthetic_trials, f, FeatureSet.THESIS, surfaces) for f in folds(6)[:3]]
    together = train_many(jobs, TrainSettings(epochs=2, seed=3))
    for i in range(3):
        # A fold's random stream depends on the seed and its index only.
        alone = train_many([jobs[i]] * (i + 1), TrainSettings(epochs=2, seed=3))[i]
        np.testing.assert_allclose(
            together[i].model.weights.w2, alone.model.weights.w2, rtol=1e-5, atol=1e-6
        )


def test_training_refuses_too_little_data() -> None:
    x = np.zeros((10, 10))
    job = TrainJob(x, np.zeros((10, 3)), x, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="training samples"):
        train_many([job], TrainSettings())


def test_nocopy_features_carry_no_reaction_and_mark_the_surface(synthetic_trials) -> None:
    surfaces = surfaces_of(synthetic_trials)
    x = trial_features(synthetic_trials[4], FeatureSet.NOCOPY, surfaces)
    assert x.shape[1] == 5 + len(surfaces)
    np.testing.assert_array_equal(x[:, 5 + surfaces.index("chipboard")], 1.0)
    names = feature_names(FeatureSet.NOCOPY, surfaces)
    # Nothing the closed loop feeds back: no reaction, no velocity, no depth into the surface.
    assert not [n for n in names if n.startswith(("fenv", "vel")) or n in ("mu", "rel_z")]
    # The columns are the in-plane position, the phase, the passes made and the surface: rebuilt
    # here from the trial.
    t = synthetic_trials[4]
    np.testing.assert_array_equal(x[:, :2], t.pos_rel_m[:, :2])
    np.testing.assert_allclose(x[:, 2], np.cos(t.phase_rad))
    np.testing.assert_allclose(x[:, 3], np.sin(t.phase_rad))
    np.testing.assert_allclose(x[:, 4], np.abs(t.phase_rad) / (2 * np.pi))
    assert names[:5] == ["rel_x", "rel_y", "phase_cos", "phase_sin", "passes"]
