"""What the use-cases record: each demonstration and autonomous run, with its columns, metadata and
ink maps. The measures and the figures are drawn from these; they are not part of report.json."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.usecases.headless import Push
from models.features import FeatureSet
from models.geometry import WorkpieceCircle
from sim.operators import HabitLog


@dataclass
class Recording:
    """One run on a freshly marked workpiece: its ticks as named columns, its metadata, the circle
    it went round, and the ink map (µm, 1 mm cells) before and after."""

    name: str
    surface: str
    cols: dict[str, np.ndarray]
    meta: dict[str, Any]
    circle: WorkpieceCircle
    ink_before: np.ndarray
    ink_after: np.ndarray


@dataclass
class Demo(Recording):
    operator: str
    seed: int
    ink_uniformity: float
    habits: HabitLog | None = None  # the operator's press factors while polishing


@dataclass
class AutoRun(Recording):
    features: FeatureSet
    dense_left: float  # fraction of the dense arc's ink left, NaN without a dense arc
    push: Push | None = None


@dataclass
class Traces:
    """What the figures are drawn from (not part of report.json)."""

    demos: list[Demo] = field(default_factory=list)
    autos: list[AutoRun] = field(default_factory=list)
    cv_predictions: dict[FeatureSet, list[tuple[str, np.ndarray, np.ndarray]]] = field(
        default_factory=dict
    )
    cycle_stats: dict[str, Any] = field(default_factory=dict)
    cv_rate_hz: float = 125.0
