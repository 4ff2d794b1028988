"""Diagnostic: is the gap on ``ground_robot`` the effective lag of the inertia?

Our simulator's ``relaxation_time`` tau is a sampled first-order step: at every step of dt the
velocity covers r = 1 - exp(-dt / tau) of the gap to the command and the robot moves the whole
step at that new velocity. After a step change of the command by dv its position falls behind an
instant response by dv * dt * (1 - r) / r (0.072 s x dv at tau = 0.15 s, dt = 0.2 s), while the
continuous first-order response of the same tau falls behind by dv * tau (0.15 s x dv). This flies
brian-robust on ground_robot in MuJoCo with the continuous first-order response (no drag, no force
limit) at tau = 0.15 s (the platform) and at tau = 0.072 s (ours' effective lag), on layouts
100..114 (neither held-out nor sealed test layouts).

Usage: ``PYTHONPATH=. python scripts/transfer_lag_check.py [platform]`` (default ground_robot; ~2 min).
"""
import math
import sys
import time
import numpy as np
from flock_envs import SimConfig, evaluate
from flock_envs.engines.mujoco import MujocoParams, fly_episode
from flock_envs.metrics import episode_metrics
from flock_envs.rulesets import ruleset
from flock_envs.scenarios import resolve_layouts
platform = sys.argv[1] if len(sys.argv) > 1 else "ground_robot"
dt = 0.2
tau = SimConfig.from_kwargs(platform=platform).relaxation_time
r = -math.expm1(-dt / tau)
lag = dt * (1 - r) / r
print(f"{platform}: ours' effective position lag of a velocity step: {lag:.4f} s (continuous first order: {tau} s)")
seeds = list(range(100, 115))
rules = ruleset("brian-robust", 20)
for t_mj, phys in ((lag, "first_order"), (tau, "first_order")):
    cfg = SimConfig.from_kwargs(**rules.fields(platform=platform, relaxation_time=t_mj))
    layouts = resolve_layouts("tunnel", 20, cfg, seeds)
    t0 = time.time()
    res = [episode_metrics(*(lambda e: (e.series, e.state))(fly_episode(rules, lay, 20, s, cfg, MujocoParams(thrust=100.0, drag=0.0))), cfg)
           for s, lay in zip(seeds, layouts)]
    arr = np.mean([m["arrival_rate"][0] for m in res]); dea = np.mean([m["death_rate"][0] for m in res])
    print(f"MuJoCo first_order, relaxation_time={t_mj:.4f}: arrival {100*arr:.1f} %, deaths {100*dea:.2f} % ({time.time()-t0:.0f} s)", flush=True)
