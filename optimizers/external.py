"""Plug-in API for external (ask/tell) optimizers: the objective as one batch call.

An optimizer that proposes ``P`` candidate rule sets at a time needs three things,
all given here as plain data:

* the search space: :data:`flock_envs.WEIGHT_NAMES` (20 names, gene order),
  :func:`flock_envs.weight_bounds` (``[(0, 1)] * 20``) and the expert starting point
  :data:`flock_envs.BREAM`, bundled by :func:`search_space`;
* the objective: :class:`BatchObjective`, a callable ``(P, 20) -> (P,)`` fitness
  (smaller is better) that flies all ``P x K`` episodes as one batched
  :func:`flock_envs.evaluate` call;
* the episode count it has spent (:attr:`BatchObjective.episodes`), the budget unit
  shared with the GA and the SB3 tuners.

Example (CMA-ES; see ``scripts/tune_cma.py`` for the full script)::

    import cma
    from optimizers.external import BatchObjective

    objective = BatchObjective(n_agents=20, seeds_per_call=2, seed=0)
    es = cma.CMAEvolutionStrategy(objective.x0, 0.2, {"bounds": [objective.lower, objective.upper]})
    while objective.episodes < 400:
        X = es.ask()
        es.tell(X, objective(X).tolist())
    print(objective.best_fitness, objective.best_weights)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from flock_envs import BREAM, WEIGHT_NAMES, SimConfig, evaluate, make_scenario, weight_bounds
from flock_envs.evaluate import Evaluation, resolve_seeds
from flock_envs.metrics import Fitness

from .evaluators import check_int
from .results import training_seeds


@dataclass(frozen=True)
class SearchSpace:
    """The 20 rule weights as data: names, box bounds and the BREAM starting point."""

    names: tuple[str, ...]
    lower: np.ndarray  # (20,)
    upper: np.ndarray  # (20,)
    x0: np.ndarray  # (20,) BREAM

    @property
    def bounds(self) -> list[tuple[float, float]]:
        return list(zip(self.lower.tolist(), self.upper.tolist()))


def search_space() -> SearchSpace:
    """Names, bounds and starting point of the 20 weights (copies; safe to modify)."""
    bounds = np.array(weight_bounds(), dtype=np.float64)
    return SearchSpace(names=tuple(WEIGHT_NAMES), lower=bounds[:, 0].copy(), upper=bounds[:, 1].copy(),
                       x0=np.array(BREAM, dtype=np.float64))


class BatchObjective:
    """The episode fitness of ``P`` rule sets, flown as one batch: ``(P, 20) -> (P,)``.

    Each call flies every candidate on the same ``K`` start layouts (common random
    numbers, so candidates of one batch are compared fairly) and returns the mean
    fitness over those layouts. By default the ``K`` layout seeds are drawn afresh for
    every call from the objective's own generator, so that no candidate is tuned to a
    fixed set of layouts; pass ``seeds`` to use the same layouts for every call instead.
    Drawn seeds are the GA's training seeds, disjoint from
    :data:`optimizers.results.HELD_OUT_SEEDS`.

    Args:
        scenario: scenario name (``flock_envs.SCENARIOS``).
        n_agents: robots per episode.
        seeds_per_call: ``K``, layouts per candidate per call (ignored when ``seeds`` is given).
        seeds: fixed layout seeds for every call (an int ``k`` means ``range(k)``), or ``None``.
        seed: run seed; call ``c`` flies :func:`optimizers.results.training_seeds`
            ``(seed, c, K)``, which never include the held-out seeds.
        fitness: fitness object (default :class:`flock_envs.ProductFitness`).
        clip: clip candidates into the bounds before flying them (for optimizers whose
            samples may step a rounding error outside ``[0, 1]``); otherwise an
            out-of-range candidate raises ``ValueError`` naming it.
        **config: any :class:`flock_envs.SimConfig` field, e.g. ``time_limit=60``.

    Attributes:
        names, lower, upper, bounds, x0: the search space (see :func:`search_space`).
        episodes: episodes flown so far (``P x K`` per call).
        best_fitness, best_weights: the best candidate seen so far (its fitness on the
            layouts it was flown on; re-evaluate on held-out seeds before trusting it).
        trace: ``[(episodes, best_fitness_so_far)]`` after every call (convergence curve).
    """

    def __init__(self, *, scenario: str = "tunnel", n_agents: int = 20, seeds_per_call: int = 1,
                 seeds: int | Iterable[int] | None = None, seed: int = 0,
                 fitness: Fitness | None = None,
                 clip: bool = True, **config: Any):
        check_int("seeds_per_call", seeds_per_call, 1)
        space = search_space()
        self.names, self.lower, self.upper, self.x0 = space.names, space.lower, space.upper, space.x0
        self.bounds = space.bounds
        self.scenario = scenario
        self.n_agents = n_agents
        self.fitness = fitness
        self.config = dict(config)
        self.clip = clip
        self.fixed_seeds = None if seeds is None else resolve_seeds(seeds)
        self.seeds_per_call = len(self.fixed_seeds) if self.fixed_seeds else int(seeds_per_call)
        self.seed = check_int("seed", seed, 0)
        self.calls = 0
        self.episodes = 0
        self.best_fitness = float("inf")
        self.best_weights: np.ndarray | None = None
        self.last: Evaluation | None = None
        self.trace: list[tuple[int, float]] = []
        # Fail now, not at the first call, on a bad scenario / n_agents / config key.
        make_scenario(scenario, n_agents, SimConfig.from_kwargs(**self.config))

    def draw_seeds(self) -> tuple[int, ...]:
        """The layout seeds of the next call: the fixed ones, or call ``c``'s fresh training seeds."""
        if self.fixed_seeds is not None:
            return self.fixed_seeds
        return training_seeds(self.seed, self.calls, self.seeds_per_call)

    def evaluation(self, candidates: Any) -> Evaluation:
        """Fly ``candidates (P, 20)`` on the next layouts; the full :class:`~flock_envs.Evaluation`."""
        X = np.atleast_2d(np.asarray(candidates, dtype=np.float64))
        if self.clip and X.ndim == 2 and X.shape[1] == len(self.names):
            X = np.clip(X, self.lower, self.upper)
        ev = evaluate(X, scenario=self.scenario, n_agents=self.n_agents, seeds=self.draw_seeds(),
                      fitness=self.fitness, **self.config)
        self.calls += 1
        self.episodes += X.shape[0] * len(ev.seeds)
        p = int(np.argmin(ev.fitness))
        if ev.fitness[p] < self.best_fitness:
            self.best_fitness = float(ev.fitness[p])
            self.best_weights = X[p].copy()
        self.trace.append((self.episodes, self.best_fitness))
        self.last = ev
        return ev

    def __call__(self, candidates: Any) -> np.ndarray:
        """Mean fitness ``(P,)`` of ``candidates (P, 20)`` (or one 20-vector -> ``(1,)``)."""
        return self.evaluation(candidates).fitness.copy()
