"""Sensing layer: the five rule vectors of eq. (1) and the context of every robot.

For robot i with neighbours j (active robots only, j != i), r_ij = |p_j - p_i|:

* repulsion          f1 = sum_{r_ij < R0}       (R0 - r_ij) (p_i - p_j) / r_ij
* alignment          f2 = mean_{R0 <= r_ij < R1} v_j / |v_j|      (0 if the zone is empty)
* attraction         f3 = sum_{R1 <= r_ij < R2} (R2 - r_ij) (p_j - p_i) / r_ij
* obstacle_avoidance f4 = sum_{obstacles k, r_ik < R3} (R3 - r_ik) (p_i - p_k) / r_ik,
  p_k the nearest boundary point of obstacle k
* target             f5 = (p_tar - p_i) / |p_tar - p_i|

The zones are disjoint rings (Couzin-style), so a neighbour contributes to exactly
one pattern-formation term. Degenerate geometry stays finite: coincident robots push
apart along +-x (by index order), a robot exactly on an edge is pushed along the
edge's outward normal, a neighbour without a heading contributes nothing to f2
but still counts in N_ali.

Context (the rule R1..R4 the robot applies): ``near_target`` if it is within
``r_near_target`` of the target centre; else ``confined`` if the unit directions
from the obstacle edges within R3 to the robot spread widely (their mean resultant
length is at most cos(confined_angle / 2): exactly "two walls at least
confined_angle apart" for two edges, e.g. in the tunnel or the C-pocket); else
``obstacle_side`` if any obstacle is within R3; else ``free_flight``.

With ``blocked_lookahead`` = L > 0 (the *line-of-sight* context model) ``obstacle_side``
means instead "an obstacle lies between me and the target": some obstacle edge crosses
the straight segment from the robot towards the target, up to L metres long (or to the
target if nearer). A robot then learns to steer around an obstacle before it is within
R3 of it, and one flying beside a wall with a clear line to the target uses
``free_flight``. The precedence is the same (near_target, confined, obstacle_side).

With ``route_lookahead`` = D > 0 (off by default: the paper's f5) the target term points
instead at the robot's waypoint D metres ahead on the shortest way around the static
obstacles (:mod:`flock_envs.scenarios.route`), where its cell has one, and the line of sight
of the context model follows that direction; ``near_target`` still tests the distance to the
target centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numba as nb
import numpy as np

from .geometry import motion_offset, nearest_on_segments, seg_nearest, segments_of
from .params import N_RULES, N_TERMS, RULES, TERMS, SimConfig
from .realism import RealParams, link_kept
from .scenarios import LayoutArrays, LayoutBatch, Scenario
from .state import SwarmState

#: The context codes: indices into ``params.RULES``.
FREE_FLIGHT, OBSTACLE_SIDE, CONFINED, NEAR_TARGET = (RULES.index(name) for name in
                                                     ("free_flight", "obstacle_side", "confined", "near_target"))
assert N_RULES == 4
#: The rule vectors: indices into ``params.TERMS`` (the third axis of ``Sensing.features``).
REPULSION, ALIGNMENT, ATTRACTION, OBSTACLE_AVOIDANCE, TARGET = (TERMS.index(name) for name in (
    "repulsion", "alignment", "attraction", "obstacle_avoidance", "target"))
assert N_TERMS == 5


class SenseParams(NamedTuple):
    """The constants of the sensing kernel, by name (a numba-compatible named tuple)."""

    r0: float  # R0, repulsion radius (m)
    r1: float  # R1, outer radius of the alignment ring (m)
    r2: float  # R2, outer radius of the attraction ring (m): the neighbour window
    r3: float  # R3, obstacle sensing radius (m)
    r_near_target: float  # near_target within this distance of the target centre (m)
    cos_half_confined: float  # cos(confined_angle / 2)
    min_speed: float  # a robot slower than this has no heading (m/s)
    lookahead: float  # L of the line-of-sight context model; 0 = off (m)
    route: float  # route_lookahead: > 0 = f5 along the layouts' route fields (m)

    @classmethod
    def of(cls, config: SimConfig) -> "SenseParams":
        """The sensing constants of ``config``."""
        c = config
        return cls(float(c.r_repulsion), float(c.r_alignment), float(c.r_attraction), float(c.r_obstacle),
                   float(c.r_near_target), float(c.confined_cos_half), float(c.heading_min_speed),
                   float(c.blocked_lookahead), float(c.route_lookahead))


class SortRows(NamedTuple):
    """The arrays of a :class:`SortedSwarm`, by name, as one argument of the kernels."""

    index: np.ndarray  # (B, N) int64
    count: np.ndarray  # (B,) int64
    x: np.ndarray  # (B, N) float64
    y: np.ndarray  # (B, N) float64
    hx: np.ndarray  # (B, N) float64
    hy: np.ndarray  # (B, N) float64
    lo: np.ndarray  # (B, N) int64
    hi: np.ndarray  # (B, N) int64


@dataclass
class SortedSwarm:
    """The active robots of each episode sorted by ``(x, index)``, kept from step to step.

    Robots move a fraction of a metre per step, so last step's order is nearly sorted
    and an insertion sort restores it in about one pass; the sensing layer (neighbour
    windows) and the collision check of the action layer both use it. The other rows
    are scratch space of the sensing kernel, kept only so that no step allocates.
    """

    index: np.ndarray  # (B, N) int64: robot indices; the first count[b] of row b are sorted
    count: np.ndarray  # (B,) int64: valid entries of each row; -1 = no order yet
    x: np.ndarray  # (B, N) float64: x of the robot index[b, m] (the sort key), ...
    y: np.ndarray  # (B, N) float64: ... its y (sensing only) ...
    hx: np.ndarray  # (B, N) float64: ... its unit heading (0 without one) ...
    hy: np.ndarray  # (B, N) float64
    lo: np.ndarray  # (B, N) int64: ... and its neighbour window: the robots with
    hi: np.ndarray  # (B, N) int64    |x_j - x_i| <= R2 are index[b, lo:hi]

    def rows(self) -> SortRows:
        """The eight arrays, named, for the kernels (the same arrays: updated in place)."""
        return SortRows(self.index, self.count, self.x, self.y, self.hx, self.hy, self.lo, self.hi)

    @classmethod
    def empty(cls, batch_size: int, n_agents: int) -> "SortedSwarm":
        shape = (batch_size, n_agents)
        return cls(np.zeros(shape, dtype=np.int64), np.full(batch_size, -1, dtype=np.int64),
                   np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape),
                   np.empty(shape, dtype=np.int64), np.empty(shape, dtype=np.int64))


@dataclass
class Sensing:
    """Output of the sensing layer for a batch."""

    features: np.ndarray  # (B, N, N_TERMS, 2) float64: the five rule vectors, in params.TERMS order
    context: np.ndarray  # (B, N) int64: index into params.RULES (0 for inactive robots)
    # (B, N) float64: a lower bound on the distance to the nearest obstacle edge, capped
    # at R3 (R3 for inactive robots). The action layer skips the contact test of robots
    # that cannot reach an edge within one step.
    clearance: np.ndarray

    @classmethod
    def empty(cls, batch_size: int, n_agents: int) -> "Sensing":
        B, N = batch_size, n_agents
        return cls(np.empty((B, N, N_TERMS, 2)), np.empty((B, N), dtype=np.int64), np.empty((B, N)))

    # Each rule's term as a named (B, N, 2) view, for inspection.
    @property
    def repulsion(self) -> np.ndarray:
        return self.features[:, :, REPULSION]

    @property
    def alignment(self) -> np.ndarray:
        return self.features[:, :, ALIGNMENT]

    @property
    def attraction(self) -> np.ndarray:
        return self.features[:, :, ATTRACTION]

    @property
    def obstacle_avoidance(self) -> np.ndarray:
        return self.features[:, :, OBSTACLE_AVOIDANCE]

    @property
    def target(self) -> np.ndarray:
        return self.features[:, :, TARGET]

    def terms(self) -> dict[str, np.ndarray]:
        """``{term name: (B, N, 2)}``, like VMAS' ``info()``."""
        return {name: self.features[:, :, k] for k, name in enumerate(TERMS)}




#: Rows of the scratch of :func:`_pair_terms`: each neighbour's five pair factors.
N_PAIR_ROWS = 5
#: Robots per task of the sensing kernel's second pass (each task allocates one scratch).
ROBOTS_PER_TASK = 64
#: Neighbours a task's scratch first holds (it grows for a larger window).
SCRATCH_NEIGHBOURS = 64


@nb.njit(cache=True, inline="always")
def _window_around(xs, px, r2):
    """The neighbour window ``lo:hi`` of a robot at x = ``px`` in the sorted x row ``xs``: the
    entries with ``|x - px| <= r2`` (around its own fix, when that is newer than the messages)."""
    return np.searchsorted(xs, px - r2, side="left"), np.searchsorted(xs, px + r2, side="right")


@nb.njit(cache=True, inline="always")
def _pair_factors(bx_, by_, id_, nn, i, px, py, r0, r1, r2, key, sample, R, links, work):
    """Each neighbour m's share of robot i's eq. (1) pair terms, into ``work[:, m]``.

    Rows: repulsion x and y (f1), attraction x and y (f3), and the 0/1 alignment factor
    (f2: the zone test). An elementwise loop (no sum), so it vectorises without any
    floating-point licence. (R - r)/r is written R/r - 1 with one reciprocal square root;
    coincident robots (rare) are pushed apart along x, by index order. With ``links``, a
    neighbour whose message does not arrive (:func:`~flock_envs.realism.link_kept`) counts
    in no zone.
    """
    r0sq = r0 * r0
    r1sq = r1 * r1
    r2sq = r2 * r2
    for m in range(nn):
        dx = bx_[m] - px
        dy = by_[m] - py
        rsq = dx * dx + dy * dy
        other = id_[m] != i
        if links:
            other = other & link_kept(key, sample, i, id_[m], rsq, R)
        w_rep = 1.0 if (rsq < r0sq) & other else 0.0
        w_att = 1.0 if (rsq >= r1sq) & (rsq < r2sq) & other else 0.0
        inv = 1.0 / math.sqrt(max(rsq, 1e-300))  # finite even for coincident robots
        s_rep = (r0 * inv - 1.0) * w_rep
        s_att = (r2 * inv - 1.0) * w_att
        kick = (r0 if i < id_[m] else -r0) if (rsq == 0.0) & other else 0.0
        work[0, m] = kick - s_rep * dx
        work[1, m] = -s_rep * dy
        work[2, m] = s_att * dx
        work[3, m] = s_att * dy
        work[4, m] = 1.0 if (rsq >= r0sq) & (rsq < r1sq) & other else 0.0


@nb.njit(cache=True, inline="always")
def _pair_terms(bx_, by_, hx_, hy_, id_, nn, i, px, py, r0, r1, r2, key, sample, R, work):
    """Repulsion, alignment (sum and count) and attraction of robot i at (px, py): eq. (1)'s f1-f3.

    The factors of every neighbour first (:func:`_pair_factors`, in ``work``, this task's
    scratch), then their sums in neighbour order: plain IEEE arithmetic in a fixed order, so
    a robot's terms are the same on every CPU (AVX-512, AVX2, SSE2), whatever the compiler
    vectorises, and depend on its episode only, never on the batch around it.
    """
    if R.links:  # two copies: without links the factor loop is straight-line code
        _pair_factors(bx_, by_, id_, nn, i, px, py, r0, r1, r2, key, sample, R, True, work)
    else:
        _pair_factors(bx_, by_, id_, nn, i, px, py, r0, r1, r2, key, sample, R, False, work)
    repx = 0.0
    repy = 0.0
    alx = 0.0
    aly = 0.0
    n_alif = 0.0
    atx = 0.0
    aty = 0.0
    for m in range(nn):
        repx += work[0, m]
        repy += work[1, m]
        atx += work[2, m]
        aty += work[3, m]
        alx += hx_[m] * work[4, m]
        aly += hy_[m] * work[4, m]
        n_alif += work[4, m]
    return repx, repy, alx, aly, int(n_alif), atx, aty


@nb.njit(cache=True, inline="always")
def _sort_by_x(b, pos, mask, index, count, xs):
    """Sort the robots of episode ``b`` with ``mask[j]`` into ``index[b, :m]`` by ``(x, j)``; return m.

    ``xs[b, :m]`` receives their x, in that order. Starts from the previous order (robots
    that left the mask dropped) and insertion-sorts it: about one pass when robots moved
    little. Sorts from scratch when there is no previous order or it is not a
    permutation of the robots in the mask. Either way the result is the unique
    ``(x, index)`` order, so it never depends on the history.
    """
    N = mask.shape[0]
    n = 0
    for j in range(N):
        if mask[j]:
            n += 1
    m = 0
    if count[b] >= 0:
        for k in range(min(count[b], N)):  # in place: m <= k
            j = index[b, k]
            if 0 <= j < N and mask[j]:
                index[b, m] = j
                xs[b, m] = pos[b, j, 0]
                m += 1
    if m == n:
        for k in range(1, m):
            j = index[b, k]
            x = xs[b, k]
            q = k - 1
            while q >= 0 and (xs[b, q] > x or (xs[b, q] == x and index[b, q] > j)):
                index[b, q + 1] = index[b, q]
                xs[b, q + 1] = xs[b, q]
                q -= 1
            index[b, q + 1] = j
            xs[b, q + 1] = x
        for k in range(1, m):  # strictly increasing keys: no robot twice (so none missing)
            if index[b, k - 1] == index[b, k]:
                m = -1
                break
    if m != n:
        keys = np.empty(N)
        for j in range(N):
            keys[j] = pos[b, j, 0] if mask[j] else np.inf
        order = np.argsort(keys, kind="mergesort")  # stable: ties by index; masked-out last
        for k in range(n):
            index[b, k] = order[k]
            xs[b, k] = keys[order[k]]
        m = n
    count[b] = m
    return m


@nb.njit(cache=True, error_model="numpy")
def _line_blocked(px, py, ex, ey, seg_a, seg_b, lo, hi):
    """Whether the segment ``(px, py) -> (ex, ey)`` crosses or touches any of the edges ``lo:hi``.

    Every edge is tested, with no early exit, so that the loop vectorises (the numpy error
    model lets it divide by zero). A parallel edge (``den == 0``) then divides to an infinity
    or a NaN, which no comparison below lets through: it never counts as a crossing, as
    before (a grazing edge is seen by the obstacle term anyway).
    """
    dx = ex - px
    dy = ey - py
    hit = False
    for s_ in range(lo, hi):
        ax = seg_a[s_, 0]
        ay = seg_a[s_, 1]
        fx = seg_b[s_, 0] - ax
        fy = seg_b[s_, 1] - ay
        den = dx * fy - dy * fx
        wx = ax - px
        wy = ay - py
        t = (wx * fy - wy * fx) / den  # along the line of sight
        u = (wx * dy - wy * dx) / den  # along the edge
        hit |= (t >= 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
    return hit


@nb.njit(cache=True, inline="always")
def classify_context(near_target, confined, obstacle_side):
    """The context rule of a robot from its three tests, in precedence order.

    Args:
        near_target: within ``r_near_target`` of the target centre.
        confined: the edges within R3 surround it (see the module docstring).
        obstacle_side: an obstacle within R3, or (line-of-sight model) across its line
            of sight; only consulted when the first two are false.

    Returns:
        The context code: ``NEAR_TARGET``, ``CONFINED``, ``OBSTACLE_SIDE`` or ``FREE_FLIGHT``.
    """
    if near_target:
        return NEAR_TARGET
    if confined:
        return CONFINED
    if obstacle_side:
        return OBSTACLE_SIDE
    return FREE_FLIGHT


@nb.njit(cache=True, inline="always")
def _sight_blocked(px, py, ex, ey, lay, t_sense, L):
    """Whether a static or moving obstacle edge of layout ``lay`` crosses ``(px, py) -> (ex, ey)``.

    Moving obstacles are tested in their own frames, where they are at ``t_sense``.
    """
    blocked = _line_blocked(px, py, ex, ey, L.seg_a, L.seg_b, L.layout_seg[lay], L.layout_seg[lay + 1])
    for mp in range(L.layout_mv[lay], L.layout_mv[lay + 1]):
        if not blocked:
            ox, oy = motion_offset(L.mv_kind[mp], L.mv_par[mp], t_sense)
            blocked = _line_blocked(px - ox, py - oy, ex - ox, ey - oy, L.mv_a, L.mv_b,
                                    L.mv_start[mp], L.mv_start[mp + 1])
    return blocked


@nb.njit(cache=True, inline="always")
def _near_segment(qx, qy, ax, ay, bx, by, radius):
    """Whether the point ``q`` lies within ``radius`` of the segment ``a -> b``."""
    nx, ny = seg_nearest(qx, qy, ax, ay, bx, by)
    return (qx - nx) ** 2 + (qy - ny) ** 2 < radius * radius


@nb.njit(cache=True, inline="always")
def _near_edge(ex, ey, dsq, nx_, ny_, r3sq, near):
    """Fold one obstacle edge into the confinement test and the clearance: ``near`` is
    ``(n_near, clear, sumx, sumy)``, the edges within R3, the distance to the nearest, and
    the sum of the unit vectors from them to the robot (eq. (1)'s contexts, the module
    docstring). ``(ex, ey)`` is the robot minus the edge's nearest point, ``dsq`` its square;
    on the edge, its outward normal ``(nx_, ny_)`` is the direction."""
    n_near, clear, sumx, sumy = near
    if dsq < r3sq:
        n_near += 1
        if dsq > 0.0:
            d = math.sqrt(dsq)
            clear = min(clear, d)
            sumx += ex / d
            sumy += ey / d
        else:
            clear = 0.0
            sumx += nx_
            sumy += ny_
    return n_near, clear, sumx, sumy


@nb.njit(cache=True, inline="always")
def _obstacle_push(ex, ey, dsq, nx_, ny_, r3):
    """Eq. (1)'s f4 from one obstacle: (R3 - d) along the unit vector from its nearest point
    to the robot (``(ex, ey)``, ``dsq`` = d^2 < R3^2), or R3 along ``(nx_, ny_)`` on it."""
    if dsq > 0.0:
        d = math.sqrt(dsq)
        g = (r3 - d) / d
        return g * ex, g * ey
    return r3 * nx_, r3 * ny_


@nb.njit(cache=True, inline="always")
def _polygon_edges(px, py, a, b_, normal, edges, q, q_end, by_poly, seg_poly, r3, near, push):
    """The edges ``q:q_end`` of one polygon (``edges[q]`` their rows in ``a, b_, normal``, or the
    rows themselves when ``edges`` is empty; with ``by_poly``, the run stops where the next
    polygon's edges begin): fold each into ``near`` (:func:`_near_edge`) and the nearest into
    f4 (``push``: ``(obx, oby, near_any)``). Returns ``(q, near, push)``, q where the run ended."""
    r3sq = r3 * r3
    poly = seg_poly[edges[q]] if by_poly else 0
    best = np.inf
    bqx = 0.0
    bqy = 0.0
    bs = 0
    while q < q_end and (not by_poly or seg_poly[edges[q]] == poly):
        s_ = edges[q] if by_poly else q
        q += 1
        qx, qy = seg_nearest(px, py, a[s_, 0], a[s_, 1], b_[s_, 0], b_[s_, 1])
        ex = px - qx
        ey = py - qy
        dsq = ex * ex + ey * ey
        near = _near_edge(ex, ey, dsq, normal[s_, 0], normal[s_, 1], r3sq, near)
        if dsq < best:
            best = dsq
            bqx = qx
            bqy = qy
            bs = s_
    obx, oby, near_any = push
    if best < r3sq:
        gx, gy = _obstacle_push(px - bqx, py - bqy, best, normal[bs, 0], normal[bs, 1], r3)
        obx += gx
        oby += gy
        near_any = True
    return q, near, (obx, oby, near_any)


@nb.njit(cache=True, inline="always")
def _obstacle_terms(b, px, py, lay, t_sense, L, R, S, r3):
    """Eq. (1)'s f4 of a robot at (px, py) and its obstacle statistics, from every obstacle
    of episode ``b``: the static polygons (the edges the member's grid lists for its cell,
    grouped by polygon), the moving ones where they are at ``t_sense`` (in each one's own
    frame, every edge), and the failed robots (points, when ``R.on``).

    Returns:
        ``(obx, oby, near_any, n_near, clear, sumx, sumy)``: f4, whether any obstacle is
        within R3, and the :func:`_near_edge` statistics.
    """
    near = (0, r3, 0.0, 0.0)
    push = (0.0, 0.0, False)
    no_rows = L.grid_edges[:0]
    fx = (px - L.grid_origin[lay, 0]) / L.grid_cell[lay]
    fy = (py - L.grid_origin[lay, 1]) / L.grid_cell[lay]
    if fx >= 0.0 and fy >= 0.0 and fx < L.grid_nx[lay] and fy < L.grid_ny[lay]:
        c = L.grid_first[lay] + int(fx) * L.grid_ny[lay] + int(fy)
        q = L.grid_start[c]
        while q < L.grid_start[c + 1]:  # one run of listed edges per polygon
            q, near, push = _polygon_edges(px, py, L.seg_a, L.seg_b, L.normal, L.grid_edges, q,
                                           L.grid_start[c + 1], True, L.seg_poly, r3, near, push)
    for mp in range(L.layout_mv[lay], L.layout_mv[lay + 1]):
        ox, oy = motion_offset(L.mv_kind[mp], L.mv_par[mp], t_sense)
        lx = px - ox
        ly = py - oy
        if (lx < L.mv_bbox[mp, 0] - r3 or lx > L.mv_bbox[mp, 2] + r3
                or ly < L.mv_bbox[mp, 1] - r3 or ly > L.mv_bbox[mp, 3] + r3):
            continue
        _, near, push = _polygon_edges(lx, ly, L.mv_a, L.mv_b, L.mv_normal, no_rows, L.mv_start[mp],
                                       L.mv_start[mp + 1], False, L.seg_poly, r3, near, push)
    n_near, clear, sumx, sumy = near
    obx, oby, near_any = push
    if R.on:  # failed robots (realism option failure_rate): point obstacles where they stopped
        for q in range(S.fail_count[b]):
            f = S.fail_index[b, q]
            ex = px - S.pos[b, f, 0]
            ey = py - S.pos[b, f, 1]
            dsq = ex * ex + ey * ey
            if dsq < r3 * r3:
                near_any = True
                if dsq > 0.0:
                    n_near, clear, sumx, sumy = _near_edge(ex, ey, dsq, 0.0, 0.0, r3 * r3,
                                                           (n_near, clear, sumx, sumy))
                    gx, gy = _obstacle_push(ex, ey, dsq, 0.0, 0.0, r3)
                    obx += gx
                    oby += gy
                else:  # on it: no direction
                    n_near += 1
                    clear = 0.0
    return obx, oby, near_any, n_near, clear, sumx, sumy


@nb.njit(cache=True, inline="always")
def _route_waypoint(px, py, lay, L):
    """The waypoint of the robot's cell in its layout's route field (NaN: none), as
    :meth:`~flock_envs.scenarios.RouteField.waypoint`."""
    fx = (px - L.route_origin[lay, 0]) / L.route_cell[lay]
    fy = (py - L.route_origin[lay, 1]) / L.route_cell[lay]
    if fx >= 0.0 and fy >= 0.0 and fx < L.route_nx[lay] and fy < L.route_ny[lay]:
        row = L.route_first[lay] + int(fx) * L.route_ny[lay] + int(fy)
        return L.route_way[row, 0], L.route_way[row, 1]
    return math.nan, math.nan


@nb.njit(cache=True, inline="always")
def _target_term(px, py, lay, L, route):
    """Eq. (1)'s f5: the unit vector to the target centre (zero on it), and the distance to it.

    With ``route`` > 0 (``route_lookahead``) the unit vector points instead at the robot's
    waypoint on the way around the obstacles, where its cell has one."""
    tx = L.target[lay, 0] - px
    ty = L.target[lay, 1] - py
    rt = math.sqrt(tx * tx + ty * ty)
    if route > 0.0:
        wx, wy = _route_waypoint(px, py, lay, L)
        if wx == wx:  # not NaN
            dx = wx - px
            dy = wy - py
            dw = math.sqrt(dx * dx + dy * dy)
            if dw > 0.0:
                return dx / dw, dy / dw, rt
    if rt > 0.0:
        return tx / rt, ty / rt, rt
    return 0.0, 0.0, rt


@nb.njit(cache=True, inline="always")
def _context_of(b, px, py, tx, ty, rt, near_any, n_near, sumx, sumy, lay, t_sense, L, P, R, S):
    """The context rule of a robot (the module docstring): its three tests, then
    :func:`classify_context`. The line of sight (costly) is only tested when needed."""
    near_target = rt < P.r_near_target
    confined = n_near >= 2 and math.sqrt(sumx * sumx + sumy * sumy) <= P.cos_half_confined * n_near
    if near_target or confined:
        obstacle_side = False
    elif P.lookahead > 0.0:
        reach = min(P.lookahead, rt)
        ex = px + reach * tx
        ey = py + reach * ty
        obstacle_side = _sight_blocked(px, py, ex, ey, lay, t_sense, L)
        if R.on and not obstacle_side:  # a failed robot in the way blocks the line too
            for q in range(S.fail_count[b]):
                f = S.fail_index[b, q]
                if _near_segment(S.pos[b, f, 0], S.pos[b, f, 1], px, py, ex, ey, R.fail_block):
                    obstacle_side = True
                    break
    else:
        obstacle_side = near_any
    return classify_context(near_target, confined, obstacle_side)


@nb.njit(cache=True, inline="always")
def _sort_rows(b, pos, vel, active, index, count, cx, cy, hx, hy, wlo, whi, min_speed, r2):
    """Pass 1 for episode ``b``: its active robots compacted into rows sorted by x (the
    :class:`SortRows` arrays), with their unit headings (once per robot, not per pair) and
    each one's neighbour window ``wlo:whi`` (the robots with |x_j - x_i| <= R2, by two
    pointers). Returns the row count."""
    m_b = _sort_by_x(b, pos, active[b], index, count, cx)
    for m in range(m_b):
        j = index[b, m]
        cy[b, m] = pos[b, j, 1]
        vx = vel[b, j, 0]
        vy = vel[b, j, 1]
        sp = math.sqrt(vx * vx + vy * vy)
        if sp > min_speed:
            hx[b, m] = vx / sp
            hy[b, m] = vy / sp
        else:  # no heading: counts in N_ali, adds nothing
            hx[b, m] = 0.0
            hy[b, m] = 0.0
    lo = 0
    hi = 0
    for m in range(m_b):
        while cx[b, lo] < cx[b, m] - r2:
            lo += 1
        while hi < m_b and cx[b, hi] <= cx[b, m] + r2:
            hi += 1
        wlo[b, m] = lo
        whi[b, m] = hi
    return m_b


@nb.njit(parallel=True, cache=True)
def _sense_kernel(t_sense, sample, pos, vel, active, own, L, P, R, S, order, features, context, clearance):
    """The sensing layer of a batch at time ``t_sense``, written into ``features, context, clearance``.

    Args:
        t_sense: simulated time (s): where the moving obstacles are.
        sample: the step whose state is sensed (the counter of packet-loss draws).
        pos, vel: (B, N, 2) float64; active: (B, N) bool: the state as the robots perceive it
            (the true one unless ``R.perceive``).
        own: (B, N, 2) each robot's own position fix: used when ``R.comm_lag`` > 0 (the
            neighbours' messages are older than it), else the robot's entry of ``pos``.
        L: the :class:`~flock_envs.scenarios.LayoutArrays`.
        P: the :class:`SenseParams`; R: the :class:`~flock_envs.realism.RealParams`.
        S: the :class:`~flock_envs.state.StateArrays` (episode keys; failed robots, obstacles
            at their true positions, when ``R.on``).
        order: the :class:`SortRows` of the x-order kept between steps (updated in place).
        features: (B, N, N_TERMS, 2); context: (B, N) int64; clearance: (B, N), the outputs.

    Plain IEEE arithmetic throughout (no fastmath), so results are the same on every CPU.
    """
    B, N = active.shape
    # written inside prange, so bound to locals: numba 0.68's parfors drop writes made
    # through a named tuple's field there
    index = order.index
    count = order.count
    cx = order.x
    cy = order.y
    hx = order.hx
    hy = order.hy
    wlo = order.lo
    whi = order.hi
    for b in nb.prange(B):  # pass 1: sorted rows; inactive robots sense nothing
        _sort_rows(b, pos, vel, active, index, count, cx, cy, hx, hy, wlo, whi, P.min_speed, P.r2)
        for j in range(N):
            if not active[b, j]:
                features[b, j, :, :] = 0.0
                context[b, j] = FREE_FLIGHT
                clearance[b, j] = P.r3
    # pass 2: every active robot against its episode, in tasks of ROBOTS_PER_TASK robots,
    # each with its own scratch for the pair factors
    n_tasks = (B * N + ROBOTS_PER_TASK - 1) // ROBOTS_PER_TASK
    for task in nb.prange(n_tasks):
        work = np.empty((N_PAIR_ROWS, min(N, SCRATCH_NEIGHBOURS)))
        for flat in range(task * ROBOTS_PER_TASK, min(B * N, (task + 1) * ROBOTS_PER_TASK)):
            b = flat // N
            m = flat - b * N
            if m >= count[b]:
                continue
            i = index[b, m]
            px = cx[b, m]
            py = cy[b, m]
            lo = wlo[b, m]
            hi = whi[b, m]
            if R.comm_lag > 0:  # its own fix is newer than the messages: the window around it
                px = own[b, i, 0]
                py = own[b, i, 1]
                lo, hi = _window_around(cx[b, :count[b]], px, P.r2)
            if hi - lo > work.shape[1]:
                work = np.empty((N_PAIR_ROWS, hi - lo))
            repx, repy, alx, aly, n_ali, atx, aty = _pair_terms(  # Eq. (1): f1, f2, f3
                cx[b, lo:hi], cy[b, lo:hi], hx[b, lo:hi], hy[b, lo:hi], index[b, lo:hi],
                hi - lo, i, px, py, P.r0, P.r1, P.r2, S.key[b], sample, R, work)
            if n_ali > 0:
                alx /= n_ali
                aly /= n_ali
            lay = L.member[b]
            obx, oby, near_any, n_near, clear, sumx, sumy = _obstacle_terms(b, px, py, lay, t_sense,  # f4
                                                                            L, R, S, P.r3)
            tx, ty, rt = _target_term(px, py, lay, L, P.route)  # Eq. (1): f5
            features[b, i, REPULSION, 0] = repx
            features[b, i, REPULSION, 1] = repy
            features[b, i, ALIGNMENT, 0] = alx
            features[b, i, ALIGNMENT, 1] = aly
            features[b, i, ATTRACTION, 0] = atx
            features[b, i, ATTRACTION, 1] = aty
            features[b, i, OBSTACLE_AVOIDANCE, 0] = obx
            features[b, i, OBSTACLE_AVOIDANCE, 1] = oby
            features[b, i, TARGET, 0] = tx
            features[b, i, TARGET, 1] = ty
            clearance[b, i] = clear
            context[b, i] = _context_of(b, px, py, tx, ty, rt, near_any, n_near, sumx, sumy, lay, t_sense,
                                        L, P, R, S)


def sense(pos: np.ndarray, vel: np.ndarray, active: np.ndarray,
          scenario: Scenario | Sequence[Scenario] | LayoutBatch,
          config: SimConfig, out: Sensing | None = None, order: SortedSwarm | None = None,
          time: float = 0.0, state: SwarmState | None = None, sample: int = 0) -> Sensing:
    """Run the sensing layer on ``(B, N, 2)`` positions/velocities and a ``(B, N)`` active mask.

    Args:
        scenario: the layout of every member, one per member, or their :class:`LayoutBatch`.
        out: arrays to write into (fresh ones when None).
        order: the x-order kept from the previous step (updated in place); None sorts
            from scratch. It changes the speed, never the result.
        time: the simulated time (s): where the moving obstacles are.
        state: the true state, for the realism options (episode keys of the packet-loss
            draws, failed robots as obstacles); None = no failed robots, key 0.
        sample: the step sensed (the counter of packet-loss draws).
    """
    B, N, _ = pos.shape
    if out is None:
        out = Sensing.empty(B, N)
    if order is None:
        order = SortedSwarm.empty(B, N)
    if state is None:
        state = SwarmState.initial(np.asarray(pos), np.asarray(vel))
    layouts = layout_batch(scenario, B, config)
    _sense_kernel(float(time), int(sample), pos, vel, active, pos, LayoutArrays.of(layouts), SenseParams.of(config),
                  RealParams.of(config, flows=len(layouts.flow_par) > 0), state.arrays(), order.rows(),
                  out.features, out.context, out.clearance)
    return out


def layout_batch(scenario: Scenario | Sequence[Scenario] | LayoutBatch, batch_size: int,
                 config: SimConfig) -> LayoutBatch:
    """The :class:`LayoutBatch` of ``batch_size`` members (edge grids of reach ``r_obstacle``)."""
    if isinstance(scenario, LayoutBatch):
        if len(scenario.member) != batch_size or scenario.reach != config.r_obstacle:
            raise ValueError(f"layout batch of {len(scenario.member)} members (reach {scenario.reach}) "
                             f"for a batch of {batch_size} (r_obstacle {config.r_obstacle})")
        if scenario.route != config.route_key:
            have, want = ("lookahead {} m, clearance {} m, margin {} m, margin cost {}".format(*k)
                          for k in (scenario.route, config.route_key))
            raise ValueError(f"layout batch with route fields of {have} for a config whose route is {want} "
                             f"(route_lookahead {config.route_lookahead} m)")
        return scenario
    if not isinstance(scenario, Scenario) and len(scenario) != batch_size:
        raise ValueError(f"{len(scenario)} layouts for a batch of {batch_size}")
    return LayoutBatch.of(scenario, batch_size, config.r_obstacle, config.route_key)


def sense_reference(pos: np.ndarray, vel: np.ndarray, active: np.ndarray,
                    scenario: Scenario | Sequence[Scenario], config: SimConfig, time: float = 0.0) -> Sensing:
    """Pure-numpy version of :func:`sense` (slow, readable; the kernel is tested against it).

    ``scenario`` is every member's layout or one per member; moving obstacles are where
    they are at ``time``."""
    B, N, _ = pos.shape
    feats = np.zeros((B, N, N_TERMS, 2))
    ctx = np.zeros((B, N), dtype=np.int64)
    clear = np.full((B, N), config.r_obstacle)
    R0, R1, R2, R3 = config.r_repulsion, config.r_alignment, config.r_attraction, config.r_obstacle
    layouts = (scenario,) * B if isinstance(scenario, Scenario) else tuple(scenario)
    for b in range(B):
        seg = layouts[b].segments if not layouts[b].moving else segments_of(list(layouts[b].obstacles_at(time)))
        target = layouts[b].target
        idx = np.flatnonzero(active[b])
        if len(idx) == 0:
            continue
        p, v = pos[b, idx], vel[b, idx]
        diff = p[None, :, :] - p[:, None, :]  # diff[i, j] = p_j - p_i
        r = np.linalg.norm(diff, axis=-1)
        np.fill_diagonal(r, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            unit = np.where(r[..., None] > 0, diff / r[..., None], 0.0)
        order = np.where(np.arange(len(idx))[:, None] < np.arange(len(idx))[None, :], 1.0, -1.0)
        coincident = (r == 0.0)[..., None] * np.stack([-order, np.zeros_like(order)], -1)
        in_rep = r < R0
        rep = np.where(in_rep[..., None], (R0 - np.where(in_rep, r, 0.0))[..., None] * -unit - R0 * coincident, 0.0)
        in_ali = (r >= R0) & (r < R1)
        speed = np.linalg.norm(v, axis=-1)
        heading = np.where(speed[:, None] > config.heading_min_speed,
                           v / np.where(speed > 0, speed, 1.0)[:, None], 0.0)
        n_ali = in_ali.sum(axis=1)
        ali = (in_ali[..., None] * heading[None, :, :]).sum(axis=1) / np.maximum(n_ali, 1)[:, None]
        in_att = (r >= R1) & (r < R2)
        att = (in_att[..., None] * (R2 - np.where(in_att, r, 0))[..., None] * unit).sum(axis=1)
        feats[b, idx, REPULSION] = rep.sum(axis=1)
        feats[b, idx, ALIGNMENT] = ali
        feats[b, idx, ATTRACTION] = att
        # obstacles
        near = nearest_on_segments(p, seg.a, seg.b)  # (M, S, 2)
        away = p[:, None, :] - near
        dseg = np.linalg.norm(away, axis=-1)  # (M, S)
        edge = seg.b - seg.a
        normal = np.stack([edge[:, 1], -edge[:, 0]], -1) / np.linalg.norm(edge, axis=-1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            dirs = np.where(dseg[..., None] > 0, away / dseg[..., None], normal[None])
        close = dseg < R3
        n_near = close.sum(axis=1)
        resultant = np.linalg.norm((close[..., None] * dirs).sum(axis=1), axis=-1)
        obs = np.zeros((len(idx), 2))
        near_any = np.zeros(len(idx), dtype=bool)
        for k in range(seg.n_polygons):
            cols = np.flatnonzero(seg.poly == k)
            best = cols[np.argmin(dseg[:, cols], axis=1)]
            rows = np.arange(len(idx))
            d = dseg[rows, best]
            hit = d < R3
            near_any |= hit
            obs += hit[:, None] * (R3 - d)[:, None] * dirs[rows, best]
        feats[b, idx, OBSTACLE_AVOIDANCE] = obs
        to_t = target - p
        rt = np.sqrt(to_t[:, 0] * to_t[:, 0] + to_t[:, 1] * to_t[:, 1])
        unit = np.where(rt[:, None] > 0, to_t / np.where(rt > 0, rt, 1.0)[:, None], 0.0)
        if config.route_lookahead > 0:  # f5 at the waypoint on the way around, where there is one
            way = layouts[b].route_of(config.route_key).waypoints(p) - p
            dw = np.sqrt(way[:, 0] * way[:, 0] + way[:, 1] * way[:, 1])
            use = dw > 0  # (False for NaN)
            unit[use] = way[use] / dw[use, None]
        feats[b, idx, TARGET] = unit
        if config.blocked_lookahead > 0:
            c = np.where(line_blocked_reference(p, to_t, rt, config.blocked_lookahead, seg.a, seg.b, unit=unit),
                         OBSTACLE_SIDE, FREE_FLIGHT)
        else:
            c = np.where(near_any, OBSTACLE_SIDE, FREE_FLIGHT)
        confined = (n_near >= 2) & (resultant <= config.confined_cos_half * n_near)
        c = np.where(confined, CONFINED, c)
        c = np.where(rt < config.r_near_target, NEAR_TARGET, c)
        ctx[b, idx] = c
        clear[b, idx] = np.minimum(dseg.min(axis=1, initial=R3), R3)
    return Sensing(feats, ctx, clear)


def line_blocked_reference(p: np.ndarray, to_target: np.ndarray, dist: np.ndarray, lookahead: float,
                           seg_a: np.ndarray, seg_b: np.ndarray, unit: np.ndarray | None = None) -> np.ndarray:
    """``(M,)``: whether an edge crosses the line of sight of each robot (numpy twin of ``_line_blocked``).

    Args:
        p: ``(M, 2)`` positions; to_target: ``(M, 2)`` target minus position; dist: ``(M,)``
            its length; lookahead: L; seg_a, seg_b: ``(S, 2)`` edge end points.
        unit: ``(M, 2)`` the line's direction (default ``to_target / dist``; along the way
            with ``route_lookahead``); it is ``min(L, dist)`` long.
    """
    if unit is None:
        unit = np.where(dist[:, None] > 0, to_target / np.where(dist > 0, dist, 1.0)[:, None], 0.0)
    d = np.minimum(lookahead, dist)[:, None] * unit  # (M, 2) the line of sight
    f = seg_b - seg_a  # (S, 2)
    den = d[:, None, 0] * f[None, :, 1] - d[:, None, 1] * f[None, :, 0]  # (M, S)
    w = seg_a[None, :, :] - p[:, None, :]  # (M, S, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * f[None, :, 1] - w[..., 1] * f[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    hit = (den != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    return hit.any(axis=1)
