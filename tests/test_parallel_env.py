"""The PettingZoo face: API compliance, bookkeeping, bad input, and exact consistency
with the fast path ``flock_envs.evaluate``."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test
from pettingzoo.utils import parallel_to_aec

import flock_envs
from flock_envs.controllers import RuleController
from flock_envs.dynamics import combine
from flock_envs.envs.parallel_env import OBS_SIZE, OBS_SLICES, GFlockParallelEnv, RewardConfig, target_distance
from flock_envs.params import N_RULES, N_TERMS, RULES

SMALL = dict(n_agents=6, time_limit=12.0)
# BREAM with 8 robots and a large collision distance: on seed 0 some robots collide, some
# arrive, and every robot is done before the time limit; on seed 2 cut at 60 s, some die
# and the rest are truncated. (If a scenario change breaks these premises, the asserts
# below say so: pick new settings with flock_envs.evaluate.)
FINISHING = dict(n_agents=8, time_limit=100.0, collision_distance=1.2)
FINISHING_SEED = 0
TRUNCATED = dict(n_agents=8, time_limit=60.0, collision_distance=0.8)
TRUNCATED_SEED = 2


def fly(env, controller, seed):
    """Run one episode; return per-step (observations, rewards, terminations, truncations, infos)."""
    steps = []
    env.reset(seed=seed)
    while env.agents:
        steps.append(env.step(controller(env)))
    return steps


def test_parallel_api():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports problems as warnings
        parallel_api_test(GFlockParallelEnv(**SMALL), num_cycles=1000)
        # deaths through the API: random velocity changes with a large collision distance
        parallel_api_test(GFlockParallelEnv(n_agents=10, time_limit=12.0, collision_distance=2.0),
                          num_cycles=1000)


def test_parallel_seed():
    parallel_seed_test(lambda: GFlockParallelEnv(**SMALL), num_cycles=50)


def test_render():
    render_test(lambda render_mode=None: parallel_to_aec(GFlockParallelEnv(render_mode=render_mode, **SMALL)))
    env = GFlockParallelEnv(render_mode="rgb_array", render_width=300, **SMALL)
    env.reset(seed=1)
    first = env.render()
    for _ in range(5):
        env.step({a: env.action_space(a).high for a in env.agents})
    later = env.render()
    assert first.shape == later.shape and first.shape[1] == 300 and first.dtype == np.uint8
    assert not np.array_equal(first, later)  # robots (and their trails) moved
    with pytest.warns(UserWarning, match="render_mode"):
        assert GFlockParallelEnv(**SMALL).render() is None  # no render_mode: warning, no frame


@pytest.mark.parametrize("cfg,seed", [(FINISHING, FINISHING_SEED), (TRUNCATED, TRUNCATED_SEED)],
                         ids=["finishing", "truncated"])
def test_bream_through_api_matches_fast_path(cfg, seed):
    env = flock_envs.parallel_env(**cfg)
    steps = fly(env, RuleController(flock_envs.BREAM), seed)
    fast = flock_envs.evaluate(flock_envs.BREAM, seeds=[seed], **cfg)
    got = env.episode_metrics()
    assert set(fast.metrics) <= set(got)
    for name, value in fast.metrics.items():
        assert abs(got[name] - value[0]) <= 1e-9 * max(1.0, abs(value[0])), name
    np.testing.assert_array_equal(env.simulator.state.pos, fast.final_state.pos)
    assert steps[-1][4] and all(info["episode"] == got for info in steps[-1][4].values())
    # the episode is a real test of the bookkeeping: robots die, and (uncut) arrive
    st = env.simulator.state
    n_dead, n_arrived = int((~st.alive).sum()), int(st.arrived.sum())
    n_terminated = sum(sum(s[2].values()) for s in steps)
    n_truncated = sum(sum(s[3].values()) for s in steps)
    assert n_dead >= 1, "premise: some robots die"
    if cfg is FINISHING:
        assert n_arrived >= 1, "premise: some robots arrive"
        assert len(steps) < env.config.max_steps and n_truncated == 0
        assert n_terminated == n_dead + n_arrived == 8
    else:
        assert len(steps) == env.config.max_steps
        assert n_terminated == n_dead + n_arrived and n_truncated == 8 - n_terminated >= 1
        assert sum(steps[-1][3].values()) == n_truncated


def test_robot_by_robot_controller_from_sensing():
    """Each robot computes its own dv from its own sensing slice; still the fast path."""
    cfg, seed = FINISHING, FINISHING_SEED
    env = flock_envs.parallel_env(**cfg)
    table = flock_envs.BREAM.reshape(N_RULES, N_TERMS)
    env.reset(seed=seed)
    while env.agents:
        sens = env.sensing
        actions = {}
        for a in env.agents:
            i = env.robot_index(a)
            actions[a] = combine(table[sens.context[0, i]], sens.features[0, i], env.config)
        env.step(actions)
    fast = flock_envs.evaluate(flock_envs.BREAM, seeds=[seed], **cfg)
    assert env.episode_metrics()["fitness"] == pytest.approx(fast.fitness[0], rel=1e-12)


def test_observation_layout_and_info_context():
    env = flock_envs.parallel_env(n_agents=30, time_limit=40.0)
    obs, infos = env.reset(seed=3)
    ctrl = RuleController(flock_envs.BREAM)
    for _ in range(120):  # into the tunnel: several contexts appear
        obs, _, _, _, infos = env.step(ctrl(env))
    sens, st = env.sensing, env.simulator.state
    seen = set()
    for a, o in obs.items():
        i = env.robot_index(a)
        assert o.shape == (OBS_SIZE,) and o.dtype == np.float32
        assert env.observation_space(a).contains(o)
        for k, term in enumerate(flock_envs.TERMS):
            np.testing.assert_array_equal(o[OBS_SLICES[term]], sens.features[0, i, k].astype(np.float32))
        np.testing.assert_array_equal(o[OBS_SLICES["velocity"]], st.vel[0, i].astype(np.float32))
        onehot = o[OBS_SLICES["context"]]
        assert onehot.sum() == 1 and RULES[int(onehot.argmax())] == infos[a]["context"]
        seen.add(infos[a]["context"])
    assert len(seen) >= 2
    # the observation does not depend on the swarm size
    assert flock_envs.parallel_env(n_agents=3).observation_space("robot_0").shape == (OBS_SIZE,)


def test_termination_bookkeeping_and_rewards():
    env = flock_envs.parallel_env(**FINISHING)
    reward_cfg = env.reward
    env.reset(seed=FINISHING_SEED)
    ctrl = RuleController(flock_envs.BREAM)
    finished_at: dict[str, int] = {}
    k = 0
    with pytest.raises(RuntimeError, match="not ended"):
        env.episode_metrics()
    while env.agents:
        before = env.agents[:]
        pos_before = env.simulator.state.pos[0].copy()
        obs, rew, term, trunc, infos = env.step(ctrl(env))
        k += 1
        for d in (obs, rew, term, trunc, infos):
            assert set(d) == set(before)  # exactly the robots that acted
        st = env.simulator.state
        for a in before:
            i = env.robot_index(a)
            progress = target_distance(pos_before[i], env.scenario) - target_distance(st.pos[0, i], env.scenario)
            expected = reward_cfg.progress * progress
            if term[a]:
                assert a not in finished_at, f"{a} terminated twice"
                finished_at[a] = k
                assert a not in env.agents
                assert not obs[a].any()  # it no longer senses
                assert infos[a]["outcome"] == ("arrived" if st.arrived[0, i] else "died")
                assert "context" not in infos[a]
                expected += reward_cfg.arrival_bonus if st.arrived[0, i] else -reward_cfg.death_penalty
            else:
                assert a in env.agents
            assert rew[a] == pytest.approx(expected, abs=1e-12)
    assert set(finished_at) == set(env.possible_agents)
    st = env.simulator.state
    # termination steps are the kernel's death / arrival times
    times = np.where(st.alive[0], st.arrival_time[0], st.death_time[0])
    for a, step in finished_at.items():
        assert times[env.robot_index(a)] == pytest.approx(step * env.config.dt)
    assert all(info["episode"] == env.episode_metrics() for info in infos.values())
    assert sorted({i["outcome"] for i in infos.values()}) in (["arrived"], ["died"], ["arrived", "died"])
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_max_cycles_truncation_and_state():
    env = GFlockParallelEnv(n_agents=5, max_cycles=7)
    obs, _ = env.reset(seed=2)
    s0 = env.state()
    assert s0.shape == (30,) and s0.dtype == np.float32 and env.state_space.contains(s0)
    np.testing.assert_array_equal(s0[:10], env.simulator.state.pos[0].ravel().astype(np.float32))
    assert s0[20:25].all() and not s0[25:].any()  # alive, none arrived
    for k in range(7):
        obs, rew, term, trunc, infos = env.step({a: np.zeros(2) for a in env.agents})
        assert all(trunc.values()) == (k == 6)
    assert env.agents == [] and not any(term.values())
    m = env.episode_metrics()
    assert m["episode_steps"] == 7 and m["average_time"] == pytest.approx(7 * env.config.dt)
    assert all("episode" in i for i in infos.values())


def test_reset_seeding():
    env = GFlockParallelEnv(n_agents=5)
    env.reset(seed=11)
    a = env.state()
    env.reset()
    b = env.state()
    env.reset(seed=11)
    np.testing.assert_array_equal(env.state(), a)
    env.reset()
    np.testing.assert_array_equal(env.state(), b)  # unseeded resets follow the last seed
    assert not np.array_equal(a, b)
    fast = flock_envs.evaluate(flock_envs.BREAM, n_agents=5, seeds=[11], record_trajectory=True, time_limit=1.0)
    np.testing.assert_array_equal(fast.trajectory[0][0][0].ravel().astype(np.float32), a[:10])


def test_actions_are_limited_by_the_kernel():
    env = GFlockParallelEnv(n_agents=4)
    env.reset(seed=0)
    for _ in range(10):
        env.step({a: np.array([1e6, -1e6]) for a in env.agents})  # finite: clipped, not rejected
    speed = np.linalg.norm(env.simulator.state.vel[0], axis=-1)
    assert np.all(speed <= env.config.v_max + 1e-12)


def test_bad_input():
    env = GFlockParallelEnv(n_agents=4, time_limit=20.0, collision_distance=3.0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    ok = {a: np.zeros(2) for a in env.agents}
    with pytest.raises(ValueError, match="robot_2"):
        env.step({**ok, "robot_2": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="robot_1"):
        env.step({**ok, "robot_1": [np.inf, 0.0]})
    with pytest.raises(ValueError, match="robot_3.*shape"):
        env.step({**ok, "robot_3": np.zeros(3)})
    with pytest.raises(ValueError, match="robot_0.*numeric"):
        env.step({**ok, "robot_0": "fast"})
    with pytest.raises(ValueError, match="missing.*robot_1"):
        env.step({a: v for a, v in ok.items() if a != "robot_1"})
    with pytest.raises(ValueError, match="robot_9"):
        env.step({**ok, "robot_9": np.zeros(2)})
    with pytest.raises(TypeError):
        env.step([np.zeros(2)] * 4)
    # an action for a robot that has already terminated
    ctrl = RuleController(flock_envs.BREAM)
    while len(env.agents) == 4:
        env.step(ctrl(env))
    gone = next(a for a in env.possible_agents if a not in env.agents)
    with pytest.raises(ValueError, match=f"{gone}.*terminated"):
        env.step({**ctrl(env), gone: np.zeros(2)})
    with pytest.raises(ValueError, match="robot_7"):
        env.action_space("robot_7")
    with pytest.raises(ValueError, match="time_limt"):
        GFlockParallelEnv(time_limt=10.0)
    with pytest.raises(ValueError, match="scenario"):
        GFlockParallelEnv(scenario="maze")
    with pytest.raises(ValueError, match="n_agents"):
        GFlockParallelEnv(n_agents=0)
    with pytest.raises(ValueError, match="render_mode"):
        GFlockParallelEnv(render_mode="ansi")
    with pytest.raises(ValueError, match="max_cycles"):
        GFlockParallelEnv(max_cycles=0)
    with pytest.raises(ValueError, match="death_penalty"):
        RewardConfig(death_penalty=float("nan"))
    with pytest.raises(ValueError, match="rows"):
        RuleController(np.stack([flock_envs.BREAM, flock_envs.BREAM]))


def test_custom_reward():
    env = GFlockParallelEnv(n_agents=4, reward=RewardConfig(progress=0.0, death_penalty=0.0, arrival_bonus=0.0))
    env.reset(seed=0)
    _, rew, *_ = env.step({a: np.zeros(2) for a in env.agents})
    assert set(rew.values()) == {0.0}


def test_rule_controller_warns_when_the_env_lacks_its_rule_sets_settings():
    rules = flock_envs.ruleset("brian-guard3")
    env = flock_envs.parallel_env(n_agents=4, time_limit=2)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match=r"crowd_brake.*\*\*rule_set.config"):
        env.step(RuleController(rules)(env))
    env = flock_envs.parallel_env(n_agents=4, time_limit=2, **rules.config)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(RuleController(rules)(env))
