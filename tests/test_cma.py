"""CMA-ES as a first-class method, every method with every objective, mixed sizes, kill/resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flock_envs import BREAM, evaluate
from optimizers.cma_es import CMAConfig, resume_cma, run_cma
from optimizers.evaluators import EpisodeSpec, InProcessEvaluator
from optimizers.ga import GAConfig, initial_population, run_ga
from optimizers.results import HELD_OUT_SEEDS, TRAIN_SEED_LOW, load_results

from conftest import kill_then_resume

SIM = {"time_limit": 15.0}
ROOT = Path(__file__).resolve().parents[1]


def _comparable(records):
    return [{k: v for k, v in r.items() if k not in ("wall_s", "elapsed_s")} for r in records]


@pytest.mark.parametrize("objective", ["fitness", "log_fitness", "dominance"])
def test_cma_tiny_run_with_each_objective(objective, tmp_path):
    cfg = CMAConfig(sizes=(5,), generations=3, population=4, eval_seeds=2, final_seeds=3, objective=objective,
                    sim=SIM)
    res = run_cma(cfg, tmp_path / "run", progress=False, command="test")
    hist = res.history
    assert [r["generation"] for r in hist] == [0, 1, 2]
    for r in hist:
        X = np.array(r["population"])
        assert X.shape == (4, 20) and X.min() >= 0 and X.max() <= 1
        assert min(r["eval_seeds"]) >= TRAIN_SEED_LOW and r["best_objective"] == min(r["objective"])
    np.testing.assert_allclose(np.mean(hist[0]["population"], axis=0), BREAM, atol=0.2)  # started at BREAM
    # The record is honest: the generation's best flown again on its layouts scores its objective.
    spec = EpisodeSpec(sizes=(5,), config=SIM, objective=objective)
    again = InProcessEvaluator(spec)(hist[-1]["best_weights"], hist[-1]["eval_seeds"])
    assert again.objective[0] == pytest.approx(hist[-1]["best_objective"], rel=1e-12)
    # The final selection uses the run's own objective on fresh layouts.
    meta = load_results(res.out_dir).meta
    sel = meta["selection"]
    assert sel["objective"] == objective and len(sel["seeds"]) == 3
    assert not set(sel["seeds"]) & (set(HELD_OUT_SEEDS) | {s for r in hist for s in r["eval_seeds"]})
    champions = np.unique([r["best_weights"] for r in hist], axis=0)
    final = InProcessEvaluator(spec)(champions, sel["seeds"])
    assert res.best_objective == pytest.approx(final.objective.min(), rel=1e-12)
    assert meta["objective"] == objective and meta["method"] == "cma"
    assert meta["held_out"]["seeds"] == list(HELD_OUT_SEEDS) and len(HELD_OUT_SEEDS) >= 30
    report = (res.out_dir / "report.md").read_text()
    assert "5 robots" in report and "1000..1029" in report and f"objective: {objective}" in report


@pytest.mark.parametrize("objective", ["fitness", "log_fitness", "dominance"])
def test_ga_tiny_run_with_each_objective_and_mixed_sizes(objective, tmp_path):
    cfg = GAConfig(sizes=(5, 7), generations=2, population=5, eval_seeds=2, final_seeds=2, objective=objective,
                   init="bream", sim=SIM)
    res = run_ga(cfg, tmp_path / "run", progress=False, command="test")
    meta = load_results(res.out_dir).meta
    assert meta["n_agents"] == [5, 7] and meta["objective"] == objective
    assert set(meta["held_out"]["sizes"]) == {"5", "7"}
    rec = res.history[-1]
    assert set(rec["best_metrics"]) == {"n5", "n7"}
    # Mixed sizes: each size's layouts are common to all candidates; the fitness is the mean over sizes.
    spec = EpisodeSpec(sizes=(5, 7), config=SIM, objective=objective)
    again = InProcessEvaluator(spec)(rec["best_weights"], rec["eval_seeds"])
    assert again.objective[0] == pytest.approx(rec["best_objective"], rel=1e-12)
    per = [evaluate(rec["best_weights"], n_agents=n, seeds=rec["eval_seeds"], **SIM).fitness[0] for n in (5, 7)]
    assert rec["best_fitness"] == pytest.approx(np.mean(per), rel=1e-12)
    assert res.out_dir.joinpath("report.md").read_text().count("robots: held-out metrics") == 2


def test_ga_population_around_bream():
    pop = initial_population(GAConfig(population=9, init="bream", init_sigma=0.02))
    np.testing.assert_array_equal(pop[0], BREAM)
    assert np.abs(pop[1:] - BREAM).max() < 0.15 and pop.min() >= 0
    assert np.abs(initial_population(GAConfig(population=9))[1:] - BREAM).max() > 0.5  # the paper's: uniform


def test_default_parents_mating_fits_every_population():
    assert GAConfig(population=8).parents_mating == 4 and GAConfig().parents_mating == 16
    small = GAConfig(population=2)
    assert (small.parents_mating, small.keep_elitism, small.tournament_size) == (2, 1, 2)


def test_cma_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
    flags = ["--method", "cma", "--sizes", "6", "8", "--generations", "6", "--population", "5", "--eval-seeds", "2",
             "--final-seeds", "2", "--time-limit", "20", "--seed", "4", "--no-progress"]
    killed = tmp_path / "killed"
    kill_then_resume(flags, killed)
    reference = run_cma(CMAConfig(sizes=(6, 8), generations=6, population=5, eval_seeds=2, final_seeds=2, seed=4,
                                  sim={"time_limit": 20}), tmp_path / "reference", progress=False)
    resumed = load_results(killed)
    np.testing.assert_array_equal(resumed.best_weights, reference.best_weights)
    assert resumed.meta["best_objective"] == reference.best_objective and "resumed_with" in resumed.meta
    assert _comparable(resumed.history) == _comparable(reference.history)


def test_cma_resume_refuses_a_history_from_another_run(tmp_path):
    cfg = CMAConfig(sizes=(5,), generations=2, population=4, eval_seeds=1, final_seeds=0, sim=SIM)
    out = run_cma(cfg, tmp_path / "run", progress=False).out_dir
    lines = (out / "history.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    rec["population"][0][0] = 0.123
    (out / "history.jsonl").write_text(json.dumps(rec) + "\n" + lines[1] + "\n")
    with pytest.raises(ValueError, match="line 1 does not match"):
        resume_cma(out, progress=False)
    (out / "history.jsonl").write_text('{"generation": 1}\n')
    with pytest.raises(ValueError, match="line 1 is not generation 0"):
        resume_cma(out, progress=False)
    with pytest.raises(ValueError, match="already holds run.json"):
        run_cma(cfg, out, progress=False)


def test_nsga2_tiny_run_ranks_fronts_of_the_six_metrics(tmp_path):
    from optimizers.cli import main

    out = tmp_path / "nsga2"
    assert main(["optimize", "--method", "nsga2", "--sizes", "5", "6", "--generations", "2", "--population", "6",
                 "--eval-seeds", "2", "--final-seeds", "2", "--time-limit", "15", "--no-progress", "--out", str(out)]) == 0
    meta = load_results(out).meta
    assert meta["config"]["method"] == "nsga2" and meta["objective"] == "dominance"
    # PyGAD saw one objective per (size, metric): 2 x 6 values per individual.
    for record in load_results(out).history:
        assert np.asarray(record["pygad_fitness"]).shape == (6, 12)
    with pytest.raises(ValueError, match="NSGA-II"):
        GAConfig(selection_type="nsga2", objective="fitness")


@pytest.mark.parametrize("objective", ["log_fitness", "dominance"])
def test_sb3_tuner_takes_the_objective(objective, tmp_path):
    pytest.importorskip("sb3_contrib")
    from optimizers.sb3_tuner import SB3Strategy, run_sb3

    res = run_sb3(method="ars", generations=2, population=4, seed=0, out_dir=tmp_path / "ars", sizes=(5, 6),
                  config=SIM, objective=objective, progress=False)
    meta = load_results(res.out_dir).meta
    assert meta["objective"] == objective and set(meta["held_out"]["sizes"]) == {"5", "6"}
    # The loop flew the round on its common layouts at both sizes and scored it with the objective.
    last = res.history[-1]
    spec = EpisodeSpec(sizes=(5, 6), config=SIM, objective=objective)
    expect = InProcessEvaluator(spec)(last["best_weights"], last["eval_seeds"]).objective[0]
    assert last["best_objective"] == pytest.approx(expect, rel=1e-12)
    # SB3's reward is minus the objective (minus log F for the fitness objective).
    strategy = SB3Strategy("ars", 20, np.array([[0.0, 1.0]] * 20), population=2, generations=1, seed=0,
                           objective=objective)
    np.testing.assert_array_equal(strategy.rewards(np.array([0.5, -2.0])), [-0.5, 2.0])
    strategy.close()
    fit = SB3Strategy("ars", 20, np.array([[0.0, 1.0]] * 20), population=2, generations=1, seed=0,
                      objective="fitness")
    np.testing.assert_allclose(fit.rewards(np.array([np.e, 1.0])), [-1.0, 0.0])
    fit.close()


@pytest.mark.parametrize("method", ["ga", "cma"])
def test_optimize_never_overwrites_or_deletes_a_users_files(method, tmp_path):
    from optimizers.cli import main

    out = tmp_path / "d"
    out.mkdir()
    (out / "report.md").write_text("my notes")
    (out / "checkpoint_g9999.pkl").write_bytes(b"my checkpoint")
    assert main(["optimize", "--method", method, "--n-agents", "5", "--generations", "1", "--population", "4",
                 "--time-limit", "10", "--no-progress", "--out", str(out)]) == 2
    assert (out / "report.md").read_text() == "my notes"
    assert (out / "checkpoint_g9999.pkl").read_bytes() == b"my checkpoint"
    (out / "report.md").unlink()  # a folder holding only unrelated files is fine, and they stay
    assert main(["optimize", "--method", method, "--n-agents", "5", "--generations", "1", "--population", "4",
                 "--eval-seeds", "1", "--final-seeds", "0", "--time-limit", "10", "--no-progress",
                 "--out", str(out)]) == 0
    assert (out / "checkpoint_g9999.pkl").read_bytes() == b"my checkpoint"
