"""The compiled grid tools of the layout checks: free cells of a map, and a 4-connected flood fill.

Used by :func:`~flock_envs.scenarios.model.layout_problem` (every user map) and
:func:`~flock_envs.scenarios.procedural.solvable` (the ``random`` family).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from ..geometry import ray_crosses, seg_nearest

if TYPE_CHECKING:
    from .model import Scenario

#: Side of the cells of the ``random`` family's solvability grid (m).
GRID_CELL = 1.0


def flood_fill(free: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The cells of ``free`` (a 2-D bool grid) 4-connected to a free cell of ``seeds``.

    Two cells are joined only through a shared side, never through a corner alone: a
    diagonal pinch is no passage. Compiled (a depth-first walk over the grid, each cell
    visited once).
    """
    free = np.ascontiguousarray(free, dtype=np.bool_)
    seeds = np.ascontiguousarray(seeds, dtype=np.bool_)
    if free.ndim != 2 or seeds.shape != free.shape:
        raise ValueError(f"flood_fill: free and seeds must be 2-D grids of one shape, got {free.shape}, {seeds.shape}")
    return _flood(free, seeds)


@nb.njit(cache=True, nogil=True)
def _flood(free, seeds):
    nx, ny = free.shape
    reached = np.zeros((nx, ny), dtype=np.bool_)
    stack = np.empty(nx * ny, dtype=np.int64)
    top = 0
    for i in range(nx):
        for j in range(ny):
            if seeds[i, j] and free[i, j]:
                reached[i, j] = True
                stack[top] = i * ny + j
                top += 1
    while top > 0:
        top -= 1
        i, j = divmod(stack[top], ny)
        for k in range(4):  # the four side neighbours
            a = i + (1 if k == 0 else -1 if k == 1 else 0)
            b = j + (1 if k == 2 else -1 if k == 3 else 0)
            if 0 <= a < nx and 0 <= b < ny and free[a, b] and not reached[a, b]:
                reached[a, b] = True
                stack[top] = a * ny + b
                top += 1
    return reached


@nb.njit(cache=True, nogil=True)
def _free_cells(xs, ys, seg_a, seg_b, poly_start, bbox, need):
    """``(len(xs), len(ys))`` bool: cell centres outside every polygon and farther than ``need``
    from every edge.

    The same operations as :func:`~flock_envs.geometry.inside_polygon` (even-odd rule) and
    :func:`~flock_envs.geometry.nearest_on_segments`, so the same cells bit for bit. Each
    polygon visits only the cells within ``need`` (plus 1e-6 m) of its bounding box: farther
    ones are outside it (a horizontal ray crosses it an even number of times, or not at
    all) and farther than ``need`` from each of its edges.
    """
    nx, ny = xs.shape[0], ys.shape[0]
    pad = need + 1e-6
    free = np.ones((nx, ny), dtype=np.bool_)
    if nx == 0 or ny == 0:
        return free
    step_x = xs[1] - xs[0] if nx > 1 else 1.0
    step_y = ys[1] - ys[0] if ny > 1 else 1.0
    for p in range(poly_start.shape[0] - 1):
        x0, y0, x1, y1 = bbox[p, 0], bbox[p, 1], bbox[p, 2], bbox[p, 3]
        i0 = max(0, int(math.floor((x0 - pad - xs[0]) / step_x)) - 1)
        i1 = min(nx - 1, int(math.ceil((x1 + pad - xs[0]) / step_x)) + 1)
        j0 = max(0, int(math.floor((y0 - pad - ys[0]) / step_y)) - 1)
        j1 = min(ny - 1, int(math.ceil((y1 + pad - ys[0]) / step_y)) + 1)
        for i in range(i0, i1 + 1):
            x = xs[i]
            if x0 - x > pad or x - x1 > pad:
                continue
            for j in range(j0, j1 + 1):
                y = ys[j]
                if not free[i, j] or y0 - y > pad or y - y1 > pad:
                    continue
                if y0 <= y <= y1:  # else no edge crosses the ray from (x, y)
                    crossings = 0
                    for s in range(poly_start[p], poly_start[p + 1]):
                        if ray_crosses(x, y, seg_a[s, 0], seg_a[s, 1], seg_b[s, 0], seg_b[s, 1]):
                            crossings += 1
                    if crossings % 2 == 1:
                        free[i, j] = False
                        continue
                for s in range(poly_start[p], poly_start[p + 1]):
                    qx, qy = seg_nearest(x, y, seg_a[s, 0], seg_a[s, 1], seg_b[s, 0], seg_b[s, 1])
                    dx = qx - x
                    dy = qy - y
                    if not math.sqrt(dx * dx + dy * dy) > need:
                        free[i, j] = False
                        break
    return free


def free_grid(scenario: Scenario, clearance: float, cell: float = GRID_CELL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid :func:`solvable` walks: ``(xs, ys, free)``.

    ``xs`` ``(nx,)`` and ``ys`` ``(ny,)`` are the cell centres (``cell`` m apart from the
    lower-left corner of ``scenario.bounds``); ``free[i, j]`` says the centre ``(xs[i], ys[j])``
    is outside every obstacle and farther than ``clearance + cell / 2`` from every edge.
    """
    xmin, ymin, xmax, ymax = scenario.bounds
    xs = np.arange(xmin + cell / 2.0, xmax, cell)
    ys = np.arange(ymin + cell / 2.0, ymax, cell)
    seg = scenario.segments
    free = _free_cells(xs, ys, np.ascontiguousarray(seg.a, np.float64), np.ascontiguousarray(seg.b, np.float64),
                       np.ascontiguousarray(seg.start, np.int64),
                       np.ascontiguousarray(seg.bbox.reshape(-1, 4), np.float64), float(clearance + cell / 2.0))
    return xs, ys, free
