"""Polygons and segments: nearest points, distances and inside tests.

Obstacles are simple polygons; a robot's distance to an obstacle is its distance to
the nearest point of the polygon's boundary (its edges). The scalar functions are
numba-compiled so the simulation kernels can call them; the batched numpy
functions are the readable reference used by spawning, tests and the numpy
reference of the sensing layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np


@dataclass(frozen=True)
class Segments:
    """All obstacle edges of a scenario, flattened for the kernels."""

    a: np.ndarray  # (S, 2) float64 first end point
    b: np.ndarray  # (S, 2) float64 second end point
    poly: np.ndarray  # (S,) int64 index of the polygon the edge belongs to
    n_polygons: int
    start: np.ndarray  # (P+1,) int64: edges of polygon p are start[p]:start[p+1]
    bbox: np.ndarray  # (P, 4) float64: xmin, ymin, xmax, ymax of each polygon
    normal: np.ndarray  # (S, 2) float64: unit outward normal (counter-clockwise polygons)


def as_polygon(vertices) -> np.ndarray:
    """Validate a polygon given as ``(V, 2)`` vertices (V >= 3, finite)."""
    poly = np.asarray(vertices, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise ValueError(f"a polygon needs shape (V>=3, 2), got {poly.shape}")
    if not np.isfinite(poly).all():
        raise ValueError("polygon vertices must be finite")
    return poly


def segments_of(polygons: list[np.ndarray]) -> Segments:
    """Flatten polygons into edge arrays (edge k joins vertex k and k+1 mod V)."""
    a, b, idx = [], [], []
    for p, poly in enumerate(polygons):
        a.append(poly)
        b.append(np.concatenate((poly[1:], poly[:1])))  # np.roll(poly, -1, axis=0), faster on small arrays
        idx.append(np.full(len(poly), p, dtype=np.int64))
    if not polygons:
        empty = np.zeros((0, 2))
        return Segments(empty, empty.copy(), np.zeros(0, dtype=np.int64), 0,
                        np.zeros(1, dtype=np.int64), np.zeros((0, 4)), empty.copy())
    a_, b_ = np.concatenate(a), np.concatenate(b)
    edge = b_ - a_
    length = np.linalg.norm(edge, axis=1, keepdims=True)
    normal = np.where(length > 0, np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.where(length > 0, length, 1), 0.0)
    start = np.cumsum([0] + [len(p) for p in polygons]).astype(np.int64)
    bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in polygons])
    return Segments(a_, b_, np.concatenate(idx), len(polygons), start, bbox, normal)


@dataclass(frozen=True)
class EdgeGrid:
    """A square grid over the arena listing, per cell, the edges within ``reach`` of it.

    A robot looks up its cell and tests only those edges instead of every polygon.
    The lists are a superset (cell centre within reach + half the cell diagonal) of
    the edges closer than ``reach`` to any point of the cell, ascending (so grouped by
    polygon, in polygon order); outside the grid no edge is within reach.
    """

    origin: np.ndarray  # (2,) float64: lower-left corner of cell (0, 0)
    cell: float  # side of a cell (m)
    nx: int  # cells along x
    ny: int  # cells along y; cell (ix, iy) has index ix * ny + iy
    start: np.ndarray  # (nx * ny + 1,) int64: the edges of cell c are edges[start[c]:start[c + 1]]
    edges: np.ndarray  # (K,) int64: edge indices into Segments
    reach: float  # (m)

    @classmethod
    def build(cls, seg: Segments, reach: float, max_cells: int = 4_000_000) -> "EdgeGrid":
        """Index ``seg`` for queries of radius ``reach`` (cells of side reach / 2)."""
        if len(seg.a) == 0:
            return cls(np.zeros(2), 1.0, 1, 1, np.zeros(2, dtype=np.int64), np.zeros(0, dtype=np.int64), reach)
        lo = np.minimum(seg.a, seg.b).min(axis=0)
        hi = np.maximum(seg.a, seg.b).max(axis=0)
        cell = reach / 2.0 if reach > 0.0 else 1.0
        extent = hi - lo + 2.0 * (reach + cell)
        while np.prod(np.ceil(extent / cell)) > max_cells:
            cell *= 2.0
            extent = hi - lo + 2.0 * (reach + cell)
        origin = lo - (reach + cell)
        nx, ny = (int(v) for v in np.ceil(extent / cell))
        # generous margin: rounding of the kernels' distances can never drop an edge
        within = reach + cell * math.sqrt(0.5) + 1e-9 + 1e-12 * reach
        origin = origin.astype(np.float64)
        start, edges = _edge_lists(origin, float(cell), nx, ny, np.ascontiguousarray(seg.a, np.float64),
                                   np.ascontiguousarray(seg.b, np.float64), float(within))
        return cls(origin, float(cell), nx, ny, start, edges, float(reach))


@nb.njit(cache=True, nogil=True)
def _edge_lists(origin, cell, nx, ny, seg_a, seg_b, within):
    """The edges closer than ``within`` to each cell centre of a grid: ``(start, edges)``.

    Cell ``c = ix * ny + iy`` has centre ``origin + (ix + 0.5, iy + 0.5) * cell`` and lists
    ``edges[start[c]:start[c + 1]]``, ascending. The distance is computed as
    :func:`nearest_on_segments` does (same operations, so the same lists bit for bit);
    only the cells within ``within`` (plus 1e-6 m) of an edge's bounding box are measured.
    """
    S = seg_a.shape[0]
    C = nx * ny
    counts = np.zeros(C + 1, dtype=np.int64)
    out = np.empty(0, dtype=np.int64)
    fill = np.empty(0, dtype=np.int64)
    for sweep in range(2):  # count, then fill: edges in ascending order within every cell
        if sweep == 1:
            for c in range(C):
                counts[c + 1] += counts[c]
            out = np.empty(counts[C], dtype=np.int64)
            fill = counts[:C].copy()
        for s in range(S):
            ax, ay, bx, by = seg_a[s, 0], seg_a[s, 1], seg_b[s, 0], seg_b[s, 1]
            pad = within + 1e-6
            i0 = max(0, int(math.floor((min(ax, bx) - pad - origin[0]) / cell - 0.5)))
            i1 = min(nx - 1, int(math.ceil((max(ax, bx) + pad - origin[0]) / cell - 0.5)))
            j0 = max(0, int(math.floor((min(ay, by) - pad - origin[1]) / cell - 0.5)))
            j1 = min(ny - 1, int(math.ceil((max(ay, by) + pad - origin[1]) / cell - 0.5)))
            for ix in range(i0, i1 + 1):
                px = origin[0] + (ix + 0.5) * cell
                for iy in range(j0, j1 + 1):
                    py = origin[1] + (iy + 0.5) * cell
                    qx, qy = seg_nearest(px, py, ax, ay, bx, by)
                    dx = qx - px
                    dy = qy - py
                    if math.sqrt(dx * dx + dy * dy) < within:
                        c = ix * ny + iy
                        if sweep == 0:
                            counts[c + 1] += 1
                        else:
                            out[fill[c]] = s
                            fill[c] += 1
    return counts, out


# --- batched numpy reference --------------------------------------------------------

def nearest_on_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Nearest point on each segment for each point: ``(M, 2), (S, 2), (S, 2) -> (M, S, 2)``."""
    ab = b - a  # (S, 2)
    ap = points[:, None, :] - a[None, :, :]  # (M, S, 2)
    denom = np.einsum("sk,sk->s", ab, ab)
    safe = np.where(denom > 0.0, denom, 1.0)
    t = np.clip(np.einsum("msk,sk->ms", ap, ab) / safe, 0.0, 1.0)
    t = np.where(denom > 0.0, t, 0.0)
    return a[None, :, :] + t[..., None] * ab[None, :, :]


def nearest_on_polygon(points: np.ndarray, polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest boundary point of one polygon and its distance: ``(M, 2) -> (M, 2), (M,)``."""
    near = nearest_on_segments(points, polygon, np.roll(polygon, -1, axis=0))
    d = np.linalg.norm(near - points[:, None, :], axis=-1)
    k = np.argmin(d, axis=1)
    rows = np.arange(len(points))
    return near[rows, k], d[rows, k]


def inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd (ray casting) inside test: ``(M, 2) -> (M,) bool``. Boundary points may go either way."""
    x, y = points[:, 0:1], points[:, 1:2]
    ax, ay = polygon[:, 0], polygon[:, 1]
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    crosses = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xcross = ax + (y - ay) * (bx - ax) / (by - ay)
    return (crosses & (x < xcross)).sum(axis=1) % 2 == 1


# --- scalar numba versions used inside the kernels -----------------------------------

@nb.njit(cache=True, inline="always")
def seg_nearest(px, py, ax, ay, bx, by):
    """Nearest point of segment ab to p (scalar)."""
    abx = bx - ax
    aby = by - ay
    denom = abx * abx + aby * aby
    t = 0.0
    if denom > 0.0:
        t = ((px - ax) * abx + (py - ay) * aby) / denom
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
    return ax + t * abx, ay + t * aby


@nb.njit(cache=True, inline="always")
def ray_crosses(px, py, ax, ay, bx, by):
    """Does the ray from p towards +x cross segment ab (even-odd rule)?"""
    if (ay > py) != (by > py):
        xcross = ax + (py - ay) * (bx - ax) / (by - ay)
        return px < xcross
    return False


@nb.njit(cache=True, inline="always")
def _circle_entry(px, py, dx, dy, ex, ey, r):
    """Earliest t in [0, 1] with |p + t d - e| <= r, else 2.0 (scalar)."""
    fx = px - ex
    fy = py - ey
    c = fx * fx + fy * fy - r * r
    if c <= 0.0:
        return 0.0
    a = dx * dx + dy * dy
    if a <= 0.0:
        return 2.0
    b = fx * dx + fy * dy  # half of the linear coefficient
    disc = b * b - a * c
    if disc < 0.0 or b >= 0.0:  # no contact, or moving away (c > 0: starts outside)
        return 2.0
    t = (-b - math.sqrt(disc)) / a
    return t if t <= 1.0 else 2.0


@nb.njit(cache=True)
def path_contact(px, py, qx, qy, ax, ay, bx, by, r):
    """First contact of a robot moving from p to q with the disc-swept edge ab (scalar).

    The robot (a point) touches the edge when it comes within ``r`` of it, i.e. enters
    the capsule of radius ``r`` around the segment ab. Returns the earliest fraction
    ``t`` in [0, 1] of the step at which it does (0 if it starts inside), or 2.0 if the
    whole step stays farther than ``r``. With ``r = 0`` this is the crossing of the edge.
    """
    dx = qx - px
    dy = qy - py
    t = min(_circle_entry(px, py, dx, dy, ax, ay, r), _circle_entry(px, py, dx, dy, bx, by, r))
    ux = bx - ax
    uy = by - ay
    L2 = ux * ux + uy * uy
    if L2 <= 0.0:
        return t
    L = math.sqrt(L2)
    nx = uy / L  # unit normal (either side)
    ny = -ux / L
    s0 = (px - ax) * nx + (py - ay) * ny  # signed distance from the edge's line at t = 0
    sd = dx * nx + dy * ny  # its change over the step
    if abs(s0) <= r:
        ts = 0.0
    elif sd != 0.0:
        ts = ((r if s0 > 0.0 else -r) - s0) / sd
        if ts < 0.0 or ts > 1.0:
            return t
    else:
        return t
    if ts < t:  # the slab is entered at ts: it counts where the foot lies on the edge
        w = ((px + ts * dx - ax) * ux + (py + ts * dy - ay) * uy) / L2
        if 0.0 <= w <= 1.0:
            t = ts
    return t


def segment_distance(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between segments pq and ab, ``(M, 2) x 2, (S, 2) x 2 -> (M, S)`` (0 where they cross)."""
    def point_seg(x, a_, b_):  # (M, 2) against (S, 2) segments -> (M, S)
        return np.linalg.norm(nearest_on_segments(x, a_, b_) - x[:, None, :], axis=-1)

    d = np.minimum(np.minimum(point_seg(p, a, b), point_seg(q, a, b)),
                   np.minimum(point_seg(a, p, q).T, point_seg(b, p, q).T))

    def cross(o, u, v):  # z of (u - o) x (v - o), broadcast
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

    P, Q, A, B = p[:, None], q[:, None], a[None], b[None]
    crosses = (cross(A, B, P) * cross(A, B, Q) < 0) & (cross(P, Q, A) * cross(P, Q, B) < 0)
    return np.where(crosses, 0.0, d)


def path_contact_reference(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray, r: float,
                           samples: int = 20001) -> np.ndarray:
    """Numpy twin of :func:`path_contact`: ``(M, 2) x 2, (S, 2) x 2 -> (M,)``.

    A path ``p -> q`` touches when its segment-segment distance to one of the edges is
    at most ``r`` (:func:`segment_distance`); the fraction of the first contact is then
    found by dense sampling (the first sample within ``r`` plus one sample spacing), so
    it matches :func:`path_contact` to within ``1 / (samples - 1)``. 2.0 where no contact.
    """
    t = np.linspace(0.0, 1.0, samples)
    out = np.full(len(p), 2.0)
    touch = (segment_distance(p, q, a, b) <= r).any(axis=1)
    for m in np.flatnonzero(touch):
        pts = p[m] + t[:, None] * (q[m] - p[m])  # (T, 2)
        d = np.linalg.norm(nearest_on_segments(pts, a, b) - pts[:, None, :], axis=-1).min(axis=1)
        tol = np.linalg.norm(q[m] - p[m]) / (samples - 1)
        out[m] = t[np.flatnonzero(d <= r + tol)[0]]
    return out


# --- moving obstacles ----------------------------------------------------------------

#: Motions of a moving obstacle (its pose is a pure function of time, translation only).
MOTIONS = ("line", "circle")


@dataclass(frozen=True)
class MovingObstacle:
    """A polygon translated along a path; its pose is a pure function of time.

    ``shape`` holds the vertices relative to the obstacle's reference point; at time t the
    obstacle is ``shape + offset(t)``:

    * ``motion="line"``: back and forth between ``a`` and ``b`` at constant ``speed``
      (m/s); ``phase`` in [0, 1) is the fraction of the period (there and back) at t = 0
      (0: at ``a``, 0.5: at ``b``);
    * ``motion="circle"``: around ``centre`` at ``radius``, counter-clockwise at ``speed``
      (m/s, negative: clockwise), starting at angle ``2 pi phase``.

    Build with :meth:`line` or :meth:`circle`; robots it touches die.
    """

    shape: np.ndarray  # (V, 2) float64: counter-clockwise vertices around the reference point
    motion: str  # one of MOTIONS
    params: np.ndarray  # (6,) float64: line (ax, ay, bx, by, speed, phase); circle (cx, cy, radius, speed, phase, 0)
    kind: str = "moving"

    @classmethod
    def line(cls, shape: np.ndarray, a, b, speed: float, phase: float = 0.0, kind: str = "moving") -> "MovingObstacle":
        a, b = np.asarray(a, float), np.asarray(b, float)
        if a.shape != (2,) or b.shape != (2,) or not (np.isfinite(a).all() and np.isfinite(b).all()):
            raise ValueError(f"moving obstacle: a and b must be finite (x, y) pairs, got {a!r}, {b!r}")
        if not (math.isfinite(speed) and speed > 0.0) or not (math.isfinite(phase) and 0.0 <= phase < 1.0):
            raise ValueError(f"moving obstacle: speed must be > 0 and phase in [0, 1), got {speed!r}, {phase!r}")
        if np.array_equal(a, b):
            raise ValueError(f"moving obstacle: a line motion needs a != b, got {a.tolist()} twice")
        return cls(np.asarray(shape, float), "line", np.array([a[0], a[1], b[0], b[1], speed, phase]), kind)

    @classmethod
    def circle(cls, shape: np.ndarray, centre, radius: float, speed: float, phase: float = 0.0,
               kind: str = "moving") -> "MovingObstacle":
        c = np.asarray(centre, float)
        if c.shape != (2,) or not np.isfinite(c).all():
            raise ValueError(f"moving obstacle: centre must be a finite (x, y) pair, got {centre!r}")
        if not (math.isfinite(radius) and radius > 0.0) or not (math.isfinite(speed) and speed != 0.0) \
                or not (math.isfinite(phase) and 0.0 <= phase < 1.0):
            raise ValueError(f"moving obstacle: radius > 0, speed != 0 and phase in [0, 1) needed, got "
                             f"{radius!r}, {speed!r}, {phase!r}")
        return cls(np.asarray(shape, float), "circle", np.array([c[0], c[1], radius, speed, phase, 0.0]), kind)

    @property
    def motion_index(self) -> int:
        return MOTIONS.index(self.motion)

    def offset(self, t: float) -> np.ndarray:
        """``(2,)`` translation at time ``t`` (s): what the kernels compute."""
        return np.array(motion_offset(self.motion_index, self.params, float(t)))

    def polygon_at(self, t: float) -> np.ndarray:
        """``(V, 2)`` world vertices at time ``t``."""
        return self.shape + self.offset(t)


@nb.njit(cache=True, inline="always")
def motion_offset(kind, par, t):
    """Translation of a moving obstacle at time t: ``kind`` 0 = line, 1 = circle (scalar)."""
    if kind == 0:
        dx = par[2] - par[0]
        dy = par[3] - par[1]
        length = math.sqrt(dx * dx + dy * dy)
        u = t * par[4] / (2.0 * length) + par[5]
        u = u - math.floor(u)
        w = 2.0 * u if u < 0.5 else 2.0 - 2.0 * u
        return par[0] + w * dx, par[1] + w * dy
    theta = 2.0 * math.pi * par[4] + t * par[3] / par[2]
    return par[0] + par[2] * math.cos(theta), par[1] + par[2] * math.sin(theta)
