"""Objectives: the number a tuner minimises, computed from the per-layout metrics of a batch.

Every tuner (the GA, CMA-ES, the SB3 tuners, :class:`optimizers.external.BatchObjective`)
flies a batch of candidate rule sets on common start layouts, at one or several swarm
sizes, and hands the per-layout metrics to the run's objective, which returns one number
per candidate (smaller is better). Three objectives ship, and any object with the same
two members works:

* :class:`FitnessObjective` (``"fitness"``): the mean episode fitness F over sizes and
  layouts, the quantity the paper minimises (and what :func:`flock_envs.evaluate` reports);
* :class:`LogFitnessObjective` (``"log_fitness"``): the mean of log F. F spans many
  decades, so its mean is ruled by the worst layout; the mean log is the geometric mean,
  which one bad layout cannot dominate;
* :class:`DominanceObjective` (``"dominance"``): relative to a reference rule set (BREAM by
  default) flown beside the candidates on the very same layouts. For every size n and
  metric k (the paper's six, deaths included) ``r_nk = log((mean cand + floor_k) /
  (mean ref + floor_k))``; the score is ``max r_nk + mean_weight * mean r_nk`` (0.3). It is
  below 0 only if the candidate beats the reference on every metric at every size, so
  the product fitness can no longer trade robots for a compact flock.

An objective has a ``reference`` (a 20-vector flown beside the candidates on the same
layouts, or ``None``) and is called with one :class:`SizeScores` per swarm size. Objects
are plain frozen dataclasses, so they travel to worker processes with the episode spec.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from flock_envs import BREAM, METRIC_NAMES
from flock_envs.params import check_number, validate_weights

from .stats import HIGHER_IS_BETTER


@dataclass(frozen=True)
class SizeScores:
    """What an objective sees of one swarm size: per-layout metrics of the batch."""

    n_agents: int
    candidates: Mapping[str, np.ndarray]  # metric -> (P, S), one column per layout
    reference: Mapping[str, np.ndarray] | None = None  # metric -> (S,), the reference on the same layouts


class Objective(Protocol):
    """A tuning objective: per-size scores of ``P`` candidates -> ``(P,)``, smaller is better."""

    name: str
    reference: np.ndarray | None  # (20,) flown beside the candidates, or None

    def __call__(self, sizes: Sequence[SizeScores]) -> np.ndarray: ...


def _stack(sizes: Sequence[SizeScores], metric: str) -> np.ndarray:
    """``(n_sizes, P, S)`` of one metric (every size flies the same number of layouts)."""
    return np.stack([np.asarray(s.candidates[metric], dtype=np.float64) for s in sizes])


@dataclass(frozen=True)
class FitnessObjective:
    """Mean episode fitness F over every size and layout (the paper's objective)."""

    name: str = "fitness"
    reference: None = None

    def __call__(self, sizes: Sequence[SizeScores]) -> np.ndarray:
        return _stack(sizes, "fitness").mean(axis=(0, 2))


@dataclass(frozen=True)
class LogFitnessObjective:
    """Mean of ``log F`` over every size and layout (the log of the geometric mean of F)."""

    name: str = "log_fitness"
    reference: None = None

    def __call__(self, sizes: Sequence[SizeScores]) -> np.ndarray:
        f = _stack(sizes, "fitness")
        return np.log(np.maximum(f, np.finfo(np.float64).tiny)).mean(axis=(0, 2))


#: Floors of :class:`DominanceObjective` in each metric's unit: they keep the log ratio
#: finite when a mean is 0 and make differences far below a floor count for little.
DOMINANCE_FLOORS: dict[str, float] = {"aggregation": 1e-3, "anisotropy": 1e-3, "average_time": 1e-3,
                                      "uniformity": 1e-3, "fitness": 1e-9, "arrival_rate": 1e-3}
#: Metrics a :class:`DominanceObjective` can weigh: the episode metrics of :func:`flock_envs.evaluate`.
DOMINANCE_METRICS = (*METRIC_NAMES, "arrival_rate", "failure_rate", "collision_rate")


@dataclass(frozen=True)
class DominanceObjective:
    """Beat a reference rule set on every metric, at every size, on the same layouts.

    For size n and metric k: ``r_nk = log((c_nk + floor_k) / (b_nk + floor_k))``, ``c_nk``
    the candidate's and ``b_nk`` the reference's mean over the layouts; for a metric where
    higher is better (:data:`optimizers.stats.HIGHER_IS_BETTER`, the arrival rate) the ratio is
    turned round, ``log((b_nk + floor_k) / (c_nk + floor_k))``, so a lower ``r`` is better for every metric. Score:
    ``max_nk r_nk + mean_weight * mean_nk r_nk``. Negative means better than the reference
    on everything; the max makes the worst metric the one to improve, the small mean term
    keeps improving the others where the max is flat (e.g. both lose nobody).

    Args:
        reference: the rule set to beat (default BREAM), flown beside the candidates.
        metrics: the metrics that count (default the paper's six, deaths included).
        mean_weight: weight of the mean term.
        death_floor: floor of the death rate in robots per layout (divided by n_agents):
            with 0.1, losing nobody against a reference that loses 0.1 robots per layout
            is worth log 2; small floors press hardest on the last deaths.
        floors: floors of the other metrics (default :data:`DOMINANCE_FLOORS`).
        required: per-metric improvement that only counts as "beaten" from there on, as a
            fraction (``{"fitness": 0.9}``: the fitness must be 90 % lower for its ratio to
            reach 0): ``r_nk`` becomes ``log(ratio) - log(1 - required_k)``.
    """

    reference: Any = field(default_factory=lambda: np.array(BREAM))
    metrics: tuple[str, ...] = METRIC_NAMES
    mean_weight: float = 0.3
    death_floor: float = 0.1
    floors: Mapping[str, float] = field(default_factory=lambda: dict(DOMINANCE_FLOORS))
    required: Mapping[str, float] = field(default_factory=dict)
    name: str = "dominance"

    def __post_init__(self) -> None:
        object.__setattr__(self, "reference", validate_weights(self.reference, name="reference")[0])
        self.reference.setflags(write=False)
        object.__setattr__(self, "metrics", tuple(self.metrics))
        if not self.metrics:
            raise ValueError("DominanceObjective needs at least one metric")
        unknown = [k for k in self.metrics if k not in DOMINANCE_METRICS]
        if unknown:
            raise ValueError(f"DominanceObjective: unknown metric(s) {unknown}; choose from {list(DOMINANCE_METRICS)}")
        check_number("mean_weight", self.mean_weight, 0.0)
        check_number("death_floor", self.death_floor, 0.0)
        floors = dict(self.floors)
        for k in self.metrics:
            if k in ("death_rate", "failure_rate", "collision_rate"):  # robots per layout: the death floor
                continue
            if k not in floors:
                raise ValueError(f"DominanceObjective: no floor for metric {k!r}; give floors={{{k!r}: ...}}")
            if check_number(f"floors[{k!r}]", floors[k], 0.0) == 0.0:
                raise ValueError(f"floors[{k!r}] must be > 0 (log of 0), got 0")
        object.__setattr__(self, "floors", floors)
        required = dict(self.required)
        for k, v in required.items():
            if k not in self.metrics:
                raise ValueError(f"required[{k!r}]: not one of the objective's metrics {list(self.metrics)}")
            if not 0.0 <= check_number(f"required[{k!r}]", v, 0.0) < 1.0:
                raise ValueError(f"required[{k!r}] must be a fraction in [0, 1), got {v!r}")
        object.__setattr__(self, "required", required)
        if {"death_rate", "failure_rate", "collision_rate"} & set(self.metrics) and self.death_floor == 0.0:
            raise ValueError("death_floor must be > 0 (log of 0), got 0")

    def ratios(self, sizes: Sequence[SizeScores]) -> np.ndarray:
        """``(n_sizes, n_metrics, P)`` log ratios r_nk of every candidate."""
        out = []
        for s in sizes:
            if s.reference is None:
                raise ValueError("DominanceObjective needs the reference's metrics on the same layouts")
            rows = []
            for k in self.metrics:
                floor = (self.death_floor / s.n_agents if k in ("death_rate", "failure_rate", "collision_rate")
                         else self.floors[k])
                cand = np.asarray(s.candidates[k], dtype=np.float64).mean(axis=1)
                ref = float(np.mean(s.reference[k]))
                ratio = (ref + floor) / (cand + floor) if k in HIGHER_IS_BETTER else (cand + floor) / (ref + floor)
                rows.append(np.log(ratio) - math.log(1.0 - self.required.get(k, 0.0)))
            out.append(rows)
        return np.asarray(out, dtype=np.float64)

    def __call__(self, sizes: Sequence[SizeScores]) -> np.ndarray:
        r = self.ratios(sizes)
        return r.max(axis=(0, 1)) + self.mean_weight * r.mean(axis=(0, 1))


@dataclass(frozen=True)
class CallableObjective:
    """A user's function ``fn(sizes: list[SizeScores]) -> (P,)`` as an objective.

    ``fn`` must be importable by name (a module-level function) to reach worker
    processes; ``reference`` (a 20-vector or None) is flown beside the candidates.
    """

    fn: Callable[[Sequence[SizeScores]], Any]
    name: str = "custom"
    reference: Any = None

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise TypeError(f"CallableObjective needs a callable, got {self.fn!r}")
        if self.reference is not None:
            object.__setattr__(self, "reference", validate_weights(self.reference, name="reference")[0])

    def __call__(self, sizes: Sequence[SizeScores]) -> np.ndarray:
        return self.fn(sizes)


#: The objectives ``gflock optimize --objective NAME`` knows, each with its defaults.
OBJECTIVES: dict[str, Callable[[], Objective]] = {
    "fitness": FitnessObjective, "log_fitness": LogFitnessObjective, "dominance": DominanceObjective}


def make_objective(spec: str | Objective | Callable | None) -> Objective:
    """A name of :data:`OBJECTIVES`, an objective object, or a plain callable -> an objective."""
    if spec is None:
        return FitnessObjective()
    if isinstance(spec, str):
        if spec not in OBJECTIVES:
            raise ValueError(f"unknown objective {spec!r}; choose from {sorted(OBJECTIVES)} "
                             "or pass an object with `name`, `reference` and __call__(sizes)")
        return OBJECTIVES[spec]()
    if hasattr(spec, "reference") and hasattr(spec, "name") and callable(spec):
        return spec
    if callable(spec):
        return CallableObjective(spec, name=getattr(spec, "__name__", "custom"))
    raise TypeError(f"objective must be a name {sorted(OBJECTIVES)}, an objective or a callable, got {spec!r}")


def score(objective: Objective, sizes: Sequence[SizeScores]) -> np.ndarray:
    """Call ``objective`` and check its answer: ``(P,)`` finite floats, or a ValueError naming it."""
    P = int(np.shape(sizes[0].candidates["fitness"])[0])
    try:
        values = np.asarray(objective(sizes), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"objective {objective.name!r} did not return numbers: {exc}") from None
    if values.shape != (P,):
        raise ValueError(f"objective {objective.name!r} returned shape {values.shape}, expected ({P},)")
    bad = ~np.isfinite(values)
    if bad.any():
        p = int(np.argmax(bad))
        raise ValueError(f"objective {objective.name!r} gave candidate {p} the value {float(values[p])!r}; "
                         "expected a finite number")
    return values


def describe(objective: Objective) -> dict[str, Any]:
    """A JSON-ready description of an objective (for run records and reports)."""
    out: dict[str, Any] = {"name": objective.name, "type": type(objective).__name__}
    ref = getattr(objective, "reference", None)
    if ref is not None:
        out["reference"] = [float(x) for x in np.asarray(ref)]
    for key in ("metrics", "mean_weight", "death_floor", "floors", "required"):
        if hasattr(objective, key):
            value = getattr(objective, key)
            out[key] = list(value) if isinstance(value, tuple) else (dict(value) if isinstance(value, Mapping) else value)
    return out


def objective_from_description(desc: Mapping[str, Any]) -> Objective:
    """Rebuild a shipped objective from :func:`describe`'s output (for resume)."""
    kind = desc.get("type")
    if kind == "FitnessObjective":
        return FitnessObjective()
    if kind == "LogFitnessObjective":
        return LogFitnessObjective()
    if kind == "DominanceObjective":
        return DominanceObjective(reference=desc["reference"], metrics=tuple(desc["metrics"]),
                                  mean_weight=desc["mean_weight"], death_floor=desc["death_floor"],
                                  floors=desc["floors"], required=desc.get("required", {}))
    raise ValueError(f"cannot rebuild objective {desc.get('name')!r} ({kind}) from a file: only the shipped "
                     f"objectives {sorted(OBJECTIVES)} can be resumed")


__all__ = ["CallableObjective", "DOMINANCE_FLOORS", "DominanceObjective", "FitnessObjective",
           "LogFitnessObjective", "OBJECTIVES", "Objective", "SizeScores", "describe", "make_objective",
           "objective_from_description", "score"]
