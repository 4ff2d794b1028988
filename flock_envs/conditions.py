"""Mixed conditions: one evaluation over several scenario families, swarm sizes and platforms.

Rules that must carry over are judged on many conditions at once. A :class:`Conditions` is a
list of :class:`Condition` cells (a scenario, a swarm size, a platform and SimConfig fields),
each optionally with *ranges*: realism options drawn anew for every layout, uniformly in
``[low, high]``, from the layout's own seed (so every candidate meets the same draws: common
random numbers still hold). :func:`evaluate_conditions` flies every vector in every cell and
the reference rules (BREAM by default) beside them under the very same conditions.

Example:
    >>> mix = Conditions.grid(scenarios=("tunnel", "random"), sizes=(20, 100),
    ...                       platforms=(None, "outdoor_drone"), ranges={"comm_delay": (0.0, 0.4)})
    >>> res = evaluate_conditions(vectors, mix, seeds=range(4), model="gflock-brake")
    >>> res.metric("death_rate")        # (P, cells) seed means
"""

from __future__ import annotations

import dataclasses
import itertools
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .evaluate import Evaluation, evaluate, resolve_seeds
from .models import RuleModel, get_rule_model
from .params import SimConfig, check_int
from .platforms import get_platform
from .rulesets import BREAM
from .scenarios import ScenarioSpec, scenario_label

#: Realism options a :class:`Condition` may draw per layout (the SimConfig fields of the world).
RANGED_FIELDS = ("position_noise", "velocity_noise", "latency", "comm_delay", "sense_period", "comm_range",
                 "packet_loss", "accel_noise", "wind_speed", "wind_angle", "wind_gust", "relaxation_time",
                 "failure_rate")


@dataclass(frozen=True)
class Condition:
    """One cell of a mixed evaluation.

    Attributes:
        scenario: a registered name, a Scenario or a builder (as ``evaluate`` takes).
        n_agents: robots per episode.
        platform: a platform name (``flock_envs.platforms.PLATFORMS``) or None (ideal robots).
        config: further ``SimConfig`` fields, over the platform's values.
        ranges: ``{realism field: (low, high)}`` drawn per layout from its seed, over both.
    """

    scenario: ScenarioSpec = "tunnel"
    n_agents: int = 20
    platform: str | None = None
    config: Mapping[str, Any] = field(default_factory=dict)
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_agents", check_int("n_agents", self.n_agents, 1))
        if self.platform is not None:
            get_platform(self.platform)
        object.__setattr__(self, "config", dict(self.config))
        ranges = {}
        for key, bounds in dict(self.ranges).items():
            if key not in RANGED_FIELDS:
                raise ValueError(f"ranges: {key!r} is not a realism option; allowed: {list(RANGED_FIELDS)}")
            try:
                low, high = (float(b) for b in bounds)
            except (TypeError, ValueError):
                raise ValueError(f"ranges[{key!r}] must be (low, high), got {bounds!r}") from None
            if not low <= high:
                raise ValueError(f"ranges[{key!r}] = ({low}, {high}): low must be <= high")
            for value in (low, high):  # both ends within the field's bounds
                SimConfig.from_kwargs(platform=self.platform, **{**self.config, key: value})
            ranges[key] = (low, high)
        object.__setattr__(self, "ranges", ranges)
        SimConfig.from_kwargs(platform=self.platform, **self.config)

    @property
    def label(self) -> str:
        """``"tunnel n=20 outdoor_drone"``-style name of the cell."""
        extra = " ".join(f"{k}={v:g}" for k, v in self.config.items())
        ranged = " ".join(f"{k}~[{lo:g},{hi:g}]" for k, (lo, hi) in self.ranges.items())
        return " ".join(x for x in (scenario_label(self.scenario), f"n={self.n_agents}",
                                    self.platform or "ideal", extra, ranged) if x)

    def fields(self, seed: int, cell: int) -> dict[str, Any]:
        """The SimConfig keywords of layout ``seed`` in this cell (``cell``: its index, a stream of the draw)."""
        out: dict[str, Any] = {"platform": self.platform, **self.config}
        if self.ranges:
            # its own stream per field name, so adding a range does not move the others' draws
            for key, (low, high) in self.ranges.items():
                rng = np.random.default_rng([seed, cell, zlib.crc32(key.encode())])
                out[key] = float(low + (high - low) * rng.random())
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"scenario": scenario_label(self.scenario), "n_agents": self.n_agents, "platform": self.platform,
                "config": dict(self.config), "ranges": {k: list(v) for k, v in self.ranges.items()}}


@dataclass(frozen=True)
class Conditions:
    """The cells of a mixed evaluation (see the module docstring)."""

    cells: tuple[Condition, ...]

    def __post_init__(self) -> None:
        cells = tuple(self.cells)
        if not cells:
            raise ValueError("Conditions needs at least one cell")
        for c in cells:
            if not isinstance(c, Condition):
                raise TypeError(f"Conditions cells must be Condition objects, got {type(c).__name__}")
        object.__setattr__(self, "cells", cells)

    @classmethod
    def grid(cls, scenarios: Sequence[ScenarioSpec] = ("tunnel",), sizes: Sequence[int] = (20,),
             platforms: Sequence[str | None] = (None,), config: Mapping[str, Any] | None = None,
             ranges: Mapping[str, tuple[float, float]] | None = None) -> "Conditions":
        """Every combination of ``scenarios x sizes x platforms``, with the same ``config`` and ``ranges``."""
        return cls(tuple(Condition(s, n, p, dict(config or {}), dict(ranges or {}))
                         for s, n, p in itertools.product(scenarios, sizes, platforms)))

    @property
    def labels(self) -> list[str]:
        return [c.label for c in self.cells]

    def to_dict(self) -> list[dict[str, Any]]:
        return [c.to_dict() for c in self.cells]


@dataclass
class ConditionsResult:
    """What :func:`evaluate_conditions` returns: one :class:`~flock_envs.evaluate.Evaluation` per cell.

    Row ``p < P`` of every cell is candidate ``p``; the last row is the reference (when one was
    flown). ``per_seed`` metrics of a cell are ``(P [+1], S)``.
    """

    conditions: Conditions
    seeds: tuple[int, ...]
    cells: list[dict[str, np.ndarray]]  # per cell: metric -> (rows, S)
    has_reference: bool

    def metric(self, name: str, reference: bool = False) -> np.ndarray:
        """``(P, cells)`` seed means of one metric (``reference=True``: the reference's ``(cells,)``)."""
        table = np.stack([c[name].mean(axis=1) for c in self.cells], axis=1)
        if reference:
            if not self.has_reference:
                raise ValueError("no reference was flown")
            return table[-1]
        return table[:-1] if self.has_reference else table


def evaluate_conditions(vectors: Any, conditions: Conditions | Condition | Iterable[Condition], *,
                        seeds: int | Iterable[int] | None = None, model: str | RuleModel | None = None,
                        reference: Any = BREAM, **config: Any) -> ConditionsResult:
    """Fly every vector of ``model`` in every cell on the same layout seeds, and the reference beside them.

    Args:
        vectors: ``(P, model.dim)`` (or one vector).
        conditions: the cells.
        seeds: layout seeds (an int k: ``range(k)``).
        model: the rule model of ``vectors`` (default the paper's).
        reference: a 20-vector of the paper's model flown under the same conditions (as the
            model's vector with its own parameters at their defaults, which is the paper's model
            for the shipped models), or None.
        **config: SimConfig fields for every cell (under each cell's own).

    Returns:
        A :class:`ConditionsResult`.
    """
    if isinstance(conditions, Condition):
        conditions = Conditions((conditions,))
    elif not isinstance(conditions, Conditions):
        conditions = Conditions(tuple(conditions))
    m = get_rule_model(model)
    rows = m.validate(vectors)
    if reference is not None:
        ref = m.embed(reference) if not m.is_paper else m.validate(reference)
        rows = np.vstack([rows, ref])
    seed_list = resolve_seeds(seeds)
    out = []
    for k, cell in enumerate(conditions.cells):
        if cell.ranges:  # every layout its own draw: one batch per seed
            parts = [evaluate(rows, model=m, scenario=cell.scenario, n_agents=cell.n_agents, seeds=[s],
                              **{**config, **cell.fields(s, k)}) for s in seed_list]
            out.append({name: np.concatenate([p.per_seed[name] for p in parts], axis=1) for name in parts[0].per_seed})
        else:
            res: Evaluation = evaluate(rows, model=m, scenario=cell.scenario, n_agents=cell.n_agents,
                                       seeds=seed_list, **{**config, **cell.fields(0, k)})
            out.append(dict(res.per_seed))
    return ConditionsResult(conditions, seed_list, out, reference is not None)


def conditions_from_dicts(items: Iterable[Mapping[str, Any]]) -> Conditions:
    """Inverse of :meth:`Conditions.to_dict` (a run file's record)."""
    cells = []
    for d in items:
        known = {f.name for f in dataclasses.fields(Condition)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"condition: unknown key(s) {unknown}; known: {sorted(known)}")
        fields = dict(d)
        fields["ranges"] = {key: tuple(bounds) for key, bounds in dict(fields.get("ranges", {})).items()}
        cells.append(Condition(**fields))
    return Conditions(tuple(cells))


#: The layout seed sets of the evidence (disjoint from each other and from training's 0..K-1):
#: validation from VALIDATION_FIRST (every design choice), the sealed test TEST_SEEDS (the reports).
VALIDATION_FIRST = 2000
MAX_VALIDATION = 1000  # so that validation never reaches the sealed test's layouts
VALIDATION_SEEDS = tuple(range(VALIDATION_FIRST, VALIDATION_FIRST + 10))  # the scripts' default
TEST_SEEDS = tuple(range(3000, 3030))


def validation_seeds(k: int) -> tuple[int, ...]:
    """The first ``k`` validation layouts, ``2000..2000+k-1``; ``k`` outside ``[1, 1000]`` is refused
    (``ValueError``: "must be in [1, 1000], got k")."""
    if not 1 <= k <= MAX_VALIDATION:
        raise ValueError(f"must be in [1, {MAX_VALIDATION}], got {k}")
    return tuple(range(VALIDATION_FIRST, VALIDATION_FIRST + k))


#: Issue 16's targets per platform (None: ideal robots): (largest death rate, smallest arrival rate).
TARGETS: dict[str | None, tuple[float, float]] = {
    None: (0.01, 0.95), "indoor_quadrotor": (0.01, 0.95), "ground_robot": (0.01, 0.95),
    "outdoor_drone": (0.01, 0.95), "robotsim_like": (0.10, 0.0)}
#: The 16 cells those targets are met in: the paper's map and ``random`` maps, 20 and 100 robots,
#: ideal robots and each platform but ``robotsim_like`` (whose own target is reported apart).
TARGET_CELLS = Conditions(tuple(Condition(scenario, n, platform) for scenario in ("tunnel", "random")
                                for n in (20, 100) for platform in (None, "indoor_quadrotor", "ground_robot",
                                                                     "outdoor_drone")))


def targets_met(result: ConditionsResult) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate, how many cells meet their platform's :data:`TARGETS` (``(P,)`` ints) and the
    mean death rate over the cells (``(P,)``): the order in which the evidence compares rule sets."""
    unknown = sorted({str(c.platform) for c in result.conditions.cells if c.platform not in TARGETS})
    if unknown:
        raise ValueError(f"targets_met: no target for platform(s) {unknown}; targets exist for "
                         f"{[p or 'ideal' for p in TARGETS]}")
    deaths, arrivals = result.metric("death_rate"), result.metric("arrival_rate")
    limits = np.array([TARGETS[cell.platform] for cell in result.conditions.cells])  # (cells, 2)
    met = (deaths <= limits[:, 0]) & (arrivals >= limits[:, 1])
    return met.sum(axis=1), deaths.mean(axis=1)


def target_rates(vector: Any, seeds: Iterable[int], *, model: str | RuleModel | None = None,
                 **config: Any) -> dict[str, Any]:
    """One vector of ``model`` flown in the :data:`TARGET_CELLS` on the layouts ``seeds``: the targets
    met, the mean death rate and each cell's death and arrival rates (plain numbers, for a record)."""
    res = evaluate_conditions(np.asarray(vector)[None], TARGET_CELLS, seeds=seeds, model=model, reference=None,
                              **config)
    met, mean_deaths = targets_met(res)
    return {"met": int(met[0]), "mean_death_rate": float(mean_deaths[0]),
            "death_rate": [float(d) for d in res.metric("death_rate")[0]],
            "arrival_rate": [float(a) for a in res.metric("arrival_rate")[0]]}


#: The metrics :func:`carry_over_score` compares with the reference, besides deaths and arrivals.
QUALITY_METRICS = ("aggregation", "anisotropy", "average_time", "uniformity")


def carry_over_score(result: ConditionsResult, *, death_weight: float = 10.0, arrival_weight: float = 5.0,
                     quality_weight: float = 0.25, death_target: float = 0.0,
                     excess_weight: float = 0.0) -> np.ndarray:
    """How well each candidate carries over (smaller is better): ``(P,)``, the mean over cells of

    ``death_weight * death_rate + excess_weight * max(0, death_rate - death_target)
    + arrival_weight * (1 - arrival_rate) + quality_weight * mean_m log(candidate_m / reference_m)``
    over :data:`QUALITY_METRICS`,

    the reference flown under the same conditions (so the last term is 0 for rules as good as
    BREAM, negative for better ones). Deaths and arrivals dominate: a rule set must first keep
    its robots, then fly a better swarm than the expert model. ``excess_weight`` (0: off) makes
    each cell's deaths above ``death_target`` (a rate, e.g. 0.01 for issue 16's 1 %) cost that
    much more, so that no cell's target is traded for a more compact swarm in the others.
    """
    if not result.has_reference:
        raise ValueError("carry_over_score needs the reference flown beside the candidates")
    if not (0.0 <= death_target <= 1.0) or not (0.0 <= excess_weight < np.inf):
        raise ValueError(f"carry_over_score: death_target must be in [0, 1] and excess_weight finite and >= 0, "
                         f"got {death_target!r} and {excess_weight!r}")
    deaths = result.metric("death_rate")
    score = (death_weight * deaths + excess_weight * np.maximum(0.0, deaths - death_target)
             + arrival_weight * (1.0 - result.metric("arrival_rate")))
    eps = 1e-9
    quality = np.mean([np.log((result.metric(m) + eps) / (result.metric(m, reference=True) + eps))
                       for m in QUALITY_METRICS], axis=0)
    return (score + quality_weight * quality).mean(axis=1)
