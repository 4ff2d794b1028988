"""Order parameters and the fitness, read from the series the dynamics recorded.

Per episode (smaller is better for all of them):

* ``aggregation``  A = mean_t gamma_t, gamma_t the mean distance of the robots in the
  flock to their centroid (eq. 4), over the steps with at least one robot in the flock;
* ``uniformity``   U = mean_t (gamma_t - A)^2, the variance of gamma_t (eq. 3);
* ``anisotropy``   Theta = mean_t mean_j wrap(theta_j - delta_t)^2 (eq. 5 and its text),
  theta_j the heading of robot j, delta_t the circular mean heading of the flock,
  wrap to [-pi, pi); robots without a heading (speed <= heading_min_speed) are left out;
* ``average_time`` T = mean_j T_j^arrive over all robots, a robot that never arrives
  (died or ran out of time) counting as ``time_limit``;
* ``death_rate``   d = N_death / N_total, every death; split by cause into
  ``failure_rate`` (hardware failures, the realism option ``failure_rate``) and
  ``collision_rate`` (contact with an obstacle, another robot or a failed robot);
* ``fitness``      F, see :class:`ProductFitness`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np

from .params import SimConfig, as_real_array, check_number
from .state import Series, SwarmState

#: The paper's evaluation indices, in Table I's order.
METRIC_NAMES: tuple[str, ...] = ("aggregation", "anisotropy", "average_time", "uniformity",
                                 "death_rate", "fitness")


class Fitness(Protocol):
    """A swappable fitness: order parameters ``{name: (B,)}`` -> ``{factor name: (B,)}``.

    The returned dict must hold ``"fitness"``; any other entries are its factors and
    are reported next to it. Every entry must be a ``(B,)`` array (or a scalar) of
    finite real numbers: :func:`episode_metrics` checks this and names the offending
    entry and episode.
    """

    def __call__(self, m: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


@dataclass(frozen=True)
class ProductFitness:
    """The paper's product fitness (eq. 2), made well-posed.

    ``F = alpha * T * (1 + d) * (A + A0) * (U + U0) * (Theta + Theta0) * exp(kappa * m)``

    with T the average time, d the death rate, A, U, Theta aggregation, uniformity and
    anisotropy, and m = 1 - arrival rate the fraction of robots that never reached the
    target. As printed, eq. (2) is degenerate: its uniformity term sum_t(gamma_t -
    gamma_bar) is identically 0 and its death factor N_death / N_total zeroes F for
    every swarm that loses nobody. We use the variance U (eq. 3) and 1 + d instead.
    Two safeguards keep the product from rewarding failure: the floors A0, U0, Theta0
    (a swarm that never moves has U = Theta = 0 and would otherwise score F = 0), and
    the arrival factor exp(kappa * m), which makes a swarm that does not get there
    worse than any swarm that does (kappa = 0 and zero floors give the bare product).

    Args:
        alpha: overall scale (the paper's alpha).
        aggregation_floor: A0, metres.
        uniformity_floor: U0, m^2.
        anisotropy_floor: Theta0, rad^2.
        kappa: weight of the non-arrival penalty.
    """

    alpha: float = 1.0
    aggregation_floor: float = 1.0
    uniformity_floor: float = 0.1
    anisotropy_floor: float = 0.1
    kappa: float = 20.0

    def __post_init__(self) -> None:
        for f in fields(self):
            check_number(f"ProductFitness.{f.name}", getattr(self, f.name), 0.0)

    def __call__(self, m: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        parts = {
            "time_factor": m["average_time"],
            "death_factor": 1.0 + m["death_rate"],
            "aggregation_factor": m["aggregation"] + self.aggregation_floor,
            "uniformity_factor": m["uniformity"] + self.uniformity_floor,
            "anisotropy_factor": m["anisotropy"] + self.anisotropy_floor,
            "arrival_factor": np.exp(self.kappa * (1.0 - m["arrival_rate"])),
        }
        fitness = np.full_like(m["average_time"], self.alpha, dtype=np.float64)
        for value in parts.values():
            fitness = fitness * value
        return {"fitness": fitness, **parts}


#: The names :func:`order_parameters` returns (a fitness must not overwrite them).
_ORDER_PARAMETERS = ("aggregation", "anisotropy", "average_time", "uniformity", "death_rate", "failure_rate",
                     "collision_rate",
                     "arrival_rate", "episode_steps", "episode_time")


def _rowsum(x: np.ndarray) -> np.ndarray:
    """Row sums in strict left-to-right order.

    numpy's pairwise ``sum`` rounds differently when trailing zero columns are present,
    and a batch runs as long as its longest episode: a sequential sum makes every
    episode's metrics identical whatever batch it was simulated in.
    """
    return np.cumsum(x, axis=1)[:, -1] if x.shape[1] else np.zeros(x.shape[0])


def order_parameters(series: Series, state: SwarmState, config: SimConfig, *,
                     time_limit: float | None = None) -> dict[str, np.ndarray]:
    """Every order parameter of every batch member, ``{name: (B,)}``.

    Also returns ``arrival_rate``, ``episode_steps`` and ``episode_time`` (s): the step
    at which the last robot arrived or died, or the truncation step.

    Args:
        time_limit: the time (s) a robot that never arrives counts as in ``average_time``;
            default ``config.time_limit``. An episode cut shorter than the configured limit
            (PettingZoo's ``max_cycles``) passes its own length, which may be below the
            smallest ``time_limit`` a :class:`~flock_envs.params.SimConfig` accepts.
    """
    s = series.view()
    in_flock = s.n_active > 0  # (B, T+1); once False it stays False
    n_cols = in_flock.sum(axis=1)
    cols = np.maximum(n_cols, 1)
    aggregation = _rowsum(s.gamma * in_flock) / cols
    uniformity = _rowsum(((s.gamma - aggregation[:, None]) ** 2) * in_flock) / cols
    moving = in_flock & (s.n_moving > 0)
    anisotropy = _rowsum(s.anisotropy * moving) / np.maximum(moving.sum(axis=1), 1)
    arrival = np.minimum(state.arrival_time, config.time_limit if time_limit is None else time_limit)
    n_total = state.n_agents
    episode_steps = np.where(n_cols < s.length, n_cols, s.length - 1).astype(np.int64)
    return {
        "aggregation": aggregation,
        "anisotropy": anisotropy,
        "average_time": arrival.mean(axis=1),
        "uniformity": uniformity,
        "death_rate": (~state.alive).sum(axis=1) / n_total,
        # the death rate split by cause: hardware failures (realism option failure_rate) and
        # the rest (contact with an obstacle, a robot or a failed robot)
        "failure_rate": state.failed.sum(axis=1) / n_total,
        "collision_rate": (~state.alive & ~state.failed).sum(axis=1) / n_total,
        "arrival_rate": state.arrived.sum(axis=1) / n_total,
        "episode_steps": episode_steps,
        "episode_time": episode_steps * config.dt,
    }


def episode_metrics(series: Series, state: SwarmState, config: SimConfig,
                    fitness: Fitness | None = None, *, time_limit: float | None = None) -> dict[str, np.ndarray]:
    """Order parameters plus the fitness and its factors, ``{name: (B,)}``
    (``time_limit``: see :func:`order_parameters`)."""
    m = order_parameters(series, state, config, time_limit=time_limit)
    fit = ProductFitness() if fitness is None else fitness
    if not callable(fit):
        raise ValueError(f"fitness must be callable (a Fitness object), got {type(fit).__name__}: {fit!r:.60}")
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported below, by name
        out = fit(dict(m))
    m.update(check_fitness_output(out, state.batch_size, fit, order=m))
    return m


def check_fitness_output(out: Any, batch_size: int, fitness: Any = None, *,
                         order: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """A fitness's output as ``{name: (B,) float64}``, or a ValueError naming what is wrong.

    Args:
        out: what the fitness returned.
        batch_size: B, the number of episodes scored.
        fitness: the fitness object, named in the error.
        order: the order parameters the fitness was given; an entry of the same name
            is accepted (and dropped) only if it is returned unchanged.

    Raises:
        ValueError: not a mapping, no ``"fitness"`` entry, a name that is not a string
            or changes an order parameter, an entry that is not real numbers of shape
            ``(B,)`` (or a scalar), or a NaN / infinite value (the first one is named
            with its episode).
    """
    if fitness is None:
        who = "the fitness"
    elif hasattr(fitness, "__qualname__"):  # a function
        who = f"fitness function {fitness.__qualname__}"
    else:
        who = type(fitness).__name__
    if not isinstance(out, Mapping):
        raise ValueError(f"{who} must return a dict {{name: (B,) array}} holding 'fitness', "
                         f"got {type(out).__name__}")
    if "fitness" not in out:
        raise ValueError(f"{who} returned no 'fitness' entry (got keys {sorted(map(str, out))})")
    checked = {}
    for key, value in out.items():
        if not isinstance(key, str):
            raise ValueError(f"{who} returned a non-string key {key!r}")
        if key in _ORDER_PARAMETERS:
            if order is not None and key in order and np.array_equal(np.asarray(value), order[key]):
                continue  # handed back unchanged (e.g. ``{**m, "fitness": ...}``)
            raise ValueError(f"{who} returned {key!r} with other values than the order parameter of that "
                             f"name; give its factors other names")
        try:
            arr = as_real_array(value, name=f"{who} output {key!r}")
        except TypeError as exc:
            raise ValueError(str(exc)) from None
        if arr.ndim == 0:
            arr = np.full(batch_size, float(arr))
        if arr.shape != (batch_size,):
            raise ValueError(f"{who} output {key!r} must have shape ({batch_size},), got {arr.shape}")
        bad = ~np.isfinite(arr)
        if bad.any():
            b = int(np.argmax(bad))
            raise ValueError(f"{who} output {key!r} of episode {b} is {arr[b]} (must be finite; "
                             f"{int(bad.sum())} of {batch_size} episodes are not)")
        checked[key] = arr
    return checked
