"""The demonstrated circle, as run metadata and model files store it (workpiece frame).

Parsed once where metadata comes in; a missing or malformed field is an error that names it, never
a silent default that would put the pad on a circle nobody drew.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from models.errors import DataError

CENTER_KEY = "circle_center_wp_m"
RADIUS_KEY = "circle_radius_m"
DIRECTION_KEY = "circle_direction"


@dataclass(frozen=True)
class WorkpieceCircle:
    """The circle a demonstration follows: centre (workpiece frame, m), radius (m) and direction
    (+1 counter-clockwise seen from above, −1 clockwise)."""

    center_wp_m: tuple[float, float, float]
    radius_m: float
    direction: int

    def __post_init__(self) -> None:
        if len(self.center_wp_m) != 3 or not all(math.isfinite(v) for v in self.center_wp_m):
            raise DataError(f"circle centre must be 3 finite numbers, got {self.center_wp_m!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise DataError(f"circle radius must be a positive length, got {self.radius_m!r}")
        if self.direction not in (1, -1):
            raise DataError(f"circle direction must be +1 or -1, got {self.direction!r}")

    @property
    def center_xy(self) -> tuple[float, float]:
        return self.center_wp_m[0], self.center_wp_m[1]

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], source: str = "metadata") -> WorkpieceCircle:
        """Read the circle from run metadata or a model's geometry; `source` names it in errors."""
        missing = [k for k in (CENTER_KEY, RADIUS_KEY, DIRECTION_KEY) if meta.get(k) is None]
        if missing:
            raise DataError(
                f"{source} has no {', '.join(missing)}: the circle's centre (workpiece frame, m), "
                "radius (m) and direction (+1 or -1) are all needed"
            )
        c = meta[CENTER_KEY]
        try:
            center = tuple(float(v) for v in c)
            radius, direction = float(meta[RADIUS_KEY]), meta[DIRECTION_KEY]
        except (TypeError, ValueError):
            raise DataError(
                f"{source}: {CENTER_KEY} must be 3 numbers and {RADIUS_KEY} a number, got "
                f"{c!r} and {meta[RADIUS_KEY]!r}"
            ) from None
        if len(center) != 3:
            raise DataError(f"{source}: {CENTER_KEY} must be 3 numbers, got {c!r}")
        if direction not in (1, -1):
            raise DataError(f"{source}: {DIRECTION_KEY} must be +1 or -1, got {direction!r}")
        return cls((center[0], center[1], center[2]), radius, int(direction))

    def to_meta(self) -> dict[str, Any]:
        """The metadata fields, as `from_meta` reads them."""
        return {
            CENTER_KEY: list(self.center_wp_m),
            RADIUS_KEY: self.radius_m,
            DIRECTION_KEY: self.direction,
        }
