"""PettingZoo face: every robot is an agent that chooses its own velocity change.

The environment is a thin shell around :class:`flock_envs.dynamics.Simulator` with a
batch of one episode: the robots' ``dv`` come from outside (``Simulator.step(dv=...)``),
so the physics, deaths, arrivals and the order-parameter series are exactly those of
the fast path :func:`flock_envs.evaluate`. The per-robot observation and reward are
module-level functions over batched arrays, so the RL adapter
(:mod:`optimizers.rl`) computes the very same quantities for many swarms at once.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields
from typing import Any, Mapping

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ..dynamics import Simulator
from ..evaluate import resolve_seeds, spawn_batch
from ..metrics import Fitness, episode_metrics
from ..params import MAX_AGENTS, RULES, TERMS, SimConfig, as_real_array, check_int, check_number
from ..scenarios import Scenario, ScenarioSpec, resolve_layouts, resolve_scenario, scenario_label
from ..sensing import Sensing
from ..state import SwarmState

#: Layout of one robot's observation vector: name -> slice. The five rule vectors of
#: eq. (1) (x, y each, in ``params.TERMS`` order; the robot's own sensing-layer output,
#: metres or unit vectors), its velocity (m/s) and the one-hot context (``params.RULES``
#: order). The layout does not depend on the swarm size.
OBS_SLICES: dict[str, slice] = {
    **{term: slice(2 * k, 2 * k + 2) for k, term in enumerate(TERMS)},
    "velocity": slice(2 * len(TERMS), 2 * len(TERMS) + 2),
    "context": slice(2 * len(TERMS) + 2, 2 * len(TERMS) + 2 + len(RULES)),
}
OBS_SIZE = OBS_SLICES["context"].stop  # 16


def robot_observations(sensing: Sensing, state: SwarmState) -> np.ndarray:
    """Every robot's observation, ``(B, N, OBS_SIZE)`` float32 (layout: :data:`OBS_SLICES`).

    Inactive (dead or arrived) robots neither sense nor move, so their row is all
    zeros, context one-hot included.
    """
    B, N = state.alive.shape
    obs = np.zeros((B, N, OBS_SIZE), dtype=np.float32)
    obs[..., : 2 * len(TERMS)] = sensing.features.reshape(B, N, 2 * len(TERMS))
    obs[..., OBS_SLICES["velocity"]] = state.vel
    onehot = np.eye(len(RULES), dtype=np.float32)[sensing.context]
    obs[..., OBS_SLICES["context"]] = onehot * state.active[..., None]
    return obs


def robot_observation_space(config: SimConfig) -> spaces.Box:
    """The Box of one robot's observation (bounds follow :data:`OBS_SLICES`)."""
    low = np.full(OBS_SIZE, -np.inf, dtype=np.float32)
    high = np.full(OBS_SIZE, np.inf, dtype=np.float32)
    for name in ("alignment", "target"):  # means of / single unit vectors
        low[OBS_SLICES[name]], high[OBS_SLICES[name]] = -1.0, 1.0
    low[OBS_SLICES["velocity"]], high[OBS_SLICES["velocity"]] = -config.v_max, config.v_max
    low[OBS_SLICES["context"]], high[OBS_SLICES["context"]] = 0.0, 1.0
    return spaces.Box(low, high, dtype=np.float32)


def target_distance(pos: np.ndarray, scenario: Scenario) -> np.ndarray:
    """Distance of every robot to the target centre, ``(..., 2) -> (...)`` metres."""
    return np.linalg.norm(pos - scenario.target, axis=-1)


@dataclass(frozen=True)
class RewardConfig:
    """Per-robot reward shaping (swappable: any callable with :meth:`__call__`'s signature).

    For a robot that was in the flock before the step::

        r = progress * (d_before - d_after) - death_penalty * died + arrival_bonus * arrived

    with ``d`` its distance to the target centre in metres (at most ``v_max * dt``
    per step), ``died`` / ``arrived`` 1 on the step it dies / arrives. Robots that
    already left the flock get no reward (they are no longer agents).

    The defaults make a death cost about half the start-to-target progress (~115 m in
    ``tunnel``). With 10 / 10 instead, shared-policy PPO (3M steps, 20 robots) learned
    to rush and lost 37 % of its robots (most in the non-convex pocket); with 50 / 50
    all robots arrived on held-out layouts for each of 3 training seeds.

    Args:
        progress: reward per metre of approach to the target.
        death_penalty: subtracted once when the robot dies (obstacle or collision).
        arrival_bonus: added once when the robot enters the target area.
    """

    progress: float = 1.0
    death_penalty: float = 50.0
    arrival_bonus: float = 50.0

    def __post_init__(self) -> None:
        for f in fields(self):
            check_number(f"RewardConfig.{f.name}", getattr(self, f.name))

    def __call__(self, d_before: np.ndarray, d_after: np.ndarray, died: np.ndarray,
                 arrived: np.ndarray) -> np.ndarray:
        """Rewards of a step, all arguments and the result ``(B, N)`` (or any common shape)."""
        return (self.progress * (d_before - d_after) - self.death_penalty * died
                + self.arrival_bonus * arrived)


def check_robot_rewards(out: Any, active: np.ndarray, reward: Any = None) -> np.ndarray:
    """A reward function's output as float64 of ``active``'s shape, or a ValueError naming what is wrong.

    Args:
        out: what the reward callable returned: one reward per robot (``active``'s shape)
            or a scalar (every robot's).
        active: bool mask of the robots whose reward is used (``(N,)`` or ``(B, N)``);
            only their rewards must be finite, the others are set to 0.
        reward: the reward callable, named in the error.

    Raises:
        ValueError: not real numbers, a wrong shape, or a NaN / infinite reward of an
            active robot (the first one is named with its value).
    """
    who = "the reward" if reward is None else \
        f"reward {getattr(reward, '__name__', None) or type(reward).__name__}"
    try:
        arr = as_real_array(out, name=f"{who} output")
    except TypeError as exc:
        raise ValueError(str(exc)) from None
    active = np.asarray(active, dtype=bool)
    if arr.ndim == 0:
        arr = np.full(active.shape, float(arr))
    if arr.shape != active.shape:
        raise ValueError(f"{who} returned shape {arr.shape}; it must return one reward per robot, "
                         f"shape {active.shape} (or a scalar)")
    bad = active & ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        robot = f"robot_{where[-1]}" if len(where) == 1 else f"swarm {where[0]}, robot_{where[-1]}"
        raise ValueError(f"{who} gave {robot} the reward {float(arr[where])!r} (rewards must be finite; "
                         f"{int(bad.sum())} robot(s) affected)")
    return np.where(active, arr, 0.0)


class GFlockParallelEnv(ParallelEnv):
    """G-flocking swarm as a PettingZoo ``ParallelEnv``: one agent per robot.

    ## Description
    ``n_agents`` robots fly from the start region to the target of a scenario
    (``tunnel``: a narrow tunnel, a non-convex pocket and a convex obstacle on the
    way). Each robot decides its own velocity change from what it senses. The physics
    is :class:`flock_envs.dynamics.Simulator` (batch of one): acceleration and speed
    limits, death on obstacle contact or robot-robot collision, arrival in the target
    circle. Feeding the rule controller (:class:`flock_envs.controllers.RuleController`)
    reproduces :func:`flock_envs.evaluate` exactly.

    ## Action Space
    Per robot ``Box(-a_max*dt, a_max*dt, (2,), float32)``: the velocity change ``dv``
    in m/s. The kernel further limits ``|dv| <= a_max*dt`` (a disc inside the box)
    and ``|v| <= v_max``; any finite value is accepted (float64 is used as given).
    Every robot in ``env.agents`` must get an action; a missing, unknown or finished
    robot, a wrong shape, a non-finite value or anything but real numbers (strings,
    booleans, complex numbers, masked arrays) raises ``ValueError`` naming the robot.

    ## Observation Space
    Per robot ``Box(16,)`` float32, layout :data:`OBS_SLICES`: the five rule vectors
    of eq. (1) -- repulsion, alignment, attraction, obstacle_avoidance, target -- (x, y)
    each, its velocity (x, y), and the one-hot context (free_flight, obstacle_side,
    confined, near_target). It does not depend on the swarm size. A robot that just
    died or arrived gets an all-zero final observation (it no longer senses).
    ``infos[robot]`` holds ``"context"`` (its rule's name) while it flies and
    ``"outcome"`` (``"died"`` or ``"arrived"``) on its termination step.
    The exact float64 sensing of the current state is :attr:`sensing`.

    ## Rewards
    Per robot, see :class:`RewardConfig`: progress towards the target (metres), a
    death penalty and an arrival bonus (defaults 1 per m, -50, +50). A custom reward
    callable must return one finite reward per robot (or a scalar); a wrong shape or a
    NaN / infinite reward raises ``ValueError`` naming the robot and the value
    (:func:`check_robot_rewards`).

    ## Starting State
    Random positions in the start region with minimum spacing, initial speed
    ``initial_speed`` in random directions, from ``reset(seed=s)``: the same layout as
    ``flock_envs.evaluate(..., seeds=[s])``. ``reset()`` without a seed draws the next
    layout seed from the generator of the last seeded reset.

    ## Episode End
    A robot that dies or arrives gets ``terminations[robot] = True`` once and leaves
    ``agents``. When ``max_cycles`` steps (default and at most ``config.max_steps``,
    i.e. ``time_limit / dt``) have passed, every remaining robot gets
    ``truncations[robot] = True``. On the last step every agent's info holds
    ``"episode"``: the episode metrics of :func:`flock_envs.metrics.episode_metrics`
    (also :meth:`episode_metrics`).

    ## Arguments
    * ``scenario``: a registered name (``flock_envs.SCENARIOS``; default ``"tunnel"``), a
      :class:`flock_envs.scenarios.Scenario` or a builder ``(n_agents, config, rng) -> Scenario``.
      ``reset(seed=s)`` flies the layout of layout seed ``s`` (a new map per episode for a
      family such as ``"random"``); :attr:`scenario` is the current episode's layout.
    * ``n_agents``: robots (1 .. ``params.MAX_AGENTS``), default 20.
    * ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.
    * ``max_cycles``: steps before truncation (default ``config.max_steps``).
    * ``reward``: a :class:`RewardConfig` (or a callable with its signature).
    * ``fitness``: fitness object for the episode metrics (default ``ProductFitness``).
    * ``render_width``, ``trail``: frame width in pixels (16 .. ``render.MAX_WIDTH``) and
      trail length in steps (0 .. ``render.MAX_TRAIL``).
    * ``**config``: any :class:`flock_envs.params.SimConfig` field (``time_limit``,
      ``dt``, ...); an unknown keyword raises ``ValueError`` naming it. The realism
      options (``position_noise``, ``latency``, ``packet_loss``, ``wind_speed``,
      ``failure_rate``, ...; all off by default, ``flock_envs.params.ROBOTSIM_LIKE``) act
      here too: the observed rule vectors and context are what each robot perceives, its
      ``dv`` is applied with inertia, noise and wind, and failed robots leave the agents.
    """

    metadata = {"name": "gflock_v0", "render_modes": ["human", "rgb_array"], "render_fps": 5,
                "is_parallelizable": True}

    def __init__(self, scenario: ScenarioSpec = "tunnel", n_agents: int = 20, render_mode: str | None = None,
                 max_cycles: int | None = None, reward: RewardConfig | None = None,
                 fitness: Fitness | None = None, render_width: int = 720, trail: int = 20,
                 **config: Any):
        self.config = SimConfig.from_kwargs(**config)
        check_int("n_agents", n_agents, 1, MAX_AGENTS)
        self.spec = scenario
        self.scenario = resolve_scenario(scenario, n_agents, self.config)  # layout seed 0 until reset
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        if max_cycles is not None and (isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer))
                                       or max_cycles < 1):
            raise ValueError(f"max_cycles must be an int >= 1 or None, got {max_cycles!r}")
        self.render_mode = render_mode
        self.max_cycles = max_cycles
        self.reward = RewardConfig() if reward is None else reward
        if not callable(self.reward):
            raise ValueError(f"reward must be a RewardConfig or a callable (d_before, d_after, died, arrived) "
                             f"-> rewards, got {type(self.reward).__name__}: {self.reward!r:.60}")
        self.fitness = fitness
        self.n_robots = int(n_agents)
        self.metadata = {**self.metadata, "render_fps": max(1, int(round(1.0 / self.config.dt)))}
        self.possible_agents = [f"robot_{i}" for i in range(self.n_robots)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        obs_space = robot_observation_space(self.config)
        dv_max = self.config.a_max * self.config.dt
        # One space object per robot: PettingZoo seeds each robot's space separately.
        self._obs_spaces = {a: spaces.Box(obs_space.low, obs_space.high, dtype=np.float32)
                            for a in self.possible_agents}
        self._act_spaces = {a: spaces.Box(-dv_max, dv_max, shape=(2,), dtype=np.float32)
                            for a in self.possible_agents}
        N = self.n_robots
        vmax = self.config.v_max
        self.state_space = spaces.Box(
            low=np.concatenate([np.full(2 * N, -np.inf), np.full(2 * N, -vmax), np.zeros(2 * N)]).astype(np.float32),
            high=np.concatenate([np.full(2 * N, np.inf), np.full(2 * N, vmax), np.ones(2 * N)]).astype(np.float32),
            dtype=np.float32)
        self._rng: np.random.Generator | None = None
        self._sim: Simulator | None = None
        self._metrics: dict[str, float] | None = None
        self.layout_seed: int | None = None
        from .render import MAX_TRAIL, MAX_WIDTH
        render_width = check_int("render_width (pixels)", render_width, 16, MAX_WIDTH)
        trail = check_int("trail", trail, 0, MAX_TRAIL)
        self._trail: deque = deque(maxlen=trail + 1)
        self._renderer = None
        self._viewer = None
        self._render_size = (render_width, trail)
        if render_mode is not None:
            self._renderer = self._make_renderer()

    def _make_renderer(self):
        from .render import Renderer
        width, trail = self._render_size
        return Renderer(self.scenario, width=width, trail=trail, config=self.config)

    # Spaces ----------------------------------------------------------------------
    def robot_index(self, agent: str) -> int:
        """Index of ``agent`` (``"robot_i"``) in the simulator's arrays."""
        try:
            return self._index[agent]
        except (KeyError, TypeError):
            raise ValueError(f"unknown agent {agent!r}; agents are robot_0 .. robot_{self.n_robots - 1}") from None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[self.possible_agents[self.robot_index(agent)]]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[self.possible_agents[self.robot_index(agent)]]

    # Views of the simulation -----------------------------------------------------
    @property
    def simulator(self) -> Simulator:
        """The underlying batch-of-one :class:`~flock_envs.dynamics.Simulator`."""
        if self._sim is None:
            raise RuntimeError("call reset() first")
        return self._sim

    @property
    def sensing(self) -> Sensing:
        """Exact float64 sensing-layer output of the current state (batch of one)."""
        return self.simulator.sensing()

    @property
    def horizon(self) -> int:
        """Steps before truncation: ``min(max_cycles, config.max_steps)``."""
        steps = self.config.max_steps
        return steps if self.max_cycles is None else min(int(self.max_cycles), steps)

    def state(self) -> np.ndarray:
        """Global state, float32 ``(6N,)``: positions, velocities (x, y per robot), alive, arrived."""
        s = self.simulator.state
        return np.concatenate([s.pos[0].ravel(), s.vel[0].ravel(), s.alive[0], s.arrived[0]]).astype(np.float32)

    def episode_metrics(self) -> dict[str, float]:
        """Metrics of the episode that just ended (``flock_envs.METRIC_NAMES`` and factors)."""
        if self._metrics is None:
            raise RuntimeError("the episode has not ended yet (metrics are per episode)")
        return dict(self._metrics)

    # Episode ---------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            (seed,) = resolve_seeds([seed])
            self._rng = np.random.default_rng(seed)
            self.layout_seed = seed
        else:
            if self._rng is None:
                self._rng = np.random.default_rng()
            self.layout_seed = int(self._rng.integers(2**31 - 1))
        (layout,) = resolve_layouts(self.spec, self.n_robots, self.config, [self.layout_seed])
        if layout is not self.scenario:
            self.scenario = layout
            if self._renderer is not None:
                self._renderer = self._make_renderer()
        state = spawn_batch(self.scenario, self.n_robots, self.config, [self.layout_seed])
        self._sim = Simulator(self.scenario, self.config, state)
        self._metrics = None
        self.agents = self.possible_agents[:]
        self._trail.clear()
        if self.render_mode is not None:
            self._trail.append(state.pos[0].copy())
        obs = self._observations()
        infos = self._infos(self.agents)
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def _observations(self) -> dict[str, np.ndarray]:
        o = robot_observations(self.sensing, self._sim.state)[0]
        return {a: o[self._index[a]] for a in self.agents}

    def _infos(self, agents: list[str]) -> dict[str, dict[str, Any]]:
        """``{"context": rule name}`` for robots in the flock, ``{"outcome": "died" | "arrived"}`` for the others."""
        s = self._sim.state
        ctx, active, arrived = self.sensing.context[0], s.active[0], s.arrived[0]
        infos = {}
        for a in agents:
            i = self._index[a]
            infos[a] = {"context": RULES[ctx[i]]} if active[i] else \
                {"outcome": "arrived" if arrived[i] else "died"}
        return infos

    def _dv(self, actions: Mapping[str, Any]) -> np.ndarray:
        """Validate the action dict and scatter it into a ``(1, N, 2)`` float64 array."""
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions must be a dict {{agent: dv}}, got {type(actions).__name__}")
        live = set(self.agents)
        extra = [a for a in actions if a not in live]
        if extra:
            a = extra[0]
            why = "is not in env.agents (it has terminated)" if a in self._index else "is unknown"
            raise ValueError(f"action for agent {a!r}, which {why}; live agents: {len(self.agents)}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing action for live agent(s) {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        dv = np.zeros((1, self.n_robots, 2))
        for a, value in actions.items():  # the dict API is per agent by nature
            try:
                v = as_real_array(value, name=f"action for {a}")
            except TypeError as exc:
                raise ValueError(str(exc)) from None
            if v.shape != (2,):
                raise ValueError(f"action for {a} must have shape (2,), got {v.shape}")
            if not np.isfinite(v).all():
                raise ValueError(f"action for {a} is {v.tolist()} (must be finite)")
            dv[0, self._index[a]] = v
        return dv

    def step(self, actions: Mapping[str, Any]):
        sim = self.simulator
        if not self.agents:
            raise RuntimeError("the episode is over; call reset()")
        dv = self._dv(actions)
        s = sim.state
        was_active = s.active[0].copy()
        d_before = target_distance(s.pos[0], self.scenario)
        sim.step(dv=dv)
        died = was_active & ~s.alive[0]
        arrived = was_active & s.arrived[0]
        stepped = self.agents
        idx = np.array([self._index[a] for a in stepped])
        acting = np.zeros(self.n_robots, dtype=bool)
        acting[idx] = True
        reward = check_robot_rewards(self.reward(d_before, target_distance(s.pos[0], self.scenario), died, arrived),
                                     acting, self.reward)
        truncate = s.steps >= self.horizon
        finished = (died | arrived)[idx]
        observations = self._observations()  # still keyed by the robots that acted
        rewards = dict(zip(stepped, reward[idx].tolist()))
        terminations = dict(zip(stepped, finished.tolist()))
        truncations = dict(zip(stepped, (~finished & truncate).tolist()))
        infos = self._infos(stepped)
        self.agents = [a for a, f in zip(stepped, finished) if not (f or truncate)]
        if not self.agents:
            self._metrics = self._compute_metrics()
            for a in stepped:
                infos[a]["episode"] = dict(self._metrics)
        if self.render_mode is not None:
            self._trail.append(s.pos[0].copy())
            if self.render_mode == "human":
                self.render()
        return observations, rewards, terminations, truncations, infos

    def _compute_metrics(self) -> dict[str, float]:
        sim = self._sim
        # A max_cycles shorter than time_limit is the episode's time limit (never-arriving
        # robots count as that time in average_time). It is passed on its own, not as a
        # SimConfig: max_cycles * dt may be below the smallest time_limit a config accepts.
        limit = None if self.horizon == self.config.max_steps else self.horizon * self.config.dt
        m = episode_metrics(sim.series, sim.state, self.config, self.fitness, time_limit=limit)
        return {k: float(v[0]) for k, v in m.items()}

    # Rendering -------------------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("You are calling render() without a render_mode; pass "
                                  "render_mode='rgb_array' or 'human' to parallel_env().")
            return None
        s = self.simulator.state
        trail = list(self._trail)[:-1]
        frame = self._renderer.frame(s.pos[0], s.alive[0], s.arrived[0], trail=trail, time=s.steps * self.config.dt)
        if self.render_mode == "rgb_array":
            return frame
        if self._viewer is None:
            from .render import HumanViewer
            self._viewer = HumanViewer(title=f"flock_envs {scenario_label(self.spec)}", fps=self.metadata["render_fps"])
        self._viewer.show(frame)
        return None

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
