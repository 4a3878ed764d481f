"""A uniform 2-D cell index over the ball obstacles: which balls can reach which vehicles.

The balls are hashed into square cells (side = the largest reach, ball radius + vehicle
radius + P_o) over the two axes of largest spread, and sorted by cell key; a vehicle then
only looks at the 3 x 3 cells around its own: three contiguous key ranges found by binary
search. Pure numpy, no Python loop over vehicles or balls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.types import FloatArray

IntpArray = NDArray[np.intp]


@dataclass(frozen=True, slots=True)
class ObstacleGrid:
    """Cell index of M balls whose centres were sorted by ``keys`` (see ``build_grid``).

    axes:    the two ENU axes hashed (largest spread first)
    origin:  (2,) lower corner of the grid on those axes [m]
    cell_m:  cell side [m], >= the largest reach
    ny:      number of cells along the second axis
    keys:    (M,) sorted cell key of each ball: ix * (ny + 2) + iy + 1
    """

    axes: tuple[int, int]
    origin: FloatArray
    cell_m: float
    ny: int
    keys: NDArray[np.int64]


def build_grid(centers: FloatArray, reach_m: float) -> tuple[ObstacleGrid, IntpArray]:
    """Grid over ``centers`` (M, 3) with cells of side ``reach_m``; returns (grid, order):
    the balls must be used in the order ``centers[order]``."""
    spread = np.ptp(centers, axis=0)
    a0, a1 = (int(a) for a in np.argsort(-spread, kind="stable")[:2])
    origin = centers[:, [a0, a1]].min(axis=0)
    cell = max(float(reach_m), 1e-6)
    ij = np.floor((centers[:, [a0, a1]] - origin) / cell).astype(np.int64)
    ny = int(ij[:, 1].max()) + 1
    keys = ij[:, 0] * (ny + 2) + ij[:, 1] + 1
    order = np.argsort(keys, kind="stable")
    grid = ObstacleGrid(axes=(a0, a1), origin=origin, cell_m=cell, ny=ny, keys=keys[order])
    return grid, order


def candidate_pairs(grid: ObstacleGrid, q: FloatArray) -> tuple[IntpArray, IntpArray]:
    """(rows, cols): every (vehicle, ball) pair in neighbouring cells, rows sorted.

    Complete: a ball within ``cell_m`` of a vehicle on the two hashed axes is always listed.
    """
    n = q.shape[0]
    a0, a1 = grid.axes
    ix = np.floor((q[:, a0] - grid.origin[0]) / grid.cell_m).astype(np.int64)
    iy = np.floor((q[:, a1] - grid.origin[1]) / grid.cell_m).astype(np.int64)
    y_lo = np.clip(iy - 1, 0, grid.ny - 1) + 1
    y_hi = np.clip(iy + 1, 0, grid.ny - 1) + 1
    valid = (iy + 1 >= 0) & (iy - 1 <= grid.ny - 1)
    cols3 = (ix[:, None] + np.array([-1, 0, 1])[None, :]) * (grid.ny + 2)  # (N, 3)
    lo = np.searchsorted(grid.keys, (cols3 + y_lo[:, None]).ravel(), side="left")
    hi = np.searchsorted(grid.keys, (cols3 + y_hi[:, None]).ravel(), side="right")
    counts = np.where(np.repeat(valid, 3), hi - lo, 0)
    total = int(counts.sum())
    rows = np.repeat(np.repeat(np.arange(n), 3), counts)
    offset = np.repeat(np.cumsum(counts) - counts - lo, counts)
    cols = np.arange(total) - offset
    return rows, cols
