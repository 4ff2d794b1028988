"""A plain Gymnasium loop that tunes the 20 rule weights: no optimizer library at all.

Needs only this package (Gymnasium comes with it).

Usage::

    python scripts/tune_gym_loop.py --budget 480 --population 16 --n-agents 20 --seed 0 --out runs/hill
    python scripts/tune_gym_loop.py --algo random --budget 480 --out runs/random
    python scripts/tune_gym_loop.py --single --budget 16 --population 4 --n-agents 5 --time-limit 15   # a tiny try

Each step of ``GFlock-Tunnel-v0`` flies one whole episode with the action as rule
weights; ``info["fitness"]`` is its fitness (the reward is ``-F``). The loop runs a
(1 + lambda) hill climb from BREAM (``--algo hill``: ``--population - 1`` Gaussian
perturbations of the incumbent, step ``--sigma``, plus the incumbent itself, all
clipped to the action space) or a uniform random search (``--algo random``, first
candidate BREAM). A candidate's fitness is its mean over ``--eval-seeds`` start layouts,
the same for every candidate of a generation (each env is reset with the generation's
seeds), so their fitnesses compare fairly; the hill climb moves to the best of them.
By default a generation is one step of the vector env
``gym.make_vec("GFlock-Tunnel-v0", num_envs=population x eval_seeds)``, which flies
all episodes as one batch; ``--single`` steps ``gym.make("GFlock-Tunnel-v0")`` once per
episode instead (same numbers, one simulation per episode).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import flock_envs
from flock_envs import BREAM
from optimizers.commands.common import sim_config
from optimizers.external import add_script_arguments, batches, finish, generation_record, history_for
from optimizers.results import progress_bar, progress_postfix, training_seeds

gym.register_envs(flock_envs)  # makes the GFlock-* ids known (importing flock_envs does it too)


def fly_vector(envs: gym.vector.VectorEnv, candidates: np.ndarray, seeds: list[int]) -> dict[str, np.ndarray]:
    """Every candidate on every seed in one vector step (``num_envs = P x K``).

    Sub-env ``p * K + k`` flies candidate ``p`` after a reset with ``seeds[k]``.
    Returns ``{metric: (P, K)}``.
    """
    P, K = len(candidates), len(seeds)
    envs.reset(seed=list(seeds) * P)
    _, _, _, _, infos = envs.step(np.repeat(candidates, K, axis=0).astype(np.float32))
    final = infos["final_info"]
    return {k: np.asarray(v, dtype=np.float64).reshape(P, K) for k, v in final.items()
            if not k.startswith("_") and k != "layout_seed"}


def fly_single(env: gym.Env, candidates: np.ndarray, seeds: list[int]) -> dict[str, np.ndarray]:
    """One ``env.step`` per candidate and seed, each after ``reset(seed=...)``; ``{metric: (P, K)}``."""
    rows = []
    for x in candidates:
        for seed in seeds:
            env.reset(seed=seed)
            _, _, _, _, info = env.step(x.astype(np.float32))
            rows.append({k: v for k, v in info.items() if k != "layout_seed"})
    return {k: np.array([row[k] for row in rows], dtype=np.float64).reshape(len(candidates), len(seeds))
            for k in rows[0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_script_arguments(parser, population=16, objective=False)  # it scores by the env's own reward (-F)
    parser.add_argument("--algo", choices=("hill", "random"), default="hill", help="default %(default)s")
    parser.add_argument("--sigma", type=float, default=0.1, help="hill-climb step size; default %(default)s")
    parser.add_argument("--single", action="store_true", help="gym.make and one step per candidate")
    args = parser.parse_args(argv)
    generations = batches(args)
    env_id = flock_envs.ENV_IDS[args.scenario]
    kwargs = dict(n_agents=args.n_agents, **sim_config(args))
    if args.single:
        env = gym.make(env_id, **kwargs)
        space, fly = env.action_space, fly_single
    else:
        env = gym.make_vec(env_id, num_envs=args.population * args.eval_seeds, **kwargs)
        space, fly = env.single_action_space, fly_vector
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    rng = np.random.default_rng(args.seed)
    history = history_for(args)
    incumbent = np.array(BREAM, dtype=np.float64)
    best_x, best_f, episodes = incumbent.copy(), np.inf, 0
    start = clock = time.perf_counter()
    with progress_bar(generations, desc=f"{args.algo} (gym) n={args.n_agents}",
                      enabled=not args.no_progress) as bar:
        for g in range(generations):
            if args.algo == "hill":
                steps = rng.normal(0.0, args.sigma, size=(args.population - 1, len(low)))
                X = np.vstack([incumbent, np.clip(incumbent + steps, low, high)])
            else:
                X = rng.uniform(low, high, size=(args.population, len(low)))
                if g == 0:
                    X[0] = BREAM
            seeds = list(training_seeds(args.seed, g, args.eval_seeds))
            metrics = {k: v.mean(axis=1) for k, v in fly(env, X, seeds).items()}  # mean over layouts
            fitness = metrics["fitness"]
            episodes += len(X) * len(seeds)
            k = int(np.argmin(fitness))
            incumbent = X[k].copy()  # the hill climb moves to this layout's best
            if fitness[k] < best_f:
                best_x, best_f = X[k].copy(), float(fitness[k])
            now = time.perf_counter()
            if history is not None:
                history.append(generation_record(g, fitness, metrics, X, seeds, episodes=episodes,
                                                 best_so_far=best_f, wall_s=now - clock, elapsed_s=now - start))
            clock = now
            bar.update(1)
            progress_postfix(bar, g, best_f, float(np.mean(fitness)))
    env.close()
    finish(args, best_x, best_f, method=f"gym_{args.algo}", episodes=episodes,
           run_config={"algo": args.algo, "sigma": args.sigma, "single": args.single})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
