"""A run's ink maps (the workpiece as it started and as it ended), stored compactly.

The marked cells' centres in micrometres (int32, x then y) and the ink left on each in thousandths
(uint16), zlib-compressed: exactly what `GET /cell/ink` answers (6 and 3 decimals); the marker
ring's 3,752 cells take about 6 kB (37.5 kB raw). Pure functions; the recorder captures and
stores, the API reads.
"""

from __future__ import annotations

import zlib
from typing import NamedTuple

import numpy as np

from controller.cell import SceneView

# np.round(v, d) is rint(v · 10^d) / 10^d: the same steps here give the same floats back.
PER_M = 1e6  # the centres in micrometres
PER_ONE = 1e3  # the ink in thousandths


class InkMap(NamedTuple):
    t_s: float  # cell time the map was read at
    resolution_m: float  # side of one square ink cell
    x_m: np.ndarray  # (n,) the marked cells' centres, workpiece frame
    y_m: np.ndarray  # (n,)
    left: np.ndarray  # (n,) fraction of each cell's ink still there, 3 decimals


class Encoded(NamedTuple):
    t_s: float
    resolution_m: float
    n_cells: int
    data: bytes


def encode(scene: SceneView) -> Encoded:
    xy = np.rint(np.asarray(scene.ink_xy, dtype=float) * PER_M).astype("<i4")  # (n, 2)
    left = np.rint(np.clip(scene.ink_left, 0.0, 1.0) * PER_ONE).astype("<u2")
    n = int(left.shape[0])
    raw = np.ascontiguousarray(xy[:, 0]).tobytes() + np.ascontiguousarray(xy[:, 1]).tobytes()
    data = zlib.compress(raw + left.tobytes())
    return Encoded(float(scene.t_s), float(scene.ink_cell_m), n, data)


def decode(t_s: float, resolution_m: float, n_cells: int, data: bytes) -> InkMap:
    raw = zlib.decompress(data)
    if len(raw) != n_cells * 10:
        raise ValueError(f"an ink map of {n_cells} cells has {len(raw)} bytes, not {n_cells * 10}")
    xy = np.frombuffer(raw, dtype="<i4", count=2 * n_cells)
    left = np.frombuffer(raw, dtype="<u2", offset=8 * n_cells, count=n_cells)
    return InkMap(
        t_s=t_s,
        resolution_m=resolution_m,
        x_m=xy[:n_cells] / PER_M,
        y_m=xy[n_cells:] / PER_M,
        left=left / PER_ONE,
    )
