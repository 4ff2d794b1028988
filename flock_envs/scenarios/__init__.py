"""Scenarios as data: obstacles, start region, target; spawning from a Generator.

The paper's test scenery (Sec. V) has three elements on the way from start to
target: a tunnel obstacle, a non-convex obstacle and a convex obstacle. The
``tunnel`` scenario lays them out left to right; its start region grows with the
number of robots so that any swarm size spawns at the configured density.

Registered: ``tunnel`` (the paper's map), ``open`` (arena walls only), ``random`` (a
solvable procedural map per layout seed, :mod:`flock_envs.procedural`) and ``moving``
(the paper's map with moving obstacles, :class:`~flock_envs.geometry.MovingObstacle`) and
``channel`` (the paper's map with a :class:`FlowChannel` of wind across the route).

Every face takes a *scenario spec*: a registered name (``"tunnel"``, ``"open"``,
``"random"``, ``"moving"``, ``"channel"``, or one added with :func:`register_scenario`), a :class:`Scenario`
(plain data, e.g. from :meth:`Scenario.from_polygons`) or a builder
``(n_agents, config, rng) -> Scenario``. :func:`resolve_scenario` turns a spec into
one layout, :func:`resolve_layouts` into the layout of each episode (layout seed
``s`` gives the builder :func:`layout_rng` ``(s)``, so the same seed always gives the
same layout). Scenarios and builders are picklable when the builders are
module-level functions or classes.

The package, in import order (each module imports only those before it):
:mod:`~flock_envs.scenarios.grid` (the compiled free-cell grid and 4-connected flood fill),
:mod:`~flock_envs.scenarios.route` (the way around the obstacles, for ``route_lookahead``),
:mod:`~flock_envs.scenarios.model` (the data model and its checks),
:mod:`~flock_envs.scenarios.builtin` (the built-in maps), :mod:`~flock_envs.scenarios.procedural`
(the ``random`` family), :mod:`~flock_envs.scenarios.registry` (names, Gymnasium ids, resolving
specs) and :mod:`~flock_envs.scenarios.packing` (a batch's layouts as flat arrays for the
kernels). Every name is also importable from here.
"""

from __future__ import annotations

from .model import (LAYOUT_CELL, LAYOUT_CELLS, FlowChannel, Scenario, check_polygon, layout_problem,  # noqa: F401
                    layout_rng, _only_real, _point)
from .builtin import _rect, _regular, channel, moving, open_field, start_region, tunnel  # noqa: F401
from . import procedural  # noqa: F401
from .registry import (ENV_IDS, SCENARIOS, ScenarioBuilder, ScenarioSpec, canonical, env_id,  # noqa: F401
                       make_scenario, random_family, register_env, register_scenario, resolve_layouts,
                       resolve_scenario, scenario_label, _builder_of, _check_n_agents, _takes_rng)
from .packing import LayoutArrays, LayoutBatch  # noqa: F401
from .route import RouteField  # noqa: F401

__all__ = [
    "ENV_IDS", "LAYOUT_CELL", "LAYOUT_CELLS", "SCENARIOS", "FlowChannel", "LayoutArrays", "LayoutBatch", "RouteField",
    "Scenario",
    "ScenarioBuilder", "ScenarioSpec", "canonical", "channel", "check_polygon", "env_id", "layout_problem",
    "layout_rng", "make_scenario", "moving", "open_field", "random_family", "register_env", "register_scenario",
    "resolve_layouts", "resolve_scenario", "scenario_label", "start_region", "tunnel",
]
