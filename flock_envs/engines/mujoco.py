"""The swarm in MuJoCo: every robot's :class:`~flock_envs.RobotController` flown on an independent physics engine.

A check of how much of a rule set's success comes from our kinematic simulator's
simplifications (velocity changes at once within ``a_max``, exact geometry, our contact
rule). The world is built from any :class:`~flock_envs.Scenario`:

* every static polygon edge is a thin box geom lying along the edge, inside the polygon
  (its outer face on the edge); every moving obstacle is a mocap body carrying the same
  boxes, moved to where it is at every physics step;
* every robot is a sphere of radius ``robot_radius`` and mass ``mass`` on two slide joints
  (x, y: planar, no gravity) with linear damping ``mass * drag`` (air or rolling drag);
* its actuator is a force on each joint, set at every physics step by a velocity loop
  tracking the commanded velocity: ``F = mass * ((v_cmd - v) / tau + drag * v)`` (the
  drag term is the robot's feed-forward of its own drag), with ``|F| <= mass * a_max``;
  ``tau = relaxation_time`` where that is set (a first-order response with that time
  constant), else ``track_time``.

The realism options of the environment and the hardware, modelled independently of ours:

* wind (``wind_speed`` at ``wind_angle``, gusts ``wind_gust`` / ``wind_gust_time``): the air
  moves at ``w = wind + gust`` (the gust: :class:`Gust`, the same Ornstein-Uhlenbeck law as ours,
  from its own stream of the episode seed); the robot's drag acts on its velocity relative to
  the air, ``-mass * drag * (v - w)`` (the joint damping plus an applied force
  ``mass * drag * w``), while its velocity loop measures its ground velocity and feeds forward
  only ``mass * drag * v``: the wind is a force its loop fights. (Ours: the air carries the robot,
  ground velocity = own velocity + wind, a robot that holds its air speed.) With no drag
  (``drag = 0``) the air cannot push the robot at all;
* ``latency``: the velocity change the controller decides at control step ``k`` reaches the
  actuator at step ``k + latency_steps`` (until then it gets none: it keeps its command); the
  controller itself senses the current state. (Ours: the whole perception is that late; in the
  feedback loop both are the same delay.)
* ``failure_rate``: at every control step each active robot fails with chance
  ``1 - exp(-failure_rate * dt)`` (its own stream of the episode seed), before it acts: it stops
  where it is (held there), counts as dead (``failure_rate`` metric), and is an obstacle from then
  on: every controller is told where it is (:meth:`~flock_envs.RobotController.set_wrecks`, sensed
  as ours senses failed robots) and a robot that comes within ``collision_distance`` of it dies
  (cause ``"wreck"``).

A scenario's flow channels (local wind) are not modelled: such a scenario is refused by name.

Each control period ``dt``, every active robot's controller is fed MuJoCo's own state (its
position and velocity, and those of the other active robots: the messages it receives) and
returns its velocity change; the command is ``v_cmd = speed_limited(base + dv)``, ``base`` the
measured velocity (or, with inertia, the previous command, as our simulator does). MuJoCo
then integrates ``substeps`` physics steps of ``dt / substeps``.

Deaths and arrivals use our rules on MuJoCo's positions at every physics step: a robot within
``robot_radius`` of an obstacle edge (static, or moving where it is then) dies, two robots
closer than ``collision_distance`` both die, a robot inside the target circle arrives. Dead and
arrived robots stop (their velocity is held at zero) and leave the flock. Contacts are
therefore not needed (a robot dies at first touch) and are disabled in the model. A robot
that comes within ``collision_distance`` of a failed robot dies too.

The per-step series (``flock_envs.state.Series``) and the final state are recorded like the
simulator's, so :func:`flock_envs.metrics.episode_metrics` computes the same metrics.

``mujoco`` is an optional dependency: ``pip install "flock-envs[mujoco]"``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from ..evaluate import Evaluation, resolve_seeds, spawn_batch
from ..metrics import Fitness, episode_metrics
from ..params import SimConfig, check_int, check_number
from ..realism import RealParams
from ..robot import RobotController, _motion_offset, speed_limited
from ..rulesets import ruleset
from ..scenarios import Scenario, ScenarioSpec, resolve_layouts
from ..state import Series, SwarmState

INSTALL_HINT = 'the MuJoCo engine needs the mujoco package: pip install "flock-envs[mujoco]"'

#: SimConfig realism options the MuJoCo engine models (see the module docstring for how).
SUPPORTED_OPTIONS = ("relaxation_time", "comm_delay", "delay_compensation", "sense_period", "comm_range",
                     "packet_loss", "position_noise", "velocity_noise", "accel_noise", "latency", "wind_speed",
                     "wind_angle", "wind_gust", "wind_gust_time", "failure_rate")
#: Realism options it does not model (yet): a config that sets one is refused (none left: a
#: scenario's flow channels are the one thing refused, by :func:`check_config`).
UNSUPPORTED_OPTIONS: tuple[str, ...] = ()

#: Why a robot died: ``Episode.death_cause`` indexes this ("failure": its hardware failed;
#: "wreck": it came within collision_distance of a failed robot).
DEATH_CAUSES = ("none", "obstacle", "robot", "failure", "wreck")
NONE, OBSTACLE, ROBOT, FAILURE, WRECK = range(5)

#: Seeds of the engine's random streams, apart from the spawn's (``[tag, seed]``): the fixes,
#: lost messages and kicks share the first (as before the other options were modelled), the
#: gusts and the failures have their own, so turning one on does not change the others' draws.
NOISE_TAG, GUST_TAG, FAILURE_TAG = 0x4D4A_C0, 0x4D4A_C5, 0x4D4A_C6

#: Half thickness of the wall boxes along the edges (m): thin, inside the polygon.
WALL_HALF_THICKNESS = 0.02
#: Half height of the wall boxes (m): only drawn.
WALL_HALF_HEIGHT = 0.5


def import_mujoco():
    """The ``mujoco`` module, or an ImportError with the install hint."""
    try:
        import mujoco
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    return mujoco


@dataclass(frozen=True)
class MujocoParams:
    """The physical model of a robot in MuJoCo (what our kinematic model does not have).

    Args:
        mass: kg.
        drag: linear drag per unit mass (1/s): the damping of each slide joint is ``mass * drag``.
        substeps: physics steps per control period (MuJoCo's timestep is ``dt / substeps``).
        track_time: time constant (s) of the velocity loop when ``relaxation_time`` is 0.
        thrust: the force limit as a multiple of ``mass * a_max`` (1: the robot accelerates at
            most at ``a_max``; our simulator's velocity jump of up to ``a_max * dt`` at the start
            of a step is, in position, closer to 2).
        integrator: MuJoCo's integrator (``"implicitfast"``: the joint damping is implicit).
        kinematic: a check mode: no forces and no drag; each robot's velocity is *set* at every
            control period to what our simulator gives it (its command; with ``relaxation_time``
            our sampled first-order step ``v + (1 - exp(-dt / tau)) (v_cmd - v)``, with
            ``accel_noise`` our velocity kick ``accel_noise * dt * z``), so MuJoCo integrates our
            kinematic model (a check of the engine's bookkeeping against our simulator).
        robot_contact: when robot-robot contacts (and contacts with failed robots) are checked:
            ``"physics"`` at every physics step (the default), ``"control"`` only at the end of
            each control period, as our simulator does (a diagnostic: obstacle contacts are
            checked at every physics step either way).
    """

    mass: float = 1.0
    drag: float = 0.5
    substeps: int = 20
    track_time: float = 0.05
    thrust: float = 1.0
    integrator: str = "implicitfast"
    kinematic: bool = False
    robot_contact: str = "physics"

    def __post_init__(self) -> None:
        if self.robot_contact not in ("physics", "control"):
            raise ValueError(f"robot_contact must be 'physics' or 'control', got {self.robot_contact!r}")
        check_number("mass (kg)", self.mass, 1e-6)
        check_number("drag (1/s)", self.drag, 0.0)
        check_int("substeps", self.substeps, 1, 10_000)
        check_number("track_time (s)", self.track_time, 1e-6)
        check_number("thrust", self.thrust, 1e-6)
        if self.integrator not in ("Euler", "RK4", "implicit", "implicitfast"):
            raise ValueError(f"integrator must be Euler, RK4, implicit or implicitfast, got {self.integrator!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_config(config: SimConfig, scenario: Scenario, params: "MujocoParams | None" = None) -> None:
    """Refuse what the engine does not model, naming it."""
    on = [name for name in UNSUPPORTED_OPTIONS if getattr(config, name) != 0]
    if on:
        raise ValueError(f"the MuJoCo engine does not model {', '.join(on)} (yet); it models "
                         f"{', '.join(SUPPORTED_OPTIONS)}")
    if scenario.flows:
        raise ValueError(f"scenario {scenario.name!r} has flow channels (local wind): the MuJoCo engine does "
                         f"not model flow channels (yet); it models a uniform wind (wind_speed, wind_gust)")
    if params is not None and params.kinematic:
        bad = [name for name in ("wind_speed", "wind_gust") if getattr(config, name) > 0]
        if bad:
            raise ValueError(f"the kinematic check mode sets each velocity to its command: it models none of "
                             f"{', '.join(bad)} (set them to 0)")


def _edge_boxes(a: np.ndarray, b: np.ndarray, normal: np.ndarray, prefix: str, rgba: str) -> list[str]:
    """One thin box geom per edge a -> b, its outer face on the edge (inside the polygon)."""
    out = []
    for k, (p, q, n) in enumerate(zip(a, b, normal)):
        length = float(np.hypot(*(q - p)))
        if length <= 0.0:
            continue
        centre = (p + q) / 2.0 - WALL_HALF_THICKNESS * n
        angle = math.degrees(math.atan2(q[1] - p[1], q[0] - p[0]))
        out.append(f'<geom name="{prefix}{k}" type="box" size="{length / 2:.9g} {WALL_HALF_THICKNESS:g} '
                   f'{WALL_HALF_HEIGHT:g}" pos="{centre[0]:.12g} {centre[1]:.12g} 0" euler="0 0 {angle:.12g}" '
                   f'rgba="{rgba}"/>')
    return out


def build_mjcf(scenario: Scenario, n_agents: int, config: SimConfig, params: MujocoParams = MujocoParams()) -> str:
    """The MJCF text of ``scenario`` with ``n_agents`` robots (at the origin: set ``qpos`` to place them).

    Robot i's joints are ``x{i}``, ``y{i}`` (qpos / qvel entries ``2 i``, ``2 i + 1``) and its
    actuators ``fx{i}``, ``fy{i}`` (ctrl ``2 i``, ``2 i + 1``, in newtons); moving obstacle m is
    the mocap body ``mover{m}`` whose position is its offset (its geoms are in its own frame).
    """
    seg = scenario.segments
    lines = [f'<mujoco model="gflock-{scenario.name}">',
             f'  <option timestep="{config.dt / params.substeps:.12g}" gravity="0 0 0" '
             f'integrator="{params.integrator}">',
             '    <flag contact="disable"/>',
             '  </option>',
             '  <worldbody>']
    lines += ["    " + g for g in _edge_boxes(seg.a, seg.b, seg.normal, "wall", "0.6 0.6 0.6 1")]
    x0, y0, x1, y1 = scenario.bounds
    lines.append(f'    <geom name="target" type="cylinder" size="{scenario.target_radius:.12g} 0.01" '
                 f'pos="{scenario.target[0]:.12g} {scenario.target[1]:.12g} -0.5" rgba="0.3 0.8 0.3 0.4"/>')
    for m, mover in enumerate(scenario.moving):
        shape = np.asarray(mover.shape, dtype=np.float64)
        nxt = np.roll(shape, -1, axis=0)
        edge = nxt - shape
        normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.linalg.norm(edge, axis=1, keepdims=True)
        off = mover.offset(0.0)
        lines.append(f'    <body name="mover{m}" mocap="true" pos="{off[0]:.12g} {off[1]:.12g} 0">')
        lines += ["      " + g for g in _edge_boxes(shape, nxt, normal, f"mover{m}_", "0.9 0.6 0.2 1")]
        lines.append('    </body>')
    damping = 0.0 if params.kinematic else params.mass * params.drag
    for i in range(n_agents):
        lines += [f'    <body name="robot{i}" pos="0 0 0">',
                  f'      <joint name="x{i}" type="slide" axis="1 0 0" damping="{damping:.12g}"/>',
                  f'      <joint name="y{i}" type="slide" axis="0 1 0" damping="{damping:.12g}"/>',
                  f'      <geom type="sphere" size="{max(config.robot_radius, 1e-3):.12g}" mass="{params.mass:.12g}" '
                  f'rgba="0.1 0.3 0.9 1"/>',
                  '    </body>']
    lines.append('  </worldbody>')
    lines.append('  <actuator>')
    for i in range(n_agents):
        lines.append(f'    <motor name="fx{i}" joint="x{i}" gear="1"/>')
        lines.append(f'    <motor name="fy{i}" joint="y{i}" gear="1"/>')
    lines.append('  </actuator>')
    lines.append('</mujoco>')
    return "\n".join(lines) + "\n"


def _edge_distance_sq(p: np.ndarray, a: np.ndarray, ab: np.ndarray, denom: np.ndarray) -> np.ndarray:
    """``(M,)`` squared distance of each point ``(M, 2)`` to its nearest edge (inf without edges)."""
    if len(a) == 0 or len(p) == 0:
        return np.full(len(p), np.inf)
    ap = p[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(-1) / np.where(denom > 0, denom, 1.0), 0.0, 1.0)
    d = ap - t[..., None] * ab[None]
    return (d * d).sum(-1).min(axis=1)


def _record(k: int, pos: np.ndarray, vel: np.ndarray, alive: np.ndarray, arrived: np.ndarray,
            min_speed: float, series: Series) -> None:
    """Series column ``k`` (numpy twin of ``dynamics._record``, one episode: row 0)."""
    act = alive & ~arrived
    n = int(act.sum())
    g = delta = dev2 = 0.0
    nm = 0
    if n:
        p, v = pos[act], vel[act]
        centre = p.mean(axis=0)
        g = float(np.sqrt(((p - centre) ** 2).sum(axis=1)).mean())
        sp = np.sqrt((v ** 2).sum(axis=1))
        mv = sp > min_speed
        nm = int(mv.sum())
        if nm:
            u = v[mv] / sp[mv, None]
            delta = math.atan2(u[:, 1].sum(), u[:, 0].sum())
            dth = np.mod(np.arctan2(v[mv, 1], v[mv, 0]) - delta + math.pi, 2.0 * math.pi) - math.pi
            dev2 = float((dth * dth).mean())
    if k >= series.capacity:
        series.grow(2 * series.capacity)
    series.gamma[0, k] = g
    series.heading[0, k] = delta
    series.anisotropy[0, k] = dev2
    series.n_active[0, k] = n
    series.n_moving[0, k] = nm
    series.n_alive[0, k] = int(alive.sum())
    series.n_arrived[0, k] = int(arrived.sum())
    series.length = k + 1


class Gust:
    """One episode's wind gust in MuJoCo: the same law as our simulator's, drawn from the episode seed.

    An Ornstein-Uhlenbeck process per axis, stationary sd ``wind_gust``, correlation time
    ``wind_gust_time``, the same for every robot (as ours), started from its stationary law and
    advanced exactly over every physics step ``h`` (ours advances it once per control step:
    the same process, sampled more finely). Its draws are its own stream (``[GUST_TAG, seed]``).

    Args:
        config: the episode's config (``wind_gust``, ``wind_gust_time``).
        seed: the episode seed.
        h: the step (s) of :meth:`advance`.
    """

    def __init__(self, config: SimConfig, seed: int, h: float):
        self.sd = float(config.wind_gust)
        self.decay = math.exp(-h / config.wind_gust_time)
        self.kick = self.sd * math.sqrt(max(0.0, 1.0 - self.decay * self.decay))
        self._rng = np.random.default_rng([GUST_TAG, seed]) if self.sd > 0 else None
        self.value = self.sd * self._rng.standard_normal(2) if self._rng is not None else np.zeros(2)

    def advance(self) -> np.ndarray:
        """The gust one step ``h`` later (m/s, ``(2,)``)."""
        if self._rng is not None:
            self.value = self.decay * self.value + self.kick * self._rng.standard_normal(2)
        return self.value


@dataclass
class Episode:
    """One episode flown in MuJoCo: the series and final state (batch of one), and the trajectory."""

    series: Series
    state: SwarmState
    trajectory: list | None
    death_cause: np.ndarray  # (N,) index into DEATH_CAUSES

    def deaths_by_cause(self) -> dict[str, int]:
        return {name: int((self.death_cause == k).sum()) for k, name in enumerate(DEATH_CAUSES) if k}


def fly_episode(rules: Any, scenario: Scenario, n_agents: int, seed: int, config: SimConfig,
                params: MujocoParams = MujocoParams(), record_trajectory: bool = False,
                start: tuple[np.ndarray, np.ndarray] | None = None) -> Episode:
    """Fly one episode in MuJoCo: the start layout of ``seed`` (the simulator's), each robot's controller.

    Args:
        rules: anything :class:`~flock_envs.RobotController` takes (a name, a file, a ``RuleSet``, a 20-vector).
        scenario: the map (one layout).
        n_agents: robots.
        seed: the start-layout seed (``np.random.default_rng(seed)``, as ``evaluate``), also
            the seed of the engine's own noise (fixes, lost messages, kicks).
        config: the simulation constants (see :data:`SUPPORTED_OPTIONS`).
        params: the robot's physical model.
        record_trajectory: keep every control step's ``(pos, alive, arrived)`` (batch of one).
        start: ``(pos, vel)`` ``(N, 2)`` each, instead of the spawn of ``seed``.
    """
    mujoco = import_mujoco()
    check_config(config, scenario, params)
    state = spawn_batch(scenario, n_agents, config, [seed])
    if start is not None:
        state = SwarmState.initial(np.asarray(start[0], dtype=np.float64).reshape(1, n_agents, 2),
                                   np.asarray(start[1], dtype=np.float64).reshape(1, n_agents, 2))
    model = mujoco.MjModel.from_xml_string(build_mjcf(scenario, n_agents, config, params))
    data = mujoco.MjData(model)
    N = n_agents
    data.qpos[:] = state.pos[0].ravel()
    data.qvel[:] = state.vel[0].ravel()
    mujoco.mj_forward(model, data)
    c, dt, h = config, config.dt, config.dt / params.substeps
    stateful = not c.perception_ideal
    # the controllers get the episode's whole config (it already holds the rule set's settings)
    rules = ruleset(rules, N)
    ctls = [RobotController(rules, scenario=scenario, n_agents=N, robot_id=i, **c.to_dict())
            for i in range(N if stateful else 1)]
    rng = np.random.default_rng([NOISE_TAG, seed])  # the engine's own noise, apart from the spawn's
    seg = scenario.segments
    s_a, s_ab = seg.a, seg.b - seg.a
    s_den = (s_ab * s_ab).sum(-1)
    movers = []
    for m in scenario.moving:
        shape = np.asarray(m.shape, dtype=np.float64)
        ab = np.roll(shape, -1, axis=0) - shape
        movers.append((m.motion_index, np.asarray(m.params, dtype=np.float64), shape, ab, (ab * ab).sum(-1)))
    alive = np.ones(N, dtype=bool)
    arrived = np.zeros(N, dtype=bool)
    death_time = np.full(N, np.inf)
    arrival_time = np.full(N, np.inf)
    cause = np.zeros(N, dtype=np.int64)  # DEATH_CAUSES index
    cmd = state.vel[0].copy()  # the commanded velocities
    tau = c.relaxation_time if c.relaxation_time > 0 else params.track_time
    real = RealParams.of(c)  # kinematic mode: our first-order step's share of the command at a period's end,
    relax, relax_mean = real.relax, real.relax_mean  # and on average over it
    kin_end = np.zeros((N, 2))  # kinematic mode: the velocity at the period's end
    robot_every_step = params.robot_contact == "physics"
    f_max = params.mass * c.a_max * params.thrust
    rr2, cd2, tr2 = c.robot_radius ** 2, c.collision_distance ** 2, scenario.target_radius ** 2
    series = Series.empty(1, min(c.max_steps, 1024))
    trajectory = [] if record_trajectory else None
    inbox: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []  # broadcasts: (pos, vel, active, step)
    lag = c.comm_delay_steps
    kick = np.zeros((N, 2))
    # wind: the air moves at wind + gust; the drag acts on the robot's velocity relative to it
    wind = np.array([c.wind_speed * math.cos(c.wind_angle), c.wind_speed * math.sin(c.wind_angle)])
    air_coupled = (c.wind_speed > 0 or c.wind_gust > 0) and not params.kinematic
    gust = Gust(c, seed, h)
    # hardware failures: a chance per robot and control step, as ours
    fail_p = -math.expm1(-c.failure_rate * dt)
    fail_rng = np.random.default_rng([FAILURE_TAG, seed]) if fail_p > 0 else None
    failed = np.zeros(N, dtype=bool)
    # latency: the velocity change decided at step k reaches the actuator at step k + latency_steps
    latency = c.latency_steps
    pending: list[np.ndarray] = []

    def positions():
        return data.qpos.reshape(N, 2).copy(), data.qvel.reshape(N, 2).copy()

    pos, vel = positions()
    _record(0, pos, vel, alive, arrived, c.heading_min_speed, series)
    if trajectory is not None:
        trajectory.append((pos[None].copy(), alive[None].copy(), arrived[None].copy()))
    k = 0
    while k < c.max_steps and (alive & ~arrived).any():
        t = k * dt
        if fail_rng is not None:
            u = fail_rng.random(N)  # a draw per robot and step, active or not: reproducible streams
            new = np.flatnonzero(alive & ~arrived & (u < fail_p))
            if len(new):  # it stops where it is and is an obstacle from now on
                failed[new] = True
                alive[new] = False
                death_time[new] = t
                cause[new] = FAILURE
                data.qvel.reshape(N, 2)[new] = 0.0
                for ctl in ctls:
                    ctl.set_wrecks(pos[failed])
        act = np.flatnonzero(alive & ~arrived)
        dv_now = np.zeros((N, 2))
        # --- the control step: each robot's controller on MuJoCo's state
        fix_p = pos + (c.position_noise * rng.standard_normal((N, 2)) if c.position_noise > 0 else 0.0)
        fix_v = vel + (c.velocity_noise * rng.standard_normal((N, 2)) if c.velocity_noise > 0 else 0.0)
        if stateful:
            inbox.append((fix_p.copy(), fix_v.copy(), (alive & ~arrived).copy(), k))
            while inbox and inbox[0][3] < k - lag:
                inbox.pop(0)
            b_pos, b_vel, b_act, b_step = inbox[0]  # the broadcasts of lag steps ago arrive now
        for i in act:
            if stateful:
                ctl = ctls[i]
                if b_act[i]:  # its own broadcast (kept only with late_own_velocity: no loss draw, no range)
                    ctl.receive(int(i), np.r_[b_pos[i], b_vel[i]], b_step * dt)
                for j in np.flatnonzero(b_act):
                    if j == i:
                        continue
                    rsq = float(((b_pos[j] - fix_p[i]) ** 2).sum())
                    if c.comm_range > 0 and rsq >= c.comm_range ** 2:
                        continue
                    if c.packet_loss > 0:
                        ref2 = (c.comm_range if c.comm_range > 0 else c.r_attraction) ** 2
                        if rng.random() < min(1.0, c.packet_loss * rsq / ref2):
                            continue
                    ctl.receive(int(j), np.r_[b_pos[j], b_vel[j]], b_step * dt)
                dv = ctl.step(fix_p[i], fix_v[i], t)
            else:
                others = act[act != i]
                d2 = ((pos[others] - pos[i]) ** 2).sum(axis=1)
                near = others[d2 < c.r_attraction ** 2]
                dv = ctls[0].command(pos[i], vel[i], np.concatenate([pos[near], vel[near]], axis=1), t,
                                     commanded=cmd[i] if relax < 1.0 else None)  # the command, with inertia
            dv_now[i] = dv
        if latency:
            pending.append(dv_now)
            dv_now = pending.pop(0) if len(pending) > latency else np.zeros((N, 2))
        for i in act:
            base = cmd[i] if relax < 1.0 else vel[i]
            cmd[i] = speed_limited(base + dv_now[i], c.v_max)
        # robots that may come within robot_radius of a static edge during this period (a
        # robot moves at most about v_max * dt; twice that and a metre of margin for kicks)
        near_wall = np.zeros(N, dtype=bool)
        near_wall[act] = _edge_distance_sq(pos[act], s_a, s_ab, s_den) < (
            c.robot_radius + 2.0 * c.v_max * dt + 1.0) ** 2
        if params.kinematic:  # our action layer's velocities: its mean over the period set, its end kept
            qv = data.qvel.reshape(N, 2)
            if relax < 1.0:  # as ours: a response faster than dt / 37 reaches its command in one step
                end = qv[act] + relax * (cmd[act] - qv[act])
                mean = qv[act] + relax_mean * (cmd[act] - qv[act])
            else:
                end, mean = cmd[act].copy(), cmd[act].copy()
            if c.accel_noise > 0:
                kicked = end + c.accel_noise * dt * rng.standard_normal((len(act), 2))
                kicked = np.array([speed_limited(v, c.v_max) for v in kicked]).reshape(-1, 2)
                mean = mean + (kicked - end) if relax < 1.0 else kicked.copy()
                end = kicked
            qv[act] = mean
            kin_end[act] = end
        elif c.accel_noise > 0:  # a random acceleration held over the control period (ours: a kick per step)
            kick = params.mass * c.accel_noise * rng.standard_normal((N, 2))
        # --- the physics steps
        for sub in range(params.substeps):
            ts = t + (sub + 1) * h
            for m, (kind, par, *_rest) in enumerate(movers):
                ox, oy = _motion_offset(kind, par, ts - h)  # where the obstacle is during this step
                data.mocap_pos[m, :2] = (ox, oy)
            act_mask = alive & ~arrived
            v_now = data.qvel.reshape(N, 2)
            force = params.mass * ((cmd - v_now) / tau + params.drag * v_now)
            norm = np.sqrt((force ** 2).sum(axis=1))
            over = norm > f_max
            force[over] *= (f_max / norm[over])[:, None]
            force += kick
            force[~act_mask] = 0.0
            data.ctrl[:] = 0.0 if params.kinematic else force.ravel()
            if air_coupled:  # the joint damping is -mass drag v: this makes it -mass drag (v - air)
                air = np.zeros((N, 2))
                air[act_mask] = params.mass * params.drag * (wind + gust.value)
                data.qfrc_applied[:] = air.ravel()
            gust.advance()
            mujoco.mj_step(model, data)
            # stopped robots stay where they are
            qv = data.qvel.reshape(N, 2)
            qv[~act_mask] = 0.0
            p_now = data.qpos.reshape(N, 2)
            idx = np.flatnonzero(act_mask)
            if len(idx) == 0:
                break
            p = p_now[idx]
            dies = np.zeros(len(idx), dtype=bool)
            check = near_wall[idx]  # the others cannot reach a static edge within this period
            if check.any():
                dies[check] = _edge_distance_sq(p[check], s_a, s_ab, s_den) < rr2
            for kind, par, shape, ab, den in movers:
                ox, oy = _motion_offset(kind, par, ts)
                dies |= _edge_distance_sq(p - (ox, oy), shape, ab, den) < rr2
            cause[idx[dies]] = OBSTACLE
            robots_now = robot_every_step or sub == params.substeps - 1
            if cd2 > 0 and len(idx) > 1 and robots_now:
                diff = p[:, None, :] - p[None, :, :]
                d2 = (diff * diff).sum(-1)
                np.fill_diagonal(d2, np.inf)
                crash = (d2 < cd2).any(axis=1)
                cause[idx[crash & ~dies]] = ROBOT
                dies |= crash
            if failed.any() and robots_now:  # running into a failed robot
                f = p_now[failed]
                diff = p[:, None, :] - f[None, :, :]
                hit = ((diff * diff).sum(-1) < cd2).any(axis=1)
                cause[idx[hit & ~dies]] = WRECK
                dies |= hit
            dead = idx[dies]
            alive[dead] = False
            death_time[dead] = ts
            home = idx[~dies][((p[~dies] - scenario.target) ** 2).sum(axis=1) <= tr2]
            arrived[home] = True
            arrival_time[home] = ts
            qv[dead] = 0.0
            qv[home] = 0.0
        if params.kinematic:
            still = alive & ~arrived
            data.qvel.reshape(N, 2)[still] = kin_end[still]
        k += 1
        pos, vel = positions()
        _record(k, pos, vel, alive, arrived, c.heading_min_speed, series)
        if trajectory is not None:
            trajectory.append((pos[None].copy(), alive[None].copy(), arrived[None].copy()))
    final = SwarmState(pos=pos[None], vel=vel[None], alive=alive[None], arrived=arrived[None],
                       death_time=death_time[None], arrival_time=arrival_time[None], steps=k,
                       failed=failed[None])
    return Episode(series=series, state=final, trajectory=trajectory, death_cause=cause)


def transfer(rules: Any, *, model: Any = None, scenario: ScenarioSpec = "tunnel", n_agents: int = 20,
             seeds: int | Iterable[int] | None = None, params: MujocoParams = MujocoParams(),
             fitness: Fitness | None = None, record_trajectory: bool = False, **config: Any) -> Evaluation:
    """Fly one rule set in MuJoCo on every seed: an :class:`~flock_envs.Evaluation` of one row, like ``evaluate``'s.

    Args:
        rules: anything :func:`flock_envs.rulesets.ruleset` takes: ``"bream"``, ``"brian"``, a shipped
            name (``"brian-robust"``, ``"brian-guard3"``, ...), a rules file, a ``RuleSet`` or a vector of ``model``.
        model, scenario, n_agents, seeds, fitness, **config: as :func:`flock_envs.evaluate`
            (``platform=`` included; episode ``s`` flies the layout and start positions of seed ``s``).
        params: the robots' physical model in MuJoCo.
        record_trajectory: keep the first seed's trajectory (``Evaluation.trajectory``).
    """
    rules = ruleset(rules, n_agents, model=model)
    cfg = SimConfig.from_kwargs(**rules.fields(**config))  # a rules file's controller settings, then config
    seed_list = resolve_seeds(seeds)
    layouts = resolve_layouts(scenario, n_agents, cfg, seed_list)
    per: list[dict[str, np.ndarray]] = []
    trajectory = None
    final = []
    for e, (seed, layout) in enumerate(zip(seed_list, layouts)):
        ep = fly_episode(rules, layout, n_agents, seed, cfg, params, record_trajectory=record_trajectory and e == 0)
        per.append(episode_metrics(ep.series, ep.state, cfg, fitness))
        final.append(ep.state)
        if e == 0:
            trajectory = ep.trajectory
    per_seed = {k: np.concatenate([m[k] for m in per])[None, :] for k in per[0]}
    return Evaluation(metrics={k: v.mean(axis=1) for k, v in per_seed.items()}, per_seed=per_seed,
                      seeds=seed_list, n_agents=n_agents, scenario=layouts[0], config=cfg, trajectory=trajectory,
                      final_state=final[0], layouts=tuple(layouts))


def engine_names() -> Sequence[str]:
    """The engines ``gflock transfer --engine`` knows."""
    return ("mujoco",)
