"""Scenarios as data: obstacles, start region, target; spawning from a Generator.

The paper's test scenery (Sec. V) has three elements on the way from start to
target: a tunnel obstacle, a non-convex obstacle and a convex obstacle. The
``tunnel`` scenario lays them out left to right; its start region grows with the
number of robots so that any swarm size spawns at the configured density.

Registered: ``tunnel`` (the paper's map), ``open`` (arena walls only), ``random`` (a
solvable procedural map per layout seed, :mod:`flock_envs.procedural`) and ``moving``
(the paper's map with moving obstacles, :class:`~flock_envs.geometry.MovingObstacle`) and
``channel`` (the paper's map with a :class:`FlowChannel` of wind across the route).

Every face takes a *scenario spec*: a registered name (``"tunnel"``, ``"open"``,
``"random"``, ``"moving"``, ``"channel"``, or one added with :func:`register_scenario`), a :class:`Scenario`
(plain data, e.g. from :meth:`Scenario.from_polygons`) or a builder
``(n_agents, config, rng) -> Scenario``. :func:`resolve_scenario` turns a spec into
one layout, :func:`resolve_layouts` into the layout of each episode (layout seed
``s`` gives the builder :func:`layout_rng` ``(s)``, so the same seed always gives the
same layout). Scenarios and builders are picklable when the builders are
module-level functions or classes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import math
import numbers
import re
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple, Sequence, Union

import numba as nb
import numpy as np

from .geometry import EdgeGrid, MovingObstacle, Segments, as_polygon, inside_polygon, segments_of
from .params import MAX_AGENTS, SimConfig, check_int


@dataclass(frozen=True)
class FlowChannel:
    """A spatial wind: a straight strip of air flowing along itself (a "fluid barrier").

    Every robot within ``half_width`` of the line through ``point`` in direction
    ``angle`` is carried at ``speed`` along that direction (on top of the config's
    uniform wind). Laid across a route, it pushes the swarm sideways while it crosses.

    Args:
        point: ``(2,)`` a point on the channel's centre line (m).
        angle: direction of the flow (rad, 0 = +x).
        half_width: > 0, half the channel's width (m).
        speed: flow speed (m/s, >= 0).
    """

    point: tuple[float, float]
    angle: float
    half_width: float
    speed: float

    def __post_init__(self) -> None:
        pt = _point(self.point, "FlowChannel point")
        object.__setattr__(self, "point", (float(pt[0]), float(pt[1])))
        for name, low in (("angle", -math.inf), ("half_width", 1e-9), ("speed", 0.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(value) or value < low:
                raise ValueError(f"FlowChannel {name} must be a finite number{'' if low == -math.inf else f' >= {low:g}'},"
                                 f" got {value!r}")
            object.__setattr__(self, name, float(value))

    @property
    def params(self) -> np.ndarray:
        """``(6,)`` for the kernels: point x, y, unit direction x, y, half width, speed."""
        return np.array([*self.point, math.cos(self.angle), math.sin(self.angle), self.half_width, self.speed])

    def velocity_at(self, xy: np.ndarray) -> np.ndarray:
        """``(..., 2)``: the channel's air velocity at positions ``(..., 2)`` (numpy twin of the kernel's)."""
        px, py, ux, uy, half, speed = self.params
        across = (xy[..., 0] - px) * -uy + (xy[..., 1] - py) * ux
        inside = np.abs(across) <= half
        return inside[..., None] * speed * np.array([ux, uy])


@dataclass(frozen=True)
class Scenario:
    """A 2-D arena. Lengths in metres. Plain data: picklable, shareable between processes."""

    name: str
    obstacles: tuple[np.ndarray, ...]  # each (V, 2): polygon vertices, counter-clockwise
    obstacle_kinds: tuple[str, ...]  # one label per obstacle ("wall", "tunnel", "non_convex", "convex")
    start_low: np.ndarray  # (2,) lower-left corner of the start rectangle
    start_high: np.ndarray  # (2,) upper-right corner of the start rectangle
    target: np.ndarray  # (2,) centre of the circular target area
    target_radius: float
    bounds: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) for rendering
    segments: Segments  # all obstacle edges, flattened for the kernels
    #: obstacles whose pose is a pure function of time (sensed and touched where they are at each step)
    moving: tuple[MovingObstacle, ...] = ()
    #: spatial winds that carry the robots (see :meth:`with_flows`)
    flows: tuple[FlowChannel, ...] = ()
    #: provenance of a generated layout (e.g. ``layout_seed``, ``rejected_draws``); not compared
    info: Mapping[str, Any] = field(default_factory=dict, compare=False)
    _grids: dict = field(default_factory=dict, compare=False, repr=False)  # reach -> EdgeGrid

    @classmethod
    def from_polygons(cls, name: str, obstacles: Sequence[Any], start_low: Any, start_high: Any,
                      target: Any, target_radius: float, *, kinds: Sequence[str] | None = None,
                      bounds: Sequence[float] | None = None, info: Mapping[str, Any] | None = None,
                      moving: Sequence[MovingObstacle] = (), check_layout: bool = True) -> "Scenario":
        """A scenario from obstacle polygons: checked, oriented counter-clockwise, flattened.

        With ``check_layout`` (default), the map must make sense to fly (:func:`check_layout`):
        the start region and the target centre lie within ``bounds``, no obstacle (moving
        ones where they are at t = 0) overlaps the start region, the target centre is in no
        obstacle, and the target can be reached from the start region (a flood fill over a
        grid of at most 0.5 m cells; else the obstacles seal it off, or the start region lies
        outside the walls that enclose it).

        Args:
            name: the scenario's name (reports, file names).
            obstacles: polygons, each ``(V, 2)`` vertices (V >= 3, finite, simple: no edge
                crosses or touches another except its two neighbours at their shared vertex).
                Either orientation; clockwise ones are reversed.
            start_low, start_high: ``(2,)`` corners of the start rectangle (low < high).
            target: ``(2,)`` centre of the target circle.
            target_radius: > 0, metres.
            kinds: one label per obstacle (default ``"obstacle"``).
            bounds: ``(xmin, ymin, xmax, ymax)`` drawn by the renderer (default: everything,
                with a 2 m margin).
            info: free-form provenance kept with the scenario.
            moving: :class:`~flock_envs.geometry.MovingObstacle` s (their shapes are checked
                and oriented like the obstacles).
            check_layout: check the start region and the target against the obstacles (the
                ``random`` family passes False: its own check, :func:`~flock_envs.procedural.solvable`,
                is stricter).

        Raises:
            ValueError: naming the polygon (by index and kind) and its problem (vertices that
                are not real numbers included), or the bad start region, target or bounds,
                or (``check_layout``) what makes the map unflyable.
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"scenario name must be a non-empty string, got {name!r}")
        obstacles = list(obstacles)
        if kinds is None:
            kinds = ("obstacle",) * len(obstacles)
        kinds = tuple(str(k) for k in kinds)
        if len(kinds) != len(obstacles):
            raise ValueError(f"scenario {name!r}: {len(kinds)} kinds for {len(obstacles)} obstacles")
        polys = tuple(check_polygon(p, f"obstacle {i} ({kinds[i]}) of scenario {name!r}")
                      for i, p in enumerate(obstacles))
        lo = _point(start_low, f"scenario {name!r}: start_low")
        hi = _point(start_high, f"scenario {name!r}: start_high")
        if not (lo < hi).all():
            raise ValueError(f"scenario {name!r}: start_low {lo.tolist()} must be below start_high {hi.tolist()}")
        tgt = _point(target, f"scenario {name!r}: target")
        if isinstance(target_radius, bool) or not isinstance(target_radius, (int, float, np.floating)) \
                or not math.isfinite(target_radius) or target_radius <= 0:
            raise ValueError(f"scenario {name!r}: target_radius must be a finite number > 0, got {target_radius!r}")
        if bounds is None:
            pts = np.vstack([*polys, lo[None], hi[None], (tgt - target_radius)[None], (tgt + target_radius)[None]])
            bounds = (*(pts.min(axis=0) - 2.0), *(pts.max(axis=0) + 2.0))
        b = tuple(float(v) for v in bounds)
        if len(b) != 4 or not all(math.isfinite(v) for v in b) or not (b[0] < b[2] and b[1] < b[3]):
            raise ValueError(f"scenario {name!r}: bounds must be finite (xmin, ymin, xmax, ymax) with "
                             f"min < max, got {bounds!r}")
        checked = []
        for i, m in enumerate(moving):
            if not isinstance(m, MovingObstacle):
                raise ValueError(f"scenario {name!r}: moving obstacle {i} must be a MovingObstacle, got {m!r}")
            shape = check_polygon(m.shape, f"moving obstacle {i} ({m.kind}) of scenario {name!r}")
            checked.append(MovingObstacle(shape, m.motion, np.asarray(m.params, np.float64), m.kind))
        out = cls(name=name, obstacles=polys, obstacle_kinds=kinds, start_low=lo, start_high=hi,
                  target=tgt, target_radius=float(target_radius), bounds=b,
                  segments=segments_of(list(polys)), moving=tuple(checked), info=dict(info or {}))
        if check_layout:
            problem = layout_problem(out)
            if problem:
                raise ValueError(f"scenario {name!r}: {problem}")
        return out

    def with_flows(self, *channels: FlowChannel, name: str | None = None) -> "Scenario":
        """This scenario with ``channels`` added (a new Scenario; the geometry is shared)."""
        for i, ch in enumerate(channels):
            if not isinstance(ch, FlowChannel):
                raise ValueError(f"scenario {self.name!r}: flow {i} must be a FlowChannel, got {ch!r}")
        return dataclasses.replace(self, name=name or self.name, flows=self.flows + tuple(channels), _grids={})

    def obstacles_at(self, t: float) -> tuple[np.ndarray, ...]:
        """Every obstacle polygon at time ``t`` (s): the fixed ones, then the moving ones where they are."""
        return self.obstacles + tuple(m.polygon_at(t) for m in self.moving)

    def edge_grid(self, reach: float) -> EdgeGrid:
        """The edges near each cell of the arena, for queries of radius ``reach`` (built once)."""
        if reach not in self._grids:
            self._grids[reach] = EdgeGrid.build(self.segments, reach)
        return self._grids[reach]

    def fingerprint(self) -> str:
        """A digest of the geometry (obstacles, start region, target, bounds): equal layouts share it."""
        h = hashlib.sha1()
        for poly in self.obstacles:
            h.update(np.ascontiguousarray(poly, dtype=np.float64).tobytes())
            h.update(b"|")
        for arr in (self.start_low, self.start_high, self.target,
                    np.array([self.target_radius, *self.bounds], dtype=np.float64)):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        for f in self.flows:
            h.update(b"flow")
            h.update(f.params.tobytes())
        for m in self.moving:
            h.update(m.motion.encode())
            h.update(np.ascontiguousarray(m.shape, dtype=np.float64).tobytes())
            h.update(np.ascontiguousarray(m.params, dtype=np.float64).tobytes())
        h.update(self.name.encode())
        return h.hexdigest()

    def __eq__(self, other: object) -> bool:
        """Same geometry (name, obstacles, start region, target, bounds); ``info`` is not compared."""
        if not isinstance(other, Scenario):
            return NotImplemented
        return self is other or (self.obstacle_kinds == other.obstacle_kinds
                                 and self.fingerprint() == other.fingerprint())

    def __hash__(self) -> int:
        return hash(self.fingerprint())

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_grids"] = {}  # rebuilt on demand: keeps pickles (worker processes) small
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def spawn(self, n_agents: int, config: SimConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Random start positions with minimum spacing, and initial velocities.

        A jittered lattice: the start rectangle is cut into square cells no smaller than
        ``spawn_spacing``; ``n_agents`` distinct cells are drawn and each robot is placed
        uniformly in its cell shrunk by ``spawn_spacing / 2`` on every side, so any two
        robots are at least ``spawn_spacing`` apart.

        Returns:
            pos ``(N, 2)`` and vel ``(N, 2)`` float64 arrays.
        """
        size = self.start_high - self.start_low
        cell = max(config.spawn_spacing, 1e-9, math.sqrt(1.0 / config.spawn_density))
        nx = max(1, int(size[0] // cell))
        ny = max(1, int(size[1] // cell))
        if nx * ny < n_agents:
            raise ValueError(
                f"start region of scenario {self.name!r} holds {nx * ny} robots at spacing "
                f"{cell:.3g} m, asked for n_agents={n_agents}")
        cells = rng.choice(nx * ny, size=n_agents, replace=False)
        cx, cy = cells % nx, cells // nx
        margin = min(config.spawn_spacing / 2.0, cell / 2.0)
        jitter = rng.uniform(margin, cell - margin, size=(n_agents, 2)) if cell > 2 * margin \
            else np.full((n_agents, 2), cell / 2.0)
        pos = self.start_low + np.stack([cx, cy], axis=1) * cell + jitter
        angle = rng.uniform(-math.pi, math.pi, size=n_agents)
        vel = config.initial_speed * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        return pos, vel


def _only_real(value: Any, what: str) -> None:
    """Raise ValueError naming the first entry of ``value`` (nested sequences or an array)
    that is not a real number: strings, bytes, booleans and complex numbers are refused,
    not converted (``True`` would become 1.0, ``"3"`` 3.0, ``1 + 2j`` 1.0 with a warning)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ValueError(f"{what} must be real numbers, got an array of dtype {value.dtype}: "
                             f"{np.array2string(value, threshold=6)}")
        return
    if isinstance(value, (list, tuple)):
        for v in value:
            _only_real(v, what)
        return
    if isinstance(value, (bool, np.bool_, str, bytes, complex, np.complexfloating)) \
            or not isinstance(value, numbers.Real):
        raise ValueError(f"{what} must be real numbers, got {type(value).__name__} {value!r}")


def _point(value: Any, what: str) -> np.ndarray:
    _only_real(value, what)
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (2,) or not np.isfinite(arr).all():
        raise ValueError(f"{what} must be a finite (x, y) pair, got {value!r}")
    return arr


@nb.njit(cache=True, inline="always")
def _on(px, py, qx, qy, rx, ry, d):
    """Is r on segment pq, given that the cross product ``d`` of (q - p, r - p) is computed?"""
    return d == 0 and min(px, qx) <= rx <= max(px, qx) and min(py, qy) <= ry <= max(py, qy)


@nb.njit(cache=True)
def _polygon_problem(poly):
    """The first problem of a polygon's edges: ``(code, k, c)``.

    ``code`` 0: none; 1: edge ``k`` has zero length; 2: edges ``k - 1`` and ``k`` fold back
    onto each other; 3: edge ``k`` meets the non-adjacent edge ``c`` (crossing or touching),
    the first such pair in row order. The checks of :func:`check_polygon`, compiled (the
    same products and comparisons, so the same answers).
    """
    V = poly.shape[0]
    for k in range(V):
        if poly[(k + 1) % V, 0] - poly[k, 0] == 0.0 and poly[(k + 1) % V, 1] - poly[k, 1] == 0.0:
            return 1, k, 0
    for k in range(V):
        ex, ey = poly[(k + 1) % V, 0] - poly[k, 0], poly[(k + 1) % V, 1] - poly[k, 1]
        px, py = poly[k, 0] - poly[k - 1, 0], poly[k, 1] - poly[k - 1, 1]
        if px * ey - py * ex == 0.0 and px * ex + py * ey < 0.0:
            return 2, k, 0
    for i in range(V):
        ax, ay, bx, by = poly[i, 0], poly[i, 1], poly[(i + 1) % V, 0], poly[(i + 1) % V, 1]
        for j in range(i + 2, V):
            if i == 0 and j == V - 1:
                continue
            cx, cy, dx, dy = poly[j, 0], poly[j, 1], poly[(j + 1) % V, 0], poly[(j + 1) % V, 1]
            d1 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
            d2 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
            d3 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            d4 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
            if (d1 * d2 < 0 and d3 * d4 < 0) or _on(cx, cy, dx, dy, ax, ay, d1) or _on(cx, cy, dx, dy, bx, by, d2) \
                    or _on(ax, ay, bx, by, cx, cy, d3) or _on(ax, ay, bx, by, dx, dy, d4):
                return 3, i, j
    return 0, 0, 0


def check_polygon(vertices: Any, label: str = "polygon") -> np.ndarray:
    """Validate one obstacle polygon and return it counter-clockwise, ``(V, 2)`` float64.

    Checks: shape ``(V >= 3, 2)``, finite, no zero-length edge, non-zero area, simple (no
    two edges cross or touch except neighbours at their shared vertex, and no edge folds
    back onto its neighbour).

    Raises:
        ValueError: ``"<label>: <problem>"``.
    """
    _only_real(vertices, f"{label}: vertices")
    try:
        poly = as_polygon(vertices)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{label}: {exc}") from None
    V = len(poly)
    code, k, c = _polygon_problem(np.ascontiguousarray(poly))
    nxt = poly[(np.arange(V) + 1) % V]
    if code == 1:
        raise ValueError(f"{label}: zero-length edge {k} (vertices {k} and {(k + 1) % V} coincide at "
                         f"{poly[k].tolist()})")
    if code == 2:
        raise ValueError(f"{label}: not simple: edges {(k - 1) % V} and {k} fold back onto each other at "
                         f"vertex {k} {poly[k].tolist()}")
    if code == 3:
        raise ValueError(f"{label}: not simple: edge {k} ({poly[k].tolist()} -> {nxt[k].tolist()}) "
                         f"meets edge {c} ({poly[c].tolist()} -> {nxt[c].tolist()})")
    area2 = float(np.sum(poly[:, 0] * nxt[:, 1] - nxt[:, 0] * poly[:, 1]))
    if area2 == 0.0:
        raise ValueError(f"{label}: zero area (all vertices on one line?)")
    if area2 < 0.0:
        poly = np.ascontiguousarray(poly[::-1])
    return poly


#: The layout check's grid: cells of at most this side (m), and at most :data:`LAYOUT_CELLS` of them.
LAYOUT_CELL = 0.5
LAYOUT_CELLS = 2_000_000


def _rect_meets_polygon(lo: np.ndarray, hi: np.ndarray, poly: np.ndarray) -> bool:
    """Do the interiors of the rectangle ``lo..hi`` and the polygon meet? (Touching is not meeting.)"""
    if (poly[:, 0].max() <= lo[0] or poly[:, 0].min() >= hi[0] or poly[:, 1].max() <= lo[1]
            or poly[:, 1].min() >= hi[1]):
        return False
    inner = (poly[:, 0] > lo[0]) & (poly[:, 0] < hi[0]) & (poly[:, 1] > lo[1]) & (poly[:, 1] < hi[1])
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], (lo + hi) / 2.0])
    if inner.any() or inside_polygon(corners, poly).any():
        return True
    rect = segments_of([corners[:4]])
    edges = segments_of([poly])
    return _edges_cross(edges.a, edges.b, rect.a, rect.b)


def _edges_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    """Does a segment ``a-b`` properly cross a segment ``c-d`` (each end strictly on either side)?"""
    def cross(o, u, v):
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

    A, B, C, D = a[:, None], b[:, None], c[None], d[None]
    return bool(((cross(A, B, C) * cross(A, B, D) < 0) & (cross(C, D, A) * cross(C, D, B) < 0)).any())


def layout_problem(scenario: Scenario) -> str:
    """What makes ``scenario`` unflyable, or ``""`` (the check of :meth:`Scenario.from_polygons`).

    In order: the start region or the target centre outside ``bounds``; an obstacle (a
    moving one where it is at t = 0) overlapping the start region (its robots would spawn
    inside it and die at once); the target centre inside an obstacle; no free cell in the
    target; the target not reachable from the start region (a 4-connected flood fill of the
    cells of a grid over ``bounds`` whose centre is outside every obstacle and farther than
    half a cell from every edge: cells of :data:`LAYOUT_CELL` m, coarser when the arena would
    need more than :data:`LAYOUT_CELLS`).
    """
    from .procedural import flood_fill, free_grid

    sc = scenario
    lo, hi, tgt = sc.start_low, sc.start_high, sc.target
    x0, y0, x1, y1 = sc.bounds
    if lo[0] < x0 or lo[1] < y0 or hi[0] > x1 or hi[1] > y1:
        return f"the start region {lo.tolist()}..{hi.tolist()} is not within the bounds {list(sc.bounds)}"
    if not (x0 < tgt[0] < x1 and y0 < tgt[1] < y1):
        return f"the target centre {tgt.tolist()} is not within the bounds {list(sc.bounds)}"
    shapes = [(f"obstacle {i} ({kind})", poly) for i, (poly, kind) in enumerate(zip(sc.obstacles, sc.obstacle_kinds))]
    shapes += [(f"moving obstacle {i} ({m.kind}) at t = 0", m.polygon_at(0.0)) for i, m in enumerate(sc.moving)]
    for what, poly in shapes:
        if _rect_meets_polygon(lo, hi, poly):
            return f"{what} overlaps the start region {lo.tolist()}..{hi.tolist()}: robots would spawn inside it"
    for i, (poly, kind) in enumerate(zip(sc.obstacles, sc.obstacle_kinds)):
        if inside_polygon(tgt[None], poly)[0]:
            return f"the target centre {tgt.tolist()} lies inside obstacle {i} ({kind})"
    cell = max(LAYOUT_CELL, math.sqrt((x1 - x0) * (y1 - y0) / LAYOUT_CELLS))
    xs, ys, free = free_grid(sc, 0.0, cell)
    gx, gy = xs[:, None], ys[None, :]
    in_target = (gx - tgt[0]) ** 2 + (gy - tgt[1]) ** 2 <= sc.target_radius ** 2
    if not (in_target & free).any():
        return (f"no free space in the target (centre {tgt.tolist()}, radius {sc.target_radius:g}): obstacles "
                f"cover it (checked on a {cell:.3g} m grid)")
    in_start = (gx >= lo[0]) & (gx <= hi[0]) & (gy >= lo[1]) & (gy <= hi[1])
    if not in_start.any():  # a start region smaller than a cell: the cell of its centre
        mid = (lo + hi) / 2.0
        in_start[np.abs(xs - mid[0]).argmin(), np.abs(ys - mid[1]).argmin()] = True
    reached = flood_fill(free, in_start)
    if not (reached & in_target).any():
        border = reached[0].any() or reached[-1].any() or reached[:, 0].any() or reached[:, -1].any()
        where = "the start region lies outside the walls that enclose the target" if border \
            else "obstacles seal the target off from the start region"
        return (f"the target (centre {tgt.tolist()}) cannot be reached from the start region "
                f"{lo.tolist()}..{hi.tolist()}: {where} (checked on a {cell:.3g} m grid, keeping half a cell "
                f"from every edge; Scenario.from_polygons(..., check_layout=False) skips this check)")
    return ""


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return as_polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def start_region(n_agents: int, config: SimConfig, right: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """The start rectangle of ``n_agents`` robots, right edge at x = ``right``, centred on y = 0.

    About 1.5 lattice cells per robot, 10-40 m high, growing to the left with the swarm.
    """
    area = n_agents / config.spawn_density * 1.5  # 1/3 of the lattice cells stay free
    cell = max(config.spawn_spacing, math.sqrt(1.0 / config.spawn_density))
    height = min(max(math.sqrt(area), 10.0), 40.0)
    height = max(height, cell)
    width = max(area / height, 8.0)
    # Enough whole cells for n_agents (the lattice floors the sizes).
    while (int(width // cell)) * (int(height // cell)) < n_agents:
        width += cell
    return np.array([right - width, -height / 2.0]), np.array([right, height / 2.0])


def tunnel(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The paper's test scenery: tunnel, non-convex pocket, convex obstacle, target.

    Left to right (metres): the start region (its right edge at x = 25, growing to the
    left with the swarm), a tunnel through a wall that spans the arena: a funnel from a
    24 m wide mouth at x = 35 narrowing to a 6 m wide, 15 m long corridor (x 45-60), a
    C-shaped obstacle (x 80-92, y -3..17) whose 8 m deep pocket (y 1..13) opens towards
    the incoming swarm, a convex hexagon of radius 7 centred at
    (112, 0), and the circular target of radius 6 centred at (140, 0). ``rng`` is unused
    (the layout is fixed).
    """
    start_low, start_high = start_region(n_agents, config)
    height = start_high[1] - start_low[1]
    half_h = max(30.0, height / 2.0 + 5.0)
    x_left = start_low[0] - 5.0
    x_right = 150.0
    t = 2.0  # arena wall thickness
    gap = 3.0  # tunnel half-width
    obstacles = [
        _rect(x_left - t, -half_h - t, x_right + t, -half_h),  # bottom wall
        _rect(x_left - t, half_h, x_right + t, half_h + t),  # top wall
        _rect(x_left - t, -half_h, x_left, half_h),  # left wall
        _rect(x_right, -half_h, x_right + t, half_h),  # right wall
        # tunnel: a funnel (x 35-45, mouth 24 m wide) narrowing into the 6 m corridor (x 45-60)
        as_polygon([[35.0, -half_h], [60.0, -half_h], [60.0, -gap], [45.0, -gap], [35.0, -12.0]]),
        as_polygon([[35.0, 12.0], [45.0, gap], [60.0, gap], [60.0, half_h], [35.0, half_h]]),
        as_polygon([[80.0, -3.0], [92.0, -3.0], [92.0, 17.0], [80.0, 17.0], [80.0, 13.0],
                    [88.0, 13.0], [88.0, 1.0], [80.0, 1.0]]),  # C-shape, pocket opens to -x
        as_polygon([[112.0 + 7.0 * math.cos(a), 7.0 * math.sin(a)]
                    for a in np.linspace(0.0, 2.0 * math.pi, 6, endpoint=False) + math.pi / 6]),
    ]
    kinds = ("wall", "wall", "wall", "wall", "tunnel", "tunnel", "non_convex", "convex")
    return Scenario.from_polygons("tunnel", obstacles, start_low, start_high, target=(140.0, 0.0),
                                  target_radius=6.0, kinds=kinds,
                                  bounds=(x_left - t, -half_h - t, x_right + t, half_h + t))


def open_field(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """No obstacles but the arena walls: a control scenario for pure flocking."""
    base = tunnel(n_agents, config)
    return Scenario.from_polygons("open", base.obstacles[:4], base.start_low, base.start_high,
                                  base.target, base.target_radius, kinds=base.obstacle_kinds[:4],
                                  bounds=base.bounds)


def _regular(n: int, radius: float, angle: float = 0.0) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False) + angle
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


def moving(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The paper's map (``tunnel``) plus three moving convex obstacles crossing the route.

    A 3 m square going up and down between the tunnel exit and the C-shape (x = 70,
    y -14..14, 1.2 m/s), a pentagon of radius 2.5 going up and down between the C-shape
    and the hexagon (x = 98.5, y -15..10, 1 m/s), and a triangle of radius 1.5 circling
    (127, 0) at radius 5 before the target (1 m/s). ``rng`` is unused (fixed motions).
    """
    base = tunnel(n_agents, config)
    movers = (
        MovingObstacle.line(_regular(4, 1.5 * math.sqrt(2.0), math.pi / 4), (70.0, -14.0), (70.0, 14.0),
                            speed=1.2, phase=0.25),
        MovingObstacle.line(_regular(5, 2.5, math.pi / 2), (98.5, -15.0), (98.5, 10.0), speed=1.0, phase=0.6),
        MovingObstacle.circle(_regular(3, 1.5), (127.0, 0.0), 5.0, speed=1.0, phase=0.0),
    )
    return Scenario.from_polygons("moving", base.obstacles, base.start_low, base.start_high, base.target,
                                  base.target_radius, kinds=base.obstacle_kinds, bounds=base.bounds,
                                  moving=movers)


def channel(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The paper's map (``tunnel``) with a flow channel across the route: a 10 m wide strip
    between the tunnel exit and the C-shape (centred on x = 70) where the air flows towards
    +y at 1 m/s (half of ``v_max``). ``rng`` is unused (fixed layout)."""
    return tunnel(n_agents, config).with_flows(
        FlowChannel(point=(70.0, 0.0), angle=math.pi / 2, half_width=5.0, speed=1.0), name="channel")


def random_family(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The ``random`` family: a solvable procedural map per generator
    (:func:`flock_envs.procedural.random_layout`)."""
    from .procedural import random_layout

    return random_layout(n_agents, config, rng)


for _fixed in (tunnel, open_field, moving, channel):
    _fixed.fixed_layout = True  # their layout ignores the generator: resolve_layouts builds it once

#: A scenario builder: ``(n_agents, config, rng) -> Scenario``.
ScenarioBuilder = Callable[[int, SimConfig, np.random.Generator], Scenario]
#: What every face accepts as ``scenario=``: a registered name, a Scenario, or a builder.
ScenarioSpec = Union[str, Scenario, ScenarioBuilder]

#: Registered scenario builders: ``name -> f(n_agents, config, rng) -> Scenario``. (Older
#: two-argument builders ``f(n_agents, config)`` placed here still work.)
SCENARIOS: dict[str, Callable[..., Scenario]] = {"tunnel": tunnel, "open": open_field, "random": random_family,
                                                 "moving": moving, "channel": channel}

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def register_scenario(name: str, builder: Callable[..., Scenario], *, overwrite: bool = False) -> None:
    """Register ``builder(n_agents, config, rng) -> Scenario`` under ``name``.

    The name then works in every face (``evaluate(scenario=name)``, ``gym.make(...,
    scenario=name)``, ``parallel_env(scenario=name)``). Worker processes see the
    registration only if they import the module that makes it: pass the builder itself
    (a module-level function) to reach them for sure.

    Raises:
        ValueError: a bad name, or a name already taken (unless ``overwrite``).
        TypeError: ``builder`` is not callable.
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"scenario name must match {_NAME.pattern}, got {name!r}")
    if not callable(builder) or isinstance(builder, Scenario):
        raise TypeError(f"builder for scenario {name!r} must be callable (n_agents, config, rng), got {builder!r}")
    if name in SCENARIOS and not overwrite and SCENARIOS[name] is not builder:
        raise ValueError(f"scenario {name!r} is already registered; pass overwrite=True to replace it")
    SCENARIOS[name] = builder


#: Stream key that keeps a layout's generator independent of the spawn generator of the same seed.
_LAYOUT_STREAM = 0x1A7_0075


def layout_rng(seed: int) -> np.random.Generator:
    """The generator a builder gets for layout seed ``seed`` (independent of ``default_rng(seed)``,
    which draws the start positions of that episode)."""
    return np.random.default_rng([_LAYOUT_STREAM, check_int("layout seed", seed, 0)])


def _takes_rng(builder: Callable[..., Any]) -> bool:
    try:
        inspect.signature(builder).bind(0, None, None)
        return True
    except TypeError:
        return False
    except ValueError:  # no signature (builtins): assume the documented one
        return True


def _builder_of(spec: Any) -> Callable[..., Scenario]:
    if isinstance(spec, str):
        if spec not in SCENARIOS:
            raise ValueError(f"unknown scenario {spec!r}; available: {sorted(SCENARIOS)}")
        return SCENARIOS[spec]
    if callable(spec):
        return spec
    raise TypeError(f"scenario must be a name ({sorted(SCENARIOS)}), a Scenario or a builder "
                    f"(n_agents, config, rng) -> Scenario, got {type(spec).__name__}: {spec!r}")


def _check_n_agents(n_agents: Any) -> None:
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)):
        raise TypeError(f"n_agents must be an int, got {n_agents!r}")
    if not 1 <= n_agents <= MAX_AGENTS:
        raise ValueError(f"n_agents must be in 1..{MAX_AGENTS} (flock_envs.params.MAX_AGENTS), got {n_agents}")


def resolve_scenario(spec: ScenarioSpec, n_agents: int, config: SimConfig,
                     rng: np.random.Generator | None = None) -> Scenario:
    """One layout of a scenario spec.

    Args:
        spec: a registered name, a :class:`Scenario` (returned as is) or a builder
            ``(n_agents, config, rng) -> Scenario``.
        n_agents: robots per episode (>= 1).
        config: the simulation constants.
        rng: the builder's generator; default ``layout_rng(0)`` (layout seed 0).

    Raises:
        ValueError: unknown name, bad ``n_agents``.
        TypeError: a spec of the wrong type, or a builder that returns no Scenario.
    """
    _check_n_agents(n_agents)
    if isinstance(spec, Scenario):
        return spec
    builder = _builder_of(spec)
    if rng is None:
        rng = layout_rng(0)
    out = builder(int(n_agents), config, rng) if _takes_rng(builder) else builder(int(n_agents), config)
    if not isinstance(out, Scenario):
        raise TypeError(f"scenario builder {scenario_label(spec)!r} returned {type(out).__name__}, not a Scenario")
    return out


#: Layouts seen recently, by fingerprint: equal layouts share one object (and its edge grid).
_CANONICAL: "OrderedDict[str, Scenario]" = OrderedDict()
_CANONICAL_SIZE = 64


def canonical(scenario: Scenario) -> Scenario:
    """The first-seen object with ``scenario``'s geometry (so its edge grid is built once)."""
    key = scenario.fingerprint()
    hit = _CANONICAL.get(key)
    if hit is not None:
        _CANONICAL.move_to_end(key)
        return hit
    _CANONICAL[key] = scenario
    if len(_CANONICAL) > _CANONICAL_SIZE:
        _CANONICAL.popitem(last=False)
    return scenario


def resolve_layouts(spec: ScenarioSpec, n_agents: int, config: SimConfig,
                    seeds: Sequence[int]) -> tuple[Scenario, ...]:
    """The layout of each episode: episode ``k`` flies ``builder(n_agents, config, layout_rng(seeds[k]))``.

    A :class:`Scenario` spec is every episode's layout. Equal layouts (a fixed builder such
    as ``tunnel``) come back as one shared object; a builder marked ``fixed_layout = True``
    (the built-in fixed maps) or one without a generator argument is called once, not per seed.
    """
    _check_n_agents(n_agents)
    if isinstance(spec, Scenario):
        return (spec,) * len(seeds)
    builder = _builder_of(spec)
    n_agents = int(n_agents)
    seeds = list(seeds)
    # a fixed map (it ignores its generator): built once, whatever the number of seeds
    fixed = getattr(builder, "fixed_layout", False) or not _takes_rng(builder)
    out = []
    for s in seeds[:1] if fixed else seeds:
        key = (spec if isinstance(spec, str) else None, builder, n_agents, config, s)
        try:
            hit = _BY_SEED.get(key)
        except TypeError:  # an unhashable builder: no memo
            key, hit = None, None
        if hit is None:
            hit = canonical(resolve_scenario(spec, n_agents, config, layout_rng(s)))
            if key is not None:
                _BY_SEED[key] = hit
                if len(_BY_SEED) > _BY_SEED_SIZE:
                    _BY_SEED.popitem(last=False)
        else:
            _BY_SEED.move_to_end(key)
            hit = canonical(hit)  # the one object of its geometry, even after the cache evicted it
        out.append(hit)
    return tuple(out) * len(seeds) if fixed else tuple(out)


#: Layouts by (name, builder, n_agents, config, layout seed): a builder is a pure function
#: of its generator, so a seed flown again (held-out seeds, final selections) is not redrawn.
_BY_SEED: "OrderedDict[tuple, Scenario]" = OrderedDict()
_BY_SEED_SIZE = 512


def scenario_label(spec: ScenarioSpec) -> str:
    """A short file-name-safe label of a spec: the name, the Scenario's name, or the builder's name."""
    if isinstance(spec, str):
        raw = spec
    elif isinstance(spec, Scenario):
        raw = spec.name
    else:
        raw = next((n for n, b in SCENARIOS.items() if b is spec), None) \
            or getattr(spec, "__name__", None) or type(spec).__name__
    label = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(raw)).strip("_.")
    return label or "scenario"


def make_scenario(name: ScenarioSpec, n_agents: int, config: SimConfig) -> Scenario:
    """Build a scenario (layout seed 0 for a family); unknown names and bad sizes raise ``ValueError``."""
    return resolve_scenario(name, n_agents, config)


@dataclass(frozen=True)
class LayoutBatch:
    """The obstacle data of a batch whose members may fly different layouts, for the kernels.

    The ``L`` distinct layouts' edges, polygons and edge grids are concatenated; member
    ``b`` flies layout ``member[b]`` and its kernels read only that layout's slices, so a
    member's result never depends on the rest of the batch. With one layout (``L = 1``)
    the arrays are that scenario's own.
    """

    layouts: tuple[Scenario, ...]  # (L,) the distinct layouts, by first appearance
    member: np.ndarray  # (B,) int64: layout of each batch member
    seg_a: np.ndarray  # (S, 2) float64: every layout's edges, layout after layout
    seg_b: np.ndarray  # (S, 2) float64
    normal: np.ndarray  # (S, 2) float64: unit outward normals
    seg_poly: np.ndarray  # (S,) int64: global polygon index of each edge
    poly_start: np.ndarray  # (P + 1,) int64: edges of global polygon p are poly_start[p]:poly_start[p + 1]
    bbox: np.ndarray  # (P, 4) float64: xmin, ymin, xmax, ymax of each polygon
    layout_poly: np.ndarray  # (L + 1,) int64: polygons of layout l are layout_poly[l]:layout_poly[l + 1]
    layout_seg: np.ndarray  # (L + 1,) int64: edges of layout l are layout_seg[l]:layout_seg[l + 1]
    target: np.ndarray  # (L, 2) float64
    target_radius: np.ndarray  # (L,) float64
    grid_origin: np.ndarray  # (L, 2) float64: each layout's EdgeGrid ...
    grid_cell: np.ndarray  # (L,) float64
    grid_nx: np.ndarray  # (L,) int64
    grid_ny: np.ndarray  # (L,) int64
    grid_first: np.ndarray  # (L,) int64: offset of layout l's cell 0 in grid_start
    grid_start: np.ndarray  # (sum_l (C_l + 1),) int64: into grid_edges
    grid_edges: np.ndarray  # (K,) int64: global edge indices
    reach: float
    mv_a: np.ndarray  # (E, 2) float64: edges of every moving obstacle, in its own frame
    mv_b: np.ndarray  # (E, 2) float64
    mv_normal: np.ndarray  # (E, 2) float64
    mv_start: np.ndarray  # (M + 1,) int64: edges of moving obstacle m are mv_start[m]:mv_start[m + 1]
    mv_bbox: np.ndarray  # (M, 4) float64: its bounding box in its own frame
    mv_kind: np.ndarray  # (M,) int64: index into geometry.MOTIONS
    mv_par: np.ndarray  # (M, 6) float64: motion parameters (MovingObstacle.params)
    layout_mv: np.ndarray  # (L + 1,) int64: moving obstacles of layout l are layout_mv[l]:layout_mv[l + 1]
    flow_par: np.ndarray  # (F, 6) float64: every layout's flow channels (FlowChannel.params)
    layout_flow: np.ndarray  # (L + 1,) int64: flow channels of layout l are layout_flow[l]:layout_flow[l + 1]

    @classmethod
    def of(cls, layouts: "Scenario | Sequence[Scenario]", batch_size: int | None = None,
           reach: float = 4.0) -> "LayoutBatch":
        """From one scenario for every member (``batch_size`` of them) or one per member."""
        if isinstance(layouts, Scenario):
            per_member = (layouts,) * (1 if batch_size is None else batch_size)
        else:
            per_member = tuple(layouts)
        index: dict[int, int] = {}
        distinct: list[Scenario] = []
        member = np.empty(len(per_member), dtype=np.int64)
        for b, sc in enumerate(per_member):
            if id(sc) not in index:
                index[id(sc)] = len(distinct)
                distinct.append(sc)
            member[b] = index[id(sc)]
        seg_off, poly_off, grids = 0, 0, []
        a, bb, nrm, spoly, pstart, bbox, lpoly, lseg = [], [], [], [], [np.zeros(1, np.int64)], [], [0], [0]
        g_first, g_start, g_edges, k_off, c_off = [], [], [], 0, 0
        for sc in distinct:
            seg = sc.segments
            a.append(seg.a)
            bb.append(seg.b)
            nrm.append(seg.normal)
            spoly.append(seg.poly + poly_off)
            pstart.append(seg.start[1:] + seg_off)
            bbox.append(seg.bbox.reshape(-1, 4))
            grid = sc.edge_grid(reach)
            grids.append(grid)
            g_first.append(c_off)
            g_start.append(grid.start + k_off)
            g_edges.append(grid.edges + seg_off)
            c_off += len(grid.start)
            k_off += len(grid.edges)
            seg_off += len(seg.a)
            poly_off += seg.n_polygons
            lpoly.append(poly_off)
            lseg.append(seg_off)
        cat = np.concatenate
        movers = [m for sc in distinct for m in sc.moving]
        mseg = segments_of([m.shape for m in movers])
        layout_mv = np.cumsum([0] + [len(sc.moving) for sc in distinct]).astype(np.int64)
        return cls(layouts=tuple(distinct), member=member,
                   mv_a=np.ascontiguousarray(mseg.a.reshape(-1, 2)), mv_b=np.ascontiguousarray(mseg.b.reshape(-1, 2)),
                   mv_normal=np.ascontiguousarray(mseg.normal.reshape(-1, 2)), mv_start=mseg.start.astype(np.int64),
                   mv_bbox=np.ascontiguousarray(mseg.bbox.reshape(-1, 4)),
                   mv_kind=np.array([m.motion_index for m in movers], dtype=np.int64),
                   mv_par=np.array([m.params for m in movers], dtype=np.float64).reshape(-1, 6),
                   layout_mv=layout_mv,
                   flow_par=np.array([f.params for sc in distinct for f in sc.flows], dtype=np.float64).reshape(-1, 6),
                   layout_flow=np.cumsum([0] + [len(sc.flows) for sc in distinct]).astype(np.int64),
                   seg_a=np.ascontiguousarray(cat(a).reshape(-1, 2)),
                   seg_b=np.ascontiguousarray(cat(bb).reshape(-1, 2)),
                   normal=np.ascontiguousarray(cat(nrm).reshape(-1, 2)), seg_poly=cat(spoly).astype(np.int64),
                   poly_start=cat(pstart).astype(np.int64), bbox=np.ascontiguousarray(cat(bbox)),
                   layout_poly=np.array(lpoly, dtype=np.int64), layout_seg=np.array(lseg, dtype=np.int64),
                   target=np.array([sc.target for sc in distinct], dtype=np.float64).reshape(-1, 2),
                   target_radius=np.array([sc.target_radius for sc in distinct], dtype=np.float64),
                   grid_origin=np.array([g.origin for g in grids], dtype=np.float64).reshape(-1, 2),
                   grid_cell=np.array([g.cell for g in grids], dtype=np.float64),
                   grid_nx=np.array([g.nx for g in grids], dtype=np.int64),
                   grid_ny=np.array([g.ny for g in grids], dtype=np.int64),
                   grid_first=np.array(g_first, dtype=np.int64), grid_start=cat(g_start).astype(np.int64),
                   grid_edges=cat(g_edges).astype(np.int64), reach=float(reach))


class LayoutArrays(NamedTuple):
    """The arrays of a :class:`LayoutBatch` as one argument of the compiled kernels.

    A numba-compatible named tuple: the kernels read each array by name. The fields and
    their shapes are the :class:`LayoutBatch` attributes of the same names.
    """

    member: np.ndarray  # (B,) int64: layout of each batch member
    seg_a: np.ndarray  # (S, 2) float64: the static edges
    seg_b: np.ndarray  # (S, 2) float64
    normal: np.ndarray  # (S, 2) float64: unit outward normals
    seg_poly: np.ndarray  # (S,) int64: global polygon of each edge
    poly_start: np.ndarray  # (P + 1,) int64: edges of each polygon
    bbox: np.ndarray  # (P, 4) float64: bounding box of each polygon
    layout_poly: np.ndarray  # (L + 1,) int64: polygons of each layout
    layout_seg: np.ndarray  # (L + 1,) int64: edges of each layout
    target: np.ndarray  # (L, 2) float64
    target_radius: np.ndarray  # (L,) float64
    grid_origin: np.ndarray  # (L, 2) float64: each layout's edge grid ...
    grid_cell: np.ndarray  # (L,) float64
    grid_nx: np.ndarray  # (L,) int64
    grid_ny: np.ndarray  # (L,) int64
    grid_first: np.ndarray  # (L,) int64
    grid_start: np.ndarray  # (sum_l (C_l + 1),) int64
    grid_edges: np.ndarray  # (K,) int64
    mv_a: np.ndarray  # (E, 2) float64: moving-obstacle edges, in their own frames
    mv_b: np.ndarray  # (E, 2) float64
    mv_normal: np.ndarray  # (E, 2) float64
    mv_start: np.ndarray  # (M + 1,) int64: edges of each moving obstacle
    mv_bbox: np.ndarray  # (M, 4) float64
    mv_kind: np.ndarray  # (M,) int64: index into geometry.MOTIONS
    mv_par: np.ndarray  # (M, 6) float64: motion parameters
    layout_mv: np.ndarray  # (L + 1,) int64: moving obstacles of each layout
    flow_par: np.ndarray  # (F, 6) float64: flow channels (FlowChannel.params)
    layout_flow: np.ndarray  # (L + 1,) int64: flow channels of each layout

    @classmethod
    def of(cls, layouts: LayoutBatch) -> "LayoutArrays":
        """The arrays of ``layouts``, by field name."""
        return cls(*(getattr(layouts, name) for name in cls._fields))
