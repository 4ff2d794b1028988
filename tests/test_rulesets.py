"""BREAM, the shipped BRIAN rules and the rules JSON format."""

import json
from pathlib import Path

import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, brian, evaluate, load_rules, save_rules
from flock_envs.rulesets import RulesFileError, brian_rules, controller_settings, resolve_rules, shipped_sizes


def test_bream_is_one_rule_set_in_every_context():
    assert BREAM.shape == (20,)
    np.testing.assert_array_equal(BREAM.reshape(4, 5), np.tile(BREAM[:5], (4, 1)))
    with pytest.raises(ValueError):
        BREAM[0] = 0.5  # read-only: nobody edits the expert rules by accident


def test_shipped_brian_sizes_and_provenance():
    assert shipped_sizes() == [20, 60, 100]
    for n in [*shipped_sizes(), None]:
        vec, meta = brian_rules(n)
        assert vec.shape == (20,) and (vec >= 0).all() and (vec <= 1).all()
        assert meta["n_agents"] == ([n] if n else [20, 60, 100])
        assert meta["seed"] == 0 and meta["method"] == "cma" and meta["objective"] == "dominance"
        assert meta["command"].startswith("gflock reproduce --optimize")
        assert meta["flock_envs_version"] == "0.1.0"  # made before the braking models' late_own_velocity (0.2)
        assert meta["episode"]["config"] == {}  # tuned under the default SimConfig it is flown with
        assert not np.array_equal(vec, BREAM)
    with pytest.raises(ValueError, match=r"n_agents=30; shipped sizes: \[20, 60, 100\]"):
        brian(30)
    np.testing.assert_array_equal(resolve_rules("brian", 30)[0], brian())  # other sizes: the generalist
    assert resolve_rules("brian", 30)[1] == "BRIAN (generalist)"


@pytest.mark.parametrize("n", [None, 20, 60, 100])
def test_shipped_rules_still_score_what_they_scored(n):
    # Guards against stale rules: a change to the physics or the fitness that the shipped
    # BRIAN was not re-optimised for shows up as a different held-out fitness.
    vec, meta = brian_rules(n)
    held = meta["held_out"]
    for size, summary in held["sizes"].items():
        res = evaluate(np.vstack([BREAM, vec]), n_agents=int(size), seeds=held["seeds"])
        assert res.fitness[0] == pytest.approx(summary["bream_fitness"], rel=1e-9)
        assert res.fitness[1] == pytest.approx(summary["fitness"], rel=1e-9)


@pytest.mark.parametrize("n", [20, 60, 100])
def test_shipped_brian_beats_bream_on_every_metric_on_30_held_out_layouts(n):
    # The paper's claim, checked afresh (not against stored numbers): on the held-out layouts
    # 1000..1029, never used in tuning or selection, brian(n) has lower means than BREAM on all
    # six metrics and at least 90 % lower fitness.
    res = evaluate(np.vstack([BREAM, brian(n)]), n_agents=n, seeds=range(1000, 1030))
    for m in flock_envs.METRIC_NAMES:
        assert res.metrics[m][1] < res.metrics[m][0], m
    assert res.metrics["fitness"][1] <= 0.1 * res.metrics["fitness"][0]


def test_rules_file_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    vec = rng.uniform(0, 1, 20)
    path = save_rules(tmp_path / "r.json", vec, name="mine", meta={"note": "x"})
    back, meta = load_rules(path)
    np.testing.assert_array_equal(back, vec)
    # the model and the controller settings it was saved with (the defaults) come back with it
    assert meta == {"name": "mine", "note": "x", "model": "gflock", "controller": controller_settings(None)}
    doc = json.loads(path.read_text())
    assert doc["weights"]["confined"]["target"] == vec[14]
    assert resolve_rules(path)[1] == "mine" and resolve_rules("bream")[1] == "BREAM"
    assert (path.stat().st_mode & 0o777) == 0o644


@pytest.mark.parametrize("text, match", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "must hold a JSON object"),
    ('{"format": "other", "weights": {}}', "'format' must be"),
    ("MISSING_TERM", r"missing term\(s\) \['target'\]"),
    ("OUT_OF_RANGE", r"confined.repulsion = 1.5 is outside \[0.0, 1.0\]"),
])
def test_malformed_rules_files_are_named(tmp_path, text, match):
    good = json.loads(save_rules(tmp_path / "good.json", BREAM, name="b").read_text())
    if text == "MISSING_TERM":
        del good["weights"]["near_target"]["target"]
        text = json.dumps(good)
    elif text == "OUT_OF_RANGE":
        good["weights"]["confined"]["repulsion"] = 1.5
        text = json.dumps(good)
    bad = tmp_path / "bad.json"
    bad.write_text(text)
    with pytest.raises(RulesFileError, match=match) as info:
        load_rules(bad)
    assert str(bad) in str(info.value)
    with pytest.raises(RulesFileError, match="cannot read"):
        load_rules(tmp_path / "absent.json")


def test_package_exports():
    # Every name in __all__ exists, and the top-level helpers do what they say.
    missing = [name for name in flock_envs.__all__ if not hasattr(flock_envs, name)]
    assert not missing
    # brian(n) is the shipped file's weights, read here without the package's loader
    doc = json.loads((Path(flock_envs.__file__).parent / "rules" / "brian_n60.json").read_text())
    by_hand = [doc["weights"][rule][term] for rule in flock_envs.RULES for term in flock_envs.TERMS]
    np.testing.assert_array_equal(flock_envs.brian(60), by_hand)
    env = flock_envs.parallel_env(n_agents=3, time_limit=2.0)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"] and env.config.time_limit == 2.0
    assert flock_envs.ENV_IDS["tunnel"] in __import__("gymnasium").registry


@pytest.mark.parametrize("n", [None, 20, 60, 100])
def test_shipped_brian_files_record_the_controller_settings_they_were_tuned_with(n):
    # the context model the rules need (blocked_lookahead = 10 m) is written in the file and applied
    from flock_envs.rulesets import CONTROLLER_FIELDS, ruleset

    _, meta = brian_rules(n)
    # (files made before the route settings, the crowd brake, the delay margin and late_own_velocity
    # existed lack them: their defaults, straight f5, no crowd brake and no margin, is what they flew;
    # the paper's model reads no own velocity)
    later = {"route_lookahead", "route_margin", "route_margin_cost", "crowd_brake", "crowd_floor", "guard_delay_margin",
             "guard_delay_horizon", "late_own_velocity"}
    assert set(meta["controller"]) | later == set(CONTROLLER_FIELDS)
    assert meta["controller"]["blocked_lookahead"] == 10.0
    assert meta["model"] == "gflock"
    rs = ruleset("brian" if n else "brian-generalist", n or 20)
    assert rs.config["blocked_lookahead"] == 10.0
