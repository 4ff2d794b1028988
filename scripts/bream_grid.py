"""How BREAM's weights were chosen: the best uniform rule set on a coarse grid.

BREAM uses the same (a, b, c, d, e) in all four contexts, like a classic Reynolds
swarm with obstacle avoidance and target seeking. This script evaluates every
combination of the grid below (the same weights in every context) with 20, 60 and
100 robots on seeds 0-2 and prints the best ones by the geometric mean of the fitness
over the sizes. Usage: python scripts/bream_grid.py [--n-agents 20 60 100]
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from flock_envs import evaluate
from flock_envs.params import N_RULES

GRID = {
    "repulsion": (0.5, 1.0),
    "alignment": (0.1, 0.4, 0.8),
    "attraction": (0.0, 0.005, 0.02, 0.05),
    "obstacle_avoidance": (0.5, 1.0),
    "target": (0.05, 0.15, 0.3, 0.6),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-agents", type=int, nargs="+", default=[20, 60, 100])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--top", type=int, default=8)
    args = parser.parse_args()
    combos = list(itertools.product(*GRID.values()))
    weights = np.array([np.tile(c, N_RULES) for c in combos])
    results = [evaluate(weights, n_agents=n, seeds=args.seeds) for n in args.n_agents]
    log_f = np.mean([np.log(r.fitness) for r in results], axis=0)
    sizes = " | ".join(f"F (N={n}) | arrival (N={n})" for n in args.n_agents)
    print(f"| a | b | c | d | e | geo-mean F | {sizes} |")
    print("|---" * (6 + 2 * len(args.n_agents)) + "|")
    for i in np.argsort(log_f)[: args.top]:
        cells = " | ".join(f"{r.fitness[i]:.3g} | {r['arrival_rate'][i]:.2f}" for r in results)
        print("| " + " | ".join(f"{x:g}" for x in combos[i]) + f" | {np.exp(log_f[i]):.3g} | {cells} |")


if __name__ == "__main__":
    main()
