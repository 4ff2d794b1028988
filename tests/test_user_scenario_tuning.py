"""A user's scenario object (from polygons, or a builder) flies through every tuner, workers included."""

from __future__ import annotations

import numpy as np
import pytest

from flock_envs import BREAM, Scenario, evaluate
from optimizers.cma_es import CMAConfig, run_cma
from optimizers.evaluators import EpisodeSpec, InProcessEvaluator, PoolEvaluator
from optimizers.ga import GAConfig, run_ga
from optimizers.results import load_results

SIM = {"time_limit": 20.0}


def pillars(n_agents, config, rng=None):
    """A module-level builder (so it pickles to spawned workers): two pillars in a walled box."""
    walls = [[[-12, -12], [62, -12], [62, -10], [-12, -10]], [[-12, 10], [62, 10], [62, 12], [-12, 12]],
             [[-12, -10], [-10, -10], [-10, 10], [-12, 10]], [[60, -10], [62, -10], [62, 10], [60, 10]]]
    pillar = [[[20, -5], [20, -1], [24, -1], [24, -5]], [[34, 1], [34, 5], [38, 5], [38, 1]]]  # clockwise
    return Scenario.from_polygons("pillars", walls + pillar, start_low=(-8, -6), start_high=(4, 6),
                                  target=(52, 0), target_radius=4)


def test_pool_workers_fly_a_users_scenario_object_like_this_process():
    fixed = pillars(6, None)
    for scenario in (fixed, pillars):
        spec = EpisodeSpec(scenario=scenario, sizes=(6,), config=SIM, objective="dominance")
        W = np.vstack([BREAM, np.full(20, 0.4)])
        with InProcessEvaluator(spec) as one, PoolEvaluator(spec, workers=2) as pool:
            a, b = one(W, (1, 2)), pool(W, (1, 2))
        np.testing.assert_array_equal(a.objective, b.objective)
        np.testing.assert_array_equal(a.per_seed["fitness"],
                                      evaluate(W, scenario=fixed, n_agents=6, seeds=[1, 2], **SIM).per_seed["fitness"])


def test_ga_with_two_workers_and_cma_tune_a_users_scenario(tmp_path):
    ga = run_ga(GAConfig(scenario=pillars, n_agents=6, generations=1, population=4, eval_seeds=1, final_seeds=2,
                         workers=2, objective="dominance", init="bream", sim=SIM), tmp_path / "ga", progress=False)
    cma = run_cma(CMAConfig(scenario=pillars(6, None), sizes=(6,), generations=2, population=4, eval_seeds=1,
                            final_seeds=2, sim=SIM), tmp_path / "cma", progress=False)
    for res in (ga, cma):
        meta = load_results(res.out_dir).meta
        assert meta["scenario"] == "pillars" and meta["episode"]["scenario"] == "pillars"
        assert "pillars" in (res.out_dir / "report.md").read_text()
        # the held-out report flew the user's map, not the tunnel
        held = evaluate(np.vstack([BREAM, res.best_weights]), scenario=pillars, n_agents=6,
                        seeds=meta["held_out"]["seeds"], **SIM)
        assert meta["held_out"]["sizes"]["6"]["fitness"] == pytest.approx(held.fitness[1], rel=1e-12)


def test_sb3_tuner_takes_a_users_scenario(tmp_path):
    pytest.importorskip("sb3_contrib")
    from optimizers.sb3_tuner import run_sb3

    res = run_sb3(method="ars", generations=1, population=4, out_dir=tmp_path / "ars", scenario=pillars,
                  n_agents=6, config=SIM, progress=False)
    assert load_results(res.out_dir).meta["scenario"] == "pillars"


def test_a_name_registered_in_this_process_reaches_spawned_workers():
    from flock_envs.scenarios import SCENARIOS, register_scenario

    register_scenario("pillars-test", pillars, overwrite=True)
    try:
        spec = EpisodeSpec(scenario="pillars-test", sizes=(6,), config=SIM)
        assert spec.scenario is pillars and spec.scenario_name == "pillars-test"
        with PoolEvaluator(spec, workers=2) as pool:  # the workers never ran register_scenario
            res = pool(np.vstack([BREAM, BREAM]), (1,))
        np.testing.assert_array_equal(res.per_seed["fitness"][0],
                                      evaluate(BREAM, scenario=pillars, n_agents=6, seeds=[1], **SIM).per_seed["fitness"][0])
    finally:
        SCENARIOS.pop("pillars-test", None)


USER_SCRIPT = '''
import sys

from flock_envs import Scenario, register_scenario
from optimizers.ga import GAConfig, run_ga
from optimizers.results import load_results


def pillars(n_agents, config, rng=None):  # defined in the user's __main__
    walls = [[[-12, -12], [62, -12], [62, -10], [-12, -10]], [[-12, 10], [62, 10], [62, 12], [-12, 12]],
             [[-12, -10], [-10, -10], [-10, 10], [-12, 10]], [[60, -10], [62, -10], [62, 10], [60, 10]]]
    pillar = [[[20, -5], [20, -1], [24, -1], [24, -5]], [[34, 1], [34, 5], [38, 5], [38, 1]]]
    return Scenario.from_polygons("pillars", walls + pillar, start_low=(-8, -6), start_high=(4, 6),
                                  target=(52, 0), target_radius=4)


if __name__ == "__main__":
    register_scenario("pillars", pillars)  # only in the parent: the spawned workers never run this line
    res = run_ga(GAConfig(scenario="pillars", n_agents=6, generations=1, population=4, eval_seeds=1,
                          final_seeds=1, workers=2, init="bream", sim={"time_limit": 10.0}), sys.argv[1],
                 progress=False)
    print("scenario", load_results(res.out_dir).meta["scenario"])
'''


def test_a_name_registered_in_a_users_main_tunes_with_two_workers(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "tune_pillars.py"
    script.write_text(USER_SCRIPT)
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    out = subprocess.run([sys.executable, str(script), str(tmp_path / "run")], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "scenario pillars"


def test_a_name_registered_in_this_process_reaches_ray_actors():
    import os
    from pathlib import Path

    ray = pytest.importorskip("ray", reason='Ray is not installed (pip install "flock-envs[ray]")')
    from flock_envs.scenarios import SCENARIOS, register_scenario
    from optimizers.evaluators import RayEvaluator

    here = Path(__file__).resolve().parent
    # the actors import this checkout and this test module (where the builder lives)
    path = os.pathsep.join(p for p in (str(here.parent), str(here), os.environ.get("PYTHONPATH")) if p)
    register_scenario("pillars-ray-test", pillars, overwrite=True)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, "NUMBA_NUM_THREADS": "1"}})
    try:
        spec = EpisodeSpec(scenario="pillars-ray-test", sizes=(6,), config=SIM)
        W = np.vstack([BREAM, np.full(20, 0.4)])
        with RayEvaluator(spec, num_actors=2) as ev:  # the actors never ran register_scenario
            res = ev(W, (1,))
        np.testing.assert_array_equal(res.per_seed["fitness"],
                                      evaluate(W, scenario=pillars, n_agents=6, seeds=[1], **SIM).per_seed["fitness"])
    finally:
        ray.shutdown()
        SCENARIOS.pop("pillars-ray-test", None)
