"""Population evaluators: one batch of weight vectors x common seeds -> metrics.

Both evaluators go through :func:`flock_envs.evaluate` (the one physics kernel).
:class:`InProcessEvaluator` flies the whole batch at once (the numba kernels are
already parallel over episodes); :class:`PoolEvaluator` splits the rows over worker
processes, for machines with more cores than one process keeps busy. Episodes of a
batch are independent, so both give the same numbers.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from flock_envs import evaluate
from flock_envs.params import SimConfig, check_int, validate_weights
from flock_envs.scenarios import SCENARIOS


@dataclass(frozen=True)
class BatchResult:
    """Metrics of ``P`` weight vectors on ``S`` common seeds."""

    metrics: dict[str, np.ndarray]  # name -> (P,) seed means
    per_seed: dict[str, np.ndarray]  # name -> (P, S)
    seeds: tuple[int, ...]

    @property
    def fitness(self) -> np.ndarray:
        return self.metrics["fitness"]


@dataclass(frozen=True)
class EpisodeSpec:
    """The episode setting every evaluation of a run shares."""

    scenario: str = "tunnel"
    n_agents: int = 20
    config: Mapping[str, Any] = field(default_factory=dict)  # SimConfig keyword arguments

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose from {sorted(SCENARIOS)}")
        check_int("n_agents", self.n_agents, 1)
        SimConfig.from_kwargs(**self.config)  # unknown keys / bad values fail here, not in a worker
        object.__setattr__(self, "config", dict(self.config))


def _evaluate_rows(spec: EpisodeSpec, weights: np.ndarray, seeds: Sequence[int]) -> BatchResult:
    ev = evaluate(weights, scenario=spec.scenario, n_agents=spec.n_agents, seeds=list(seeds), **spec.config)
    return BatchResult(metrics=ev.metrics, per_seed=ev.per_seed, seeds=ev.seeds)


class InProcessEvaluator:
    """Evaluate a whole population in one batched simulation in this process."""

    def __init__(self, spec: EpisodeSpec):
        self.spec = spec

    def __call__(self, weights: Any, seeds: Sequence[int]) -> BatchResult:
        return _evaluate_rows(self.spec, validate_weights(weights, name="population"), seeds)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _init_worker(threads: int) -> None:
    # Each worker gets its share of the cores, so the pool does not oversubscribe them.
    import numba

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


class PoolEvaluator(InProcessEvaluator):
    """Split each population over ``workers`` processes (one batched call per worker).

    Workers are started with ``spawn`` (safe next to numba's and tqdm's threads) once,
    and reused for every generation; :meth:`close` shuts them down. As with any
    ``spawn`` pool, a script that uses it must guard its entry point with
    ``if __name__ == "__main__":`` (the ``gflock`` CLI does). On a machine whose cores
    one process already keeps busy (the numba kernels are parallel) it brings nothing.
    """

    def __init__(self, spec: EpisodeSpec, workers: int):
        super().__init__(spec)
        if workers < 2:
            raise ValueError(f"PoolEvaluator needs workers >= 2, got {workers}")
        self.workers = workers
        threads = max(1, (os.cpu_count() or 1) // workers)
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_init_worker, initargs=(threads,))

    def __call__(self, weights: Any, seeds: Sequence[int]) -> BatchResult:
        w = validate_weights(weights, name="population")
        chunks = [c for c in np.array_split(w, min(self.workers, len(w))) if len(c)]
        parts = list(self._pool.map(_evaluate_rows, [self.spec] * len(chunks), chunks, [tuple(seeds)] * len(chunks)))
        return BatchResult(metrics={k: np.concatenate([p.metrics[k] for p in parts]) for k in parts[0].metrics},
                           per_seed={k: np.concatenate([p.per_seed[k] for p in parts]) for k in parts[0].per_seed},
                           seeds=parts[0].seeds)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_evaluator(spec: EpisodeSpec, workers: int = 1) -> InProcessEvaluator:
    """In-process for ``workers == 1``, else a :class:`PoolEvaluator`."""
    check_int("workers", workers, 1)
    return InProcessEvaluator(spec) if workers == 1 else PoolEvaluator(spec, int(workers))
