"""Controllers that drive the PettingZoo env robot by robot.

A controller is a callable ``controller(env) -> {agent: dv}`` over the live agents of a
:class:`flock_envs.envs.parallel_env.GFlockParallelEnv`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from .dynamics import decide
from .models import get_rule_model


class RuleController:
    """The rule-based G-flocking controller: ``dv = dt * gain * sum_k w_k f_k`` (and a model's own terms).

    It reads the env's exact float64 sensing (:attr:`GFlockParallelEnv.sensing`) and
    applies the weights of each robot's context rule with
    :func:`flock_envs.dynamics.decide` (``rule_weights`` + ``combine``), the very
    functions the fast path uses, so flying it through the env reproduces
    :func:`flock_envs.evaluate` bit for bit. With a rule model of its own
    (:mod:`flock_envs.models`), the model's ``velocity_change`` on the env's simulator.

    Args:
        weights: one vector of ``model`` (e.g. ``flock_envs.BREAM`` for the paper's), or a
            :class:`~flock_envs.rulesets.RuleSet` (its model; its controller settings are the env's
            to fly: build the env with ``**rule_set.config``, or the first call warns).
        model: the rule model of ``weights`` (default the paper's).

    Example:
        >>> env = flock_envs.parallel_env(n_agents=8)
        >>> obs, infos = env.reset(seed=0)
        >>> ctrl = RuleController(flock_envs.BREAM)
        >>> while env.agents:
        ...     obs, rew, term, trunc, infos = env.step(ctrl(env))
    """

    def __init__(self, weights: Any, model: Any = None):
        from .rulesets import RuleSet

        self.settings = None  # a rule set's controller settings: the env must fly with them
        if isinstance(weights, RuleSet):
            self.settings = weights.config
            weights, model = weights.vector, weights.model
        self.model = get_rule_model(model)
        w = self.model.validate(weights)
        if w.shape[0] != 1:
            raise ValueError(f"RuleController takes one vector, got {w.shape[0]} rows")
        self.weights = w
        self.weights.setflags(write=False)

    def velocity_changes(self, env) -> np.ndarray:
        """``(N, 2)`` float64 velocity change of every robot (zero for inactive ones)."""
        if self.model.is_paper:
            return decide(self.weights, env.sensing, env.config)[0]
        sim = env.simulator
        w, extra = self.model.split(np.repeat(self.weights, sim.state.batch_size, axis=0))
        return self.model.velocity_change(sim, env.sensing, w, extra)[0]

    def __call__(self, env) -> dict[str, np.ndarray]:
        if self.settings is not None:  # checked once: the env decides how the robots sense and brake
            from .rulesets import settings_differ

            differ = settings_differ(env.config, self.settings)
            if differ:
                warnings.warn(f"RuleController: the env's controller settings differ from its rule set's "
                              f"(name: (env, rules)) {differ}; build the env with **rule_set.config",
                              stacklevel=2)
            self.settings = None
        dv = self.velocity_changes(env)
        return {a: dv[env.robot_index(a)] for a in env.agents}
