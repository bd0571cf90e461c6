"""Leave-one-trial-out cross-validation of the MLP and both baselines, paired by fold.

Fold i tests on trial i; of the remaining trials, the one after i (cyclically) is the validation
trial for early stopping and the rest train. No sample of the test trial reaches scaling, training
or early stopping. The baselines are fitted on the same training trials as the model, but only on
those of the test trial's surface (pooled across surfaces they would lose to any model that is
told the surface); where a fold has no training trial on that surface they fall back to all.
RMSE per fold along x, y, z; mean ± std per surface over the folds whose test trial is on that
surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from controller.reference import ReplaySource, phase_bin
from models.errors import DataError
from models.features import FeatureSet, trial_features
from models.mlp import ForceModel
from models.preprocess import Trial
from models.train import Progress, TrainJob, TrainSettings, train_many

REPLAY_BINS = 180
PREDICTORS = ("mlp", "constant", "replay")
AXES = ("x", "y", "z")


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


def rmse_xyz(pred: np.ndarray, target: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in np.sqrt(np.mean((pred - target) ** 2, axis=0)))
    return x, y, z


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


def baseline_trials(train: list[Trial], surface: str) -> list[Trial]:
    """The training trials a baseline is fitted on for a test trial on `surface`: those on the
    same surface, or all of them where there is none."""
    same = [t for t in train if t.surface == surface]
    return same or train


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


class PredictorRmse(NamedTuple):
    """RMSE of F_h (N) along (x, y, z) of each predictor on one test trial."""

    mlp: tuple[float, float, float]
    constant: tuple[float, float, float]
    replay: tuple[float, float, float]


@dataclass(frozen=True)
class FoldResult:
    test_run: str
    surface: str  # the test trial's
    val_run: str
    train_runs: tuple[str, ...]
    best_epoch: int
    rmse: PredictorRmse

    def as_dict(self) -> dict[str, Any]:
        return {
            "test_run": self.test_run,
            "surface": self.surface,
            "val_run": self.val_run,
            "train_runs": list(self.train_runs),
            "best_epoch": self.best_epoch,
            "rmse": {name: list(getattr(self.rmse, name)) for name in PREDICTORS},
        }


class MeanStd(NamedTuple):
    mean: float
    std: float


class AxesMeanStd(NamedTuple):
    """Mean ± std over folds of an RMSE (N), per axis."""

    x: MeanStd
    y: MeanStd
    z: MeanStd


class SurfaceSummary(NamedTuple):
    """Over the folds whose test trial is on one surface, per predictor."""

    mlp: AxesMeanStd
    constant: AxesMeanStd
    replay: AxesMeanStd

    def as_dict(self) -> dict[str, dict[str, list[float]]]:
        return {
            name: {axis: list(getattr(getattr(self, name), axis)) for axis in AXES}
            for name in PREDICTORS
        }


@dataclass(frozen=True)
class CVResult:
    features: FeatureSet
    settings: TrainSettings
    rate_hz: float
    folds: tuple[FoldResult, ...]
    per_surface: dict[str, SurfaceSummary]

    def per_surface_dict(self) -> dict[str, dict[str, dict[str, list[float]]]]:
        return {s: summary.as_dict() for s, summary in self.per_surface.items()}

    def as_dict(self) -> dict[str, Any]:
        """The result as JSON stores it (the `cv` command's file, a training run's record)."""
        return {
            "features": self.features.value,
            "settings": self.settings.model_dump(),
            "rate_hz": self.rate_hz,
            "folds": [f.as_dict() for f in self.folds],
            "per_surface": self.per_surface_dict(),
        }


def cross_validate(
    trials: list[Trial],
    fs: FeatureSet,
    settings: TrainSettings,
    progress: Progress | None = None,
    predictions: list[tuple[str, np.ndarray, np.ndarray]] | None = None,
) -> CVResult:
    """Per-fold RMSEs of the MLP and both baselines, and their per-surface mean ± std.

    With a `predictions` list, each fold appends (test run id, measured F_h, predicted F_h)."""
    surfaces = surfaces_of(trials)
    fl = folds(len(trials))
    jobs = [make_job(trials, f, fs, surfaces) for f in fl]
    trained = train_many(jobs, settings, progress)
    per_fold: list[FoldResult] = []
    for f, tr in zip(fl, trained, strict=True):
        test = trials[f.test]
        x_test = trial_features(test, fs, surfaces)
        train_trials = baseline_trials([trials[i] for i in f.train] + [trials[f.val]], test.surface)
        predicted = tr.model.predict(x_test)
        if predictions is not None:
            predictions.append((test.run_id, test.f_h_n, predicted))
        per_fold.append(
            FoldResult(
                test_run=test.run_id,
                surface=test.surface,
                val_run=trials[f.val].run_id,
                train_runs=tuple(trials[i].run_id for i in f.train),
                best_epoch=tr.best_epoch,
                rmse=PredictorRmse(
                    mlp=rmse_xyz(predicted, test.f_h_n),
                    constant=rmse_xyz(ConstantBaseline(train_trials).predict(test), test.f_h_n),
                    replay=rmse_xyz(ReplayBaseline(train_trials).predict(test), test.f_h_n),
                ),
            )
        )
    return CVResult(
        features=fs,
        settings=settings,
        rate_hz=trials[0].rate_hz,
        folds=tuple(per_fold),
        per_surface={s: _summary([p.rmse for p in per_fold if p.surface == s]) for s in surfaces},
    )


def _summary(rows: list[PredictorRmse]) -> SurfaceSummary:
    def over_folds(name: str) -> AxesMeanStd:
        return AxesMeanStd(*(_mean_std([getattr(r, name)[i] for r in rows]) for i in range(3)))

    return SurfaceSummary(*(over_folds(name) for name in PREDICTORS))


def _mean_std(values: list[float]) -> MeanStd:
    a = np.asarray(values, dtype=float)
    return MeanStd(float(a.mean()), float(a.std())) if a.size else MeanStd(math.nan, math.nan)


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
        "val_rmse": list(rmse_xyz(tr.model.predict(x_val), job.y_val)),
        "train_rmse": list(rmse_xyz(tr.model.predict(job.x_train), job.y_train)),
    }
    return tr.model, metrics


def force_summary(folds: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per surface, each predictor's RMSE of the force vector F_h (N), mean ± std over the folds
    whose test trial is on that surface, from folds as `FoldResult.as_dict` stores them.

    A fold's force RMSE is √(RMSE_x² + RMSE_y² + RMSE_z²): the root of the mean squared length of
    the error vector, so one figure judges all three axes at once."""
    by_surface: dict[str, list[dict[str, Any]]] = {}
    for f in folds:
        by_surface.setdefault(str(f["surface"]), []).append(f)
    out: dict[str, dict[str, Any]] = {}
    for surface, rows in sorted(by_surface.items()):
        entry: dict[str, Any] = {"folds": len(rows)}
        for name in PREDICTORS:
            per_fold = [math.sqrt(sum(float(v) ** 2 for v in r["rmse"][name])) for r in rows]
            entry[name] = list(_mean_std(per_fold))
        out[surface] = entry
    return out
