"""``gflock train-rl``: train a PPO policy shared by every robot, save it, score it."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from pathlib import Path

from flock_envs.envs.parallel_env import RewardConfig
from flock_envs.params import MAX_AGENTS

from ..results import HELD_OUT_SEEDS
from .common import add_force_argument, add_sim_arguments, check_outputs, int_in, sim_config


def policy_paths(out: str) -> tuple[Path, Path]:
    """The policy file ``train_ppo`` writes for ``--out`` and its checkpoint."""
    path = Path(out)
    if path.suffix != ".zip":
        path = path.with_name(path.name + ".zip")
    return path, path.with_name(path.stem + ".ckpt.zip")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train-rl", help="train a shared-policy PPO swarm controller (needs the sb3 extra)",
        description="Train one Stable-Baselines3 PPO policy shared by all robots (each robot one env "
                    "slot), save it as a .zip, and print its held-out metrics next to BREAM.")
    add_sim_arguments(p)
    p.add_argument("--timesteps", type=int_in(1), default=200_000,
                   help="SB3 timesteps (robot slot-steps) (default: %(default)s)")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0,
                   help="seed of PPO and of the training layouts (default: %(default)s)")
    p.add_argument("--out", default="ppo_swarm.zip", help="policy file to write (.zip) (default: %(default)s)")
    add_force_argument(p, "--out policy and checkpoint (default: refuse)")
    p.add_argument("--n-swarms", type=int_in(1, MAX_AGENTS), default=4,
                   help="swarms simulated side by side (default: %(default)s)")
    p.add_argument("--checkpoint-every", type=int_in(1), default=None, metavar="STEPS",
                   help="save <out>.ckpt.zip every STEPS timesteps (default: no checkpoints)")
    p.add_argument("--resume", action="store_true",
                   help="continue from <out>.ckpt.zip if present (same settings as the run that wrote it)")
    p.add_argument("--eval-seeds", type=int_in(0, len(HELD_OUT_SEEDS)), default=3,
                   help=f"held-out layouts to score (the first K of seeds 1000..1029), 0..{len(HELD_OUT_SEEDS)}; "
                        f"0 skips (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    group = p.add_argument_group("reward shaping (default: RewardConfig)")
    for f in dataclasses.fields(RewardConfig):
        group.add_argument(f"--reward-{f.name.replace('_', '-')}", dest=f"reward_{f.name}", type=float,
                           default=f.default, help=f"RewardConfig.{f.name} (default: {f.default})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    path, ckpt = policy_paths(args.out)
    # A resumed run replaces its own checkpoint; a fresh one with --checkpoint-every would
    # replace someone else's.
    check_outputs({"--out": path, "the checkpoint": ckpt if args.checkpoint_every and not args.resume else None},
                  args.force)
    try:
        from optimizers.rl import evaluate_policy, train_ppo
    except ImportError as exc:
        print(f"gflock train-rl: error: {exc}", file=sys.stderr)
        return 1
    import flock_envs

    config = sim_config(args)
    reward = RewardConfig(**{f.name: getattr(args, f"reward_{f.name}") for f in dataclasses.fields(RewardConfig)})
    path = train_ppo(args.n_agents, args.timesteps, args.seed, args.out, scenario=args.scenario,
                     n_swarms=args.n_swarms, reward=reward, progress=not args.no_progress,
                     checkpoint_every=args.checkpoint_every, resume=args.resume, overwrite=args.force,
                     **config)
    print(f"policy written to {path}")
    if args.eval_seeds > 0:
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
