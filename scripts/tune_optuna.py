"""Optuna (TPE) on the 20 rule weights through the batch API (``optimizers.external``).

Needs Optuna: ``pip install optuna``.

Usage::

    python scripts/tune_optuna.py --budget 480 --population 16 --eval-seeds 2 --n-agents 20 --seed 0 --out runs/optuna
    python scripts/tune_optuna.py --budget 16 --population 8 --n-agents 5 --time-limit 15   # a tiny try

Optuna's ask/tell interface gives batches: ``--population`` trials are asked (the TPE
sampler's ``constant_liar`` keeps the pending ones apart), flown as one batched
``flock_envs.evaluate`` call on ``--eval-seeds`` common start layouts, and told their
fitness. The first trial is BREAM (``enqueue_trial``). Each weight is a float
parameter named as in ``flock_envs.WEIGHT_NAMES`` (``"confined.repulsion"`` ...) with
the bounds of ``flock_envs.weight_bounds()``.
"""

from __future__ import annotations

import argparse
import sys
import warnings

import numpy as np

from optimizers.external import add_script_arguments, batches, finish, objective_from_args, run_ask_tell


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_script_arguments(parser, population=16)
    args = parser.parse_args(argv)
    try:
        import optuna
    except ImportError:
        print("tune_optuna.py needs Optuna: pip install optuna", file=sys.stderr)
        return 2
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    generations = batches(args)
    objective = objective_from_args(args)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # constant_liar
        sampler = optuna.samplers.TPESampler(seed=args.seed, multivariate=True, constant_liar=True)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    study.enqueue_trial(dict(zip(objective.names, objective.x0.tolist())))
    pending: list[optuna.trial.Trial] = []

    def ask() -> np.ndarray:
        pending[:] = [study.ask() for _ in range(args.population)]
        return np.array([[trial.suggest_float(name, low, high)
                          for name, (low, high) in zip(objective.names, objective.bounds)] for trial in pending])

    def tell(X: np.ndarray, fitness: np.ndarray) -> None:
        for trial, value in zip(pending, fitness):
            study.tell(trial, float(value))

    run_ask_tell(objective, ask, tell, generations=generations, desc=f"Optuna n={args.n_agents}",
                 progress=not args.no_progress)
    finish(args, objective.best_weights, objective.best_fitness, method="optuna", episodes=objective.episodes,
           run_config={"sampler": "TPESampler(multivariate, constant_liar)", "optuna_version": optuna.__version__})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
