"""Gymnasium face: one step = one whole episode flown with the 20 rule weights.

``GFlock-Tunnel-v0`` (and ``GFlock-Open-v0``) turn rule tuning into a one-step
(contextual-bandit) problem: the action is a rule set, the episode is flown by the
batched simulator, the reward is minus its fitness. :class:`GFlockParamEnv` flies one
episode per step; :class:`GFlockParamVectorEnv` (``gym.make_vec``) flies ``K``
weight vectors as one batch. Both go through :class:`ParamEpisodes`, so the two
faces share a single code path to :class:`~flock_envs.dynamics.Simulator` and
:func:`~flock_envs.metrics.episode_metrics`.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from ..dynamics import Simulator
from ..evaluate import check_batch_memory, spawn_batch
from ..metrics import Fitness, episode_metrics
from ..models import get_rule_model
from ..params import SimConfig
from ..scenarios import Scenario, ScenarioSpec, resolve_layouts, resolve_scenario, scenario_label
from .render import HumanViewer, Renderer

#: Reward modes: ``"neg"`` gives ``-F``; ``"neg_log"`` gives ``-log F`` (F clipped below at
#: the smallest positive float), which keeps rewards O(1-10) for RL although F spans decades.
REWARD_MODES = ("neg", "neg_log")
RENDER_MODES = ["rgb_array", "human"]
RENDER_FPS = 20
#: Start-layout seeds are drawn from the env's ``np_random`` in ``[0, LAYOUT_SEED_HIGH)``.
LAYOUT_SEED_HIGH = 2**31 - 1
#: Layouts kept by layout seed (least recently used dropped first; a larger batch keeps all of its own).
LAYOUT_CACHE = 1024


def _config_feature(field: str, scale: float, meaning: str):
    """An observation entry ``config.<field> / scale``, bounded by the field's declared upper bound."""
    high = SimConfig.__dataclass_fields__[field].metadata["high"] / scale
    return (field, meaning, lambda sc, c, n: getattr(c, field) / scale, high)


#: The constant observation, entry by entry: ``(name, meaning, value(scenario, config,
#: n_agents), upper bound)``; every entry is >= 0. It describes the task (so one policy
#: could serve several configurations) and is never all zeros: entry 0 is a constant
#: bias, because linear policies such as ARS have none.
OBSERVATION_FEATURES: tuple[tuple[str, str, Callable[[Scenario, SimConfig, int], float], float], ...] = (
    ("bias", "constant 1.0", lambda sc, c, n: 1.0, 1.0),
    ("n_agents", "robots per episode / 100", lambda sc, c, n: n / 100.0, 1e4),
    _config_feature("time_limit", 100.0, "episode time limit / 100 s"),
    _config_feature("dt", 1.0, "control step in s"),
    _config_feature("v_max", 10.0, "speed limit / 10 m/s"),
    _config_feature("a_max", 10.0, "acceleration limit / 10 m/s^2"),
    ("target_distance", "start-region centre to target centre / 100 m",
     lambda sc, c, n: float(np.linalg.norm(sc.target - (sc.start_low + sc.start_high) / 2.0)) / 100.0, 1e4),
    ("target_radius", "target radius / 10 m", lambda sc, c, n: sc.target_radius / 10.0, 1e4),
    ("n_obstacles", "number of obstacle polygons (arena walls included) / 10",
     lambda sc, c, n: len(sc.obstacles) / 10.0, 1e4),
)
OBSERVATION_NAMES: tuple[str, ...] = tuple(f[0] for f in OBSERVATION_FEATURES)
OBSERVATION_HIGH = np.array([f[3] for f in OBSERVATION_FEATURES], dtype=np.float32)


def draw_layout_seed(rng: np.random.Generator) -> int:
    """The next episode's start-layout seed, drawn from an env's generator."""
    return int(rng.integers(0, LAYOUT_SEED_HIGH))


class ParamEpisodes:
    """What both parameter envs share: configuration, spaces, flying, rewards, frames.

    Args:
        scenario: a scenario spec: registered name (``flock_envs.scenarios.SCENARIOS``),
            :class:`~flock_envs.scenarios.Scenario` or builder ``(n_agents, config, rng)``.
            An episode of layout seed ``s`` flies ``resolve_layouts(scenario, ..., [s])``
            (a new map per episode for a family such as ``"random"``).
        n_agents: robots per episode (>= 1).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``; any mode records trajectories.
        reward_mode: one of :data:`REWARD_MODES`.
        fitness: fitness object (default :class:`~flock_envs.metrics.ProductFitness`).
        model: the rule model whose vector is the action (:mod:`flock_envs.models`; default the
            paper's 20 weights): the action space is its box.
        **config: :class:`~flock_envs.params.SimConfig` fields (and ``platform``); unknown keys
            raise ``ValueError``.
    """

    def __init__(self, scenario: ScenarioSpec = "tunnel", n_agents: int = 20, render_mode: str | None = None,
                 reward_mode: str = "neg", fitness: Fitness | None = None, model: Any = None, **config: Any):
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
        if fitness is not None and not callable(fitness):
            raise TypeError(f"fitness must be callable (a Fitness object), got {fitness!r}")
        self.config = SimConfig.from_kwargs(**config)
        self.spec = scenario
        self.label = scenario_label(scenario)
        self.scenario = resolve_scenario(scenario, n_agents, self.config)  # layout seed 0
        self.n_agents = int(n_agents)
        self.render_mode = render_mode
        self.reward_mode = reward_mode
        self.fitness = fitness
        self.observation_space = spaces.Box(np.zeros_like(OBSERVATION_HIGH), OBSERVATION_HIGH, dtype=np.float32)
        self.observation = self.observe(self.scenario)  # of layout seed 0 (every episode's, for a fixed map)
        self.model = get_rule_model(model)
        self.action_space = spaces.Box(self.model.low.astype(np.float32), self.model.high.astype(np.float32),
                                       shape=(self.model.dim,), dtype=np.float32)
        self.trajectory: list | None = None  # of the last flown batch, when rendering
        self.flown: tuple[Scenario, ...] = ()  # the layouts of the last flown batch
        self._by_seed: OrderedDict[int, Scenario] = OrderedDict()
        self._renderers: dict[int, Renderer] = {}
        self._viewer: HumanViewer | None = None

    def observe(self, layout: Scenario) -> np.ndarray:
        """The constant observation of an episode on ``layout``, ``(9,)`` float32."""
        obs = np.array([f[2](layout, self.config, self.n_agents) for f in OBSERVATION_FEATURES], dtype=np.float32)
        if obs not in self.observation_space:
            bad = [n for n, v, h in zip(OBSERVATION_NAMES, obs, OBSERVATION_HIGH) if not 0 <= v <= h]
            raise ValueError(f"observation entries {bad} fall outside their declared bounds [0, high]")
        return obs

    def layouts(self, seeds: Sequence[int]) -> tuple[Scenario, ...]:
        """The layout of each layout seed (the same object for a fixed map).

        The layouts of the last :data:`LAYOUT_CACHE` seeds used are kept, and always all
        of this call's (a batch of more sub-envs than that keeps its own), so the
        ``reset`` that shows a batch its observations and the ``step`` that flies it
        build each layout once.
        """
        wanted = list(dict.fromkeys(seeds))
        missing = [s for s in wanted if s not in self._by_seed]
        if missing:
            self._by_seed.update(zip(missing, resolve_layouts(self.spec, self.n_agents, self.config, missing)))
        for s in wanted:  # least recently used first
            self._by_seed.move_to_end(s)
        while len(self._by_seed) > max(LAYOUT_CACHE, len(wanted)):
            self._by_seed.popitem(last=False)
        return tuple(self._by_seed[s] for s in seeds)

    def observe_layouts(self, layouts: Sequence[Scenario]) -> np.ndarray:
        """``(len(layouts), 9)`` float32: :meth:`observe` of each layout, once per distinct one."""
        rows: dict[int, np.ndarray] = {}
        for sc in layouts:
            if id(sc) not in rows:
                rows[id(sc)] = self.observe(sc)
        return np.stack([rows[id(sc)] for sc in layouts])

    def observations(self, seeds: Sequence[int]) -> np.ndarray:
        """``(len(seeds), 9)`` float32: the observation of each layout seed's episode."""
        return self.observe_layouts(self.layouts(seeds))

    def check_memory(self, episodes: int) -> None:
        """Refuse (:class:`~flock_envs.params.MemoryLimitError`) a batch of ``episodes`` that
        cannot fit, before any of its layouts is built or robot spawned."""
        check_batch_memory(episodes, self.n_agents, self.config, record_trajectory=self.render_mode is not None)

    def check_actions(self, actions: Any, batch: int | None) -> np.ndarray:
        """Validated float64 vectors: ``(dim,)`` -> ``(1, dim)`` when ``batch`` is None, else ``(batch, dim)``."""
        shape = np.shape(actions)
        dim = self.model.dim
        expected = (dim,) if batch is None else (batch, dim)
        if shape != expected:
            raise ValueError(f"action must have shape {expected}, got shape {shape}")
        return self.model.validate(actions, name="action" if batch is None else "actions")

    def fly(self, weights: np.ndarray, seeds: Sequence[int]) -> dict[str, np.ndarray]:
        """Fly row ``k`` of ``weights (K, 20)`` from start layout ``seeds[k]``, all as one batch.

        Returns:
            ``{metric: (K,)}``: every order parameter, the fitness and its factors.
        """
        self.check_memory(len(seeds))
        layouts = self.layouts(seeds)
        state = spawn_batch(layouts, self.n_agents, self.config, list(seeds))
        sim = Simulator(layouts, self.config, state, record_trajectory=self.render_mode is not None)
        if self.model.is_paper:
            sim.run(weights)
        else:
            sim.fly(self.model, *self.model.split(weights))
        self.trajectory = sim.trajectory
        self.flown = layouts
        return episode_metrics(sim.series, sim.state, self.config, self.fitness)

    def rewards(self, metrics: dict[str, np.ndarray]) -> np.ndarray:
        """``(K,)`` float64 rewards from the fitness, per :attr:`reward_mode`."""
        fitness = np.asarray(metrics["fitness"], dtype=np.float64)
        if self.reward_mode == "neg":
            return -fitness
        if (fitness < 0).any() or not np.isfinite(fitness).all():
            raise ValueError(f"reward_mode='neg_log' needs a finite fitness >= 0, got {fitness}")
        return -np.log(np.maximum(fitness, np.finfo(np.float64).tiny))

    @staticmethod
    def info(metrics: dict[str, np.ndarray], k: int, layout_seed: int) -> dict[str, Any]:
        """Episode ``k``'s metrics as python floats, plus its start-layout seed."""
        out: dict[str, Any] = {name: float(v[k]) for name, v in metrics.items()}
        out["layout_seed"] = int(layout_seed)
        return out

    def renderer(self, layout: Scenario) -> Renderer:
        """The renderer of ``layout`` (kept for the last few layouts drawn)."""
        key = id(layout)
        if key not in self._renderers:
            if len(self._renderers) >= 8:
                self._renderers.clear()
            self._renderers[key] = Renderer(layout, config=self.config)
        return self._renderers[key]

    def frame(self, k: int, pending_seed: int | None) -> np.ndarray:
        """Episode ``k`` of the last flown batch (final state, with trails); before any
        flight, the start layout of ``pending_seed``."""
        if self.trajectory is None:
            if pending_seed is None:
                raise RuntimeError("nothing to render: call reset() first")
            (layout,) = self.layouts([pending_seed])
            state = spawn_batch(layout, self.n_agents, self.config, [pending_seed])
            return self.renderer(layout).frame(state.pos[0], state.alive[0], state.arrived[0])
        return self.renderer(self.flown[k]).frame_at(self.trajectory, -1, k)

    def render(self, pending_seeds: Sequence[int | None]) -> tuple[np.ndarray, ...] | None:
        """What ``render()`` returns for ``len(pending_seeds)`` sub-envs: a tuple of frames in
        ``"rgb_array"`` mode; ``None`` in ``"human"`` mode (sub-env 0 is shown) and without a mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' "
                            "or 'human' when making the env")
            return None
        if self.render_mode == "human":
            if self._viewer is None:
                self._viewer = HumanViewer(title=f"flock_envs {self.label}", fps=RENDER_FPS)
            self._viewer.show(self.frame(0, pending_seeds[0]))
            return None
        return tuple(self.frame(k, seed) for k, seed in enumerate(pending_seeds))

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None


_DOC_ARGUMENTS = """
    ## Arguments

    * ``scenario``: a registered name (``"tunnel"`` for ``GFlock-Tunnel-v0``, ``"open"`` for
      ``GFlock-Open-v0``, ``"random"`` for ``GFlock-Random-v0``: set by the registration), a
      :class:`flock_envs.scenarios.Scenario` or a builder ``(n_agents, config, rng) -> Scenario``.
      Each episode's layout comes from its layout seed, so a family draws a new map per reset.
    * ``n_agents``: robots per episode (default 20).
    * ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.
    * ``reward_mode``: ``"neg"`` (default, reward ``-F``) or ``"neg_log"`` (reward ``-log F``).
    * ``fitness``: a fitness object (default :class:`flock_envs.metrics.ProductFitness`).
    * ``model``: the rule model whose vector is the action (``"gflock"``, the paper's 20
      weights, by default; ``"gflock-brake"``: 34 parameters; see :mod:`flock_envs.models`).
    * ``platform``: a platform profile (``flock_envs.platforms.PLATFORMS``); the fields
      below override its values.
    * any :class:`flock_envs.params.SimConfig` field as a keyword, e.g. ``time_limit=60``,
      ``dt=0.1``; an unknown keyword raises ``ValueError`` naming it. The realism options
      (``position_noise``, ``latency``, ``packet_loss``, ``wind_speed``, ``failure_rate``, ...;
      all off by default, ``flock_envs.params.ROBOTSIM_LIKE``) fly every episode under
      imperfect sensing, actuation and wind; the info's ``failure_rate`` and
      ``collision_rate`` split ``death_rate`` by cause.
"""


class GFlockParamEnv(gym.Env):
    __doc__ = """Tune the 20 G-flocking rule weights: one step flies one whole swarm episode.

    ## Description

    A swarm of ``n_agents`` robots starts in the start region of the scenario and must
    reach the target through a tunnel, past a non-convex pocket and a convex obstacle
    (scenario ``tunnel``; ``open`` has the arena walls only). Every robot applies the rule
    of its sensed context (free flight, obstacle on one side, confined, near target), each
    rule weighting the five terms repulsion, alignment, attraction, obstacle avoidance and
    target. The action chooses those 20 weights; the step flies the episode to its end
    (all robots arrived or dead, or the time limit) with the batched simulator.

    ## Action Space

    ``Box(0, 1, (20,), float32)``: the weights in ``flock_envs.params.WEIGHTS`` order,
    index ``rule * 5 + term`` (``WEIGHT_NAMES[i]`` names entry ``i``). NaN/inf, a wrong
    shape or a value outside ``[0, 1]`` raises ``ValueError`` naming it. With ``model=``, the
    box of that rule model (its 20 weights, then its own parameters). For agents that
    want ``[-1, 1]`` use ``gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)``.

    ## Observation Space

    A constant ``Box(0, OBSERVATION_HIGH, (9,), float32)`` describing the task
    (``OBSERVATION_NAMES``): ``[1.0 (bias), n_agents / 100, time_limit / 100 s, dt s,
    v_max / 10 m/s, a_max / 10 m/s^2, start-to-target distance / 100 m,
    target_radius / 10 m, number of obstacles / 10]``.

    ## Rewards

    ``-F`` with ``F`` the episode fitness (:class:`flock_envs.metrics.ProductFitness`:
    smaller is better), or with ``reward_mode="neg_log"`` ``-log F`` (``F`` clipped below
    at the smallest positive float), which is better scaled for RL since ``F`` spans
    many decades. ``info`` holds every metric as a python float (``aggregation``,
    ``anisotropy``, ``average_time``, ``uniformity``, ``death_rate``, ``fitness``,
    ``arrival_rate``, ``episode_steps``, ``episode_time`` and the ``*_factor`` terms of
    ``F``) plus the ``layout_seed`` flown.

    ## Starting State

    Random start positions in the start region (minimum spacing ``spawn_spacing``) and
    velocities of ``initial_speed`` in random directions, from a layout seed drawn from
    the env's ``np_random`` at ``reset`` (returned as ``info["layout_seed"]``), so
    ``reset(seed=s)`` makes the episodes reproducible. ``options`` is ignored.

    ## Episode End

    Every step ends its episode: ``terminated=True``, ``truncated=False`` (the simulated
    time limit is part of the episode, not a truncation of the bandit problem). Stepping
    again without ``reset`` flies a fresh layout drawn from ``np_random``.
    """ + _DOC_ARGUMENTS

    metadata = {"render_modes": RENDER_MODES, "render_fps": RENDER_FPS}

    def __init__(self, scenario: ScenarioSpec = "tunnel", n_agents: int = 20, render_mode: str | None = None,
                 reward_mode: str = "neg", fitness: Fitness | None = None, **config: Any):
        self.core = ParamEpisodes(scenario, n_agents, render_mode, reward_mode, fitness, **config)
        self.render_mode = render_mode
        self.observation_space = self.core.observation_space
        self.action_space = self.core.action_space
        self._layout_seed: int | None = None  # the episode the next step flies

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._layout_seed = draw_layout_seed(self.np_random)
        self.core.trajectory = None
        if self.render_mode == "human":
            self.render()
        return self.core.observations([self._layout_seed])[0], {"layout_seed": self._layout_seed}

    def step(self, action: Any):
        weights = self.core.check_actions(action, batch=None)
        if self._layout_seed is None:
            self._layout_seed = draw_layout_seed(self.np_random)
        seed, self._layout_seed = self._layout_seed, None
        metrics = self.core.fly(weights, [seed])
        reward = float(self.core.rewards(metrics)[0])
        info = self.core.info(metrics, 0, seed)
        if self.render_mode == "human":
            self.render()
        return self.core.observe(self.core.flown[0]), reward, True, False, info

    def render(self):
        frames = self.core.render([self._layout_seed])
        return None if frames is None else frames[0]

    def close(self):
        self.core.close()


class GFlockParamVectorEnv(gym.vector.VectorEnv):
    __doc__ = """``num_envs`` parameter episodes per step, flown as one batched simulation.

    Made by ``gym.make_vec("GFlock-Tunnel-v0", num_envs=K)`` (the registered
    ``vector_entry_point``). Sub-env ``i`` behaves exactly like a
    :class:`GFlockParamEnv` reset with seed ``seed + i`` (or ``seed[i]`` for a list):
    it has its own generator from which its layout seeds are drawn, so the results equal
    those of ``gym.make_vec(..., vectorization_mode="sync")`` -- without K separate
    simulations. A ``num_envs`` whose batch cannot fit in memory is refused when the env
    is made (``flock_envs.params.MemoryLimitError``, naming the estimate); a fixed map
    is built once for all sub-envs.

    ## Action Space

    ``Box(0, 1, (K, 20), float32)``: one weight vector per sub-env (see
    :class:`GFlockParamEnv`).

    ## Observation Space

    ``Box(0, OBSERVATION_HIGH, (K, 9), float32)``: the constant task description, one row per sub-env.

    ## Rewards

    ``(K,)`` float64, ``-F`` or ``-log F`` per sub-env, as in :class:`GFlockParamEnv`.

    ## Starting State

    As in :class:`GFlockParamEnv`, one generator per sub-env; ``reset(seed=s)`` seeds
    sub-env ``i`` with ``s + i``, ``reset(seed=[s_0, ...])`` with ``s_i`` (a ``None``
    entry keeps that sub-env's generator). ``options`` is ignored.

    ## Episode End

    Every step ends every episode (``terminated`` all True, ``truncated`` all False)
    and, with ``AutoresetMode.SAME_STEP``, resets each sub-env in the same step: the
    returned observations and top-level ``infos`` (``layout_seed``) are those of the new
    episodes, and the finished episodes' metrics are in ``infos["final_info"]`` as a
    dict of ``(K,)`` arrays (``infos["final_info"]["fitness"]``), with the Gymnasium
    ``"_<key>"`` masks and ``infos["final_obs"]``, exactly as ``SyncVectorEnv`` lays them
    out. ``render()`` returns a tuple of ``K`` frames (``"rgb_array"``); ``"human"``
    shows sub-env 0.
    """ + _DOC_ARGUMENTS.replace("## Arguments\n", "## Arguments\n\n    * ``num_envs``: K, the batch size.")

    metadata = {"render_modes": RENDER_MODES, "render_fps": RENDER_FPS,
                "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, scenario: ScenarioSpec = "tunnel", n_agents: int = 20,
                 render_mode: str | None = None, reward_mode: str = "neg",
                 fitness: Fitness | None = None, **config: Any):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.core = ParamEpisodes(scenario, n_agents, render_mode, reward_mode, fitness, **config)
        self.core.check_memory(int(num_envs))  # refused here, before reset builds num_envs layouts
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.single_observation_space = self.core.observation_space
        self.single_action_space = self.core.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator] | None = None
        self._layout_seeds: list[int] | None = None

    def _observations(self) -> np.ndarray:
        return self.core.observations(self._layout_seeds)

    def _reset_infos(self) -> dict[str, Any]:
        return {"layout_seed": np.array(self._layout_seeds, dtype=np.int64),
                "_layout_seed": np.ones(self.num_envs, dtype=bool)}

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed as a list must have num_envs={self.num_envs} entries, got {len(seeds)}")
        super().reset(seed=seeds[0])
        # As GFlockParamEnv.reset(seed=s_i) per sub-env: a seed makes a new generator, no seed
        # keeps the current one (fresh entropy the first time).
        old = self._rngs or [None] * self.num_envs
        self._rngs = [seeding.np_random(s)[0] if s is not None or rng is None else rng
                      for s, rng in zip(seeds, old)]
        self._layout_seeds = [draw_layout_seed(rng) for rng in self._rngs]
        self.core.trajectory = None
        if self.render_mode == "human":
            self.render()
        return self._observations(), self._reset_infos()

    def step(self, actions: Any):
        if self._layout_seeds is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        weights = self.core.check_actions(actions, batch=self.num_envs)
        flown = self._layout_seeds
        metrics = self.core.fly(weights, flown)
        rewards = self.core.rewards(metrics)
        final_obs = np.empty(self.num_envs, dtype=object)
        for i, row in enumerate(self.core.observe_layouts(self.core.flown)):  # K small rows, not robots
            final_obs[i] = row
        final_info = {name: np.asarray(v, dtype=np.float64) for name, v in metrics.items()}
        final_info["layout_seed"] = np.array(flown, dtype=np.int64)
        final_info.update({f"_{name}": np.ones(self.num_envs, dtype=bool) for name in list(final_info)})
        # SAME_STEP autoreset: the next episodes' layouts come from each sub-env's generator.
        self._layout_seeds = [draw_layout_seed(rng) for rng in self._rngs]
        infos = {"final_obs": final_obs, "_final_obs": np.ones(self.num_envs, dtype=bool),
                 "final_info": final_info, "_final_info": np.ones(self.num_envs, dtype=bool),
                 **self._reset_infos()}
        if self.render_mode == "human":
            self.render()
        return (self._observations(), rewards, np.ones(self.num_envs, dtype=bool),
                np.zeros(self.num_envs, dtype=bool), infos)

    def render(self):
        return self.core.render(self._layout_seeds or [None] * self.num_envs)

    def close_extras(self, **kwargs: Any) -> None:
        self.core.close()
