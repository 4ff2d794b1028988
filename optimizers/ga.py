"""G-flocking: the genetic algorithm that tunes the 20 rule weights (paper, Algorithm 1).

Built on PyGAD: its parent selection, crossover, mutation, elitism and ``save``/``load``
do the work; this module supplies the population, the fitness, the bookkeeping
(history, checkpoints, progress) and resume.

Choices worth knowing:

* **Objective.** The GA minimises the run's objective (:mod:`optimizers.objectives`; the
  paper's mean episode fitness ``F`` by default, or ``log_fitness`` / ``dominance`` / a
  user's own) over ``eval_seeds`` layouts at every size of the run. PyGAD maximises, so it
  sees ``-log(F)`` for the fitness (monotone, and it turns a fitness spanning six decades
  into a well-scaled number) and ``-objective`` otherwise; with ``selection_type="nsga2"``
  it sees one value per size and metric (NSGA-II). The history, the progress bar and the
  results report the objective and ``F``.
* **Common random numbers.** All individuals of generation ``g`` fly the same start
  layouts, the seeds :func:`optimizers.results.training_seeds` ``(seed, g, K)``: fresh
  every generation, but a pure function of ``(seed, g)``, so a resumed run meets the
  same seeds. They are drawn from ``[10000, 2**31)``, disjoint from the held-out seeds
  1000..1029 of the report.
* **No stale fitness.** PyGAD 3.9's ``cal_pop_fitness`` reuses the previous
  generation's fitness for rows equal to a kept elite (``keep_elitism``), to a selected
  parent (``keep_parents != 0``, which also catches offspring that crossover and
  mutation left unchanged) or to a saved solution (``save_solutions`` /
  ``save_best_solutions``). Those scores were measured on the previous generation's
  seeds, so a lucky score would ride along with an elite for ever.
  :class:`GFlockGA` overrides the public ``cal_pop_fitness`` to hand every row to the
  tuning loop each generation, flown on that generation's seeds (elites cost
  ``keep_elitism`` extra episodes per seed, a few percent). Only PyGAD's public API
  is used (the constructor, ``run()``, ``cal_pop_fitness``, ``fitness_func``); a test checks
  that every row reaches the loop each generation.
* **The result.** Picking the best of 32 individuals on ``K`` = 3 episodes flatters the
  winner (winner's curse). So the champions of every generation (the history's
  ``best_weights``, at most ``generations + 1`` distinct rule sets) are flown once more
  on ``final_seeds`` fresh training seeds (``training_seeds(seed, generations + 1, ...)``,
  still disjoint from the held-out seeds) and the lowest value of the run's objective
  wins (:func:`optimizers.tuning.select_champion`, shared with CMA-ES). With
  ``final_seeds = 0`` the result is the best individual of the final generation.
* **One loop.** PyGAD's own ``run()`` drives the GA, in a worker thread
  (:class:`optimizers.driven.DrivenStrategy`): each ``cal_pop_fitness`` hands the population
  to :func:`optimizers.tuning.tune`, which flies it, writes the history line and tells the
  values back. PyGAD's state after generation ``g`` is a pure function of its seed and of
  the values told, so the loop's resume by replay (no pickles, nothing flown again) ends
  a killed run with the result of an uninterrupted one.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import pygad

from flock_envs import BREAM
from flock_envs.params import WEIGHT_HIGH, WEIGHT_LOW, check_int, check_number

from .driven import DrivenStrategy
from .objectives import FitnessObjective, make_objective
from .tuning import RunConfig, TuneResult, TuningConfig, register_tuner, resume_tuning, run_tuning

#: PyGAD operators that make sense for a real-valued chromosome.
CROSSOVER_TYPES = ("single_point", "two_points", "uniform", "scattered", "sbx")
MUTATION_TYPES = ("polynomial", "random")
#: Initial populations (see :func:`initial_population`).
INIT_TYPES = ("random", "bream")
SELECTION_TYPES = ("tournament", "sss", "rank", "rws", "sus", "random", "nsga2", "tournament_nsga2")
#: Multi-objective selections (NSGA-II): PyGAD sees one value per size and metric.
PARETO_SELECTIONS = ("nsga2", "tournament_nsga2")
#: The GA's own options (its factory's keyword arguments beyond the shared run settings).
GA_OPTIONS = ("parents_mating", "mutation_rate", "mutation_type", "mutation_eta", "crossover_type",
              "selection_type", "tournament_size", "keep_elitism", "init", "init_sigma")
#: --method nsga2: the GA with NSGA-II selection on the six metrics vs BREAM, around BREAM.
NSGA2_DEFAULTS = {"selection_type": "nsga2", "init": "bream"}

# PyGAD logs every exception it re-raises with a traceback; the caller reports errors.
_PYGAD_LOGGER = logging.getLogger("optimizers.ga.pygad")
_PYGAD_LOGGER.addHandler(logging.NullHandler())
_PYGAD_LOGGER.propagate = False


def check_ga_options(population: int, *, parents_mating: int | None = None, mutation_rate: float = 0.1,
                     mutation_type: str = "polynomial", mutation_eta: float = 20.0, crossover_type: str = "uniform",
                     selection_type: str = "tournament", tournament_size: int | None = None,
                     keep_elitism: int | None = None, init: str = "random", init_sigma: float = 0.05,
                     objective: Any = None) -> dict[str, Any]:
    """The GA's options, checked, with the population-dependent defaults filled in.

    Defaults that fit every population: half of it breeds (16 of 32), 2 elites, tournaments of 3.
    """
    check_int("population", population, 2)
    parents_mating = max(2, population // 2) if parents_mating is None else parents_mating
    keep_elitism = min(2, population - 1) if keep_elitism is None else keep_elitism
    tournament_size = min(3, population) if tournament_size is None else tournament_size
    check_int("parents_mating", parents_mating, 2)
    check_int("tournament_size", tournament_size, 1)
    check_int("keep_elitism", keep_elitism, 0)
    if parents_mating > population:
        raise ValueError(f"parents_mating = {parents_mating} exceeds population = {population}; "
                         "lower parents_mating (gflock optimize --parents-mating)")
    if keep_elitism >= population:
        raise ValueError(f"keep_elitism = {keep_elitism} must be < population = {population}")
    if tournament_size > population:
        raise ValueError(f"tournament_size = {tournament_size} exceeds population = {population}")
    if isinstance(mutation_rate, bool) or not isinstance(mutation_rate, (int, float)) or not 0.0 <= mutation_rate <= 1.0:
        raise ValueError(f"mutation_rate must be a probability in [0, 1], got {mutation_rate!r}")
    if mutation_type not in MUTATION_TYPES:
        raise ValueError(f"unknown mutation_type {mutation_type!r}; choose from {list(MUTATION_TYPES)}")
    if isinstance(mutation_eta, bool) or not isinstance(mutation_eta, (int, float)) or not 0.0 < mutation_eta < 1e6:
        raise ValueError(f"mutation_eta must be a number > 0, got {mutation_eta!r}")
    if crossover_type not in CROSSOVER_TYPES:
        raise ValueError(f"unknown crossover_type {crossover_type!r}; choose from {list(CROSSOVER_TYPES)}")
    if selection_type not in SELECTION_TYPES:
        raise ValueError(f"unknown selection_type {selection_type!r}; choose from {list(SELECTION_TYPES)}")
    if init not in INIT_TYPES:
        raise ValueError(f"unknown init {init!r}; choose from {list(INIT_TYPES)}")
    if not 0.0 < check_number("init_sigma", init_sigma, 0.0) <= 1.0:
        raise ValueError(f"init_sigma must be in (0, 1] (weight units), got {init_sigma!r}")
    if objective is not None and selection_type in PARETO_SELECTIONS and not hasattr(objective, "ratios"):
        raise ValueError(f"selection_type {selection_type!r} (NSGA-II) needs a per-metric objective "
                         "such as 'dominance', whose metrics become its objectives")
    return dict(parents_mating=int(parents_mating), mutation_rate=float(mutation_rate), mutation_type=mutation_type,
                mutation_eta=float(mutation_eta), crossover_type=crossover_type, selection_type=selection_type,
                tournament_size=int(tournament_size), keep_elitism=int(keep_elitism), init=init,
                init_sigma=float(init_sigma))


@dataclass(frozen=True)
class GAConfig(TuningConfig):
    """Every setting of a G-flocking GA run (paper's symbols in brackets).

    The shared settings (scenario, sizes, generations [M], population [N_p], eval_seeds [K],
    final_seeds, seed, workers, backend, ray_address, objective, sim) are those of
    :class:`optimizers.tuning.TuningConfig`; the GA adds:

    Attributes:
        n_agents: robots per episode when ``sizes`` is empty.
        parents_mating: parents selected to breed each generation [N_s]; default half
            the population.
        mutation_rate: per-gene mutation probability [r] (PyGAD ``mutation_probability``).
        mutation_type: ``"polynomial"`` (default: PyGAD's bounded polynomial mutation, a
            small step near the parent's value, size set by ``mutation_eta``) or
            ``"random"`` (the gene is redrawn anywhere within its bounds). Near a good rule
            set most big jumps are fatal, so local steps search far better.
        mutation_eta: distribution index of the polynomial mutation (larger = smaller steps).
        crossover_type: PyGAD crossover operator (:data:`CROSSOVER_TYPES`).
        selection_type: PyGAD parent selection (:data:`SELECTION_TYPES`); ``"nsga2"`` (or
            ``"tournament_nsga2"``) makes it NSGA-II: PyGAD ranks Pareto fronts of one objective
            per size and metric (the dominance objective's log ratios against BREAM), while
            the history, the progress bar and the final selection use the scalar objective.
        tournament_size: contestants per tournament (PyGAD ``K_tournament``); default 3.
        keep_elitism: best individuals copied unchanged into the next generation
            (re-evaluated there on the new seeds); default 2.
        init: the initial population: ``"random"`` (BREAM plus uniform random rule sets,
            the paper's Algorithm 1) or ``"bream"`` (BREAM plus Gaussian perturbations of it,
            sd ``init_sigma``, clipped to the bounds).
        init_sigma: sd of the ``"bream"`` perturbations, in weight units.
    """

    sizes: Any = ()
    n_agents: int = 20
    parents_mating: int | None = None
    mutation_rate: float = 0.1
    mutation_type: str = "polynomial"
    mutation_eta: float = 20.0
    crossover_type: str = "uniform"
    selection_type: str = "tournament"
    tournament_size: int | None = None
    keep_elitism: int | None = None
    init: str = "random"
    init_sigma: float = 0.05

    def __post_init__(self) -> None:
        sizes = (self.sizes,) if isinstance(self.sizes, (int, np.integer)) else tuple(self.sizes)
        object.__setattr__(self, "sizes", sizes or (check_int("n_agents", self.n_agents, 1),))
        super().__post_init__()
        options = check_ga_options(self.population, objective=self.objective,
                                   **{k: getattr(self, k) for k in GA_OPTIONS})
        for k, v in options.items():
            object.__setattr__(self, k, v)

    @property
    def method(self) -> str:
        return "nsga2" if self.selection_type in PARETO_SELECTIONS else "ga"

    def run_config(self) -> RunConfig:
        """This run as the tuning loop's :class:`~optimizers.tuning.RunConfig`."""
        return RunConfig(method=self.method, options={k: getattr(self, k) for k in GA_OPTIONS}, **self.shared())




#: Outcome of :func:`run_ga` / :func:`resume_ga` (the loop's result).
GAResult = TuneResult


# --------------------------------------------------------------------------- PyGAD glue

def to_pygad_value(objective: Any, values: np.ndarray) -> np.ndarray:
    """Objective values (minimised) -> what PyGAD maximises: ``-log F`` for the fitness, else ``-value``."""
    if isinstance(objective, FitnessObjective):
        return to_pygad_fitness(values)
    return -np.asarray(values, dtype=np.float64)


def to_pygad_fitness(fitness: np.ndarray) -> np.ndarray:
    """Episode fitness F (> 0, minimised) -> the value PyGAD maximises, ``-log F``."""
    f = np.asarray(fitness, dtype=np.float64)
    if not np.all(np.isfinite(f)) or np.any(f < 0):
        bad = int(np.argmax(~np.isfinite(f) | (f < 0)))
        raise ValueError(f"episode fitness of individual {bad} is {f[bad]!r}; expected a finite value >= 0")
    return -np.log(np.maximum(f, np.finfo(np.float64).tiny))


class GFlockGA(pygad.GA):
    """``pygad.GA`` that hands every individual to its fitness function each generation (see module doc)."""

    def cal_pop_fitness(self) -> np.ndarray:
        return np.asarray(self.fitness_func(self, self.population, list(range(len(self.population)))),
                          dtype=np.float64)


def initial_population(config: Any = None, *, population: int | None = None, rng: Any = None, x0: Any = None,
                       init: str | None = None, init_sigma: float | None = None, bounds: Any = None) -> np.ndarray:
    """The start point followed by ``population - 1`` candidates (Algorithm 1's P(0)).

    ``init="random"``: uniform in the bounds; ``init="bream"``: the start point (BREAM) plus
    Gaussian noise of sd ``init_sigma``, clipped to the bounds. Pass a :class:`GAConfig`, or
    the pieces (the tuning loop's factory does).
    """
    if config is not None:
        population, init, init_sigma = config.population, config.init, config.init_sigma
        rng = np.random.default_rng(config.seed)
    x0 = np.array(BREAM if x0 is None else x0, dtype=np.float64)
    low, high = (WEIGHT_LOW, WEIGHT_HIGH) if bounds is None else (np.asarray(bounds)[:, 0], np.asarray(bounds)[:, 1])
    shape = (population - 1, len(x0))
    if init == "bream":
        rand = np.clip(x0 + rng.normal(0.0, init_sigma, size=shape), low, high)
    else:
        rand = rng.uniform(low, high, size=shape)
    return np.vstack([x0, rand])


def _gene_bounds(mutation_type: str, bounds: np.ndarray) -> dict[str, Any]:
    """How PyGAD learns the gene bounds.

    PyGAD 3.9 turns random mutation into redrawing within ``gene_space`` when one is
    given, and its polynomial mutation silently changes nothing when a ``gene_space``
    is given (it takes its bounds from ``init_range_low/high`` instead). So the
    polynomial mutation gets the bounds as the init range, the random one as gene space.
    """
    if mutation_type == "random":
        return {"gene_space": [{"low": float(lo), "high": float(hi)} for lo, hi in bounds]}
    if len(set(bounds[:, 0])) != 1 or len(set(bounds[:, 1])) != 1:
        raise NotImplementedError("polynomial mutation needs the same bounds for every gene")
    return {"init_range_low": float(bounds[0, 0]), "init_range_high": float(bounds[0, 1])}


class GAStrategy(DrivenStrategy):
    """PyGAD's GA as an ask/tell strategy (its ``run()`` in a worker thread).

    Told scores are the objective ``(P,)`` (PyGAD maximises ``-log F`` for the fitness
    objective, ``-value`` otherwise) or, for NSGA-II, the ``(P, M)`` log ratios (PyGAD
    maximises their negatives).
    """

    extra_rounds = 1  # generation 0 is the initial population

    def __init__(self, dim: int, bounds: np.ndarray, rng: np.random.Generator, *, population: int,
                 generations: int, seed: int, x0: Any = None, objective: Any = None, **options: Any):
        super().__init__("ga")
        self.options = check_ga_options(population, objective=objective, **options)
        self.objective = make_objective(objective)
        self.scores = "ratios" if self.options["selection_type"] in PARETO_SELECTIONS else "objective"
        if seed >= 2**32:
            raise ValueError(f"seed must be < 2**32 (PyGAD's random_seed), got {seed}")
        o = self.options
        start = initial_population(population=population, rng=rng, x0=x0, init=o["init"],
                                   init_sigma=o["init_sigma"], bounds=bounds)
        self.ga = GFlockGA(
            num_generations=generations, num_parents_mating=o["parents_mating"], fitness_func=self._fitness,
            fitness_batch_size=population, initial_population=start, gene_type=float,
            **_gene_bounds(o["mutation_type"], np.asarray(bounds, dtype=np.float64)),
            parent_selection_type=o["selection_type"], K_tournament=o["tournament_size"],
            keep_elitism=o["keep_elitism"], crossover_type=o["crossover_type"], mutation_type=o["mutation_type"],
            mutation_probability=o["mutation_rate"], polynomial_mutation_eta=o["mutation_eta"],
            save_solutions=False, save_best_solutions=False, random_seed=seed, logger=_PYGAD_LOGGER)

    def _fitness(self, ga: Any, solutions: np.ndarray, indices: Any) -> np.ndarray:
        scores = self.request(np.atleast_2d(solutions))
        if self.scores == "ratios":
            return -scores
        return to_pygad_value(self.objective, scores)

    def drive(self) -> None:
        self.ga.run()

    def tell(self, candidates: Any, scores: Any) -> None:
        self._told = np.array(scores, dtype=np.float64)
        super().tell(candidates, scores)

    def record(self) -> dict[str, Any]:
        """The values PyGAD saw (computed here, in the loop's thread, from the told scores)."""
        told = self._told
        return {"pygad_fitness": -told if self.scores == "ratios" else to_pygad_value(self.objective, told)}


def ga_factory(dim: int, bounds: np.ndarray, rng: np.random.Generator, *, population: int, generations: int,
               seed: int, x0: Any = None, objective: Any = None, **options: Any) -> GAStrategy:
    """The ``ga`` tuner (PyGAD; options: :data:`GA_OPTIONS`)."""
    return GAStrategy(dim, bounds, rng, population=population, generations=generations, seed=seed, x0=x0,
                      objective=objective, **options)


def nsga2_factory(dim: int, bounds: np.ndarray, rng: np.random.Generator, *, population: int, generations: int,
                  seed: int, x0: Any = None, objective: Any = None, **options: Any) -> GAStrategy:
    """The ``nsga2`` tuner: the GA with NSGA-II selection, around BREAM by default."""
    if options.get("selection_type", "nsga2") not in PARETO_SELECTIONS:
        raise ValueError("--method nsga2 is the GA with --selection-type nsga2; drop --selection-type")
    return GAStrategy(dim, bounds, rng, population=population, generations=generations, seed=seed, x0=x0,
                      objective=objective, **{**NSGA2_DEFAULTS, **options})


def build_ga(config: GAConfig) -> GFlockGA:
    """The PyGAD instance of a fresh run of ``config`` (its initial population, its operators)."""
    from .tuning import make_strategy

    return make_strategy(config.run_config()).ga


def run_ga(config: GAConfig, out_dir: str | os.PathLike, *, progress: bool = True,
           command: str | None = None) -> GAResult:
    """Run G-flocking from scratch through :func:`optimizers.tuning.tune`, writing into ``out_dir``."""
    if not isinstance(config, GAConfig):
        raise TypeError(f"config must be a GAConfig, got {type(config).__name__}")
    return run_tuning(config.run_config(), out_dir, progress=progress, command=command)


def resume_ga(out_dir: str | os.PathLike, *, progress: bool = True, command: str | None = None,
              **machine: Any) -> GAResult:
    """Continue a killed run (any method: the loop's resume); ``machine``: workers, backend, ray_address."""
    return resume_tuning(out_dir, progress=progress, command=command, **machine)


register_tuner("ga", ga_factory, description="PyGAD genetic algorithm, the paper's",
               defaults={"generations": 40, "population": 32, "eval_seeds": 3, "objective": "fitness"})
register_tuner("nsga2", nsga2_factory,
               description="PyGAD NSGA-II on the six metrics vs BREAM, from a population around BREAM",
               defaults={"generations": 40, "population": 32, "eval_seeds": 3, "objective": "dominance"})

__all__ = ["CROSSOVER_TYPES", "GA_OPTIONS", "INIT_TYPES", "MUTATION_TYPES", "SELECTION_TYPES", "GAConfig",
           "GAResult", "GAStrategy", "GFlockGA", "build_ga", "ga_factory", "initial_population", "nsga2_factory",
           "resume_ga", "run_ga", "to_pygad_fitness", "to_pygad_value"]
