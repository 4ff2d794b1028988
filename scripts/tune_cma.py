"""CMA-ES on the 20 rule weights through the batch API (``optimizers.external``).

Needs the ``cma`` package: ``pip install cma``.

Usage::

    python scripts/tune_cma.py --budget 480 --population 16 --eval-seeds 2 --n-agents 20 --seed 0 --out runs/cma
    python scripts/tune_cma.py --budget 32 --population 8 --n-agents 5 --time-limit 15   # a tiny try

CMA-ES starts at BREAM with step size ``--sigma0`` and keeps its samples inside the
box ``[0, 1]^20`` with cma's ``bounds`` option; every ``ask()`` batch of
``--population`` candidates is flown as one batched ``flock_envs.evaluate`` call on
``--eval-seeds`` common start layouts (fresh ones every batch). The result is the best
candidate evaluated (cma's ``result.xbest``, tracked by the objective). cma draws its
samples from numpy's global generator, which ``--seed`` seeds through cma's ``seed``
option.
"""

from __future__ import annotations

import argparse
import sys

from optimizers.external import add_script_arguments, batches, finish, objective_from_args, run_ask_tell


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_script_arguments(parser, population=16)
    parser.add_argument("--sigma0", type=float, default=0.2, help="initial step size; default %(default)s")
    args = parser.parse_args(argv)
    try:
        import cma
    except ImportError:
        print("tune_cma.py needs the cma package: pip install cma", file=sys.stderr)
        return 2
    generations = batches(args)
    objective = objective_from_args(args)
    options = {"bounds": [objective.lower.tolist(), objective.upper.tolist()], "popsize": args.population,
               # cma treats seed 0 as "seed from the clock"
               "seed": args.seed + 1, "verbose": -9}
    es = cma.CMAEvolutionStrategy(objective.x0.tolist(), args.sigma0, options)
    run_ask_tell(objective, es.ask, lambda X, f: es.tell(list(X), f.tolist()), generations=generations,
                 desc=f"CMA-ES n={args.n_agents}", progress=not args.no_progress, stop=es.stop)
    finish(args, objective.best_weights, objective.best_fitness, method="cma", episodes=objective.episodes,
           run_config={"sigma0": args.sigma0, "cma_version": cma.__version__})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
