"""Mixed conditions (families x sizes x platforms, per-layout ranges) and the robust tuning run."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.conditions import (TARGET_CELLS, TARGETS, Condition, Conditions, ConditionsResult,
                                   carry_over_score, conditions_from_dicts, evaluate_conditions, targets_met)
from flock_envs.platforms import PLATFORMS, Platform, register_platform
from flock_envs.models import BRAKE

from conftest import ROOT


def test_each_cell_is_what_evaluate_flies_and_the_reference_rides_along():
    mix = Conditions.grid(("tunnel", "random"), (4, 6), (None, "outdoor_drone"), config={"time_limit": 15})
    assert len(mix.cells) == 8 and mix.labels[1] == "tunnel n=4 outdoor_drone time_limit=15"
    W = np.vstack([flock_envs.brian(20), BREAM * 0.5])
    res = evaluate_conditions(W, mix, seeds=[0, 1])
    for k, cell in enumerate(mix.cells):
        direct = evaluate(np.vstack([W, BREAM]), scenario=cell.scenario, n_agents=cell.n_agents, seeds=[0, 1],
                          platform=cell.platform, time_limit=15)
        for m in ("fitness", "death_rate", "arrival_rate"):
            np.testing.assert_array_equal(res.cells[k][m], direct.per_seed[m])
        np.testing.assert_array_equal(res.metric("death_rate", reference=True)[k], direct.metrics["death_rate"][2])
    assert res.metric("fitness").shape == (2, 8)


def test_ranges_are_drawn_per_layout_from_its_seed():
    cell = Condition("tunnel", 5, "outdoor_drone", {"time_limit": 10}, {"comm_delay": (0.0, 0.4),
                                                                        "position_noise": (0.0, 0.1)})
    a, b = cell.fields(3, 0), cell.fields(3, 0)
    assert a == b and 0 <= a["comm_delay"] <= 0.4 and 0 <= a["position_noise"] <= 0.1
    assert cell.fields(4, 0) != a and cell.fields(3, 1) != a  # another layout, another cell: other draws
    only_one = Condition("tunnel", 5, ranges={"comm_delay": (0.0, 0.4)})
    assert only_one.fields(3, 0)["comm_delay"] == a["comm_delay"]  # a field's draw ignores the others
    res = evaluate_conditions(BREAM, cell, seeds=[3, 4])
    for j, s in enumerate((3, 4)):  # each layout flew its own draw, paired for every row
        direct = evaluate(np.vstack([BREAM, BREAM]), n_agents=5, seeds=[s], **cell.fields(s, 0))
        np.testing.assert_array_equal(res.cells[0]["fitness"][:, j], direct.per_seed["fitness"][:, 0])
    with pytest.raises(ValueError, match="'dt' is not a realism option"):
        Condition(ranges={"dt": (0.1, 0.2)})
    with pytest.raises(ValueError, match="low must be <= high"):
        Condition(ranges={"latency": (0.4, 0.2)})
    with pytest.raises(ValueError, match="outside"):
        Condition(ranges={"packet_loss": (0.0, 2.0)})


def test_conditions_round_trip_and_the_score_by_hand():
    mix = Conditions((Condition("random", 7, "ground_robot", {"time_limit": 9.0}, {"latency": (0.0, 0.2)}),))
    assert conditions_from_dicts(json.loads(json.dumps(mix.to_dict()))) == mix

    class Fake:  # two cells, one candidate + the reference
        has_reference = True

        def metric(self, name, reference=False):
            table = {"death_rate": [[0.1, 0.0], [0.5, 0.5]], "arrival_rate": [[0.9, 1.0], [0.5, 0.5]]}.get(
                name, [[1.0, 1.0], [np.e, np.e]])  # quality: candidate 1/e of the reference's
            t = np.array(table)
            return t[-1] if reference else t[:-1]

    # cell 1: 10 * 0.1 + 5 * 0.1 - 0.25 = 1.25; cell 2: 0 + 0 - 0.25 = -0.25; mean 0.5
    np.testing.assert_allclose(carry_over_score(Fake()), [0.5])
    # the death hinge: cell 1's 0.1 is 0.05 above a 5 % target, 20 * 0.05 = 1 more; cell 2 has no deaths
    np.testing.assert_allclose(carry_over_score(Fake(), death_target=0.05, excess_weight=20.0), [1.0])
    np.testing.assert_allclose(carry_over_score(Fake(), death_target=0.2, excess_weight=20.0), [0.5])
    with pytest.raises(ValueError, match="death_target.*got 1.5 and 1.0"):
        carry_over_score(Fake(), death_target=1.5, excess_weight=1.0)
    with pytest.raises(ValueError, match="got 0.01 and inf"):  # inf * 0 would make every cell at its target NaN
        carry_over_score(Fake(), death_target=0.01, excess_weight=float("inf"))


def test_a_brake_model_flies_mixed_conditions():
    mix = Conditions.grid(("tunnel",), (5,), (None, "ground_robot"), config={"time_limit": 10})
    v = BRAKE.embed(BREAM)
    res = evaluate_conditions(v, mix, seeds=2, model=BRAKE)
    ref_only = evaluate_conditions(BREAM, mix, seeds=2, reference=None)
    np.testing.assert_array_equal(res.metric("fitness")[0], ref_only.metric("fitness")[0])  # terms off = paper


def _tune(out, *extra):
    return [sys.executable, str(ROOT / "scripts" / "tune_robust.py"), "--preset", "tiny", "--population", "4",
            "--generations", "4", "--train-seeds", "1", "--validation-seeds", "1", "--finalists", "2",
            "--time-limit", "15", "--warm-start", "4", "--no-progress", "--out", str(out), *extra]


def test_tiny_mixed_run_tunes_and_resumes_after_sigkill_bit_identically(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(_tune(whole), check=True, env=env, capture_output=True, timeout=300)
    proc = subprocess.Popen(_tune(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    history = killed / "history.jsonl"
    deadline = time.monotonic() + 200
    while proc.poll() is None and time.monotonic() < deadline:
        if history.exists() and history.read_text().count("\n") >= 3:  # warm start + 2 generations
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "best_rules.json").exists()
    refused = subprocess.run(_tune(killed), env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--resume" in refused.stderr  # never restarts over a run
    subprocess.run(_tune(killed, "--resume"), check=True, env=env, capture_output=True, timeout=300)
    assert (whole / "history.jsonl").read_text() == history.read_text()
    a, b = (json.loads((d / "best_rules.json").read_text()) for d in (whole, killed))
    assert a["meta"].pop("command").replace(str(whole), "OUT") == b["meta"].pop("command").replace(str(killed), "OUT")
    assert a == b and a["model"] == "gflock-brake" and a["config"]["delay_compensation"] == 1.0
    assert len(a["meta"]["run"]["conditions"]) == 8  # 2 families x 2 sizes x 2 platforms
    rs = flock_envs.load_ruleset(whole / "best_rules.json")
    evaluate(rs, n_agents=4, seeds=1, time_limit=5)  # flies with its model and settings
    bad = subprocess.run(_tune(killed, "--resume", "--population", "5"), env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "settings differ" in bad.stderr and "population" in bad.stderr


def test_several_seeds_in_one_recipe_ship_the_best_validation_score(tmp_path):
    # --seeds: one resumable run per seed, the best validation score becomes OUT/best_rules.json,
    # with the multi-seed command (what re-makes it) and every seed's score in its meta
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "multi"
    subprocess.run(_tune(out, "--seeds", "1", "2"), check=True, env=env, capture_output=True, timeout=300)
    subs = {s: json.loads((out / f"seed{s}" / "best_rules.json").read_text()) for s in (1, 2)}
    scores = {s: d["meta"]["validation_score"] for s, d in subs.items()}
    best = min(scores, key=lambda s: (scores[s], s))
    doc = json.loads((out / "best_rules.json").read_text())
    assert doc["weights"] == subs[best]["weights"] and doc["params"] == subs[best]["params"]
    assert doc["meta"]["chosen_seed"] == best and doc["meta"]["seed_scores"] == {str(s): v for s, v in scores.items()}
    assert doc["meta"]["command"].endswith(f"--out {out} --seeds 1 2")
    assert doc["meta"]["seed_run"].endswith(f"--seed {best} --out {out / f'seed{best}'}")
    single = tmp_path / "single"
    subprocess.run(_tune(single, "--seed", str(best)), check=True, env=env, capture_output=True, timeout=300)
    assert json.loads((single / "best_rules.json").read_text())["weights"] == doc["weights"]  # the same run


def test_several_seeds_chosen_by_targets_met(tmp_path):
    # --select targets: the seed whose rules meet the most target cells on validation, then the
    # lower mean death rate, then the score; each seed's per-cell rates are recorded
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "multi"
    subprocess.run(_tune(out, "--seeds", "1", "2", "--select", "targets"), check=True, env=env, capture_output=True,
                   timeout=300)
    doc = json.loads((out / "best_rules.json").read_text())
    meta = doc["meta"]
    assert meta["select"] == "targets" and meta["command"].endswith("--seeds 1 2 --select targets")
    assert "--select" not in meta["seed_run"]  # a seed's own run knows nothing of the choice
    for seed, t in meta["seed_targets"].items():
        d, a = np.array(t["death_rate"]), np.array(t["arrival_rate"])
        assert len(d) == 16 and t["met"] == int(((d <= 0.01) & (a >= 0.95)).sum())
        assert t["mean_death_rate"] == pytest.approx(d.mean(), abs=1e-15)
    key = {int(s): (-t["met"], t["mean_death_rate"], meta["seed_scores"][s]) for s, t in meta["seed_targets"].items()}
    assert meta["chosen_seed"] == min(key, key=key.get)
    sub = json.loads((out / f"seed{meta['chosen_seed']}" / "best_rules.json").read_text())
    assert doc["params"] == sub["params"] and doc["weights"] == sub["weights"]
    # the recorded rates are the rules' own flight: one cell flown directly
    rs = flock_envs.load_ruleset(out / "best_rules.json")
    cell = TARGET_CELLS.cells[7]  # tunnel, 100 outdoor drones
    direct = evaluate_conditions(rs.vector[None], [cell], seeds=(2000,), model=rs.model, reference=None,
                                 time_limit=15, **rs.config)
    assert meta["seed_targets"][str(meta["chosen_seed"])]["death_rate"][7] == float(direct.metric("death_rate")[0, 0])
    refused = subprocess.run(_tune(tmp_path / "one", "--select", "targets"), env=env, capture_output=True, text=True)
    assert refused.returncode == 2 and "--select chooses among --seeds runs" in refused.stderr
    refused = subprocess.run(_tune(tmp_path / "one", "--train-seeds", "1001"), env=env, capture_output=True, text=True)
    assert refused.returncode == 2 and "--train-seeds must be <= 1000" in refused.stderr and "got 1001" in refused.stderr


def test_targets_met_by_hand():
    cells = Conditions((Condition("tunnel", 20), Condition("tunnel", 20, "outdoor_drone"),
                        Condition("tunnel", 20, "robotsim_like")))
    # two candidates, two layouts each: per cell metric -> (rows, seeds)
    death = [np.array([[0.0, 0.02], [0.0, 0.0]]), np.array([[0.01, 0.01], [0.05, 0.0]]),
             np.array([[0.2, 0.0], [0.3, 0.1]])]
    arrival = [np.array([[1.0, 1.0], [0.9, 0.9]]), np.array([[0.95, 0.95], [1.0, 1.0]]),
               np.array([[0.0, 0.0], [0.0, 0.0]])]
    res = ConditionsResult(cells, (0, 1), [{"death_rate": d, "arrival_rate": a} for d, a in zip(death, arrival)], False)
    met, mean_deaths = targets_met(res)
    # candidate 0: deaths 1 %, 1 %, 10 % -> all three met (<= 1 %, <= 1 %, <= 10 %), arrivals 100 %, 95 %
    # candidate 1: arrival 90 % misses the first; 2.5 % deaths the second; 20 % the third
    assert met.tolist() == [3, 0]
    np.testing.assert_allclose(mean_deaths, [(0.01 + 0.01 + 0.1) / 3, (0.0 + 0.025 + 0.2) / 3])
    assert len(TARGET_CELLS.cells) == 16 and {c.platform for c in TARGET_CELLS.cells} == set(TARGETS) - {"robotsim_like"}
    register_platform(Platform("test_rover", "a rover", {"wind_speed": 0.5}, {"wind_speed": "a guess"}))
    try:  # a user's platform has no target: named, not guessed
        odd = Conditions((Condition("tunnel", 20, "test_rover"),))
        res = ConditionsResult(odd, (0,), [{"death_rate": np.zeros((1, 1)), "arrival_rate": np.ones((1, 1))}], False)
        with pytest.raises(ValueError, match=r"no target for platform\(s\) \['test_rover'\]"):
            targets_met(res)
    finally:
        PLATFORMS.pop("test_rover")


def test_the_seed_sets_are_disjoint_and_checked():
    from flock_envs.conditions import TEST_SEEDS, VALIDATION_SEEDS, validation_seeds

    assert validation_seeds(2) == (2000, 2001) and validation_seeds(10) == VALIDATION_SEEDS
    assert not set(validation_seeds(1000)) & set(TEST_SEEDS)
    for k in (0, 1001):
        with pytest.raises(ValueError, match=rf"must be in \[1, 1000\], got {k}"):
            validation_seeds(k)
