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
  :class:`GFlockGA` overrides ``cal_pop_fitness`` to re-evaluate every row each
  generation on that generation's seeds (elites cost ``keep_elitism`` extra episodes
  per seed, a few percent). The only reuse is right after :func:`resume_ga` loads a
  checkpoint, whose stored fitness was measured on the current generation's seeds.
* **The result.** Picking the best of 32 individuals on ``K`` = 3 episodes flatters the
  winner (winner's curse). So the champions of every generation (the history's
  ``best_weights``, at most ``generations + 1`` distinct rule sets) are flown once more
  on ``final_seeds`` fresh training seeds (``training_seeds(seed, generations + 1, ...)``,
  still disjoint from the held-out seeds) and the lowest value of the run's objective
  wins (:func:`optimizers.tuning.select_champion`, shared with CMA-ES). With
  ``final_seeds = 0`` the result is the best individual of the final generation.
* **Checkpoints without pickles.** After each generation (generation 0 = the initial
  population) a history line is appended and fsync'ed; it holds the whole population
  and the values PyGAD saw. That line *is* the checkpoint: the GA's state after generation
  ``g`` is a pure function of its seed (PyGAD's operators draw from the generators its
  ``random_seed`` seeds; the initial population and the layouts are pure functions of the
  seed) and of the values told so far. So :func:`resume_ga` rebuilds the GA from the run's
  config, lets PyGAD re-walk the recorded generations with their recorded values (no
  episode is flown again), checking that every re-walked population is exactly the recorded
  one, and flies only the generations still owed. A run killed anywhere resumes to the
  result of an uninterrupted one, no file the resume reads can run code, and a history
  line that is not this run's (seeds, population, best) is refused, naming the line.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pygad

import flock_envs
from flock_envs import BREAM
from flock_envs.params import WEIGHT_HIGH, WEIGHT_LOW, WEIGHTS, SimConfig, check_int, check_number

from .evaluators import BatchResult, EpisodeSpec, InProcessEvaluator, check_backend, make_evaluator
from .objectives import FitnessObjective, make_objective
from .results import (HISTORY_FILE, History, atomic_write_text, command_line, progress_bar, progress_postfix,
                      training_seeds)
from .tuning import (RUN_FILE, check_new_run_dir, config_from_dict, config_to_dict, generation_record, read_run,
                     select_champion, write_outputs)

#: PyGAD operators that make sense for a real-valued 20-gene chromosome.
CROSSOVER_TYPES = ("single_point", "two_points", "uniform", "scattered", "sbx")
MUTATION_TYPES = ("polynomial", "random")
#: Initial populations (see :func:`initial_population`).
INIT_TYPES = ("random", "bream")
SELECTION_TYPES = ("tournament", "sss", "rank", "rws", "sus", "random", "nsga2", "tournament_nsga2")
#: Multi-objective selections (NSGA-II): PyGAD sees one value per size and metric.
PARETO_SELECTIONS = ("nsga2", "tournament_nsga2")

RUN_FORMAT = "optimizers.ga.run/2"  # /2: the history is the checkpoint (no pickles)

# PyGAD logs every exception it re-raises with a traceback; the caller reports errors.
_PYGAD_LOGGER = logging.getLogger("optimizers.ga.pygad")
_PYGAD_LOGGER.addHandler(logging.NullHandler())
_PYGAD_LOGGER.propagate = False


@dataclass(frozen=True)
class GAConfig:
    """Every setting of a G-flocking run (paper's symbols in brackets).

    Attributes:
        n_agents: robots per episode.
        scenario: scenario name (``flock_envs.SCENARIOS``), a ``flock_envs.Scenario`` or a
            builder ``(n_agents, config, rng) -> Scenario`` (it travels to the workers; run
            files record its label, so resume a run with an object after registering it).
        generations: generations to evolve [M]; the initial population is generation 0.
        population: individuals per generation [N_p]; one is BREAM, the rest random.
        parents_mating: parents selected to breed each generation [N_s]; default half
            the population.
        mutation_rate: per-gene mutation probability [r] (PyGAD ``mutation_probability``).
        mutation_type: ``"polynomial"`` (default: PyGAD's bounded polynomial mutation, a
            small step near the parent's value, size set by ``mutation_eta``) or
            ``"random"`` (the gene is redrawn anywhere within its bounds). Near a good rule
            set most big jumps are fatal (an attraction weight of 0.5 instead of 0.005
            collapses the swarm), so local steps search far better.
        mutation_eta: distribution index of the polynomial mutation (larger = smaller steps).
        crossover_type: PyGAD crossover operator (:data:`CROSSOVER_TYPES`).
        selection_type: PyGAD parent selection (:data:`SELECTION_TYPES`); ``"nsga2"`` (or
            ``"tournament_nsga2"``) makes it NSGA-II: PyGAD ranks Pareto fronts of one objective
            per size and metric (the dominance objective's log ratios against BREAM), while
            the history, the progress bar and the final selection use the scalar objective.
        tournament_size: contestants per tournament (PyGAD ``K_tournament``); default 3
            (at most the population).
        keep_elitism: best individuals copied unchanged into the next generation
            (re-evaluated there on the new seeds); default 2 (fewer than the population).
        eval_seeds: episodes per individual and generation [K], common to all individuals.
        final_seeds: episodes on which the generation champions are compared at the end
            (0: take the final generation's best as it is).
        seed: seed of the run: initial population, evaluation seeds, PyGAD's operators.
        workers: processes evaluating a generation (1 = in this process; > 1 uses a
            ``spawn`` pool, see :class:`optimizers.evaluators.PoolEvaluator`); with
            ``backend="ray"`` the number of Ray actors.
        backend: where a generation is flown: ``"local"`` (this machine's processes) or
            ``"ray"`` (:class:`optimizers.evaluators.RayEvaluator`); never changes a result.
        ray_address: the Ray cluster of ``backend="ray"`` (``"auto"``, ``"host:6379"``);
            ``None`` starts Ray on this machine.
        sim: :class:`flock_envs.SimConfig` keyword overrides (e.g. ``time_limit``).
        sizes: swarm sizes flown by every individual (on common layouts); empty means
            ``(n_agents,)``.
        objective: what the GA minimises (a name of :data:`optimizers.objectives.OBJECTIVES`
            or an objective object); PyGAD maximises ``-objective`` (``-log F`` for ``"fitness"``).
        init: the initial population: ``"random"`` (BREAM plus uniform random rule sets,
            the paper's Algorithm 1) or ``"bream"`` (BREAM plus Gaussian perturbations of it,
            sd ``init_sigma``, clipped to the bounds).
        init_sigma: sd of the ``"bream"`` perturbations, in weight units.
    """

    n_agents: int = 20
    scenario: Any = "tunnel"
    generations: int = 40
    population: int = 32
    parents_mating: int | None = None
    mutation_rate: float = 0.1
    mutation_type: str = "polynomial"
    mutation_eta: float = 20.0
    crossover_type: str = "uniform"
    selection_type: str = "tournament"
    tournament_size: int | None = None
    keep_elitism: int | None = None
    eval_seeds: int = 3
    final_seeds: int = 30
    seed: int = 0
    workers: int = 1
    sim: Mapping[str, Any] = field(default_factory=dict)
    sizes: tuple[int, ...] = ()
    objective: Any = "fitness"
    init: str = "random"
    init_sigma: float = 0.05
    backend: str = "local"
    ray_address: str | None = None

    def __post_init__(self) -> None:
        check_int("generations", self.generations, 1)
        check_int("population", self.population, 2)
        # Defaults that fit every population: half of it breeds (16 of 32), 2 elites, tournaments of 3.
        if self.parents_mating is None:
            object.__setattr__(self, "parents_mating", max(2, self.population // 2))
        if self.keep_elitism is None:
            object.__setattr__(self, "keep_elitism", min(2, self.population - 1))
        if self.tournament_size is None:
            object.__setattr__(self, "tournament_size", min(3, self.population))
        check_int("parents_mating", self.parents_mating, 2)
        check_int("tournament_size", self.tournament_size, 1)
        check_int("keep_elitism", self.keep_elitism, 0)
        check_int("eval_seeds", self.eval_seeds, 1)
        check_int("final_seeds", self.final_seeds, 0)
        if check_int("seed", self.seed, 0) >= 2**32:  # PyGAD's random_seed limit
            raise ValueError(f"seed must be < 2**32, got {self.seed}")
        if self.parents_mating > self.population:
            raise ValueError(f"parents_mating = {self.parents_mating} exceeds population = {self.population}; "
                             "lower parents_mating (gflock optimize --parents-mating)")
        if self.keep_elitism >= self.population:
            raise ValueError(f"keep_elitism = {self.keep_elitism} must be < population = {self.population}")
        if self.tournament_size > self.population:
            raise ValueError(f"tournament_size = {self.tournament_size} exceeds population = {self.population}")
        rate = self.mutation_rate
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.0 <= rate <= 1.0:
            raise ValueError(f"mutation_rate must be a probability in [0, 1], got {rate!r}")
        if self.mutation_type not in MUTATION_TYPES:
            raise ValueError(f"unknown mutation_type {self.mutation_type!r}; choose from {list(MUTATION_TYPES)}")
        eta = self.mutation_eta
        if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not 0.0 < eta < 1e6:
            raise ValueError(f"mutation_eta must be a number > 0, got {eta!r}")
        object.__setattr__(self, "mutation_eta", float(eta))
        if self.crossover_type not in CROSSOVER_TYPES:
            raise ValueError(f"unknown crossover_type {self.crossover_type!r}; choose from {list(CROSSOVER_TYPES)}")
        if self.selection_type not in SELECTION_TYPES:
            raise ValueError(f"unknown selection_type {self.selection_type!r}; choose from {list(SELECTION_TYPES)}")
        check_int("workers", self.workers, 1)
        check_backend(self.backend, self.ray_address)
        if self.init not in INIT_TYPES:
            raise ValueError(f"unknown init {self.init!r}; choose from {list(INIT_TYPES)}")
        if not 0.0 < check_number("init_sigma", self.init_sigma, 0.0) <= 1.0:
            raise ValueError(f"init_sigma must be in (0, 1] (weight units), got {self.init_sigma!r}")
        object.__setattr__(self, "init_sigma", float(self.init_sigma))
        object.__setattr__(self, "sizes", tuple(self.sizes))
        object.__setattr__(self, "objective", make_objective(self.objective))
        if self.selection_type in PARETO_SELECTIONS and not hasattr(self.objective, "ratios"):
            raise ValueError(f"selection_type {self.selection_type!r} (NSGA-II) needs a per-metric objective "
                             "such as 'dominance', whose metrics become its objectives")
        if not isinstance(self.sim, Mapping):
            raise TypeError(f"sim must be a mapping of SimConfig keyword arguments, got {self.sim!r}")
        self.episode  # noqa: B018 -- EpisodeSpec validates scenario, n_agents and the SimConfig
        object.__setattr__(self, "mutation_rate", float(rate))
        # As SimConfig stores them (floats), so equal settings give equal configs and JSON.
        sim = SimConfig.from_kwargs(**self.sim)
        object.__setattr__(self, "sim", {k: getattr(sim, k) for k in self.sim})

    @property
    def episode(self) -> EpisodeSpec:
        """The run's episode spec: ``sizes`` if given, else ``(n_agents,)``."""
        return EpisodeSpec(scenario=self.scenario, sizes=self.sizes or (self.n_agents,), config=self.sim,
                           objective=self.objective)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "GAConfig":
        """Build from a mapping; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, values, "GA")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)


@dataclass
class GAResult:
    """Outcome of :func:`run_ga` / :func:`resume_ga`."""

    best_weights: np.ndarray  # (20,), the run's result (see optimizers.tuning.select_champion)
    best_fitness: float  # its objective on the layouts that selected it (seed-mean F for "fitness")
    history: list[dict[str, Any]]  # one record per generation, 0..M
    out_dir: Path
    held_out: dict[str, Any]  # best vs BREAM on the held-out seeds (see results.write_report)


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


def fitness_func(ga: "GFlockGA", solutions: np.ndarray, indices: Any) -> np.ndarray:
    """PyGAD batch fitness: the whole generation in one evaluation (module level: pickled by name)."""
    return _context(ga).evaluate(ga, np.atleast_2d(solutions))


def _on_fitness(ga: "GFlockGA", fitness: np.ndarray) -> None:
    # on_generation is not called for the initial population; record it here.
    if ga.generations_completed == 0:
        _context(ga).record(ga)


def _on_generation(ga: "GFlockGA") -> None:
    _context(ga).record(ga)


def _context(ga: "GFlockGA") -> "_Run":
    ctx = getattr(ga, "_gflock", None)
    if ctx is None:
        raise RuntimeError("this GA has no run attached; run it through optimizers.ga.run_ga / resume_ga")
    return ctx


class GFlockGA(pygad.GA):
    """``pygad.GA`` that re-evaluates every individual each generation (see module doc)."""

    def cal_pop_fitness(self) -> np.ndarray:
        return np.array(self._evaluate_fitness(self.population, list(range(len(self.population)))),
                        dtype=np.float64)


def initial_population(config: GAConfig) -> np.ndarray:
    """BREAM followed by ``population - 1`` rule sets (Algorithm 1's P(0)).

    ``init="random"``: uniform random rule sets; ``init="bream"``: BREAM plus Gaussian
    noise of sd ``init_sigma``, clipped to the bounds (a population around the expert).
    """
    rng = np.random.default_rng(config.seed)
    shape = (config.population - 1, len(WEIGHTS))
    if config.init == "bream":
        rand = np.clip(BREAM + rng.normal(0.0, config.init_sigma, size=shape), WEIGHT_LOW, WEIGHT_HIGH)
    else:
        rand = rng.uniform(WEIGHT_LOW, WEIGHT_HIGH, size=shape)
    return np.vstack([BREAM, rand])


def _gene_bounds(mutation_type: str) -> dict[str, Any]:
    """How PyGAD learns the gene bounds (from ``flock_envs.params.WEIGHTS``).

    PyGAD 3.9 turns random mutation into redrawing within ``gene_space`` when one is
    given, and its polynomial mutation silently changes nothing when a ``gene_space``
    is given (it takes its bounds from ``init_range_low/high`` instead). So the
    polynomial mutation gets the bounds as the init range, the random one as gene space.
    """
    if mutation_type == "random":
        return {"gene_space": [{"low": w.low, "high": w.high} for w in WEIGHTS]}
    if len(set(WEIGHT_LOW)) != 1 or len(set(WEIGHT_HIGH)) != 1:
        raise NotImplementedError("polynomial mutation needs the same bounds for every weight")
    return {"init_range_low": float(WEIGHT_LOW[0]), "init_range_high": float(WEIGHT_HIGH[0])}


def build_ga(config: GAConfig) -> GFlockGA:
    """The PyGAD instance of a fresh run (gene space from ``flock_envs.params.WEIGHTS``)."""
    return GFlockGA(
        num_generations=config.generations,
        num_parents_mating=config.parents_mating,
        fitness_func=fitness_func,
        fitness_batch_size=config.population,
        initial_population=initial_population(config),
        gene_type=float,
        **_gene_bounds(config.mutation_type),
        parent_selection_type=config.selection_type,
        K_tournament=config.tournament_size,
        keep_elitism=config.keep_elitism,
        crossover_type=config.crossover_type,
        mutation_type=config.mutation_type,
        mutation_probability=config.mutation_rate,
        polynomial_mutation_eta=config.mutation_eta,
        on_fitness=_on_fitness,
        on_generation=_on_generation,
        save_solutions=False,
        save_best_solutions=False,
        random_seed=config.seed,
        logger=_PYGAD_LOGGER,
    )


# --------------------------------------------------------------------------- the run

class _Run:
    """What a running GA needs besides PyGAD's state: the evaluator, the files, the replay."""

    def __init__(self, config: GAConfig, out_dir: Path, evaluator: InProcessEvaluator, bar: Any,
                 replay: list[dict[str, Any]]):
        self.config = config
        self.out_dir = out_dir
        self.evaluator = evaluator
        self.bar = bar
        self.history = History(out_dir / HISTORY_FILE)
        self.replay = replay  # the recorded generations 0..len-1 of a resumed run
        self.last: tuple[int, BatchResult] | None = None
        self.clock = time.perf_counter()
        self.started = self.clock - (replay[-1]["elapsed_s"] if replay else 0.0)

    def evaluate(self, ga: GFlockGA, solutions: np.ndarray) -> np.ndarray:
        g = int(ga.generations_completed)
        if g < len(self.replay):  # resumed: PyGAD re-walks this generation; tell it what it scored
            record = self.replay[g]
            if not np.array_equal(solutions, np.asarray(record["population"], dtype=np.float64)):
                raise ValueError(f"{self.history.path}: generation {g} does not match this run's GA "
                                 "(another run, seed or PyGAD version); cannot resume it")
            return np.asarray(record["pygad_fitness"], dtype=np.float64)
        seeds = training_seeds(self.config.seed, g, self.config.eval_seeds)
        result = self.evaluator(solutions, seeds)
        self.last = (g, result)
        if self.config.selection_type in PARETO_SELECTIONS:
            # one value per (size, metric) to maximise: minus the log ratio against the reference
            ratios = self.config.objective.ratios(result.size_scores())  # (sizes, metrics, P)
            return -ratios.reshape(-1, ratios.shape[-1]).T
        return to_pygad_value(self.config.objective, result.objective)

    def record(self, ga: GFlockGA) -> None:
        """History line (the checkpoint: population and PyGAD's values), then progress."""
        g = int(ga.generations_completed)
        if g < len(self.replay):  # resumed: this generation is already on disk
            return
        if self.last is None or self.last[0] != g or len(self.last[1].objective) != len(ga.population):
            raise RuntimeError(f"generation {g} was not evaluated as one batch")
        result = self.last[1]
        if self.config.selection_type in PARETO_SELECTIONS:  # a front has no single best: the scalar objective's
            best = int(np.argmin(result.objective))
        else:
            best = int(np.argmax(ga.last_generation_fitness))  # PyGAD's best_solution() choice
        now = time.perf_counter()
        record = generation_record(g, result, ga.population, wall_s=now - self.clock,
                                   elapsed_s=now - self.started, best=best,
                                   extra={"population": ga.population, "objective": result.objective,
                                          "pygad_fitness": ga.last_generation_fitness})
        self.clock = now
        self.history.append(record)
        if g > 0:
            self.bar.update(1)
        progress_postfix(self.bar, g, record["best_objective"], record["mean_objective"])


def _drive(config: GAConfig, out: Path, *, replay: list[dict[str, Any]], run_info: dict[str, Any],
           progress: bool) -> GAResult:
    ga = build_ga(config)  # from the seed: a resume re-walks the recorded generations without flying them
    spec = config.episode
    with make_evaluator(spec, config.workers, config.backend, config.ray_address) as evaluator, \
            progress_bar(config.generations, initial=max(len(replay) - 1, 0),
                         desc=f"GA {spec.label}", enabled=progress) as bar:
        ga._gflock = _Run(config, out, evaluator, bar, replay)
        try:
            ga.run()
        finally:
            ga._gflock = None
        history = History(out / HISTORY_FILE).read()
        if len(history) != config.generations + 1 or history[-1].get("generation") != config.generations:
            raise RuntimeError(f"{out / HISTORY_FILE}: expected generations 0..{config.generations}, "
                               f"found {[r.get('generation') for r in history]}")
        best, best_objective, selection = select_champion(evaluator, history, run_seed=config.seed,
                                                          final_seeds=config.final_seeds)
    held_out = write_outputs(out, best, best_objective, spec=spec, method="ga", run_config=config.to_dict(),
                             command=run_info["command"],
                             meta={**({"resumed_with": run_info["resumed_with"]} if run_info.get("resumed_with") else {}),
                                   "seed": config.seed, "pygad_version": pygad.__version__,
                                   "generations_completed": history[-1]["generation"],
                                   "best_fitness": selection.get("fitness", history[-1]["best_fitness"]),
                                   "selection": selection})
    return GAResult(best_weights=best, best_fitness=best_objective, history=history,
                    out_dir=out, held_out=held_out)


def check_history(history: list[dict[str, Any]], config: GAConfig, path: Path) -> None:
    """Every line is generation g of this run: its seeds, a population of the right shape, its best in it.

    Raises:
        ValueError: naming the file and the first bad line.
    """
    for g, record in enumerate(history):
        where = f"{path}: line {g + 1}"
        if record.get("generation") != g:
            raise ValueError(f"{where} is not generation {g} (it says {record.get('generation')!r})")
        pop = np.asarray(record.get("population", []), dtype=np.float64)
        if pop.shape != (config.population, len(WEIGHTS)) or "pygad_fitness" not in record:
            raise ValueError(f"{where}: no population of shape ({config.population}, {len(WEIGHTS)}) and its "
                             "PyGAD values (a history of another run, or of an older version)")
        if list(record.get("eval_seeds", [])) != list(training_seeds(config.seed, g, config.eval_seeds)):
            raise ValueError(f"{where}: its eval_seeds are not this run's training layouts of generation {g}")
        best = np.asarray(record.get("best_weights", []), dtype=np.float64)
        if best.shape != (len(WEIGHTS),) or not (pop == best).all(axis=1).any():
            raise ValueError(f"{where}: best_weights is not a member of the generation's population")


def run_ga(config: GAConfig, out_dir: str | os.PathLike, *, progress: bool = True,
           command: str | None = None) -> GAResult:
    """Run G-flocking from scratch, writing everything into ``out_dir``.

    Args:
        config: the run's settings.
        out_dir: output directory (created; must not hold a run already).
        progress: show the tqdm progress bar.
        command: command line recorded in the outputs (default: this process's argv).

    Returns:
        The run's best rules (``select_champion``), their fitness and the history.

    Raises:
        ValueError: ``out_dir`` already holds a run (resume it or pick another one).
    """
    if not isinstance(config, GAConfig):
        raise TypeError(f"config must be a GAConfig, got {type(config).__name__}")
    out = Path(out_dir)
    check_new_run_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    run_info = {"format": RUN_FORMAT, "command": command or command_line(), "config": config.to_dict(),
                "flock_envs_version": flock_envs.__version__, "pygad_version": pygad.__version__}
    atomic_write_text(out / RUN_FILE, json.dumps(run_info, indent=2) + "\n")
    return _drive(config, out, replay=[], run_info=run_info, progress=progress)


def resume_ga(out_dir: str | os.PathLike, *, progress: bool = True, command: str | None = None) -> GAResult:
    """Continue a killed run: re-walk its recorded generations, fly only the ones still owed.

    A run killed before its first history line starts over (same seed, same result, and
    it says so); a finished run is only re-finalised (report and best rules rewritten).

    Raises:
        FileNotFoundError: ``out_dir`` holds no run.
        ValueError: a damaged run description or history (the message names the file and line).
    """
    out, run_info, config = read_run(out_dir, run_format=RUN_FORMAT, config_cls=GAConfig, what="G-flocking GA")
    run_info["resumed_with"] = command or command_line()
    log = History(out / HISTORY_FILE)
    history = log.read()
    check_history(history, config, log.path)
    if len(history) > config.generations + 1:
        raise ValueError(f"{log.path}: holds {len(history)} generations, the run has {config.generations + 1}")
    if not history:
        print(f"{log.path}: no generation recorded yet; the run starts from generation 0", file=sys.stderr)
    log.truncate(len(history) - 1)  # drop a torn last line for good
    return _drive(config, out, replay=history, run_info=run_info, progress=progress)


__all__ = ["CROSSOVER_TYPES", "INIT_TYPES", "SELECTION_TYPES", "GAConfig", "GAResult", "GFlockGA", "build_ga",
           "check_history", "fitness_func", "initial_population", "resume_ga", "run_ga", "to_pygad_fitness",
           "to_pygad_value"]
