"""The registry of scenario names and the resolution of a scenario spec into layouts.

A spec is a registered name, a :class:`~flock_envs.scenarios.model.Scenario` or a builder
``(n_agents, config, rng) -> Scenario``; :func:`register_scenario` adds a name (and its
Gymnasium id, :data:`ENV_IDS`).
"""

from __future__ import annotations

import inspect
import re
from collections import OrderedDict
from typing import Any, Callable, Sequence, Union

import numpy as np

from ..params import MAX_AGENTS, SimConfig
from .builtin import channel, moving, open_field, tunnel
from .model import Scenario, layout_rng
from .procedural import random_layout


def random_family(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The ``random`` family: a solvable procedural map per generator
    (:func:`flock_envs.procedural.random_layout`)."""
    return random_layout(n_agents, config, rng)


#: A scenario builder: ``(n_agents, config, rng) -> Scenario``.
ScenarioBuilder = Callable[[int, SimConfig, np.random.Generator], Scenario]
#: What every face accepts as ``scenario=``: a registered name, a Scenario, or a builder.
ScenarioSpec = Union[str, Scenario, ScenarioBuilder]

#: Registered scenario builders: ``name -> f(n_agents, config, rng) -> Scenario``. (Older
#: two-argument builders ``f(n_agents, config)`` placed here still work.)
SCENARIOS: dict[str, Callable[..., Scenario]] = {"tunnel": tunnel, "open": open_field, "random": random_family,
                                                 "moving": moving, "channel": channel}

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def register_scenario(name: str, builder: Callable[..., Scenario], *, overwrite: bool = False) -> None:
    """Register ``builder(n_agents, config, rng) -> Scenario`` under ``name``.

    The name then works in every face (``evaluate(scenario=name)``, ``gym.make(...,
    scenario=name)``, ``parallel_env(scenario=name)``) and has its own Gymnasium id,
    ``gym.make(env_id(name))`` (:data:`ENV_IDS`). The tuners' episode spec
    (``optimizers.evaluators.EpisodeSpec``) carries the builder itself, not the name, to
    their pool workers and Ray actors, so a name registered in a script's ``__main__`` flies
    there too (the builder must pickle: a module-level function or class).

    Raises:
        ValueError: a bad name, or a name already taken (unless ``overwrite``).
        TypeError: ``builder`` is not callable.
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"scenario name must match {_NAME.pattern}, got {name!r}")
    if not callable(builder) or isinstance(builder, Scenario):
        raise TypeError(f"builder for scenario {name!r} must be callable (n_agents, config, rng), got {builder!r}")
    if name in SCENARIOS and not overwrite and SCENARIOS[name] is not builder:
        raise ValueError(f"scenario {name!r} is already registered; pass overwrite=True to replace it")
    SCENARIOS[name] = builder
    register_env(name)


#: The Gymnasium id of every registered scenario (``name -> "GFlock-<Name>-v0"``), kept by
#: :func:`register_env`: :func:`register_scenario` adds one with each name.
ENV_IDS: dict[str, str] = {}


def env_id(name: str) -> str:
    """The Gymnasium id of scenario ``name``: ``"GFlock-"``, the name with a capital first letter, ``"-v0"``."""
    return f"GFlock-{name[:1].upper()}{name[1:]}-v0"


def register_env(name: str) -> str:
    """Register the Gymnasium environment of scenario ``name`` (the parameter env, its vector
    version); returns its id. Registering a name again replaces the entry."""
    from gymnasium.envs.registration import register, registry

    eid = env_id(name)
    registry.pop(eid, None)  # re-registration (overwrite=True) replaces it without a warning
    register(id=eid, entry_point="flock_envs.envs.param_env:GFlockParamEnv",
             vector_entry_point="flock_envs.envs.param_env:GFlockParamVectorEnv", kwargs={"scenario": name})
    ENV_IDS[name] = eid
    return eid


def _takes_rng(builder: Callable[..., Any]) -> bool:
    try:
        inspect.signature(builder).bind(0, None, None)
        return True
    except TypeError:
        return False
    except ValueError:  # no signature (builtins): assume the documented one
        return True


def _builder_of(spec: Any) -> Callable[..., Scenario]:
    if isinstance(spec, str):
        if spec not in SCENARIOS:
            raise ValueError(f"unknown scenario {spec!r}; available: {sorted(SCENARIOS)}")
        return SCENARIOS[spec]
    if callable(spec):
        return spec
    raise TypeError(f"scenario must be a name ({sorted(SCENARIOS)}), a Scenario or a builder "
                    f"(n_agents, config, rng) -> Scenario, got {type(spec).__name__}: {spec!r}")


def _check_n_agents(n_agents: Any) -> None:
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)):
        raise TypeError(f"n_agents must be an int, got {n_agents!r}")
    if not 1 <= n_agents <= MAX_AGENTS:
        raise ValueError(f"n_agents must be in 1..{MAX_AGENTS} (flock_envs.params.MAX_AGENTS), got {n_agents}")


def resolve_scenario(spec: ScenarioSpec, n_agents: int, config: SimConfig,
                     rng: np.random.Generator | None = None) -> Scenario:
    """One layout of a scenario spec.

    Args:
        spec: a registered name, a :class:`Scenario` (returned as is) or a builder
            ``(n_agents, config, rng) -> Scenario``.
        n_agents: robots per episode (>= 1).
        config: the simulation constants.
        rng: the builder's generator; default ``layout_rng(0)`` (layout seed 0).

    Raises:
        ValueError: unknown name, bad ``n_agents``.
        TypeError: a spec of the wrong type, or a builder that returns no Scenario.
    """
    _check_n_agents(n_agents)
    if isinstance(spec, Scenario):
        return spec
    builder = _builder_of(spec)
    if rng is None:
        rng = layout_rng(0)
    out = builder(int(n_agents), config, rng) if _takes_rng(builder) else builder(int(n_agents), config)
    if not isinstance(out, Scenario):
        raise TypeError(f"scenario builder {scenario_label(spec)!r} returned {type(out).__name__}, not a Scenario")
    return out


#: Layouts seen recently, by fingerprint: equal layouts share one object (and its edge grid).
_CANONICAL: "OrderedDict[str, Scenario]" = OrderedDict()
_CANONICAL_SIZE = 64


def canonical(scenario: Scenario) -> Scenario:
    """The first-seen object with ``scenario``'s geometry (so its edge grid is built once)."""
    key = scenario.fingerprint()
    hit = _CANONICAL.get(key)
    if hit is not None:
        _CANONICAL.move_to_end(key)
        return hit
    _CANONICAL[key] = scenario
    if len(_CANONICAL) > _CANONICAL_SIZE:
        _CANONICAL.popitem(last=False)
    return scenario


def resolve_layouts(spec: ScenarioSpec, n_agents: int, config: SimConfig,
                    seeds: Sequence[int]) -> tuple[Scenario, ...]:
    """The layout of each episode: episode ``k`` flies ``builder(n_agents, config, layout_rng(seeds[k]))``.

    A :class:`Scenario` spec is every episode's layout. Equal layouts (a fixed builder such
    as ``tunnel``) come back as one shared object; a builder marked ``fixed_layout = True``
    (the built-in fixed maps), one without a generator argument, or one seen not to draw from
    its generator is called once, not per seed.
    """
    _check_n_agents(n_agents)
    if isinstance(spec, Scenario):
        return (spec,) * len(seeds)
    builder = _builder_of(spec)
    n_agents = int(n_agents)
    seeds = list(seeds)
    # a fixed map (it ignores its generator): built once, whatever the number of seeds
    fixed = getattr(builder, "fixed_layout", False) or not _takes_rng(builder)
    fixed_key = (spec if isinstance(spec, str) else None, builder, n_agents, config, None)
    try:
        hit = _BY_SEED.get(fixed_key)  # a builder seen never to draw: its one map
    except TypeError:  # an unhashable builder: no memo
        fixed_key, hit = None, None
    if hit is not None:
        _BY_SEED.move_to_end(fixed_key)
        return (canonical(hit),) * len(seeds)
    out: list[Scenario] = []
    for s in seeds[:1] if fixed else seeds:
        key = None if fixed_key is None else fixed_key[:-1] + (s,)
        hit = None if key is None else _BY_SEED.get(key)
        if hit is None:
            rng = layout_rng(s)
            before = _rng_mark(rng)
            hit = canonical(resolve_scenario(spec, n_agents, config, rng))
            if fixed or _rng_mark(rng) == before:  # never drew: a pure builder gives this map for every seed
                if fixed_key is not None:
                    _remember(fixed_key, hit)
                return tuple(out) + (hit,) * (len(seeds) - len(out))
            if key is not None:
                _remember(key, hit)
        else:
            _BY_SEED.move_to_end(key)
            hit = canonical(hit)  # the one object of its geometry, even after the cache evicted it
        out.append(hit)
    return tuple(out)


def _remember(key: tuple, layout: Scenario) -> None:
    _BY_SEED[key] = layout
    if len(_BY_SEED) > _BY_SEED_SIZE:
        _BY_SEED.popitem(last=False)


def _rng_mark(rng: np.random.Generator) -> tuple:
    """What changes when a builder uses ``rng``: its bit generator's state and its spawn count."""
    seed_seq = getattr(rng.bit_generator, "seed_seq", None)
    return repr(rng.bit_generator.state), getattr(seed_seq, "n_children_spawned", None)


#: Layouts by (name, builder, n_agents, config, layout seed): a builder is a pure function
#: of its generator, so a seed flown again (held-out seeds, final selections) is not redrawn.
_BY_SEED: "OrderedDict[tuple, Scenario]" = OrderedDict()
_BY_SEED_SIZE = 512


def scenario_label(spec: ScenarioSpec) -> str:
    """A short file-name-safe label of a spec: the name, the Scenario's name, or the builder's name."""
    if isinstance(spec, str):
        raw = spec
    elif isinstance(spec, Scenario):
        raw = spec.name
    else:
        raw = next((n for n, b in SCENARIOS.items() if b is spec), None) \
            or getattr(spec, "__name__", None) or type(spec).__name__
    label = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(raw)).strip("_.")
    return label or "scenario"


def make_scenario(name: ScenarioSpec, n_agents: int, config: SimConfig) -> Scenario:
    """Build a scenario (layout seed 0 for a family); unknown names and bad sizes raise ``ValueError``."""
    return resolve_scenario(name, n_agents, config)
