"""A marker circle on the workpiece and its removal by Preston's law.

Ink is a thickness per 1 mm cell. Removal is zero-order and floored at zero:
depth rate = k · pressure · sliding speed, with pressure = pad normal force / pad area and the
sliding speed including the pad's orbital motion. Only cells under the pad lose ink.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class InkSpec(BaseModel):
    """The marked circle (workpiece frame) and an optional densely marked arc."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    center_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = Field(default=0.10, gt=0.01, le=0.3)
    line_width_m: float = Field(default=0.006, gt=0.0005, le=0.05)
    thickness_um: float = Field(default=1.0, gt=0.0, le=100.0)
    thickness_variation: float = Field(default=0.15, ge=0.0, lt=1.0)
    dense_arc_deg: tuple[float, float] | None = None  # (start, end), counter-clockwise from +x
    dense_factor: float = Field(default=3.0, ge=1.0, le=20.0)
    seed: int = 0


@dataclass(frozen=True)
class InkQuality:
    """Fraction of the initial ink removed, per region (NaN where a region is absent)."""

    circle: float
    dense: float
    regular: float


class InkMap:
    def __init__(self, spec: InkSpec, half_size_m: float, cell_m: float = 1e-3) -> None:
        self.spec = spec
        self.cell_m = cell_m
        n = int(round(2 * half_size_m / cell_m))
        self.shape = (n, n)
        self._half = half_size_m
        axis = (np.arange(n) + 0.5) * cell_m - half_size_m
        xx, yy = np.meshgrid(axis, axis, indexing="xy")
        cx, cy = spec.center_m
        r = np.hypot(xx - cx, yy - cy)
        on_ring = np.abs(r - spec.radius_m) <= spec.line_width_m / 2
        self._idx = np.flatnonzero(on_ring)
        self._x = xx.ravel()[self._idx].copy()
        self._y = yy.ravel()[self._idx].copy()
        ang_rad = np.arctan2(self._y - cy, self._x - cx)
        # Cells sorted by angle about the centre: the cells under the pad are then one or two
        # contiguous slices, found by bisection instead of a test of every cell.
        order = np.argsort(ang_rad, kind="stable")
        self._idx = self._idx[order]
        self._x = self._x[order]
        self._y = self._y[order]
        self._ang = ang_rad[order]
        ang = np.degrees(self._ang) % 360.0
        rng = np.random.default_rng(spec.seed)
        # Marker strokes are uneven along the line: a smooth seeded variation of the thickness.
        th = np.zeros_like(ang)
        for k in range(1, 7):
            th += rng.normal(0, 1) * np.cos(np.radians(ang) * k + rng.uniform(0, 2 * np.pi))
        th_std = float(np.std(th))
        th = th / max(th_std, 1e-9) * spec.thickness_variation
        h0 = spec.thickness_um * np.clip(1.0 + th, 0.3, None)
        self._dense = np.zeros(self._idx.size, dtype=bool)
        if spec.dense_arc_deg is not None:
            a0, a1 = (a % 360.0 for a in spec.dense_arc_deg)
            self._dense = (ang - a0) % 360.0 <= (a1 - a0) % 360.0
            h0 = np.where(self._dense, h0 * spec.dense_factor, h0)
        self._h0 = h0
        self._h = h0.copy()
        self._total0 = float(h0.sum())
        self._removed_cached = 0.0
        self._removed_stale = False  # ink was removed since `removed_fraction` last summed it
        # Where each 1° of angle begins in the sorted cells, so a window is found without a
        # search: index = _first[degree bin], refined by one bisection over a few cells.
        self._bins = 720
        edges = -math.pi + 2 * math.pi * np.arange(self._bins + 1) / self._bins
        self._first = np.searchsorted(self._ang, edges).tolist()
        # Cell centres as complex numbers: one subtraction and one abs give every distance.
        self._z = self._x + 1j * self._y
        self._ring_xy: np.ndarray | None = None

    # --- removal ------------------------------------------------------------------------------
    def apply(
        self,
        pad_x_m: float,
        pad_y_m: float,
        pad_radius_m: float,
        pressure_pa: float,
        sliding_speed_m_s: float,
        dt_s: float,
        k_per_pa: float,
    ) -> None:
        """Remove ink under the pad for dt_s at the given pressure and sliding speed."""
        if pressure_pa <= 0.0 or sliding_speed_m_s <= 0.0 or dt_s <= 0.0:
            return
        depth_um = k_per_pa * pressure_pa * sliding_speed_m_s * dt_s * 1e6
        # A cheap bounding test before the exact disc test.
        cx, cy = self.spec.center_m
        if abs(math.hypot(pad_x_m - cx, pad_y_m - cy) - self.spec.radius_m) > pad_radius_m + 0.01:
            return
        pad = complex(pad_x_m, pad_y_m)
        for sl in self._angular_window(pad_x_m - cx, pad_y_m - cy, pad_radius_m):
            under = np.abs(self._z[sl] - pad) <= pad_radius_m
            h = self._h[sl]  # a view: updated in place
            np.maximum(h - depth_um, 0.0, out=h, where=under)
        self._removed_stale = True

    def _angular_window(self, rx: float, ry: float, pad_radius_m: float) -> list[slice]:
        n = self._ang.size
        dist = math.hypot(rx, ry)
        if dist <= pad_radius_m + self.cell_m:
            return [slice(0, n)]
        half = math.asin(min(1.0, (pad_radius_m + self.cell_m) / dist)) + 0.01
        mid = math.atan2(ry, rx)
        lo, hi = mid - half, mid + half
        if lo < -math.pi:
            return [slice(self._below(lo + 2 * math.pi), n), slice(0, self._above(hi))]
        if hi > math.pi:
            return [slice(self._below(lo), n), slice(0, self._above(hi - 2 * math.pi))]
        return [slice(self._below(lo), self._above(hi))]

    def _below(self, a: float) -> int:
        """An index at or before the first cell at angle ≥ a (the window may start early)."""
        k = int((a + math.pi) * self._bins / (2 * math.pi))
        return self._first[min(max(k, 0), self._bins)]

    def _above(self, a: float) -> int:
        """An index at or after the first cell at angle ≥ a (the window may end late)."""
        k = int((a + math.pi) * self._bins / (2 * math.pi)) + 1
        return self._first[min(max(k, 0), self._bins)]

    # --- readouts ---
    @property
    def ring_xy(self) -> np.ndarray:
        """Centres (n, 2) of the marked cells, workpiece frame (read-only)."""
        if self._ring_xy is None:
            self._ring_xy = np.stack([self._x, self._y], axis=1)
            self._ring_xy.flags.writeable = False
        return self._ring_xy

    def left_fraction(self) -> np.ndarray:
        """Fraction (n,) of each marked cell's initial ink still there (a copy)."""
        out: np.ndarray = self._h / self._h0
        return out

    @property
    def removed_fraction(self) -> float:
        """Fraction of the circle's initial ink removed so far."""
        if self._removed_stale:
            self._removed_cached = 1.0 - float(self._h.sum()) / self._total0
            self._removed_stale = False
        return self._removed_cached

    def quality(self) -> InkQuality:
        def frac(mask: np.ndarray) -> float:
            if not mask.any():
                return float("nan")
            return 1.0 - float(self._h[mask].sum()) / float(self._h0[mask].sum())

        everything = np.ones_like(self._dense)
        return InkQuality(
            circle=frac(everything), dense=frac(self._dense), regular=frac(~self._dense)
        )

    def thickness_grid(self) -> np.ndarray:
        """Current thickness (µm) on the full grid, shape (n, n), row = y, column = x (a copy)."""
        grid = np.zeros(self.shape[0] * self.shape[1])
        grid[self._idx] = self._h
        return grid.reshape(self.shape)

    def initial_grid(self) -> np.ndarray:
        grid = np.zeros(self.shape[0] * self.shape[1])
        grid[self._idx] = self._h0
        return grid.reshape(self.shape)

    def left_uniformity(self) -> float:
        """Coefficient of variation of the ink left along the ring, by 10° sectors (0 = even)."""
        cx, cy = self.spec.center_m
        ang = np.degrees(np.arctan2(self._y - cy, self._x - cx)) % 360.0
        bins = np.minimum((ang // 10).astype(int), 35)
        left = np.bincount(bins, weights=self._h, minlength=36)
        mean = float(left.mean())
        return float(left.std() / mean) if mean > 0 else 0.0
