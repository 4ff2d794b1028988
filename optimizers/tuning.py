"""One tuning loop for every method: registry, run config, history, resume, selection, outputs.

A *tuner* is an ask/tell strategy made by a factory registered with :func:`register_tuner`::

    factory(dim, bounds, rng, **options) -> strategy
    strategy.ask() -> (P, dim) candidates inside ``bounds``
    strategy.tell(candidates, scores)  # scores: (P,) objective values, smaller is better

:func:`tune` runs any registered method through the same loop. Round ``g`` asks the
strategy for its candidates, flies them (plus the objective's reference rule set) on the
fresh training layouts ``training_seeds(seed, g, eval_seeds)`` at every size of the run,
tells the strategy their scores and appends one line to ``history.jsonl`` (fsync'ed). After
the last round the distinct round champions are flown once more on ``final_seeds`` fresh
layouts (:func:`select_champion`) and the answer is written: ``best_rules.json`` and
``report.md`` (the answer vs BREAM on the 30 held-out layouts, paired, per size). The run
description ``run.json`` is written before the first round; ``tune(..., resume=True)``
continues a killed run.

**Resume by replay, no pickles.** A strategy's state after round ``g`` must be a pure
function of its factory's arguments (the seed) and of the scores told so far. The resume
builds the strategy afresh and replays the recorded rounds: each ``ask`` must return the
recorded population exactly (else the history is refused, naming the line) and is told
the recorded scores; no episode is flown again. So a run killed anywhere (SIGKILL
included) ends with the result of an uninterrupted one, bit for bit, and no file a resume
reads can run code.

Optional strategy attributes the loop honours:

* ``scores = "ratios"``: tell ``(P, M)`` per-(size, metric) log ratios of a per-metric
  objective (NSGA-II) instead of the ``(P,)`` objective;
* ``extra_rounds`` (int): rounds on top of ``generations`` (the GA counts its initial
  population as generation 0, so it flies ``generations + 1`` rounds);
* ``record() -> dict``: extra fields for the round's history line (e.g. CMA-ES's sigma);
* ``close()``: called once the loop is done (threads, torch settings).

A factory receives, besides ``dim``, ``bounds`` and ``rng`` (``numpy.random.default_rng(seed)``),
its method options, plus any of ``population``, ``generations``, ``seed``, ``x0`` (the start
point, BREAM) and ``objective`` that its signature names.

Machine-specific settings (``workers``, ``backend``, ``ray_address``) are recorded in
``run.json`` for information only: a resume takes them from its own arguments, never from
the file (a file must not make this machine connect to a host or spawn processes).
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import inspect
import json
import math
import os
import stat
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

import flock_envs
from flock_envs import BREAM
from flock_envs.dynamics import memory_estimate
from flock_envs.models import get_rule_model
from flock_envs.platforms import platform_fields
from flock_envs.params import SimConfig, check_int, format_bytes, memory_limit
from flock_envs.scenarios import scenario_label

from . import results
from .evaluators import BatchResult, EpisodeSpec, check_backend, make_evaluator
from .objectives import describe, make_objective, objective_from_description
from .results import HISTORY_FILE, History, atomic_write_text, command_line, progress_bar, training_seeds

#: The files of a run: a new run refuses a folder that holds any of them.
RUN_FILE = "run.json"
LOCK_FILE = ".gflock.lock"
RUN_FILES = (RUN_FILE, results.HISTORY_FILE, results.REPORT_FILE, results.BEST_RULES_FILE)
RUN_FORMAT = "optimizers.tuning.run/1"
#: Largest run description / history a resume reads (a history line holds a population).
MAX_RUN_FILE_BYTES = 2**20
MAX_HISTORY_BYTES = 2**30
#: Local worker processes allowed per core (more only oversubscribes the machine).
WORKERS_PER_CORE = 4
#: Machine-specific settings: taken from the command line on resume, never from run.json.
MACHINE_FIELDS = ("workers", "backend", "ray_address")


# --------------------------------------------------------------------------- registry

@dataclass(frozen=True)
class Tuner:
    """A registered method: its factory, one-line description and its defaults of the run settings."""

    name: str
    factory: Callable[..., Any]
    description: str = ""
    defaults: Mapping[str, Any] = field(default_factory=dict)


#: name -> :class:`Tuner`, in registration order (``gflock optimize --method`` lists them).
TUNERS: dict[str, Tuner] = {}


def register_tuner(name: str, factory: Callable[..., Any], *, description: str = "",
                   defaults: Mapping[str, Any] | None = None, replace: bool = False) -> None:
    """Register an ask/tell method under ``name`` for :func:`tune` and ``gflock optimize --method``.

    Args:
        name: the method's name (letters, digits, ``_``, ``-``).
        factory: ``factory(dim, bounds, rng, **options) -> strategy`` (see the module doc).
        description: one line for ``gflock optimize --help``.
        defaults: the method's defaults of the shared run settings (``population``,
            ``generations``, ``eval_seeds``, ``objective``, ...).
        replace: allow re-registering an existing name.
    """
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "_-" for c in name):
        raise ValueError(f"a tuner name must be letters, digits, '_' or '-', got {name!r}")
    if not callable(factory):
        raise TypeError(f"the factory of tuner {name!r} must be callable, got {factory!r}")
    if name in TUNERS and not replace and TUNERS[name].factory is not factory:
        raise ValueError(f"tuner {name!r} is already registered; pass replace=True to replace it")
    defaults = dict(defaults or {})
    unknown = sorted(set(defaults) - set(_SHARED))
    if unknown:
        raise ValueError(f"tuner {name!r}: unknown default(s) {unknown}; valid: {sorted(_SHARED)}")
    TUNERS[name] = Tuner(name, factory, description, defaults)


def get_tuner(name: Any) -> Tuner:
    if name not in TUNERS:
        raise ValueError(f"unknown method {name!r}; registered: {', '.join(TUNERS)}")
    return TUNERS[name]


def tuners_help() -> str:
    """``name: description`` of every registered method, for help texts."""
    return "; ".join(f"{t.name} ({t.description})" if t.description else t.name for t in TUNERS.values())


# --------------------------------------------------------------------------- the run config

def search_space(model: Any = None) -> tuple[int, np.ndarray, np.ndarray]:
    """``(dim, lower, upper)`` of the tuned vector: the rule model's (default the paper's 20 weights,
    ``flock_envs.params.WEIGHTS``; ``flock_envs.models``)."""
    m = get_rule_model(model)
    return m.dim, m.low.astype(np.float64), m.high.astype(np.float64)


def sim_overrides(sim: SimConfig) -> dict[str, Any]:
    """The fields of ``sim`` that differ from the defaults (what runs and reports record)."""
    default = SimConfig()
    return {f.name: getattr(sim, f.name) for f in dataclasses.fields(SimConfig)
            if getattr(sim, f.name) != getattr(default, f.name)}


def as_sim_config(sim: Any) -> tuple[SimConfig, tuple[str, ...]]:
    """``(SimConfig, the keys set)`` of a SimConfig or of a mapping of its keyword arguments (validated once).

    The keys set are the mapping's keys (what the user asked for, recorded even where it equals
    the default), or a SimConfig's fields that differ from the defaults.
    """
    if isinstance(sim, SimConfig):
        return sim, tuple(sim_overrides(sim))
    if sim is None:
        return SimConfig(), ()
    if not isinstance(sim, Mapping):
        raise TypeError(f"sim must be a SimConfig or a mapping of its keyword arguments, got {sim!r}")
    given = dict(sim)
    if given.get("platform") is not None:  # a platform: its fields are recorded, the flags over them
        given = platform_fields(given.pop("platform"), **given)
    given.pop("platform", None)
    return SimConfig.from_kwargs(**given), tuple(given)


@dataclass(frozen=True)
class TuningConfig:
    """The settings every tuning method shares (each method's config class extends it).

    Attributes:
        scenario: scenario name (``flock_envs.SCENARIOS``), a ``flock_envs.Scenario`` or a
            builder ``(n_agents, config, rng) -> Scenario`` (run files record its label:
            resume a run with an object after registering it under that name).
        sizes: swarm sizes; every candidate flies each of them on the same layouts.
        generations: rounds of ask/tell (the GA adds its initial population, generation 0).
        population: candidates per round (the strategies' batch size).
        eval_seeds: layouts per candidate and round, common to the round.
        final_seeds: layouts of the final selection of the round champions (0: off).
        seed: seed of the run (the strategy's generator, the layouts).
        workers: evaluation processes (1 = in this process), or Ray actors with ``backend="ray"``.
        backend: ``"local"`` or ``"ray"`` (never changes a result).
        ray_address: the Ray cluster of ``backend="ray"``; ``None`` starts Ray on this machine.
        objective: what is minimised (:mod:`optimizers.objectives`: a name or an object).
        sim: a :class:`flock_envs.SimConfig`, or a mapping of its keyword arguments
            (validated once, here; ``sim`` then holds the SimConfig).
        model: the name of the rule model tuned (``flock_envs.RULE_MODELS``; default the
            paper's 20 weights): the search space, what is flown, what the rules file names.
    """

    scenario: Any = "tunnel"
    sizes: Any = (20,)
    generations: int = 40
    population: int = 32
    eval_seeds: int = 3
    final_seeds: int = 30
    seed: int = 0
    workers: int = 1
    backend: str = "local"
    ray_address: str | None = None
    objective: Any = "fitness"
    sim: Any = field(default_factory=SimConfig)
    model: str = "gflock"
    sim_keys: tuple[str, ...] = field(default=(), init=False, repr=False)
    _episode: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_int("generations", self.generations, 1)
        check_int("population", self.population, 1)
        check_int("eval_seeds", self.eval_seeds, 1)
        check_int("final_seeds", self.final_seeds, 0)
        if check_int("seed", self.seed, 0) >= 2**31:
            raise ValueError(f"seed must be < 2**31, got {self.seed}")
        check_workers(self.workers, self.backend)
        check_backend(self.backend, self.ray_address)
        if not isinstance(self.model, str):
            raise TypeError(f"model must be the name of a registered rule model, got {self.model!r}")
        get_rule_model(self.model)  # an unknown name is named with the known ones
        sim, keys = as_sim_config(self.sim)
        object.__setattr__(self, "sim", sim)
        object.__setattr__(self, "sim_keys", keys)
        object.__setattr__(self, "objective", make_objective(self.objective))
        sizes = (self.sizes,) if isinstance(self.sizes, (int, np.integer)) else tuple(self.sizes)
        object.__setattr__(self, "sizes", sizes)
        spec = EpisodeSpec(scenario=self.scenario, sizes=self.sizes, config=self.sim_settings,
                           objective=self.objective, sim=self.sim, model=self.model)  # validates scenario and sizes, once
        object.__setattr__(self, "_episode", spec)
        object.__setattr__(self, "sizes", spec.sizes)
        # before anything is allocated (a strategy's population, the layouts): GA adds a round
        check_budget(self, self.population, self.generations + 1)

    @property
    def episode(self) -> EpisodeSpec:
        """What every candidate flies: scenario, sizes, the SimConfig settings, objective."""
        return self._episode

    @property
    def sim_settings(self) -> dict[str, Any]:
        """The SimConfig settings of the run (the keys given), as keyword arguments."""
        return {k: getattr(self.sim, k) for k in self.sim_keys}

    def shared(self) -> dict[str, Any]:
        """The shared settings as keyword arguments (the SimConfig as the settings given)."""
        return {**{k: getattr(self, k) for k in _SHARED}, "sim": self.sim_settings}

    def to_dict(self) -> dict[str, Any]:
        """JSON of the config (objective described, the SimConfig as its overrides, a scenario object by label)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        d["objective"] = describe(self.objective)
        d["sim"] = self.sim_settings
        if not isinstance(d["scenario"], str):
            d["scenario"] = scenario_label(d["scenario"])
        d["sizes"] = list(self.sizes)
        return results.to_jsonable(d)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "TuningConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them."""
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} key(s) {unknown}; valid keys: {sorted(known)}")
        values = dict(values)
        if isinstance(values.get("objective"), Mapping):
            values["objective"] = objective_from_description(values["objective"])
        if isinstance(values.get("sizes"), list):
            values["sizes"] = tuple(values["sizes"])
        return cls(**values)


_SHARED = tuple(f.name for f in dataclasses.fields(TuningConfig) if f.init)


@dataclass(frozen=True)
class RunConfig(TuningConfig):
    """A run of any registered method: the shared settings plus the method's own options.

    Attributes:
        method: a name of :data:`TUNERS`.
        options: the method's own keyword arguments for its factory (JSON values).
    """

    method: str = "random"
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        get_tuner(self.method)
        if not isinstance(self.options, Mapping):
            raise TypeError(f"options must be a mapping, got {self.options!r}")
        object.__setattr__(self, "options", dict(self.options))
        super().__post_init__()

    @classmethod
    def make(cls, method: str, **settings: Any) -> "RunConfig":
        """The method's run: its registered defaults, then ``settings`` (shared ones by name,
        every other key goes to the method's options)."""
        tuner = get_tuner(method)
        shared = {**tuner.defaults, **{k: v for k, v in settings.items() if k in _SHARED}}
        options = dict(settings.pop("options", None) or {})
        options.update({k: v for k, v in settings.items() if k not in _SHARED})
        return cls(method=method, options=options, **shared)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], **machine: Any) -> "RunConfig":
        """Inverse of :meth:`to_dict`; the machine settings come from ``machine``, never from ``values``."""
        values = {k: v for k, v in values.items() if k not in MACHINE_FIELDS}
        return super().from_dict({**values, **{k: v for k, v in machine.items() if k in MACHINE_FIELDS}})


def check_workers(workers: Any, backend: Any = "local") -> int:
    """``workers`` as an int >= 1; on the local backend at most :data:`WORKERS_PER_CORE` x the cores."""
    check_int("workers", workers, 1)
    cores = os.cpu_count() or 1
    if backend == "local" and workers > WORKERS_PER_CORE * cores:
        raise ValueError(f"workers (--workers) = {workers}: that many local processes on {cores} cores would only "
                         f"oversubscribe them (at most {WORKERS_PER_CORE * cores} here); use --backend ray for a cluster")
    return int(workers)


def refuse_batch(what: str, episodes: int, n_agents: int, steps: int, extra_bytes: float = 0.0) -> None:
    """Raise :class:`~flock_envs.params.MemoryLimitError` (one line naming ``what`` and the estimate)
    if ``episodes`` episodes of ``n_agents`` robots and ``steps`` steps flown as one batch would
    need more than the memory limit."""
    from flock_envs.params import MemoryLimitError

    need = memory_estimate(int(episodes), int(n_agents), int(steps)) + float(extra_bytes)
    limit = memory_limit()
    if need > limit:
        raise MemoryLimitError(f"{what}: {int(episodes):,} episodes of {n_agents} robots in one batch would need "
                               f"{format_bytes(need)}, above the memory limit of {format_bytes(limit)} "
                               "(flock_envs.params.MEMORY_LIMIT_BYTES or FLOCK_ENVS_MEMORY_LIMIT); ask for less")


def check_budget(config: "TuningConfig", population: int, rounds: int) -> None:
    """Refuse up front a round or a final selection too big for the memory limit (one line naming the flag)."""
    steps = config.sim.max_steps
    n = max(config.sizes)
    ref = 1 if config.objective.reference is not None else 0
    dim = search_space(config.model)[0]
    refuse_batch(f"--population {population} x --eval-seeds {config.eval_seeds}", (population + ref) * config.eval_seeds,
                 n, steps, extra_bytes=8.0 * population * dim * 4)
    if config.final_seeds:
        refuse_batch(f"--final-seeds {config.final_seeds} (x up to {rounds} round champions)",
                     (rounds + ref) * config.final_seeds, n, steps)


# --------------------------------------------------------------------------- run folder

def check_out_path(out_dir: Any, what: str = "--out") -> Path:
    """A run folder path: not empty, not a file, not a symlink."""
    if out_dir is None or str(out_dir) == "" or (isinstance(out_dir, str) and not out_dir.strip()):
        raise ValueError(f"{what} is empty; name the run folder (e.g. {what} runs/n20)")
    out = Path(out_dir)
    if out.is_symlink():
        raise ValueError(f"{what} {out} is a symbolic link; name the folder itself")
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{what} {out} is a file, not a folder")
    return out


def check_new_run_dir(out: Path) -> None:
    """Refuse an ``--out`` that holds a run's file (a run, a user's file or a dangling link): nothing is touched."""
    for name in RUN_FILES:
        if os.path.lexists(out / name):
            raise ValueError(f"{out} already holds {name} (a run, or a file of yours); resume a run with "
                             f"`gflock optimize --resume {out}` or choose another --out (nothing was touched)")


def check_run_file(path: Path, limit: int) -> None:
    """A file of a run that is read or appended to: a regular file (never a link, FIFO or device), not huge."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISLNK(st.st_mode):
        raise ValueError(f"{path} is a symbolic link; a run's files must be its own (refusing to follow it)")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path} is not a regular file")
    if st.st_size > limit:
        raise ValueError(f"{path} is {format_bytes(st.st_size)}, more than a run's file can be "
                         f"({format_bytes(limit)}); not this package's")


class RunLock:
    """An exclusive ``fcntl`` lock on ``OUT/.gflock.lock`` held while a run writes into ``OUT``."""

    def __init__(self, out: Path):
        self.path = out / LOCK_FILE
        if os.path.islink(self.path):
            raise ValueError(f"{self.path} is a symbolic link; refusing to follow it")
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise ValueError(f"{out} is in use by another run (it holds the lock {self.path}); "
                             "wait for it to finish or choose another --out") from None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor releases the lock
            self.fd = None


# --------------------------------------------------------------------------- history lines

def history_line(generation: int, *, objective: Any, fitness: Any, best_metrics: Mapping[str, Any], weights: Any,
                 seeds: Sequence[int], wall_s: float, elapsed_s: float, best: int | None = None,
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The one ``history.jsonl`` line layout of every tuner (the loop, the scripts).

    Args:
        generation: 0-based round index.
        objective, fitness: ``(P,)`` the candidates' objective (minimised) and mean fitness.
        best_metrics: the best candidate's metrics.
        weights: ``(P, dim)`` the candidates.
        seeds: the layouts flown.
        wall_s, elapsed_s: seconds for this round and since the run started.
        best: the candidate called the round's best (default: lowest objective).
        extra: more fields (the population and its scores, for the resume).
    """
    obj = np.asarray(objective, dtype=np.float64)
    fit = np.asarray(fitness, dtype=np.float64)
    best = int(np.argmin(obj)) if best is None else int(best)
    return results.to_jsonable({
        "generation": int(generation),
        "best_objective": float(obj[best]),
        "mean_objective": float(obj.mean()),
        "median_objective": float(np.median(obj)),
        "worst_objective": float(obj.max()),
        "best_fitness": float(fit[best]),
        "mean_fitness": float(np.mean(fit)),
        "median_fitness": float(np.median(fit)),
        "worst_fitness": float(np.max(fit)),
        "best_metrics": dict(best_metrics),
        "best_weights": np.asarray(weights, dtype=np.float64)[best],
        "eval_seeds": [int(s) for s in seeds],
        "wall_s": float(wall_s),
        "elapsed_s": float(elapsed_s),
        **dict(extra or {}),
    })


def generation_record(generation: int, result: BatchResult, weights: np.ndarray, *, wall_s: float,
                      elapsed_s: float, best: int | None = None, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """:func:`history_line` of a round evaluated as one :class:`~optimizers.evaluators.BatchResult`."""
    obj = np.asarray(result.objective, dtype=np.float64)
    best = int(np.argmin(obj)) if best is None else int(best)
    return history_line(generation, objective=obj, fitness=result.fitness, best_metrics=result.metrics_of(best),
                        weights=weights, seeds=result.seeds, wall_s=wall_s, elapsed_s=elapsed_s, best=best,
                        extra=extra)


def _finite_array(value: Any, where: str, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} is not an array of numbers") from None
    if arr.dtype != np.float64 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: {what} holds a value that is not a finite number (NaN or Infinity); "
                         "not a line this package wrote")
    return arr


def check_history(history: Sequence[Mapping[str, Any]], config: TuningConfig, path: Path, rounds: int) -> None:
    """Every line is round g of this run: its seeds, a population in the bounds, finite scores, its best in it.

    Raises:
        ValueError: naming the file and the first bad line.
    """
    dim, lower, upper = search_space(config.model)
    if len(history) > rounds:
        raise ValueError(f"{path}: holds {len(history)} rounds, the run has {rounds}")
    for g, record in enumerate(history):
        where = f"{path}: line {g + 1}"
        if record.get("generation") != g:
            raise ValueError(f"{where} is not generation {g} (it says {record.get('generation')!r})")
        if "population" not in record or "scores" not in record or "objective" not in record:
            raise ValueError(f"{where}: no population and scores (a history of another run, or of an older version)")
        pop = _finite_array(record["population"], where, "population")
        if pop.ndim != 2 or pop.shape[1] != dim or len(pop) < 1:
            raise ValueError(f"{where}: the population is not a (P, {dim}) array")
        if (pop < lower).any() or (pop > upper).any():
            raise ValueError(f"{where}: the population leaves the bounds of the weights")
        scores = _finite_array(record["scores"], where, "scores")
        objective = _finite_array(record["objective"], where, "objective")
        if objective.shape != (len(pop),) or scores.ndim not in (1, 2) or len(scores) != len(pop):
            raise ValueError(f"{where}: objective / scores do not match the population of {len(pop)}")
        for key in ("best_objective", "best_fitness"):
            _finite_array(record.get(key, math.nan), where, key)
        for key in ("pygad_fitness", "sigma", "mean_objective", "best_so_far_objective"):
            if key in record:
                _finite_array(record[key], where, key)
        if list(record.get("eval_seeds", [])) != list(training_seeds(config.seed, g, config.eval_seeds)):
            raise ValueError(f"{where}: its eval_seeds are not this run's training layouts of generation {g}")
        best = _finite_array(record.get("best_weights", []), where, "best_weights")
        if best.shape != (dim,) or not (pop == best).all(axis=1).any():
            raise ValueError(f"{where}: best_weights is not a member of the generation's population")


# --------------------------------------------------------------------------- selection and outputs

def select_champion(evaluator: Any, history: Sequence[Mapping[str, Any]], *, run_seed: int,
                    final_seeds: int) -> tuple[np.ndarray, float, dict[str, Any]]:
    """The run's answer: the round champion with the lowest objective on fresh layouts.

    Args:
        evaluator: the run's evaluator (its spec's objective and sizes are used).
        history: the run's records, rounds ``0..G``.
        run_seed: the run's seed; the selection flies ``training_seeds(run_seed, G + 1, final_seeds)``.
        final_seeds: layouts of the selection (0: the final round's best as it is).

    Returns:
        ``(weights, objective value, selection record)``.
    """
    last = history[-1]
    if final_seeds == 0:
        return (np.array(last["best_weights"]), float(last["best_objective"]),
                {"rule": "best of the final generation", "seeds": last["eval_seeds"],
                 "generation": last["generation"]})
    champions: dict[tuple[float, ...], int] = {}
    for record in history:  # first round in which each distinct champion appeared
        champions.setdefault(tuple(record["best_weights"]), record["generation"])
    weights = np.array(list(champions))
    seeds = training_seeds(run_seed, int(last["generation"]) + 1, final_seeds)
    result = evaluator(weights, seeds)
    k = int(np.argmin(result.objective))
    return weights[k], float(result.objective[k]), {
        "rule": "generation champion with the lowest objective on fresh training layouts",
        "objective": evaluator.spec.objective.name,
        "seeds": list(seeds), "candidates": len(weights),
        "generation": int(list(champions.values())[k]),
        "fitness": float(result.fitness[k]),
        "metrics": result.metrics_of(k)}


def rules_name(spec: EpisodeSpec, method: str) -> str:
    """``ga_n20``, ``cma_n20+60+100`` (tunnel), ``cma_random_n20`` otherwise: the run's method and sizes."""
    sizes = "+".join(map(str, spec.sizes))
    scen = "" if spec.scenario_name == "tunnel" else f"{spec.scenario_name}_"
    return f"{method}_{scen}n{sizes}"


def write_outputs(out_dir: str | Path, best: np.ndarray, best_objective: float, *, spec: EpisodeSpec, method: str,
                  run_config: Mapping[str, Any], command: str, meta: Mapping[str, Any],
                  report: bool = True, on_size: Callable[[int], None] | None = None) -> dict[str, Any]:
    """``report.md`` (held-out, paired, per size) and ``best_rules.json``; returns the held-out summary.

    The one writer of every method (the loop, the scripts of ``optimizers.external``).
    """
    held: dict[str, Any] = {}
    if report:
        held = results.write_report(out_dir, best, n_agents=spec.sizes, scenario=spec.scenario, config=spec.config,
                                    method=method, run_config=run_config, best_fitness=best_objective,
                                    command=command, fitness=spec.fitness, objective=spec.objective.name,
                                    on_size=on_size, model=spec.model)
    full = {"method": method, "command": command, "episode": spec.to_dict(), "n_agents": list(spec.sizes),
            "scenario": spec.scenario_name, "config": dict(run_config), "objective": spec.objective.name,
            "best_objective": best_objective, **dict(meta)}
    if held:
        full["held_out"] = {"seeds": held["seeds"], "fitness": held["fitness"], "bream_fitness": held["bream_fitness"],
                            "sizes": {n: {k: v[k] for k in ("fitness", "bream_fitness", "beats_bream_on")}
                                      for n, v in held["sizes"].items()}}
    results.write_best_rules(out_dir, best, full, name=rules_name(spec, method), model=spec.model, config=spec.sim)
    return held


# --------------------------------------------------------------------------- the loop

@dataclass
class TuneResult:
    """Outcome of :func:`tune`."""

    method: str
    best_weights: np.ndarray  # (dim,), the run's answer (select_champion)
    best_objective: float  # its objective on the selection layouts
    history: list[dict[str, Any]]  # one record per round
    out_dir: Path
    held_out: dict[str, Any]  # best vs BREAM on the held-out seeds (results.write_report)

    @property
    def best_fitness(self) -> float:
        return self.best_objective


def _context_options(factory: Callable[..., Any], config: RunConfig) -> dict[str, Any]:
    """The run-context arguments ``factory`` names (population, generations, seed, x0, objective)."""
    offered = {"population": config.population, "generations": config.generations, "seed": config.seed,
               "x0": get_rule_model(config.model).embed(BREAM)[0], "objective": config.objective}
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return {}
    return {k: v for k, v in offered.items() if k in params and k not in config.options}


def make_strategy(config: RunConfig) -> Any:
    """The strategy of ``config``, fresh from its seed (bad method options fail here, before any write)."""
    tuner = get_tuner(config.method)
    dim, lower, upper = search_space(config.model)
    bounds = np.stack([lower, upper], axis=1)
    options = dict(config.options)
    if isinstance(options.get("x0"), str) and options["x0"] == "bream":  # BREAM as the run's model
        options["x0"] = get_rule_model(config.model).embed(BREAM)[0]
    try:
        strategy = tuner.factory(dim, bounds, np.random.default_rng(config.seed),
                                 **_context_options(tuner.factory, config), **options)
    except TypeError as exc:
        raise ValueError(f"--method {config.method}: {exc}") from None
    for name in ("ask", "tell"):
        if not callable(getattr(strategy, name, None)):
            raise TypeError(f"the factory of tuner {config.method!r} returned {strategy!r}, which has no {name}()")
    return strategy


def _rounds(config: RunConfig, strategy: Any) -> int:
    return config.generations + check_int("extra_rounds", getattr(strategy, "extra_rounds", 0), 0)


def _check_candidates(X: Any, g: int, method: str, model: Any = None) -> np.ndarray:
    """The asked ``(P, dim)`` candidates, or a ValueError naming the method, round, candidate and gene."""
    dim, lower, upper = search_space(model)
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"tuner {method!r}, round {g}: ask() returned {type(X).__name__}, not numbers") from None
    if arr.ndim != 2 or arr.shape[1] != dim or len(arr) < 1:
        raise ValueError(f"tuner {method!r}, round {g}: ask() returned shape {arr.shape}, expected (P, {dim})")
    try:  # names the candidate and the parameter
        get_rule_model(model).validate(arr, name="population")
    except ValueError as exc:
        raise ValueError(f"tuner {method!r}, round {g}: {exc}") from None
    return arr.copy()


def _scores(strategy: Any, config: RunConfig, result: BatchResult) -> np.ndarray:
    if getattr(strategy, "scores", "objective") == "ratios":
        ratios = config.objective.ratios(result.size_scores())  # (sizes, metrics, P)
        return ratios.reshape(-1, ratios.shape[-1]).T
    return np.asarray(result.objective, dtype=np.float64).copy()


def _drive(config: RunConfig, out: Path, strategy: Any, evaluator: Any, replay: list[dict[str, Any]],
           run_info: Mapping[str, Any], progress: bool) -> TuneResult:
    log = History(out / HISTORY_FILE)
    rounds = _rounds(config, strategy)
    spec = evaluator.spec
    started = time.perf_counter() - (replay[-1]["elapsed_s"] if replay else 0.0)
    history: list[dict[str, Any]] = []
    best_so_far = math.inf
    episodes = 0
    with progress_bar(rounds, initial=len(replay), desc=f"{config.method} {spec.label}", enabled=progress) as bar:
        for g in range(rounds):
            clock = time.perf_counter()
            X = _check_candidates(strategy.ask(), g, config.method, config.model)
            if g < len(replay):  # resumed: tell the strategy what this round scored, fly nothing
                record = replay[g]
                if not np.array_equal(X, np.asarray(record["population"], dtype=np.float64)):
                    raise ValueError(f"{log.path}: line {g + 1} does not match this run's {config.method} "
                                     "(another run, seed or library version); cannot resume it")
                strategy.tell(X, np.asarray(record["scores"], dtype=np.float64))
            else:
                result = evaluator(X, training_seeds(config.seed, g, config.eval_seeds))
                scores = _scores(strategy, config, result)
                strategy.tell(X, scores.copy())
                now = time.perf_counter()
                extra = dict(getattr(strategy, "record", lambda: {})() or {})
                episodes_so_far = (history[-1]["episodes"] if history else 0) + \
                    len(X) * config.eval_seeds * len(config.sizes)
                best_so_far = min(best_so_far, float(np.min(result.objective)))
                record = generation_record(g, result, X, wall_s=now - clock, elapsed_s=now - started,
                                           extra={**extra, "episodes": episodes_so_far,
                                                  "best_so_far_objective": best_so_far,
                                                  "population": X, "objective": result.objective,
                                                  "scores": scores})
                log.append(record)
                bar.update(1)
            history.append(record)
            best_so_far = min(best_so_far, float(record["best_objective"]))
            episodes = record.get("episodes", episodes)
            bar.set_postfix_str(f"gen={g} best={best_so_far:.4g} mean={record['mean_objective']:.4g}", refresh=True)
    _finish(strategy)  # threads of a driven library end before the selection flies
    with progress_bar(1 + len(spec.sizes), desc="final selection and held-out flights", enabled=progress) as bar:
        bar.set_postfix_str(f"selection on {config.final_seeds} layouts", refresh=True)
        best, best_objective, selection = select_champion(evaluator, history, run_seed=config.seed,
                                                          final_seeds=config.final_seeds)
        bar.update(1)

        def on_size(n: int) -> None:
            bar.set_postfix_str(f"held-out n={n} done", refresh=True)
            bar.update(1)

        held = write_outputs(out, best, best_objective, spec=spec, method=config.method,
                             run_config=config.to_dict(), command=run_info["command"],
                             meta={**({"resumed_with": run_info["resumed_with"]} if run_info.get("resumed_with") else {}),
                                   "seed": config.seed, "versions": run_info.get("versions", {}),
                                   "generations_completed": len(history), "episodes": episodes,
                                   "best_fitness": selection.get("fitness", history[-1]["best_fitness"]),
                                   "selection": selection},
                             on_size=on_size)
    return TuneResult(method=config.method, best_weights=best, best_objective=best_objective, history=history,
                      out_dir=out, held_out=held)


def versions() -> dict[str, str]:
    """Versions of the libraries a run's numbers depend on (recorded in run.json and the rules meta)."""
    out = {"python": sys.version.split()[0], "flock_envs": flock_envs.__version__, "numpy": np.__version__}
    for name in ("numba", "pygad", "cma", "stable_baselines3", "sb3_contrib", "torch"):
        module = sys.modules.get(name)
        if module is not None:
            out[name] = str(getattr(module, "__version__", "?"))
    return out


def _finish(strategy: Any) -> None:
    close = getattr(strategy, "close", None)
    if callable(close):
        close()


def run_tuning(config: RunConfig, out_dir: Any, *, progress: bool = True, command: str | None = None) -> TuneResult:
    """A new run of ``config`` in ``out_dir`` (which must not hold a run); see :func:`tune`."""
    if not isinstance(config, RunConfig):
        raise TypeError(f"config must be a RunConfig, got {type(config).__name__}")
    out = check_out_path(out_dir)
    if out.exists():
        check_new_run_dir(out)  # early, cheap; checked again under the lock
    strategy = make_strategy(config)  # bad method options fail before anything is written
    try:
        with make_evaluator(config.episode, config.workers, config.backend, config.ray_address) as evaluator:
            out.mkdir(parents=True, exist_ok=True)
            lock = RunLock(out)
            try:
                check_new_run_dir(out)
                run_info = {"format": RUN_FORMAT, "method": config.method, "command": command or command_line(),
                            "config": config.to_dict(), "versions": versions(),
                            "machine": {k: getattr(config, k) for k in MACHINE_FIELDS}}
                atomic_write_text(out / RUN_FILE, json.dumps(run_info, indent=2) + "\n")
                return _drive(config, out, strategy, evaluator, [], run_info, progress)
            finally:
                lock.release()
    finally:
        _finish(strategy)


def read_run(out_dir: Any, **machine: Any) -> tuple[Path, dict[str, Any], RunConfig]:
    """``(folder, run description, config)`` of a run to resume; damage -> an error naming the file."""
    out = check_out_path(out_dir, "--resume")
    if not out.is_dir():
        raise FileNotFoundError(errno.ENOENT, f"{out}: no such run directory")
    run_path = out / RUN_FILE
    if not os.path.lexists(run_path):
        raise FileNotFoundError(errno.ENOENT, f"{run_path}: no run description file (not a run folder)")
    check_run_file(run_path, MAX_RUN_FILE_BYTES)
    run_info = results.read_json(run_path, what="run description")
    if run_info.get("format") != RUN_FORMAT or not isinstance(run_info.get("config"), dict):
        raise ValueError(f"{run_path}: not a run description of this version ({RUN_FORMAT})")
    try:
        config = RunConfig.from_dict(run_info["config"], **machine)
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{run_path}: bad config ({' '.join(str(exc).split())})") from None
    return out, run_info, config


def resume_tuning(out_dir: Any, *, progress: bool = True, command: str | None = None, workers: int = 1,
                  backend: str = "local", ray_address: str | None = None) -> TuneResult:
    """Continue a killed run: replay its recorded rounds, fly only the ones still owed.

    A run killed before its first history line starts over (same seed, same result, and
    it says so); a finished run is only re-finalised (report and best rules rewritten).
    ``workers``, ``backend`` and ``ray_address`` are this machine's, never the file's.
    """
    out, run_info, config = read_run(out_dir, workers=workers, backend=backend, ray_address=ray_address)
    run_info["resumed_with"] = command or command_line()
    strategy = make_strategy(config)
    try:
        rounds = _rounds(config, strategy)
        lock = RunLock(out)
        try:
            log = History(out / HISTORY_FILE)
            check_run_file(log.path, MAX_HISTORY_BYTES)
            history = log.read()
            check_history(history, config, log.path, rounds)
            if not history:
                print(f"{log.path}: no generation recorded yet; the run starts from generation 0", file=sys.stderr)
            if os.path.lexists(log.path):
                log.truncate(len(history) - 1)  # drop a torn last line for good
            with make_evaluator(config.episode, config.workers, config.backend, config.ray_address) as evaluator:
                return _drive(config, out, strategy, evaluator, history, run_info, progress)
        finally:
            lock.release()
    finally:
        _finish(strategy)


def tune(method: str, out_dir: Any, resume: bool = False, *, progress: bool = True, command: str | None = None,
         **options: Any) -> TuneResult:
    """Run the registered ``method`` into ``out_dir`` through the one loop, or resume it.

    Args:
        method: a name of :data:`TUNERS` (``register_tuner``); with ``resume`` the run's own
            method is used and ``method`` must match it (or be ``None``).
        out_dir: the run folder (created; a new run refuses a folder holding a run's file).
        resume: continue the killed run in ``out_dir`` (only ``workers``, ``backend`` and
            ``ray_address`` may be given: this machine's settings).
        progress: show the progress bars.
        command: command line recorded in the outputs (default: this process's argv).
        **options: the shared settings of :class:`TuningConfig` (``generations``,
            ``population``, ``eval_seeds``, ``final_seeds``, ``seed``, ``sizes``, ``scenario``,
            ``objective``, ``sim``, ``workers``, ``backend``, ``ray_address``); every other
            key is a method option, passed to the method's factory.

    Returns:
        A :class:`TuneResult`.
    """
    if resume:
        extra = sorted(set(options) - set(MACHINE_FIELDS))
        if extra:
            raise ValueError(f"a resume takes the settings of the run it continues; drop {extra}")
        if method is not None:
            recorded = read_run(out_dir)[2].method
            if recorded != method:
                raise ValueError(f"{out_dir} holds a {recorded} run, not {method} (nothing was touched)")
        return resume_tuning(out_dir, progress=progress, command=command, **options)
    return run_tuning(RunConfig.make(method, **options), out_dir, progress=progress, command=command)


def is_run(out_dir: Any) -> bool:
    """Whether ``out_dir`` holds a run description of this loop."""
    try:
        return json.loads((Path(out_dir) / RUN_FILE).read_text()).get("format") == RUN_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


__all__ = ["LOCK_FILE", "RUN_FILE", "RUN_FILES", "RUN_FORMAT", "RunConfig", "TUNERS", "TuneResult", "Tuner",
           "TuningConfig", "check_history", "check_new_run_dir", "generation_record", "get_tuner", "make_strategy",
           "read_run", "register_tuner", "resume_tuning", "rules_name", "run_tuning", "search_space",
           "select_champion", "tune", "tuners_help", "write_outputs"]
