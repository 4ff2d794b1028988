"""CMA-ES as a first-class tuner of the 20 rule weights (the ``cma`` package, extra ``cma``).

Same outputs as the GA (``best_rules.json``, ``history.jsonl``, ``report.md``), the same
progress bar, final selection (:func:`optimizers.tuning.select_champion`) and held-out
report, on the same :class:`~optimizers.evaluators.EpisodeSpec` (scenario, sizes,
config, fitness, objective).

* **Search.** ``cma.CMAEvolutionStrategy`` started at ``x0`` (BREAM by default) with step
  size ``sigma0`` in weight units and the box ``[0, 1]`` as bounds (cma's own bound
  handling: every asked candidate lies in the box). Generation ``g`` flies its
  ``population`` candidates on ``training_seeds(seed, g, eval_seeds)``.
* **One loop, resume by replay.** CMA-ES is an ask/tell strategy registered as ``cma``
  and run by :func:`optimizers.tuning.tune`: its state after generation ``g`` is a pure
  function of its seed and the ``(X, f)`` pairs told so far, so the loop's resume replays
  the recorded generations (every replayed ``ask`` must return the recorded population)
  and continues; a run SIGKILLed anywhere resumes to the result of an uninterrupted one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from flock_envs import BREAM
from flock_envs.params import as_real_array, check_number

from .tuning import RunConfig, TuneResult, TuningConfig, is_run, register_tuner, resume_tuning, run_tuning

INSTALL_HINT = 'pip install "flock-envs[cma]"  (or: pip install cma)'


def require_cma():
    """The ``cma`` module, or an ImportError that says how to install it."""
    try:
        import cma
    except ImportError as exc:
        raise ImportError(f"--method cma needs the cma package ({exc}); install it with: {INSTALL_HINT}") from None
    return cma


def _check_x0(x0: Any) -> Any:
    if isinstance(x0, str):
        if x0 != "bream":
            raise ValueError(f"x0 must be 'bream' or a 20-vector, got {x0!r}")
        return x0
    vec = as_real_array(x0, name="x0").ravel()
    if vec.size < 1 or not np.isfinite(vec).all():
        raise ValueError(f"x0 must be 'bream' or a finite vector, got {x0!r}")
    return [float(v) for v in vec]


@dataclass(frozen=True)
class CMAConfig(TuningConfig):
    """Every setting of a CMA-ES run: the shared ones (:class:`optimizers.tuning.TuningConfig`,
    with CMA-ES's defaults) plus

    Attributes:
        sigma0: initial step size, in weight units.
        x0: the start point: ``"bream"`` or a 20-vector in ``[0, 1]``.
    """

    generations: int = 100
    population: int = 16
    eval_seeds: int = 8
    objective: Any = "dominance"
    sigma0: float = 0.05
    x0: Any = "bream"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_options(self.population, sigma0=self.sigma0)
        object.__setattr__(self, "x0", _check_x0(self.x0))

    @property
    def start(self) -> np.ndarray:
        return np.array(BREAM if isinstance(self.x0, str) else self.x0, dtype=np.float64)

    def run_config(self) -> RunConfig:
        """This run as the tuning loop's :class:`~optimizers.tuning.RunConfig`."""
        return RunConfig(method="cma", options={"sigma0": self.sigma0, "x0": self.x0}, **self.shared())




#: Outcome of :func:`run_cma` / :func:`resume_cma` (the loop's result).
CMAResult = TuneResult


def check_options(population: int, *, sigma0: float) -> None:
    if population < 2:
        raise ValueError(f"population must be an int >= 2 for CMA-ES, got {population}")
    if not 0.0 < check_number("sigma0", sigma0, 0.0) <= 1.0:
        raise ValueError(f"sigma0 must be in (0, 1] (weight units), got {sigma0!r}")


class CMAStrategy:
    """``cma.CMAEvolutionStrategy`` as the loop's ask/tell strategy, with the box as bounds."""

    def __init__(self, dim: int, bounds: np.ndarray, rng: Any, *, population: int, generations: int, seed: int,
                 x0: Any = None, sigma0: float = 0.05):
        cma = require_cma()
        check_options(population, sigma0=sigma0)
        start = np.array(BREAM if x0 is None or isinstance(_check_x0(x0), str) else x0, dtype=np.float64)
        self.lower, self.upper = np.asarray(bounds, dtype=np.float64)[:, 0], np.asarray(bounds, dtype=np.float64)[:, 1]
        if start.shape != (dim,) or (start < self.lower).any() or (start > self.upper).any():
            raise ValueError(f"x0 must be a vector of {dim} values within the bounds, got {start.tolist()}")
        # cma takes seed 0 to mean "from the clock": shift by one so every run seed is reproducible.
        opts = {"popsize": population, "bounds": [self.lower.tolist(), self.upper.tolist()], "seed": seed + 1,
                "verbose": -9, "maxiter": generations + 1, "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0,
                "tolstagnation": 10**9, "tolflatfitness": 10**9}
        self.es = cma.CMAEvolutionStrategy(start.tolist(), sigma0, opts)

    def ask(self) -> np.ndarray:
        # cma's bound handling returns points on or inside the box; clip the last ulp of rounding.
        return np.clip(np.array(self.es.ask(), dtype=np.float64), self.lower, self.upper)

    def tell(self, candidates: np.ndarray, scores: np.ndarray) -> None:
        self.es.tell(list(np.asarray(candidates, dtype=np.float64)), np.asarray(scores, dtype=np.float64).tolist())

    def record(self) -> dict[str, Any]:
        return {"sigma": float(self.es.sigma)}


def cma_factory(dim: int, bounds: np.ndarray, rng: Any, *, population: int, generations: int, seed: int,
                x0: Any = None, sigma0: float = 0.05) -> CMAStrategy:
    """The ``cma`` tuner (options: ``sigma0``, ``x0``: ``"bream"`` or a vector)."""
    return CMAStrategy(dim, bounds, rng, population=population, generations=generations, seed=seed, x0=x0,
                       sigma0=sigma0)


def run_cma(config: CMAConfig, out_dir: str | os.PathLike, *, progress: bool = True,
            command: str | None = None) -> CMAResult:
    """Run CMA-ES from scratch through :func:`optimizers.tuning.tune` (``out_dir`` must not hold a run)."""
    if not isinstance(config, CMAConfig):
        raise TypeError(f"config must be a CMAConfig, got {type(config).__name__}")
    require_cma()
    return run_tuning(config.run_config(), out_dir, progress=progress, command=command)


def resume_cma(out_dir: str | os.PathLike, *, progress: bool = True, command: str | None = None,
               **machine: Any) -> CMAResult:
    """Continue a killed CMA-ES run (the loop's resume; ``machine``: workers, backend, ray_address)."""
    return resume_tuning(out_dir, progress=progress, command=command, **machine)


def is_cma_run(out_dir: str | os.PathLike) -> bool:
    """Whether ``out_dir`` holds a CMA-ES run."""
    import json
    from pathlib import Path

    if not is_run(out_dir):
        return False
    return json.loads((Path(out_dir) / "run.json").read_text()).get("method") == "cma"


register_tuner("cma", cma_factory, description="CMA-ES from BREAM (pip install cma)",
               defaults={"generations": 100, "population": 16, "eval_seeds": 8, "objective": "dominance"})

__all__ = ["CMAConfig", "CMAResult", "CMAStrategy", "INSTALL_HINT", "cma_factory", "is_cma_run", "require_cma",
           "resume_cma", "run_cma"]
