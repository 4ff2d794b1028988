"""The target term along the way around (``route_lookahead``): the route field by hand, the kernel
against its numpy twin and the one-robot controller, and what it changes."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest

import flock_envs
from flock_envs import SimConfig, evaluate
from flock_envs.scenarios import LayoutBatch, resolve_layouts
from flock_envs.scenarios.route import _shortest_ways, margin_costs
from flock_envs.sensing import sense, sense_reference

from conftest import make_test_scenario, rect
from test_robot_controller import TOLERANCE, _fly_and_compare


def test_shortest_ways_on_an_open_grid_are_octile_distances():
    free = np.ones((6, 4), dtype=bool)
    goal = np.zeros_like(free)
    goal[0, 0] = True
    dist, nxt = _shortest_ways(free, goal, np.ones(free.size))
    for i in range(6):
        for j in range(4):
            big, small = max(i, j), min(i, j)
            assert dist[i * 4 + j] == pytest.approx(big - small + small * math.sqrt(2), abs=1e-12)
    assert nxt[0] == -1 and nxt[1 * 4 + 1] == 0  # the diagonal neighbour steps straight in
    assert nxt[5 * 4 + 0] == 4 * 4 + 0


def test_shortest_ways_equal_a_plain_heapq_dijkstra_and_never_cut_a_corner():
    rng = np.random.default_rng(3)
    free = rng.random((15, 11)) < 0.7
    goal = np.zeros_like(free)
    goal[7, 5] = free[7, 5] = True
    dist, nxt = _shortest_ways(free, goal, np.ones(free.size))
    nx, ny = free.shape
    ref = np.full(nx * ny, np.inf)
    ref[7 * ny + 5] = 0.0
    heap = [(0.0, 7 * ny + 5)]
    while heap:
        d, k = heapq.heappop(heap)
        if d > ref[k]:
            continue
        i, j = divmod(k, ny)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < nx and 0 <= b < ny and free[a, b] \
                        and not (di and dj and not (free[i + di, j] and free[i, j + dj])):
                    step = math.sqrt(2.0) if di and dj else 1.0
                    if d + step < ref[a * ny + b]:
                        ref[a * ny + b] = d + step
                        heapq.heappush(heap, (d + step, a * ny + b))
    np.testing.assert_array_equal(dist, ref)
    for k in np.flatnonzero(nxt >= 0):  # every step is to a free cell, nearer the goal by its length
        (i, j), (a, b) = divmod(int(k), ny), divmod(int(nxt[k]), ny)
        assert free[a, b] and max(abs(a - i), abs(b - j)) == 1
        if a != i and b != j:
            assert free[a, j] and free[i, b]
        assert dist[k] == dist[nxt[k]] + (math.sqrt(2.0) if a != i and b != j else 1.0)


def test_margin_cost_by_hand():
    free = np.ones((5, 5), dtype=bool)
    free[0, 0] = False  # one blocked cell in the corner
    cost = margin_costs(free, 1.0, 2.0, 6.0).reshape(5, 5)
    assert cost[0, 0] == 1.0 + 6.0  # a blocked cell is 0 m from itself (never entered: not free)
    assert cost[0, 1] == cost[1, 0] == 1.0 + 6.0 * 0.5  # 1 m away: half the margin left
    assert cost[1, 1] == pytest.approx(1.0 + 6.0 * (1.0 - math.sqrt(2.0) / 2.0), abs=1e-12)
    assert cost[0, 2] == 1.0 and (cost[2:, 2:] == 1.0).all()  # 2 m or farther: a plain step
    np.testing.assert_array_equal(margin_costs(free, 1.0, 0.0, 6.0), np.ones(25))  # no margin
    np.testing.assert_array_equal(margin_costs(np.ones((3, 3), dtype=bool), 1.0, 2.0, 6.0), np.ones(9))  # no wall


def _way_from(field, p):
    path = [np.asarray(p, dtype=np.float64)]
    while len(path) < 100:
        wx, wy = field.waypoint(*path[-1])
        if math.isnan(wx):
            break
        path.append(np.array([wx, wy]))
    return np.array(path)


def test_a_margin_keeps_the_way_off_the_wall_end():
    # the wall of the test below: the shortest way grazes its end (y = 12); with a margin of
    # 4 m it crosses the wall's line nearer the middle of the 8 m gap, and still ends in the target
    sc = make_test_scenario([rect(20.0, -20.0, 22.0, 12.0)], target=(40.0, 0.0), target_radius=3.0)
    lowest = {}
    for margin in (0.0, 4.0):
        path = _way_from(sc.route_field(0.5, 2.0, margin, 6.0), [10.3, 0.4])
        crossing = path[(path[:, 0] > 19.0) & (path[:, 0] < 23.0)]
        assert len(crossing) and (crossing[:, 1] > 12.0).all()
        assert np.hypot(*(path[-1] - sc.target)) <= sc.target_radius
        lowest[margin] = crossing[:, 1].min()
    assert lowest[0.0] < 14.0 and lowest[4.0] >= 14.5
    assert sc.route_field(0.5, 2.0, 0.0, 6.0) is sc.route_field(0.5, 2.0)  # no margin: its cost does not count


def test_the_route_key_names_what_the_field_depends_on():
    assert SimConfig().route_key == (0.0, 0.0, 0.0, 0.0)
    assert SimConfig(route_margin=3.0).route_key == (0.0, 0.0, 0.0, 0.0)  # straight f5: no field at all
    cfg = SimConfig(route_lookahead=4.0, robot_radius=0.2, collision_distance=0.3)
    assert cfg.route_key == (4.0, 0.5, 0.0, 0.0)
    assert cfg.replace(route_margin=3.0).route_key == (4.0, 0.5, 3.0, 6.0)
    with pytest.raises(ValueError, match="route_margin = -1.0 m is outside"):
        SimConfig(route_margin=-1.0)


def test_the_way_leads_through_the_gap_of_a_wall_and_ends_in_the_target():
    # a wall across the straight line at x = 20..22, its gap at y = 12..20 (the arena's top)
    sc = make_test_scenario([rect(20.0, -20.0, 22.0, 12.0)], target=(40.0, 0.0), target_radius=3.0)
    field = sc.route_field(clearance=0.5, lookahead=4.0)
    assert sc.route_field(0.5, 4.0) is field  # built once
    p = np.array([10.3, 0.4])  # in front of the wall
    path = [p]
    while True:
        wx, wy = field.waypoint(*path[-1])
        if math.isnan(wx):
            break
        step = np.array([wx, wy]) - path[-1]
        assert 0.0 < np.hypot(*step) <= 4.0 + 1.5 * math.sqrt(2)  # about 4 m ahead, never farther
        path.append(np.array([wx, wy]))
        assert len(path) < 100
    cells = np.array(path)
    crossing = cells[(cells[:, 0] > 19.0) & (cells[:, 0] < 23.0)]
    assert len(crossing) and (crossing[:, 1] > 12.0).all()  # it crosses the wall's line only through the gap
    assert np.hypot(*(cells[-1] - sc.target)) <= sc.target_radius  # and ends in the target
    # f5 in front of the wall points up towards the gap; straight where there is no way
    cfg = SimConfig(route_lookahead=4.0, robot_radius=0.2, collision_distance=0.3)
    pos = np.array([[[10.3, 0.4], [40.0, 0.5], [200.0, 0.0]]])
    s = sense(pos, np.zeros_like(pos), np.ones((1, 3), dtype=bool), sc, cfg)
    f5 = s.target[0]
    assert f5[0, 1] > 0.3 and abs(np.hypot(*f5[0]) - 1.0) < 1e-12
    np.testing.assert_allclose(f5[1], [0.0, -1.0])  # in the target's cells: straight at its centre
    np.testing.assert_allclose(f5[2], [-1.0, 0.0])  # outside the map's grid: straight
    straight = sense(pos, np.zeros_like(pos), np.ones((1, 3), dtype=bool), sc, cfg.replace(route_lookahead=0.0))
    np.testing.assert_allclose(straight.target[0, 0], [1.0, 0.0], atol=0.02)


@pytest.mark.parametrize("scenario,seed,margin", [("random", 5008, 0.0), ("tunnel", 0, 0.0), ("random", 5010, 4.0)])
def test_kernel_with_the_route_matches_numpy_reference(scenario, seed, margin):
    cfg = SimConfig(route_lookahead=4.0, route_margin=margin)
    n, B = 40, 2
    layouts = resolve_layouts(scenario, n, cfg, [seed, seed + 1])
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = layouts[0].bounds
    pos = rng.uniform([xmin, ymin], [xmax, ymax], size=(B, n, 2))
    vel = rng.normal(size=(B, n, 2))
    active = rng.random((B, n)) < 0.9
    fast = sense(pos, vel, active, layouts, cfg)
    ref = sense_reference(pos, vel, active, layouts, cfg)
    np.testing.assert_array_equal(fast.features[..., 4, :], ref.features[..., 4, :])  # f5 bit for bit
    np.testing.assert_allclose(fast.features, ref.features, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(fast.context, ref.context)
    off = sense(pos, vel, active, layouts, cfg.replace(route_lookahead=0.0))
    changed = (np.abs(off.target - fast.target).max(axis=-1) > 1e-6) & active
    assert changed.sum() >= 5  # the way is not the straight line for many of them


def test_controller_equals_the_simulator_with_the_route():
    worst, _, calls = _fly_and_compare("random", flock_envs.brian(20), 5008, n_agents=12, route_lookahead=4.0,
                                       time_limit=60.0)
    assert calls > 12 * 100 and worst <= TOLERANCE


def test_the_route_changes_the_flight_and_a_layout_batch_must_match_it():
    base = evaluate(flock_envs.BREAM, scenario="random", n_agents=8, seeds=[5008], time_limit=40.0)
    way = evaluate(flock_envs.BREAM, scenario="random", n_agents=8, seeds=[5008], time_limit=40.0,
                   route_lookahead=4.0)
    assert base.per_seed["average_time"][0] != way.per_seed["average_time"][0] \
        or base.per_seed["aggregation"][0] != way.per_seed["aggregation"][0]
    cfg = SimConfig(route_lookahead=4.0)
    sc = resolve_layouts("random", 8, cfg, [5008])[0]
    plain = LayoutBatch.of(sc, 1, reach=cfg.r_obstacle)
    pos = np.zeros((1, 1, 2))
    with pytest.raises(ValueError, match="route fields of lookahead 0.0 m.*route is lookahead 4.0 m"):
        sense(pos, pos, np.ones((1, 1), dtype=bool), plain, cfg)
    shortest = LayoutBatch.of(sc, 1, reach=cfg.r_obstacle, route=cfg.route_key)
    assert LayoutBatch.of(sc, 1, reach=cfg.r_obstacle, route=(4.0, cfg.clearance, 0.0, 6.0)).route == cfg.route_key
    with pytest.raises(TypeError, match="route must be SimConfig.route_key"):
        LayoutBatch.of(sc, 1, reach=cfg.r_obstacle, route=4.0)
    with pytest.raises(ValueError, match="margin 0.0 m, margin cost 0.0 for a config whose route is .*margin 3.0 m"):
        sense(pos, pos, np.ones((1, 1), dtype=bool), shortest, cfg.replace(route_margin=3.0))
    margined = evaluate(flock_envs.BREAM, scenario="random", n_agents=8, seeds=[5008], time_limit=40.0,
                        route_lookahead=4.0, route_margin=4.0)
    assert any(margined.per_seed[m][0] != way.per_seed[m][0] for m in ("average_time", "aggregation", "uniformity"))
    with pytest.raises(ValueError, match="route_lookahead = -1.0 m is outside"):
        SimConfig(route_lookahead=-1.0)


def test_a_rules_file_records_the_route_setting(tmp_path):
    from flock_envs.rulesets import load_ruleset, save_rules

    path = tmp_path / "r.json"
    save_rules(path, flock_envs.BREAM, name="bream-way", config={"route_lookahead": 4.0, "route_margin": 3.0,
                                                                 "route_margin_cost": 2.0})
    rules = load_ruleset(path)
    assert rules.config["route_lookahead"] == 4.0 and rules.config["route_margin"] == 3.0
    cfg = SimConfig.from_kwargs(**rules.fields())
    assert (cfg.route_lookahead, cfg.route_margin, cfg.route_margin_cost) == (4.0, 3.0, 2.0)
