"""The Ray backend: actors fly the same numbers as this process, survive a lost actor, drive the GA."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from flock_envs import BREAM
from optimizers.evaluators import EpisodeSpec, InProcessEvaluator, RayEvaluator, check_backend, make_evaluator
from optimizers.ga import GAConfig, run_ga

ray = pytest.importorskip("ray", reason='Ray is not installed (pip install "flock-envs[ray]")')

ROOT = Path(__file__).resolve().parents[1]
SPEC = EpisodeSpec(scenario="tunnel", sizes=(5, 7), config={"time_limit": 12.0}, objective="dominance")


@pytest.fixture(scope="module")
def local_ray():
    # the actors import this checkout (not another install of the package)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, "NUMBA_NUM_THREADS": "1"}})
    yield ray
    ray.shutdown()


def population(p: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.vstack([BREAM, rng.uniform(0, 1, (p - 1, 20))])


def same(a, b) -> None:
    np.testing.assert_array_equal(a.objective, b.objective)
    assert a.per_size.keys() == b.per_size.keys()
    for n in a.per_size:
        for k in a.per_size[n]:
            np.testing.assert_array_equal(a.per_size[n][k], b.per_size[n][k])
    for n in a.reference:
        for k in a.reference[n]:
            np.testing.assert_array_equal(a.reference[n][k], b.reference[n][k])


def test_ray_actors_fly_what_this_process_flies(local_ray):
    W, seeds = population(5), [3, 4]
    expected = InProcessEvaluator(SPEC)(W, seeds)
    with make_evaluator(SPEC, workers=2, backend="ray") as ev:
        assert isinstance(ev, RayEvaluator) and not ev._owns_ray  # joined the fixture's instance
        same(ev(W, seeds), expected)
        same(ev(W[:1], seeds), InProcessEvaluator(SPEC)(W[:1], seeds))  # fewer rows than actors
    assert ray.is_initialized()  # close() leaves an instance it did not start running


def test_a_killed_actor_is_replaced_and_its_rows_flown_again(local_ray):
    W, seeds = population(6, 1), [0, 5]
    expected = InProcessEvaluator(SPEC)(W, seeds)
    with RayEvaluator(SPEC, num_actors=2) as ev:
        same(ev(W, seeds), expected)
        ray.kill(ev._actors[0])  # between calls
        same(ev(W, seeds), expected)
        assert ev.restarts == 1
        # mid-call: kill an actor while the sub-batches fly
        killer = threading.Timer(0.05, lambda: ray.kill(ev._actors[1]))
        killer.start()
        got = ev(W, seeds)
        killer.join()
        same(got, expected)
        assert ev.restarts in (1, 2)  # 1 when the call finished before the kill landed
        same(ev(W, seeds), expected)


def test_too_many_lost_actors_fail_with_a_clear_error(local_ray):
    with RayEvaluator(SPEC, num_actors=1, max_restarts=0) as ev:
        ray.kill(ev._actors[0])
        with pytest.raises(RuntimeError, match="max_restarts = 0"):
            ev(population(2), [0])


def test_more_actors_than_cpus_are_refused(local_ray):
    with pytest.raises(ValueError, match="3 Ray actors x 1 CPU need 3 CPUs, but the Ray cluster has 2"):
        RayEvaluator(SPEC, num_actors=3)
    with RayEvaluator(SPEC, num_actors=1):  # holds one of the two CPUs
        with pytest.raises(RuntimeError, match="did not start within 3 s; the cluster has 0 of 2 CPUs free"):
            RayEvaluator(SPEC, num_actors=2, start_timeout_s=3)
    assert ray.is_initialized()


def test_backend_arguments_are_checked():
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        check_backend("dask", None)
    with pytest.raises(ValueError, match="needs backend 'ray'"):
        check_backend("local", "auto")
    with pytest.raises(ValueError, match="num_actors"):
        RayEvaluator(SPEC, num_actors=0)
    with pytest.raises(ValueError, match="backend"):
        GAConfig(backend="spark")
    with pytest.raises(ValueError, match="needs backend 'ray'"):
        GAConfig(ray_address="auto")


def test_ga_on_two_ray_actors_finds_the_same_rules(local_ray, tmp_path):
    tiny = dict(n_agents=5, generations=2, population=5, parents_mating=2, eval_seeds=2, final_seeds=3,
                sim={"time_limit": 12.0})
    plain = run_ga(GAConfig(**tiny), tmp_path / "local", progress=False)
    on_ray = run_ga(GAConfig(**tiny, backend="ray", workers=2), tmp_path / "ray", progress=False)
    a = json.loads((plain.out_dir / "best_rules.json").read_text())
    b = json.loads((on_ray.out_dir / "best_rules.json").read_text())
    assert a["weights"] == b["weights"]
    run_file = json.loads((on_ray.out_dir / "run.json").read_text())
    assert run_file["config"]["backend"] == "ray" and run_file["config"]["ray_address"] is None


def test_cli_backend_ray_for_ga_nsga2_and_cma(local_ray, tmp_path, capsys):
    from optimizers.cli import main

    pytest.importorskip("cma")
    common = ["--generations", "1", "--population", "4", "--eval-seeds", "1", "--final-seeds", "0",
              "--time-limit", "10", "--backend", "ray", "--workers", "2", "--no-progress"]
    for method in ("ga", "nsga2", "cma"):
        out = tmp_path / method
        assert main(["optimize", "--method", method, "--out", str(out), "--n-agents", "4", *common]) == 0
        assert json.loads((out / "run.json").read_text())["config"]["backend"] == "ray"
    with pytest.raises(SystemExit):  # not a backend
        main(["optimize", "--out", str(tmp_path / "x"), "--backend", "dask"])


def test_missing_ray_says_how_to_install_it(monkeypatch):
    import sys

    from optimizers.evaluators import import_ray

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r'pip install "flock-envs\[ray\]"'):
        import_ray()


def test_a_refused_ray_run_leaves_no_run_json(local_ray, tmp_path, capsys):
    from optimizers.cli import main

    import ray

    cpus = int(ray.cluster_resources().get("CPU", 0))
    out = tmp_path / "run"
    flags = ["--generations", "1", "--population", "4", "--eval-seeds", "1", "--final-seeds", "0",
             "--time-limit", "10", "--backend", "ray", "--n-agents", "4", "--no-progress", "--out", str(out)]
    assert main(["optimize", *flags, "--workers", str(cpus + 6)]) == 2
    assert "CPUs" in capsys.readouterr().err
    assert not (out / "run.json").exists()
    assert main(["optimize", *flags, "--workers", "1"]) == 0  # the same command, fewer workers: no leftovers
