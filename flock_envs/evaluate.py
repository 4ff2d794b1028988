"""The fast path: many weight vectors x many seeds, simulated as one batch."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from .dynamics import SERIES_CHUNK, Simulator, _ensure_cached, memory_estimate
from .metrics import METRIC_NAMES, Fitness, episode_metrics
from .models import RuleModel, get_rule_model
from .params import SimConfig, check_memory
from .realism import episode_keys
from .scenarios import Scenario, ScenarioSpec, _check_n_agents, resolve_layouts
from .state import Series, SwarmState


def seed_count(seeds: int | Iterable[int] | None) -> int | None:
    """The number of seeds a count or ``None`` stands for (without building them), else None."""
    if seeds is None:
        return 1
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"seeds as a count must be >= 1, got {seeds}")
        return int(seeds)
    return None


def resolve_seeds(seeds: int | Iterable[int] | None) -> tuple[int, ...]:
    """``None`` -> (0,); an int k -> (0, ..., k-1); else the given seeds (ints >= 0).

    Raises:
        ValueError: a count below 1, an empty collection, a seed that is not an int >= 0,
            or text (``str``, ``bytes``: ``b"ab"`` is not the seeds 97 and 98).
    """
    count = seed_count(seeds)
    if count is not None:
        return (0,) if seeds is None else tuple(range(count))
    if isinstance(seeds, (str, bytes, bytearray, memoryview)):  # iterating text gives characters or bytes
        shown = seeds[:40] if isinstance(seeds, str) else bytes(seeds[:40])
        raise ValueError(f"seeds must be an int count or a collection of ints >= 0, got "
                         f"{type(seeds).__name__} {shown!r}")
    try:
        out = tuple(seeds)
    except TypeError:
        raise ValueError(f"seeds must be an int count or a collection of ints >= 0, got "
                         f"{type(seeds).__name__} {seeds!r:.60}") from None
    if not out:
        raise ValueError("seeds must not be empty")
    for s in out:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
            raise ValueError(f"each seed must be an int >= 0, got {s!r}")
    return tuple(int(s) for s in out)


def check_batch_memory(batch_size: int, n_agents: int, config: SimConfig, *, record_trajectory: bool = False,
                       shape: str | None = None) -> None:
    """Refuse a batch that cannot fit before any of its layouts is built or robot spawned.

    Args:
        batch_size: episodes flown at once.
        n_agents: robots per episode.
        config: the simulation constants (``max_steps``).
        record_trajectory: whether every step's positions are kept.
        shape: how the batch is named in the error (default ``"B episode(s) x N robot(s)"``).

    Raises:
        flock_envs.params.MemoryLimitError: the estimate (named) is above the memory limit.
    """
    shape = shape or f"{batch_size} episode(s) x {n_agents} robot(s)"
    if record_trajectory:
        check_memory(f"recording the trajectory of {shape} for up to {config.max_steps} steps "
                     "(T x B x N x 2 floats and 2 flags)",
                     memory_estimate(batch_size, n_agents, config.max_steps, record_trajectory=True))
    check_memory(f"simulating {shape}", memory_estimate(batch_size, n_agents, min(config.max_steps, SERIES_CHUNK)))


def spawn_batch(scenario: Scenario | Sequence[Scenario], n_agents: int, config: SimConfig,
                seeds: Sequence[int], repeat: int = 1) -> SwarmState:
    """Initial state for ``repeat`` x ``len(seeds)`` episodes; batch index = r * S + s.

    Episode ``s`` of every repeat uses ``np.random.default_rng(seeds[s])``: common random
    numbers, so all weight vectors meet the same start layouts (and, with the realism
    options, the same noise: the episode key is that generator's next draw). ``scenario`` is one layout
    for every episode or one per seed (:func:`~flock_envs.scenarios.resolve_layouts`).
    """
    per_seed = (scenario,) * len(seeds) if isinstance(scenario, Scenario) else tuple(scenario)
    if len(per_seed) != len(seeds):
        raise ValueError(f"spawn_batch: {len(per_seed)} layouts for {len(seeds)} seeds")
    rngs = [np.random.default_rng(seed) for seed in seeds]
    layouts = [sc.spawn(n_agents, config, rng) for sc, rng in zip(per_seed, rngs)]
    pos = np.stack([p for p, _ in layouts])
    vel = np.stack([v for _, v in layouts])
    # drawn after the spawn, so the start layouts are those of the ideal model
    keys = episode_keys(rngs)
    return SwarmState.initial(np.tile(pos, (repeat, 1, 1)), np.tile(vel, (repeat, 1, 1)), np.tile(keys, repeat))


@dataclass
class Evaluation:
    """Result of :func:`evaluate` for ``P`` weight vectors and ``S`` seeds."""

    metrics: dict[str, np.ndarray]  # name -> (P,) mean over seeds
    per_seed: dict[str, np.ndarray]  # name -> (P, S)
    seeds: tuple[int, ...]
    n_agents: int
    scenario: Scenario  # the layout of the first seed (every seed's, unless a family varies it)
    config: SimConfig
    series: Series | None = None  # batch index p * S + s, when return_series=True
    trajectory: list | None = field(default=None, repr=False)  # per step (pos, alive, arrived)
    final_state: SwarmState | None = field(default=None, repr=False)
    layouts: tuple[Scenario, ...] = field(default=(), repr=False)  # (S,) the layout of each seed

    @classmethod
    def from_simulator(cls, sim: Simulator, n_rows: int, seeds: tuple[int, ...], *,
                       fitness: Fitness | None = None, return_series: bool = False) -> "Evaluation":
        """Metrics of a finished :class:`Simulator` whose batch index is ``row * S + seed``."""
        per_episode = episode_metrics(sim.series, sim.state, sim.config, fitness)
        per_seed = {k: v.reshape(n_rows, len(seeds)) for k, v in per_episode.items()}
        return cls(metrics={k: v.mean(axis=1) for k, v in per_seed.items()}, per_seed=per_seed,
                   seeds=tuple(seeds), n_agents=sim.state.n_agents, scenario=sim.scenario,
                   config=sim.config, series=sim.series.view() if return_series else None,
                   trajectory=sim.trajectory, final_state=sim.state,
                   layouts=tuple(sim.layouts[:len(seeds)]))

    def layout(self, b: int) -> Scenario:
        """The layout flown by batch member ``b`` (row ``b // S``, seed ``seeds[b % S]``)."""
        return self.layouts[b % len(self.seeds)]

    @property
    def fitness(self) -> np.ndarray:  # (P,)
        return self.metrics["fitness"]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.metrics[name]

    def row(self, p: int) -> dict[str, float]:
        """Seed-averaged metrics of weight vector ``p`` as plain floats."""
        return {k: float(v[p]) for k, v in self.metrics.items()}

    def table(self) -> str:
        """A small Markdown table of the paper's metrics, one line per weight vector."""
        head = "| row | " + " | ".join(METRIC_NAMES) + " |"
        rule = "|---" * (len(METRIC_NAMES) + 1) + "|"
        lines = [head, rule]
        for p in range(len(self.fitness)):
            lines.append(f"| {p} | " + " | ".join(f"{self.metrics[k][p]:.4g}" for k in METRIC_NAMES) + " |")
        return "\n".join(lines)


def evaluate(weights: Any, *, model: str | RuleModel | None = None, scenario: ScenarioSpec = "tunnel",
             n_agents: int = 20, seeds: int | Iterable[int] | None = None, fitness: Fitness | None = None,
             return_series: bool = False, record_trajectory: bool = False,
             **config: Any) -> Evaluation:
    """Fly every weight vector on every seed, as one batched simulation.

    Args:
        weights: one vector or a ``(P, dim)`` array of the rule model (the paper's: 20 weights
            in ``[0, 1]``, see ``params.WEIGHTS``), or a :class:`~flock_envs.rulesets.RuleSet`
            (a rules file's rules: its model and controller settings apply, ``config`` overrides).
        model: the :class:`~flock_envs.models.RuleModel` or its name (default ``"gflock"``, the
            paper's eq. (1); ``"gflock-brake"`` adds braking terms). Ignored for a ``RuleSet``.
        scenario: a registered name (``flock_envs.scenarios.SCENARIOS``), a
            :class:`~flock_envs.scenarios.Scenario` or a builder ``(n_agents, config, rng)
            -> Scenario``. Episode ``s`` flies the layout of layout seed ``s``
            (:func:`~flock_envs.scenarios.resolve_layouts`): for a family such as
            ``"random"`` a different map per seed, the same for every weight vector.
        n_agents: robots per episode (>= 1).
        seeds: start-layout seeds: an int k means ``range(k)``; default ``(0,)``. Every
            weight vector meets the same layouts (common random numbers). Text
            (``b"ab"``, ``"ab"``) is refused, not read as character codes.
        fitness: fitness object (default :class:`~flock_envs.metrics.ProductFitness`).
        return_series: keep the per-step series (gamma_t, heading, counts) for plots.
        record_trajectory: keep every step's positions (memory: T x P*S x N x 2 floats,
            checked against ``flock_envs.params.memory_limit()`` for T = the time limit
            before anything is flown).
        **config: any :class:`~flock_envs.params.SimConfig` field, e.g. ``time_limit``, ``dt``,
            and ``platform`` (a name of ``flock_envs.platforms.PLATFORMS``: its values first).

    Returns:
        An :class:`Evaluation`; ``result.fitness`` is the ``(P,)`` seed-mean fitness.

    Raises:
        flock_envs.params.MemoryLimitError: (a ``MemoryError`` and a ``ValueError``) the
            batch, or its recorded trajectory, would need more memory than the limit
            (``flock_envs.params.MEMORY_LIMIT_BYTES``, env ``FLOCK_ENVS_MEMORY_LIMIT``);
            the message names the estimate. It is checked before any layout is built;
            the per-step series grow with the steps really flown, so a long time limit
            alone costs nothing up front.
    """
    from .rulesets import RuleSet  # rulesets imports the models, which import the simulator

    if isinstance(weights, RuleSet):
        rule_model, w, config = weights.model, weights.vector[None, :], weights.fields(**config)
    else:
        rule_model = get_rule_model(model)
        w = rule_model.validate(weights)
    cfg = SimConfig.from_kwargs(**config)
    _check_n_agents(n_agents)
    n_agents = int(n_agents)  # a numpy int (np.int8(5)) would overflow the memory estimate
    n_seeds = seed_count(seeds)  # a count is checked before its seeds are built
    seed_list = resolve_seeds(seeds) if n_seeds is None else None
    n_seeds = n_seeds or len(seed_list)
    # before any layout is built or robot spawned: fail at once, naming the memory needed
    check_batch_memory(w.shape[0] * n_seeds, n_agents, cfg, record_trajectory=record_trajectory,
                       shape=f"{w.shape[0]} weight vector(s) x {n_seeds} seed(s) x {n_agents} robot(s)")
    if seed_list is None:
        seed_list = resolve_seeds(seeds)
    _ensure_cached("gflock")  # before the maps' kernels run: all compiled in one child process
    layouts = resolve_layouts(scenario, n_agents, cfg, seed_list)
    P, S = w.shape[0], len(seed_list)
    state = spawn_batch(layouts, n_agents, cfg, seed_list, repeat=P)
    sim = Simulator(layouts * P, cfg, state, record_trajectory=record_trajectory)
    if rule_model.is_paper:
        sim.run(np.repeat(w, S, axis=0))
    else:
        rule_w, extra = rule_model.split(w)
        sim.fly(rule_model, np.repeat(rule_w, S, axis=0), np.repeat(extra, S, axis=0))
    return Evaluation.from_simulator(sim, P, seed_list, fitness=fitness, return_series=return_series)


def evaluate_rule_sets(rules: Sequence[Any], **kwargs: Any) -> Evaluation:
    """Fly several rule sets, each with its own model and controller settings, paired on the same layouts.

    Args:
        rules: paper 20-vectors and :class:`~flock_envs.rulesets.RuleSet` objects, in any mix;
            the plain vectors (and rule sets of the paper's model without settings of their own)
            fly as one batch, every other rule set on its own.
        **kwargs: as :func:`evaluate` (``scenario``, ``n_agents``, ``seeds``, SimConfig fields);
            they override a rule set's settings.

    Returns:
        One :class:`Evaluation` whose row ``p`` is ``rules[p]`` (metrics concatenated; the other
        attributes those of the first group).
    """
    from .models import PAPER
    from .rulesets import RuleSet

    groups: dict[Any, list[int]] = {}
    for p, r in enumerate(rules):
        key = "paper" if not isinstance(r, RuleSet) or (r.model is PAPER and not r.config) else p
        groups.setdefault(key, []).append(p)
    rows: dict[int, tuple[Evaluation, int]] = {}
    first = None
    for key, members in groups.items():
        if key == "paper":
            vecs = np.vstack([r.vector if isinstance(r, RuleSet) else np.asarray(r, dtype=float) for r in
                              (rules[p] for p in members)])
            ev = evaluate(vecs, **kwargs)
        else:
            ev = evaluate(rules[key], **kwargs)
        first = first or ev
        rows.update({p: (ev, k) for k, p in enumerate(members)})
    order = [rows[p] for p in range(len(rules))]
    per_seed = {m: np.stack([ev.per_seed[m][k] for ev, k in order]) for m in first.per_seed}
    return dataclasses.replace(first, per_seed=per_seed, metrics={m: v.mean(axis=1) for m, v in per_seed.items()},
                               series=None, trajectory=None, final_state=None)
