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

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from flock_envs import BREAM, WEIGHT_NAMES, weight_bounds
from flock_envs.evaluate import resolve_seeds
from flock_envs.metrics import Fitness
from flock_envs.params import check_int

from . import results
from .evaluators import BatchResult, EpisodeSpec, InProcessEvaluator
from .objectives import OBJECTIVES
from .commands.common import add_sim_arguments, sim_config
from .results import training_seeds
from .tuning import check_new_run_dir, check_out_path, generation_record as batch_record, history_line, write_outputs


def generation_record(generation: int, fitness: np.ndarray, metrics: Mapping[str, np.ndarray],
                      weights: np.ndarray, seeds: Sequence[int], *, episodes: int, best_so_far: float,
                      wall_s: float, elapsed_s: float) -> dict[str, Any]:
    """The loop's ``history.jsonl`` line (:func:`optimizers.tuning.history_line`) for a batch scored
    by ``fitness`` alone (a script that flies its own episodes, e.g. ``scripts/tune_gym_loop.py``).

    Args:
        generation: batch index (0-based).
        fitness: ``(P,)`` fitness of the batch's candidates (its objective).
        metrics: ``{name: (P,)}`` their metrics.
        weights: ``(P, 20)`` the candidates.
        seeds: the layout seeds flown.
        episodes, best_so_far, wall_s, elapsed_s: run totals.
    """
    fitness = np.asarray(fitness, dtype=np.float64)
    best = int(np.argmin(fitness))
    return history_line(generation, objective=fitness, fitness=fitness,
                        best_metrics={k: float(np.asarray(v)[best]) for k, v in metrics.items()},
                        weights=weights, seeds=seeds, wall_s=wall_s, elapsed_s=elapsed_s, best=best,
                        extra={"episodes": int(episodes), "best_so_far_objective": float(best_so_far)})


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
    """The run's objective of ``P`` rule sets, flown as one batch: ``(P, 20) -> (P,)``.

    Each call flies every candidate on the same ``K`` start layouts (common random
    numbers, so candidates of one batch are compared fairly) at every size of the
    episode spec, plus the objective's reference rule set on the same layouts, and
    returns the objective (:mod:`optimizers.objectives`; smaller is better). With the
    default ``objective="fitness"`` that is the mean fitness over the layouts. By default
    every call meets ``K`` fresh layouts (call ``c`` flies the GA's training seeds of
    generation ``c``, disjoint from :data:`optimizers.results.HELD_OUT_SEEDS`), so that no
    candidate is tuned to a fixed set of layouts; pass ``seeds`` to use the same layouts
    for every call instead.

    Args:
        scenario: scenario name (``flock_envs.SCENARIOS``).
        n_agents: robots per episode (or ``sizes``: several swarm sizes at once).
        seeds_per_call: ``K``, layouts per candidate per call (ignored when ``seeds`` is given).
        seeds: fixed layout seeds for every call (an int ``k`` means ``range(k)``), or ``None``.
        seed: run seed; call ``c`` flies :func:`optimizers.results.training_seeds`
            ``(seed, c, K)``, which never include the held-out seeds.
        fitness: fitness object (default :class:`flock_envs.ProductFitness`).
        objective: a name (``"fitness"``, ``"log_fitness"``, ``"dominance"``), an objective
            object or a callable (see :mod:`optimizers.objectives`).
        sizes: swarm sizes flown by every candidate (overrides ``n_agents``).
        clip: clip candidates into the bounds before flying them (for optimizers whose
            samples may step a rounding error outside ``[0, 1]``); otherwise an
            out-of-range candidate raises ``ValueError`` naming it.
        history: append one history line per call (the tuning loop's layout).
        **config: any :class:`flock_envs.SimConfig` field, e.g. ``time_limit=60``.

    Attributes:
        names, lower, upper, bounds, x0: the search space (see :func:`search_space`).
        spec: the :class:`~optimizers.evaluators.EpisodeSpec` every call flies.
        episodes: episodes flown so far (``P x K x sizes`` per call, the reference not counted).
        best_fitness, best_weights: the best candidate seen so far by the objective (its
            objective value on the layouts it was flown on; re-evaluate on held-out seeds
            before trusting it).
        trace: ``[(episodes, best_so_far)]`` after every call (convergence curve).
    """

    def __init__(self, *, scenario: str = "tunnel", n_agents: int = 20, seeds_per_call: int = 1,
                 seeds: int | Iterable[int] | None = None, seed: int = 0,
                 fitness: Fitness | None = None, objective: Any = "fitness", sizes: Sequence[int] | None = None,
                 clip: bool = True, history: results.History | None = None, **config: Any):
        check_int("seeds_per_call", seeds_per_call, 1)
        space = search_space()
        self.names, self.lower, self.upper, self.x0 = space.names, space.lower, space.upper, space.x0
        self.bounds = space.bounds
        self.spec = EpisodeSpec(scenario=scenario, sizes=tuple(sizes) if sizes else (n_agents,),
                                config=dict(config), fitness=fitness, objective=objective)
        self.scenario = scenario
        self.n_agents = self.spec.sizes[0]
        self.fitness = fitness
        self.objective = self.spec.objective
        self.config = dict(config)
        self.clip = clip
        self.fixed_seeds = None if seeds is None else resolve_seeds(seeds)
        self.seeds_per_call = len(self.fixed_seeds) if self.fixed_seeds else int(seeds_per_call)
        self.seed = check_int("seed", seed, 0)
        self.calls = 0
        self.episodes = 0
        self.best_fitness = float("inf")
        self.best_weights: np.ndarray | None = None
        self.last: BatchResult | None = None
        self.trace: list[tuple[int, float]] = []
        self.history = history
        self._evaluator = InProcessEvaluator(self.spec)
        self._t0 = self._clock = time.perf_counter()

    def draw_seeds(self) -> tuple[int, ...]:
        """The layout seeds of the next call: the fixed ones, or call ``c``'s fresh training seeds."""
        if self.fixed_seeds is not None:
            return self.fixed_seeds
        return training_seeds(self.seed, self.calls, self.seeds_per_call)

    def evaluation(self, candidates: Any) -> BatchResult:
        """Fly ``candidates (P, 20)`` on the next layouts; the full :class:`~optimizers.evaluators.BatchResult`."""
        X = np.atleast_2d(np.asarray(candidates, dtype=np.float64))
        if self.clip and X.ndim == 2 and X.shape[1] == len(self.names):
            X = np.clip(X, self.lower, self.upper)
        res = self._evaluator(X, self.draw_seeds())
        self.calls += 1
        self.episodes += X.shape[0] * len(res.seeds) * len(self.spec.sizes)
        p = int(np.argmin(res.objective))
        if res.objective[p] < self.best_fitness:
            self.best_fitness = float(res.objective[p])
            self.best_weights = X[p].copy()
        self.trace.append((self.episodes, self.best_fitness))
        self.last = res
        if self.history is not None:
            now = time.perf_counter()
            self.history.append(batch_record(
                self.calls - 1, res, X, wall_s=now - self._clock, elapsed_s=now - self._t0,
                extra={"episodes": self.episodes, "best_so_far_objective": self.best_fitness}))
            self._clock = now
        return res

    def __call__(self, candidates: Any) -> np.ndarray:
        """The objective ``(P,)`` of ``candidates (P, 20)`` (or one 20-vector -> ``(1,)``)."""
        return self.evaluation(candidates).objective.copy()


# --------------------------------------------------------------------------- script helpers
# The scripts in scripts/ (CMA-ES, Optuna, a plain Gymnasium loop) share their flags,
# their progress display and their outputs through these few functions.

def add_script_arguments(parser: argparse.ArgumentParser, *, population: int = 16, objective: bool = True) -> None:
    """Budget, output and episode flags: ``--budget --population --eval-seeds --seed --out
    --no-progress`` plus ``--scenario --n-agents`` and one ``--<field>`` per SimConfig field
    (``--time-limit`` ...)."""
    parser.add_argument("--budget", type=int, default=480,
                        help="episodes to spend (candidates x layouts each); default %(default)s")
    parser.add_argument("--population", type=int, default=population,
                        help="candidates per ask/tell batch; default %(default)s")
    parser.add_argument("--eval-seeds", type=int, default=1,
                        help="start layouts per candidate (common to a batch); default %(default)s")
    parser.add_argument("--seed", type=int, default=0, help="optimizer and layout seed; default %(default)s")
    parser.add_argument("--out", type=Path, default=None,
                        help="write best_rules.json, history.jsonl and report.md (held-out vs BREAM) here")
    if objective:  # scripts that score through BatchObjective (not the plain Gymnasium loop)
        parser.add_argument("--objective", default="fitness", choices=sorted(OBJECTIVES),
                            help="what is minimised (optimizers.objectives); default %(default)s")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_sim_arguments(parser)


def batches(args: argparse.Namespace) -> int:
    """Ask/tell batches the budget pays for: ``budget // (population x eval_seeds)`` (>= 1)."""
    check_int("--population", args.population, 1)
    check_int("--eval-seeds", args.eval_seeds, 1)
    per_batch = args.population * args.eval_seeds
    if check_int("--budget", args.budget, 1) < per_batch:
        raise ValueError(f"--budget {args.budget} is less than one batch "
                         f"(--population {args.population} x --eval-seeds {args.eval_seeds} = {per_batch})")
    return args.budget // per_batch


def history_for(args: argparse.Namespace) -> results.History | None:
    """A fresh ``history.jsonl`` in ``--out``, or None without ``--out``.

    Raises:
        ValueError: ``--out`` already holds a run's files (nothing is replaced or deleted).
    """
    if args.out is None:
        return None
    out = check_out_path(args.out)
    if out.exists():
        check_new_run_dir(out)
    path = out / results.HISTORY_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    return results.History(path)


def objective_from_args(args: argparse.Namespace) -> BatchObjective:
    """The :class:`BatchObjective` the flags describe (history in ``--out`` when given)."""
    return BatchObjective(scenario=args.scenario, n_agents=args.n_agents, seeds_per_call=args.eval_seeds,
                          seed=args.seed, objective=getattr(args, "objective", "fitness"),
                          history=history_for(args), **sim_config(args))


def run_ask_tell(objective: BatchObjective, ask: Callable[[], Any], tell: Callable[[Any, np.ndarray], Any],
                 *, generations: int, desc: str, progress: bool = True,
                 stop: Callable[[], bool] = lambda: False) -> None:
    """The ask/tell loop: ``generations`` times ``X = ask(); tell(X, objective(X))``.

    Args:
        objective: the batch objective (counts episodes, keeps the best).
        ask: returns a ``(P, 20)`` batch of candidates.
        tell: receives the batch and its ``(P,)`` fitness.
        generations: batches to run; ``stop()`` returning True ends the loop early.
        desc, progress: the tqdm bar (generation, best and mean fitness).
    """
    with results.progress_bar(generations, desc=desc, enabled=progress) as bar:
        for g in range(generations):
            if stop():
                break
            X = np.asarray(ask(), dtype=np.float64)
            f = objective(X)
            tell(X, f)
            bar.update(1)
            results.progress_postfix(bar, g, objective.best_fitness, float(np.mean(f)))


def finish(args: argparse.Namespace, best_weights: Any, best_fitness: float, *, method: str,
           episodes: int, run_config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Print the best fitness; with ``--out`` write ``best_rules.json`` and ``report.md``.

    Returns:
        The held-out summary (empty without ``--out``).
    """
    print(f"{method}: best fitness {best_fitness:.6g} after {episodes} episodes (training layouts)")
    if args.out is None:
        return {}
    run_config = {"method": method, "budget": args.budget, "population": args.population,
                  "eval_seeds": args.eval_seeds, "seed": args.seed, "episodes": episodes,
                  **dict(run_config or {})}
    spec = EpisodeSpec(scenario=args.scenario, sizes=(args.n_agents,), config=sim_config(args),
                       objective=getattr(args, "objective", "fitness"))
    held = write_outputs(args.out, best_weights, best_fitness, spec=spec, method=method, run_config=run_config,
                         command=results.command_line(), meta={"seed": args.seed, "episodes": episodes,
                                                               "best_fitness": best_fitness})
    print(f"held-out fitness {held['fitness']:.6g} vs BREAM {held['bream_fitness']:.6g}; "
          f"wrote {Path(args.out) / results.BEST_RULES_FILE}")
    return held
