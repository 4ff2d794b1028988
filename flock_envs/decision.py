"""Decision layer: from each robot's sensing to its velocity change.

* eq. (1) of the paper: each robot looks up the five weights of its context rule and combines
  its rule vectors, ``dv = dt * gain * (a f1 + b f2 + c f3 + d f4 + e f5)``
  (:func:`rule_weights` + :func:`combine` in numpy, :func:`_rule_dv` compiled);
* the braking terms of the ``gflock-brake`` rule model (:mod:`flock_envs.models`): robotsim's
  braking-curve alignment, wall braking through shill agents and a speed cap per context
  (:func:`_brake_kernel`), added to eq. (1)'s velocity change.

The action layer (:mod:`flock_envs.dynamics`) limits and applies the result.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from .geometry import motion_offset, seg_nearest
from .params import N_RULES, N_TERMS, SimConfig
from .realism import link_kept
from .sensing import ROBOTS_PER_TASK, SCRATCH_NEIGHBOURS, Sensing, _window_around


def rule_weights(weights: np.ndarray, context: np.ndarray) -> np.ndarray:
    """The gather of the decision layer: ``(B, N_WEIGHTS), (B, N) -> (B, N, N_TERMS)`` weights in use.

    With :func:`combine`, the readable numpy statement of what :func:`decide` compiles
    (the tests hold the two to bit-for-bit agreement).
    """
    table = weights.reshape(weights.shape[0], N_RULES, N_TERMS)
    return np.take_along_axis(table, context[:, :, None], axis=1)


def combine(w: np.ndarray, features: np.ndarray, config: SimConfig) -> np.ndarray:
    """``dv = dt * gain * sum_k w_k f_k``: ``(..., 5), (..., 5, 2) -> (..., 2)``.

    The sum is written term by term (not as a reduction) so the result of one robot
    is bit-for-bit the same whatever batch it is computed in.
    """
    total = w[..., 0, None] * features[..., 0, :]
    for k in range(1, N_TERMS):
        total = total + w[..., k, None] * features[..., k, :]
    return (config.dt * config.gain) * total


@nb.njit(cache=True, inline="always")
def _rule_dv(weights, context, features, scale, b, i, c):
    """Component ``c`` of robot ``i``'s velocity change: its context rule's weighted sum."""
    base = context[b, i] * N_TERMS  # the rule's row of the (N_RULES, N_TERMS) table
    # same operation order as ``combine``: w0 f0 + w1 f1 + ... then * scale
    total = weights[b, base] * features[b, i, 0, c]
    for k in range(1, N_TERMS):
        total = total + weights[b, base + k] * features[b, i, k, c]
    return scale * total


@nb.njit(parallel=True, cache=True)
def _decide_kernel(weights, context, features, scale, out):
    B, N = context.shape
    for flat in nb.prange(B * N):
        b = flat // N
        i = flat - b * N
        for c in range(2):
            out[b, i, c] = _rule_dv(weights, context, features, scale, b, i, c)


def decide(weights: np.ndarray, sensing: Sensing, config: SimConfig) -> np.ndarray:
    """Decision layer: ``(B, 20)`` weights and the sensing output -> ``(B, N, 2)`` velocity change.

    The compiled equivalent of ``combine(rule_weights(weights, context), features, config)``
    (``tests/test_dynamics.py`` checks they agree bit for bit).
    """
    B, N = sensing.context.shape
    out = np.empty((B, N, 2))
    _decide_kernel(np.ascontiguousarray(weights, dtype=np.float64), sensing.context,
                   sensing.features, config.dt * config.gain, out)
    return out




# --- the braking terms of gflock-brake ------------------------------------------------------

#: Index of each own parameter of ``gflock-brake`` in its ``extra`` block.
(F_GAIN, F_OFFSET, F_ACCEL, F_SLOPE, F_SLACK, S_GAIN, S_OFFSET, S_ACCEL, S_SLOPE, S_SPEED) = range(10)
CAP_FIRST = 10
#: Index of each own parameter of ``gflock-guard`` (``gflock-brake``'s, then these): the hard guard.
(G_WALL_OFFSET, G_WALL_ACCEL, G_NB_OFFSET, G_NB_ACCEL, G_NB_RANGE, G_SLOPE) = range(CAP_FIRST + N_RULES,
                                                                                CAP_FIRST + N_RULES + 6)
GUARD_FIRST = G_WALL_OFFSET


@nb.njit(cache=True, inline="always")
def braking_curve(r, a, p):
    """robotsim's braking curve D(r, a, p): the largest speed that braking at ``a`` stops within ``r``.

    Linear (slope ``p``) near zero, where a constant deceleration would brake too hard for a
    delayed controller, and ``sqrt(2 a r - a^2 / p^2)`` beyond (Vasarhelyi et al. 2018, eq. 3).
    """
    if r <= 0.0:
        return 0.0
    if r * p < a / p:
        return r * p
    return math.sqrt(2.0 * a * r - a * a / (p * p))


@nb.njit(cache=True, inline="always")
def _excess(rvx, rvy, allowed):
    """``-(|v| - allowed) v / |v|`` for a relative velocity faster than ``allowed``, else 0."""
    s = math.sqrt(rvx * rvx + rvy * rvy)
    if s <= allowed:
        return 0.0, 0.0
    f = (s - allowed) / s
    return -f * rvx, -f * rvy


@nb.njit(cache=True, inline="always")
def _friction(cx_, cy_, id_, nn, vel, b, i, px, py, vx, vy, r2sq, x, key, sample, R, work, pick, guard2, near):
    """robotsim's braking-curve alignment ("friction") of robot i with its ``nn`` window neighbours.

    The cheap tests of every neighbour first (within R2, faster than the slack relative to
    robot i, and with ``R.links`` its message received), which list the candidates in order:
    ``pick`` their robot indices, ``work[0:3]`` their squared distance and relative velocity.
    Then each candidate's excess velocity over its braking curve (:func:`_excess_row`), and the
    sums in neighbour order. A neighbour left out would add +0.0, which changes no sum started
    at +0.0 (such a sum is never -0.0), so the result is the same bit for bit as summing every
    one. ``work`` (5, >= nn) and ``pick`` (>= nn,) are scratch. (On the paper's map 5 of a
    robot's 58 window neighbours were candidates.)

    The same pass lists, in ``near`` (>= nn,), the window slots of the other robots closer than
    ``sqrt(guard2)`` (and not on top of robot i) for ``gflock-guard``'s neighbour guard, which
    then visits only those (``guard2 < 0``: none). Returns the friction and that count.
    """
    slack = x[F_SLACK]
    slack2 = slack * slack
    n = 0
    n_near = 0
    if guard2 < 0.0:  # (gflock-brake: no list for the guard, whose stores would cost it 5 %)
        for m in range(nn):  # branch-free: every slot is written, the count moves on a candidate
            j, rsq, rv2 = _candidate(cx_, cy_, id_, m, vel, b, px, py, vx, vy, work, pick, n)
            n += (j != i) & (rsq < r2sq) & (rv2 > slack2)
    else:
        for m in range(nn):
            j, rsq, rv2 = _candidate(cx_, cy_, id_, m, vel, b, px, py, vx, vy, work, pick, n)
            n += (j != i) & (rsq < r2sq) & (rv2 > slack2)
            near[n_near] = m
            n_near += (j != i) & (rsq < guard2) & (rsq != 0.0)
    if R.links:  # the messages lost: out of the list
        kept = 0
        for q in range(n):
            if link_kept(key, sample, i, pick[q], work[0, q], R):
                work[0, kept] = work[0, q]
                work[1, kept] = work[1, q]
                work[2, kept] = work[2, q]
                kept += 1
        n = kept
    _excess_row(work, n, slack, x[F_OFFSET], x[F_ACCEL], x[F_SLOPE])
    fx = 0.0
    fy = 0.0
    for q in range(n):
        fx += work[3, q]
        fy += work[4, q]
    return fx, fy, n_near


@nb.njit(cache=True, inline="always")
def _candidate(cx_, cy_, id_, m, vel, b, px, py, vx, vy, work, pick, n):
    """Window slot ``m`` written to the friction's list at place ``n`` (robot index, squared distance,
    relative velocity); returns the robot index, the squared distance and the squared relative speed."""
    j = id_[m]
    dx = cx_[m] - px
    dy = cy_[m] - py
    rsq = dx * dx + dy * dy
    rvx = vx - vel[b, j, 0]
    rvy = vy - vel[b, j, 1]
    pick[n] = j
    work[0, n] = rsq
    work[1, n] = rvx
    work[2, n] = rvy
    return j, rsq, rvx * rvx + rvy * rvy


@nb.njit(cache=True, inline="always")
def _excess_row(work, n, slack, offset, accel, slope):
    """:func:`_excess` of candidates ``0:n`` against ``max(slack, braking_curve(d - offset))``,
    ``work[0:3]`` (squared distance, relative velocity) -> ``work[3:5]``: a branch-free
    elementwise loop (so it vectorises without any floating-point licence), the same values."""
    for q in range(n):
        rvx = work[1, q]
        rvy = work[2, q]
        allowed = max(slack, braking_curve(math.sqrt(work[0, q]) - offset, accel, slope))
        s = math.sqrt(rvx * rvx + rvy * rvy)
        hit = s > allowed
        f = (s - allowed) / (s if hit else 1.0)
        work[3, q] = -f * rvx if hit else 0.0
        work[4, q] = -f * rvy if hit else 0.0


@nb.njit(cache=True, inline="always")
def _closer(px, py, seg_a, seg_b, s_, best, bqx, bqy, bs):
    """The nearest point so far ``(best squared distance, x, y, edge)``, with edge ``s_`` considered
    (strictly closer only: the first of equals stays, as in the sensing kernel)."""
    qx, qy = seg_nearest(px, py, seg_a[s_, 0], seg_a[s_, 1], seg_b[s_, 0], seg_b[s_, 1])
    dsq = (px - qx) ** 2 + (py - qy) ** 2
    if dsq < best:
        return dsq, qx, qy, s_
    return best, bqx, bqy, bs


@nb.njit(cache=True, inline="always")
def _grid_cell(px, py, lay, L):
    """The edge-grid cell of layout ``lay`` that holds ``(px, py)``, or -1 outside its grid (no edge
    within R3 there)."""
    fx = (px - L.grid_origin[lay, 0]) / L.grid_cell[lay]
    fy = (py - L.grid_origin[lay, 1]) / L.grid_cell[lay]
    if fx >= 0.0 and fy >= 0.0 and fx < L.grid_nx[lay] and fy < L.grid_ny[lay]:
        return L.grid_first[lay] + int(fx) * L.grid_ny[lay] + int(fy)
    return -1


@nb.njit(cache=True, inline="always")
def _nearest_of_polygon(px, py, q, q_end, L):
    """The nearest point to ``(px, py)`` of one polygon: the run of listed edges from ``q`` (of a
    cell's ``L.grid_edges[q:q_end]``, grouped by polygon). Returns ``(q where the run ended,
    squared distance, x, y, edge)``."""
    poly = L.seg_poly[L.grid_edges[q]]
    best = np.inf
    bqx = 0.0
    bqy = 0.0
    bs = 0
    while q < q_end and L.seg_poly[L.grid_edges[q]] == poly:
        best, bqx, bqy, bs = _closer(px, py, L.seg_a, L.seg_b, L.grid_edges[q], best, bqx, bqy, bs)
        q += 1
    return q, best, bqx, bqy, bs


@nb.njit(cache=True, inline="always")
def _nearest_of_mover(lx, ly, mp, L):
    """The nearest point to ``(lx, ly)`` (in its own frame) of moving obstacle ``mp``, every edge:
    ``(squared distance, x, y, edge)``."""
    best = np.inf
    bqx = 0.0
    bqy = 0.0
    bs = 0
    for s_ in range(L.mv_start[mp], L.mv_start[mp + 1]):
        best, bqx, bqy, bs = _closer(lx, ly, L.mv_a, L.mv_b, s_, best, bqx, bqy, bs)
    return best, bqx, bqy, bs


@nb.njit(cache=True, inline="always")
def _shill(vx, vy, ex, ey, d, nx, ny, x):
    """The wall-braking excess against one obstacle whose nearest point is ``d`` away along ``(ex, ey) / d``.

    The shill agent moves away from the wall at ``x[S_SPEED]`` (along the unit direction from
    the wall to the robot, or the edge normal ``(nx, ny)`` when the robot is on it).
    """
    if d > 0.0:
        ux = ex / d
        uy = ey / d
    else:
        ux = nx
        uy = ny
    return _excess(vx - x[S_SPEED] * ux, vy - x[S_SPEED] * uy,
                   braking_curve(d - x[S_OFFSET], x[S_ACCEL], x[S_SLOPE]))


@nb.njit(cache=True, inline="always")
def _kept_wall(walls, n, ex, ey, d, nx, ny):
    """Row ``n`` of the obstacle scratch ``walls`` (5, k): the robot minus the obstacle's nearest point,
    its distance and the edge's outward normal; the scratch doubles when full. Returns ``(walls, n + 1)``."""
    if n == walls.shape[1]:
        bigger = np.empty((5, 2 * n))
        bigger[:, :n] = walls[:, :n]
        walls = bigger
    walls[0, n] = ex
    walls[1, n] = ey
    walls[2, n] = d
    walls[3, n] = nx
    walls[4, n] = ny
    return walls, n + 1


@nb.njit(cache=True, inline="always")
def _walls_near(b, px, py, t_sense, r3sq, L, S, R, walls):
    """The nearest point of every obstacle within R3 of the robot at ``(px, py)``, into ``walls``
    (:func:`_kept_wall`) in this order: the static polygons through the edge grid, the moving ones
    in their frames, the failed robots with ``R.on`` (points, normal (1, 0)). Returns ``(walls, n)``."""
    n = 0
    lay = L.member[b]
    c = _grid_cell(px, py, lay, L)
    if c >= 0:
        q = L.grid_start[c]
        q_end = L.grid_start[c + 1]
        while q < q_end:  # one run of listed edges per polygon: its nearest point
            q, best, bqx, bqy, bs = _nearest_of_polygon(px, py, q, q_end, L)
            if best < r3sq:
                walls, n = _kept_wall(walls, n, px - bqx, py - bqy, math.sqrt(best), L.normal[bs, 0], L.normal[bs, 1])
    for mp in range(L.layout_mv[lay], L.layout_mv[lay + 1]):  # moving obstacles, in their frames
        ox, oy = motion_offset(L.mv_kind[mp], L.mv_par[mp], t_sense)
        lx = px - ox
        ly = py - oy
        best, bqx, bqy, bs = _nearest_of_mover(lx, ly, mp, L)
        if best < r3sq:
            walls, n = _kept_wall(walls, n, lx - bqx, ly - bqy, math.sqrt(best), L.mv_normal[bs, 0],
                                  L.mv_normal[bs, 1])
    if R.on:  # failed robots: point obstacles where they stopped
        for q in range(S.fail_count[b]):
            f = S.fail_index[b, q]
            ex = px - S.pos[b, f, 0]
            ey = py - S.pos[b, f, 1]
            dsq = ex * ex + ey * ey
            if dsq < r3sq:
                walls, n = _kept_wall(walls, n, ex, ey, math.sqrt(dsq), 1.0, 0.0)
    return walls, n


@nb.njit(cache=True, inline="always")
def _wall_braking(vx, vy, x, walls, n):
    """robotsim's wall braking: a shill agent at each of the ``n`` nearest points of
    :func:`_walls_near`, summed in their order."""
    sx = 0.0
    sy = 0.0
    for k in range(n):
        ex, ey = _shill(vx, vy, walls[0, k], walls[1, k], walls[2, k], walls[3, k], walls[4, k], x)
        sx += ex
        sy += ey
    return sx, sy


@nb.njit(cache=True, inline="always")
def dv_limited(ddx, ddy, dv_max):
    """``(ddx, ddy)`` scaled down to length ``dv_max = a_max * dt`` if longer (the acceleration limit)."""
    m = math.sqrt(ddx * ddx + ddy * ddy)
    if m > dv_max:
        if m == math.inf:  # the squares overflowed: scale down first (exact, a power of 2)
            ddx *= 2.0 ** -600
            ddy *= 2.0 ** -600
            m = math.sqrt(ddx * ddx + ddy * ddy)
        ddx *= dv_max / m
        ddy *= dv_max / m
    return ddx, ddy


@nb.njit(cache=True, inline="always")
def _cut(gx, gy, ux, uy, d, offset, accel, slope, margin):
    """How much faster than ``braking_curve(d - offset)`` the velocity ``(gx, gy)`` plus ``margin``
    approaches along ``-(ux, uy)`` (0 when it does not): the guard's correction along ``(ux, uy)``.
    (A margin of 0 changes no result: it only turns a -0.0 into +0.0, which ``max`` maps to 0.0.)"""
    return max(0.0, -(gx * ux + gy * uy) - braking_curve(d - offset, accel, slope) + margin)


@nb.njit(cache=True, inline="always")
def _neighbour_guard(cx_, cy_, id_, near, n_near, vel, b, i, px, py, gx, gy, x, margin, key, sample, R, work):
    """``gflock-guard``'s neighbour guard of the new velocity ``(gx, gy)``: for every window neighbour
    within the guard's range (the ``n_near`` slots ``near`` that :func:`_friction` listed; with
    ``R.links``, whose message arrived), the cut that brings its approach speed relative to the
    neighbour's velocity down to the braking curve, along the neighbour-to-robot direction. Every
    cut is taken against the same ``(gx, gy)``; returns their sum (so no order of the neighbours
    matters but the sum's rounding) and the sum of their sizes.

    As the friction: the neighbours' offsets and relative velocities are gathered into ``work``
    (scratch, (5, >= n_near)) first, then :func:`_cut_row` evaluates them in a loop that vectorises,
    and the sums run in neighbour order (the same values as cutting one neighbour after another)."""
    n = 0
    for q in range(n_near):
        m = near[q]
        j = id_[m]
        ex = px - cx_[m]
        ey = py - cy_[m]
        if R.links and not link_kept(key, sample, i, j, ex * ex + ey * ey, R):
            continue
        work[0, n] = ex
        work[1, n] = ey
        work[2, n] = gx - vel[b, j, 0]
        work[3, n] = gy - vel[b, j, 1]
        n += 1
    _cut_row(work, n, x[G_NB_OFFSET], x[G_NB_ACCEL], x[G_SLOPE], margin)
    sx = 0.0
    sy = 0.0
    total = 0.0
    for q in range(n):
        sx += work[0, q]
        sy += work[1, q]
        total += work[2, q]
    return sx, sy, total


@nb.njit(cache=True, inline="always")
def _cut_row(work, n, offset, accel, slope, margin):
    """:func:`_cut` of neighbours ``0:n``, ``work[0:4]`` (offset from the neighbour, relative
    velocity) -> ``work[0:3]`` (the cut along the offset's direction, its x and y, and its size):
    a branch-free elementwise loop, as :func:`_excess_row`."""
    for q in range(n):
        ex = work[0, q]
        ey = work[1, q]
        d = math.sqrt(ex * ex + ey * ey)
        c = _cut(work[2, q], work[3, q], ex / d, ey / d, d, offset, accel, slope, margin)
        work[0, q] = c * ex / d
        work[1, q] = c * ey / d
        work[2, q] = c


@nb.njit(cache=True, inline="always")
def _wall_cut(gx, gy, ex, ey, d, nx, ny, x, sx, sy, worst, wx, wy):
    """One obstacle's wall-guard cut folded into the sums ``(sx, sy)`` and the largest cut so far
    ``(worst, wx, wy)`` (its direction: from the obstacle's nearest point to the robot)."""
    ux = ex / d if d > 0.0 else nx
    uy = ey / d if d > 0.0 else ny
    c = _cut(gx, gy, ux, uy, d, x[G_WALL_OFFSET], x[G_WALL_ACCEL], x[G_SLOPE], 0.0)
    if c > worst:
        return sx + c * ux, sy + c * uy, c, ux, uy
    return sx + c * ux, sy + c * uy, worst, wx, wy


@nb.njit(cache=True, inline="always")
def _wall_guard(gx, gy, x, walls, n):
    """``gflock-guard``'s wall guard of the new velocity ``(gx, gy)``: the cut of its approach speed to
    each of the ``n`` nearest points of :func:`_walls_near` down to the braking curve. Returns the
    cuts' sum and the largest one's direction ``(wx, wy)`` (0 without a cut)."""
    sx = 0.0
    sy = 0.0
    worst = 0.0
    wx = 0.0
    wy = 0.0
    for k in range(n):
        sx, sy, worst, wx, wy = _wall_cut(gx, gy, walls[0, k], walls[1, k], walls[2, k], walls[3, k], walls[4, k],
                                          x, sx, sy, worst, wx, wy)
    return sx, sy, wx, wy


#: Cancelled cut speed (m/s) below which the crowd cap does not act: the rounding of one cut.
CROWD_TOLERANCE = 1e-9


@nb.njit(cache=True, inline="always")
def _crowd_cap(ddx, ddy, bx, by, nx, ny, total, k, floor, v_max):
    """The velocity change ``(ddx, ddy)`` to ``(bx, by) + (ddx, ddy)`` with that speed capped
    at ``v_max * max(floor, 1 - k * cancelled)``: ``cancelled``, the part of the neighbour guard's
    cuts ``total`` that their sum ``(nx, ny)`` lost (neighbours closing in from different sides)."""
    if k <= 0.0:
        return ddx, ddy
    cancelled = total - math.sqrt(nx * nx + ny * ny)
    if cancelled <= CROWD_TOLERANCE:  # (one cut alone "cancels" by its rounding: not a crowd)
        return ddx, ddy
    cap = v_max * max(floor, 1.0 - k * cancelled)
    hx = bx + ddx
    hy = by + ddy
    hs = math.sqrt(hx * hx + hy * hy)
    if hs <= cap:
        return ddx, ddy
    return ddx - (hs - cap) / hs * hx, ddy - (hs - cap) / hs * hy


@nb.njit(cache=True, inline="always")
def _guarded(ddx, ddy, wx, wy, dv_max):
    """A guarded velocity change within the acceleration limit ``dv_max``, the wall first: its
    component along the largest wall cut's direction ``(wx, wy)`` (a unit vector, or 0) is kept
    (up to ``dv_max``) and the rest shortened to fit."""
    m = math.sqrt(ddx * ddx + ddy * ddy)
    if m <= dv_max:
        return ddx, ddy
    dn = ddx * wx + ddy * wy
    if dn >= dv_max:
        return dv_max * wx, dv_max * wy
    dn = max(dn, 0.0)
    tx = ddx - dn * wx
    ty = ddy - dn * wy
    tm = math.sqrt(tx * tx + ty * ty)
    room = math.sqrt(dv_max * dv_max - dn * dn)
    k = room / tm if tm > room else 1.0
    return dn * wx + k * tx, dn * wy + k * ty


@nb.njit(cache=True, inline="always")
def _speed_cap(vx, vy, share, v_max):
    """The velocity change that brings a robot faster than ``share * v_max`` (its context's cap) back to it."""
    cap = share * v_max
    sp = math.sqrt(vx * vx + vy * vy)
    kx = 0.0
    ky = 0.0
    if share < 1.0 and sp > cap:  # (a cap of 1 is off: v_max itself is the action layer's)
        kx = -(sp - cap) / sp * vx
        ky = -(sp - cap) / sp * vy
    return kx, ky


class BrakeParams(NamedTuple):
    """The constants of :func:`_brake_kernel`, by name (a numba-compatible named tuple)."""

    scale: float  # dt * gain: the factor of eq. (1)'s weighted sum
    dt: float  # time step (s)
    v_max: float  # speed limit (m/s): the caps are shares of it
    r2: float  # R2: neighbours within it brake against each other (m)
    r3: float  # R3: obstacles within it brake the robot (m)
    a_max: float  # acceleration limit (m/s^2): the guard's change stays within a_max * dt
    crowd_k: float  # crowd_brake (s/m): the guard's speed cap where its neighbour cuts cancel; 0 = off
    crowd_floor: float  # crowd_floor: the lowest such cap, a share of v_max
    nb_margin: float  # SimConfig.guard_delay_speed: added to every neighbour's approach speed (m/s)
    late_own: bool  # SimConfig.late_own_velocity: the own velocity from the late messages (flock_envs 0.1)

    @classmethod
    def of(cls, config: SimConfig) -> "BrakeParams":
        c = config
        return cls(float(c.dt * c.gain), float(c.dt), float(c.v_max), float(c.r_attraction), float(c.r_obstacle),
                   float(c.a_max), float(c.crowd_brake), float(c.crowd_floor),
                   float(c.guard_delay_speed), bool(c.late_own_velocity))


@nb.njit(parallel=True, cache=True)
def _brake_kernel(weights, extra, S, Q, order, L, P, R, sample, t_sense, context, features, dv):
    """``gflock-brake``'s velocity change of every active robot, written into ``dv`` (B, N, 2).

    The entries of inactive robots are not written (the action layer never reads them).

    Reads what the last sensing read: the true state ``S`` (``StateArrays``), or with
    ``R.perceive`` the perceived one ``Q`` (``Percept``; the own fix ``Q.own``, ``Q.own_vel`` is newer
    than the neighbours' with ``comm_delay``, unless ``P.late_own`` takes the own velocity from the
    late messages as flock_envs 0.1 did), and the sorted rows and neighbour windows it left in
    ``order``. ``P`` is the :class:`BrakeParams`; ``sample`` / ``t_sense`` the sensed step and its
    time (packet-loss counter, moving obstacles). Not fastmath: the numpy twin
    (:func:`flock_envs.models.brake_reference`) matches it to rounding.
    """
    index = order.index
    count = order.count
    cx = order.x
    cy = order.y
    vel = Q.vel if R.perceive else S.vel
    own = Q.own if R.perceive else S.pos
    own_vel = (Q.vel if P.late_own else Q.own_vel) if R.perceive else S.vel
    use_own = R.perceive and R.comm_lag > 0
    scale = P.scale
    dt = P.dt
    v_max = P.v_max
    r2 = P.r2
    r3 = P.r3
    B, N = context.shape
    r2sq = r2 * r2
    r3sq = r3 * r3
    guard = extra.shape[1] > GUARD_FIRST  # gflock-guard's rows are longer than gflock-brake's
    relaxed = R.on and R.relax < 1.0  # with inertia the change goes to the command
    dv_max = P.a_max * dt
    n_tasks = (B * N + ROBOTS_PER_TASK - 1) // ROBOTS_PER_TASK
    for task in nb.prange(n_tasks):  # tasks of robots, each with its own scratch for the neighbour factors
        work = np.empty((5, min(N, SCRATCH_NEIGHBOURS)))
        pick = np.empty(min(N, SCRATCH_NEIGHBOURS), dtype=np.int64)
        near = np.empty(min(N, SCRATCH_NEIGHBOURS), dtype=np.int64)
        walls = np.empty((5, 8))  # the obstacles within R3 of one robot (it grows when needed)
        # (inactive robots' entries are left as they are: nobody reads them)
        for flat in range(task * ROBOTS_PER_TASK, min(B * N, (task + 1) * ROBOTS_PER_TASK)):
            b = flat // N
            m = flat - b * N
            if m >= count[b]:
                continue
            i = index[b, m]
            x = extra[b]
            vx = own_vel[b, i, 0]  # its own velocity: the friction's, the walls', the cap's and the guard's
            vy = own_vel[b, i, 1]
            if use_own:  # its own fix is newer than the messages: the window around it
                px = own[b, i, 0]
                py = own[b, i, 1]
                lo, hi = _window_around(cx[b, :count[b]], px, r2)
            else:
                px = cx[b, m]
                py = cy[b, m]
                lo = order.lo[b, m]
                hi = order.hi[b, m]
            if hi - lo > pick.shape[0]:
                work = np.empty((5, hi - lo))
                pick = np.empty(hi - lo, dtype=np.int64)
                near = np.empty(hi - lo, dtype=np.int64)
            guard2 = -1.0  # the neighbour guard's squared range (at most R2); gflock-brake: none
            if guard:
                reach = min(x[G_NB_RANGE], r2)
                guard2 = reach * reach
            fx, fy, n_near = _friction(cx[b, lo:hi], cy[b, lo:hi], index[b, lo:hi], hi - lo, vel, b, i, px, py,  # friction
                                       vx, vy, r2sq, x, S.key[b], sample, R, work, pick, guard2, near)
            walls, n_walls = _walls_near(b, px, py, t_sense, r3sq, L, S, R, walls)  # one search, two uses
            sx, sy = _wall_braking(vx, vy, x, walls, n_walls)
            kx, ky = _speed_cap(vx, vy, x[CAP_FIRST + context[b, i]], v_max)
            ddx = _rule_dv(weights, context, features, scale, b, i, 0) + dt * (x[F_GAIN] * fx + x[S_GAIN] * sx) + kx
            ddy = _rule_dv(weights, context, features, scale, b, i, 1) + dt * (x[F_GAIN] * fy + x[S_GAIN] * sy) + ky
            if guard:  # gflock-guard: the hard guard on the new velocity (the command, with inertia)
                ddx, ddy = dv_limited(ddx, ddy, dv_max)
                bx = S.cmd[b, i, 0] if relaxed else vx  # the velocity the change is added to
                by = S.cmd[b, i, 1] if relaxed else vy
                gx = bx + ddx
                gy = by + ddy
                nx, ny, total = _neighbour_guard(cx[b, lo:hi], cy[b, lo:hi], index[b, lo:hi], near, n_near, vel, b, i,
                                                 px, py, gx, gy, x, P.nb_margin, S.key[b], sample, R, work)
                wsx, wsy, wx, wy = _wall_guard(gx + nx, gy + ny, x, walls, n_walls)
                ddx, ddy = _crowd_cap(ddx + (nx + wsx), ddy + (ny + wsy), bx, by, nx, ny, total, P.crowd_k,
                                      P.crowd_floor, v_max)
                ddx, ddy = _guarded(ddx, ddy, wx, wy, dv_max)
            dv[b, i, 0] = ddx
            dv[b, i, 1] = ddy
