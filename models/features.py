"""The two feature sets, built the same way from a recorded trial and from the live loop.

thesis (10): position relative to the first contact (3), velocity (3), F_env (3), μ — the thesis's
    inputs. They let a model explain F_h by the instantaneous reaction, which the closed loop then
    amplifies (see DESIGN.md).
nocopy (5 + surfaces): position in the surface plane relative to the first contact (2), cos and
    sin of the phase along the circle, the passes made (|phase| / 2π: how many times round since
    the first contact), and a one-hot of the surface label. Nothing the closed loop feeds back: not
    F_env or μ (the reaction), not the velocity (the admittance's output, from which a model learns
    β ≈ b_t and cancels the damping), not the depth (F_env,n / k: the reaction again, through the
    surface's stiffness).

The passes stand in for what a person sees: they press harder where ink is still visible, and the
ink fades pass by pass. The robot has no camera on the ink; the pass count is what it knows of that
(measured with `polishcell usecases --quick --seed 0`: leave-one-trial-out RMSE z on whiteboard
1.65 N without it, 1.40 N with it, against 1.88 N for the constant and 1.58 N for record-and-play).
Models trained before it was added have no `passes` among their feature names and are fed without
it.
"""

from __future__ import annotations

import enum
import math
from typing import overload

import numpy as np

from models.errors import DataError
from models.preprocess import Trial


class FeatureSet(enum.StrEnum):
    THESIS = "thesis"
    NOCOPY = "nocopy"


# What training uses unless told otherwise: the set that holds in closed loop (see `polishcell
# usecases`: the thesis set copies the reaction and lifts the pad off).
DEFAULT_FEATURES = FeatureSet.NOCOPY

PASSES = "passes"  # the nocopy feature: times round the circle since the first contact
_PER_TURN = 1.0 / (2 * math.pi)


@overload
def passes(phase_rad: float) -> float: ...
@overload
def passes(phase_rad: np.ndarray) -> np.ndarray: ...
def passes(phase_rad: float | np.ndarray) -> float | np.ndarray:
    """How many times round the circle since the first contact, from the unwrapped phase (a
    trial's array, or the live tick's float, without a numpy call on the float)."""
    if isinstance(phase_rad, np.ndarray):
        return np.abs(phase_rad) * _PER_TURN
    return abs(phase_rad) * _PER_TURN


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
    return ["rel_x", "rel_y", "phase_cos", "phase_sin", PASSES] + [f"surface_{s}" for s in surfaces]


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
    return np.concatenate(
        [trial.pos_rel_m[:, :2], np.cos(ph), np.sin(ph), passes(ph), onehot], axis=1
    )


def live_features(
    fs: FeatureSet,
    pos_rel: np.ndarray,
    vel: np.ndarray,
    f_env: np.ndarray,
    mu: float,
    phase_rad: float,
    surface_onehot: list[float],
    with_passes: bool = True,
) -> list[float]:
    """The same inputs for one tick of the loop (a plain list: this runs every tick).

    `with_passes` False gives the nocopy inputs of a model trained before the passes were a
    feature."""
    if fs is FeatureSet.THESIS:
        return pos_rel.tolist() + vel.tolist() + f_env.tolist() + [mu]
    head = [float(pos_rel[0]), float(pos_rel[1]), math.cos(phase_rad), math.sin(phase_rad)]
    if with_passes:
        head.append(passes(phase_rad))
    return head + surface_onehot
