"""Population evaluators: one batch of weight vectors x common seeds -> metrics and objective.

An :class:`EpisodeSpec` (scenario, sizes, config, fitness, objective) says what to fly;
an evaluator flies a population (plus the objective's reference rule set, on the same
layouts) at every size and returns a :class:`BatchResult` with the objective applied.
Both evaluators go through :func:`flock_envs.evaluate` (the one physics kernel).
:class:`InProcessEvaluator` flies the whole batch at once (the numba kernels are
already parallel over episodes); :class:`PoolEvaluator` splits the rows over worker
processes, for machines with more cores than one process keeps busy;
:class:`RayEvaluator` splits them the same way over long-lived Ray actors, on this
machine or a cluster (``pip install "flock-envs[ray]"``). Episodes of a batch are
independent, so all of them give the same numbers.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from flock_envs import evaluate
from flock_envs.metrics import Fitness
from flock_envs.models import get_rule_model
from flock_envs.params import SimConfig, check_int, check_number
from flock_envs.scenarios import SCENARIOS, resolve_scenario, scenario_label

#: The scenarios every process knows by name (the package registers them on import).
BUILT_IN_SCENARIOS = frozenset(SCENARIOS)

from .objectives import SizeScores, describe, make_objective, score


@dataclass(frozen=True)
class EpisodeSpec:
    """The episode setting every evaluation of a run shares, carried to every worker and report.

    Attributes:
        scenario: scenario name (``flock_envs.SCENARIOS``) or a scenario object.
        sizes: swarm sizes; every candidate flies every size on the same layouts.
        config: :class:`flock_envs.SimConfig` keyword arguments.
        sim: the :class:`flock_envs.SimConfig` of ``config`` when the caller validated it already
            (else built here, once).
        fitness: the episode fitness (default :class:`flock_envs.ProductFitness`).
        objective: what the tuner minimises (:mod:`optimizers.objectives`; a name,
            an objective object or a callable).
        model: the rule model of the flown vectors (``flock_envs.models``; default the paper's);
            the objective's reference (BREAM) flies as that model with its own parameters at
            their defaults.
    """

    scenario: Any = "tunnel"
    sizes: Any = (20,)
    config: Mapping[str, Any] = field(default_factory=dict)
    fitness: Fitness | None = None
    objective: Any = "fitness"
    sim: SimConfig | None = field(default=None, compare=False, repr=False)
    model: Any = "gflock"

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", get_rule_model(self.model))
        # The SimConfig, validated once (a run config passes the one it validated as ``sim``).
        if self.sim is None:
            object.__setattr__(self, "sim", SimConfig.from_kwargs(**self.config))
        # A name, a Scenario or a builder: fail here, not in a worker (resolving builds layout 0).
        resolve_scenario(self.scenario, 1, self.sim)
        if isinstance(self.scenario, str) and self.scenario not in BUILT_IN_SCENARIOS:
            # A name the user registered in this process: carry the builder itself, so that spawned
            # workers (which never ran the registration) fly it too; files still show the name.
            object.__setattr__(self, "scenario", SCENARIOS[self.scenario])
        sizes = (self.sizes,) if isinstance(self.sizes, (int, np.integer)) else tuple(self.sizes)
        if not sizes:
            raise ValueError("sizes must name at least one swarm size")
        sizes = tuple(check_int("n_agents", n, 1) for n in sizes)
        if len(set(sizes)) != len(sizes):
            raise ValueError(f"sizes must be distinct, got {list(sizes)}")
        object.__setattr__(self, "sizes", sizes)
        object.__setattr__(self, "config", dict(self.config))
        object.__setattr__(self, "objective", make_objective(self.objective))

    @property
    def n_agents(self) -> int:
        """The one swarm size of a single-size spec."""
        if len(self.sizes) != 1:
            raise ValueError(f"this spec flies several sizes {list(self.sizes)}; use .sizes")
        return self.sizes[0]

    @property
    def scenario_name(self) -> str:
        """The scenario's name, or a file-name label of a Scenario / builder."""
        return scenario_label(self.scenario)

    @property
    def label(self) -> str:
        """``"tunnel n=20"`` or ``"tunnel n=20+60+100"`` (progress bars, reports)."""
        return f"{self.scenario_name} n={'+'.join(map(str, self.sizes))}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (run records; the fitness by its parameters)."""
        fit = self.fitness
        return {"scenario": self.scenario_name, "sizes": list(self.sizes), "config": dict(self.config),
                "fitness": None if fit is None else {"type": type(fit).__name__,
                                                      **(asdict(fit) if is_dataclass(fit) else {})},
                "objective": describe(self.objective), "model": self.model.name}


@dataclass(frozen=True)
class BatchResult:
    """Metrics of ``P`` weight vectors on ``S`` common seeds at every size of a spec, and their objective."""

    objective: np.ndarray  # (P,) the spec's objective, smaller is better
    per_size: dict[int, dict[str, np.ndarray]]  # n_agents -> metric -> (P, S)
    reference: dict[int, dict[str, np.ndarray]] | None  # n_agents -> metric -> (S,), the objective's reference
    seeds: tuple[int, ...]

    @property
    def metrics(self) -> dict[str, np.ndarray]:
        """metric -> (P,): mean over the sizes of the seed means."""
        per = list(self.per_size.values())
        return {k: np.mean([p[k].mean(axis=1) for p in per], axis=0) for k in per[0]}

    @property
    def fitness(self) -> np.ndarray:  # (P,) mean over sizes of the seed-mean fitness
        return self.metrics["fitness"]

    @property
    def per_seed(self) -> dict[str, np.ndarray]:
        """metric -> (P, S) of a single-size batch."""
        if len(self.per_size) != 1:
            raise ValueError(f"several sizes {list(self.per_size)}: use .per_size")
        return next(iter(self.per_size.values()))

    def size_scores(self) -> list[SizeScores]:
        """What the objective saw: one :class:`~optimizers.objectives.SizeScores` per size."""
        return [SizeScores(n, m, None if self.reference is None else self.reference[n]) for n, m in self.per_size.items()]

    def metrics_of(self, p: int) -> dict[str, Any]:
        """Candidate ``p``'s seed-mean metrics, per size when there are several (history records)."""
        if len(self.per_size) == 1:
            return {k: float(v[p].mean()) for k, v in self.per_seed.items()}
        return {f"n{n}": {k: float(v[p].mean()) for k, v in m.items()} for n, m in self.per_size.items()}


def fly_rows(spec: EpisodeSpec, weights: np.ndarray, seeds: Sequence[int]) -> dict[int, dict[str, np.ndarray]]:
    """Per-seed metrics ``{n: {metric: (P, S)}}`` of every row at every size of ``spec``."""
    out = {}
    for n in spec.sizes:
        ev = evaluate(weights, model=spec.model, scenario=spec.scenario, n_agents=n, seeds=list(seeds),
                      fitness=spec.fitness, **spec.config)
        out[n] = ev.per_seed
    return out


def score_rows(spec: EpisodeSpec, flown: Mapping[int, Mapping[str, np.ndarray]], n_candidates: int,
               seeds: Sequence[int]) -> BatchResult:
    """Split off the reference row (the last one, if the objective has one) and apply the objective."""
    has_ref = spec.objective.reference is not None
    cand = {n: {k: v[:n_candidates] for k, v in m.items()} for n, m in flown.items()}
    ref = {n: {k: v[n_candidates] for k, v in m.items()} for n, m in flown.items()} if has_ref else None
    sizes = [SizeScores(n, cand[n], None if ref is None else ref[n]) for n in spec.sizes]
    return BatchResult(objective=score(spec.objective, sizes), per_size=cand, reference=ref, seeds=tuple(seeds))


def population_rows(spec: EpisodeSpec, weights: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """The validated ``(P, dim)`` population of ``spec``'s rule model and its objective's reference row (or None)."""
    w = spec.model.validate(weights, name="population")
    ref = spec.objective.reference
    if ref is not None and not spec.model.is_paper and np.size(ref) != spec.model.dim:
        ref = spec.model.embed(ref)[0]  # BREAM as the model, its own terms off
    return w, ref


class InProcessEvaluator:
    """Evaluate a whole population in one batched simulation in this process."""

    def __init__(self, spec: EpisodeSpec):
        self.spec = spec

    def __call__(self, weights: Any, seeds: Sequence[int]) -> BatchResult:
        """Fly ``weights (P, 20)`` (plus the objective's reference) on ``seeds`` at every size."""
        w, ref = population_rows(self.spec, weights)
        rows = w if ref is None else np.vstack([w, ref])
        return score_rows(self.spec, self.fly(rows, tuple(int(s) for s in seeds)), len(w), seeds)

    def fly(self, rows: np.ndarray, seeds: tuple[int, ...]) -> dict[int, dict[str, np.ndarray]]:
        """Per-seed metrics of ``rows`` at every size (this process, one batch per size)."""
        return fly_rows(self.spec, rows, seeds)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def exit_with_parent(parent_pid: int) -> None:
    """Make this (worker) process end when ``parent_pid`` dies, even by SIGKILL.

    On Linux the kernel delivers SIGKILL on the parent's death (``prctl(PR_SET_PDEATHSIG)``);
    everywhere a daemon thread also checks once a second that the parent is still ours. So a
    killed run leaves no worker behind, and with them gone the pool's resource tracker sees
    its pipe close and ends too.
    """
    import signal
    import threading
    import time

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init_worker(threads: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        exit_with_parent(parent_pid)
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
                                         initializer=_init_worker, initargs=(threads, os.getpid()))

    def fly(self, rows: np.ndarray, seeds: tuple[int, ...]) -> dict[int, dict[str, np.ndarray]]:
        chunks = split_rows(rows, self.workers)
        parts = list(self._pool.map(fly_rows, [self.spec] * len(chunks), chunks, [seeds] * len(chunks)))
        return join_parts(self.spec, parts)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def split_rows(rows: np.ndarray, parts: int) -> list[np.ndarray]:
    """The row split of the parallel evaluators: at most ``parts`` non-empty, consecutive chunks."""
    return [c for c in np.array_split(rows, min(parts, len(rows))) if len(c)]


def join_parts(spec: EpisodeSpec, parts: Sequence[Mapping[int, Mapping[str, np.ndarray]]]
               ) -> dict[int, dict[str, np.ndarray]]:
    """The chunks' per-seed metrics, concatenated back in row order."""
    return {n: {k: np.concatenate([p[n][k] for p in parts]) for k in parts[0][n]} for n in spec.sizes}


#: The evaluation backends of :func:`make_evaluator` (``gflock optimize --backend``).
BACKENDS = ("local", "ray")
RAY_HINT = 'pip install "flock-envs[ray]"'


def import_ray():
    """Ray, or an ``ImportError`` that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ImportError(f"the Ray backend needs Ray, which is not installed: {RAY_HINT}") from None
    return ray


class _FlyActor:
    """A Ray actor: keeps one process (its compiled kernels loaded) and flies sub-batches of rows."""

    def __init__(self, spec: EpisodeSpec, threads: int):
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        self.spec = spec

    def warm(self) -> int:
        """Load (or compile) the kernels with a two-robot, five-step episode; returns the pid."""
        from flock_envs import BREAM

        evaluate(BREAM, scenario="tunnel", n_agents=2, seeds=[0], time_limit=1.0)
        return os.getpid()

    def fly(self, rows: np.ndarray, seeds: tuple[int, ...]) -> dict[int, dict[str, np.ndarray]]:
        return fly_rows(self.spec, rows, seeds)


class RayEvaluator(InProcessEvaluator):
    """Split each population over ``num_actors`` long-lived Ray actors (one sub-batch per actor).

    The rows are split as :class:`PoolEvaluator` splits them and each actor flies its
    sub-batch with :func:`fly_rows`, so the numbers are those of
    :class:`InProcessEvaluator`; the objective is applied once, here. The actors live
    as long as the evaluator (their kernels stay loaded from one generation to the
    next). An actor that dies (a lost node, ``ray.kill``) is replaced and its
    sub-batch flown again, so the call still returns the same result; after
    ``max_restarts`` replacements within one call it gives up with ``RuntimeError``.

    Args:
        spec: what every candidate flies.
        address: the Ray cluster to join (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``);
            ``None`` joins the Ray instance this process already started, or starts a
            local one (stopped again by :meth:`close`).
        num_actors: actors (and sub-batches per generation), >= 1.
        cpus_per_actor: CPUs each actor reserves, and its numba thread count.
        max_restarts: replacements of lost actors allowed within one call.
        start_timeout_s: how long the actors may take to start and load the kernels.

    Raises:
        ImportError: Ray is not installed (the message says ``pip install "flock-envs[ray]"``).
    """

    def __init__(self, spec: EpisodeSpec, address: str | None = None, num_actors: int = 2,
                 cpus_per_actor: int = 1, max_restarts: int = 3, start_timeout_s: float = 300.0):
        super().__init__(spec)
        self.num_actors = check_int("num_actors", num_actors, 1)
        self.cpus_per_actor = check_int("cpus_per_actor", cpus_per_actor, 1)
        self.max_restarts = check_int("max_restarts", max_restarts, 0)
        start_timeout_s = check_number("start_timeout_s", start_timeout_s, 0.0)
        if address is not None and (not isinstance(address, str) or not address):
            raise ValueError(f"address must be a Ray address such as 'auto' or 'host:6379', got {address!r}")
        ray = self._ray = import_ray()
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            # a local instance quietly (no dashboard); a cluster is joined as it is
            ray.init(address=address, **({"include_dashboard": False} if address is None else {}),
                     log_to_driver=False)
        cpus = ray.cluster_resources().get("CPU", 0)
        if self.num_actors * self.cpus_per_actor > cpus:  # the surplus actors would wait forever
            self.close()
            raise ValueError(f"{self.num_actors} Ray actors x {self.cpus_per_actor} CPU need "
                             f"{self.num_actors * self.cpus_per_actor} CPUs, but the Ray cluster has {cpus:g}; "
                             "use fewer workers or add nodes (ray start --address=...)")
        self._actor_class = ray.remote(_FlyActor).options(num_cpus=self.cpus_per_actor)
        self._spec_ref = ray.put(spec)
        self._actors = [self._new_actor() for _ in range(self.num_actors)]
        self.restarts = 0  # lost actors replaced so far
        try:
            ray.get([a.warm.remote() for a in self._actors], timeout=start_timeout_s)
        except ray.exceptions.GetTimeoutError:
            free = ray.available_resources().get("CPU", 0)
            self.close()
            raise RuntimeError(f"{self.num_actors} Ray actors did not start within {start_timeout_s:g} s; "
                               f"the cluster has {free:g} of {cpus:g} CPUs free (other actors hold the "
                               "rest?)") from None

    def _new_actor(self):
        return self._actor_class.remote(self._spec_ref, self.cpus_per_actor)

    def fly(self, rows: np.ndarray, seeds: tuple[int, ...]) -> dict[int, dict[str, np.ndarray]]:
        ray = self._ray
        lost = ray.exceptions.RayActorError
        chunks = split_rows(rows, self.num_actors)
        parts: list[Any] = [None] * len(chunks)
        pending = {self._actors[i].fly.remote(c, seeds): i for i, c in enumerate(chunks)}
        replaced = 0
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ref)
            try:
                parts[i] = ray.get(ref)
            except lost as exc:
                replaced += 1
                if replaced > self.max_restarts:
                    raise RuntimeError(f"RayEvaluator: {replaced} actors lost within one call "
                                       f"(max_restarts = {self.max_restarts}); last: {exc}") from exc
                self._actors[i] = self._new_actor()
                self.restarts += 1
                pending[self._actors[i].fly.remote(chunks[i], seeds)] = i
        return join_parts(self.spec, parts)

    def close(self) -> None:
        ray = getattr(self, "_ray", None)
        if ray is None:
            return
        for a in getattr(self, "_actors", []):
            ray.kill(a)
        self._actors = []
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._ray = None


def make_evaluator(spec: EpisodeSpec, workers: int = 1, backend: str = "local",
                   address: str | None = None) -> InProcessEvaluator:
    """The evaluator of ``workers`` processes on ``backend``.

    Args:
        spec: what every candidate flies.
        workers: ``"local"``: 1 = in this process, more = a :class:`PoolEvaluator`;
            ``"ray"``: the number of :class:`RayEvaluator` actors.
        backend: ``"local"`` or ``"ray"`` (:data:`BACKENDS`).
        address: the Ray cluster (``"ray"`` only; ``None`` = this machine).
    """
    check_int("workers", workers, 1)
    check_backend(backend, address)
    if backend == "ray":
        return RayEvaluator(spec, address=address, num_actors=int(workers))
    return InProcessEvaluator(spec) if workers == 1 else PoolEvaluator(spec, int(workers))


def check_backend(backend: Any, address: Any) -> str:
    """Validate a backend name and its Ray address (an address only with ``"ray"``)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {list(BACKENDS)}")
    if address is not None:
        if backend != "ray":
            raise ValueError(f"a Ray address ({address!r}) needs backend 'ray', got backend {backend!r}")
        if not isinstance(address, str) or not address:
            raise ValueError(f"the Ray address must be a non-empty string such as 'auto', got {address!r}")
    return backend
