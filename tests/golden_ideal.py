"""Fingerprints of ideal episodes (every realism option off), pinned before the options landed.

``tests/test_realism.py`` compares today's code with ``tests/data/ideal_golden.json``;
``python tests/golden_ideal.py`` rewrites that file (only ever on purpose: a change of the
ideal physics, e.g. re-shipped rules, must be a deliberate decision).
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import sys

import numpy as np

GOLDEN = pathlib.Path(__file__).with_name("data") / "ideal_golden.json"


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:32]


def fingerprints() -> dict[str, dict[str, str]]:
    """``{case: {what: digest or float.hex}}`` of a few ideal episodes over every face."""
    import flock_envs
    from flock_envs import BREAM, brian, evaluate
    from flock_envs.envs.parallel_env import GFlockParallelEnv

    out: dict[str, dict[str, str]] = {}
    w = np.stack([BREAM, brian()])
    cases = {
        "tunnel_n30": dict(scenario="tunnel", n_agents=30, seeds=[1000, 1001]),
        "tunnel_r3_model": dict(scenario="tunnel", n_agents=20, seeds=[7], blocked_lookahead=0.0),
        "random_n20": dict(scenario="random", n_agents=20, seeds=[3, 4]),
        "moving_n20": dict(scenario="moving", n_agents=20, seeds=[5], time_limit=80.0),
        "open_n60": dict(scenario="open", n_agents=60, seeds=[2], time_limit=60.0),
    }
    for name, kw in cases.items():
        ev = evaluate(w, return_series=True, **kw)
        s = ev.final_state
        out[name] = {"state": _digest(s.pos, s.vel, s.alive, s.arrived, s.death_time, s.arrival_time),
                     "series": _digest(ev.series.gamma, ev.series.n_active, ev.series.anisotropy),
                     **{k: float(v[0]).hex() + "," + float(v[-1]).hex() for k, v in ev.metrics.items()}}
    # the Python step loop (a recorded trajectory) and the PettingZoo face (external dv)
    ev = evaluate(brian(), n_agents=12, seeds=[9], record_trajectory=True, time_limit=40.0)
    out["trajectory"] = {"positions": _digest(*[p for p, _, _ in ev.trajectory]),
                         "fitness": float(ev.fitness[0]).hex()}
    env = GFlockParallelEnv(n_agents=8, time_limit=20.0)
    obs, _ = env.reset(seed=11)
    rng = np.random.default_rng(0)
    seen = [np.stack([obs[a] for a in env.agents])]
    while env.agents:
        actions = {a: env.action_space(a).sample() * 0 + rng.uniform(-1, 1, 2).astype(np.float32)
                   for a in env.agents}
        obs, *_ = env.step(actions)
        if env.agents:
            seen.append(np.stack([obs[a] for a in env.agents]))
    out["pettingzoo"] = {"observations": _digest(*seen)}
    del flock_envs
    return out


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps(fingerprints(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}", file=sys.stderr)
