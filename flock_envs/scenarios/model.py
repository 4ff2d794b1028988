"""The data model of a scenario: :class:`Scenario` (obstacles, start region, target),
:class:`FlowChannel`, the polygon and layout checks, and the layout seed's generator."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numba as nb
import numpy as np

from ..geometry import EdgeGrid, MovingObstacle, Segments, as_polygon, inside_polygon, segments_of
from ..params import SimConfig, check_int, route_key
from .grid import flood_fill, free_grid
from .route import RouteField, build_route_field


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
    _grids: dict = field(default_factory=dict, compare=False, repr=False)  # reach -> EdgeGrid; route fields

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

    def route_field(self, clearance: float, lookahead: float, margin: float = 0.0,
                    margin_cost: float = 0.0) -> "RouteField":
        """The way around the static obstacles to the target (:mod:`~flock_envs.scenarios.route`),
        keeping ``clearance`` (m), each cell's waypoint ``lookahead`` m ahead on it, preferring to
        stay ``margin`` m from the blocked cells at an extra cost ``margin_cost`` (built once)."""
        key = ("route",) + route_key(lookahead, clearance, margin, margin_cost)
        if key not in self._grids:
            self._grids[key] = build_route_field(self, clearance, lookahead, margin, margin_cost)
        return self._grids[key]

    def route_of(self, key: tuple[float, float, float, float]) -> "RouteField | None":
        """The route field of a :attr:`SimConfig.route_key` ``(lookahead, clearance, margin, margin_cost)``;
        None when it has no lookahead (f5 straight at the target)."""
        lookahead, clearance, margin, margin_cost = key
        return self.route_field(clearance, lookahead, margin, margin_cost) if lookahead > 0 else None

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


#: Stream key that keeps a layout's generator independent of the spawn generator of the same seed.
_LAYOUT_STREAM = 0x1A7_0075


def layout_rng(seed: int) -> np.random.Generator:
    """The generator a builder gets for layout seed ``seed`` (independent of ``default_rng(seed)``,
    which draws the start positions of that episode)."""
    return np.random.default_rng([_LAYOUT_STREAM, check_int("layout seed", seed, 0)])
