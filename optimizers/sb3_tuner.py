"""Stable-Baselines3 as tuners of the rule weights (extra ``sb3``), run by the one tuning loop.

Each method is an ask/tell strategy registered with :func:`optimizers.tuning.register_tuner`
and driven by :func:`optimizers.tuning.tune`, like the GA and CMA-ES: SB3's own ``learn()``
runs in a worker thread (:class:`optimizers.driven.DrivenStrategy`) against an environment
that does not fly anything itself. Every action SB3 takes is a candidate rule set (the
action in ``[-1, 1]^dim`` rescaled onto the bounds); the loop flies a round of them on the
round's common layouts (``training_seeds(seed, g, eval_seeds)``) and hands back the
reward, ``-log F`` for the fitness objective (``F`` spans decades, its log is RL-sized) and
``-objective`` otherwise. The observation is the constant ``[1.0]``: each episode is one
bandit step.

* ``"ars"`` (sb3-contrib): Augmented Random Search with a linear policy. With the
  constant observation ``[1]`` the policy's weight vector is the action, so ARS searches
  the action directly: ``population = 2 * n_delta`` candidates per iteration (one round),
  the update uses the best ``n_top = n_delta / 2`` directions, noise ``delta_std`` and step
  ``learning_rate`` default to :data:`ARS_ACTION_STEP` in action units. It starts at BREAM.
* ``"ppo"``, ``"sac"`` (stable-baselines3): ``population`` parallel one-step envs, so a
  round is one vectorised step of ``population`` actions; PPO updates after each round
  (``gamma=0``, initial action noise ``log_std_init=-1``), SAC takes ``population``
  gradient steps per round after a first round of uniformly random actions. Their
  policies start near the centre of the box.

**Resume.** SB3 keeps its state in torch tensors and optimizers, which are not replayed
from a file. Instead a resume rebuilds the model from the seed and re-runs ``learn()``
deterministically from the start, telling it the recorded rewards of every recorded
round instead of flying them; the loop checks that each replayed round asks exactly the
recorded actions (so a history another run, seed or library version wrote is refused)
and flies only the rounds still owed. No file is unpickled, and a run killed anywhere
ends with the same ``best_rules.json`` as an uninterrupted one. Torch runs on one
intra-op thread while a tuner runs, so the numbers do not depend on ``OMP_NUM_THREADS``.
"""

from __future__ import annotations

import copy
import os
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

from flock_envs.params import check_int

from .driven import DrivenStrategy
from .objectives import FitnessObjective, make_objective
from .tuning import TuneResult, register_tuner, resume_tuning, tune

METHODS = ("ars", "ppo", "sac")
INSTALL_HINT = 'pip install "flock-envs[sb3]"'
#: ARS exploration noise and step size, in action units (the action spans [-1, 1], so
#: 0.1 is 0.05 in weight units).
ARS_ACTION_STEP = 0.1


def require_sb3() -> tuple[Any, Any]:
    """``(stable_baselines3, sb3_contrib)``, or an ImportError that says how to install them."""
    try:
        import sb3_contrib
        import stable_baselines3
    except ImportError as exc:
        raise ImportError(f"the SB3 tuners need stable-baselines3 and sb3-contrib ({exc}); "
                          f"install them with: {INSTALL_HINT}") from exc
    return stable_baselines3, sb3_contrib


class _ConstantEnv(gym.Env):
    """The spaces SB3 builds its model for: observation ``[1.0]``, action ``[-1, 1]^dim``.

    It is never stepped: the strategies route every action to the tuning loop.
    """

    def __init__(self, dim: int):
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        return np.ones(1, dtype=np.float32), {}

    def step(self, action):  # pragma: no cover - never called
        raise RuntimeError("the SB3 tuners' env is not stepped; the tuning loop flies the actions")


class SB3Strategy(DrivenStrategy):
    """ARS, PPO or SAC as the loop's ask/tell strategy (see the module doc).

    Args:
        method: ``"ars"``, ``"ppo"`` or ``"sac"``.
        dim, bounds: the search space.
        population: candidates per round (ARS: even, ``2 * n_delta``; PPO: >= 2).
        generations: rounds (the SB3 budget is ``generations x population`` actions).
        seed: the SB3 model's seed.
        x0: ARS's start point (BREAM).
        objective: the run's objective (rewards are ``-log F`` for the fitness, else ``-value``).
        hyperparams: keyword arguments of the SB3 constructor, overriding the defaults.
    """

    def __init__(self, method: str, dim: int, bounds: Any, *, population: int, generations: int, seed: int,
                 x0: Any = None, objective: Any = None, hyperparams: Mapping[str, Any] | None = None):
        super().__init__(method)
        if method not in METHODS:
            raise ValueError(f"unknown SB3 method {method!r}; choose from {list(METHODS)}")
        check_int("population", population, 1)
        check_int("generations", generations, 1)
        sb3, _ = require_sb3()
        import torch as th

        self._th = th
        self._threads = th.get_num_threads()
        th.set_num_threads(1)  # one intra-op thread: results independent of OMP_NUM_THREADS
        b = np.asarray(bounds, dtype=np.float64)
        self.lower, self.upper = b[:, 0], b[:, 1]
        self.dim, self.population, self.generations = int(dim), int(population), int(generations)
        self.objective = make_objective(objective)
        self.hyperparams = dict(hyperparams or {})
        self.total = self.generations * self.population
        self.model = self._build(method, sb3, seed, x0)

    # ---- actions <-> weights, scores -> rewards
    def to_weights(self, actions: Any) -> np.ndarray:
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        return np.clip(self.lower + (a + 1.0) / 2.0 * (self.upper - self.lower), self.lower, self.upper)

    def to_action(self, weights: Any) -> np.ndarray:
        w = np.asarray(weights, dtype=np.float64)
        return 2.0 * (w - self.lower) / (self.upper - self.lower) - 1.0

    def rewards(self, scores: np.ndarray) -> np.ndarray:
        scores = np.asarray(scores, dtype=np.float64)
        if isinstance(self.objective, FitnessObjective):
            return -np.log(np.maximum(scores, np.finfo(np.float64).tiny))
        return -scores

    def evaluate_actions(self, actions: Any) -> np.ndarray:
        """Called from SB3's thread: the rewards of ``actions (P, dim)`` (one loop round)."""
        return self.rewards(self.request(self.to_weights(actions)))

    # ---- the SB3 models
    def _build(self, method: str, sb3: Any, seed: int, x0: Any) -> Any:
        if method == "ars":
            if self.population % 2:
                raise ValueError(f"method 'ars' needs an even population (2 x n_delta candidates), "
                                 f"got population={self.population}")
            n_delta = self.population // 2
            kwargs = dict(n_delta=n_delta, n_top=max(1, n_delta // 2), learning_rate=ARS_ACTION_STEP,
                          delta_std=ARS_ACTION_STEP, n_eval_episodes=1)
            kwargs.update(self.hyperparams)
            model = _ars_class()("LinearPolicy", _ConstantEnv(self.dim), seed=seed, **kwargs)
            model.tuning_strategy = self
            if model.pop_size != self.population:
                raise ValueError(f"ARS flies 2 x n_delta = {model.pop_size} candidates per round, "
                                 f"not population={self.population}")
            start = self.to_action(x0 if x0 is not None else (self.lower + self.upper) / 2)
            # With the observation [1] the linear policy's (dim, 1) weight matrix is the action.
            model.weights = self._th.as_tensor(start.astype(np.float32).ravel(), device=model.device)
            model.policy.load_from_vector(model.weights.cpu())
            return model
        env = _bridge_env_class()(self)
        if method == "ppo":
            if self.population < 2:
                raise ValueError(f"method 'ppo' needs population >= 2 (episodes per update), got {self.population}")
            kwargs = dict(n_steps=1, batch_size=self.population, n_epochs=10, gamma=0.0, gae_lambda=1.0,
                          ent_coef=0.0, learning_rate=3e-4, policy_kwargs={"log_std_init": -1.0})
            kwargs.update(self.hyperparams)
            return sb3.PPO("MlpPolicy", env, seed=seed, **kwargs)
        kwargs = dict(learning_starts=self.population, buffer_size=max(self.total, 1), batch_size=64,
                      gamma=0.0, train_freq=1, gradient_steps=self.population)
        kwargs.update(self.hyperparams)
        return sb3.SAC("MlpPolicy", env, seed=seed, **kwargs)

    def drive(self) -> None:
        self.model.learn(total_timesteps=self.total)

    def close(self, timeout: float = 60.0) -> None:
        super().close(timeout)
        self._th.set_num_threads(self._threads)


_CLASSES: dict[str, type] = {}


def _ars_class() -> type:
    """ARS whose candidates are scored by the tuning loop (built on first use: sb3 is an extra)."""
    if "ars" not in _CLASSES:
        require_sb3()
        import torch as th
        from sb3_contrib import ARS

        class LoopARS(ARS):
            """``ARS`` whose ``evaluate_candidates`` hands all ``2 n_delta`` candidates to the loop at once."""

            tuning_strategy: SB3Strategy

            def evaluate_candidates(self, candidate_weights, callback, async_eval):
                policy = copy.deepcopy(self.policy)
                obs = np.ones((1, 1), dtype=np.float32)
                actions = []
                for w in candidate_weights:
                    policy.load_from_vector(w.cpu())
                    actions.append(policy.predict(obs, deterministic=True)[0][0])
                callback.on_rollout_start()
                rewards = self.tuning_strategy.evaluate_actions(np.stack(actions))
                self.num_timesteps += len(actions)
                callback.on_rollout_end()
                return th.as_tensor(rewards, dtype=th.float32, device=self.device)

        _CLASSES["ars"] = LoopARS
    return _CLASSES["ars"]


def _bridge_env_class() -> type:
    """A VecEnv of ``population`` one-step envs whose step is one round of the tuning loop."""
    if "vec" not in _CLASSES:
        require_sb3()
        from stable_baselines3.common.vec_env import VecEnv

        class LoopVecEnv(VecEnv):
            def __init__(self, strategy: SB3Strategy):
                single = _ConstantEnv(strategy.dim)
                super().__init__(strategy.population, single.observation_space, single.action_space)
                self.strategy = strategy
                self._actions = None

            def _obs(self) -> np.ndarray:
                return np.ones((self.num_envs, 1), dtype=np.float32)

            def reset(self):
                return self._obs()

            def step_async(self, actions) -> None:
                self._actions = np.asarray(actions)

            def step_wait(self):
                rewards = self.strategy.evaluate_actions(self._actions).astype(np.float32)
                obs = self._obs()
                infos = [{"terminal_observation": obs[i].copy(), "TimeLimit.truncated": False}
                         for i in range(self.num_envs)]
                return obs, rewards, np.ones(self.num_envs, dtype=bool), infos

            def close(self) -> None:
                pass

            def get_attr(self, attr_name, indices=None):
                return [getattr(self, attr_name, None)] * self.num_envs

            def set_attr(self, attr_name, value, indices=None) -> None:
                pass

            def env_method(self, method_name, *args, indices=None, **kwargs):
                return [None] * self.num_envs

            def env_is_wrapped(self, wrapper_class, indices=None):
                return [False] * self.num_envs

        _CLASSES["vec"] = LoopVecEnv
    return _CLASSES["vec"]


def _factory(method: str):
    def factory(dim: int, bounds: Any, rng: Any, *, population: int, generations: int, seed: int,
                x0: Any = None, objective: Any = None, hyperparams: Mapping[str, Any] | None = None) -> SB3Strategy:
        return SB3Strategy(method, dim, bounds, population=population, generations=generations, seed=seed,
                           x0=x0 if method == "ars" else None, objective=objective, hyperparams=hyperparams)

    factory.__name__ = f"{method}_factory"
    factory.__doc__ = f"The ``{method}`` tuner (SB3; option: ``hyperparams`` for the SB3 constructor)."
    return factory


ars_factory, ppo_factory, sac_factory = (_factory(m) for m in METHODS)
for _method, _factory_fn, _text in (("ars", ars_factory, "SB3-contrib Augmented Random Search, from BREAM"),
                                    ("ppo", ppo_factory, "SB3 PPO, one bandit step per candidate"),
                                    ("sac", sac_factory, "SB3 SAC, one bandit step per candidate")):
    register_tuner(_method, _factory_fn, description=f"{_text} (pip install \"flock-envs[sb3]\")",
                   defaults={"generations": 40, "population": 32, "eval_seeds": 1, "objective": "fitness"})

#: Outcome of :func:`run_sb3` (the loop's result).
SB3Result = TuneResult


def run_sb3(*, method: str = "ars", out_dir: str | os.PathLike, progress: bool = True, command: str | None = None,
            hyperparams: Mapping[str, Any] | None = None, n_agents: int | None = None, config: Any = None,
            **settings: Any) -> SB3Result:
    """Tune the rule weights with ARS, PPO or SAC through :func:`optimizers.tuning.tune`.

    Args:
        method: ``"ars"`` (default), ``"ppo"`` or ``"sac"``.
        out_dir: the run folder (must not hold a run).
        progress, command: as :func:`optimizers.tuning.tune`.
        hyperparams: keyword arguments for the SB3 constructor, overriding the defaults.
        n_agents: one swarm size (or ``sizes=``).
        config: :class:`flock_envs.SimConfig` or its keyword arguments (as ``sim=``).
        **settings: the shared run settings (``generations``, ``population``, ``eval_seeds``,
            ``final_seeds``, ``seed``, ``scenario``, ``objective``, ``sizes``, ...).

    Raises:
        ImportError: stable-baselines3 / sb3-contrib missing (says how to install).
        ValueError: unknown method / scenario / config key, or a bad budget.
    """
    if method not in METHODS:
        raise ValueError(f"unknown SB3 method {method!r}; choose from {list(METHODS)}")
    require_sb3()
    if n_agents is not None:
        settings.setdefault("sizes", (n_agents,))
    if config is not None:
        settings["sim"] = config
    if hyperparams:
        settings["hyperparams"] = dict(hyperparams)
    return tune(method, out_dir, progress=progress, command=command, **settings)


def resume_sb3(out_dir: str | os.PathLike, *, progress: bool = True, command: str | None = None) -> SB3Result:
    """Continue a killed SB3 run (re-runs SB3 from its seed with the recorded rewards; see the module doc)."""
    return resume_tuning(out_dir, progress=progress, command=command)


__all__ = ["ARS_ACTION_STEP", "INSTALL_HINT", "METHODS", "SB3Result", "SB3Strategy", "ars_factory", "ppo_factory",
           "require_sb3", "resume_sb3", "run_sb3", "sac_factory"]
