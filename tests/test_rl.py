"""Shared-policy PPO: the SB3 VecEnv adapter's bookkeeping, the masked rollout buffer,
a tiny training run, evaluation of the policy at another swarm size, and the CLI."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch as th  # noqa: E402

import flock_envs  # noqa: E402
from flock_envs.envs.parallel_env import GFlockParallelEnv  # noqa: E402
from flock_envs.evaluate import spawn_batch  # noqa: E402
from flock_envs.state import SwarmState  # noqa: E402
from optimizers.commands import train_rl  # noqa: E402
from optimizers.rl import (MaskedRolloutBuffer, SwarmVecEnv, action_to_dv, evaluate_policy,  # noqa: E402
                           is_placeholder, load_policy, manifest_path, train_ppo)

# A hand-made generation on the open field (top wall edge at y = 30, target (140, 0), r = 6),
# dt = 0.2 s, 10 steps, zero actions so every robot keeps its velocity:
#   swarm 0: robot 0 flies at 1.5 m/s into the target: |x - 140| = 6.1 after 3 steps, 5.8 after 4 -> arrives at step 4;
#            robot 1 climbs at 1.5 m/s from 1.6 m below the wall: 0.1 m < robot_radius after 5 steps -> dies at 5;
#            robots 2 and 3 fly head-on from 2 m apart: 0.2 m < collision_distance after 3 steps -> both die at 3;
#            robot 4 hovers -> truncated at step 10.
#   swarm 1: five robots hover far apart -> all truncated at step 10.
HAND = dict(scenario="open", time_limit=2.0)
POS = np.array([[[133.0, 0.0], [20.0, 28.4], [50.0, 0.0], [52.0, 0.0], [20.0, 0.0]],
                [[20.0, -10.0], [40.0, -10.0], [60.0, -10.0], [80.0, -10.0], [100.0, -10.0]]])
VEL = np.zeros_like(POS)
VEL[0, 0] = (1.5, 0.0)
VEL[0, 1] = (0.0, 1.5)
VEL[0, 2] = (1.5, 0.0)
VEL[0, 3] = (-1.5, 0.0)
ENDS = {0: 4, 1: 5, 2: 3, 3: 3}  # slot -> step its robot terminates; every other slot is truncated at 10
HORIZON = 10


def hand_episode(seed=0):
    env = SwarmVecEnv(n_agents=5, n_swarms=2, seed=seed, **HAND)
    first = env.reset_to(SwarmState.initial(POS, VEL))
    steps = [env.step(np.zeros((env.num_envs, 2), dtype=np.float32)) for _ in range(HORIZON)]
    return env, first, steps


def test_adapter_bookkeeping_on_hand_made_episode():
    env, first, steps = hand_episode()
    assert env.num_envs == 10 and not is_placeholder(first).any()
    for k, (obs, rew, done, infos) in enumerate(steps, start=1):
        for slot in range(env.num_envs):
            end = ENDS.get(slot, HORIZON)
            info = infos[slot]
            if k < end:  # flying
                assert not done[slot] and "terminal_observation" not in info
                assert not is_placeholder(obs[slot])
            elif k == end:  # its episode ends now, with the real final observation
                assert done[slot]
                truncated = slot not in ENDS
                assert info["TimeLimit.truncated"] is truncated
                assert is_placeholder(info["terminal_observation"]) != truncated
            else:  # placeholder: zero reward, done, no terminal observation
                assert done[slot] and rew[slot] == 0.0 and "terminal_observation" not in info
                if k < HORIZON:  # (after the last step the slot holds a fresh robot)
                    assert is_placeholder(obs[slot]) and not info
    # rewards: progress (m) towards the target plus the bonus / penalty of the ending step
    rew = np.array([s[1] for s in steps])  # (10 steps, 10 slots)
    bonus, penalty = env.reward.arrival_bonus, env.reward.death_penalty
    np.testing.assert_allclose(rew[:4, 0], [0.3, 0.3, 0.3, 0.3 + bonus], rtol=1e-5)
    np.testing.assert_allclose(rew[:3, 2], [0.3, 0.3, 0.3 - penalty], rtol=1e-5)
    np.testing.assert_allclose(rew[:3, 3], [-0.3, -0.3, -0.3 - penalty], rtol=1e-5)
    assert rew[4, 1] < -penalty < rew[3, 1] < 0  # climbing away from the target, dying at step 5
    assert not rew[:, 4].any() and not rew[:, 5:].any()  # hovering robots
    # one episode record per swarm, in its robot-0 slot, after the last step
    last_infos = steps[-1][3]
    records = [i for i, info in enumerate(last_infos) if "episode" in info]
    assert records == [0, 5]
    ep0, ep1 = last_infos[0]["episode"], last_infos[5]["episode"]
    assert ep0["l"] == ep1["l"] == HORIZON
    assert ep0["death_rate"] == pytest.approx(0.6) and ep0["arrival_rate"] == pytest.approx(0.2)
    assert ep1["death_rate"] == 0 and ep1["arrival_rate"] == 0
    assert ep0["r"] == pytest.approx(rew[:, :5].sum(axis=0).mean(), rel=1e-5)
    assert set(flock_envs.METRIC_NAMES) <= set(ep0)
    # the generation restarted: fresh swarms in every slot, no stale observation
    assert not is_placeholder(steps[-1][0]).any() and env.simulator.state.steps == 0
    assert env.real_transitions == 3 + 3 + 4 + 5 + 10 + 5 * 10 and env.swarm_episodes == 2


def _fill_buffer(env, first, steps, placeholder_value):
    buf = MaskedRolloutBuffer(HORIZON, env.observation_space, env.action_space, device="cpu",
                              gae_lambda=0.95, gamma=0.99, n_envs=env.num_envs)
    last_obs, starts = first, np.ones(env.num_envs, dtype=bool)
    rng = np.random.default_rng(0)
    for obs, rew, done, _ in steps:
        values = np.where(is_placeholder(last_obs), placeholder_value, rng.normal(size=env.num_envs))
        buf.add(last_obs, np.zeros((env.num_envs, 2), dtype=np.float32), rew, starts,
                th.as_tensor(values, dtype=th.float32), th.zeros(env.num_envs))
        last_obs, starts = obs, done
    buf.compute_returns_and_advantage(last_values=th.zeros(env.num_envs), dones=starts)
    return buf


def test_masked_buffer_drops_placeholders_and_never_bootstraps_through_them():
    env, first, steps = hand_episode()
    buf = _fill_buffer(env, first, steps, placeholder_value=0.0)
    assert buf.valid.sum() == env.real_transitions == 75
    # advantages of real transitions do not depend on what the placeholders hold
    other = _fill_buffer(*hand_episode(), placeholder_value=1e6)
    np.testing.assert_allclose(other.advantages[other.valid], buf.advantages[buf.valid], rtol=1e-6)
    assert np.abs(other.advantages[~other.valid]).max() > 1e5  # (they do differ there)
    samples = list(buf.get(batch_size=16))
    assert sum(len(s.observations) for s in samples) == 75
    assert all((s.observations[:, 12:].sum(dim=1) == 1).all() for s in samples)  # live robots only


def test_adapter_matches_the_pettingzoo_env():
    """One swarm through the adapter and through the PettingZoo env: same rewards and ends."""
    cfg = dict(n_agents=6, time_limit=6.0, collision_distance=1.5)
    vec = SwarmVecEnv(n_swarms=1, **cfg)
    pz = GFlockParallelEnv(**cfg)
    pz.reset(seed=4)
    vec.reset_to(spawn_batch(pz.scenario, 6, pz.config, [4]))
    rng = np.random.default_rng(1)
    ended = 0
    while pz.agents:
        a = rng.uniform(-1, 1, size=(6, 2)).astype(np.float32)
        live = pz.agents[:]
        dv = action_to_dv(a, pz.config)
        _, rew, term, trunc, _ = pz.step({x: dv[pz.robot_index(x)] for x in live})
        _, vrew, vdone, _ = vec.step(a)
        for x in live:
            i = pz.robot_index(x)
            assert vrew[i] == pytest.approx(rew[x], rel=1e-6, abs=1e-6)
            assert vdone[i] == (term[x] or trunc[x])
            ended += term[x]
    assert ended > 0  # some robots collided on the way


def test_tiny_ppo_run_and_evaluation_at_another_size(tmp_path):
    out = train_ppo(n_agents=5, timesteps=320, seed=0, out_path=tmp_path / "swarm", n_swarms=2,
                    time_limit=4.0, progress=True, checkpoint_every=100,
                    ppo_kwargs=dict(n_steps=16, batch_size=40, n_epochs=2))
    assert out == tmp_path / "swarm.zip" and out.is_file()
    assert not (tmp_path / "swarm.ckpt.zip").exists()  # the final file supersedes the checkpoint
    model = load_policy(out)
    assert model.gflock_meta["n_agents"] == 5 and model.num_timesteps == 320
    # 32 simulated steps of 20-step generations: one generation of 2 swarms -> 2 records, not 10
    assert len(model.ep_info_buffer) == 2
    ev = evaluate_policy(out, n_agents=8, seeds=[0, 1], time_limit=4.0, record_trajectory=True)
    fast = flock_envs.evaluate(flock_envs.BREAM, n_agents=8, seeds=[0, 1], time_limit=4.0)
    assert set(ev.metrics) == set(fast.metrics)
    assert ev.per_seed["fitness"].shape == (1, 2) and np.isfinite(ev.fitness).all()
    assert ev.trajectory[0][0].shape == (2, 8, 2) and len(ev.trajectory) == 21
    again = evaluate_policy(model, n_agents=8, seeds=[0, 1], time_limit=4.0)
    assert again.row(0) == ev.row(0)  # deterministic actions: a reproducible score


def test_resume_from_checkpoint(tmp_path):
    kw = dict(n_agents=3, seed=1, out_path=tmp_path / "p.zip", n_swarms=1, time_limit=2.0, progress=False,
              ppo_kwargs=dict(n_steps=8, batch_size=24, n_epochs=1))
    first = train_ppo(timesteps=48, **kw)
    os.replace(first, tmp_path / "p.ckpt.zip")  # pretend the run stopped after 48 steps
    os.replace(manifest_path(first), manifest_path(tmp_path / "p.ckpt.zip"))
    out = train_ppo(timesteps=96, resume=True, **kw)
    resumed = load_policy(out)
    assert resumed.num_timesteps == 96 and resumed.rollout_buffer_class is MaskedRolloutBuffer
    os.replace(out, tmp_path / "p.ckpt.zip")
    os.replace(manifest_path(out), manifest_path(tmp_path / "p.ckpt.zip"))
    with pytest.raises(ValueError, match="n_agents"):
        train_ppo(timesteps=96, resume=True, **{**kw, "n_agents": 4})


def test_cli_train_rl(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    train_rl.register(parser.add_subparsers())
    args = parser.parse_args(["train-rl", "--n-agents", "3", "--timesteps", "48", "--seed", "0", "--out",
                              str(tmp_path / "cli.zip"), "--time-limit", "2", "--n-swarms", "1",
                              "--no-progress", "--eval-seeds", "1", "--reward-death-penalty", "5"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "| PPO (cli.zip) |" in text and "| BREAM |" in text
    assert load_policy(tmp_path / "cli.zip").gflock_meta["reward"]["death_penalty"] == 5.0


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="n_swarms"):
        SwarmVecEnv(n_agents=3, n_swarms=0)
    with pytest.raises(ValueError, match="time_limt"):
        SwarmVecEnv(n_agents=3, time_limt=3.0)
    env = SwarmVecEnv(n_agents=3, n_swarms=1)
    env.reset()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        env.reset_to(SwarmState.initial(np.zeros((2, 3, 2)), np.zeros((2, 3, 2))))
    with pytest.raises(ValueError, match="timesteps"):
        train_ppo(n_agents=3, timesteps=0, out_path=tmp_path / "x.zip")
    with pytest.raises(FileNotFoundError, match="nope.zip"):
        evaluate_policy(tmp_path / "nope.zip")
    junk = tmp_path / "junk.zip"
    junk.write_text("not a zip")
    with pytest.raises(ValueError, match="junk.zip"):
        load_policy(junk)


def test_missing_sb3_gives_install_hint():
    code = ("import sys; sys.modules['stable_baselines3'] = None\n"
            "try:\n    import optimizers.rl\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert 'pip install "flock-envs[sb3]"' in out


def test_training_is_reproducible(tmp_path):
    kw = dict(n_agents=3, timesteps=96, seed=3, n_swarms=1, time_limit=2.0, progress=False,
              ppo_kwargs=dict(n_steps=16, batch_size=24, n_epochs=2))
    a = load_policy(train_ppo(out_path=tmp_path / "a.zip", **kw)).policy.state_dict()
    b = load_policy(train_ppo(out_path=tmp_path / "b.zip", **kw)).policy.state_dict()
    assert all(th.equal(a[k], b[k]) for k in a)


def test_a_scenario_family_flies_one_map_per_swarm_in_training_and_evaluation(tmp_path):
    # The PPO adapter and evaluate_policy fly map s of a family in swarm / episode s, as evaluate does.
    from flock_envs.scenarios import resolve_layouts

    env = SwarmVecEnv(n_agents=4, n_swarms=3, scenario="random", seed=0, time_limit=10.0)
    env.reset()
    layouts = env.simulator.layouts
    assert len({id(sc) for sc in layouts}) == 3  # three different maps
    np.testing.assert_array_equal(env._targets[:, 0], np.stack([sc.target for sc in layouts]))
    env.step(np.zeros((env.num_envs, 2), dtype=np.float32))
    seeds = [5, 6]
    policy = train_ppo(n_agents=4, timesteps=32, seed=0, out_path=tmp_path / "p", n_swarms=2, time_limit=4.0,
                       progress=False, ppo_kwargs=dict(n_steps=8, batch_size=16, n_epochs=1))
    ev = evaluate_policy(policy, scenario="random", n_agents=4, seeds=seeds, time_limit=5.0)
    expected = resolve_layouts("random", 4, flock_envs.SimConfig(time_limit=5.0), seeds)
    assert [sc.target.tolist() for sc in ev.layouts] == [sc.target.tolist() for sc in expected]


def test_a_policy_not_written_by_this_package_is_refused_before_sb3_reads_it(tmp_path):
    kw = dict(n_agents=2, timesteps=16, seed=0, n_swarms=1, time_limit=1.0, progress=False,
              ppo_kwargs=dict(n_steps=8, batch_size=8, n_epochs=1))
    ours = train_ppo(out_path=tmp_path / "ours.zip", **kw)
    manifest = json.loads(manifest_path(ours).read_text())
    assert len(manifest["sha256"]) == 64 and load_policy(ours).num_timesteps == 16
    # a crafted zip: SB3 would unpickle its data (and run the code in it); it is never opened
    crafted = tmp_path / "crafted.zip"
    data = bytearray(ours.read_bytes())
    data[len(data) // 2] ^= 0xFF
    crafted.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="no manifest crafted.zip.manifest.json beside it"):
        load_policy(crafted)
    manifest_path(crafted).write_text(json.dumps(manifest))  # our manifest, another file
    with pytest.raises(ValueError, match="its SHA-256 is not the one in"):
        load_policy(crafted)
    with pytest.raises(ValueError, match="not a regular file"):
        load_policy("/dev/zero")
    # train-rl --resume goes through the same check
    os.replace(crafted, tmp_path / "p.ckpt.zip")
    os.replace(manifest_path(crafted), manifest_path(tmp_path / "p.ckpt.zip"))
    with pytest.raises(ValueError, match="SHA-256"):
        train_ppo(out_path=tmp_path / "p.zip", resume=True, **kw)
    assert not (tmp_path / "p.zip").exists()


def test_train_ppo_refuses_to_overwrite_an_existing_policy(tmp_path):
    kw = dict(n_agents=2, timesteps=16, seed=0, n_swarms=1, time_limit=1.0, progress=False,
              ppo_kwargs=dict(n_steps=8, batch_size=8, n_epochs=1))
    path = tmp_path / "ppo20.zip"
    path.write_bytes(b"a 3M-step policy")
    with pytest.raises(FileExistsError, match="ppo20.zip already exists"):
        train_ppo(out_path=path, **kw)
    assert path.read_bytes() == b"a 3M-step policy"
    train_ppo(out_path=path, overwrite=True, **kw)
    assert load_policy(path).num_timesteps == 16
