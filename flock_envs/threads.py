"""How numba's worker threads wait: set before numba starts its threading layer.

numba's ``omp`` layer (GNU OpenMP here) lets idle workers spin for a while after every
parallel region (``GOMP_SPINCOUNT``, 300,000 turns by default) before they sleep. On an
idle machine that saves a wake-up per region; on a busy one a spinning worker takes the
core another process, or this process's own main thread, needs, and every region waits
for the slowest worker: the collapse measured on a shared 2-core machine (10-150x slower
than one thread). So, unless you chose a policy yourself (``OMP_WAIT_POLICY`` or
``GOMP_SPINCOUNT`` already set), importing :mod:`flock_envs` sets a short spin
(:data:`SPIN_COUNT`, see :func:`apply_wait_policy`). It must happen before numba first
runs a parallel kernel, so import ``flock_envs`` first; ``FLOCK_ENVS_WAIT_POLICY=numba``
keeps OpenMP's defaults. ``scripts/bench_sim.py --contention 2`` measures both.
"""

from __future__ import annotations

import os

#: ``FLOCK_ENVS_WAIT_POLICY``: ``short`` (default) or ``numba`` (leave OpenMP's defaults).
WAIT_POLICY_ENV = "FLOCK_ENVS_WAIT_POLICY"
#: Spin turns of an idle OpenMP worker before it sleeps (``GOMP_SPINCOUNT``).
SPIN_COUNT = "10000"


def apply_wait_policy() -> str:
    """Set the OpenMP wait policy in the environment, unless the user set one; returns what applies."""
    setting = os.environ.get(WAIT_POLICY_ENV, "short").strip().lower()
    if setting not in ("short", "numba"):
        raise ValueError(f"{WAIT_POLICY_ENV} must be 'short' or 'numba', got {setting!r}")
    if "OMP_WAIT_POLICY" in os.environ or "GOMP_SPINCOUNT" in os.environ:
        return "user: " + ", ".join(f"{k}={os.environ[k]}" for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
                                    if k in os.environ)
    if setting == "short":
        os.environ["GOMP_SPINCOUNT"] = SPIN_COUNT
        return f"GOMP_SPINCOUNT={SPIN_COUNT}"
    return "numba defaults"


#: What :func:`apply_wait_policy` applied when :mod:`flock_envs` was imported.
WAIT_POLICY = apply_wait_policy()
