"""Leave-one-trial-out cross-validation of the MLP and both baselines, paired by fold.

Fold i tests on trial i; of the remaining trials, the one after i (cyclically) is the validation
trial for early stopping and the rest train. No sample of the test trial reaches scaling, training
or early stopping. RMSE per fold along x, y, z; mean ± std per surface over the folds whose test
trial is on that surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.reference import ReplaySource, phase_bin
from models.errors import DataError
from models.features import FeatureSet, trial_features
from models.mlp import ForceModel
from models.preprocess import Trial
from models.train import Progress, TrainJob, TrainSettings, train_many

REPLAY_BINS = 180


@dataclass(frozen=True)
class Fold:
    test: int
    val: int
    train: tuple[int, ...]


def folds(n: int) -> list[Fold]:
    if n < 3:
        raise DataError(f"leave-one-trial-out needs at least 3 trials, got {n}")
    out = []
    for i in range(n):
        val = (i + 1) % n
        out.append(Fold(i, val, tuple(j for j in range(n) if j not in (i, val))))
    return out


def rmse_xyz(pred: np.ndarray, target: np.ndarray) -> list[float]:
    return [float(v) for v in np.sqrt(np.mean((pred - target) ** 2, axis=0))]


class ConstantBaseline:
    """Predicts the training trials' mean F_h."""

    def __init__(self, trials: list[Trial]) -> None:
        self.mean = np.concatenate([t.f_h_n for t in trials]).mean(axis=0)

    def predict(self, trial: Trial) -> np.ndarray:
        return np.repeat(self.mean[None, :], len(trial), axis=0)


class ReplayBaseline:
    """Record-and-play: the training cycles' mean F_h by phase along the circle (the same table
    the replay force reference drives the robot with)."""

    def __init__(self, trials: list[Trial], bins: int = REPLAY_BINS) -> None:
        phase = np.concatenate([t.phase_rad for t in trials])
        f = np.concatenate([t.f_h_n for t in trials])
        self._source = ReplaySource(phase, f, bins)

    def predict(self, trial: Trial) -> np.ndarray:
        src = self._source
        return src.table[phase_bin(trial.phase_rad, src.bins)]


def surfaces_of(trials: list[Trial]) -> tuple[str, ...]:
    return tuple(sorted({t.surface for t in trials}))


def make_job(
    trials: list[Trial], fold: Fold, fs: FeatureSet, surfaces: tuple[str, ...]
) -> TrainJob:
    tr = [trials[i] for i in fold.train]
    return TrainJob(
        x_train=np.concatenate([trial_features(t, fs, surfaces) for t in tr]),
        y_train=np.concatenate([t.f_h_n for t in tr]),
        x_val=trial_features(trials[fold.val], fs, surfaces),
        y_val=trials[fold.val].f_h_n,
    )


def cross_validate(
    trials: list[Trial],
    fs: FeatureSet,
    settings: TrainSettings,
    progress: Progress | None = None,
    predictions: list[tuple[str, np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Per-fold RMSEs of the MLP and both baselines, and their per-surface mean ± std.

    With a `predictions` list, each fold appends (test run id, measured F_h, predicted F_h)."""
    surfaces = surfaces_of(trials)
    fl = folds(len(trials))
    jobs = [make_job(trials, f, fs, surfaces) for f in fl]
    trained = train_many(jobs, settings, progress)
    per_fold: list[dict[str, Any]] = []
    for f, tr in zip(fl, trained, strict=True):
        test = trials[f.test]
        x_test = trial_features(test, fs, surfaces)
        train_trials = [trials[i] for i in f.train] + [trials[f.val]]
        predicted = tr.model.predict(x_test)
        if predictions is not None:
            predictions.append((test.run_id, test.f_h_n, predicted))
        per_fold.append(
            {
                "test_run": test.run_id,
                "surface": test.surface,
                "val_run": trials[f.val].run_id,
                "train_runs": [trials[i].run_id for i in f.train],
                "best_epoch": tr.best_epoch,
                "rmse": {
                    "mlp": rmse_xyz(predicted, test.f_h_n),
                    "constant": rmse_xyz(ConstantBaseline(train_trials).predict(test), test.f_h_n),
                    "replay": rmse_xyz(ReplayBaseline(train_trials).predict(test), test.f_h_n),
                },
            }
        )
    summary: dict[str, Any] = {}
    for s in surfaces:
        rows = [p for p in per_fold if p["surface"] == s]
        summary[s] = {
            name: {
                axis: _mean_std([r["rmse"][name][i] for r in rows])
                for i, axis in enumerate(("x", "y", "z"))
            }
            for name in ("mlp", "constant", "replay")
        }
    return {
        "features": fs.value,
        "settings": settings.model_dump(),
        "rate_hz": trials[0].rate_hz,
        "folds": per_fold,
        "per_surface": summary,
    }


def _mean_std(values: list[float]) -> list[float]:
    a = np.asarray(values, dtype=float)
    return [float(a.mean()), float(a.std())] if a.size else [math.nan, math.nan]


def fit_final(
    trials: list[Trial], fs: FeatureSet, settings: TrainSettings, progress: Progress | None = None
) -> tuple[ForceModel, dict[str, Any]]:
    """Train on all trials; the last one is the validation trial for early stopping."""
    surfaces = surfaces_of(trials)
    n = len(trials)
    if n < 2:
        raise DataError(f"training needs at least 2 runs (one for validation), got {n}")
    fold = Fold(test=-1, val=n - 1, train=tuple(range(n - 1)))
    job = make_job(trials, fold, fs, surfaces)
    (tr,) = train_many([job], settings, progress)
    x_val = job.x_val
    metrics = {
        "val_run": trials[-1].run_id,
        "best_epoch": tr.best_epoch,
        "val_rmse": rmse_xyz(tr.model.predict(x_val), job.y_val),
        "train_rmse": rmse_xyz(tr.model.predict(job.x_train), job.y_train),
    }
    return tr.model, metrics
