"""flock_envs: the G-flocking swarm simulator, its environments and metrics.

Importing the package registers the Gymnasium environments (``GFlock-Tunnel-v0``,
``GFlock-Open-v0``, ``GFlock-Random-v0``: a new procedural map at each reset,
``GFlock-Moving-v0``: the paper's map with moving obstacles, ``GFlock-Channel-v0``: with a
flow channel of wind across the route).
"""

from __future__ import annotations

from . import threads  # noqa: F401 -- first: sets numba's OpenMP wait policy before numba starts

from gymnasium.envs.registration import register, registry

from .evaluate import Evaluation, evaluate
from .metrics import METRIC_NAMES, ProductFitness
from .params import RULES, TERMS, WEIGHT_NAMES, WEIGHTS, SimConfig, weight_bounds
from .robot import RobotController
from .rulesets import BREAM, brian, load_rules, save_rules
from .scenarios import (SCENARIOS, FlowChannel, Scenario, make_scenario, register_scenario, resolve_layouts,
                        resolve_scenario, scenario_label)

__version__ = "0.1.0"

__all__ = [
    "BREAM", "ENV_IDS", "METRIC_NAMES", "RULES", "SCENARIOS", "TERMS", "WEIGHTS", "WEIGHT_NAMES",
    "Evaluation", "FlowChannel", "ProductFitness", "RobotController", "Scenario", "SimConfig", "brian", "evaluate", "load_rules",
    "make_scenario", "parallel_env", "register_scenario", "resolve_layouts", "resolve_scenario",
    "save_rules", "scenario_label", "weight_bounds",
]

#: Gymnasium ids registered on import: one per scenario.
ENV_IDS = {"tunnel": "GFlock-Tunnel-v0", "open": "GFlock-Open-v0", "random": "GFlock-Random-v0",
           "moving": "GFlock-Moving-v0", "channel": "GFlock-Channel-v0"}

for _scenario, _env_id in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="flock_envs.envs.param_env:GFlockParamEnv",
            vector_entry_point="flock_envs.envs.param_env:GFlockParamVectorEnv",
            kwargs={"scenario": _scenario},
        )


def parallel_env(**kwargs):
    """The PettingZoo ``ParallelEnv`` of the swarm (see :class:`flock_envs.envs.parallel_env.GFlockParallelEnv`)."""
    from .envs.parallel_env import GFlockParallelEnv

    return GFlockParallelEnv(**kwargs)
