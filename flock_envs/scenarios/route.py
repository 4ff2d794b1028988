"""The way around the obstacles: a route field over a map's free cells (``SimConfig.route_lookahead``).

Eq. (1)'s f5 points straight at the target, so a swarm whose straight line meets a wall with
its gap far off that line spreads along the wall and stays there (``scripts/arrival_limits.py``).
With ``route_lookahead`` = D > 0 a robot steers instead at the point D metres ahead on the
shortest way to the target that keeps the robots' clearance from every static edge:

* the cells are those of :func:`~flock_envs.scenarios.grid.free_grid` (the ``random`` family's
  solvability grid, 1 m cells, centres farther than ``clearance + cell / 2`` from every edge);
* the way is Dijkstra's from the free cells inside the target circle, 8-connected, a diagonal
  step ``sqrt(2)`` cells long and only between two free side cells, ties broken by cell index;
* with a margin M > 0 (``SimConfig.route_margin``) the way keeps to the middle of passages: a
  step into a cell whose centre lies d < M metres from the nearest blocked cell's (octile
  distance over the grid) costs ``1 + C (1 - d / M)`` times its length (C:
  ``route_margin_cost``), so the way gives up at most a ``1 + C`` longer detour to stay M from
  the walls; without a margin every step costs its length (the shortest way). Why: a swarm of
  100 robots is about 20 m wide, and on the shortest way, which grazes every corner, its outer
  robots are pushed into the walls (measured on the validation layouts, ``random`` maps: with
  the robot-robot collisions switched off the deaths stay, so they are wall contacts);
* a cell without a way (a robot next to a wall stands in a blocked cell) leads to the nearest
  cell with a way within :data:`REACH` cells (nearer offsets first), so a swarm pressed
  against a wall still knows the way;
* each cell's *waypoint* is the centre of the cell reached by walking its way until at least D
  metres were walked, or the target's cells; a cell in the target, or with no way at all, has
  none (NaN) and its robots steer straight at the target.

Moving obstacles are not part of the field (it is built once per layout); the robots sense and
avoid them as before. The field is data of the layout (:meth:`Scenario.route_field`, built once
and cached), packed into :class:`~flock_envs.scenarios.packing.LayoutBatch` for the kernels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from .grid import GRID_CELL, free_grid

if TYPE_CHECKING:
    from .model import Scenario

#: A cell without a way of its own leads to the nearest cell with a way within this many cells.
REACH = 3


@dataclass(frozen=True, eq=False)
class RouteField:
    """Per cell of a map's grid, the point a robot in it steers at (the module docstring).

    Attributes:
        origin: ``(2,)`` the lower-left corner of cell ``(0, 0)`` (the map's ``bounds``).
        cell: the side of a cell (m).
        nx, ny: cells along x and y; cell ``(i, j)`` is row ``i * ny + j`` of ``way``.
        way: ``(nx * ny, 2)`` float64, the waypoint of each cell; NaN: none (steer straight).
    """

    origin: np.ndarray
    cell: float
    nx: int
    ny: int
    way: np.ndarray

    def waypoint(self, px: float, py: float) -> tuple[float, float]:
        """The waypoint of the cell of ``(px, py)`` (:meth:`waypoints` of one position)."""
        wx, wy = self.waypoints(np.array([[px, py]], dtype=np.float64))[0]
        return float(wx), float(wy)

    def waypoints(self, p: np.ndarray) -> np.ndarray:
        """``(M, 2)``: the waypoint of the cell of each row of ``p`` ``(M, 2)``; NaN outside the
        grid or without one. The same arithmetic as the sensing kernel's lookup, so the same cell
        bit for bit."""
        fx = (p[:, 0] - self.origin[0]) / self.cell
        fy = (p[:, 1] - self.origin[1]) / self.cell
        inside = (fx >= 0.0) & (fy >= 0.0) & (fx < self.nx) & (fy < self.ny)
        row = np.where(inside, fx.astype(np.int64, copy=False) * self.ny + fy.astype(np.int64, copy=False), 0)
        out = np.full(p.shape, np.nan)
        out[inside] = self.way[row[inside]]
        return out


@nb.njit(cache=True, nogil=True)
def _heap_less(hd, hk, a, b):
    return hd[a] < hd[b] or (hd[a] == hd[b] and hk[a] < hk[b])


@nb.njit(cache=True, nogil=True)
def _shortest_ways(free, goal, cost):
    """``(dist, nxt)`` over the flat cells ``i * ny + j``: the cost of the cheapest 8-connected
    way to a ``goal`` cell through ``free`` cells (a step's length in cells times ``cost`` of the
    cell it enters, ``(nx * ny,)``; all ones: the length), and the next cell on it (-1: none,
    or a goal cell). Dijkstra with a binary heap keyed by ``(distance, cell)``: the pops come in
    the order of those keys, whatever the heap's layout, so the ways are unique."""
    nx, ny = free.shape
    n = nx * ny
    dist = np.full(n, np.inf)
    nxt = np.full(n, -1, dtype=np.int64)
    cap = 9 * n + 1  # every relaxation pushes once: at most 8 per cell, plus the goals
    hd = np.empty(cap)
    hk = np.empty(cap, dtype=np.int64)
    size = 0
    for k in range(n):  # the goals, in key order: already a heap
        if goal.flat[k] and free.flat[k]:
            dist[k] = 0.0
            hd[size] = 0.0
            hk[size] = k
            size += 1
    diag = math.sqrt(2.0)
    while size > 0:
        d = hd[0]
        k = hk[0]
        size -= 1
        hd[0] = hd[size]
        hk[0] = hk[size]
        s = 0
        while True:  # sift down
            lft = 2 * s + 1
            if lft >= size:
                break
            c = lft
            if lft + 1 < size and _heap_less(hd, hk, lft + 1, lft):
                c = lft + 1
            if not _heap_less(hd, hk, c, s):
                break
            hd[s], hd[c] = hd[c], hd[s]
            hk[s], hk[c] = hk[c], hk[s]
            s = c
        if d > dist[k]:
            continue
        i = k // ny
        j = k - i * ny
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                a = i + di
                b = j + dj
                if not (0 <= a < nx and 0 <= b < ny and free[a, b]):
                    continue
                if di != 0 and dj != 0 and not (free[i + di, j] and free[i, j + dj]):
                    continue  # no corner cutting past a blocked side cell
                q = a * ny + b
                step = (diag if (di != 0 and dj != 0) else 1.0) * cost[q]
                if d + step < dist[q]:
                    dist[q] = d + step
                    nxt[q] = k
                    s = size  # push, sift up
                    hd[s] = d + step
                    hk[s] = q
                    size += 1
                    while s > 0:
                        up = (s - 1) // 2
                        if not _heap_less(hd, hk, s, up):
                            break
                        hd[s], hd[up] = hd[up], hd[s]
                        hk[s], hk[up] = hk[up], hk[s]
                        s = up
    return dist, nxt


def _lead_wayless(dist: np.ndarray, nxt: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """``nxt`` with each cell without a way pointing at the nearest cell with one within
    :data:`REACH` cells (nearer offsets first, then by offset), or still -1."""
    has_way = (dist < np.inf).reshape(nx, ny)
    lead = np.full((nx, ny), -1, dtype=np.int64)
    flat = np.arange(nx * ny).reshape(nx, ny)
    offsets = sorted(((di, dj) for di in range(-REACH, REACH + 1) for dj in range(-REACH, REACH + 1) if di or dj),
                     key=lambda o: (o[0] ** 2 + o[1] ** 2, o))
    for di, dj in offsets:
        a0, a1 = max(0, -di), min(nx, nx - di)
        b0, b1 = max(0, -dj), min(ny, ny - dj)
        if a0 >= a1 or b0 >= b1:
            continue
        src = np.zeros((nx, ny), dtype=bool)  # cells whose neighbour at (di, dj) has a way
        dst = np.full((nx, ny), -1, dtype=np.int64)
        src[a0:a1, b0:b1] = has_way[a0 + di:a1 + di, b0 + dj:b1 + dj]
        dst[a0:a1, b0:b1] = flat[a0 + di:a1 + di, b0 + dj:b1 + dj]
        take = src & (lead < 0) & ~has_way
        lead[take] = dst[take]
    out = nxt.copy()
    wayless = ~has_way.ravel()
    out[wayless] = lead.ravel()[wayless]
    return out


def margin_costs(free: np.ndarray, cell: float, margin: float, margin_cost: float) -> np.ndarray:
    """``(nx * ny,)`` the cost factor of a step into each cell (the module docstring): ``1 + C (1 - d / M)``
    within ``margin`` M of the nearest blocked cell (d: the octile distance between cell centres,
    m), 1 beyond it, or everywhere when ``margin`` is 0 or no cell is blocked."""
    nx, ny = free.shape
    if margin <= 0.0 or free.all():
        return np.ones(nx * ny)
    d, _ = _shortest_ways(np.ones_like(free), np.ascontiguousarray(~free), np.ones(nx * ny))
    return 1.0 + margin_cost * np.clip(1.0 - d * cell / margin, 0.0, 1.0)


def build_route_field(scenario: Scenario, clearance: float, lookahead: float, margin: float = 0.0,
                      margin_cost: float = 0.0, cell: float = GRID_CELL) -> RouteField:
    """The :class:`RouteField` of ``scenario`` (the module docstring); use :meth:`Scenario.route_field`,
    which caches it.

    Args:
        clearance: the distance (m) the way keeps from every static edge, beyond half a cell.
        lookahead: D, how far ahead on the way the waypoint lies (m, > 0).
        margin: M, how far from the blocked cells (m) the way prefers to stay (0: the shortest way).
        margin_cost: C, the extra cost of a step next to a blocked cell, per unit of length.
        cell: the grid's cell side (m).
    """
    if not (math.isfinite(lookahead) and lookahead > 0.0):
        raise ValueError(f"route lookahead must be a finite distance > 0 m, got {lookahead!r}")
    for name, value in (("margin", margin), ("margin cost", margin_cost)):
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"route {name} must be finite and >= 0, got {value!r}")
    xs, ys, free = free_grid(scenario, clearance, cell)
    nx, ny = len(xs), len(ys)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    goal = (gx - scenario.target[0]) ** 2 + (gy - scenario.target[1]) ** 2 <= scenario.target_radius ** 2
    free = np.ascontiguousarray(free)
    dist, nxt = _shortest_ways(free, np.ascontiguousarray(goal), margin_costs(free, cell, margin, margin_cost))
    nxt = _lead_wayless(dist, nxt, nx, ny)
    # walk every cell's way until `lookahead` metres were walked or the way ends (a goal cell)
    ci, cj = np.divmod(np.arange(nx * ny), ny)
    here = np.arange(nx * ny)
    walked = np.zeros(nx * ny)
    going = nxt >= 0
    while going.any():
        step = nxt[here[going]]
        walked[going] += cell * np.hypot(ci[step] - ci[here[going]], cj[step] - cj[here[going]])
        here[going] = step
        going &= (walked < lookahead) & (nxt[here] >= 0)
    way = np.full((nx * ny, 2), np.nan)
    moved = here != np.arange(nx * ny)
    way[moved, 0] = xs[ci[here[moved]]]
    way[moved, 1] = ys[cj[here[moved]]]
    return RouteField(origin=np.array(scenario.bounds[:2], dtype=np.float64), cell=float(cell), nx=nx, ny=ny,
                      way=way)
