"""The learned model as the force reference of autonomous mode.

Features are built from the live state with the same definitions as in training; the output is
clamped to the range of forces the model was trained on, and inputs outside the training range are
counted and flagged, except the passes made, which are held within the range the model was shown
(past its last demonstrated pass it goes on as in that pass).
"""

from __future__ import annotations

import numpy as np

from controller.config import AutonomousPlan
from controller.reference import ReferenceInput
from models.artifact import ModelArtifact
from models.errors import DataError
from models.features import PASSES, FeatureSet, live_features
from models.geometry import WorkpieceCircle


class LearnedSource:
    """F_ref = F̂_h(features of the current state), clamped to the training range."""

    def __init__(self, artifact: ModelArtifact, surface: str) -> None:
        if (
            artifact.surfaces
            and artifact.features is FeatureSet.NOCOPY
            and surface not in artifact.surfaces
        ):
            raise DataError(
                f"the model knows surfaces {artifact.surfaces}; it cannot polish {surface!r}"
            )
        self.artifact = artifact
        self.name = f"model:{artifact.features.value}"
        self._onehot = [1.0 if s == surface else 0.0 for s in artifact.surfaces]
        self._in_lo = np.asarray(artifact.input_range[0])
        self._in_hi = np.asarray(artifact.input_range[1])
        margin = 0.05 * (self._in_hi - self._in_lo)
        self._in_lo_m = (self._in_lo - margin).tolist()
        self._in_hi_m = (self._in_hi + margin).tolist()
        self._out_lo = np.asarray(artifact.output_range[0])
        self._out_hi = np.asarray(artifact.output_range[1])
        self.out_of_range_ticks = 0
        self.out_of_range = False  # the last tick's inputs were outside the training range
        self.last_flagged: list[str] = []
        self._names = artifact.feature_names
        # Beyond the passes it was shown, the model goes on as in the last of them: the pass count
        # is held within the training range (the other inputs are flagged when outside theirs).
        # (its index, the range's low and high end), or None for a model without it
        self._passes: tuple[int, float, float] | None = None
        if PASSES in self._names:
            i = self._names.index(PASSES)
            self._passes = (i, float(self._in_lo[i]), float(self._in_hi[i]))

    def reset(self) -> None:
        self.out_of_range_ticks = 0
        self.out_of_range = False
        self.last_flagged = []

    def reference(self, x: ReferenceInput) -> np.ndarray:
        feats = live_features(
            self.artifact.features,
            x.pos_rel_m,
            x.vel_m_s,
            x.f_env,
            x.mu,
            x.phase_rad,
            self._onehot,
            self._passes is not None,
        )
        if self._passes is not None:
            i, lo_p, hi_p = self._passes
            feats[i] = min(max(feats[i], lo_p), hi_p)
        lo, hi = self._in_lo_m, self._in_hi_m
        outside = [i for i, v in enumerate(feats) if v < lo[i] or v > hi[i]]
        self.out_of_range = bool(outside)
        if outside:
            self.out_of_range_ticks += 1
            self.last_flagged = [self._names[i] for i in outside]
        f = self.artifact.model.predict_one(np.asarray(feats))
        out: np.ndarray = np.clip(f, self._out_lo, self._out_hi)
        return out


# The path guide's damper toward the demonstrations' mean speed yields to the learned speed profile:
# at 100 N·s/m it halved the profile's swing along the circle (0.024 against the expert's
# 0.051 m/s peak to peak on whiteboard); at 30 it keeps most of it (0.036; 0.045 of 0.052 on
# chipboard), the same contact, ink removed and pressing, and still breaks a stall.
SPEED_GAIN_N_S_PER_M = 30.0


def autonomous_plan(
    artifact: ModelArtifact, workpiece_origin_m: np.ndarray, cycles: float
) -> AutonomousPlan:
    """Where the model polishes: its demonstrations' first contact and circle (world frame)."""
    g = artifact.geometry
    circle = WorkpieceCircle.from_meta(g, "the model's geometry")
    origin = np.asarray(workpiece_origin_m, dtype=float)
    first = g.get("first_contact_wp_m") or [0.1, 0.0, 0.0]
    sp = (np.asarray(first, dtype=float) + origin).tolist()
    cp = (np.asarray(circle.center_wp_m) + origin).tolist()
    return AutonomousPlan(
        start_point_m=(sp[0], sp[1], sp[2]),
        circle_center_m=(cp[0], cp[1], cp[2]),
        radius_m=circle.radius_m,
        direction=circle.direction,
        cycles=cycles,
        speed_m_s=g.get("mean_speed_m_s") or None,
        speed_gain_n_s_per_m=SPEED_GAIN_N_S_PER_M,
    )
