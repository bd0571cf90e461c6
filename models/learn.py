"""From recorded runs to a trained, checked model artifact (shared by the CLI and server)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from models.artifact import ModelArtifact
from models.cv import fit_final, surfaces_of
from models.errors import DataError
from models.features import FeatureSet, feature_names, trial_features
from models.loop_gain import alpha_beta
from models.preprocess import Trial, trial_from_columns
from models.train import Progress, TrainSettings


def load_trials(
    runs: list[tuple[str, dict[str, np.ndarray], dict[str, Any]]], rate_hz: float = 125.0
) -> tuple[list[Trial], list[dict[str, Any]]]:
    """Trials from (run id, columns, metadata) of demonstrations, checked for one controller."""
    if not runs:
        raise DataError("no runs given")
    trials, metas = [], []
    for run_id, cols, meta in runs:
        if meta.get("kind", "demonstration") != "demonstration":
            raise DataError(f"run {run_id} is a {meta.get('kind')} run, not a demonstration")
        trials.append(trial_from_columns(cols, meta, run_id, rate_hz))
        metas.append(meta)
    ctrl = {json_key(m.get("admittance")) for m in metas}
    if len(ctrl) > 1:
        raise DataError("the runs were recorded under different admittance parameters")
    return trials, metas


def _stiffness(meta: dict[str, Any]) -> float:
    """The contact stiffness a demonstration was recorded on (inf where unknown: no depth path)."""
    spec = meta.get("surface_spec") or {}
    k = spec.get("contact_stiffness_n_per_m")
    return float(k) if k else math.inf


def json_key(value: Any) -> str:
    import json

    return json.dumps(value, sort_keys=True)


def train_artifact(
    trials: list[Trial],
    metas: list[dict[str, Any]],
    fs: FeatureSet,
    settings: TrainSettings,
    progress: Progress | None = None,
) -> ModelArtifact:
    surfaces = surfaces_of(trials)
    model, metrics = fit_final(trials, fs, settings, progress)
    x = np.concatenate([trial_features(t, fs, surfaces) for t in trials])
    y = np.concatenate([t.f_h_n for t in trials])
    stiffness = np.concatenate(
        [np.full(len(t), _stiffness(m)) for t, m in zip(trials, metas, strict=True)]
    )
    alpha, beta = alpha_beta(model.jacobian(x), x, fs, stiffness_n_per_m=stiffness)
    first = metas[0]
    geometry = {
        "first_contact_wp_m": first.get("first_contact_wp_m"),
        **trials[0].circle.to_meta(),
        # How fast the expert went along the surface, in contact (the path guide's speed).
        "mean_speed_m_s": float(
            np.mean(np.concatenate([np.hypot(t.vel_m_s[:, 0], t.vel_m_s[:, 1]) for t in trials]))
        ),
    }
    return ModelArtifact(
        model=model,
        features=fs,
        feature_names=feature_names(fs, surfaces),
        surfaces=list(surfaces),
        rate_hz=trials[0].rate_hz,
        settings=settings.model_dump(),
        metrics=metrics,
        lineage=[t.run_id for t in trials],
        controller=dict(first.get("admittance") or {}),
        payload_flange_kg=float(first.get("payload_flange_kg", 0.0)),
        geometry=geometry,
        input_range=(x.min(axis=0).tolist(), x.max(axis=0).tolist()),
        output_range=(y.min(axis=0).tolist(), y.max(axis=0).tolist()),
        alpha=alpha,
        beta=beta,
    )


def run_id_of(path: str | Path) -> str:
    return Path(path).stem
