"""Stable-Baselines3 as an alternative tuner of the 20 rule weights (extra ``sb3``).

The tuners work on the Gymnasium parameter-episode env (``GFlock-Tunnel-v0``): one
step flies one whole swarm episode with the action as rule weights and returns
``-log F`` (``reward_mode="neg_log"``: ``F`` spans decades, its log is RL-sized). The
action is rescaled from the agents' ``[-1, 1]`` to the weights' ``[0, 1]`` by
:class:`gymnasium.wrappers.RescaleAction`.

Methods (budget unit: episodes, as for the GA):

* ``"ars"`` (default, sb3-contrib): Augmented Random Search with a linear policy. The
  observation is constant and its first entry is a 1.0 bias, so the linear policy is
  a direct search over the action: ``generations`` iterations of ``population`` =
  ``2 * n_delta`` candidates (each flown on ``eval_episodes`` episodes); the update
  uses the best ``n_top = n_delta / 2`` directions. Noise ``delta_std`` and
  ``learning_rate`` default to :data:`ARS_ACTION_STEP` in action units (divided by
  the observation norm, since the policy is ``a = W o``). The search starts at BREAM
  (the GA's initial population also contains BREAM).
* ``"ppo"``, ``"sac"`` (stable-baselines3): ``generations x population`` episodes; PPO
  updates after every ``population`` episodes (``gamma=0``: each episode is one
  bandit step; initial action noise ``log_std_init=-1``), SAC after every episode
  (off-policy, the first ``population`` episodes are uniformly random). Their
  policies start near the centre of the box (all weights about 0.5), not at BREAM.


Every flown episode's weights and fitness reach :class:`BestWeightsCallback` (an SB3
``BaseCallback``) through the env ``info``; it keeps the best weights seen, appends one
history line per ``population`` episodes and drives the tqdm bar. A run writes the
GA's outputs (``best_rules.json``, ``history.jsonl``, ``report.md``, see
:mod:`optimizers.results`) plus the trained SB3 model (``model.zip``).
"""

from __future__ import annotations

import functools
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction

import flock_envs
from flock_envs import ENV_IDS
from flock_envs.params import SimConfig, check_int, validate_weights

from . import results
from .evaluators import EpisodeSpec, InProcessEvaluator
from .external import generation_record, write_outputs
from .objectives import FitnessObjective, LogFitnessObjective, make_objective

METHODS = ("ars", "ppo", "sac")
INSTALL_HINT = 'pip install "flock-envs[sb3]"'
MODEL_FILE = "model.zip"
#: ARS exploration noise and step size, in action units (the action spans [-1, 1], so
#: 0.1 is 0.05 in weight units); converted to parameter units by the observation norm.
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


class WeightsInInfo(gym.Wrapper):
    """Adds the weights an episode was flown with to its ``info`` (``info["weights"]``).

    It sits inside :class:`~gymnasium.wrappers.RescaleAction`, so it sees the actions
    in ``[0, 1]`` as the simulator flies them; a callback then has every episode's
    weights and fitness side by side without undoing the rescaling.
    """

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["weights"] = np.asarray(action, dtype=np.float64).copy()
        return obs, reward, terminated, truncated, info


class ObjectiveReward(gym.Wrapper):
    """Replaces the episode's reward by ``-objective`` of the run's episode spec.

    After each one-episode step it flies the same weights on the same start layout
    (``info["layout_seed"]``) at every size of ``spec``, beside the objective's reference
    rule set (BREAM for ``dominance``), and scores them with ``spec.objective``; the value
    goes to ``info["objective"]``. So ARS, PPO and SAC tune the same objective as the GA and
    CMA-ES (per layout: a candidate's score over several episodes is the mean of its
    per-layout scores). It costs the extra flights (the reference, the other sizes).
    """

    def __init__(self, env: gym.Env, spec: EpisodeSpec):
        super().__init__(env)
        self.episode_spec = spec  # (Wrapper.spec is Gymnasium's EnvSpec)
        self._evaluator = InProcessEvaluator(spec)

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        res = self._evaluator(np.asarray(info["weights"], dtype=np.float64), [int(info["layout_seed"])])
        info = dict(info)
        info["objective"] = float(res.objective[0])
        return obs, -info["objective"], terminated, truncated, info


def make_tuning_env(*, scenario: str = "tunnel", n_agents: int = 20,
                    config: Mapping[str, Any] | None = None, objective: Any = "fitness",
                    sizes: Any = None) -> gym.Env:
    """The param env as the SB3 tuners see it: actions in ``[-1, 1]``, rewards ``-log F``
    (the ``fitness`` / ``log_fitness`` objectives at ``n_agents``) or ``-objective``
    (any other objective, or several ``sizes``: :class:`ObjectiveReward`)."""
    spec = EpisodeSpec(scenario=scenario, sizes=tuple(sizes) if sizes else (n_agents,), config=dict(config or {}),
                       objective=objective)  # checks the scenario: a name, a Scenario or a builder
    # Any scenario flies in the tunnel env's class (the id only picks the default scenario).
    env_id = ENV_IDS.get(scenario, ENV_IDS["tunnel"]) if isinstance(scenario, str) else ENV_IDS["tunnel"]
    env = gym.make(env_id, n_agents=spec.sizes[0], reward_mode="neg_log", scenario=scenario, **dict(config or {}))
    env = WeightsInInfo(env)
    if len(spec.sizes) > 1 or not isinstance(spec.objective, (FitnessObjective, LogFitnessObjective)):
        env = ObjectiveReward(env, spec)
    # float32 bounds, as the env's Box (float64 ones make Gymnasium warn about a lossy cast)
    return RescaleAction(env, np.float32(-1.0), np.float32(1.0))


@dataclass
class SB3Result:
    """Outcome of :func:`run_sb3` (the same files as a GA run, in ``out_dir``)."""

    method: str
    best_weights: np.ndarray  # (20,)
    best_fitness: float  # fitness of the best episode seen (on its training layout)
    history: list[dict[str, Any]]
    episodes: int
    out_dir: Path
    held_out: dict[str, Any] = field(default_factory=dict)  # write_report's summary
    model_path: Path | None = None


@functools.lru_cache(maxsize=None)
def _sb3_classes() -> tuple[type, type]:
    """The SB3-dependent classes, built on first use so that importing this module
    never needs the ``sb3`` extra."""
    require_sb3()
    from sb3_contrib import ARS
    from stable_baselines3.common.callbacks import BaseCallback

    class BestWeightsCallback(BaseCallback):
        """Records every finished episode (weights + fitness from ``infos``).

        A candidate is ``episodes_per_candidate`` consecutive episodes flown with the
        same weights (ARS's ``n_eval_episodes``); its fitness is their mean. Keeps the
        best candidate seen, and after every ``population`` candidates (one generation
        / iteration) appends a history line and updates the progress bar.

        Args:
            population: candidates per generation.
            generations: generations of the run (the progress bar's total).
            history: where to append the per-generation lines (or None).
            desc: progress-bar label; progress: show the bar.
            episodes_per_candidate: episodes flown per candidate (K).
        """

        def __init__(self, population: int, generations: int, history: results.History | None = None,
                     desc: str = "sb3", progress: bool = True, episodes_per_candidate: int = 1):
            super().__init__(verbose=0)
            self.population = population
            self.episodes_per_candidate = episodes_per_candidate
            self._candidate: list[dict[str, Any]] = []
            self.generations = generations
            self.history = history
            self.desc = desc
            self.progress = progress
            self.best_fitness = math.inf
            self.best_weights: np.ndarray | None = None
            self.best_info: dict[str, Any] = {}
            self.records: list[dict[str, Any]] = []
            self.episodes = 0
            self._generation: list[dict[str, Any]] = []
            self._bar = None
            self._t0 = self._clock = time.perf_counter()

        def _on_training_start(self) -> None:
            self._bar = results.progress_bar(self.generations, desc=self.desc, enabled=self.progress)
            self._t0 = self._clock = time.perf_counter()

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", ()):
                if "weights" in info and "fitness" in info:
                    self._episode(info)
            return True

        def _episode(self, info: Mapping[str, Any]) -> None:
            self.episodes += 1
            self._candidate.append({
                # the run's objective where the env reports one (ObjectiveReward), else F
                "fitness": float(info.get("objective", info["fitness"])),
                "weights": np.asarray(info["weights"], dtype=np.float64).copy(),
                # The env's metrics are its scalar entries (SB3 adds arrays, dicts and flags).
                "metrics": {k: float(v) for k, v in info.items()
                            if isinstance(v, (float, int, np.number)) and not isinstance(v, bool)
                            and k not in ("layout_seed", "objective")},
                "layout_seed": int(info["layout_seed"])})
            if len(self._candidate) < self.episodes_per_candidate:
                return
            flown, self._candidate = self._candidate, []
            weights = flown[0]["weights"]
            if any(not np.array_equal(e["weights"], weights) for e in flown):
                raise RuntimeError(f"expected {len(flown)} consecutive episodes of one candidate, "
                                   "got different weights")
            candidate = {"fitness": float(np.mean([e["fitness"] for e in flown])), "weights": weights,
                         "metrics": {k: float(np.mean([e["metrics"][k] for e in flown])) for k in flown[0]["metrics"]},
                         "layout_seeds": [e["layout_seed"] for e in flown]}
            self._generation.append(candidate)
            if candidate["fitness"] < self.best_fitness:
                self.best_fitness = candidate["fitness"]
                self.best_weights = weights
                self.best_info = candidate["metrics"]
            if len(self._generation) == self.population:
                self._end_generation()

        def _end_generation(self) -> None:
            """One history line, in the GA's layout (best = this generation's best episode)."""
            episodes, self._generation = self._generation, []
            now = time.perf_counter()
            record = generation_record(
                len(self.records), np.array([e["fitness"] for e in episodes]),
                {k: np.array([e["metrics"][k] for e in episodes]) for k in episodes[0]["metrics"]},
                np.stack([e["weights"] for e in episodes]), [s for e in episodes for s in e["layout_seeds"]],
                episodes=self.episodes, best_so_far=self.best_fitness, wall_s=now - self._clock,
                elapsed_s=now - self._t0)
            self._clock = now
            self.records.append(record)
            if self.history is not None:
                self.history.append(record)
            if self._bar is not None:
                self._bar.update(1)
                results.progress_postfix(self._bar, record["generation"], self.best_fitness,
                                         record["mean_fitness"])

        def _on_training_end(self) -> None:
            if self._bar is not None:
                self._bar.close()

    class EpisodeARS(ARS):
        """ARS whose per-step callback sees the ``infos`` of the evaluated episode.

        ``ARS`` evaluates candidates with SB3's ``evaluate_policy`` and discards its
        locals before calling ``callback.on_step()``; this hands the callback the info
        of sub-env ``i`` (the one ``evaluate_policy`` reports on) as ``locals["infos"]``.
        """

        def _trigger_callback(self, _locals, _globals, callback, n_envs):
            i = _locals["i"]
            callback.update_locals({"infos": [_locals["infos"][i]], "dones": [_locals["dones"][i]]})
            super()._trigger_callback(_locals, _globals, callback, n_envs)

    return BestWeightsCallback, EpisodeARS


def best_weights_callback(population: int, generations: int, **kwargs: Any):
    """A :class:`BestWeightsCallback` (SB3 ``BaseCallback``); see its docstring."""
    return _sb3_classes()[0](population, generations, **kwargs)


def _ars_start(model: Any, env: gym.Env, x0: np.ndarray) -> None:
    """Point ARS's linear policy at the rule set ``x0``: action(obs) = x0 for the
    constant observation, through the bias entry (obs[0] = 1) alone."""
    space = env.action_space  # [-1, 1]^20, what the policy outputs
    inner = env.unwrapped.action_space  # [0, 1]^20, the weights
    a0 = space.low + (space.high - space.low) * (x0 - inner.low) / (inner.high - inner.low)
    obs_dim = env.observation_space.shape[0]
    linear = np.zeros((a0.size, obs_dim), dtype=np.float32)  # torch Linear layout (out, in)
    linear[:, 0] = a0
    import torch as th

    model.weights = th.as_tensor(linear.ravel(), device=model.device)
    model.policy.load_from_vector(model.weights.cpu())


def _model(method: str, env: gym.Env, *, population: int, generations: int, seed: int,
           eval_episodes: int, hyperparams: Mapping[str, Any]) -> Any:
    """The SB3 model of ``method`` with its budget-shaped defaults (``hyperparams`` override)."""
    sb3, _ = require_sb3()
    if method == "ars":
        if population % 2:
            raise ValueError(f"method 'ars' needs an even population (2 x n_delta candidates), "
                             f"got population={population}")
        n_delta = population // 2
        # The policy acts as a = W o on the constant observation o, so a parameter
        # perturbation or step of size s moves each action coordinate by about s * |o|:
        # divide by |o| to get ARS_ACTION_STEP in action units ([-1, 1]) whatever the task.
        obs, _ = env.reset(seed=seed)
        scale = float(np.linalg.norm(obs))
        kwargs = dict(n_delta=n_delta, n_top=max(1, n_delta // 2), learning_rate=ARS_ACTION_STEP / scale,
                      delta_std=ARS_ACTION_STEP / scale, n_eval_episodes=eval_episodes)
        kwargs.update(hyperparams)
        return _sb3_classes()[1]("LinearPolicy", env, seed=seed, **kwargs)
    if method == "ppo":
        if population < 2:
            raise ValueError(f"method 'ppo' needs population >= 2 (episodes per update), got {population}")
        kwargs = dict(n_steps=population, batch_size=population, n_epochs=10, gamma=0.0, gae_lambda=1.0,
                      ent_coef=0.0, learning_rate=3e-4, policy_kwargs={"log_std_init": -1.0})
        kwargs.update(hyperparams)
        return sb3.PPO("MlpPolicy", env, seed=seed, **kwargs)
    total = generations * population
    kwargs = dict(learning_starts=min(population, total - 1), buffer_size=max(total, 1), batch_size=64,
                  gamma=0.0, train_freq=1, gradient_steps=1)
    kwargs.update(hyperparams)
    return sb3.SAC("MlpPolicy", env, seed=seed, **kwargs)


def run_sb3(*, method: str = "ars", generations: int = 40, population: int = 32, seed: int = 0,
            out_dir: str | Path, n_agents: int = 20, scenario: str = "tunnel",
            config: Mapping[str, Any] | None = None, progress: bool = True,
            eval_episodes: int = 1, hyperparams: Mapping[str, Any] | None = None,
            report: bool = True, command: str | None = None, objective: Any = "fitness",
            sizes: Any = None) -> SB3Result:
    """Tune the 20 rule weights with ARS, PPO or SAC on the parameter-episode env.

    Args:
        method: ``"ars"`` (default), ``"ppo"`` or ``"sac"``.
        generations: ARS iterations / PPO updates; the budget is
            ``generations x population x eval_episodes`` episodes.
        population: candidates per generation (ARS: per iteration, even; PPO/SAC: episodes).
        seed: random seed of the SB3 model and of the env's layouts.
        out_dir: run directory for ``best_rules.json``, ``history.jsonl``, ``report.md``
            and ``model.zip`` (an existing ``history.jsonl`` there is replaced).
        n_agents: robots per episode.
        scenario: ``"tunnel"`` or ``"open"``.
        config: :class:`flock_envs.SimConfig` keyword arguments (e.g. ``{"time_limit": 60}``).
        progress: show the tqdm bar (generation, best and mean fitness).
        eval_episodes: ARS only: episodes (fresh layouts) per candidate, its fitness
            being their mean (ARS's ``n_eval_episodes``); PPO/SAC fly one per action.
        hyperparams: keyword arguments for the SB3 constructor, overriding the defaults
            (e.g. ``{"delta_std": 0.1}`` for ARS).
        report: fly the best rules and BREAM on :data:`optimizers.results.HELD_OUT_SEEDS`
            and write ``report.md`` (the held-out fitness also goes into the rules meta).
        command: the command line recorded in the outputs (default: ``sys.argv``).
        objective: what is minimised (a name of :data:`optimizers.objectives.OBJECTIVES`, an
            objective object or a callable); the fitness objectives use the env's ``-log F``.
        sizes: swarm sizes flown by every candidate (overrides ``n_agents``).

    Returns:
        An :class:`SB3Result` (``best_fitness`` is the best candidate's score: its objective).

    Raises:
        ImportError: stable-baselines3 / sb3-contrib missing (says how to install).
        ValueError: unknown method / scenario / config key, or a bad budget.
    """
    if method not in METHODS:
        raise ValueError(f"unknown SB3 method {method!r}; choose from {list(METHODS)}")
    check_int("generations", generations, 1)
    check_int("population", population, 1)
    check_int("seed", seed, 0)
    check_int("n_agents", n_agents, 1)
    if check_int("eval_episodes", eval_episodes, 1) != 1 and method != "ars":
        raise ValueError(f"eval_episodes={eval_episodes}: only ARS evaluates a candidate on several "
                         f"episodes; {method} flies one episode per action")
    config = dict(config or {})
    SimConfig.from_kwargs(**config)  # unknown keys fail before anything is built
    require_sb3()
    out = Path(out_dir)
    for name in (results.HISTORY_FILE, results.REPORT_FILE, results.BEST_RULES_FILE, MODEL_FILE):
        if (out / name).exists():  # never replace or delete a file this run did not write
            raise ValueError(f"{out} already holds {name}; choose another --out (nothing was touched)")
    out.mkdir(parents=True, exist_ok=True)
    history = results.History(out / results.HISTORY_FILE)

    env = make_tuning_env(scenario=scenario, n_agents=n_agents, config=config, objective=objective, sizes=sizes)
    sizes = tuple(sizes) if sizes else (n_agents,)
    objective_name = make_objective(objective).name
    hyperparams = dict(hyperparams or {})
    model = _model(method, env, population=population, generations=generations, seed=seed,
                   eval_episodes=eval_episodes, hyperparams=hyperparams)
    if method == "ars":
        _ars_start(model, env, np.asarray(flock_envs.BREAM, dtype=np.float64))
    episodes_per_candidate = model.n_eval_episodes if method == "ars" else 1  # hyperparams may set it
    callback = best_weights_callback(population, generations, history=history,
                                     desc=f"{method} n={'+'.join(map(str, sizes))}", progress=progress,
                                     episodes_per_candidate=episodes_per_candidate)
    model.learn(total_timesteps=generations * population * episodes_per_candidate, callback=callback)
    env.close()
    if callback.best_weights is None:
        raise RuntimeError(f"{method}: no episode was recorded (callback saw no infos)")
    best = validate_weights(callback.best_weights)[0]
    model_path = out / MODEL_FILE
    tmp = out / f".{MODEL_FILE}.tmp.zip"  # SB3 writes the zip; rename it into place
    model.save(tmp)
    os.replace(tmp, model_path)

    command = command or results.command_line()
    run_config = {"method": method, "generations": generations, "population": population, "seed": seed,
                  "eval_episodes": episodes_per_candidate, "episodes": callback.episodes, "hyperparams": hyperparams,
                  "model": type(model).__name__, "objective": objective_name, "sizes": list(sizes)}
    held_out = write_outputs(out, best, callback.best_fitness, method=method, seed=seed,
                             n_agents=sizes if len(sizes) > 1 else sizes[0],
                             scenario=scenario, config=config, run_config=run_config, command=command,
                             report=report, extra_meta={"best_metrics": callback.best_info,
                                                        "objective": objective_name})
    return SB3Result(method=method, best_weights=best, best_fitness=callback.best_fitness,
                     history=list(callback.records), episodes=callback.episodes, out_dir=out,
                     held_out=held_out, model_path=model_path)
