"""``gflock simulate`` and ``gflock reproduce`` (Table I, Figs. 3-4), end to end on tiny budgets."""

import csv
import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import flock_envs as fe
from flock_envs.params import weights_from_dict
from flock_envs.rulesets import rules_document
from optimizers import cli
from optimizers.reproduce import (HELD_OUT_SEEDS, MODELS, held_out_seeds, paired_comparison, reproduce,
                                  sign_flip_p_value)
from optimizers.results import BEST_RULES_FILE

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "reproduce_table1.py"
#: A short episode keeps every test here fast; the physics is the same at any length.
SHORT = ["--time-limit", "20"]


def _brian_like(seed=3):
    """A rules vector distinct from BREAM (any valid one: the test checks the bookkeeping)."""
    rng = np.random.default_rng(seed)
    return np.clip(np.asarray(fe.BREAM) + rng.normal(0.0, 0.15, 20), 0.0, 1.0)


# ----------------------------------------------------------------------------- simulate
def test_simulate_writes_gif_png_json_and_prints_every_metric(tmp_path, capsys):
    gif, png, js = tmp_path / "a" / "out.gif", tmp_path / "out.png", tmp_path / "m.json"
    rc = cli.main(["simulate", "--n-agents", "5", "--seeds", "3", "4", *SHORT, "--gif", str(gif),
                   "--png", str(png), "--json", str(js), "--max-frames", "12", "--width", "300"])
    assert rc == 0
    out = capsys.readouterr().out
    ev = fe.evaluate(fe.BREAM, n_agents=5, seeds=[3, 4], time_limit=20)
    assert ev.metrics.keys() >= {*fe.METRIC_NAMES, "arrival_rate", "episode_time", "time_factor"}
    for name, value in ev.metrics.items():  # every metric, every fitness factor, as its own row
        assert f"| {name} | {value[0]:.4g} |" in out
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.size[0] == 300
        assert 2 <= im.n_frames <= 12
    with Image.open(png) as im:
        assert im.format == "PNG"
    doc = json.loads(js.read_text())
    assert doc["seeds"] == [3, 4] and doc["label"] == "BREAM"
    assert weights_from_dict(doc["weights"]) == pytest.approx(np.asarray(fe.BREAM))
    for name in ev.metrics:
        assert doc["per_seed"][name] == pytest.approx(ev.per_seed[name][0], rel=1e-12, abs=0)


def test_simulate_defaults_fly_bream_on_the_tunnel_and_write_simulate_gif(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", *SHORT, "--max-frames", "10"]) == 0
    out = capsys.readouterr().out
    assert "BREAM: 20 robots, scenario 'tunnel', seeds [0]" in out
    fitness = fe.evaluate(fe.BREAM, n_agents=20, seeds=[0], time_limit=20).fitness[0]
    assert f"| fitness | {fitness:.4g} |" in out
    with Image.open(tmp_path / "simulate.gif") as im:
        assert im.n_frames > 1


def test_simulate_rules_file_is_what_it_flies(tmp_path, capsys):
    w = _brian_like()
    path = fe.save_rules(tmp_path / "r.json", w, name="mine")
    assert cli.main(["simulate", "--rules", str(path), "--n-agents", "4", *SHORT, "--no-gif"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("## mine: 4 robots")
    fitness = fe.evaluate(w, n_agents=4, seeds=[0], time_limit=20).fitness[0]
    assert f"| fitness | {fitness:.4g} |" in out
    assert not (tmp_path / "simulate.gif").exists()


def test_simulate_policy_flies_the_learned_policy(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from optimizers.rl import evaluate_policy, train_ppo

    policy = train_ppo(n_agents=3, timesteps=64, out_path=tmp_path / "p.zip", progress=False, n_swarms=1,
                       time_limit=5, ppo_kwargs=dict(n_steps=32, batch_size=32, n_epochs=1))
    js = tmp_path / "m.json"
    assert cli.main(["simulate", "--policy", str(policy), "--n-agents", "4", *SHORT, "--no-gif",
                     "--json", str(js)]) == 0
    assert capsys.readouterr().out.startswith("## policy p.zip: 4 robots")
    ev = evaluate_policy(policy, n_agents=4, seeds=[0], time_limit=20)
    doc = json.loads(js.read_text())
    assert doc["weights"] is None
    assert doc["metrics"]["fitness"] == pytest.approx(ev.fitness[0], rel=1e-12)


@pytest.mark.parametrize("content, message", [
    (None, "cannot read rules file"),
    ("{not json", "not valid JSON"),
    ("WEIGHT", "confined.target"),
])
def test_simulate_bad_rules_file_exits_2_naming_the_file(tmp_path, capsys, content, message):
    path = tmp_path / "broken_rules.json"
    if content == "WEIGHT":  # one gene out of [0, 1]
        doc = rules_document(fe.BREAM, name="x")
        doc["weights"]["confined"]["target"] = 1.5
        content = json.dumps(doc)
    if content is not None:
        path.write_text(content)
    rc = cli.main(["simulate", "--rules", str(path), "--no-gif"])
    err = capsys.readouterr().err
    assert rc == 2
    assert str(path) in err and message in err
    assert "Traceback" not in err


def test_simulate_brian_for_a_size_without_shipped_rules_flies_the_generalist(capsys):
    assert cli.main(["simulate", "--rules", "brian", "--n-agents", "7", "--seeds", "1", "--no-gif",
                     "--time-limit", "10"]) == 0
    assert "generalist" in capsys.readouterr().out


# ----------------------------------------------------------------------------- statistics
def test_sign_flip_p_value_is_exact_for_few_seeds():
    rng = np.random.default_rng(0)
    # All of 5 differences negative: only the all-minus and all-plus sign vectors are as extreme.
    assert sign_flip_p_value(-np.arange(1.0, 6.0), rng) == pytest.approx(2 / 32)
    # Differences [-3, 1], |mean| 1: the 4 sign vectors give |mean| 1, 2, 2, 1, all as extreme.
    assert sign_flip_p_value(np.array([-3.0, 1.0]), rng) == pytest.approx(1.0)
    assert sign_flip_p_value(np.zeros(4), rng) == 1.0
    # Beyond the exact range: sampled, the observed vector counted in.
    p = sign_flip_p_value(-np.ones(30), rng, n_samples=999)
    assert 1 / 1000 <= p < 0.01


def test_paired_comparison_change_ci_and_verdicts():
    rng = np.random.default_rng(0)
    half = paired_comparison([2.0] * 6, [1.0] * 6, rng=rng)
    assert half.change == pytest.approx(-0.5)
    assert (half.ci_low, half.ci_high) == pytest.approx((-0.5, -0.5))
    assert half.p_value == pytest.approx(2 / 64) and half.verdict == "better" and half.improves
    assert paired_comparison([1.0, 2.0, 3.0], [2.0, 3.0, 4.0], rng=rng).verdict == "worse, n.s."
    same = paired_comparison([0.0, 0.0], [0.0, 0.0], rng=rng)
    assert (same.change, same.verdict, same.improves) == (0.0, "equal", False)
    swapped = paired_comparison([1.0, 2.0], [2.0, 1.0], rng=rng)  # differences cancel: same mean
    assert (swapped.change, swapped.p_value, swapped.verdict) == (0.0, 1.0, "equal")
    from_zero = paired_comparison([0.0, 0.0, 0.0], [0.1, 0.2, 0.0], rng=rng)
    assert from_zero.change == np.inf and from_zero.verdict == "worse, n.s."
    sd = paired_comparison([1.0, 2.0, 4.0], [1.0, 1.0, 1.0], rng=rng)
    assert sd.bream_sd == pytest.approx(np.std([1.0, 2.0, 4.0], ddof=1)) and sd.brian_sd == 0.0
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        paired_comparison([1.0, 2.0], [1.0], rng=rng)


# ----------------------------------------------------------------------------- reproduce
def _read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("entry, time_limit", [("cli", 20), ("script", 5)])
def test_reproduce_quick_writes_table_and_figures_matching_evaluate(tmp_path, capsys, monkeypatch, entry,
                                                                    time_limit):
    w = _brian_like()
    fe.save_rules(tmp_path / "rules" / "brian_n5.json", w, name="test_brian")
    out = tmp_path / "out"
    argv = ["--quick", "--sizes", "5", "--seeds", "2", "--time-limit", str(time_limit),
            "--brian-dir", str(tmp_path / "rules"), "--out", str(out), "--no-progress"]
    if entry == "cli":
        assert cli.main(["reproduce", *argv]) == 0
    else:  # the thin wrapper runs the same function
        monkeypatch.setattr(sys, "argv", [str(SCRIPT), *argv, "--no-figures"])
        with pytest.raises(SystemExit) as exit_info:
            runpy.run_path(str(SCRIPT), run_name="__main__")
        assert exit_info.value.code == 0
    printed = capsys.readouterr().out
    seeds = held_out_seeds(2)
    assert seeds == HELD_OUT_SEEDS[:2]
    ev = fe.evaluate(np.stack([fe.BREAM, w]), n_agents=5, seeds=seeds, time_limit=time_limit)

    (row,) = _read_csv(out / "table.csv")
    assert int(row["n_agents"]) == 5 and int(row["n_seeds"]) == 2
    for m in fe.METRIC_NAMES:
        for i, model in enumerate(MODELS):
            values = ev.per_seed[m][i]
            assert float(row[f"{m}_{model}_mean"]) == pytest.approx(values.mean(), rel=1e-12, abs=1e-12)
            assert float(row[f"{m}_{model}_sd"]) == pytest.approx(np.std(values, ddof=1), rel=1e-9, abs=1e-12)

    table = (out / "table.md").read_text()
    assert table in printed
    assert "| Num-5 |" in table and "Fitness BRIAN" in table and "-99.9 %" in table  # paper column
    bream_f, brian_f = ev.per_seed["fitness"].mean(axis=1)
    assert f"{bream_f:.4g} ±" in table and f"{brian_f:.4g} ±" in table

    changes = {r["metric"]: r for r in _read_csv(out / "changes.csv")}
    assert set(changes) == set(fe.METRIC_NAMES)
    expect = ev.per_seed["aggregation"].mean(axis=1)
    assert float(changes["aggregation"]["change"]) == pytest.approx(expect[1] / expect[0] - 1, rel=1e-9)

    doc = json.loads((out / "results.json").read_text())
    assert doc["seeds"] == list(seeds)
    size = doc["sizes"]["5"]
    assert size["brian_source"] == str(tmp_path / "rules" / "brian_n5.json")
    assert weights_from_dict(size["rules"]["BRIAN"]) == pytest.approx(w)
    assert size["per_seed"]["BRIAN"]["death_rate"] == pytest.approx(ev.per_seed["death_rate"][1])

    figures = [out / "fig3_traces.png", out / "fig4_uniformity.png"]
    if entry == "cli":
        for fig in figures:
            with Image.open(fig) as im:
                assert im.format == "PNG" and im.size[0] > 300
    else:
        assert not any(f.exists() for f in figures)


def test_reproduce_optimize_flies_the_ga_best_rules(tmp_path):
    rep = reproduce(tmp_path, sizes=(4,), seeds=held_out_seeds(2), optimize=True, generations=1,
                    population=4, figures=False, progress=False, time_limit=10)
    best, _ = fe.load_rules(tmp_path / "n4" / BEST_RULES_FILE)
    (result,) = rep.results
    assert result.weights[1] == pytest.approx(best)
    assert result.weights[0] == pytest.approx(np.asarray(fe.BREAM))
    again = fe.evaluate(best, n_agents=4, seeds=held_out_seeds(2), time_limit=10)
    assert result.evaluation.per_seed["fitness"][1] == pytest.approx(again.per_seed["fitness"][0], rel=1e-12)


def test_reproduce_bad_inputs_are_named(tmp_path, capsys):
    rc = cli.main(["reproduce", "--sizes", "5", "--seeds", "2", "--brian-dir", str(tmp_path), "--out",
                   str(tmp_path / "o"), "--no-progress"])
    assert rc == 2
    assert str(tmp_path / "brian_n5.json") in capsys.readouterr().err
    with pytest.raises(ValueError, match="held-out seeds must be below"):
        reproduce(tmp_path, sizes=(5,), seeds=(1000, 10_000), progress=False)
    with pytest.raises(ValueError, match="unknown config key"):
        reproduce(tmp_path, sizes=(5,), seeds=(1000,), progress=False, time_limt=20)
