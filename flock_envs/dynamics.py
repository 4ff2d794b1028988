"""Decision and action layers, and the one ``step`` every face calls.

* decision: each robot looks up the five weights of its context rule and combines
  its rule vectors, ``dv = dt * gain * (a f1 + b f2 + c f3 + d f4 + e f5)``;
* action: ``|dv| <= a_max * dt`` (acceleration limit), ``v <- v + dv``,
  ``|v| <= v_max`` (speed limit), ``p <- p + v dt``; then deaths (obstacle contact,
  swept over the step: a robot whose path comes within ``robot_radius`` of an edge
  dies at its first contact, so no ``dt`` or ``v_max`` lets it jump through a wall;
  or inside an obstacle; two robots closer than ``collision_distance`` both die)
  and arrivals (inside the target circle), then the per-step series.

Only robots active before the step move, collide or arrive; dead and arrived
robots stop (velocity zero) where they are.

One step is two compiled kernels, ``_sense_kernel`` then ``_act_kernel`` (with the
decision fused in); ``Simulator.step`` calls them from Python (the PettingZoo face,
external ``dv``), ``Simulator.run`` calls the same two in a compiled loop. Neither
allocates per step: the x-order of the robots and all scratch rows live in the
simulator. Shortcuts that never change a result: the order is repaired by insertion
sort instead of rebuilt, a robot's obstacle queries see only the edges the
scenario's ``EdgeGrid`` lists for its cell, and the contact test skips robots whose
sensed clearance exceeds ``robot_radius`` plus their step length
(``tests/test_dynamics.py::test_shortcuts_of_the_step_change_nothing``).
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple, Sequence

import numba as nb
import numpy as np

from .geometry import motion_offset, path_contact, ray_crosses, seg_nearest
from .params import N_RULES, N_TERMS, N_WEIGHTS, SimConfig, as_real_array, check_memory
from .realism import (STREAM_ACCEL, STREAM_FAILURE, Percept, RealParams, flow_at, gust_step, initial_gust, normal2,
                      perceive, uniform)
from .decision import BrakeParams, _brake_kernel, _rule_dv, combine, decide, dv_limited, rule_weights  # noqa: F401 (re-exported)
from .scenarios import LayoutArrays, Scenario
from .sensing import SenseParams, Sensing, SortRows, SortedSwarm, _sense_kernel, _sort_by_x, layout_batch
from .state import Series, SeriesColumns, StateArrays, SwarmState
# the thread and load policy lives in threads.py; its names stay importable from here
from .threads import (LOAD_READING_TTL, OVERSUBSCRIPTION, PARALLEL_ENV, REBALANCE_STEPS,  # noqa: F401
                      SERIAL_BELOW, THREADS_ENV, _pool, _threads_for, episode_workers, other_runnable_threads,
                      threads_wanted)


class ActParams(NamedTuple):
    """The constants of the action kernel, by name (a numba-compatible named tuple)."""

    scale: float  # dt * gain: the factor of the decision layer's weighted sum
    dt: float  # time step (s)
    a_max: float  # acceleration limit (m/s^2)
    v_max: float  # speed limit (m/s)
    collision_distance: float  # two robots closer than this both die (m)
    robot_radius: float  # a robot whose path comes this close to an edge dies (m)
    min_speed: float  # a robot slower than this has no heading in the series (m/s)

    @classmethod
    def of(cls, config: SimConfig) -> "ActParams":
        """The action constants of ``config``."""
        c = config
        return cls(float(c.dt * c.gain), float(c.dt), float(c.a_max), float(c.v_max),
                   float(c.collision_distance), float(c.robot_radius), float(c.heading_min_speed))


@nb.njit(cache=True)
def _record(b, k, pos, vel, alive, arrived, min_speed, series):
    """Series column ``k`` of batch member ``b`` from the current state (``series``: ``SeriesColumns``)."""
    N = pos.shape[1]
    cx = 0.0
    cy = 0.0
    n = 0
    na = 0
    nr = 0
    ux = 0.0
    uy = 0.0
    nm = 0
    for i in range(N):
        if alive[b, i]:
            na += 1
        if arrived[b, i]:
            nr += 1
        if alive[b, i] and not arrived[b, i]:
            n += 1
            cx += pos[b, i, 0]
            cy += pos[b, i, 1]
            sp = math.sqrt(vel[b, i, 0] ** 2 + vel[b, i, 1] ** 2)
            if sp > min_speed:
                nm += 1
                ux += vel[b, i, 0] / sp
                uy += vel[b, i, 1] / sp
    g = 0.0
    delta = 0.0
    dev2 = 0.0
    if n > 0:
        cx /= n
        cy /= n
        delta = math.atan2(uy, ux)
        for i in range(N):
            if alive[b, i] and not arrived[b, i]:
                g += math.sqrt((pos[b, i, 0] - cx) ** 2 + (pos[b, i, 1] - cy) ** 2)
                sp = math.sqrt(vel[b, i, 0] ** 2 + vel[b, i, 1] ** 2)
                if sp > min_speed:
                    # wrapped to [-pi, pi); the modulo (slow) only where it changes something
                    dth = math.atan2(vel[b, i, 1], vel[b, i, 0]) - delta + math.pi
                    if dth < 0.0 or dth >= 2.0 * math.pi:
                        dth = dth % (2.0 * math.pi)
                    dth -= math.pi
                    dev2 += dth * dth
        g /= n
        if nm > 0:
            dev2 /= nm
    series.gamma[b, k] = g
    series.heading[b, k] = delta
    series.anisotropy[b, k] = dev2
    series.n_active[b, k] = n
    series.n_moving[b, k] = nm
    series.n_alive[b, k] = na
    series.n_arrived[b, k] = nr


@nb.njit(parallel=True, cache=True)
def _record_all(k, pos, vel, alive, arrived, min_speed, gamma, heading, anisotropy,
                n_active, n_moving, n_alive, n_arrived):
    """Series column ``k`` of every batch member (the columns in ``Series.columns()`` order)."""
    series = SeriesColumns(gamma, heading, anisotropy, n_active, n_moving, n_alive, n_arrived)
    for b in nb.prange(pos.shape[0]):
        _record(b, k, pos, vel, alive, arrived, min_speed, series)


@nb.njit(cache=True)
def _collisions(b, pos, index, xs, m, cd2, dies):
    """Mark ``dies[a]`` for every robot ``a`` closer than sqrt(cd2) to another.

    Sweep and prune over the first ``m`` robots of ``index[b]``, sorted by x (their x in
    ``xs[b]``): robot a only meets the robots whose x lies within the collision distance
    to its right, a handful instead of all m.
    """
    cd = math.sqrt(cd2)
    for ia in range(m):
        a = index[b, ia]
        xa = xs[b, ia]
        ya = pos[b, a, 1]
        for ic in range(ia + 1, m):
            dx = xs[b, ic] - xa
            if dx >= cd:
                break
            c = index[b, ic]
            dy = pos[b, c, 1] - ya
            if dx * dx + dy * dy < cd2:
                dies[a] = True
                dies[c] = True


@nb.njit(cache=True, inline="always")
def _polygon_contact(sx, sy, ex, ey, seg_a, seg_b, lo, hi, radius, end_radius2):
    """The first contact of the path ``(sx, sy) -> (ex, ey)`` with the polygon of edges ``lo:hi``.

    Returns the path fraction in [0, 1] where it first comes within ``radius`` of an edge,
    1.0 if it ends inside the polygon (even-odd test) or within ``sqrt(end_radius2)`` of an
    edge (0: no end test), else 2.0 (no contact).
    """
    t_hit = 2.0
    parity = False
    for s_ in range(lo, hi):
        ax = seg_a[s_, 0]
        ay = seg_a[s_, 1]
        bx = seg_b[s_, 0]
        by = seg_b[s_, 1]
        if end_radius2 > 0.0:
            qx, qy = seg_nearest(ex, ey, ax, ay, bx, by)
            if (ex - qx) ** 2 + (ey - qy) ** 2 < end_radius2:
                t_hit = min(t_hit, 1.0)
        t_hit = min(t_hit, path_contact(sx, sy, ex, ey, ax, ay, bx, by, radius))
        if ray_crosses(ex, ey, ax, ay, bx, by):
            parity = not parity
    if parity:
        t_hit = min(t_hit, 1.0)
    return t_hit


@nb.njit(cache=True, inline="always")
def _speed_limited(vx, vy, v_max):
    """``(vx, vy)`` scaled down to speed ``v_max`` if faster."""
    sp = math.sqrt(vx * vx + vy * vy)
    if sp > v_max:
        vx *= v_max / sp
        vy *= v_max / sp
    return vx, vy


@nb.njit(cache=True, inline="always")
def _real_velocity(b, i, k, ddx, ddy, vel, cmd, keys, P, R):
    """Robot ``i``'s new velocity under the realism options, from its limited velocity change,
    and its mean velocity over the step (what moves it).

    The change goes to the *commanded* velocity (speed-limited); the velocity follows the
    command as a first-order response, exactly: it covers the share ``R.relax`` of the gap by
    the step's end, and ``R.relax_mean`` of it on average over the step (1 = at once). Then the
    random kick of ``accel_noise`` and the speed limit again (the motors saturate), flown over
    the whole step.
    """
    cx = cmd[b, i, 0] + ddx if R.relax < 1.0 else vel[b, i, 0] + ddx
    cy = cmd[b, i, 1] + ddy if R.relax < 1.0 else vel[b, i, 1] + ddy
    cx, cy = _speed_limited(cx, cy, P.v_max)
    cmd[b, i, 0] = cx
    cmd[b, i, 1] = cy
    if R.relax < 1.0:
        vx = vel[b, i, 0] + R.relax * (cx - vel[b, i, 0])
        vy = vel[b, i, 1] + R.relax * (cy - vel[b, i, 1])
        mx = vel[b, i, 0] + R.relax_mean * (cx - vel[b, i, 0])
        my = vel[b, i, 1] + R.relax_mean * (cy - vel[b, i, 1])
    else:
        vx = mx = cx
        vy = my = cy
    if R.vel_kick_sd > 0.0:
        zx, zy = normal2(keys[b], STREAM_ACCEL, k, i)
        kx, ky = _speed_limited(vx + R.vel_kick_sd * zx, vy + R.vel_kick_sd * zy, P.v_max)
        if R.relax < 1.0:
            mx += kx - vx
            my += ky - vy
        else:
            mx = kx
            my = ky
        vx = kx
        vy = ky
    return vx, vy, mx, my


@nb.njit(cache=True, inline="always")
def _fails(b, i, k, t_now, alive, failed, death_time, vel, fail_index, fail_count, keys, R):
    """Whether robot ``i`` suffers a hardware failure at step ``k`` (realism option
    ``failure_rate``): it then stops where it is and is an obstacle from now on."""
    if not (R.on and R.fail_p > 0.0 and uniform(keys[b], STREAM_FAILURE, k, i, 0) < R.fail_p):
        return False
    alive[b, i] = False
    failed[b, i] = True
    death_time[b, i] = t_now
    vel[b, i, 0] = 0.0
    vel[b, i, 1] = 0.0
    fail_index[b, fail_count[b]] = i
    fail_count[b] += 1
    return True


@nb.njit(cache=True, inline="always")
def _move(b, i, k, lay, dv, weights, context, features, pos, vel, cmd, gust, keys, P, R, L):
    """Robot ``i``'s step: its velocity change (eq. (1)'s weighted sum of its context rule,
    or ``dv``'s), limited to ``a_max * dt``, added to its velocity (speed-limited; under the
    realism options through :func:`_real_velocity`, and the air carries it), and the move."""
    if weights.shape[0] > 0:
        ddx = _rule_dv(weights, context, features, P.scale, b, i, 0)  # Eq. (1)
        ddy = _rule_dv(weights, context, features, P.scale, b, i, 1)
    else:
        ddx = dv[b, i, 0]
        ddy = dv[b, i, 1]
    ddx, ddy = dv_limited(ddx, ddy, P.a_max * P.dt)
    if R.on:
        vx, vy, mx, my = _real_velocity(b, i, k, ddx, ddy, vel, cmd, keys, P, R)
        wx, wy = flow_at(pos[b, i, 0], pos[b, i, 1], b, lay, gust, R, L)
        vel[b, i, 0] = vx
        vel[b, i, 1] = vy
        pos[b, i, 0] += (mx + wx) * P.dt
        pos[b, i, 1] += (my + wy) * P.dt
        return
    vx, vy = _speed_limited(vel[b, i, 0] + ddx, vel[b, i, 1] + ddy, P.v_max)
    vel[b, i, 0] = vx
    vel[b, i, 1] = vy
    pos[b, i, 0] += vx * P.dt
    pos[b, i, 1] += vy * P.dt


@nb.njit(cache=True, inline="always")
def _far_from_walls(b, i, sx, sy, pos, vel, clearance, sensed_pos, P, R):
    """Whether the clearance sensed before the step proves robot ``i``'s path from ``(sx, sy)``
    reaches no edge: it exceeds ``robot_radius`` plus the step (it was outside every polygon)."""
    if R.on:
        # sensed at sensed_pos (what the robot perceived, maybe long ago): a lower bound
        # here is it minus the distance from there; the step is the real displacement
        # (the air carries the robot too)
        gap = clearance[b, i] - math.sqrt((sx - sensed_pos[b, i, 0]) ** 2 + (sy - sensed_pos[b, i, 1]) ** 2)
        step = math.sqrt((pos[b, i, 0] - sx) ** 2 + (pos[b, i, 1] - sy) ** 2)
        return gap > P.robot_radius + step + 1e-6
    step = math.sqrt(vel[b, i, 0] ** 2 + vel[b, i, 1] ** 2) * P.dt
    return clearance[b, i] > P.robot_radius + step + 1e-6


@nb.njit(cache=True, inline="always")
def _wall_contact(lay, sx, sy, px, py, P, L):
    """The first contact of the path ``(sx, sy) -> (px, py)`` with the static polygons of
    layout ``lay`` (:func:`_polygon_contact`; polygons whose bounding box the path cannot
    reach are skipped whole): a path fraction, 2.0 for none."""
    rr = P.robot_radius
    lo_x = min(px, sx) - rr
    hi_x = max(px, sx) + rr
    lo_y = min(py, sy) - rr
    hi_y = max(py, sy) + rr
    t_hit = 2.0
    for p in range(L.layout_poly[lay], L.layout_poly[lay + 1]):
        if hi_x < L.bbox[p, 0] or lo_x > L.bbox[p, 2] or hi_y < L.bbox[p, 1] or lo_y > L.bbox[p, 3]:
            continue
        t_hit = min(t_hit, _polygon_contact(sx, sy, px, py, L.seg_a, L.seg_b, L.poly_start[p],
                                            L.poly_start[p + 1], rr, rr * rr))
    return t_hit


@nb.njit(cache=True, inline="always")
def _mover_contact(m_lo, m_hi, o0, o1, sx0, sy0, px, py, P, L):
    """The first contact with the moving obstacles ``m_lo:m_hi`` of a path ``(sx0, sy0) ->
    (px, py)``, swept in each obstacle's own frame, where the robot moves from ``x0 - o(t_prev)``
    to ``pos - o(t_now)`` (``o0``, ``o1``: the offsets), so a robot dies whether it runs into
    the obstacle or the obstacle into it. No end-point test: the sweep covers the motion."""
    rr = P.robot_radius
    t_hit = 2.0
    for mp in range(m_lo, m_hi):
        sx = sx0 - o0[mp - m_lo, 0]
        sy = sy0 - o0[mp - m_lo, 1]
        ex = px - o1[mp - m_lo, 0]
        ey = py - o1[mp - m_lo, 1]
        if (max(sx, ex) + rr < L.mv_bbox[mp, 0] or min(sx, ex) - rr > L.mv_bbox[mp, 2]
                or max(sy, ey) + rr < L.mv_bbox[mp, 1] or min(sy, ey) - rr > L.mv_bbox[mp, 3]):
            continue
        t_hit = min(t_hit, _polygon_contact(sx, sy, ex, ey, L.mv_a, L.mv_b, L.mv_start[mp],
                                            L.mv_start[mp + 1], rr, 0.0))
    return t_hit


@nb.njit(cache=True, inline="always")
def _stop_at(b, i, t_hit, sx, sy, pos, dies):
    """A contact at path fraction ``t_hit`` (<= 1) kills robot ``i``; one before the step's
    end (< 1) stops it at the first contact."""
    if t_hit <= 1.0:
        dies[i] = True
        if t_hit < 1.0:
            px = pos[b, i, 0]
            py = pos[b, i, 1]
            pos[b, i, 0] = sx + t_hit * (px - sx)
            pos[b, i, 1] = sy + t_hit * (py - sy)


@nb.njit(cache=True, inline="always")
def _mover_offsets(lay, t_now, dt, L):
    """Where the moving obstacles of layout ``lay`` are at the step's start and end."""
    m_lo = L.layout_mv[lay]
    m_hi = L.layout_mv[lay + 1]
    o0 = np.empty((m_hi - m_lo, 2))
    o1 = np.empty((m_hi - m_lo, 2))
    for mp in range(m_lo, m_hi):
        ox, oy = motion_offset(L.mv_kind[mp], L.mv_par[mp], t_now - dt)
        o0[mp - m_lo, 0] = ox
        o0[mp - m_lo, 1] = oy
        ox, oy = motion_offset(L.mv_kind[mp], L.mv_par[mp], t_now)
        o1[mp - m_lo, 0] = ox
        o1[mp - m_lo, 1] = oy
    return o0, o1


@nb.njit(cache=True, inline="always")
def _hits_failed(b, i, pos, fail_index, fail_count, cd2):
    """Whether robot ``i`` ends within the collision distance of a failed robot."""
    for q in range(fail_count[b]):
        f = fail_index[b, q]
        if (pos[b, i, 0] - pos[b, f, 0]) ** 2 + (pos[b, i, 1] - pos[b, f, 1]) ** 2 < cd2:
            return True
    return False


@nb.njit(cache=True, inline="always")
def _settle(b, i, t_now, dead, tr2, lay, pos, vel, alive, arrived, death_time, arrival_time, L):
    """Robot ``i``'s fate at the step's end: it dies (``dead``) or arrives in the target
    circle (radius^2 ``tr2``); either way it stops."""
    if dead:
        alive[b, i] = False
        death_time[b, i] = t_now
    else:
        dx = pos[b, i, 0] - L.target[lay, 0]
        dy = pos[b, i, 1] - L.target[lay, 1]
        if not dx * dx + dy * dy <= tr2:
            return
        arrived[b, i] = True
        arrival_time[b, i] = t_now
    vel[b, i, 0] = 0.0
    vel[b, i, 1] = 0.0


@nb.njit(parallel=True, cache=True)
def _act_kernel(k, S, dv, weights, context, features, clearance, sensed_pos, use_clearance, order, P, R, L,
                series):
    """Step ``k`` of the action layer, with the decision layer fused in when ``weights`` has rows.

    Args:
        k: the step being taken (the series column it writes).
        S: the :class:`~flock_envs.state.StateArrays`, updated in place.
        dv: (B, N, 2) the velocity change of each robot, used when ``weights`` has no rows.
        weights: (B, N_WEIGHTS) rule weights, or (0, N_WEIGHTS): then the velocity change
            of robot i is its rule's weighted sum of ``features`` (as ``decide`` would).
        context: (B, N) int64, features: (B, N, N_TERMS, 2), clearance: (B, N): the sensing
            output (of the current positions, unless the perception options are on).
        sensed_pos: (B, N, 2) the positions the clearance was sensed at (with ``R.on``).
        use_clearance: whether ``clearance`` may skip the contact test of far robots.
        order: the :class:`~flock_envs.sensing.SortRows` (its index, count and x rows).
        P: the :class:`ActParams`; L: the :class:`~flock_envs.scenarios.LayoutArrays`.
        R: the :class:`~flock_envs.realism.RealParams`; when ``R.on``, robots may fail (and
            stop) before moving, their velocity follows the command with inertia and a random
            kick, the air carries them, and a robot that comes within the collision distance
            of a failed one dies. Otherwise none of this code runs (the ideal step, bit for bit).
        series: the :class:`~flock_envs.state.SeriesColumns`, column ``k`` written.

    A robot dies if its path over the step comes within ``robot_radius`` of an obstacle edge
    (swept, so no step jumps over an edge), ends inside a polygon, or comes within the
    collision distance of another robot (or of a failed one).
    """
    # Written arrays are bound to locals: numba 0.68's parfors drop writes made through a
    # named tuple's field inside prange (``t.b[i] = x`` is lost).
    pos = S.pos
    vel = S.vel
    alive = S.alive
    arrived = S.arrived
    failed = S.failed
    death_time = S.death_time
    arrival_time = S.arrival_time
    fail_index = S.fail_index
    fail_count = S.fail_count
    cmd = S.cmd
    gust = S.gust
    index = order.index
    count = order.count
    xs = order.x
    B, N = alive.shape
    t_now = k * P.dt
    cd2 = P.collision_distance * P.collision_distance
    for b in nb.prange(B):
        lay = L.member[b]  # the member's layout: its polygons and target
        was_active = np.empty(N, dtype=np.bool_)
        dies = np.zeros(N, dtype=np.bool_)
        x0 = np.empty(N)  # (N,) position before the step: the contact test sweeps x0 -> pos
        y0 = np.empty(N)
        if R.on and R.gust_sd > 0.0:
            gust_step(b, k, S.key, gust, R)
        for i in range(N):
            was_active[i] = alive[b, i] and not arrived[b, i]
            if was_active[i] and _fails(b, i, k, t_now, alive, failed, death_time, vel, fail_index, fail_count,
                                        S.key, R):
                was_active[i] = False
            if was_active[i]:
                x0[i] = pos[b, i, 0]
                y0[i] = pos[b, i, 1]
                _move(b, i, k, lay, dv, weights, context, features, pos, vel, cmd, gust, S.key, P, R, L)
        for i in range(N):  # static obstacles
            if was_active[i] and not (use_clearance and _far_from_walls(b, i, x0[i], y0[i], pos, vel, clearance,
                                                                        sensed_pos, P, R)):
                _stop_at(b, i, _wall_contact(lay, x0[i], y0[i], pos[b, i, 0], pos[b, i, 1], P, L),
                         x0[i], y0[i], pos, dies)
        if L.layout_mv[lay + 1] > L.layout_mv[lay]:  # moving obstacles (few: no clearance shortcut)
            o0, o1 = _mover_offsets(lay, t_now, P.dt, L)
            for i in range(N):
                if was_active[i] and not dies[i]:
                    t_hit = _mover_contact(L.layout_mv[lay], L.layout_mv[lay + 1], o0, o1, x0[i], y0[i],
                                           pos[b, i, 0], pos[b, i, 1], P, L)
                    _stop_at(b, i, t_hit, x0[i], y0[i], pos, dies)
        if cd2 > 0.0:  # robot-robot, swept in x order (last step's, re-sorted: robots moved little)
            m = _sort_by_x(b, pos, was_active, index, count, xs)
            _collisions(b, pos, index, xs, m, cd2, dies)
        tr2 = L.target_radius[lay] * L.target_radius[lay]
        for i in range(N):
            if was_active[i]:
                dead = dies[i] or (R.on and _hits_failed(b, i, pos, fail_index, fail_count, cd2))
                _settle(b, i, t_now, dead, tr2, lay, pos, vel, alive, arrived, death_time, arrival_time, L)
        _record(b, k, pos, vel, alive, arrived, P.min_speed, series)


@nb.njit(cache=True)
def _sense_step(k, dt, S, active, features, context, clearance, order, sense_params, real_params, Q, L):
    """The sensing of step ``k``'s state (``active``: its (B, N) mask; ``dt`` the time step), as every face does it.

    With ideal perception, the kernel senses the true state; otherwise it senses what
    :func:`~flock_envs.realism.perceive` makes of it, only at refresh steps (the outputs
    are held in between). Returns the step whose state was sensed, or -1 when the
    outputs were not written (held).
    """
    if not real_params.perceive:
        _sense_kernel(k * dt, k, S.pos, S.vel, active, S.pos, L, sense_params,
                      real_params, S, order, features, context, clearance)
        return k
    s = perceive(k, S.pos, S.vel, active, S.key, real_params, Q)
    if s < 0:
        return -1
    _sense_kernel(s * dt, s, Q.pos, Q.vel, Q.active, Q.own, L, sense_params,
                  real_params, S, order, features, context, clearance)
    return s


def _ensure_cached(model: str) -> None:
    """:func:`flock_envs.warmup.ensure_cached` (imported lazily: ``python -m flock_envs.warmup``
    must not find it imported)."""
    from .warmup import ensure_cached

    ensure_cached(model)


class Braking(NamedTuple):
    """The ``gflock-brake`` terms of a compiled run (kernel argument; None: eq. (1) alone)."""

    extra: np.ndarray  # (B, E) float64: the model's own parameters
    dv: np.ndarray  # (B, N, 2) float64 scratch: the velocity change of the step
    par: BrakeParams


@nb.njit(cache=True, nogil=True)
def _run_kernel(k, max_steps, weights, S, active, features, context, clearance, order,
                sense_params, act_params, real_params, Q, L, series, sampled, brake):
    """``Simulator.run`` without Python in the loop: the same two kernels, step after step.

    Steps from column ``k`` until no robot is left in any episode or ``max_steps``;
    returns the last column written. ``S`` is ``SwarmState.arrays()``, ``active`` (B, N)
    scratch, ``features, context, clearance`` the sensing arrays, ``order``
    ``SortedSwarm.rows()``, ``Q`` the :class:`~flock_envs.realism.Percept`, ``L`` the
    ``LayoutArrays``, ``series`` ``Series.columns()``, ``sampled`` (1,) int64 the step the
    last sensing read (updated), ``brake`` the :class:`Braking`: the braking kernel decides
    between sensing and acting. With ``brake`` None numba prunes that branch, so eq. (1)'s
    loop neither runs nor compiles the braking kernel.
    """
    alive = S.alive
    arrived = S.arrived
    B, N = alive.shape
    no_dv = np.zeros((0, 0, 2))
    no_weights = np.zeros((0, weights.shape[1]))
    n_active = series.n_active
    sample = sampled[0]
    # the clearance may skip far robots' contact tests (the loop starts after a checked step). A
    # run-time bool, not the literal True: numba would compile _act_kernel a second time for it
    use_clearance = k >= 0
    while k < max_steps:
        left = 0
        for b in range(B):
            left += n_active[b, k]
        if left == 0:
            break
        for b in range(B):
            for i in range(N):
                active[b, i] = alive[b, i] and not arrived[b, i]
        sensed = _sense_step(k, act_params.dt, S, active, features, context, clearance, order, sense_params,
                             real_params, Q, L)
        if sensed >= 0:
            sample = sensed
        k += 1
        sensed_pos = Q.own if real_params.perceive else S.pos
        if brake is None:
            _act_kernel(k, S, no_dv, weights, context, features, clearance, sensed_pos, use_clearance, order, act_params,
                        real_params, L, series)
        else:
            _brake_kernel(weights, brake.extra, S, Q, order, L, brake.par, real_params, sample,
                          sample * act_params.dt, context, features, brake.dv)
            _act_kernel(k, S, brake.dv, no_weights, context, features, clearance, sensed_pos, use_clearance, order,
                        act_params, real_params, L, series)
    sampled[0] = sample
    return k


def validate_dv(dv: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Check an externally supplied velocity change; name the first bad entry.

    Only real numbers are accepted (no strings, booleans, complex or masked arrays).
    """
    arr = as_real_array(dv, name="velocity change")
    if arr.shape != shape:
        raise ValueError(f"velocity change must have shape {shape}, got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(x) for x in np.argwhere(bad)[0])
        raise ValueError(f"velocity change at index {where} is {float(arr[where])} (must be finite)")
    return np.ascontiguousarray(arr)


#: Steps the per-step series hold at first; they double (up to the time limit) when an
#: episode goes on longer, so their memory follows the steps really taken.
SERIES_CHUNK = 1024
#: Bytes per robot of the state, the sensing output (twice: scratch and one handed out),
#: the x-order and the kernels' scratch rows: the fixed part of a simulation's memory.
BYTES_PER_ROBOT = 440
#: Bytes per robot and step of perception history (realism options latency/noise/hold):
#: position and velocity (4 float64) and the active flag.
PERCEPT_BYTES_PER_ROBOT_STEP = 4 * 8 + 1 + 2 * 8  # + the own fix, counted per step: an upper bound
#: Bytes per robot and step of a recorded trajectory: position (2 float64), alive, arrived.
TRAJECTORY_BYTES_PER_ROBOT_STEP = 2 * 8 + 2


def memory_estimate(batch_size: int, n_agents: int, steps: int, record_trajectory: bool = False) -> int:
    """Bytes a simulation of ``batch_size x n_agents`` robots needs to keep ``steps`` steps.

    The fixed part (state, scratch) plus ``steps + 1`` series columns, plus, when the
    trajectory is recorded, ``T x B x N`` positions and flags (``T = steps + 1``).
    """
    robots = batch_size * n_agents
    total = robots * BYTES_PER_ROBOT + (steps + 1) * batch_size * Series.BYTES_PER_COLUMN
    if record_trajectory:
        total += (steps + 1) * robots * TRAJECTORY_BYTES_PER_ROBOT_STEP
    return total


def _copy_sensing(src: Sensing, dst: Sensing | None) -> Sensing:
    """Copy ``src`` into ``dst`` (a fresh Sensing when None); returns ``dst``."""
    if dst is None:
        return Sensing(src.features.copy(), src.context.copy(), src.clearance.copy())
    np.copyto(dst.features, src.features)
    np.copyto(dst.context, src.context)
    np.copyto(dst.clearance, src.clearance)
    return dst


# Typed placeholders for the arguments a step does not use (one compiled signature).
_NO_CLEARANCE = np.zeros((0, 0))
_NO_DV = np.zeros((0, 0, 2))
_NO_WEIGHTS = np.zeros((0, N_WEIGHTS))
_NO_FEATURES = np.zeros((0, 0, N_TERMS, 2))
_NO_CONTEXT = np.zeros((0, 0), dtype=np.int64)


class Simulator:
    """Steps a batch of episodes of one scenario; the engine behind every face.

    Args:
        scenario: the arena of every episode, or a sequence of ``B`` arenas (one per batch
            member, e.g. from :func:`~flock_envs.scenarios.resolve_layouts`).
        config: physical constants.
        state: the initial batched state.
        record_trajectory: keep every position (for traces and GIFs).

    Attributes:
        scenario: the arena of batch member 0.
        layouts: ``(B,)`` tuple, the arena of each batch member.
        state: the batched state, advanced in place.
        series: the per-step order-parameter series (column k = after k steps); they start
            with ``SERIES_CHUNK`` steps and double as the episode goes on (the compiled loop
            runs chunk by chunk), so memory follows the steps taken, within
            ``flock_envs.params.memory_limit()`` (else :class:`~flock_envs.params.MemoryLimitError`).
        max_steps: the truncation step, ``config.max_steps``.
        trajectory: ``(pos, alive, arrived)`` per step when recorded, else None.
    """

    def __init__(self, scenario: Scenario | Sequence[Scenario], config: SimConfig, state: SwarmState,
                 record_trajectory: bool = False):
        _ensure_cached("gflock")  # a fresh cache: compiled in a child process, loaded here
        if isinstance(scenario, Scenario):
            layouts = (scenario,) * state.batch_size
        else:
            layouts = tuple(scenario)
            if len(layouts) != state.batch_size:
                raise ValueError(f"Simulator: {len(layouts)} layouts for a batch of {state.batch_size}")
            for b, sc in enumerate(layouts):
                if not isinstance(sc, Scenario):
                    raise TypeError(f"Simulator: layout {b} is a {type(sc).__name__}, not a Scenario")
        self.layouts = layouts
        self.scenario = layouts[0]
        self.layout_batch = layout_batch(layouts, state.batch_size, config)
        self.config = config
        self.state = state
        self.max_steps = config.max_steps
        B, N = state.batch_size, state.n_agents
        shape = f"{B} episode(s) x {N} robot(s)"
        if record_trajectory:  # every step is kept: the worst case must fit at once
            check_memory(f"recording the trajectory of {shape} for up to {self.max_steps} steps "
                         f"(T x B x N x 2 floats and 2 flags)",
                         memory_estimate(B, N, self.max_steps, record_trajectory=True))
        self._real_params = RealParams.of(config, flows=len(self.layout_batch.flow_par) > 0)
        history = self._real_params.lag + self._real_params.comm_lag + 1 if self._real_params.perceive else 0
        first = min(self.max_steps, SERIES_CHUNK)
        check_memory(f"simulating {shape}" + (f" with {history} steps of perception history" if history else ""),
                     memory_estimate(B, N, first) + history * B * N * PERCEPT_BYTES_PER_ROBOT_STEP)
        self.series = Series.empty(B, first)
        self.trajectory: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = \
            [] if record_trajectory else None
        self._sensing: Sensing | None = None  # what sensing() returned for this step
        self._scratch: Sensing | None = None  # arrays reused by steps nobody sensed from outside
        self._order = SortedSwarm.empty(state.batch_size, state.n_agents)
        self._layout_arrays = LayoutArrays.of(self.layout_batch)
        self._sense_params = SenseParams.of(config)
        self._act_params = ActParams.of(config)
        self._percept = Percept.empty(B, N, self._real_params)
        self._held: Sensing | None = None  # the last refresh's sensing, while perception is held
        if state.steps == 0 and self._real_params.gust_sd > 0:
            state.gust[:] = initial_gust(state.key, self._real_params)
        # Robots are known to be outside every polygon once one step checked them all;
        # from then on the clearance may let the action layer skip the contact test.
        self._checked_outside = False
        self._sensed_step = 0  # the step whose state the last sensing read (the perception's age)
        self._record(0)

    def _record(self, k: int) -> None:
        s, se = self.state, self.series
        if k == 0:
            _record_all(0, s.pos, s.vel, s.alive, s.arrived, self.config.heading_min_speed, *se.columns())
        se.length = k + 1
        if self.trajectory is not None:
            self.trajectory.append((s.pos.copy(), s.alive.copy(), s.arrived.copy()))

    @property
    def truncated(self) -> bool:
        return self.state.steps >= self.max_steps

    @property
    def done(self) -> bool:
        return bool(self.state.finished.all()) or self.truncated

    def sensing(self) -> Sensing:
        """Sensing-layer output for the current state (cached until the next step)."""
        if self._sensing is None:
            with _threads_for(self.state.batch_size * self.state.n_agents):
                self._sensing = self._sense(None)
        return self._sensing

    def _scratch_sensing(self) -> Sensing:
        """Sensing arrays reused by every step whose sensing nobody asked for."""
        if self._scratch is None:
            self._scratch = Sensing.empty(self.state.batch_size, self.state.n_agents)
        return self._scratch

    def _sense(self, out: Sensing | None) -> Sensing:
        """The sensing layer into ``out`` (the caller has set the thread count).

        The same compiled :func:`_sense_step` as the compiled loop's: the true state, or
        what the robots perceive of it (held between refreshes).
        """
        s = self.state
        if out is None:
            out = Sensing.empty(s.batch_size, s.n_agents)
        sensed = _sense_step(s.steps, self.config.dt, s.arrays(), s.active, out.features, out.context,
                             out.clearance, self._order.rows(), self._sense_params, self._real_params,
                             self._percept, self._layout_arrays)
        written = sensed >= 0
        if written:
            self._sensed_step = sensed
        if self._real_params.period > 1:  # perception is held between refreshes
            if written:
                self._held = _copy_sensing(out, self._held)
            else:
                _copy_sensing(self._held, out)
        return out

    def step(self, weights: np.ndarray | None = None, dv: np.ndarray | None = None) -> None:
        """Advance every episode by ``dt``: with rule ``weights (B, 20)`` or a raw ``dv (B, N, 2)``."""
        if (weights is None) == (dv is None):
            raise ValueError("step needs exactly one of weights or dv")
        if weights is not None:
            weights = self._rule_weights(weights)
        else:
            dv = validate_dv(dv, (self.state.batch_size, self.state.n_agents, 2))
        with _threads_for(self.state.batch_size * self.state.n_agents):
            self._advance(weights, dv)

    def run(self, weights: np.ndarray, extra: np.ndarray | None = None) -> None:
        """Fly every episode to its end with per-episode rule weights ``(B, 20)``.

        Exactly a loop of ``step(weights)``; unless a trajectory is recorded, the loop
        itself runs compiled (``_run_kernel``) after a first step from Python.

        Args:
            weights: ``(B, 20)`` eq. (1)'s weights.
            extra: ``(B, E)`` the own parameters of the ``gflock-brake`` rule model
                (:mod:`flock_envs.models`): its braking terms join eq. (1) in the same compiled
                loop, exactly as :meth:`fly` would fly them step by step. None: eq. (1) alone.
        """
        weights = self._rule_weights(weights)
        s, se = self.state, self.series
        braking = None
        if extra is not None:
            _ensure_cached("gflock-brake")
            braking = Braking(np.ascontiguousarray(extra, dtype=np.float64), np.empty((s.batch_size, s.n_agents, 2)),
                              BrakeParams.of(self.config))
        with _threads_for(s.batch_size * s.n_agents):
            while not self.done and (self.trajectory is not None or not self._checked_outside):
                if extra is None:
                    self._advance(weights, None)
                    continue
                if self._sensing is None:
                    self._sensing = self._sense(self._scratch_sensing())
                self._brake(weights, braking.extra, self._sensing, braking.dv)
                self._advance(None, braking.dv)
            if self.done:
                return
            out = self._scratch_sensing()
            if self._held is not None:  # the compiled loop holds perception in its own arrays
                _copy_sensing(self._held, out)
            active = np.empty(s.alive.shape, dtype=np.bool_)
            workers = episode_workers(s.batch_size, s.batch_size * s.n_agents)
            # With workers > 1, the episodes still flying are cut into one contiguous group per
            # worker, each flown by the compiled loop on one thread of a pool, for REBALANCE_STEPS
            # steps at a time: then cut again, so that no worker idles while another has episodes
            # left (episodes differ in length). Otherwise one group, the whole batch, on numba's
            # threads. See episode_workers.
            chunk = REBALANCE_STEPS if workers > 1 else self.max_steps
            last = np.full(s.batch_size, s.steps)  # (B,) last series column written per episode
            k0 = s.steps
            while True:  # chunk by chunk: the series grow in between
                self._reserve(k0 + 1)
                limit = min(self.max_steps, se.capacity - 1, k0 + chunk)
                if workers > 1:
                    flying = np.flatnonzero(se.n_active[:, k0] > 0)
                    if not len(flying):  # the last episodes stopped at the previous chunk's last step
                        break
                    groups = [(int(g[0]), int(g[-1]) + 1) for g in np.array_split(flying, min(workers, len(flying)))]
                else:
                    groups = [(0, s.batch_size)]
                fly = functools.partial(self._fly_rows, k0, limit, weights, active, out, workers > 1, braking)
                # always on the pool when there are workers (even for one group): only its threads
                # are set to one numba thread, never the caller's
                flown = list(_pool(workers).map(fly, groups)) if workers > 1 else [fly(groups[0])]
                done = [k for k, _ in flown]
                for (lo, hi), k in zip(groups, done):
                    last[lo:hi] = k
                # the step the perception was last read at (the packet-loss counter of the braking
                # terms under sense_period): the next chunk starts from it, as one group would
                self._sensed_step = max(sample for _, sample in flown)
                if not done or max(done) < limit or limit >= self.max_steps:  # every robot stopped, or the time limit
                    break
                k0 = limit
            k = int(last.max())
            for b in np.flatnonzero(last < k):  # episodes that stopped early keep their final counts
                for name in ("n_alive", "n_arrived"):
                    column = getattr(se, name)
                    column[b, last[b] + 1:k + 1] = column[b, last[b]]
            s.steps = k
            se.length = k + 1
            self._sensing = None
            if self._held is not None:
                self._held = _copy_sensing(out, self._held)

    def fly(self, model: Any, weights: np.ndarray, extra: np.ndarray) -> None:
        """Fly every episode to its end under a rule model that decides outside eq. (1)'s loop.

        Every step senses, asks ``model.velocity_change(self, sensing, weights, extra)`` for the
        ``(B, N, 2)`` velocity change (see :class:`~flock_envs.models.RuleModel`) and applies it
        with the action layer, exactly as ``step(dv=...)`` would.

        Args:
            model: a :class:`~flock_envs.models.RuleModel`.
            weights: ``(B, 20)`` the rule weights; extra: ``(B, E)`` the model's own parameters.
        """
        if getattr(model, "compiled", False):  # gflock-brake: its terms run in the compiled loop
            self.run(weights, extra)
            return
        weights = self._rule_weights(weights)
        extra = np.ascontiguousarray(extra, dtype=np.float64)
        shape = (self.state.batch_size, self.state.n_agents, 2)
        with _threads_for(self.state.batch_size * self.state.n_agents):
            while not self.done:
                if self._sensing is None:
                    self._sensing = self._sense(self._scratch_sensing())
                dv = model.velocity_change(self, self._sensing, weights, extra)
                # a user's model is checked at every step (NaN, shape); the shipped ones are finite by construction
                self._advance(None, dv if getattr(model, "finite_by_construction", False) else validate_dv(dv, shape))

    def perceived(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """What the last sensing read: ``(pos, vel, active, own, own_is_newer)``.

        ``pos, vel`` ``(B, N, 2)`` and ``active`` ``(B, N)`` are the (perceived) neighbour states,
        ``own`` each robot's own position fix, newer than ``pos`` when ``comm_delay`` is on.
        """
        if not self._real_params.perceive:
            s = self.state
            return s.pos, s.vel, s.active, s.pos, False
        q = self._percept
        return q.pos, q.vel, q.active, q.own, self._real_params.comm_lag > 0

    def brake(self, weights: np.ndarray, extra: np.ndarray, sensing: Sensing, dv: np.ndarray) -> None:
        """``gflock-brake``'s velocity change of this step into ``dv`` ``(B, N, 2)`` (from ``sensing``, this step's)."""
        _ensure_cached("gflock-brake")
        with _threads_for(self.state.batch_size * self.state.n_agents):
            self._brake(weights, extra, sensing, dv)

    def _brake(self, weights: np.ndarray, extra: np.ndarray, sensing: Sensing, dv: np.ndarray) -> None:
        _brake_kernel(weights, extra, self.state.arrays(), self._percept, self._order.rows(), self._layout_arrays,
                      BrakeParams.of(self.config), self._real_params, self._sensed_step,
                      self._sensed_step * self.config.dt, sensing.context, sensing.features, dv)

    def sensed_step(self) -> int:
        """The step whose state the last sensing read (its packet-loss counter; its time is this * dt)."""
        return self._sensed_step

    def sorted_rows(self) -> SortRows:
        """The x-sorted rows and neighbour windows of the last sensing (kernel argument)."""
        return self._order.rows()

    def layout_arrays(self) -> LayoutArrays:
        """The layout arrays of the batch (kernel argument)."""
        return self._layout_arrays

    def real_params(self) -> RealParams:
        """The realism constants (kernel argument)."""
        return self._real_params

    def _fly_rows(self, k0: int, limit: int, weights: np.ndarray, active: np.ndarray, out: Sensing,
                  on_pool: bool, braking: "Braking | None", rows: tuple[int, int]) -> tuple[int, int]:
        """The compiled loop over episodes ``lo:hi`` from column ``k0`` to ``limit``; returns its last
        column and the step its last sensing read.

        Every argument is the slice of the episodes (contiguous views): the episodes of a
        batch never interact, so a group flies exactly as it would in the whole batch.
        ``on_pool``: called on a thread of the pool, which then runs the group alone.
        """
        lo, hi = rows
        s = self.state
        if on_pool:
            nb.set_num_threads(1)  # numba's thread count is per thread: the caller's is untouched
        r = slice(lo, hi)
        brake = None if braking is None else braking._replace(extra=braking.extra[r], dv=braking.dv[r])
        sampled = np.array([self._sensed_step], dtype=np.int64)
        k = _run_kernel(k0, limit, weights[r], StateArrays(*(a[r] for a in s.arrays())), active[r],
                        out.features[r], out.context[r], out.clearance[r],
                        SortRows(*(a[r] for a in self._order.rows())), self._sense_params, self._act_params,
                        self._real_params, self._percept.rows(lo, hi),
                        self._layout_arrays._replace(member=self._layout_arrays.member[r]),
                        SeriesColumns(*(a[r] for a in self.series.columns())), sampled, brake)
        return k, int(sampled[0])

    def _reserve(self, steps: int) -> None:
        """Grow the series (doubling, up to the time limit) so that step ``steps`` fits."""
        se = self.series
        if steps < se.capacity:
            return
        columns = min(self.max_steps + 1, max(2 * se.capacity - 1, steps + 1))
        B, N = self.state.batch_size, self.state.n_agents
        check_memory(f"keeping {columns - 1} steps of the series of {B} episode(s) x {N} robot(s)",
                     memory_estimate(B, N, columns - 1))
        se.grow(columns)

    def _rule_weights(self, weights: np.ndarray) -> np.ndarray:
        arr = np.ascontiguousarray(weights, dtype=np.float64)
        if arr.shape != (self.state.batch_size, N_RULES * N_TERMS):
            raise ValueError(f"weights must have shape {(self.state.batch_size, N_RULES * N_TERMS)}, "
                             f"got {arr.shape}")
        return arr

    def _advance(self, weights: np.ndarray | None, dv: np.ndarray | None) -> None:
        """One step (the caller has set the thread count and checked the arguments)."""
        if self.truncated:
            raise RuntimeError(f"episode already truncated at {self.max_steps} steps")
        s, o = self.state, self._order
        k = s.steps + 1
        self._reserve(k)
        if self._sensing is None and self._real_params.perceive:
            # the perception history must see every step, even when nobody senses from outside
            self._sensing = self._sense(self._scratch_sensing())
        if dv is None:  # decide inside the action kernel
            sensing = self._sensing
            if sensing is None:  # nobody looked at this step's sensing: reuse scratch arrays
                sensing = self._sense(self._scratch_sensing())
            dv = _NO_DV
        else:
            sensing = self._sensing
            weights = _NO_WEIGHTS
        # the clearance describes the current positions only if they were sensed
        use_clearance = sensing is not None and self._checked_outside
        features, context, clearance = (sensing.features, sensing.context, sensing.clearance) \
            if sensing is not None else (_NO_FEATURES, _NO_CONTEXT, _NO_CLEARANCE)
        sensed_pos = self._percept.own if self._real_params.perceive else s.pos
        _act_kernel(k, s.arrays(), dv, weights, context, features, clearance, sensed_pos, use_clearance, o.rows(),
                    self._act_params, self._real_params, self._layout_arrays, self.series.columns())
        self._checked_outside = True
        s.steps = k
        self._sensing = None
        self._record(k)
