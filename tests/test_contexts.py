"""The line-of-sight context model (``blocked_lookahead`` > 0), by hand and against the reference."""

import numpy as np
import pytest

from conftest import make_test_scenario, rect
from flock_envs.params import SimConfig
from flock_envs.scenarios import make_scenario
from flock_envs.sensing import CONFINED, FREE_FLIGHT, NEAR_TARGET, OBSTACLE_SIDE, sense, sense_reference


def _one(pos):
    pos = np.asarray(pos, dtype=float)[None]
    return pos, np.zeros_like(pos), np.ones(pos.shape[:2], dtype=bool)


def test_line_of_sight_is_the_default_context_model():
    assert SimConfig().blocked_lookahead == 10.0


def test_line_of_sight_contexts_by_hand():
    # Target at (100, 0); a block x 40..42, y -1..1 lies on the line y = 0.
    sc = make_test_scenario([rect(40, -1, 42, 1)], target=(100.0, 0.0))
    robots = [[30, 0],    # block 10 m ahead on the line to the target: blocked within 12 m
              [20, 0],    # block 20 m ahead: beyond the 12 m look-ahead
              [30, 5],    # line to the target passes above the block (y from 5 down to ~4.3 at x=40)
              [38, 2.5],  # obstacle within R3 = 4 but the line to the target clears it (y 2.5 -> ~2.4)
              [90, 0]]    # near the target: rule R4 whatever the line
    cfg = SimConfig(blocked_lookahead=12.0)
    s = sense(*_one(robots), sc, cfg)
    assert s.context[0].tolist() == [OBSTACLE_SIDE, FREE_FLIGHT, FREE_FLIGHT, FREE_FLIGHT, NEAR_TARGET]
    # The paper-style model: only robot 3 has an obstacle within R3.
    s0 = sense(*_one(robots), sc, SimConfig(blocked_lookahead=0.0))
    assert s0.context[0].tolist() == [FREE_FLIGHT, FREE_FLIGHT, FREE_FLIGHT, OBSTACLE_SIDE, NEAR_TARGET]
    # The look-ahead never goes past the target: a block behind the target does not block.
    sc2 = make_test_scenario([rect(110, -1, 112, 1)], target=(100.0, 0.0))
    assert sense(*_one([[80, 0]]), sc2, SimConfig(blocked_lookahead=50.0)).context[0, 0] == FREE_FLIGHT


def test_confined_keeps_precedence_over_line_of_sight():
    upper, lower = rect(-5, 22, 5, 30), rect(-5, 10, 5, 18)  # corridor y in (18, 22)
    sc = make_test_scenario([upper, lower, rect(20, 15, 22, 25)], target=(100.0, 20.0))
    s = sense(*_one([[0, 20]]), sc, SimConfig(blocked_lookahead=30.0))
    assert s.context[0, 0] == CONFINED


@pytest.mark.parametrize("lookahead", [5.0, 40.0])
def test_line_of_sight_kernel_matches_numpy_reference(lookahead):
    cfg = SimConfig(blocked_lookahead=lookahead)
    rng = np.random.default_rng(3)
    n, B = 30, 3
    sc = make_scenario("tunnel", n, cfg)
    pos = rng.uniform([10, -18], [138, 18], size=(B, n, 2))
    vel = rng.normal(size=(B, n, 2))
    active = rng.random((B, n)) < 0.9
    fast, ref = sense(pos, vel, active, sc, cfg), sense_reference(pos, vel, active, sc, cfg)
    np.testing.assert_array_equal(fast.context, ref.context)
    assert {FREE_FLIGHT, OBSTACLE_SIDE} <= set(np.unique(fast.context[active]).tolist())
