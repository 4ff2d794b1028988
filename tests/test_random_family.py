"""The procedural family ``random``: determinism, solvability, per-episode layouts, env faces."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import RescaleAction
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import alive_robots_are_in_free_space, run_pettingzoo_checkers

import flock_envs
from flock_envs import BREAM, Scenario, SimConfig, evaluate
from flock_envs.dynamics import Simulator
from flock_envs.evaluate import spawn_batch
from flock_envs.procedural import ELEMENTS, rejected_draws, solvable
from flock_envs.scenarios import layout_rng, resolve_layouts, resolve_scenario

gym.register_envs(flock_envs)
SMALL = dict(n_agents=6, time_limit=12.0)


def test_a_layout_seed_always_gives_the_same_map_and_each_map_has_the_three_elements():
    cfg = SimConfig()
    a = resolve_layouts("random", 20, cfg, list(range(12)))
    b = resolve_layouts("random", 20, cfg, list(range(12)))
    assert a == b and len({sc.fingerprint() for sc in a}) == 12
    fresh = resolve_scenario("random", 20, cfg, layout_rng(5))  # rebuilt, not taken from the cache
    assert fresh is not a[5] and fresh == a[5]
    orders = set()
    for sc in a:
        assert sorted(sc.info["order"]) == sorted(ELEMENTS)
        kinds = set(sc.obstacle_kinds)
        assert {"wall", "tunnel", "non_convex", "convex"} <= kinds
        orders.add(tuple(sc.info["order"]))
        assert solvable(sc, cfg.robot_radius + cfg.collision_distance)[0]
    assert len(orders) > 2  # the order of difficulty varies
    shapes = {sc.info["elements"][sc.info["order"].index("non_convex")]["shape"] for sc in a}
    assert shapes == {"C", "U", "L"}


def test_rejected_draws_are_recorded_and_redrawn_deterministically():
    report = rejected_draws(range(40))
    assert report, "no seed of 0..39 needed a redraw: the test lost its premise"
    seed, reasons = next(iter(report.items()))
    sc = resolve_scenario("random", 20, SimConfig(), layout_rng(seed))
    assert sc.info["rejected_draws"] == len(reasons) > 0 and sc.info["rejections"] == reasons


def test_the_flood_fill_rejects_a_blocked_map():
    walls = [[[-12, -12], [62, -12], [62, -10], [-12, -10]], [[-12, 10], [62, 10], [62, 12], [-12, 12]],
             [[-12, -10], [-10, -10], [-10, 10], [-12, 10]], [[60, -10], [62, -10], [62, 10], [60, 10]]]
    blocked = Scenario.from_polygons("b", walls + [[[25, -10], [27, -10], [27, 10], [25, 10]]],
                                     (-8, -6), (4, 6), (52, 0), 4, check_layout=False)
    assert solvable(blocked, 0.6) == (False, "no path from the start region to the target")
    slit = Scenario.from_polygons("s", walls + [[[25, -10], [27, -10], [27, -1.5], [25, -1.5]],
                                                [[25, 1.5], [27, 1.5], [27, 10], [25, 10]]],
                                  (-8, -6), (4, 6), (52, 0), 4, check_layout=False)
    assert not solvable(slit, 1.6)[0]  # a 3 m slit is narrower than twice this clearance
    assert solvable(slit, 0.2)[0]


def test_evaluate_flies_layout_seed_s_in_episode_s_for_every_row():
    rng = np.random.default_rng(0)
    W = np.vstack([BREAM, rng.uniform(0, 1, (2, 20))])
    kw = dict(scenario="random", n_agents=10, time_limit=30)
    batch = evaluate(W, seeds=[3, 7], **kw)
    assert batch.layouts == resolve_layouts("random", 10, SimConfig(time_limit=30), [3, 7])
    assert batch.layouts[0] != batch.layouts[1]
    for p in range(3):
        for j, s in enumerate((3, 7)):
            alone = evaluate(W[p], seeds=[s], **kw)
            for name in batch.per_seed:
                np.testing.assert_array_equal(batch.per_seed[name][p, j], alone.per_seed[name][0])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), dt=st.floats(0.05, 1.0), v_max=st.floats(1.0, 100.0),
       robot_radius=st.floats(0.0, 1.0))
def test_no_live_robot_leaves_the_free_space_of_a_random_map(seed, dt, v_max, robot_radius):
    cfg = SimConfig(dt=dt, v_max=v_max, a_max=200.0, robot_radius=robot_radius)
    layouts = resolve_layouts("random", 20, cfg, [seed, seed + 1])
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 20, cfg, [seed, seed + 1]))
    rng = np.random.default_rng(seed)
    for _ in range(20):
        sim.step(dv=rng.normal(size=(2, 20, 2)) * 200.0 * dt)
        alive_robots_are_in_free_space(sim)


def test_random_env_draws_a_new_layout_per_reset_and_equals_evaluate():
    env = gym.make("GFlock-Random-v0", **SMALL)
    obs0, info0 = env.reset(seed=0)
    _, reward, _, _, step_info = env.step(BREAM.astype(np.float32))
    ev = evaluate(BREAM.astype(np.float32), scenario="random", seeds=[info0["layout_seed"]], **SMALL)
    assert reward == -ev.fitness[0]
    obs1, info1 = env.reset()
    assert info1["layout_seed"] != info0["layout_seed"]
    layouts = resolve_layouts("random", 6, SimConfig(time_limit=12.0), [info0["layout_seed"], info1["layout_seed"]])
    assert obs1 in env.observation_space and layouts[0] != layouts[1]
    assert obs0[-1] == np.float32(len(layouts[0].obstacles) / 10)  # the task description follows the map
    envs = gym.make_vec("GFlock-Random-v0", num_envs=3, **SMALL)
    obs, infos = envs.reset(seed=0)
    for i in range(3):
        single = gym.make("GFlock-Random-v0", **SMALL)
        o, inf = single.reset(seed=i)
        np.testing.assert_array_equal(obs[i], o)
        assert infos["layout_seed"][i] == inf["layout_seed"]


def test_random_env_passes_gymnasium_and_sb3_checkers():
    env = gym.make("GFlock-Random-v0", **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        check_env(env.unwrapped)
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = RescaleAction(gym.make("GFlock-Random-v0", **SMALL), np.float32(-1), np.float32(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        sb3_checker.check_env(env, warn=True)


def test_random_parallel_env_passes_pettingzoo_tests():
    run_pettingzoo_checkers(scenario="random", **SMALL)
    env = flock_envs.parallel_env(scenario="random", **SMALL)
    env.reset(seed=4)
    first = env.scenario
    env.reset(seed=5)
    assert env.scenario != first
    env.reset(seed=4)
    assert env.scenario == first


def test_flood_fill_by_hand():
    from flock_envs.procedural import flood_fill

    free = np.array([[1, 1, 0, 1],
                     [0, 1, 0, 1],
                     [1, 1, 0, 1],
                     [1, 0, 0, 1]], dtype=bool)
    seeds = np.zeros_like(free)
    seeds[0, 0] = True
    expect = np.array([[1, 1, 0, 0],
                       [0, 1, 0, 0],
                       [1, 1, 0, 0],
                       [1, 0, 0, 0]], dtype=bool)  # 4-connected: the wall column 2 keeps column 3 apart
    np.testing.assert_array_equal(flood_fill(free, seeds), expect)
    seeds[0, 0], seeds[1, 0] = False, True  # a seed on a blocked cell reaches nothing
    assert not flood_fill(free, seeds).any()


def _grid_digest(grid) -> str:
    import hashlib

    h = hashlib.sha1()
    for a in (grid.origin, np.array([grid.cell, grid.nx, grid.ny], float), grid.start, grid.edges):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_the_maps_and_their_edge_grids_are_those_pinned_before_the_compiled_checks():
    import json
    from pathlib import Path

    from flock_envs.procedural import random_layout

    pinned = json.loads((Path(__file__).parent / "data" / "random_maps.json").read_text())["maps"]
    assert len(pinned) == 83 and sum(v[1] != "[]" for v in pinned.values()) > 10  # redraws are covered
    cfg = SimConfig()
    for key, (fingerprint, rejections, grid) in pinned.items():
        n, seed = (int(v) for v in key.split("/"))
        sc = random_layout(n, cfg, layout_rng(seed))
        assert (sc.fingerprint(), json.dumps(sc.info["rejections"]), _grid_digest(sc.edge_grid(4.0))) \
            == (fingerprint, rejections, grid), key


def test_the_compiled_free_grid_and_edge_lists_equal_their_numpy_references():
    from flock_envs.geometry import inside_polygon, nearest_on_segments
    from flock_envs.procedural import free_grid

    cfg = SimConfig()
    for sc in resolve_layouts("random", 20, cfg, [0, 1, 2]) + (resolve_scenario("tunnel", 20, cfg),):
        seg = sc.segments
        for clearance in (0.0, 0.6, 2.5):
            xs, ys, free = free_grid(sc, clearance)
            gx, gy = np.meshgrid(xs, ys, indexing="ij")
            pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
            ref = np.ones(len(pts), dtype=bool)
            for poly in sc.obstacles:
                ref &= ~inside_polygon(pts, poly)
            d = np.linalg.norm(nearest_on_segments(pts, seg.a, seg.b) - pts[:, None, :], axis=-1)
            ref &= d.min(axis=1) > clearance + 0.5
            np.testing.assert_array_equal(free, ref.reshape(free.shape))
        grid = sc.edge_grid(4.0)
        centres = grid.origin + (np.stack(np.meshgrid(np.arange(grid.nx), np.arange(grid.ny), indexing="ij"),
                                          axis=-1).reshape(-1, 2) + 0.5) * grid.cell
        d = np.linalg.norm(nearest_on_segments(centres, seg.a, seg.b) - centres[:, None, :], axis=-1)
        within = 4.0 + grid.cell * np.sqrt(0.5) + 1e-9 + 1e-12 * 4.0
        lists = [np.flatnonzero(row) for row in d < within]
        np.testing.assert_array_equal(grid.start, np.concatenate([[0], np.cumsum([len(x) for x in lists])]))
        np.testing.assert_array_equal(grid.edges, np.concatenate(lists))


def _diagonal_pinch_map(half_width: float) -> Scenario:
    """The corridor of test_the_flood_fill_rejects_a_blocked_map, cut at x 20..30 by a barrier
    whose only passage is a 45-degree channel of ``half_width`` along y = x - 25."""
    walls = [[[-12, -12], [62, -12], [62, -10], [-12, -10]], [[-12, 10], [62, 10], [62, 12], [-12, 12]],
             [[-12, -10], [-10, -10], [-10, 10], [-12, 10]], [[60, -10], [62, -10], [62, 10], [60, 10]]]
    d = half_width * np.sqrt(2.0)  # the vertical offset of a line half_width away at 45 degrees
    below = [[20, -10], [30, -10], [30, 5 - d], [20, -5 - d]]
    above = [[20, -5 + d], [30, 5 + d], [30, 10], [20, 10]]
    return Scenario.from_polygons("pinch", walls + [below, above], (-8, -6), (4, 6), (52, 0), 4,
                                  bounds=(-12, -12, 62, 12), check_layout=False)


def test_a_passage_made_only_of_diagonal_pinches_is_unsolvable():
    from flock_envs.procedural import free_grid

    # clearance 0.001, cell 1 m: a centre is free beyond 0.501 m of every edge. The cell
    # centres (20.5 + k, -4.5 + k) lie on the channel's axis, 0.6 m from both sides: free.
    # Their side neighbours are 0.707 m off the axis, inside the barrier: blocked. So the
    # channel's free cells meet only at corners.
    narrow = _diagonal_pinch_map(0.6)
    xs, ys, free = free_grid(narrow, 0.001)
    i = lambda x: int(np.flatnonzero(xs == x)[0])  # noqa: E731
    j = lambda y: int(np.flatnonzero(ys == y)[0])  # noqa: E731
    for k in range(10):  # along the channel, inside the barrier (x 20..30)
        assert free[i(20.5 + k), j(-4.5 + k)] and not free[i(20.5 + k), j(-3.5 + k)]
        assert k == 9 or not free[i(21.5 + k), j(-4.5 + k)]
    # the 8-connected fill would get through (the pinch is the only passage) ...
    reach = np.zeros_like(free)
    reach[i(0.5), j(0.5)] = True
    while True:
        grown = reach.copy()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                grown |= np.roll(np.roll(reach, dx, 0), dy, 1)
        grown &= free
        if (grown == reach).all():
            break
        reach = grown
    assert reach[i(52.5), j(0.5)]
    # ... the 4-connected one does not
    assert solvable(narrow, 0.001) == (False, "no path from the start region to the target")
    # a channel wide enough for side-adjacent free cells is a passage
    assert solvable(_diagonal_pinch_map(1.6), 0.001) == (True, "")
