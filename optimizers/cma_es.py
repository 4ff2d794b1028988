"""CMA-ES as a first-class tuner of the 20 rule weights (the ``cma`` package, extra ``cma``).

Same outputs as the GA (``best_rules.json``, ``history.jsonl``, ``report.md``), the same
progress bar, final selection (:func:`optimizers.tuning.select_champion`) and held-out
report, on the same :class:`~optimizers.evaluators.EpisodeSpec` (scenario, sizes,
config, fitness, objective).

* **Search.** ``cma.CMAEvolutionStrategy`` started at ``x0`` (BREAM by default) with step
  size ``sigma0`` in weight units and the box ``[0, 1]`` as bounds (cma's own bound
  handling: every asked candidate lies in the box). Generation ``g`` flies its
  ``population`` candidates on ``training_seeds(seed, g, eval_seeds)``.
* **Checkpoint without pickles.** Each generation's history line holds the whole asked
  population and its objective values, appended and fsync'ed. That *is* the checkpoint:
  CMA-ES's state after generation ``g`` is a pure function of its seed and the
  ``(X, f)`` pairs told so far, so :func:`resume_cma` rebuilds the strategy from the
  seed and replays the recorded generations, checking that every replayed ``ask``
  returns exactly the recorded population (a history from another run or another cma
  version is refused), and continues. A run SIGKILLed anywhere resumes to the result of
  an uninterrupted one, and no file a resume reads can run code.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

import flock_envs
from flock_envs import BREAM
from flock_envs.params import SimConfig, check_int, check_number, validate_weights

from .evaluators import EpisodeSpec, check_backend, make_evaluator
from .objectives import make_objective
from .results import (HISTORY_FILE, History, atomic_write_text, command_line, progress_bar, progress_postfix,
                      training_seeds)
from .tuning import (RUN_FILE, check_new_run_dir, config_from_dict, config_to_dict, generation_record, read_run,
                     select_champion, write_outputs)

INSTALL_HINT = 'pip install "flock-envs[cma]"  (or: pip install cma)'
RUN_FORMAT = "optimizers.cma_es.run/1"


def require_cma():
    """The ``cma`` module, or an ImportError that says how to install it."""
    try:
        import cma
    except ImportError as exc:
        raise ImportError(f"--method cma needs the cma package ({exc}); install it with: {INSTALL_HINT}") from None
    return cma


@dataclass(frozen=True)
class CMAConfig:
    """Every setting of a CMA-ES run.

    Attributes:
        sizes: swarm sizes; every candidate flies each of them on the same layouts.
        scenario: scenario name, ``flock_envs.Scenario`` or builder (as :class:`optimizers.ga.GAConfig`).
        generations: ask/tell generations.
        population: candidates per generation (cma's ``popsize``).
        sigma0: initial step size, in weight units.
        x0: the start point: ``"bream"`` or a 20-vector in ``[0, 1]``.
        eval_seeds: layouts per candidate and generation, common to the generation.
        final_seeds: layouts of the final selection of the generation champions (0: off).
        seed: seed of the run (cma's sampling, the layouts).
        workers: evaluation processes (1 = in this process); Ray actors with ``backend="ray"``.
        backend: ``"local"`` or ``"ray"`` (as :class:`optimizers.ga.GAConfig`; never changes a result).
        ray_address: the Ray cluster of ``backend="ray"``; ``None`` starts Ray on this machine.
        objective: what is minimised: a name of :data:`optimizers.objectives.OBJECTIVES`
            (``"dominance"`` by default) or an objective object.
        sim: :class:`flock_envs.SimConfig` keyword overrides.
    """

    sizes: tuple[int, ...] = (20,)
    scenario: Any = "tunnel"
    generations: int = 100
    population: int = 16
    sigma0: float = 0.05
    x0: Any = "bream"
    eval_seeds: int = 8
    final_seeds: int = 30
    seed: int = 0
    workers: int = 1
    objective: Any = "dominance"
    sim: Mapping[str, Any] = field(default_factory=dict)
    backend: str = "local"
    ray_address: str | None = None

    def __post_init__(self) -> None:
        check_int("generations", self.generations, 1)
        check_int("population", self.population, 2)
        if not 0.0 < check_number("sigma0", self.sigma0, 0.0) <= 1.0:
            raise ValueError(f"sigma0 must be in (0, 1] (weight units), got {self.sigma0!r}")
        check_int("eval_seeds", self.eval_seeds, 1)
        check_int("final_seeds", self.final_seeds, 0)
        if check_int("seed", self.seed, 0) >= 2**31:
            raise ValueError(f"seed must be < 2**31, got {self.seed}")
        check_int("workers", self.workers, 1)
        check_backend(self.backend, self.ray_address)
        if isinstance(self.x0, str):
            if self.x0 != "bream":
                raise ValueError(f"x0 must be 'bream' or a 20-vector, got {self.x0!r}")
        else:
            object.__setattr__(self, "x0", [float(v) for v in validate_weights(self.x0, name="x0")[0]])
        sim = SimConfig.from_kwargs(**dict(self.sim))
        object.__setattr__(self, "sim", {k: getattr(sim, k) for k in self.sim})
        object.__setattr__(self, "objective", make_objective(self.objective))
        spec = self.episode  # validates scenario and sizes
        object.__setattr__(self, "sizes", spec.sizes)

    @property
    def episode(self) -> EpisodeSpec:
        return EpisodeSpec(scenario=self.scenario, sizes=self.sizes, config=self.sim, objective=self.objective)

    @property
    def start(self) -> np.ndarray:
        return np.array(BREAM if isinstance(self.x0, str) else self.x0, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "CMAConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, values, "CMA")


@dataclass
class CMAResult:
    """Outcome of :func:`run_cma` / :func:`resume_cma`."""

    best_weights: np.ndarray  # (20,)
    best_objective: float  # on the selection layouts
    history: list[dict[str, Any]]
    out_dir: Path
    held_out: dict[str, Any]


def _strategy(config: CMAConfig):
    cma = require_cma()
    # cma takes seed 0 to mean "from the clock": shift by one so every run seed is reproducible.
    opts = {"popsize": config.population, "bounds": [0.0, 1.0], "seed": config.seed + 1, "verbose": -9,
            "maxiter": config.generations + 1, "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0,
            "tolstagnation": 10**9, "tolflatfitness": 10**9}
    return cma.CMAEvolutionStrategy(config.start.tolist(), config.sigma0, opts)


def _ask(es) -> np.ndarray:
    # cma's bound handling returns points on or inside the box; clip the last ulp of rounding.
    return np.clip(np.array(es.ask(), dtype=np.float64), 0.0, 1.0)


def _replay(es, history: list[dict[str, Any]], path: Path) -> None:
    """Tell ``es`` every recorded generation again, checking each ask against the record."""
    for record in history:
        X = _ask(es)
        recorded = np.asarray(record.get("population"), dtype=np.float64)
        if recorded.shape != X.shape or not np.array_equal(X, recorded):
            raise ValueError(f"{path}: generation {record.get('generation')} does not match this run's CMA-ES "
                             "(another run, seed or cma version); cannot resume it")
        es.tell(list(X), list(record["objective"]))


def _run(config: CMAConfig, out: Path, history: list[dict[str, Any]], run_info: dict[str, Any],
         progress: bool) -> CMAResult:
    log = History(out / HISTORY_FILE)
    es = _strategy(config)
    _replay(es, history, log.path)
    started = time.perf_counter() - (history[-1]["elapsed_s"] if history else 0.0)
    with make_evaluator(config.episode, config.workers, config.backend, config.ray_address) as evaluator, \
            progress_bar(config.generations, initial=len(history), desc=f"CMA-ES {config.episode.label}",
                         enabled=progress) as bar:
        for g in range(len(history), config.generations):
            clock = time.perf_counter()
            X = _ask(es)
            result = evaluator(X, training_seeds(config.seed, g, config.eval_seeds))
            es.tell(list(X), result.objective.tolist())
            now = time.perf_counter()
            record = generation_record(g, result, X, wall_s=now - clock, elapsed_s=now - started,
                                       extra={"population": X, "objective": result.objective,
                                              "sigma": float(es.sigma)})
            log.append(record)
            history.append(record)
            bar.update(1)
            progress_postfix(bar, g, min(r["best_objective"] for r in history), record["mean_objective"])
        best, best_objective, selection = select_champion(evaluator, history, run_seed=config.seed,
                                                          final_seeds=config.final_seeds)
    held = write_outputs(out, best, best_objective, spec=config.episode, method="cma", run_config=config.to_dict(),
                         command=run_info["command"],
                         meta={"seed": config.seed, "cma_version": require_cma().__version__,
                               "generations_completed": len(history), "selection": selection,
                               "best_fitness": selection.get("fitness", history[-1]["best_fitness"]),
                               **({"resumed_with": run_info["resumed_with"]} if run_info.get("resumed_with") else {})})
    return CMAResult(best_weights=best, best_objective=best_objective, history=history, out_dir=out, held_out=held)


def run_cma(config: CMAConfig, out_dir: str | os.PathLike, *, progress: bool = True,
            command: str | None = None) -> CMAResult:
    """Run CMA-ES from scratch, writing everything into ``out_dir`` (which must not hold a run).

    Returns:
        The selected rules, their objective on the selection layouts, the history and
        the held-out summary.
    """
    if not isinstance(config, CMAConfig):
        raise TypeError(f"config must be a CMAConfig, got {type(config).__name__}")
    require_cma()
    out = Path(out_dir)
    check_new_run_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    run_info = {"format": RUN_FORMAT, "method": "cma", "command": command or command_line(),
                "config": config.to_dict(), "flock_envs_version": flock_envs.__version__,
                "cma_version": require_cma().__version__}
    atomic_write_text(out / RUN_FILE, json.dumps(run_info, indent=2) + "\n")
    return _run(config, out, [], run_info, progress)


def resume_cma(out_dir: str | os.PathLike, *, progress: bool = True, command: str | None = None) -> CMAResult:
    """Continue a killed CMA-ES run: replay its recorded generations, run the ones still owed.

    Raises:
        FileNotFoundError: ``out_dir`` holds no run.
        ValueError: a damaged run description or history (the message names the file).
    """
    out, run_info, config = read_run(out_dir, run_format=RUN_FORMAT, config_cls=CMAConfig, what="CMA-ES")
    run_info["resumed_with"] = command or command_line()
    log = History(out / HISTORY_FILE)
    history = log.read()
    for i, record in enumerate(history):
        if not isinstance(record, dict) or record.get("generation") != i or "population" not in record \
                or "objective" not in record:
            raise ValueError(f"{log.path}: record {i + 1} is not generation {i} of a CMA-ES run")
    if len(history) > config.generations:
        raise ValueError(f"{log.path}: holds {len(history)} generations, the run has {config.generations}")
    log.truncate(len(history) - 1)  # drop a torn last line for good
    return _run(config, out, history, run_info, progress)


def is_cma_run(out_dir: str | os.PathLike) -> bool:
    """Whether ``out_dir`` holds a CMA-ES run (for ``gflock optimize --resume``)."""
    path = Path(out_dir) / RUN_FILE
    try:
        return json.loads(path.read_text()).get("format") == RUN_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


__all__ = ["CMAConfig", "CMAResult", "INSTALL_HINT", "is_cma_run", "require_cma", "resume_cma", "run_cma"]
