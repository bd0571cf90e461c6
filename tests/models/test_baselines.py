"""The constant and record-and-play baselines are fitted per surface, on the model's training
trials of the test trial's surface."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from models.cv import ConstantBaseline, ReplayBaseline, baseline_trials, cross_validate, folds
from models.features import FeatureSet
from models.train import TrainSettings
from tests.models.conftest import synthetic_trial


@pytest.fixture(scope="module")
def two_surfaces():
    """Six trials; chipboard is pressed 6 N harder than whiteboard."""
    rng = np.random.default_rng(3)
    out = []
    for i in range(6):
        surface = "whiteboard" if i < 3 else "chipboard"
        t = synthetic_trial(f"t{i}", surface, rng, n=1200)
        if surface == "chipboard":
            f = t.f_h_n.copy()
            f[:, 2] -= 6.0
            t = dataclasses.replace(t, f_h_n=f)
        out.append(t)
    return out


def test_baseline_trials_keep_the_test_surface_and_fall_back_to_all(two_surfaces) -> None:
    wb = baseline_trials(two_surfaces, "whiteboard")
    assert [t.run_id for t in wb] == ["t0", "t1", "t2"]
    only_chip = [t for t in two_surfaces if t.surface == "chipboard"]
    assert baseline_trials(only_chip, "whiteboard") == only_chip  # none on it: all of them


def test_each_fold_s_baselines_are_fitted_on_its_surface_s_training_trials(two_surfaces) -> None:
    res = cross_validate(two_surfaces, FeatureSet.NOCOPY, TrainSettings(epochs=1))
    for f, fr in zip(folds(len(two_surfaces)), res.folds, strict=True):
        test = two_surfaces[f.test]
        train = [two_surfaces[i] for i in (*f.train, f.val)]
        same = [t for t in train if t.surface == test.surface]
        assert same and len(same) < len(train)
        const = ConstantBaseline(same).predict(test)
        rep = ReplayBaseline(same).predict(test)
        want_c = np.sqrt(np.mean((const - test.f_h_n) ** 2, axis=0))
        want_r = np.sqrt(np.mean((rep - test.f_h_n) ** 2, axis=0))
        np.testing.assert_allclose(fr.rmse.constant, want_c, rtol=1e-9)
        np.testing.assert_allclose(fr.rmse.replay, want_r, rtol=1e-9)
        # pooled over both surfaces, the constant would miss by about half the 6 N gap
        pooled = ConstantBaseline(train).predict(test)
        pooled_z = float(np.sqrt(np.mean((pooled[:, 2] - test.f_h_n[:, 2]) ** 2)))
        assert fr.rmse.constant[2] < pooled_z - 1.0
