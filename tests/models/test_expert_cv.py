"""Cross-validation on recorded expert demonstrations, and the train/cv command line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from models.artifact import load
from models.cv import cross_validate
from models.features import FeatureSet
from models.learn import load_trials, train_artifact
from models.train import TrainSettings


@pytest.fixture(scope="module")
def trials_and_metas(expert_runs):
    return load_trials([(run_id, cols, meta) for run_id, cols, meta, _ in expert_runs])


def test_thesis_features_beat_both_baselines_on_both_surfaces(trials_and_metas) -> None:
    trials, _ = trials_and_metas
    res = cross_validate(trials, FeatureSet.THESIS, TrainSettings(epochs=100))
    assert len(res.folds) == 6
    for fold in res.folds:
        mlp_z = fold.rmse.mlp[2]
        assert mlp_z < fold.rmse.constant[2]
        assert mlp_z < fold.rmse.replay[2]
    for surface in ("whiteboard", "chipboard"):
        row = res.per_surface[surface]
        assert row.mlp.z.mean < row.replay.z.mean < row.constant.z.mean + 0.5


def test_the_thesis_model_copies_the_reaction_and_the_nocopy_model_cannot(
    trials_and_metas,
) -> None:
    trials, metas = trials_and_metas
    thesis = train_artifact(trials, metas, FeatureSet.THESIS, TrainSettings(epochs=60))
    nocopy = train_artifact(trials, metas, FeatureSet.NOCOPY, TrainSettings(epochs=60))
    assert thesis.alpha > 0.8  # F_h ≈ F_env + F_int: the pressing force is copied
    assert nocopy.alpha == 0.0
    assert thesis.controller == metas[0]["admittance"]
    assert thesis.payload_flange_kg == pytest.approx(1.9)
    assert thesis.geometry["circle_radius_m"] == 0.1
    assert thesis.lineage == [t.run_id for t in trials]


def test_train_and_cv_commands(tmp_path, expert_runs) -> None:
    paths = [str(p) for *_, p in expert_runs[:3]]
    model = tmp_path / "model.npz"
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "train", *paths, "--features", "nocopy", "--epochs",
         "20", "--out", str(model)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    art = load(model)
    assert art.features is FeatureSet.NOCOPY and art.lineage == [
        expert_runs[i][0] for i in range(3)
    ]
    cv = tmp_path / "cv.json"
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "cv", *paths, "--epochs", "20", "--out", str(cv)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    res = json.loads(cv.read_text())
    assert len(res["folds"]) == 3 and "whiteboard" in res["per_surface"]
    z = res["per_surface"]["whiteboard"]["mlp"]["z"]
    assert len(z) == 2 and np.isfinite(z).all()
    for name in ("mlp", "constant", "replay"):
        assert name in res["folds"][0]["rmse"]
    bad = subprocess.run(
        [sys.executable, "-m", "app.cli", "train", paths[0], "--out", str(tmp_path / "m.pkl")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "must end in .npz" in bad.stderr
    missing = subprocess.run(
        [sys.executable, "-m", "app.cli", "cv", str(tmp_path / "nope.parquet"), "--out",
         str(tmp_path / "c.json")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert missing.returncode == 2 and "no such run file" in missing.stderr
