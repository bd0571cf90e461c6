"""What the use-cases record: each demonstration and autonomous run, with its columns, metadata and
ink maps. The measures and the figures are drawn from these; they are not part of report.json."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.usecases.headless import Push
from models.features import FeatureSet
from models.geometry import WorkpieceCircle


@dataclass
class Demo:
    name: str
    operator: str
    surface: str
    seed: int
    cols: dict[str, np.ndarray]
    meta: dict[str, Any]
    circle: WorkpieceCircle
    ink_before: np.ndarray
    ink_after: np.ndarray
    ink_uniformity: float


@dataclass
class AutoRun:
    name: str
    surface: str
    features: FeatureSet
    cols: dict[str, np.ndarray]
    meta: dict[str, Any]
    circle: WorkpieceCircle
    ink_before: np.ndarray
    ink_after: np.ndarray
    dense_left: float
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
