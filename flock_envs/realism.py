"""Realism options: imperfect perception, actuation and environment, and hardware failures.

The ideal robot of the paper senses the exact state of its neighbours at the current step
and never fails. ``SimConfig``'s realism options (all off by default) make it a robotsim-like
unit (Vasarhelyi et al.): see the README, "Realism options", for the model of each.

* perception: :func:`perceive` turns the true state into what the robots perceive: the state
  of ``latency_steps`` ago, refreshed every ``sense_period_steps`` (held in between), with a
  Gaussian error on each robot's position and velocity fix (a GPS reading, which the robot
  uses for itself and broadcasts: every neighbour perceives the same error); neighbours
  beyond ``comm_range`` or whose message is lost (``packet_loss``) are left out by the
  sensing kernel (:func:`link_kept`);
* actuation and environment (in the action kernel): inertia (``relaxation_time``), a random
  acceleration (``accel_noise``), wind with gusts and the scenario's flow channels
  (:func:`flow_at`), hardware failures (``failure_rate``).

Random numbers: every draw is a pure function of the episode's key (drawn from the
episode's own ``np.random.Generator`` when it is spawned), a stream, the step and the
robot (a counter-based generator, splitmix64). So the same seed gives the same episode,
an episode flown in a batch is bit for bit the one flown alone, and the compiled loops
never call back into Python for random numbers.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from .params import SimConfig

# Streams of the counter-based generator: one per kind of draw, so no two draws share a counter.
STREAM_POSITION = 1
STREAM_VELOCITY = 2
STREAM_LINK = 3
STREAM_ACCEL = 4
STREAM_GUST = 5
STREAM_FAILURE = 6

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # odd constants of splitmix64
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_TO_UNIT = 2.0 ** -53


class RealParams(NamedTuple):
    """The realism constants of the kernels, by name (a numba-compatible named tuple)."""

    on: bool  # any option on, or a flow channel in a layout: the realism branches run
    perceive: bool  # perception is not the exact current state (noise, latency or hold)
    pos_sd: float  # position fix error sd, per axis (m)
    vel_sd: float  # velocity fix error sd, per axis (m/s)
    lag: int  # latency in steps (the whole perception, own fix included)
    comm_lag: int  # comm_delay in steps (the neighbours only, on top of lag)
    reckon: float  # delay_compensation * comm_delay: how far ahead (s) late messages are extrapolated
    period: int  # refresh period in steps (>= 1)
    links: bool  # comm range or packet loss filter the neighbours
    comm2: float  # comm_range^2 (m^2); inf = unlimited
    loss: float  # packet loss chance at the reference distance
    loss_ref2: float  # reference distance^2 of the loss law (m^2)
    vel_kick_sd: float  # accel_noise * dt: the velocity kick of one step, sd per axis (m/s)
    wind_x: float  # mean wind (m/s)
    wind_y: float
    gust_sd: float  # stationary sd of the gust, per axis (m/s)
    gust_decay: float  # exp(-dt / wind_gust_time): the gust's memory over one step
    relax: float  # 1 - exp(-dt / relaxation_time): the share of the command reached per step; 1 = at once
    relax_mean: float  # 1 - relaxation_time / dt * relax: that share's mean over the step (the move); 1 = at once
    fail_p: float  # 1 - exp(-failure_rate * dt): the chance a robot fails during one step
    fail_block: float  # collision_distance: a failed robot blocks a line of sight, or kills, this close (m)

    @classmethod
    def of(cls, config: SimConfig, flows: bool = False) -> "RealParams":
        """The realism constants of ``config`` (``flows``: some layout has flow channels)."""
        c = config
        ref = c.comm_range if c.comm_range > 0 else c.r_attraction
        return cls(
            on=bool(flows or not c.ideal), perceive=not c.fixes_exact,
            pos_sd=float(c.position_noise), vel_sd=float(c.velocity_noise), lag=int(c.latency_steps),
            comm_lag=int(c.comm_delay_steps), reckon=float(c.delay_compensation * c.comm_delay_steps * c.dt),
            period=int(c.sense_period_steps), links=bool(c.comm_range > 0 or c.packet_loss > 0),
            comm2=float(c.comm_range ** 2) if c.comm_range > 0 else math.inf, loss=float(c.packet_loss),
            loss_ref2=float(max(ref, 1e-9) ** 2), vel_kick_sd=float(c.accel_noise * c.dt),
            wind_x=float(c.wind_speed * math.cos(c.wind_angle)), wind_y=float(c.wind_speed * math.sin(c.wind_angle)),
            gust_sd=float(c.wind_gust), gust_decay=float(math.exp(-c.dt / c.wind_gust_time)),
            relax=float(-math.expm1(-c.dt / c.relaxation_time)) if c.relaxation_time > 0 else 1.0,
            relax_mean=float(1.0 + c.relaxation_time / c.dt * math.expm1(-c.dt / c.relaxation_time))
            if c.relaxation_time > 0 else 1.0,
            fail_p=float(-math.expm1(-c.failure_rate * c.dt)), fail_block=float(c.collision_distance))


class Percept(NamedTuple):
    """What the robots perceive, and the recent true states it is taken from (kernel argument).

    With ideal perception every array has a zero-length first axis (unused).
    """

    # batch first, so that a range of episodes is a contiguous slice (Simulator.run's groups)
    hist_pos: np.ndarray  # (B, H, N, 2) float64: true positions of the last H = lag + 1 steps (ring)
    hist_vel: np.ndarray  # (B, H, N, 2) float64
    hist_active: np.ndarray  # (B, H, N) bool
    pos: np.ndarray  # (B, N, 2) float64: the perceived positions ...
    vel: np.ndarray  # (B, N, 2) float64: ... velocities ...
    active: np.ndarray  # (B, N) bool: ... and who is in the flock, as the neighbours see it
    own: np.ndarray  # (B, N, 2) float64: each robot's own position fix (later than pos with comm_delay) ...
    own_vel: np.ndarray  # (B, N, 2) float64: ... and its own velocity fix (later than vel with comm_delay)

    @classmethod
    def empty(cls, batch_size: int, n_agents: int, params: RealParams) -> "Percept":
        """Buffers for a batch (zero-length when perception is ideal)."""
        H = params.lag + params.comm_lag + 1 if params.perceive else 0
        B, N = (batch_size, n_agents) if params.perceive else (0, 0)
        return cls(np.zeros((B, H, N, 2)), np.zeros((B, H, N, 2)), np.zeros((B, H, N), dtype=np.bool_),
                   np.zeros((B, N, 2)), np.zeros((B, N, 2)), np.zeros((B, N), dtype=np.bool_), np.zeros((B, N, 2)),
                   np.zeros((B, N, 2)))

    def rows(self, lo: int, hi: int) -> "Percept":
        """The buffers of episodes ``lo:hi`` (views; the whole batch when perception is ideal)."""
        return self if len(self.pos) == 0 else Percept(*(a[lo:hi] for a in self))


def episode_keys(rngs) -> np.ndarray:
    """``(B,)`` uint64 keys of the counter-based generator, one draw from each episode's generator."""
    return np.array([int(rng.integers(0, 2 ** 63)) for rng in rngs], dtype=np.uint64)


@nb.njit(cache=True, inline="always")
def _mix(x):
    """The splitmix64 finaliser (a bijection of uint64 with good avalanche)."""
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


@nb.njit(cache=True, inline="always")
def uniform(key, stream, step, i, j):
    """A uniform number in [0, 1), a pure function of ``(key, stream, step, i, j)`` (ints >= 0)."""
    h = _mix(key ^ _mix(np.uint64(stream) * _GOLDEN + np.uint64(step)))
    h = _mix(h ^ _mix(np.uint64(i) * _GOLDEN + np.uint64(j)))
    return float(h >> _S11) * _TO_UNIT


@nb.njit(cache=True, inline="always")
def normal2(key, stream, step, i):
    """Two independent standard normal numbers for robot ``i`` (Box-Muller on two uniforms)."""
    u1 = 1.0 - uniform(key, stream, step, i, 0)  # in (0, 1]: the log is finite
    u2 = uniform(key, stream, step, i, 1)
    r = math.sqrt(-2.0 * math.log(u1))
    return r * math.cos(2.0 * math.pi * u2), r * math.sin(2.0 * math.pi * u2)


@nb.njit(cache=True, inline="always")
def link_kept(key, sample, i, j, rsq, R):
    """Whether robot ``i`` perceives neighbour ``j`` at squared distance ``rsq`` at refresh ``sample``.

    Beyond ``comm_range`` never; else its message is lost with chance
    ``min(1, packet_loss * rsq / reference^2)`` (free-space loss grows with distance squared).
    """
    if rsq >= R.comm2:
        return False
    if R.loss <= 0.0:
        return True
    return uniform(key, STREAM_LINK, sample, i, j) >= min(1.0, R.loss * rsq / R.loss_ref2)


@nb.njit(cache=True, inline="always")
def _fix(hist_pos, hist_vel, b, slot, s, i, key, R):
    """Robot ``i``'s position and velocity fix taken at step ``s`` (ring slot ``slot``): the truth plus its error."""
    px = hist_pos[b, slot, i, 0]
    py = hist_pos[b, slot, i, 1]
    vx = hist_vel[b, slot, i, 0]
    vy = hist_vel[b, slot, i, 1]
    if R.pos_sd > 0.0:
        zx, zy = normal2(key, STREAM_POSITION, s, i)
        px += R.pos_sd * zx
        py += R.pos_sd * zy
    if R.vel_sd > 0.0:
        zx, zy = normal2(key, STREAM_VELOCITY, s, i)
        vx += R.vel_sd * zx
        vy += R.vel_sd * zy
    return px, py, vx, vy


@nb.njit(parallel=True, cache=True)
def perceive(k, pos, vel, active, keys, R, Q):
    """Record the true state of step ``k`` and, at a refresh, update the perception ``Q``.

    A robot's own fix is the one taken at ``s = max(0, k - lag)``; what it perceives of its
    neighbours are their fixes (the same errors: they broadcast them) of ``max(0, s - comm_lag)``.

    Args:
        k: the step whose state ``pos, vel, active`` ((B, N, 2), (B, N, 2), (B, N)) is.
        keys: (B,) uint64 episode keys; R: :class:`RealParams`; Q: :class:`Percept` (in place).

    Returns:
        The own-fix step ``s`` that ``Q`` now shows, or -1 when ``k`` is not a refresh step
        (``Q`` is held, and so should be whatever was sensed from it).
    """
    hist_pos = Q.hist_pos
    hist_vel = Q.hist_vel
    hist_active = Q.hist_active
    q_pos = Q.pos
    q_vel = Q.vel
    q_active = Q.active
    q_own = Q.own
    q_own_vel = Q.own_vel
    B, N = active.shape
    H = hist_pos.shape[1]
    slot = k % H
    for b in nb.prange(B):
        for i in range(N):
            hist_active[b, slot, i] = active[b, i]
            if active[b, i]:  # a robot out of the flock is never perceived again: no state kept
                hist_pos[b, slot, i, 0] = pos[b, i, 0]
                hist_pos[b, slot, i, 1] = pos[b, i, 1]
                hist_vel[b, slot, i, 0] = vel[b, i, 0]
                hist_vel[b, slot, i, 1] = vel[b, i, 1]
    if k % R.period != 0:
        return -1
    s = max(0, k - R.lag)
    s_nb = max(0, s - R.comm_lag)
    for b in nb.prange(B):
        key = keys[b]
        for i in range(N):
            q_active[b, i] = hist_active[b, s_nb % H, i]
            if not q_active[b, i]:  # out of the flock then, so now too: nobody perceives it, it does not act
                continue
            px, py, vx, vy = _fix(hist_pos, hist_vel, b, s_nb % H, s_nb, i, key, R)
            q_pos[b, i, 0] = px + R.reckon * vx  # dead reckoning over the message's age (0: none)
            q_pos[b, i, 1] = py + R.reckon * vy
            q_vel[b, i, 0] = vx
            q_vel[b, i, 1] = vy
            if R.comm_lag > 0:
                px, py, vx, vy = _fix(hist_pos, hist_vel, b, s % H, s, i, key, R)
            q_own[b, i, 0] = px
            q_own[b, i, 1] = py
            q_own_vel[b, i, 0] = vx
            q_own_vel[b, i, 1] = vy
    return s


@nb.njit(cache=True, inline="always")
def flow_at(x, y, b, lay, gust, R, L):
    """The air velocity at ``(x, y)`` in episode ``b`` (layout ``lay``): wind + gust + flow channels."""
    wx = R.wind_x + gust[b, 0]
    wy = R.wind_y + gust[b, 1]
    for f in range(L.layout_flow[lay], L.layout_flow[lay + 1]):
        # a channel: the strip within half_width of the line through (px, py) along (ux, uy),
        # flowing along it at speed
        px = L.flow_par[f, 0]
        py = L.flow_par[f, 1]
        ux = L.flow_par[f, 2]
        uy = L.flow_par[f, 3]
        across = (x - px) * -uy + (y - py) * ux
        if abs(across) <= L.flow_par[f, 4]:
            wx += L.flow_par[f, 5] * ux
            wy += L.flow_par[f, 5] * uy
    return wx, wy


@nb.njit(cache=True, inline="always")
def gust_step(b, k, keys, gust, R):
    """Advance episode ``b``'s gust (an Ornstein-Uhlenbeck process, stationary sd ``gust_sd``) to step ``k``."""
    kick = R.gust_sd * math.sqrt(max(0.0, 1.0 - R.gust_decay * R.gust_decay))
    zx, zy = normal2(keys[b], STREAM_GUST, k, 0)
    gust[b, 0] = R.gust_decay * gust[b, 0] + kick * zx
    gust[b, 1] = R.gust_decay * gust[b, 1] + kick * zy


def initial_gust(keys: np.ndarray, params: RealParams) -> np.ndarray:
    """``(B, 2)``: each episode's gust at step 0, drawn from the stationary distribution."""
    out = np.zeros((len(keys), 2))
    if params.gust_sd > 0:
        for b, key in enumerate(keys):
            out[b] = params.gust_sd * np.array(_normal2_py(key, STREAM_GUST, 0, 1))  # robot 1: not a step's draw
    return out


@nb.njit(cache=True)
def _normal2_py(key, stream, step, i):
    return normal2(key, stream, step, i)
