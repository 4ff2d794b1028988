"""The G-flocking GA: end to end on a tiny budget, kill/resume, outputs and their errors."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.params import WEIGHT_NAMES
from flock_envs.rulesets import RulesFileError, load_rules
from optimizers import ga as ga_module
from optimizers.commands import optimize
from optimizers.evaluators import EpisodeSpec, InProcessEvaluator, PoolEvaluator
from optimizers.ga import GAConfig, build_ga, resume_ga, run_ga, to_pygad_fitness
from optimizers.results import HELD_OUT_SEEDS, TRAIN_SEED_LOW, History, load_results, write_best_rules

from conftest import kill_then_resume

TINY = dict(n_agents=5, generations=2, population=5, parents_mating=2, eval_seeds=2, final_seeds=3,
            sim={"time_limit": 20.0})


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ga") / "tiny"
    return run_ga(GAConfig(**TINY), out, progress=False, command="test tiny run")


def copy_run(result, tmp_path) -> Path:
    return Path(shutil.copytree(result.out_dir, tmp_path / "copy"))


def test_initial_population_holds_bream_and_seeded_random_rules():
    cfg = GAConfig(**TINY)
    pop = build_ga(cfg).population
    assert pop.shape == (5, 20)
    np.testing.assert_array_equal(pop[0], BREAM)
    assert np.all((pop >= 0) & (pop <= 1))
    assert len({tuple(row) for row in pop}) == 5
    np.testing.assert_array_equal(build_ga(cfg).population, pop)  # same seed, same P(0)
    other = build_ga(GAConfig(**{**TINY, "seed": 1})).population
    np.testing.assert_array_equal(other[0], BREAM)
    assert not np.array_equal(other[1:], pop[1:])


def test_config_rejects_unknown_keys_and_bad_values():
    with pytest.raises(ValueError, match="populaton"):
        GAConfig.from_dict({"populaton": 8})
    with pytest.raises(ValueError, match="time_limt"):
        GAConfig(sim={"time_limt": 20})
    with pytest.raises(ValueError, match="keep_elitism = 5"):
        GAConfig(population=5, parents_mating=2, keep_elitism=5)
    with pytest.raises(ValueError, match="mutation_rate"):
        GAConfig(mutation_rate=1.5)
    with pytest.raises(ValueError, match="crossover_type 'blend'"):
        GAConfig(crossover_type="blend")
    cfg = GAConfig(**TINY)
    assert GAConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_tiny_run_end_to_end(tiny_run):
    out = tiny_run.out_dir
    for name in ("best_rules.json", "history.jsonl", "report.md", "run.json"):
        assert (out / name).is_file(), name
    assert not list(out.glob("*.pkl"))  # no pickles: the history is the checkpoint
    hist = tiny_run.history
    assert [r["generation"] for r in hist] == [0, 1, 2]
    seen = set()
    for r in hist:
        assert r["best_fitness"] <= r["mean_fitness"] <= r["worst_fitness"]
        assert set(flock_envs.METRIC_NAMES) <= set(r["best_metrics"])
        assert len(r["eval_seeds"]) == 2 and min(r["eval_seeds"]) >= TRAIN_SEED_LOW
        seen.update(r["eval_seeds"])
    assert len(seen) == 6 and not seen & set(HELD_OUT_SEEDS)  # fresh seeds, never the held-out ones
    # The recorded best of each generation is honest: flying it again on its seeds gives its score.
    last = hist[-1]
    again = evaluate(last["best_weights"], n_agents=5, seeds=last["eval_seeds"], time_limit=20.0)
    assert again.fitness[0] == pytest.approx(last["best_fitness"], rel=1e-12)
    # The result is the generation champion with the lowest mean F on the final seeds.
    sel = json.loads((out / "best_rules.json").read_text())["meta"]["selection"]
    assert len(sel["seeds"]) == 3 and not set(sel["seeds"]) & (seen | set(HELD_OUT_SEEDS))
    champions = np.unique([r["best_weights"] for r in hist], axis=0)
    final = evaluate(champions, n_agents=5, seeds=sel["seeds"], time_limit=20.0)
    assert tiny_run.best_fitness == pytest.approx(final.fitness.min(), rel=1e-12)
    np.testing.assert_array_equal(tiny_run.best_weights, champions[np.argmin(final.fitness)])
    # The report compares with BREAM on the held-out seeds.
    report = (out / "report.md").read_text()
    assert "BREAM" in report and "1000..1029" in report
    held = evaluate(np.vstack([BREAM, tiny_run.best_weights]), n_agents=5, seeds=HELD_OUT_SEEDS, time_limit=20.0)
    assert tiny_run.held_out["bream_fitness"] == pytest.approx(held.fitness[0], rel=1e-12)
    assert tiny_run.held_out["fitness"] == pytest.approx(held.fitness[1], rel=1e-12)


def test_every_individual_is_rescored_on_the_generation_seeds(tiny_run, tmp_path):
    # PyGAD would reuse the elites' fitness from the previous generation's seeds; ours may not.
    for record in tiny_run.history:
        fresh = evaluate(record["population"], n_agents=5, seeds=record["eval_seeds"], time_limit=20.0)
        np.testing.assert_allclose(record["pygad_fitness"], to_pygad_fitness(fresh.fitness), rtol=1e-12)


def test_best_rules_round_trip_with_provenance(tiny_run, tmp_path):
    vec, meta = load_rules(tiny_run.out_dir / "best_rules.json")
    np.testing.assert_array_equal(vec, tiny_run.best_weights)
    doc = json.loads((tiny_run.out_dir / "best_rules.json").read_text())
    assert sorted(f"{r}.{t}" for r, terms in doc["weights"].items() for t in terms) == sorted(WEIGHT_NAMES)
    assert meta["command"] == "test tiny run" and meta["seed"] == 0
    assert meta["flock_envs_version"] == flock_envs.__version__
    assert meta["config"] == GAConfig(**TINY).run_config().to_dict()
    assert meta["best_fitness"] == tiny_run.best_fitness
    loaded = load_results(tiny_run.out_dir)
    np.testing.assert_array_equal(loaded.best_weights, vec)
    assert loaded.history == tiny_run.history
    path = write_best_rules(tmp_path, vec, {"seed": 7}, name="again")
    vec2, meta2 = load_rules(path)
    np.testing.assert_array_equal(vec2, vec)
    assert meta2["seed"] == 7 and meta2["name"] == "again"


def test_malformed_and_out_of_range_rules_files(tiny_run, tmp_path):
    doc = json.loads((tiny_run.out_dir / "best_rules.json").read_text())
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "flock_envs.rules/1", "weights": ')
    with pytest.raises(RulesFileError, match="bad.json.*not valid JSON"):
        load_rules(bad)
    doc["weights"]["confined"]["target"] = 1.5
    bad.write_text(json.dumps(doc))
    with pytest.raises(RulesFileError, match=r"confined\.target = 1\.5 is outside"):
        load_rules(bad)
    del doc["weights"]["near_target"]
    bad.write_text(json.dumps(doc))
    with pytest.raises(RulesFileError, match="missing rule.*near_target"):
        load_results(_with_rules(tmp_path, doc))


def _with_rules(tmp_path: Path, doc: dict) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    (run / "best_rules.json").write_text(json.dumps(doc))
    return run


def test_out_of_range_gene_is_a_clear_error(tmp_path, monkeypatch):
    def bad_population(config=None, *, population, **_):
        pop = np.vstack([BREAM] * population)
        pop[1, 3] = 1.5
        return pop

    monkeypatch.setattr(ga_module, "initial_population", bad_population)
    with pytest.raises(ValueError, match=r"tuner 'ga', round 0: population\[1\] free_flight\.obstacle_avoidance = 1\.5 is outside"):
        run_ga(GAConfig(**TINY), tmp_path / "run", progress=False)


def test_a_history_that_is_not_this_runs_is_refused_naming_the_line(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path)
    path = run / "history.jsonl"
    lines = path.read_text().splitlines()

    def resume_with(changed_line: int, change) -> None:
        rec = json.loads(lines[changed_line])
        change(rec)
        path.write_text("\n".join([*lines[:changed_line], json.dumps(rec), *lines[changed_line + 1:]]) + "\n")
        resume_ga(run, progress=False)

    with pytest.raises(ValueError, match="line 2: best_weights is not a member"):
        resume_with(1, lambda r: r.update(best_weights=[0.5] * 20))
    with pytest.raises(ValueError, match="line 1: its eval_seeds are not this run's"):
        resume_with(0, lambda r: r.update(eval_seeds=[10001, 10002]))
    with pytest.raises(ValueError, match="line 3 is not generation 2"):
        resume_with(2, lambda r: r.update(generation=7))
    with pytest.raises(ValueError, match="line 2 does not match this run's ga"):
        def tamper(r):
            r["population"][3][0] = 0.123
        resume_with(1, tamper)
    with pytest.raises(ValueError, match="line 1: no population"):
        resume_with(0, lambda r: r.pop("population"))


def test_a_crafted_file_cannot_run_code_on_resume(tiny_run, tmp_path):
    # Nothing a resume reads is unpickled: a pickle dropped into the run folder is never opened.
    run = copy_run(tiny_run, tmp_path)
    (run / "checkpoint_g0002.pkl").write_bytes(b"cos\nsystem\n(S'touch /tmp/pwned'\ntR.")
    (run / "checkpoint.json").write_text(json.dumps({"checkpoint": "checkpoint_g0002.pkl"}))
    res = resume_ga(run, progress=False)
    np.testing.assert_array_equal(res.best_weights, tiny_run.best_weights)
    assert (run / "checkpoint_g0002.pkl").exists()  # a file the run did not write is left alone


def test_resume_without_any_recorded_generation_says_so(tiny_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path)
    (run / "history.jsonl").unlink()
    res = resume_ga(run, progress=False)
    assert "no generation recorded yet" in capsys.readouterr().err
    np.testing.assert_array_equal(res.best_weights, tiny_run.best_weights)  # same seed, same result


def test_out_dir_holding_a_run_is_refused(tiny_run):
    with pytest.raises(ValueError, match="already holds run.json"):
        run_ga(GAConfig(**TINY), tiny_run.out_dir, progress=False)


def test_history_drops_a_torn_last_line_and_truncates(tmp_path):
    hist = History(tmp_path / "h.jsonl")
    for g in range(3):
        hist.append({"generation": g, "best_fitness": float(g)})
    with open(hist.path, "a") as fh:
        fh.write('{"generation": 3, "best')  # a write cut short by a kill
    assert [r["generation"] for r in hist.read()] == [0, 1, 2]
    assert [r["generation"] for r in hist.truncate(1)] == [0, 1]
    assert hist.path.read_text().count("\n") == 2
    hist.path.write_text('{"generation": 0}\nxx\n{"generation": 1}\n')
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        hist.read()


@pytest.mark.parametrize("objective", ["fitness", "dominance"])
def test_pool_evaluator_matches_in_process(objective):
    # Two sizes, and (dominance) the reference row split off after the pool's chunks come back.
    spec = EpisodeSpec(sizes=(5, 7), config={"time_limit": 10.0}, objective=objective)
    weights = np.vstack([BREAM, np.random.default_rng(0).random((2, 20))])
    with InProcessEvaluator(spec) as one, PoolEvaluator(spec, workers=2) as pool:
        a, b = one(weights, (11, 12)), pool(weights, (11, 12))
    np.testing.assert_array_equal(a.objective, b.objective)
    for n in (5, 7):
        assert a.per_size[n].keys() == b.per_size[n].keys()
        for k in a.per_size[n]:
            np.testing.assert_array_equal(a.per_size[n][k], b.per_size[n][k])
            # Each size's rows are what evaluate gives for that size alone.
            np.testing.assert_array_equal(a.per_size[n][k], evaluate(weights, n_agents=n, seeds=[11, 12],
                                                                     time_limit=10.0).per_seed[k])


def _parse(argv):
    parser = argparse.ArgumentParser(prog="gflock")
    optimize.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_cli_refuses_flags_it_would_ignore(tiny_run):
    args = _parse(["optimize", "--resume", str(tiny_run.out_dir), "--population", "8"])
    with pytest.raises(ValueError, match="drop --population"):
        args.func(args)
    args = _parse(["optimize", "--method", "ppo", "--out", "x", "--keep-elitism", "2"])
    with pytest.raises(ValueError, match="--keep-elitism do not apply to --method ppo"):
        args.func(args)
    with pytest.raises(SystemExit):
        _parse(["optimize", "--out", "x", "--resume", "y"])


def test_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
    flags = ["--n-agents", "10", "--generations", "8", "--population", "6", "--parents-mating", "3",
             "--eval-seeds", "2", "--time-limit", "40", "--seed", "3", "--no-progress"]
    killed = tmp_path / "killed"
    done = kill_then_resume(flags, killed)
    assert "selected rules: fitness" in done.stdout and str(killed) in done.stdout

    reference = run_ga(GAConfig(n_agents=10, generations=8, population=6, parents_mating=3, eval_seeds=2,
                                seed=3, sim={"time_limit": 40}), tmp_path / "reference", progress=False)
    resumed = load_results(killed)
    np.testing.assert_array_equal(resumed.best_weights, reference.best_weights)
    assert resumed.meta["best_fitness"] == reference.best_fitness
    assert resumed.meta["held_out"]["fitness"] == reference.held_out["fitness"]
    assert "resumed_with" in resumed.meta

    def comparable(records):
        return [{k: v for k, v in r.items() if k not in ("wall_s", "elapsed_s")} for r in records]

    assert [r["generation"] for r in resumed.history] == list(range(9))
    assert comparable(resumed.history) == comparable(reference.history)


@pytest.mark.parametrize("mutation_type", ["polynomial", "random"])
def test_mutation_really_perturbs_within_bounds(mutation_type):
    # PyGAD 3.9's polynomial mutation is a silent no-op when a gene_space is given: guard it.
    from optimizers.ga import build_ga
    ga = build_ga(GAConfig(**{**TINY, "mutation_type": mutation_type, "mutation_rate": 0.3}))
    mutated = ga.mutation(np.tile(BREAM, (16, 1)))
    changed = np.abs(mutated - BREAM) > 1e-12
    assert changed.mean() > 0.1
    assert mutated.min() >= 0.0 and mutated.max() <= 1.0
    if mutation_type == "polynomial":  # local steps, not redraws
        assert np.median(np.abs(mutated - BREAM)[changed]) < 0.1


def test_the_ga_uses_no_private_pygad_member(tmp_path, monkeypatch):
    # PyGAD's run() reaches the loop through the public cal_pop_fitness / fitness_func only.
    import pygad

    def private(*args, **kwargs):
        raise AssertionError("PyGAD's private _evaluate_fitness was called")

    monkeypatch.setattr(pygad.GA, "_evaluate_fitness", private, raising=False)
    res = run_ga(GAConfig(**{**TINY, "final_seeds": 0}), tmp_path / "run", progress=False)
    assert [r["generation"] for r in res.history] == [0, 1, 2]
