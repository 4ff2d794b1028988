"""Side by side: our batched simulator against VMAS's ``flocking`` scenario, same N and batch.

Usage: python scripts/bench_vs_vmas.py [--quick] [--sizes N ...] [--batches B ...] [--steps K]
                                       [--vmas-budget S] [--ratio-at N B] [--threads T]

VMAS (the Vectorized Multi-Agent Simulator, PyTorch) is not a dependency of this project:
``pip install vmas`` to compare (its half of the table is skipped, with that hint, when it
is missing). For every (N, B) cell, B episodes of N robots are stepped in one process:

* ours: BREAM in the ``tunnel`` scenario, the compiled run loop (``Simulator.run``, the
  path of ``evaluate`` and the tuners), ``--steps`` steps after one warm-up step (fewer for
  big cells, at most about 2e6 agent-steps); only robots still in the flock (alive, not
  arrived) count as agent-steps;
* VMAS: ``vmas.make_env("flocking", num_envs=B, n_agents=N)`` on the CPU, the scenario's
  own defaults (5 obstacles, 12 lidar rays, 5 physics substeps, its rewards and
  observations), a fixed action per agent, ``env.step`` after one warm-up step until
  ``--steps`` steps or ``--vmas-budget`` seconds (at least one timed step: a cell whose
  warm-up step alone exceeds the budget reports that step, marked ``*``). Its agents never
  leave the flock, so every agent counts. So that N robots fit VMAS's 2 m x 2 m arena, its
  spawn spacing ``min_dist_between_entities`` is ``min(0.15, 0.7 / sqrt(N))`` (0.15 is
  its default).

Both run on ``--threads`` threads (numba's and torch's; default 1). The table gives
agent-steps per second of each and their ratio (ours / VMAS, > 1: ours is faster); the
last line reads ``ratio N=100 B=32: <ours / VMAS>`` (``--ratio-at``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_sim import agent_steps_per_second  # noqa: E402

VMAS_HINT = "VMAS is not installed: pip install vmas (it needs torch; `pip install vmas --no-deps` keeps yours)"


def import_vmas():
    """``(vmas, torch)``, or None when VMAS (or torch) is missing."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    return vmas, torch


def vmas_agent_steps_per_second(vmas, torch, n_agents: int, batch: int, steps: int, budget_s: float,
                                seed: int = 0) -> tuple[float, int, bool]:
    """VMAS ``flocking`` agent-steps per second: ``(rate, steps timed, warm-up step reused)``."""
    env = vmas.make_env("flocking", num_envs=batch, device="cpu", continuous_actions=True, n_agents=n_agents,
                        seed=seed, min_dist_between_entities=min(0.15, 0.7 / math.sqrt(n_agents)))
    env.reset()
    gen = torch.Generator().manual_seed(seed)
    actions = [torch.rand(batch, 2, generator=gen) * 2 - 1 for _ in env.agents]
    start = time.perf_counter()
    env.step(actions)  # warm-up
    warm = time.perf_counter() - start
    if warm > budget_s:  # one step already spent the budget: report it
        return n_agents * batch / warm, 1, True
    done = 0
    start = time.perf_counter()
    while done < steps:
        env.step(actions)
        done += 1
        if time.perf_counter() - start > budget_s:
            break
    return n_agents * batch * done / (time.perf_counter() - start), done, False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="a tiny try: N 20 100, B 1 32, 5 steps, 5 s of VMAS per cell")
    parser.add_argument("--sizes", type=int, nargs="+", help="swarm sizes N (default 20 100 1000)")
    parser.add_argument("--batches", type=int, nargs="+", help="batch sizes B (default 1 32)")
    parser.add_argument("--steps", type=int, help="steps per cell, >= 5 (default 100, --quick 5)")
    parser.add_argument("--vmas-budget", type=float, help="seconds of VMAS stepping per cell (default 30, --quick 5)")
    parser.add_argument("--ratio-at", type=int, nargs=2, default=[100, 32], metavar=("N", "B"),
                        help="the cell of the last line (default 100 32; added to the cells if missing)")
    parser.add_argument("--threads", type=int, default=1, help="numba and torch threads (default 1)")
    args = parser.parse_args(argv)
    sizes = args.sizes or ([20, 100] if args.quick else [20, 100, 1000])
    batches = args.batches or [1, 32]
    steps = args.steps or (5 if args.quick else 100)
    budget = args.vmas_budget or (5.0 if args.quick else 30.0)
    cells = [(n, b) for n in sizes for b in batches]
    if tuple(args.ratio_at) not in cells:
        cells.append(tuple(args.ratio_at))

    import numba

    numba.set_num_threads(max(1, min(args.threads, numba.config.NUMBA_NUM_THREADS)))
    found = import_vmas()
    if found is None:
        print(f"{VMAS_HINT}; flying our half only")
    else:
        found[1].set_num_threads(args.threads)
        print(f"VMAS {getattr(found[0], '__version__', '?')} (torch {found[1].__version__}, CPU)")
    agent_steps_per_second(5, 2, 5, compiled_loop=True)  # load the compiled kernels once
    print(f"threads {numba.get_num_threads()}; agent-steps per second (ours: robots in the flock only)")
    print(f"{'N':>6} {'B':>4} {'steps':>5} {'ours':>12} {'VMAS':>12} {'VMAS steps':>10} {'ours/VMAS':>10}")
    ratios = {}
    for n, b in cells:
        k = int(max(5, min(steps, 2e6 // (n * b))))  # at least 5 (a time limit of >= 1 s)
        ours = agent_steps_per_second(n, b, k, compiled_loop=True)
        line = f"{n:>6} {b:>4} {k:>5} {ours:>12,.0f}"
        if found is None:
            line += f" {'-':>12} {'-':>10} {'-':>10}"
        else:
            theirs, done, reused = vmas_agent_steps_per_second(*found, n, b, k, budget)
            ratios[(n, b)] = ours / theirs
            line += f" {theirs:>12,.0f} {str(done) + ('*' if reused else ''):>10} {ours / theirs:>10,.1f}"
        print(line, flush=True)
    n, b = args.ratio_at
    if found is None:
        print(f"ratio N={n} B={b}: n/a ({VMAS_HINT})")
    else:
        print(f"ratio N={n} B={b}: {ratios[(n, b)]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
