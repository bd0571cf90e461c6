"""Workpiece surfaces: friction with a seeded spatial variation, contact stiffness, ink removal."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SurfaceSpec(BaseModel):
    """Material parameters of one workpiece surface."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1, max_length=64)
    label: str = ""
    friction_mean: float = Field(gt=0.0, le=3.0, description="mean sliding friction coefficient")
    friction_std: float = Field(ge=0.0, le=1.0, description="std of the spatial variation")
    friction_scale_m: float = Field(
        default=0.03, gt=0.002, le=1.0, description="length scale of the variation"
    )
    friction_seed: int = 0
    contact_stiffness_n_per_m: float = Field(
        default=5e4, ge=1e3, le=1e6, description="normal stiffness of pad on surface"
    )
    ink_removal_per_pa: float = Field(
        gt=0.0, le=1e-6, description="Preston coefficient k: depth rate = k · pressure · speed"
    )


WHITEBOARD = SurfaceSpec(
    name="whiteboard",
    label="smooth melamine whiteboard",
    friction_mean=0.8,
    friction_std=0.2,
    friction_scale_m=0.06,
    friction_seed=11,
    contact_stiffness_n_per_m=2e4,
    ink_removal_per_pa=1.4e-10,
)
CHIPBOARD = SurfaceSpec(
    name="chipboard",
    label="porous chipboard",
    friction_mean=0.55,
    friction_std=0.07,
    friction_scale_m=0.06,
    friction_seed=23,
    contact_stiffness_n_per_m=1.5e4,
    ink_removal_per_pa=0.92e-10,
)
PRESETS: dict[str, SurfaceSpec] = {s.name: s for s in (WHITEBOARD, CHIPBOARD)}


class UnknownSurfaceError(KeyError):
    """A surface preset name that does not exist."""


def preset(name: str) -> SurfaceSpec:
    try:
        return PRESETS[name]
    except KeyError:
        raise UnknownSurfaceError(
            f"unknown surface preset {name!r}; expected one of {sorted(PRESETS)}"
        ) from None


class FrictionField:
    """μ(x, y) over the workpiece, sampled on a 1 mm grid from seeded random Fourier modes.

    The surface's own seed fixes its texture; `placement` (x, y) shifts where the workpiece frame
    sits on that texture, as a board set down anew for each trial.
    """

    def __init__(
        self,
        spec: SurfaceSpec,
        half_size_m: float,
        cell_m: float = 1e-3,
        placement_m: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        rng = np.random.default_rng(spec.friction_seed)
        n = int(round(2 * half_size_m / cell_m)) + 1
        axis = np.linspace(-half_size_m, half_size_m, n)
        px, py = placement_m
        xx, yy = np.meshgrid(axis + px, axis + py, indexing="xy")
        modes = 24
        k = rng.normal(0.0, 1.0 / spec.friction_scale_m, size=(modes, 2))
        phase = rng.uniform(0, 2 * np.pi, size=modes)
        field = np.zeros_like(xx)
        for (kx, ky), ph in zip(k, phase, strict=True):
            field += np.cos(kx * xx + ky * yy + ph)
        field *= np.sqrt(2.0 / modes)  # unit variance
        self.grid = np.clip(spec.friction_mean + spec.friction_std * field, 0.05, None)
        self._half = half_size_m
        self._cell = cell_m
        self._n = n

    def at(self, x_m: float, y_m: float) -> float:
        """μ at a point of the workpiece frame (clamped to the board's edge)."""
        i = int((y_m + self._half) / self._cell + 0.5)
        j = int((x_m + self._half) / self._cell + 0.5)
        i = min(max(i, 0), self._n - 1)
        j = min(max(j, 0), self._n - 1)
        return float(self.grid[i, j])
