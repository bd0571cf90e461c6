"""The two feature sets, built the same way from a recorded trial and from the live loop.

thesis (10): position relative to the first contact (3), velocity (3), F_env (3), μ — the thesis's
    inputs. They let a model explain F_h by the instantaneous reaction, which the closed loop then
    amplifies (see DESIGN.md).
nocopy (8 + surfaces): position relative to the first contact (3), velocity (3), cos and sin of the
    phase along the circle, and a one-hot of the surface label — nothing the reaction can be copied
    from.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from models.errors import DataError
from models.preprocess import Trial


class FeatureSet(enum.StrEnum):
    THESIS = "thesis"
    NOCOPY = "nocopy"


def feature_names(fs: FeatureSet, surfaces: tuple[str, ...] = ()) -> list[str]:
    base = ["rel_x", "rel_y", "rel_z", "vel_x", "vel_y", "vel_z"]
    if fs is FeatureSet.THESIS:
        return base + ["fenv_x", "fenv_y", "fenv_z", "mu"]
    return base + ["phase_cos", "phase_sin"] + [f"surface_{s}" for s in surfaces]


def trial_features(trial: Trial, fs: FeatureSet, surfaces: tuple[str, ...] = ()) -> np.ndarray:
    """Inputs (n, n_features) of a trial."""
    base = [trial.pos_rel_m, trial.vel_m_s]
    if fs is FeatureSet.THESIS:
        return np.concatenate(base + [trial.f_env_n, trial.mu[:, None]], axis=1)
    if trial.surface not in surfaces:
        raise DataError(f"surface {trial.surface!r} is not among the model's {surfaces}")
    onehot = np.zeros((len(trial), len(surfaces)))
    onehot[:, surfaces.index(trial.surface)] = 1.0
    ph = trial.phase_rad[:, None]
    return np.concatenate(base + [np.cos(ph), np.sin(ph), onehot], axis=1)


def live_features(
    fs: FeatureSet,
    pos_rel: np.ndarray,
    vel: np.ndarray,
    f_env: np.ndarray,
    mu: float,
    phase_rad: float,
    surface_onehot: list[float],
) -> list[float]:
    """The same inputs for one tick of the loop (a plain list: this runs every tick)."""
    x = pos_rel.tolist() + vel.tolist()
    if fs is FeatureSet.THESIS:
        return x + f_env.tolist() + [mu]
    return x + [math.cos(phase_rad), math.sin(phase_rad)] + surface_onehot
