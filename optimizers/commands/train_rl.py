"""``gflock train-rl``: train a PPO policy shared by every robot, save it, score it."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from flock_envs.envs.parallel_env import RewardConfig

from .common import add_sim_arguments, sim_config


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train-rl", help="train a shared-policy PPO swarm controller (needs the sb3 extra)",
        description="Train one Stable-Baselines3 PPO policy shared by all robots (each robot one env "
                    "slot), save it as a .zip, and print its held-out metrics next to BREAM.")
    add_sim_arguments(p)
    p.add_argument("--timesteps", type=int, default=200_000, help="SB3 timesteps (robot slot-steps)")
    p.add_argument("--seed", type=int, default=0, help="seed of PPO and of the training layouts")
    p.add_argument("--out", default="ppo_swarm.zip", help="policy file to write (.zip)")
    p.add_argument("--n-swarms", type=int, default=4, help="swarms simulated side by side")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="STEPS",
                   help="save <out>.ckpt.zip every STEPS timesteps")
    p.add_argument("--resume", action="store_true", help="continue from <out>.ckpt.zip if present")
    p.add_argument("--eval-seeds", type=int, default=3,
                   help="held-out layouts to score (the first K of seeds 1000..1009); 0 skips")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    group = p.add_argument_group("reward shaping (default: RewardConfig)")
    for f in dataclasses.fields(RewardConfig):
        group.add_argument(f"--reward-{f.name.replace('_', '-')}", dest=f"reward_{f.name}", type=float,
                           default=f.default, help=f"RewardConfig.{f.name} [default {f.default}]")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        from optimizers.rl import evaluate_policy, train_ppo
    except ImportError as exc:
        print(f"gflock train-rl: error: {exc}", file=sys.stderr)
        return 2
    import flock_envs

    config = sim_config(args)
    reward = RewardConfig(**{f.name: getattr(args, f"reward_{f.name}") for f in dataclasses.fields(RewardConfig)})
    path = train_ppo(args.n_agents, args.timesteps, args.seed, args.out, scenario=args.scenario,
                     n_swarms=args.n_swarms, reward=reward, progress=not args.no_progress,
                     checkpoint_every=args.checkpoint_every, resume=args.resume, **config)
    print(f"policy written to {path}")
    if args.eval_seeds > 0:
        from ..results import HELD_OUT_SEEDS

        if args.eval_seeds > len(HELD_OUT_SEEDS):
            raise ValueError(f"--eval-seeds at most {len(HELD_OUT_SEEDS)}, got {args.eval_seeds}")
        seeds = HELD_OUT_SEEDS[:args.eval_seeds]
        common = dict(scenario=args.scenario, n_agents=args.n_agents, seeds=seeds, **config)
        rows = [(f"PPO ({path.name})", evaluate_policy(path, **common)),
                ("BREAM", flock_envs.evaluate(flock_envs.BREAM, **common))]
        names = flock_envs.METRIC_NAMES
        print(f"\nheld-out metrics, {args.n_agents} robots, seeds {seeds[0]}..{seeds[-1]} (smaller is better):")
        print("| rules | " + " | ".join(names) + " |")
        print("|---" * (len(names) + 1) + "|")
        for label, ev in rows:
            print(f"| {label} | " + " | ".join(f"{ev.metrics[k][0]:.4g}" for k in names) + " |")
    return 0
