"""How BREAM's weights were chosen: a coarse grid of uniform rule sets.

BREAM uses the same (a, b, c, d, e) in all four contexts, like a classic Reynolds
swarm with obstacle avoidance and target seeking. This script evaluates every
combination of the grid below (the same weights in every context) with 20, 60 and
100 robots on seeds 0-2 and ranks them by their worst fitness over the sizes (a rule
set that works for one swarm size only is no expert model). BREAM is the best-ranked
one with some cohesion (c > 0): the script prints which one that is. The overall best
drops cohesion altogether (c = 0; target seeking alone keeps this swarm together),
which a Reynolds model, the paper's baseline, does not.

Usage: python scripts/bream_grid.py [--n-agents 20 60 100] [--seeds 3] [--top 8]
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from flock_envs import evaluate
from flock_envs.params import N_RULES, TERMS

GRID = {
    "repulsion": (0.5, 1.0),
    "alignment": (0.1, 0.4, 0.8),
    "attraction": (0.0, 0.005, 0.02, 0.05),
    "obstacle_avoidance": (0.5, 1.0),
    "target": (0.05, 0.15, 0.3, 0.6),
}
assert tuple(GRID) == TERMS


def grid_fitness(n_agents: list[int], seeds: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every grid point, flown with each swarm size on ``seeds`` seeds.

    Returns:
        combos ``(C, 5)``, fitness ``(S, C)`` and arrival rate ``(S, C)`` (S swarm sizes).
    """
    combos = np.array(list(itertools.product(*GRID.values())))
    weights = np.tile(combos, N_RULES)
    results = [evaluate(weights, n_agents=n, seeds=seeds) for n in n_agents]
    return combos, np.array([r.fitness for r in results]), np.array([r["arrival_rate"] for r in results])


def bream_choice(combos: np.ndarray, fitness: np.ndarray) -> int:
    """Index of the grid point with cohesion whose worst fitness over the sizes is lowest."""
    worst = np.where(combos[:, 2] > 0, fitness.max(axis=0), np.inf)
    return int(np.argmin(worst))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-agents", type=int, nargs="+", default=[20, 60, 100])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--top", type=int, default=8)
    args = parser.parse_args(argv)
    combos, fitness, arrival = grid_fitness(args.n_agents, args.seeds)
    worst = fitness.max(axis=0)
    sizes = " | ".join(f"F (N={n}) | arrival (N={n})" for n in args.n_agents)
    print(f"| a | b | c | d | e | worst F | {sizes} |")
    print("|---" * (6 + 2 * len(args.n_agents)) + "|")
    for i in np.argsort(worst, kind="stable")[: args.top]:
        cells = " | ".join(f"{f:.3g} | {a:.2f}" for f, a in zip(fitness[:, i], arrival[:, i]))
        print("| " + " | ".join(f"{x:g}" for x in combos[i]) + f" | {worst[i]:.3g} | {cells} |")
    pick = bream_choice(combos, fitness)
    print("BREAM's criterion (cohesion c > 0, lowest worst F) picks "
          f"(a, b, c, d, e) = ({', '.join(f'{x:g}' for x in combos[pick])})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
