"""The two feature sets, built the same way from a recorded trial and from the live loop.

thesis (10): position relative to the first contact (3), velocity (3), F_env (3), μ — the thesis's
    inputs. They let a model explain F_h by the instantaneous reaction, which the closed loop then
    amplifies (see DESIGN.md).
nocopy (4 + surfaces): position in the surface plane relative to the first contact (2), cos and
    sin of the phase along the circle, and a one-hot of the surface label. Nothing the closed loop
    feeds back: not F_env or μ (the reaction), not the velocity (the admittance's output, from which
    a model learns β ≈ b_t and cancels the damping), not the depth (F_env,n / k: the reaction again,
    through the surface's stiffness).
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


# What training uses unless told otherwise: the set that holds in closed loop (see `polishcell
# usecases`: the thesis set copies the reaction and lifts the pad off).
DEFAULT_FEATURES = FeatureSet.NOCOPY


def feature_names(fs: FeatureSet, surfaces: tuple[str, ...] = ()) -> list[str]:
    if fs is FeatureSet.THESIS:
        return [
            "rel_x",
            "rel_y",
            "rel_z",
            "vel_x",
            "vel_y",
            "vel_z",
            "fenv_x",
            "fenv_y",
            "fenv_z",
            "mu",
        ]
    return ["rel_x", "rel_y", "phase_cos", "phase_sin"] + [f"surface_{s}" for s in surfaces]


def trial_features(trial: Trial, fs: FeatureSet, surfaces: tuple[str, ...] = ()) -> np.ndarray:
    """Inputs (n, n_features) of a trial."""
    if fs is FeatureSet.THESIS:
        return np.concatenate(
            [trial.pos_rel_m, trial.vel_m_s, trial.f_env_n, trial.mu[:, None]], axis=1
        )
    if trial.surface not in surfaces:
        raise DataError(f"surface {trial.surface!r} is not among the model's {surfaces}")
    onehot = np.zeros((len(trial), len(surfaces)))
    onehot[:, surfaces.index(trial.surface)] = 1.0
    ph = trial.phase_rad[:, None]
    return np.concatenate([trial.pos_rel_m[:, :2], np.cos(ph), np.sin(ph), onehot], axis=1)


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
    if fs is FeatureSet.THESIS:
        return pos_rel.tolist() + vel.tolist() + f_env.tolist() + [mu]
    return [
        float(pos_rel[0]),
        float(pos_rel[1]),
        math.cos(phase_rad),
        math.sin(phase_rad),
    ] + surface_onehot
