"""The Gymnasium parameter-episode face: GFlock-Tunnel-v0 and its vector entry point."""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers import RescaleAction

import flock_envs
from flock_envs.envs import param_env
from flock_envs.envs.param_env import OBSERVATION_NAMES, GFlockParamEnv, GFlockParamVectorEnv

gym.register_envs(flock_envs)

ENV_ID = "GFlock-Tunnel-v0"
SMALL = {"n_agents": 5, "time_limit": 20}
#: Every key a step's info must carry.
INFO_KEYS = set(flock_envs.METRIC_NAMES) | {
    "arrival_rate", "failure_rate", "collision_rate", "episode_steps", "episode_time", "time_factor", "death_factor",
    "aggregation_factor", "uniformity_factor", "anisotropy_factor", "arrival_factor", "layout_seed"}


def random_weights(k: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(k, 20)).astype(np.float32)


def test_gymnasium_check_env_without_warnings():
    env = gym.make(ENV_ID, **SMALL)
    assert isinstance(env.unwrapped, GFlockParamEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # gymnasium's checker warns via UserWarning
        check_env(env.unwrapped)
    env.close()


def test_sb3_check_env_after_rescaling():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = RescaleAction(gym.make(ENV_ID, **SMALL), np.float32(-1), np.float32(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        sb3_checker.check_env(env, warn=True)
    env.close()


def test_make_by_module_path_in_fresh_interpreter():
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'flock_envs' not in sys.modules\n"
        "env = gym.make('flock_envs:GFlock-Tunnel-v0', n_agents=3, time_limit=5)\n"
        "obs, info = env.reset(seed=0)\n"
        "_, r, term, trunc, info = env.step(env.action_space.sample())\n"
        "assert term and not trunc and r == -info['fitness'], (r, info)\n"
        "print('OK', type(env.unwrapped).__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    assert out.returncode == 0, out.stderr
    assert "OK GFlockParamEnv" in out.stdout


def test_step_is_one_episode_with_every_metric_in_info():
    env = gym.make(ENV_ID, **SMALL)
    obs, reset_info = env.reset(seed=3)
    _, reward, terminated, truncated, info = env.step(flock_envs.BREAM.astype(np.float32))
    assert terminated is True and truncated is False
    assert set(info) == INFO_KEYS
    assert all(type(info[k]) is float for k in INFO_KEYS - {"layout_seed"})
    assert info["layout_seed"] == reset_info["layout_seed"]
    assert 0 < info["episode_time"] <= SMALL["time_limit"] + 1e-9
    assert reward == -info["fitness"]
    assert np.isfinite(reward)


def test_step_equals_fast_path_evaluate():
    """Same physics as flock_envs.evaluate: the env is only a face."""
    env = gym.make(ENV_ID, **SMALL)
    _, reset_info = env.reset(seed=11)
    w = random_weights(1, 0)[0]
    _, _, _, _, info = env.step(w)
    ev = flock_envs.evaluate(w, n_agents=5, seeds=[reset_info["layout_seed"]], time_limit=20)
    for name, value in ev.row(0).items():
        assert info[name] == pytest.approx(value, rel=1e-12, abs=1e-12), name


def test_observation_constant_documented_and_not_zero():
    env = gym.make(ENV_ID, n_agents=7, time_limit=30, dt=0.1)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (len(OBSERVATION_NAMES),)
    assert obs in env.observation_space
    named = dict(zip(OBSERVATION_NAMES, obs))
    assert named["bias"] == 1.0
    assert named["n_agents"] == pytest.approx(0.07)
    assert named["time_limit"] == pytest.approx(0.3)
    assert named["dt"] == pytest.approx(0.1)
    obs2, *_ = env.step(env.action_space.sample())
    np.testing.assert_array_equal(obs, obs2)


def test_reward_modes():
    w = random_weights(1, 5)[0]
    results = {}
    for mode in ("neg", "neg_log"):
        env = gym.make(ENV_ID, reward_mode=mode, **SMALL)
        env.reset(seed=21)
        _, reward, _, _, info = env.step(w)
        results[mode] = (reward, info["fitness"])
    (r_neg, f_neg), (r_log, f_log) = results["neg"], results["neg_log"]
    assert f_neg == f_log
    assert r_neg == -f_neg
    assert r_log == pytest.approx(-np.log(f_log), rel=1e-12)


def test_episodes_are_seed_driven():
    def fly(seed):
        env = gym.make(ENV_ID, **SMALL)
        env.reset(seed=seed)
        w = random_weights(2, 9)
        return [env.step(w[0])[4], (env.reset(), env.step(w[1])[4])[1]]

    first, again, other = fly(4), fly(4), fly(5)
    assert first == again
    assert first[0]["layout_seed"] != first[1]["layout_seed"]
    assert first[0]["layout_seed"] != other[0]["layout_seed"]
    assert first[0]["fitness"] != other[0]["fitness"]


def test_config_kwargs_reach_the_simulator():
    env = gym.make(ENV_ID, n_agents=4, time_limit=6, dt=0.5)
    env.reset(seed=0)
    info = env.step(np.zeros(20, dtype=np.float32))[4]  # all-zero rules: nobody moves, so truncation
    assert info["episode_time"] == pytest.approx(6.0)
    assert info["episode_steps"] == 12.0


@pytest.mark.parametrize("action, match", [
    (np.full(20, np.nan, dtype=np.float32), "nan"),
    (np.r_[np.full(19, 0.5), np.inf].astype(np.float32), "inf"),
    (np.full(19, 0.5, dtype=np.float32), r"shape \(19,\)"),
    (np.full((1, 20), 0.5, dtype=np.float32), r"shape \(1, 20\)"),
    (np.r_[np.full(19, 0.5), 1.5], "1.5"),
    (np.r_[-0.25, np.full(19, 0.5)], "-0.25"),
])
def test_bad_actions_name_the_value(action, match):
    env = GFlockParamEnv(**SMALL)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_bad_action_names_the_weight():
    env = GFlockParamEnv(**SMALL)
    env.reset(seed=0)
    action = np.full(20, 0.5)
    action[7] = 2.0
    with pytest.raises(ValueError, match=flock_envs.WEIGHT_NAMES[7].replace(".", r"\.")):
        env.step(action)


@pytest.mark.parametrize("kwargs, match", [
    ({"time_limt": 5}, "time_limt"),
    ({"reward_mode": "log"}, "'log'"),
    ({"n_agents": 0}, "n_agents"),
    ({"scenario": "maze"}, "maze"),
    ({"dt": -1.0}, "dt"),
    ({"render_mode": "ansi"}, "ansi"),
])
@pytest.mark.filterwarnings("ignore:.*render_mode='ansi'")  # gymnasium's own warning, before ours
def test_bad_kwargs_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(ENV_ID, **{**SMALL, **kwargs})


def test_make_vec_uses_the_vector_entry_point_as_one_batch(monkeypatch):
    batches = []
    real = param_env.Simulator

    def spy(scenario, config, state, **kw):
        batches.append(state.batch_size)
        return real(scenario, config, state, **kw)

    monkeypatch.setattr(param_env, "Simulator", spy)
    envs = gym.make_vec(ENV_ID, num_envs=3, **SMALL)
    assert isinstance(envs.unwrapped, GFlockParamVectorEnv)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    envs.reset(seed=0)
    envs.step(random_weights(3, 1))
    assert batches == [3]


def test_make_vec_equals_single_envs():
    k, seed = 3, 40
    weights = [random_weights(k, 2), random_weights(k, 3)]
    envs = gym.make_vec(ENV_ID, num_envs=k, **SMALL)
    obs, infos = envs.reset(seed=seed)
    singles = [gym.make(ENV_ID, **SMALL) for _ in range(k)]
    single_resets = [env.reset(seed=seed + i) for i, env in enumerate(singles)]
    np.testing.assert_array_equal(infos["layout_seed"], [info["layout_seed"] for _, info in single_resets])
    for w in weights:  # two rounds: the SAME_STEP autoreset must continue each sub-env's seed stream
        _, rewards, terms, truncs, infos = envs.step(w)
        assert terms.all() and not truncs.any()
        for i, env in enumerate(singles):
            _, r, _, _, info = env.step(w[i])
            assert rewards[i] == r
            for name in INFO_KEYS:
                assert infos["final_info"][name][i] == info[name], name
            _, next_info = env.reset()
            assert infos["layout_seed"][i] == next_info["layout_seed"]


def test_make_vec_matches_sync_vector_env_exactly():
    """Batched evaluation gives what Gymnasium's own SyncVectorEnv (SAME_STEP) gives."""
    kw = {"num_envs": 3, **SMALL}
    ours = gym.make_vec(ENV_ID, **kw)
    sync = gym.make_vec(ENV_ID, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}, **kw)
    assert data_equivalence(ours.reset(seed=[5, 9, 1]), sync.reset(seed=[5, 9, 1]), exact=True)
    for round_ in range(2):
        w = random_weights(3, round_)
        assert data_equivalence(ours.step(w), sync.step(w), exact=True)
    # A None entry keeps that sub-env's generator, in both.
    assert data_equivalence(ours.reset(seed=[None, 3, None]), sync.reset(seed=[None, 3, None]), exact=True)
    w = random_weights(3, 7)
    assert data_equivalence(ours.step(w), sync.step(w), exact=True)


def test_vector_bad_input():
    envs = GFlockParamVectorEnv(num_envs=2, **SMALL)
    with pytest.raises(gym.error.ResetNeeded):
        envs.step(random_weights(2, 0))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3, 20\)"):
        envs.step(random_weights(3, 0))
    bad = random_weights(2, 0)
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"actions\[1\].*nan"):
        envs.step(bad)
    with pytest.raises(ValueError, match="num_envs"):
        GFlockParamVectorEnv(num_envs=0, **SMALL)
    with pytest.raises(ValueError, match="2 entries, got 3"):
        envs.reset(seed=[1, 2, 3])


def test_vector_neg_log_reward():
    envs = gym.make_vec(ENV_ID, num_envs=2, reward_mode="neg_log", **SMALL)
    envs.reset(seed=0)
    _, rewards, _, _, infos = envs.step(random_weights(2, 6))
    np.testing.assert_allclose(rewards, -np.log(infos["final_info"]["fitness"]), rtol=1e-12)
