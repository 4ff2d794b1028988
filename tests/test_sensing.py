"""Sensing layer: hand-computed rule vectors and contexts, kernel vs numpy reference."""

import math

import numpy as np
import pytest

from conftest import make_test_scenario, rect
from flock_envs.scenarios import make_scenario
from flock_envs.sensing import (CONFINED, FREE_FLIGHT, NEAR_TARGET, OBSTACLE_SIDE, SortedSwarm,
                                sense, sense_reference)


def _one(pos, vel=None, active=None):
    pos = np.asarray(pos, dtype=float)[None]
    vel = np.zeros_like(pos) if vel is None else np.asarray(vel, dtype=float)[None]
    active = np.ones(pos.shape[:2], dtype=bool) if active is None else np.asarray(active)[None]
    return pos, vel, active


def test_pattern_terms_by_hand(config):
    # R0 = 2, R1 = 4, R2 = 8; no obstacles; target at (100, 0).
    sc = make_test_scenario([])
    pos, vel, active = _one([[0, 0], [1, 0], [0, 3], [6, 0]],
                            [[1, 0], [0, 0], [0, 2], [0, 0]])
    s = sense(pos, vel, active, sc, config)
    # robot 0: p1 at r=1 (repulsion), p2 at r=3 (alignment), p3 at r=6 (attraction)
    np.testing.assert_allclose(s.repulsion[0, 0], [-(2 - 1), 0.0])  # (R0 - r)(p0 - p1)/r
    np.testing.assert_allclose(s.alignment[0, 0], [0.0, 1.0])  # v2/|v2|, N_ali = 1
    np.testing.assert_allclose(s.attraction[0, 0], [(8 - 6) * 1.0, 0.0])  # (R2 - r)(p3 - p0)/r
    np.testing.assert_allclose(s.obstacle_avoidance[0, 0], [0.0, 0.0])
    np.testing.assert_allclose(s.target[0, 0], [1.0, 0.0])
    # robot 1 at (1, 0): p0 repels (+x), p2 at r=sqrt(10) aligns, p3 at r=5 attracts by R2-5=3
    np.testing.assert_allclose(s.repulsion[0, 1], [1.0, 0.0])
    np.testing.assert_allclose(s.alignment[0, 1], [0.0, 1.0])
    np.testing.assert_allclose(s.attraction[0, 1], [3.0, 0.0])
    # robot 3 at (6, 0): p0 (r=6) and p1 (r=5) attract along -x by 2 and 3; p2 at r=sqrt(45)
    r = math.sqrt(45.0)
    expect = np.array([-2.0 - 3.0, 0.0]) + (8 - r) * np.array([-6.0, 3.0]) / r
    np.testing.assert_allclose(s.attraction[0, 3], expect)
    # robot 2's alignment neighbours are p0 (r=3, heading +x) and p1 (r=sqrt(10), no heading):
    # both count in N_ali, only p0 has a heading -> mean = (1, 0) / 2
    np.testing.assert_allclose(s.alignment[0, 2], [0.5, 0.0])
    assert (s.context[0] == FREE_FLIGHT).all()
    # every term of the Sensing is also a named (B, N, 2) view
    assert set(s.terms()) == {"repulsion", "alignment", "attraction", "obstacle_avoidance", "target"}


def test_inactive_robots_neither_sense_nor_are_sensed(config):
    sc = make_test_scenario([])
    pos, vel, active = _one([[0, 0], [1, 0], [0, 1]], active=[True, False, True])
    s = sense(pos, vel, active, sc, config)
    np.testing.assert_allclose(s.repulsion[0, 0], [0.0, -1.0])  # only p2 at (0, 1)
    np.testing.assert_allclose(s.features[0, 1], 0.0)


def test_obstacle_term_and_contexts(config):
    # A square block ahead of robot 0, a corridor of half-width 2 around robot 1.
    block = rect(10, -1, 12, 1)
    upper, lower = rect(-5, 22, 5, 30), rect(-5, 10, 5, 18)  # corridor y in (18, 22)
    sc = make_test_scenario([block, upper, lower], target=(0.0, -60.0))
    pos, vel, active = _one([[8, 0], [0, 20], [40, 40], [0, -50]])
    s = sense(pos, vel, active, sc, config)
    # robot 0: nearest point (10, 0) at d=2 < R3=4: (R3 - d)(p - q)/d = 2 * (-1, 0)
    np.testing.assert_allclose(s.obstacle_avoidance[0, 0], [-2.0, 0.0])
    assert s.context[0, 0] == OBSTACLE_SIDE
    # robot 1: walls at y=22 and y=18, both d=2: pushes cancel; directions opposite -> confined
    np.testing.assert_allclose(s.obstacle_avoidance[0, 1], [0.0, 0.0], atol=1e-12)
    assert s.context[0, 1] == CONFINED
    assert s.context[0, 2] == FREE_FLIGHT
    assert s.context[0, 3] == NEAR_TARGET  # 10 m from the target < r_near_target = 15
    np.testing.assert_allclose(s.target[0, 3], [0.0, -1.0])


def test_concave_corner_is_not_confined(config):
    # Inside an L-shaped corner the two wall directions are 90 degrees apart (< 120).
    L = [[0, 0], [10, 0], [10, 1], [1, 1], [1, 10], [0, 10]]
    sc = make_test_scenario([L])
    s = sense(*_one([[2.5, 2.5]]), sc, config)
    assert s.context[0, 0] == OBSTACLE_SIDE
    # The edges y=1 and x=1 tie at d=1.5; the polygon's nearest point is the first edge's,
    # (2.5, 1): (R3 - 1.5) * (0, 1).
    np.testing.assert_allclose(s.obstacle_avoidance[0, 0], [0.0, 2.5], atol=1e-12)


def test_degenerate_layouts_stay_finite(config):
    sc = make_test_scenario([rect(10, -1, 12, 1)])
    # two coincident robots, one exactly on an obstacle edge, one exactly on the target
    sc2 = make_test_scenario([rect(10, -1, 12, 1)], target=(0.0, 5.0))
    pos, vel, active = _one([[0, 0], [0, 0], [10, 0], [0, 5]])
    for scenario in (sc, sc2):
        s = sense(pos, vel, active, scenario, config)
        assert np.isfinite(s.features).all()
    s = sense(pos, vel, active, sc, config)
    np.testing.assert_allclose(s.repulsion[0, 0], [2.0, 0.0])  # pushed apart along x, by index
    np.testing.assert_allclose(s.repulsion[0, 1], [-2.0, 0.0])
    np.testing.assert_allclose(s.obstacle_avoidance[0, 2], [-4.0, 0.0])  # outward normal of x=10 edge
    s2 = sense(pos, vel, active, sc2, config)
    np.testing.assert_allclose(s2.target[0, 3], [0.0, 0.0])


@pytest.mark.parametrize("n", [1, 7, 40])
def test_kernel_matches_numpy_reference(n, config):
    rng = np.random.default_rng(n)
    sc = make_scenario("tunnel", n, config)
    B = 3
    # random layouts around the obstacles, some inactive robots, some zero velocities
    pos = np.stack([rng.uniform([20, -15], [100, 15], size=(n, 2)) for _ in range(B)])
    pos[:, : n // 3] = rng.uniform([33, -4], [62, 4], size=(B, n // 3, 2))  # tunnel mouth & inside
    pos[:, n // 3: 2 * (n // 3)] = rng.uniform([126, -14], [154, 14], size=(B, n // 3, 2))  # near the target
    vel = rng.normal(size=(B, n, 2)) * (rng.random((B, n, 1)) < 0.8)
    active = rng.random((B, n)) < 0.85
    fast = sense(pos, vel, active, sc, config)
    ref = sense_reference(pos, vel, active, sc, config)
    np.testing.assert_allclose(fast.features, ref.features, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(fast.context, ref.context)
    np.testing.assert_allclose(fast.clearance, ref.clearance, rtol=1e-12, atol=1e-12)
    if n >= 40:  # every context occurs (near_target vs obstacles: tests/test_hand_checked.py)
        assert set(ref.context[active].tolist()) == {0, 1, 2, 3}


def test_kept_order_gives_the_same_result_as_sorting_from_scratch(config):
    """The x-order kept between steps (any permutation, robots gone since) changes nothing."""
    rng = np.random.default_rng(11)
    n, B = 40, 3
    sc = make_scenario("tunnel", n, config)
    pos = rng.uniform([20, -12], [70, 12], size=(B, n, 2))
    pos[:, :6, 0] = 50.0  # ties in x are ordered by index
    vel = rng.normal(size=(B, n, 2))
    active = rng.random((B, n)) < 0.8
    fresh = sense(pos, vel, active, sc, config)
    kept = SortedSwarm.empty(B, n)
    kept.index[:] = np.stack([rng.permutation(n) for _ in range(B)])  # stale order of all robots
    kept.count[:] = n
    again = sense(pos, vel, active, sc, config, order=kept)
    np.testing.assert_array_equal(again.features, fresh.features)
    np.testing.assert_array_equal(again.context, fresh.context)
    for b in range(B):
        m = kept.count[b]
        idx = kept.index[b, :m]
        assert sorted(idx) == list(np.flatnonzero(active[b]))
        keys = list(zip(pos[b, idx, 0], idx))
        assert keys == sorted(keys)
    kept.index[0, :2] = kept.index[0, 2]  # an order that misses robots is replaced, not trusted
    third = sense(pos, vel, active, sc, config, order=kept)
    np.testing.assert_array_equal(third.features, fresh.features)
