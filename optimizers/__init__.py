"""Tuners of the G-flocking rule weights, all run by one loop (:mod:`optimizers.tuning`).

    import optimizers
    optimizers.tune("cma", "runs/cma20", generations=20, population=16)
    optimizers.tune(None, "runs/cma20", resume=True)      # after a kill

    optimizers.register_tuner("mine", factory)          # factory(dim, bounds, rng, **options)
    optimizers.tune("mine", "runs/mine", generations=5)

Built-in methods (registered on import): ``ga``, ``nsga2`` (PyGAD), ``cma`` (CMA-ES),
``ars``, ``ppo``, ``sac`` (Stable-Baselines3) and ``random``; their extras are imported
only when a run of them starts.
"""

from .tuning import TUNERS, RunConfig, TuneResult, TuningConfig, register_tuner, tune

from . import ga as _ga  # noqa: E402,F401  -- registers ga, nsga2
from . import cma_es as _cma_es  # noqa: E402,F401  -- registers cma
from . import sb3_tuner as _sb3_tuner  # noqa: E402,F401  -- registers ars, ppo, sac
from . import random_search as _random_search  # noqa: E402,F401  -- registers random

__all__ = ["TUNERS", "RunConfig", "TuneResult", "TuningConfig", "register_tuner", "tune"]
