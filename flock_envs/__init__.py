"""flock_envs: the G-flocking swarm simulator, its environments and metrics.

Importing the package registers the Gymnasium environments (``GFlock-Tunnel-v0``,
``GFlock-Open-v0``, ``GFlock-Random-v0``: a new procedural map at each reset,
``GFlock-Moving-v0``: the paper's map with moving obstacles, ``GFlock-Channel-v0``: with a
flow channel of wind across the route), one per registered scenario: a name added with
:func:`register_scenario` gets its own id too (``ENV_IDS``).
"""

from __future__ import annotations

from . import threads  # noqa: F401 -- first: sets numba's OpenMP wait policy before numba starts
from . import numba_cache

numba_cache.install()  # before any kernel is decorated: one stamp for all the package's sources

from .evaluate import Evaluation, evaluate
from .metrics import METRIC_NAMES, ProductFitness
from .params import RULES, TERMS, WEIGHT_NAMES, WEIGHTS, SimConfig, weight_bounds
from .conditions import Condition, Conditions, evaluate_conditions
from .models import RULE_MODELS, RuleModel, get_rule_model, register_rule_model
from .platforms import PLATFORMS, Platform, register_platform
from .robot import RobotController
from .rulesets import BREAM, RuleSet, brian, brian_guard, brian_guard2, brian_guard3, brian_guard4, brian_guard5, brian_robust, load_rules, load_ruleset, ruleset, save_rules
from .scenarios import (SCENARIOS, FlowChannel, Scenario, make_scenario, register_env, register_scenario,
                        resolve_layouts, resolve_scenario, scenario_label)
from .scenarios import ENV_IDS as _ENV_IDS

__version__ = "0.2.0"

__all__ = [
    "BREAM", "ENV_IDS", "METRIC_NAMES", "PLATFORMS", "RULES", "RULE_MODELS", "SCENARIOS", "TERMS", "WEIGHTS",
    "WEIGHT_NAMES", "Condition", "Conditions", "Evaluation", "FlowChannel", "Platform", "ProductFitness",
    "RobotController", "RuleModel", "RuleSet", "Scenario", "SimConfig", "brian", "brian_guard", "brian_guard2", "brian_guard3", "brian_guard4", "brian_guard5", "brian_robust", "evaluate", "evaluate_conditions",
    "get_rule_model", "load_rules", "load_ruleset", "make_scenario", "parallel_env", "register_platform",
    "register_rule_model", "register_scenario", "resolve_layouts", "resolve_scenario", "ruleset", "save_rules",
    "scenario_label", "weight_bounds",
]

#: Gymnasium ids, one per registered scenario (``GFlock-Tunnel-v0`` ...): the registry's own
#: dict, so a name added with :func:`register_scenario` appears here with its id.
ENV_IDS = _ENV_IDS
for _scenario in list(SCENARIOS):
    register_env(_scenario)


def parallel_env(**kwargs):
    """The PettingZoo ``ParallelEnv`` of the swarm (see :class:`flock_envs.envs.parallel_env.GFlockParallelEnv`)."""
    from .envs.parallel_env import GFlockParallelEnv

    return GFlockParallelEnv(**kwargs)
