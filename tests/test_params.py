"""The one declaration of every parameter, and what is derived from it."""

import dataclasses

import numpy as np
import pytest

from flock_envs import BREAM, WEIGHT_NAMES, WEIGHTS, weight_bounds
from flock_envs.params import SimConfig, config_table, weights_from_dict, weights_to_dict


def test_weight_layout_is_rule_major():
    assert len(WEIGHTS) == 20 and WEIGHT_NAMES[0] == "free_flight.repulsion"
    assert WEIGHT_NAMES[7] == "obstacle_side.attraction" and WEIGHT_NAMES[19] == "near_target.target"
    assert all(w.index == k for k, w in enumerate(WEIGHTS))
    assert weight_bounds() == [(0.0, 1.0)] * 20


def test_rules_dict_round_trip_and_errors():
    d = weights_to_dict(BREAM)
    assert d["confined"]["obstacle_avoidance"] == 0.5
    np.testing.assert_array_equal(weights_from_dict(d), BREAM)
    broken = {**d, "confined": {k: v for k, v in d["confined"].items() if k != "target"}}
    with pytest.raises(ValueError, match=r"missing term\(s\) \['target'\]"):
        weights_from_dict(broken)
    with pytest.raises(ValueError, match=r"unknown rule\(s\) \['cruise'\]"):
        weights_from_dict({**d, "cruise": d["confined"]})
    with pytest.raises(ValueError, match="must be a number"):
        weights_from_dict({**d, "confined": {**d["confined"], "target": "high"}})


def test_config_declared_once_with_units_and_bounds():
    table = config_table()
    assert {row["name"] for row in table} == {f.name for f in dataclasses.fields(SimConfig)}
    assert all(row["unit"] and row["low"] <= row["default"] <= row["high"] for row in table)
    cfg = SimConfig(dt=0.25, time_limit=10)
    assert cfg.max_steps == 40  # derived, not typed
    with pytest.raises(ValueError, match="unknown config key"):
        SimConfig.from_kwargs(dtt=0.1)
    with pytest.raises(ValueError, match="r_repulsion <= r_alignment"):
        SimConfig(r_repulsion=5.0, r_alignment=4.0)
    with pytest.raises(TypeError, match="must be a number"):
        SimConfig(dt="fast")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dt = 1.0
