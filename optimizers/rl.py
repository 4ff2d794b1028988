"""Shared-policy PPO on the swarm: every robot is one slot of an SB3 ``VecEnv``.

Why an adapter, and how finished robots are handled
---------------------------------------------------
An SB3 ``VecEnv`` has a fixed number of slots and PPO stores one transition per slot
per step, with no notion of an absent agent. A swarm loses robots as they die or
arrive, so any adapter must do one of three things with a finished robot's slot:
(i) keep feeding it made-up "dead" transitions (SuperSuit's ``black_death``: zero
observations and rewards that PPO learns from as if they were experience), (ii)
hand it to a robot that is driven outside SB3, or (iii) keep the slot as an
explicit placeholder and drop it from the update. :class:`SwarmVecEnv` does (iii):

* slot ``b * N + i`` is robot ``i`` of swarm ``b``; the ``B`` swarms are one batched
  :class:`flock_envs.dynamics.Simulator` (the same kernel as every other face);
* when robot ``i`` dies or arrives, its slot returns ``done=True`` with the real
  final observation in ``info["terminal_observation"]`` (``TimeLimit.truncated`` is
  True only when it was cut by the time limit, so SB3 bootstraps exactly there);
* from then on, until its swarm generation restarts, the slot is a placeholder: the
  observation is all zeros (an inactive robot senses nothing and its context
  one-hot is empty, which no live robot ever has), the reward 0 and ``done=True``,
  so no advantage estimate ever bootstraps through it;
* :class:`MaskedRolloutBuffer` recognises placeholders by that empty context one-hot
  and leaves them out of every PPO minibatch (policy, value and entropy losses, and
  advantage normalisation see real transitions only). GAE of a real transition
  never reads a placeholder's value: the robot's last real step has ``done=True``;
* when every robot of every swarm is done (or the time limit hits), all ``B`` swarms
  restart together from fresh seeded layouts, and slot ``b * N`` of each swarm
  reports one ``info["episode"]`` -- SB3's ``ep_rew_mean`` / ``ep_len_mean`` are per
  swarm (``r`` = the mean robot return of the swarm, ``l`` = its episode steps) with
  the swarm's flock_envs metrics (``fitness``, ``death_rate``, ...) alongside.

A plain ``RolloutBuffer`` would train on the placeholders; always pass
``rollout_buffer_class=MaskedRolloutBuffer`` (as :func:`train_ppo` does). SB3's
``num_timesteps`` counts slot-steps, placeholders included; the fraction of real
transitions is logged as ``rollout/valid_fraction``.

The policy sees the robot's PettingZoo observation (:data:`OBS_SLICES`) divided by
fixed physical scales (:func:`policy_observations`) and outputs ``a`` in ``[-1, 1]^2``;
``dv = a * a_max * dt`` (the kernel then limits ``|dv|`` to ``a_max * dt``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
import types
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

import numba

from optimizers.results import SB3_INSTALL_HINT

try:
    import torch as th
    from gymnasium import spaces
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecEnv
except ImportError as exc:  # the sb3 extra is optional
    raise ImportError(
        f"optimizers.rl needs Stable-Baselines3 ({exc}); {SB3_INSTALL_HINT}"
    ) from exc

from flock_envs import __version__
from flock_envs.dynamics import Simulator, validate_dv
from flock_envs.envs.parallel_env import (OBS_SIZE, OBS_SLICES, RewardConfig, robot_observation_space,
                                          robot_observations)
from flock_envs.evaluate import Evaluation, resolve_seeds, spawn_batch
from flock_envs.metrics import METRIC_NAMES, Fitness, episode_metrics
from flock_envs.fileio import atomic_write
from flock_envs.params import MAX_AGENTS, SimConfig, check_int
from flock_envs.scenarios import Scenario, make_scenario, resolve_layouts
from flock_envs.sensing import Sensing
from flock_envs.state import SwarmState

POLICY_FORMAT = "flock_envs.ppo/1"
_CONTEXT = OBS_SLICES["context"]
_NO_INFO = types.MappingProxyType({})  # shared, read-only info of slots with nothing to report


# Policy interface ------------------------------------------------------------------
def obs_scale(config: SimConfig) -> np.ndarray:
    """Per-component divisor of the policy input: zone radii for the rule vectors, v_max for the velocity."""
    scale = np.ones(OBS_SIZE, dtype=np.float32)
    for name, radius in (("repulsion", config.r_repulsion), ("attraction", config.r_attraction),
                         ("obstacle_avoidance", config.r_obstacle), ("velocity", config.v_max)):
        scale[OBS_SLICES[name]] = 1.0 / max(radius, 1e-6)
    return scale


def policy_observations(sensing: Sensing, state: SwarmState, config: SimConfig) -> np.ndarray:
    """``(B, N, 16)`` float32 policy input: the PettingZoo observation times :func:`obs_scale`."""
    return robot_observations(sensing, state) * obs_scale(config)


def policy_observation_space(config: SimConfig) -> spaces.Box:
    base = robot_observation_space(config)
    scale = obs_scale(config)
    return spaces.Box(base.low * scale, base.high * scale, dtype=np.float32)


def action_to_dv(action: np.ndarray, config: SimConfig) -> np.ndarray:
    """Policy action in ``[-1, 1]^2`` -> velocity change in m/s."""
    return np.asarray(action, dtype=np.float64) * (config.a_max * config.dt)


def is_placeholder(obs: np.ndarray) -> np.ndarray:
    """True for the all-zero observations of robots that have left the flock, ``(..., 16) -> (...)``."""
    return ~np.any(obs[..., _CONTEXT] != 0, axis=-1)


# The VecEnv adapter ----------------------------------------------------------------
class SwarmVecEnv(VecEnv):
    """``n_swarms`` swarms of ``n_agents`` robots as ``n_swarms * n_agents`` SB3 env slots.

    See the module docstring for the bookkeeping of dead and arrived robots.

    Args:
        n_agents: robots per swarm (>= 1).
        n_swarms: swarms simulated side by side in one batch (>= 1).
        scenario: scenario name.
        reward: per-robot reward shaping (default :class:`RewardConfig`).
        fitness: fitness object for the per-swarm metrics.
        seed: seed of the generator that draws the layout seeds (``VecEnv.seed`` also works).
        **config: any :class:`~flock_envs.params.SimConfig` field.
    """

    def __init__(self, n_agents: int = 20, n_swarms: int = 4, *, scenario: str = "tunnel",
                 reward: RewardConfig | None = None, fitness: Fitness | None = None,
                 seed: int | None = None, **config: Any):
        self.config = SimConfig.from_kwargs(**config)
        check_int("n_agents", n_agents, 1, MAX_AGENTS)
        check_int("n_swarms", n_swarms, 1, MAX_AGENTS)
        if n_agents * n_swarms > MAX_AGENTS:
            raise ValueError(f"n_swarms x n_agents = {n_swarms} x {n_agents} robots exceeds {MAX_AGENTS}")
        self.scenario_spec = scenario  # a name, a Scenario or a builder: a family draws a map per swarm
        self.scenario = make_scenario(scenario, n_agents, self.config)  # layout seed 0 (checks the spec)
        self.n_agents, self.n_swarms = int(n_agents), int(n_swarms)
        self._layouts: tuple = (self.scenario,) * self.n_swarms
        self._targets = np.stack([self.scenario.target] * self.n_swarms)[:, None, :]  # (B, 1, 2)
        self.reward = RewardConfig() if reward is None else reward
        self.fitness = fitness
        self.render_mode = None
        super().__init__(self.n_agents * self.n_swarms, policy_observation_space(self.config),
                         spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32))
        self._rng = np.random.default_rng(seed)
        self._sim: Simulator | None = None
        self._actions: np.ndarray | None = None
        self._returns = np.zeros((self.n_swarms, self.n_agents))
        self._t0 = time.perf_counter()
        self.swarm_episodes = 0  # swarm episodes completed
        self.real_transitions = 0  # slot-steps of robots in the flock (placeholders excluded)

    @property
    def simulator(self) -> Simulator:
        if self._sim is None:
            raise RuntimeError("call reset() first")
        return self._sim

    def reset(self) -> np.ndarray:
        """Start a new generation: ``n_swarms`` fresh swarms from seeded layouts."""
        if self._seeds[0] is not None:
            self._rng = np.random.default_rng(self._seeds[0])
            self._reset_seeds()
        seeds = self._rng.integers(2**31 - 1, size=self.n_swarms).tolist()
        layouts = resolve_layouts(self.scenario_spec, self.n_agents, self.config, seeds)  # swarm b: map seeds[b]
        return self.reset_to(spawn_batch(layouts, self.n_agents, self.config, seeds), layouts)

    def reset_to(self, state: SwarmState, layouts: Sequence[Scenario] | None = None) -> np.ndarray:
        """Start a generation from a given ``(n_swarms, n_agents)`` state (e.g. a hand-made layout).

        ``layouts``: the map of each swarm (default: the scenario's layout seed 0 for all).
        """
        if state.alive.shape != (self.n_swarms, self.n_agents):
            raise ValueError(f"state must hold ({self.n_swarms}, {self.n_agents}) robots, got {state.alive.shape}")
        self._layouts = (self.scenario,) * self.n_swarms if layouts is None else tuple(layouts)
        self._targets = np.stack([sc.target for sc in self._layouts])[:, None, :]  # (B, 1, 2)
        self._sim = Simulator(self._layouts, self.config, state.copy())  # the caller's arrays stay as given
        self._returns = np.zeros((self.n_swarms, self.n_agents))
        self._t0 = time.perf_counter()
        return self._observations()

    def _observations(self) -> np.ndarray:
        sim = self._sim
        return policy_observations(sim.sensing(), sim.state, self.config).reshape(self.num_envs, OBS_SIZE)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        sim = self.simulator
        s = sim.state
        B, N = self.n_swarms, self.n_agents
        actions = self._actions
        if not np.ma.isMaskedArray(actions):  # refused by validate_dv, mask and all
            actions = np.asarray(actions)
        a = validate_dv(actions.reshape(B, N, 2) if actions.size == B * N * 2 else actions, (B, N, 2))
        was_active = s.active.copy()
        d_before = np.linalg.norm(s.pos - self._targets, axis=-1)  # (B, N): each swarm's own target
        sim.step(dv=action_to_dv(a, self.config))
        died = was_active & ~s.alive
        arrived = was_active & s.arrived
        d_after = np.linalg.norm(s.pos - self._targets, axis=-1)
        reward = np.where(was_active, self.reward(d_before, d_after, died, arrived), 0.0)
        self._returns += reward
        cut = was_active & s.active & sim.truncated  # still flying at the time limit
        ending = (died | arrived | cut).ravel()
        dones = ending | ~was_active.ravel()  # placeholders are one-step terminal episodes
        obs = self._observations()
        infos: list = [_NO_INFO] * self.num_envs
        for k in np.flatnonzero(ending):  # only the robots whose episode ends now
            infos[k] = {"terminal_observation": obs[k].copy(), "TimeLimit.truncated": bool(cut.flat[k])}
        self.real_transitions += int(was_active.sum())
        if sim.done:
            self._report_swarms(infos)
            obs = self.reset()
        return obs, reward.ravel().astype(np.float32), dones, infos

    def _report_swarms(self, infos: list) -> None:
        """One ``info["episode"]`` per swarm, in the slot of its robot 0."""
        sim = self._sim
        m = episode_metrics(sim.series, sim.state, self.config, self.fitness)
        elapsed = round(time.perf_counter() - self._t0, 6)
        for b in range(self.n_swarms):  # a loop over swarms, not robots
            k = b * self.n_agents
            info = dict(infos[k])
            info["episode"] = {"r": float(self._returns[b].mean()), "l": int(m["episode_steps"][b]),
                               "t": elapsed, **{name: float(m[name][b]) for name in (*METRIC_NAMES, "arrival_rate")}}
            infos[k] = info
        self.swarm_episodes += self.n_swarms

    def close(self) -> None:
        self._sim = None

    # The slots share one simulator: attribute access is to the adapter itself.
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


class MaskedRolloutBuffer(RolloutBuffer):
    """A ``RolloutBuffer`` that leaves placeholder transitions out of every minibatch.

    A transition is a placeholder when its observation is that of a robot no longer in
    the flock (empty context one-hot, see :func:`is_placeholder`); :class:`SwarmVecEnv`
    emits exactly those for the slots of finished robots. Use it with
    ``PPO(..., rollout_buffer_class=MaskedRolloutBuffer)``.
    """

    valid: np.ndarray  # (buffer_size, n_envs) bool

    def reset(self) -> None:
        super().reset()
        self.valid = np.zeros((self.buffer_size, self.n_envs), dtype=bool)

    def add(self, obs: np.ndarray, *args, **kwargs) -> None:
        self.valid[self.pos] = ~is_placeholder(np.asarray(obs))
        super().add(obs, *args, **kwargs)

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean())

    def get(self, batch_size: int | None = None):
        assert self.full, "the rollout buffer is not full"
        # same (env, step) flattening order as swap_and_flatten
        valid = np.flatnonzero(self.valid.swapaxes(0, 1).reshape(-1))
        indices = valid[np.random.permutation(len(valid))]
        if not self.generator_ready:
            for tensor in ("observations", "actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[tensor] = self.swap_and_flatten(self.__dict__[tensor])
            self.generator_ready = True
        batch_size = batch_size or max(len(indices), 1)
        for start in range(0, len(indices), batch_size):
            yield self._get_samples(indices[start:start + batch_size])


# Callbacks -------------------------------------------------------------------------
class SwarmProgressCallback(BaseCallback):
    """tqdm progress bar over SB3 timesteps with the best swarm fitness seen so far;
    logs the per-swarm metrics (``swarm/<name>``) and ``rollout/valid_fraction``.

    Args:
        n_agents: robots per swarm (slot ``b * n_agents`` carries swarm ``b``'s episode info).
        progress: show the bar.
    """

    def __init__(self, n_agents: int, progress: bool = True):
        super().__init__()
        self.n_agents = n_agents
        self.progress = progress
        self.best_fitness = float("inf")
        self.last_return = float("nan")
        self.pbar = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self.pbar = tqdm(total=total, unit="step", desc="PPO", disable=not self.progress, dynamic_ncols=True)

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        for info in self.locals["infos"][:: self.n_agents]:  # one slot per swarm
            ep = info.get("episode")
            if ep is None:
                continue
            self.best_fitness = min(self.best_fitness, ep["fitness"])
            self.last_return = ep["r"]
            for name in (*METRIC_NAMES, "arrival_rate"):
                self.logger.record_mean(f"swarm/{name}", ep[name])
            self.pbar.set_postfix(best_fitness=f"{self.best_fitness:.4g}", swarm_return=f"{self.last_return:.3g}")
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.rollout_buffer
        if isinstance(buf, MaskedRolloutBuffer):
            self.logger.record("rollout/valid_fraction", buf.valid_fraction)

    def _on_training_end(self) -> None:
        if self.pbar is not None:
            self.pbar.close()


class AtomicCheckpointCallback(BaseCallback):
    """Saves the model to ``path`` every ``every`` timesteps, atomically (temp file + rename)."""

    def __init__(self, path: Path, every: int, meta: dict[str, Any]):
        super().__init__()
        self.path, self.every, self.meta = Path(path), int(every), meta
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.model.num_timesteps

    def _on_step(self) -> bool:
        if self.model.num_timesteps - self._last >= self.every:
            save_policy(self.model, self.path, self.meta)
            self._last = self.model.num_timesteps
        return True


@contextlib.contextmanager
def single_threaded():
    """Run numba kernels and torch on one thread each, restoring both afterwards.

    An RL step simulates a few swarms (~100 robots) and then runs a small network: thread
    hand-offs cost more than they save, and numba's and torch's pools compete for the same
    cores -- on a busy 2-core machine a parallel kernel call was seen to take 100x longer.
    """
    nb_threads, th_threads = numba.get_num_threads(), th.get_num_threads()
    numba.set_num_threads(1)
    th.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(nb_threads)
        th.set_num_threads(th_threads)


# Saving, loading, training ---------------------------------------------------------
#: Format of the manifest :func:`save_policy` writes beside each policy (``<file>.manifest.json``).
MANIFEST_FORMAT = "optimizers.rl.policy-manifest/1"
#: Largest policy file :func:`load_policy` hashes (a swarm policy is well under a megabyte).
MAX_POLICY_BYTES = 256 * 2**20


def manifest_path(path: str | os.PathLike) -> Path:
    """The manifest beside a policy file: ``ppo.zip`` -> ``ppo.zip.manifest.json``."""
    path = Path(path)
    return path.with_name(path.name + ".manifest.json")


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(2**20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_policy(model: PPO, path: str | os.PathLike, meta: dict[str, Any]) -> Path:
    """Save ``model`` with ``meta`` (attribute ``gflock_meta``) to ``path`` atomically, and its manifest
    (the zip's SHA-256) beside it: :func:`load_policy` loads only files this package wrote."""
    import json

    from flock_envs.fileio import atomic_write_text

    model.gflock_meta = {**meta, "num_timesteps": int(model.num_timesteps)}

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:  # a file object: SB3 neither renames nor appends ".zip"
            model.save(fh)

    out = atomic_write(path, write)
    atomic_write_text(manifest_path(out), json.dumps({"format": MANIFEST_FORMAT, "file": Path(out).name,
                                                      "sha256": _sha256(Path(out)),
                                                      "flock_envs": __version__}, indent=2) + "\n")
    return out


def check_manifest(path: str | os.PathLike) -> None:
    """Refuse a policy file this package did not write, before SB3 reads (and unpickles) it.

    An SB3 ``.zip`` holds pickled Python objects, and loading one can run code. So a policy
    loads only if it is a regular file and the manifest :func:`save_policy` wrote beside it
    holds its SHA-256 (a file from elsewhere, or changed since, is refused unread).
    """
    import json
    import stat

    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"policy file {str(path)!r} does not exist") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path}: not a regular file; refusing to read it as a policy")
    if st.st_size > MAX_POLICY_BYTES:
        raise ValueError(f"{path}: {st.st_size} bytes, larger than any policy this package writes")
    manifest = manifest_path(path)
    hint = ("only policies written by gflock train-rl / optimizers.rl.train_ppo load, since an SB3 .zip "
            "can run code when loaded")
    try:
        mst = os.stat(manifest)
        if not stat.S_ISREG(mst.st_mode) or mst.st_size > 2**16:
            raise ValueError
        doc = json.loads(manifest.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no manifest {manifest.name} beside it (not written by this package); "
                         f"{hint}") from None
    except (OSError, ValueError, UnicodeDecodeError):
        raise ValueError(f"{manifest}: not a policy manifest of this package; {hint}") from None
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("sha256"), str):
        raise ValueError(f"{manifest}: not a policy manifest of this package; {hint}")
    if _sha256(path) != doc["sha256"]:
        raise ValueError(f"{path}: its SHA-256 is not the one in {manifest.name} (changed since this package "
                         f"wrote it); {hint}")


def load_policy(path: str | os.PathLike) -> PPO:
    """Load a policy written by :func:`train_ppo`; a wrong file raises a clear error.

    An SB3 ``.zip`` holds pickled Python objects, and loading one can run code: the file's
    SHA-256 must match the manifest :func:`save_policy` wrote beside it (:func:`check_manifest`),
    checked before SB3 opens it.
    """
    path = Path(path)
    check_manifest(path)
    try:
        model = PPO.load(path, device="cpu")
    except Exception as exc:  # SB3 raises many kinds for a foreign file
        raise ValueError(f"{path}: not a Stable-Baselines3 PPO policy ({type(exc).__name__}: {exc})") from None
    if model.observation_space.shape != (OBS_SIZE,) or model.action_space.shape != (2,):
        raise ValueError(f"{path}: policy has observation shape {model.observation_space.shape} and action "
                         f"shape {model.action_space.shape}; a swarm policy needs ({OBS_SIZE},) and (2,)")
    return model


DEFAULT_PPO = dict(n_steps=128, batch_size=1024, n_epochs=5, learning_rate=3e-4, gamma=0.99,
                   gae_lambda=0.95, ent_coef=0.0, policy_kwargs=dict(net_arch=[64, 64]))


def train_ppo(n_agents: int = 20, timesteps: int = 200_000, seed: int = 0,
              out_path: str | os.PathLike = "ppo_swarm.zip", *, scenario: str = "tunnel", n_swarms: int = 4,
              reward: RewardConfig | None = None, ppo_kwargs: dict[str, Any] | None = None,
              progress: bool = True, checkpoint_every: int | None = None, resume: bool = False,
              overwrite: bool = False, **config: Any) -> Path:
    """Train one PPO policy shared by all robots; save it to ``out_path`` (a ``.zip``).

    Args:
        n_agents: robots per swarm.
        timesteps: SB3 timesteps (slot-steps: ``n_swarms * n_agents`` per simulated step).
        seed: seeds PPO and the layout generator.
        out_path: where the policy goes (``.zip`` is appended if missing).
        scenario: scenario name.
        n_swarms: swarms simulated side by side.
        reward: per-robot reward shaping (default :class:`RewardConfig`).
        ppo_kwargs: overrides of :data:`DEFAULT_PPO` (any ``PPO`` keyword).
        progress: show a tqdm bar with the best swarm fitness.
        checkpoint_every: save ``<out>.ckpt.zip`` every this many timesteps (atomic).
        resume: continue from ``<out>.ckpt.zip`` if it exists; its scenario, n_agents,
            n_swarms, config and reward must be this call's (a ValueError names each
            difference).
        overwrite: replace an existing ``out_path`` (default: refuse, as ``gflock train-rl``
            does without ``--force``).
        **config: any :class:`~flock_envs.params.SimConfig` field.

    Returns:
        The path of the saved policy.
    """
    check_int("timesteps", timesteps, 1)
    check_int("seed", seed, 0)
    out_path = Path(out_path)
    if out_path.suffix != ".zip":
        out_path = out_path.with_name(out_path.name + ".zip")
    ckpt = out_path.with_name(out_path.stem + ".ckpt.zip")
    if not overwrite and os.path.lexists(out_path):  # as gflock train-rl without --force
        raise FileExistsError(17, f"{out_path} already exists; pass overwrite=True to replace it "
                                  "(nothing was touched)")
    reward = RewardConfig() if reward is None else reward
    env = SwarmVecEnv(n_agents, n_swarms, scenario=scenario, reward=reward, seed=seed, **config)
    meta = {"format": POLICY_FORMAT, "flock_envs": __version__, "scenario": scenario, "n_agents": int(n_agents),
            "n_swarms": int(n_swarms), "seed": int(seed), "config": env.config.to_dict(),
            "reward": dataclasses.asdict(reward) if dataclasses.is_dataclass(reward) else repr(reward),
            "obs_layout": {k: [v.start, v.stop] for k, v in OBS_SLICES.items()},
            "obs_scale": obs_scale(env.config).tolist(), "action": "dv = action * a_max * dt"}
    resumed = resume and ckpt.is_file()
    if resumed:
        model = load_policy(ckpt)
        check_resume_settings(ckpt, getattr(model, "gflock_meta", {}), meta)
        # A resumed run draws new layouts: statistically, not bitwise, the same run.
        env = SwarmVecEnv(n_agents, n_swarms, scenario=scenario, reward=reward,
                          seed=int(np.random.SeedSequence([seed, model.num_timesteps]).generate_state(1)[0]),
                          **config)
        model.set_env(env)
        remaining, fresh = timesteps - model.num_timesteps, False
    else:
        kwargs = {**DEFAULT_PPO, **(ppo_kwargs or {})}
        if "batch_size" not in (ppo_kwargs or {}):  # never larger than one rollout
            kwargs["batch_size"] = min(kwargs["batch_size"], kwargs["n_steps"] * env.num_envs)
        model = PPO("MlpPolicy", env, seed=int(seed), device="cpu", verbose=0,
                    rollout_buffer_class=MaskedRolloutBuffer, **kwargs)
        remaining, fresh = timesteps, True
    if remaining > 0:
        callbacks = [SwarmProgressCallback(env.n_agents, progress)]
        if checkpoint_every:
            callbacks.append(AtomicCheckpointCallback(ckpt, checkpoint_every, meta))
        with single_threaded():
            model.learn(total_timesteps=remaining, callback=callbacks, reset_num_timesteps=fresh)
    meta["real_transitions"] = env.real_transitions
    save_policy(model, out_path, meta)
    # The checkpoint is this run's (resumed from or written by it): done with it. Any
    # other file of that name is left alone.
    if ckpt.exists() and (resumed or checkpoint_every):
        ckpt.unlink()
        if manifest_path(ckpt).exists():
            manifest_path(ckpt).unlink()
    return out_path


#: Settings a resumed run must share with the run it continues.
RESUME_KEYS = ("format", "scenario", "n_agents", "n_swarms", "config", "reward")


def check_resume_settings(ckpt: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    """Refuse to resume ``ckpt`` (meta ``old``) with other settings (``new``); name every difference."""
    diffs = []
    for key in RESUME_KEYS:
        before, after = old.get(key), new.get(key)
        if isinstance(before, dict) and isinstance(after, dict):
            diffs += [f"{key}.{k}={before.get(k)!r} (asked for {after.get(k)!r})"
                      for k in sorted(set(before) | set(after)) if before.get(k) != after.get(k)]
        elif before != after:
            diffs.append(f"{key}={before!r} (asked for {after!r})")
    if diffs:
        raise ValueError(f"checkpoint {ckpt} was trained with {', '.join(diffs)}; resume with the same "
                         f"settings, or start a new run without --resume")


def evaluate_policy(policy: str | os.PathLike | PPO, *, scenario: str = "tunnel", n_agents: int = 20,
                    seeds: int | Iterable[int] | None = None, record_trajectory: bool = False,
                    return_series: bool = False, fitness: Fitness | None = None,
                    deterministic: bool = True, **config: Any) -> Evaluation:
    """Fly a learned policy on every seed (one batch) and score it like :func:`flock_envs.evaluate`.

    Every robot applies the shared policy to its own observation; only robots in the
    flock are queried. The result has the same metric names as ``flock_envs.evaluate``
    (one row), so the policy sits in the same table as BREAM and BRIAN.

    Args:
        policy: a path written by :func:`train_ppo`, or a loaded ``PPO`` model.
        scenario, n_agents, seeds, record_trajectory, return_series, fitness, **config:
            as for :func:`flock_envs.evaluate`; the swarm size need not be the training size.
        deterministic: use the mean action (default) rather than sampling.

    Returns:
        An :class:`~flock_envs.evaluate.Evaluation` with one row.
    """
    model = policy if isinstance(policy, PPO) else load_policy(policy)
    cfg = SimConfig.from_kwargs(**config)
    seed_list = resolve_seeds(seeds)
    layouts = resolve_layouts(scenario, n_agents, cfg, seed_list)  # a family: map s in episode s, as evaluate
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n_agents, cfg, seed_list), record_trajectory=record_trajectory)
    dv = np.zeros((len(seed_list), n_agents, 2))
    with single_threaded():
        while not sim.done:
            active = sim.state.active
            obs = policy_observations(sim.sensing(), sim.state, cfg)[active]
            dv.fill(0.0)
            dv[active] = action_to_dv(model.predict(obs, deterministic=deterministic)[0], cfg)
            sim.step(dv=dv)
    return Evaluation.from_simulator(sim, 1, seed_list, fitness=fitness, return_series=return_series)
