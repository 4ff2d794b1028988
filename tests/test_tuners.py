"""SB3 tuners, the external-optimizer batch API, the tuning scripts and the comparison.

Tiny budgets: 5 robots, 15 s episodes (nobody reaches the target, which is fine for
plumbing: the fitness still ranks the candidates), a handful of episodes per run.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.rulesets import load_rules
from optimizers.external import BatchObjective, search_space
from optimizers.results import HELD_OUT_SEEDS, TRAIN_SEED_LOW, History

pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from optimizers.sb3_tuner import INSTALL_HINT, SB3Strategy, run_sb3  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = {"time_limit": 15.0}
TINY_FLAGS = ["--n-agents", "5", "--time-limit", "15", "--no-progress"]


def script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def reproduces(weights, fitness: float, seeds) -> bool:
    """``fitness`` is what ``weights`` score on one of ``seeds`` (one episode each)."""
    ev = evaluate(np.tile(weights, (len(seeds), 1)), n_agents=5, seeds=list(seeds), **TINY)
    return bool(np.isclose(np.diag(ev.per_seed["fitness"]), fitness, rtol=1e-9).any())


def reproduces_mean(weights, fitness: float, seeds) -> bool:
    """``fitness`` is the mean fitness ``weights`` score on ``seeds``."""
    ev = evaluate(weights, n_agents=5, seeds=list(seeds), **TINY)
    return bool(np.isclose(ev.per_seed["fitness"][0].mean(), fitness, rtol=1e-9))


# --------------------------------------------------------------------------- SB3 tuners

def test_sb3_actions_map_onto_the_bounds():
    strategy = SB3Strategy("ppo", 3, np.array([[0.0, 1.0], [0.0, 2.0], [-1.0, 1.0]]), population=2,
                           generations=1, seed=0)
    np.testing.assert_array_equal(strategy.to_weights([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.5], [3.0, -3.0, 0.0]]),
                                  [[0.0, 0.0, -1.0], [1.0, 1.0, 0.5], [1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(strategy.to_action([0.5, 2.0, -1.0]), [0.0, 1.0, -1.0])
    strategy.close()


@pytest.mark.parametrize("method", ["ars", "ppo", "sac"])
def test_tiny_sb3_run_writes_the_loops_outputs(method, tmp_path):
    res = run_sb3(method=method, generations=2, population=4, seed=0, out_dir=tmp_path, n_agents=5,
                  config=TINY, final_seeds=0, progress=True)
    history = History(tmp_path / "history.jsonl").read()
    assert [r["generation"] for r in history] == [0, 1] and [r["episodes"] for r in history] == [4, 8]
    assert all(len(r["eval_seeds"]) == 1 and min(r["eval_seeds"]) >= TRAIN_SEED_LOW for r in history)
    assert all(np.shape(r["population"]) == (4, 20) for r in history)
    # final_seeds=0: the answer is the last round's best, and its score is real: flying its
    # weights on that round's layout gives it back.
    assert res.best_objective == history[-1]["best_objective"]
    np.testing.assert_array_equal(res.best_weights, history[-1]["best_weights"])
    assert reproduces_mean(res.best_weights, res.best_objective, history[-1]["eval_seeds"])
    vec, meta = load_rules(tmp_path / "best_rules.json")
    np.testing.assert_array_equal(vec, res.best_weights)
    assert meta["method"] == method and meta["name"] == f"{method}_n5"
    assert meta["held_out"]["seeds"] == list(HELD_OUT_SEEDS)
    assert meta["held_out"]["fitness"] == pytest.approx(res.held_out["fitness"])
    assert f"# Tuning report ({method}" in (tmp_path / "report.md").read_text()
    assert json.loads((tmp_path / "run.json").read_text())["method"] == method


def test_ars_starts_at_bream(tmp_path):
    # With (almost) no exploration noise every candidate is BREAM: the start is BREAM itself,
    # not the zero action (all weights 0.5).
    res = run_sb3(method="ars", generations=1, population=2, seed=1, out_dir=tmp_path, n_agents=5,
                  config=TINY, progress=False, final_seeds=0, hyperparams={"delta_std": 1e-7})
    np.testing.assert_allclose(res.history[0]["population"], [BREAM, BREAM], atol=1e-5)


def test_ars_candidate_score_is_the_mean_over_the_rounds_layouts(tmp_path):
    res = run_sb3(method="ars", generations=1, population=2, eval_seeds=2, seed=2, out_dir=tmp_path,
                  n_agents=5, config=TINY, progress=False, final_seeds=0)
    (record,) = res.history
    assert record["episodes"] == 4 and len(record["eval_seeds"]) == 2
    ev = evaluate(np.array(record["population"]), n_agents=5, seeds=record["eval_seeds"], **TINY)
    np.testing.assert_allclose(record["objective"], ev.per_seed["fitness"].mean(axis=1), rtol=1e-12)


def test_sb3_bad_input_and_missing_extra(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="'cmaes'"):
        run_sb3(method="cmaes", generations=1, population=4, out_dir=tmp_path)
    with pytest.raises(ValueError, match="even population.*population=3"):
        run_sb3(method="ars", generations=1, population=3, out_dir=tmp_path, n_agents=5, config=TINY)
    with pytest.raises(ValueError, match="warp"):
        run_sb3(method="ppo", generations=1, population=4, out_dir=tmp_path, config={"warp": 9})
    with pytest.raises(ValueError, match="generations"):
        run_sb3(method="sac", generations=0, population=4, out_dir=tmp_path)
    assert not any(tmp_path.iterdir())  # refused before anything was written
    monkeypatch.setitem(sys.modules, "sb3_contrib", None)  # as if the extra were not installed
    with pytest.raises(ImportError, match=r'pip install "flock-envs\[sb3\]"'):
        run_sb3(method="ars", generations=1, population=4, out_dir=tmp_path)
    assert INSTALL_HINT == 'pip install "flock-envs[sb3]"'


# --------------------------------------------------------------------------- batch API

def test_search_space_is_the_declared_one():
    space = search_space()
    # rule-major "<rule>.<term>", spelled out independently of params.WEIGHTS
    rules = ("free_flight", "obstacle_side", "confined", "near_target")
    terms = ("repulsion", "alignment", "attraction", "obstacle_avoidance", "target")
    assert space.names == tuple(f"{r}.{t}" for r in rules for t in terms)
    assert space.bounds == flock_envs.weight_bounds()
    np.testing.assert_array_equal(space.x0, BREAM)
    space.x0[0] = 0.0  # a copy: BREAM stays intact
    assert BREAM[0] == 1.0


def test_batch_objective_is_evaluate_on_fresh_common_layouts(tmp_path):
    history = History(tmp_path / "h.jsonl")
    obj = BatchObjective(n_agents=5, seeds_per_call=2, seed=4, history=history, **TINY)
    X = np.vstack([BREAM, np.full(20, 0.5), np.full(20, 0.2)])
    f1 = obj(X)
    seeds1 = obj.last.seeds
    direct = evaluate(X, n_agents=5, seeds=list(seeds1), **TINY)
    np.testing.assert_array_equal(f1, direct.fitness)
    obj(X[:2] + 1e-13)  # a rounding error outside [0, 1] is clipped, not an error
    seeds2 = obj.last.seeds
    assert seeds1 != seeds2 and min(seeds1 + seeds2) >= TRAIN_SEED_LOW  # fresh, never held-out
    assert obj.episodes == 3 * 2 + 2 * 2
    assert obj.best_fitness == min(f1.min(), obj.last.fitness.min())
    assert [e for e, _ in obj.trace] == [6, 10]
    lines = history.read()
    assert [r["generation"] for r in lines] == [0, 1] and lines[0]["eval_seeds"] == list(seeds1)
    assert lines[0]["best_fitness"] == f1.min() and lines[1]["best_so_far_objective"] == obj.best_fitness
    fixed = BatchObjective(n_agents=5, seeds=[7, 8], **TINY)
    fixed(BREAM)
    assert fixed.last.seeds == (7, 8)
    with pytest.raises(ValueError, match=r"action|(weights|population)\[0\] free_flight.repulsion = 1.5"):
        BatchObjective(n_agents=5, clip=False, **TINY)(np.r_[1.5, BREAM[1:]])
    with pytest.raises(ValueError, match="seeds_per_call"):
        BatchObjective(seeds_per_call=0)
    with pytest.raises(ValueError, match="speed"):
        BatchObjective(speed=3.0)


# --------------------------------------------------------------------------- scripts

def test_tune_cma_script(tmp_path, capsys):
    assert script("tune_cma").main(["--budget", "16", "--population", "8", "--out", str(tmp_path),
                                    *TINY_FLAGS]) == 0
    assert "cma: best fitness" in capsys.readouterr().out
    history = History(tmp_path / "history.jsonl").read()
    assert [r["episodes"] for r in history] == [8, 16]
    vec, meta = load_rules(tmp_path / "best_rules.json")
    assert meta["best_fitness"] == min(r["best_fitness"] for r in history)
    assert reproduces(vec, meta["best_fitness"], [s for r in history for s in r["eval_seeds"]])


def test_tune_optuna_script(tmp_path, capsys):
    assert script("tune_optuna").main(["--budget", "8", "--population", "4", "--eval-seeds", "2",
                                       "--out", str(tmp_path), *TINY_FLAGS]) == 0
    assert "optuna: best fitness" in capsys.readouterr().out
    history = History(tmp_path / "history.jsonl").read()
    assert len(history) == 1 and len(history[0]["eval_seeds"]) == 2 and history[0]["episodes"] == 8
    vec, meta = load_rules(tmp_path / "best_rules.json")
    assert meta["method"] == "optuna" and meta["config"]["eval_seeds"] == 2


def test_scripts_say_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "cma", None)
    monkeypatch.setitem(sys.modules, "optuna", None)
    assert script("tune_cma").main(["--budget", "8", "--population", "4", *TINY_FLAGS]) == 2
    assert script("tune_optuna").main(["--budget", "8", "--population", "4", *TINY_FLAGS]) == 2
    err = capsys.readouterr().err
    assert "pip install cma" in err and "pip install optuna" in err


def test_gym_loop_script_vector_and_single_env_agree(tmp_path):
    common = ["--budget", "24", "--population", "4", "--eval-seeds", "2", "--seed", "2", *TINY_FLAGS]
    # The real command line once (subprocess), the single-env face in-process.
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "tune_gym_loop.py"), *common,
                           "--out", str(tmp_path / "vec")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "gym_hill: best fitness" in proc.stdout
    assert script("tune_gym_loop").main([*common, "--single", "--out", str(tmp_path / "one")]) == 0
    vec_h = History(tmp_path / "vec" / "history.jsonl").read()
    one_h = History(tmp_path / "one" / "history.jsonl").read()
    assert len(vec_h) == 3 and all(len(r["eval_seeds"]) == 2 for r in vec_h)
    for a, b in zip(vec_h, one_h):
        assert a["best_weights"] == b["best_weights"] and a["best_fitness"] == pytest.approx(b["best_fitness"])
    v, _ = load_rules(tmp_path / "vec" / "best_rules.json")
    o, _ = load_rules(tmp_path / "one" / "best_rules.json")
    np.testing.assert_array_equal(v, o)
    assert script("tune_gym_loop").main(["--algo", "random", "--budget", "4", "--population", "4",
                                         *TINY_FLAGS]) == 0
    with pytest.raises(ValueError, match="--budget 3"):
        script("tune_gym_loop").main(["--budget", "3", "--population", "4", *TINY_FLAGS])


# --------------------------------------------------------------------------- comparison

def test_compare_optimizers_tiny(tmp_path, capsys):
    from optimizers.rl import train_ppo

    policy = train_ppo(n_agents=5, timesteps=160, seed=0, out_path=tmp_path / "ppo", n_swarms=2,
                       time_limit=4.0, progress=False, ppo_kwargs=dict(n_steps=16, batch_size=40, n_epochs=1))
    out = tmp_path / "cmp"
    assert script("compare_optimizers").main(
        ["--budget", "12", "--population", "4", "--eval-seeds", "1", "--seeds", "0", "--checkpoints", "0.5", "1", "--final-seeds", "2",
         "--policy", str(policy), "--out", str(out), "--n-agents", "5", "--time-limit", "15"]) == 0
    text = (out / "compare.md").read_text()
    assert text in capsys.readouterr().out
    for label in ("BREAM (expert)", "GA (PyGAD)", "NSGA-II (PyGAD)", "ARS (sb3-contrib)", "random search", "CMA-ES",
                  "PPO policy"):
        assert f"| {label} |" in text
    summary = json.loads((out / "compare.json").read_text())
    assert summary["budgets"] == [8, 12]  # half the budget, on the generation grid, and all of it
    with Image.open(out / "convergence.png") as img:
        assert img.format == "PNG" and img.size[0] > 400
    rows = {r["method"]: r for r in summary["rows"]}
    # The GA's own final selection and the comparison's (applied to every method) agree.
    vec, meta = load_rules(out / "runs" / "ga_seed0" / "best_rules.json")
    assert rows["ga"]["held_out"]["12"][0]["fitness"] == pytest.approx(meta["held_out"]["fitness"])
    assert rows["ga"]["training"]["12"][0] == pytest.approx(meta["best_objective"])  # the dominance score
    assert summary["setting"]["objective"] == "dominance" and meta["objective"] == "dominance"
    for method in ("nsga2", "ars", "random", "cma"):  # the answer is one of the run's generation champions
        champs = [r["best_weights"] for r in History(out / "runs" / f"{method}_seed0" / "history.jsonl").read()]
        held = evaluate(np.array(champs), n_agents=5, seeds=list(HELD_OUT_SEEDS), **TINY).fitness
        assert np.isclose(held, rows[method]["held_out"]["12"][0]["fitness"]).any()


def test_compare_unaided_answers_are_the_runs_results(tmp_path):
    out = tmp_path / "cmp"
    assert script("compare_optimizers").main(
        ["--budget", "8", "--population", "4", "--eval-seeds", "1", "--seeds", "1", "--final-seeds", "0", "--methods", "ga", "ars",
         "--out", str(out), "--n-agents", "5", "--time-limit", "15"]) == 0
    rows = {r["method"]: r for r in json.loads((out / "compare.json").read_text())["rows"]}
    for method in ("ga", "ars"):
        vec, meta = load_rules(out / "runs" / f"{method}_seed1" / "best_rules.json")
        assert rows[method]["held_out"]["8"][0]["fitness"] == pytest.approx(meta["held_out"]["fitness"])
