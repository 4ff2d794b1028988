"""Scenario API: from_polygons, the registry, resolving specs, every face taking a spec, pickling."""

from __future__ import annotations

import multiprocessing as mp
import pickle

import gymnasium as gym
import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, Scenario, SimConfig, evaluate
from flock_envs.envs.render import Renderer
from flock_envs.scenarios import (SCENARIOS, check_polygon, layout_rng, make_scenario, register_scenario,
                                  resolve_layouts, resolve_scenario, scenario_label)

gym.register_envs(flock_envs)


def box_arena(n_agents, config, rng=None):
    """A module-level builder (picklable): a walled box with one block on the way."""
    walls = [[[-12, -12], [62, -12], [62, -10], [-12, -10]], [[-12, 10], [62, 10], [62, 12], [-12, 12]],
             [[-12, -10], [-10, -10], [-10, 10], [-12, 10]], [[60, -10], [62, -10], [62, 10], [60, 10]]]
    block = [[25, -3], [25, 3], [30, 3], [30, -3]]  # clockwise on purpose
    return Scenario.from_polygons("box", walls + [block], start_low=(-8, -6), start_high=(4, 6),
                                  target=(52, 0), target_radius=4, kinds=["wall"] * 4 + ["convex"])


def _fly_in_worker(spec):
    return evaluate(BREAM, scenario=spec, n_agents=6, seeds=[1], time_limit=20).fitness[0]


def test_from_polygons_orients_counter_clockwise_and_flattens():
    sc = box_arena(5, SimConfig())
    block = sc.obstacles[4]
    x, y = block[:, 0], block[:, 1]
    assert np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # counter-clockwise now
    assert sorted(map(tuple, block.tolist())) == sorted([(25, -3), (25, 3), (30, 3), (30, -3)])
    seg = sc.segments
    assert seg.n_polygons == 5 and len(seg.a) == 20
    # outward normals: the block's edge at x = 25 points to -x
    k = [i for i in range(16, 20) if seg.a[i, 0] == 25 and seg.b[i, 0] == 25][0]
    np.testing.assert_allclose(seg.normal[k], [-1.0, 0.0])
    assert sc.bounds == pytest.approx((-14.0, -14.0, 64.0, 14.0))  # default: everything + 2 m


def test_tunnel_is_built_from_polygons_unchanged():
    sc = make_scenario("tunnel", 20, SimConfig())
    for poly in sc.obstacles:
        np.testing.assert_array_equal(check_polygon(poly), poly)  # already counter-clockwise


@pytest.mark.parametrize("poly, match", [
    ([[0, 0], [1, 0]], r"obstacle 0 \(convex\).*shape \(V>=3, 2\)"),
    ([[0, 0], [1, 0], [np.nan, 1]], "obstacle 0 .*finite"),
    ([[0, 0], [2, 2], [2, 0], [0, 2]], "not simple: edge 0 .* meets edge 2"),  # bow tie
    ([[0, 0], [1, 0], [1, 0], [0, 1]], "zero-length edge 1"),
    ([[0, 0], [1, 0], [2, 0]], "fold back onto each other at vertex 0"),  # all on one line
    ([[0, 0], [4, 0], [4, 4], [2, 4], [2, -1]], "not simple"),
])
def test_bad_polygons_are_named(poly, match):
    with pytest.raises(ValueError, match=match):
        Scenario.from_polygons("bad", [poly], (0, 0), (1, 1), (5, 5), 1.0, kinds=["convex"])


def test_bad_scenario_fields_are_named():
    good = [[0, 0], [1, 0], [0, 1]]
    with pytest.raises(ValueError, match="start_low .* must be below start_high"):
        Scenario.from_polygons("s", [good], (2, 2), (1, 1), (5, 5), 1.0)
    with pytest.raises(ValueError, match="target_radius"):
        Scenario.from_polygons("s", [good], (0, 0), (1, 1), (5, 5), -1.0)
    with pytest.raises(ValueError, match="target must be a finite"):
        Scenario.from_polygons("s", [good], (0, 0), (1, 1), (5, np.inf), 1.0)
    with pytest.raises(ValueError, match="2 kinds for 1 obstacles"):
        Scenario.from_polygons("s", [good], (0, 0), (1, 1), (5, 5), 1.0, kinds=["a", "b"])


def test_registry_and_resolving():
    register_scenario("test-box", box_arena, overwrite=True)
    try:
        assert SCENARIOS["test-box"] is box_arena
        with pytest.raises(ValueError, match="already registered"):
            register_scenario("test-box", lambda n, c, r: box_arena(n, c))
        with pytest.raises(ValueError, match="scenario name"):
            register_scenario("bad name!", box_arena)
        with pytest.raises(TypeError, match="callable"):
            register_scenario("x", 3)
        cfg = SimConfig()
        by_name = resolve_scenario("test-box", 5, cfg)
        assert by_name == box_arena(5, cfg)
        sc = box_arena(5, cfg)
        assert resolve_scenario(sc, 5, cfg) is sc
        layouts = resolve_layouts("tunnel", 5, cfg, [0, 1, 2])
        assert layouts[0] is layouts[1] is layouts[2]  # a fixed map: one shared object (one edge grid)
        resolve_layouts("random", 5, cfg, list(range(100, 170)))  # more layouts than the caches hold
        again = resolve_layouts("tunnel", 5, cfg, [0, 3])
        assert again[0] is again[1]
        assert resolve_layouts(sc, 5, cfg, [3, 4]) == (sc, sc)
        with pytest.raises(TypeError, match="scenario must be a name"):
            resolve_scenario(3, 5, cfg)
        with pytest.raises(TypeError, match="returned int, not a Scenario"):
            resolve_scenario(lambda n, c, r: 1, 5, cfg)
        with pytest.raises(ValueError, match="unknown scenario 'maze'"):
            resolve_scenario("maze", 5, cfg)
        assert make_scenario("tunnel", 5, cfg).name == "tunnel"
        # layout generators: one per seed, independent of the spawn stream of the same seed
        assert layout_rng(3).random() == layout_rng(3).random() != np.random.default_rng(3).random()
        assert scenario_label("test-box") == "test-box" and scenario_label(sc) == "box"
        assert scenario_label(box_arena) == "test-box" and scenario_label(_fly_in_worker) == "fly_in_worker"
        assert scenario_label(lambda n, c, r: sc) == "lambda"
    finally:
        SCENARIOS.pop("test-box", None)


def test_evaluate_takes_a_name_a_scenario_or_a_builder_with_the_same_result():
    cfg = SimConfig(time_limit=30)
    kw = dict(n_agents=8, seeds=[0, 1], time_limit=30)
    W = np.vstack([BREAM, np.full(20, 0.5)])
    ref = evaluate(W, scenario="tunnel", **kw)
    same = evaluate(W, scenario=make_scenario("tunnel", 8, cfg), **kw)
    np.testing.assert_array_equal(ref.per_seed["fitness"], same.per_seed["fitness"])
    a = evaluate(W, scenario=box_arena, **kw)
    b = evaluate(W, scenario=box_arena(8, cfg), **kw)
    for name in a.per_seed:
        np.testing.assert_array_equal(a.per_seed[name], b.per_seed[name])
    assert a.scenario.name == "box" and len(a.layouts) == 2 and a.layout(3) is a.layouts[1]


def test_gym_parallel_env_and_renderer_take_any_spec():
    sc = box_arena(6, SimConfig())
    env = gym.make("GFlock-Tunnel-v0", scenario=sc, n_agents=6, time_limit=20)
    env.reset(seed=0)
    _, reward, *_ , info = env.step(BREAM.astype(np.float32))
    ev = evaluate(BREAM.astype(np.float32), scenario=sc, n_agents=6, seeds=[info["layout_seed"]], time_limit=20)
    assert reward == -ev.fitness[0]
    envs = gym.make_vec("GFlock-Tunnel-v0", num_envs=2, scenario=box_arena, n_agents=6, time_limit=20)
    envs.reset(seed=0)
    envs.step(np.tile(BREAM, (2, 1)).astype(np.float32))
    pz = flock_envs.parallel_env(scenario=box_arena, n_agents=6, time_limit=20, render_mode="rgb_array")
    pz.reset(seed=0)
    assert pz.scenario.name == "box" and pz.render().ndim == 3
    for spec in ("tunnel", sc, box_arena):
        assert Renderer(spec, width=100).frame(np.zeros((1, 2)), [True], [False]).shape[1] == 100


def test_scenarios_and_builders_pickle_and_reach_spawned_workers():
    sc = box_arena(6, SimConfig())
    sc.edge_grid(4.0)
    back = pickle.loads(pickle.dumps(sc))
    assert back == sc and back._grids == {} and back.fingerprint() == sc.fingerprint()
    assert pickle.loads(pickle.dumps(box_arena)) is box_arena
    for name in ("random", "moving"):
        made = make_scenario(name, 6, SimConfig())
        assert pickle.loads(pickle.dumps(made)) == made
    here = [_fly_in_worker(sc), _fly_in_worker(box_arena), _fly_in_worker("tunnel")]
    with mp.get_context("spawn").Pool(1) as pool:
        there = pool.map(_fly_in_worker, [sc, box_arena, "tunnel"])
    assert there == here


def test_members_of_one_batch_may_fly_different_layouts_bit_for_bit():
    from flock_envs.dynamics import Simulator
    from flock_envs.evaluate import spawn_batch
    from flock_envs.sensing import sense, sense_reference
    cfg = SimConfig(time_limit=40)
    layouts = [make_scenario("tunnel", 12, cfg), box_arena(12, cfg), make_scenario("open", 12, cfg)]
    seeds = [3, 4, 5]
    rng = np.random.default_rng(0)
    W = np.vstack([BREAM, rng.uniform(0, 1, (2, 20))])
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 12, cfg, seeds))
    assert len(sim.layout_batch.layouts) == 3 and sim.layout_batch.member.tolist() == [0, 1, 2]
    # the kernel's sensing of mixed layouts equals the numpy reference, member by member
    s = sim.state
    for c in (cfg, cfg.replace(blocked_lookahead=20.0)):  # the line of sight sees the member's layout only
        fast = sense(s.pos, s.vel, s.active, layouts, c)
        ref = sense_reference(s.pos, s.vel, s.active, layouts, c)
        np.testing.assert_allclose(fast.features, ref.features, rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(fast.context, ref.context)
    sim.run(W)
    for b in range(3):
        alone = Simulator(layouts[b], cfg, spawn_batch(layouts[b], 12, cfg, [seeds[b]]))
        alone.run(W[b:b + 1])
        for name in ("pos", "vel", "alive", "arrived", "death_time", "arrival_time"):
            np.testing.assert_array_equal(getattr(sim.state, name)[b], getattr(alone.state, name)[0])
        np.testing.assert_array_equal(sim.series.gamma[b, :alone.series.length],
                                      alone.series.gamma[0, :alone.series.length])


_WALLS = [[[-12, -12], [62, -12], [62, -10], [-12, -10]], [[-12, 10], [62, 10], [62, 12], [-12, 12]],
          [[-12, -10], [-10, -10], [-10, 10], [-12, 10]], [[60, -10], [62, -10], [62, 10], [60, 10]]]


@pytest.mark.parametrize("extra, start, target, match", [
    # a 2 x 2 block whose corner (3, 5) pokes into the start region (-8, -6)..(4, 6)
    ([[[3, 5], [5, 5], [5, 7], [3, 7]]], ((-8, -6), (4, 6)), (52, 0),
     r"obstacle 4 \(obstacle\) overlaps the start region \[-8.0, -6.0\]..\[4.0, 6.0\]"),
    # a block that holds the whole start region (no vertex of either inside the other's edges)
    ([[[-9, -7], [5, -7], [5, 7], [-9, 7]]], ((-8, -6), (4, 6)), (52, 0), r"obstacle 4 .* overlaps the start region"),
    # a thin bar across the start region: no vertex inside either, edges cross
    ([[[-1, -20], [1, -20], [1, 20], [-1, 20]]], ((-8, -6), (4, 6)), (52, 0), "overlaps the start region"),
    # the start region beyond the right wall (x 62..70), inside the drawn bounds
    ([], ((64, -3), (70, 3)), (30, 0), "cannot be reached .* the start region lies outside the walls"),
    # the target centre inside a block
    ([[[48, -3], [56, -3], [56, 3], [48, 3]]], ((-8, -6), (4, 6)), (52, 0),
     r"the target centre \[52.0, 0.0\] lies inside obstacle 4"),
    # the target walled in by a closed ring of four bars around it
    ([[[44, -8], [58, -8], [58, -6], [44, -6]], [[44, 6], [58, 6], [58, 8], [44, 8]],
      [[44, -6], [46, -6], [46, 6], [44, 6]], [[56, -6], [58, -6], [58, 6], [56, 6]]],
     ((-8, -6), (4, 6)), (52, 0), "cannot be reached .* obstacles seal the target off"),
])
def test_from_polygons_refuses_maps_that_cannot_be_flown(extra, start, target, match):
    with pytest.raises(ValueError, match=match):
        Scenario.from_polygons("u", _WALLS + extra, *start, target, 4, bounds=(-14, -14, 72, 14))
    # the same map is accepted when asked not to check (e.g. to test a failure on purpose)
    Scenario.from_polygons("u", _WALLS + extra, *start, target, 4, bounds=(-14, -14, 72, 14), check_layout=False)


def test_from_polygons_accepts_a_start_region_next_to_an_obstacle_and_a_target_in_a_pocket():
    # touching the start region is not overlapping it; a pocket open to the start is reachable
    touching = [[4, -2], [6, -2], [6, 2], [4, 2]]
    pocket = [[44, -8], [58, -8], [58, 8], [44, 8], [44, 6], [56, 6], [56, -6], [44, -6]]  # opens to -x
    sc = Scenario.from_polygons("ok", _WALLS + [touching, pocket], (-8, -6), (4, 6), (52, 0), 4)
    assert sc.obstacle_kinds[-1] == "obstacle"
    for name in ("tunnel", "open", "moving", "channel"):
        make_scenario(name, 100, SimConfig())  # the built-in maps pass their own check


@pytest.mark.parametrize("bad, shown", [
    ("1", "str '1'"), (True, "bool True"), (np.True_, r"bool np\.True_"), (1 + 2j, r"complex \(1\+2j\)"),
    (b"1", "bytes b'1'"), (None, "NoneType None"),
])
def test_polygon_vertices_refuse_strings_booleans_and_complex_numbers_naming_the_value(bad, shown):
    poly = [[0, 0], [4, 0], [bad, 4]]
    with pytest.raises(ValueError, match=rf"obstacle 0 \(obstacle\) of scenario 'v': vertices must be real "
                                         rf"numbers, got (np\.)?{shown}"):
        Scenario.from_polygons("v", [poly], (-8, -6), (-4, 6), (20, 0), 2, check_layout=False)
    for array, dtype in ((np.array([[0, 0], [4, 0], [0, 4]], dtype=bool), "bool"),
                         (np.array([[0, 0], [4, 0], [0, 4]], dtype=complex), "complex128"),
                         (np.array([["0", "0"], ["4", "0"], ["0", "4"]]), "<U1")):
        with pytest.raises(ValueError, match=f"vertices must be real numbers, got an array of dtype {dtype}"):
            check_polygon(array)
    with pytest.raises(ValueError, match="start_low must be real numbers, got bool True"):
        Scenario.from_polygons("v", [], (True, 0), (4, 6), (20, 0), 2)


def test_the_scenarios_package_imports_without_a_loop_and_keeps_its_names():
    import ast
    from pathlib import Path

    import flock_envs.procedural
    import flock_envs.scenarios as pkg
    from flock_envs.scenarios import procedural

    order = ["grid", "route", "model", "builtin", "procedural", "registry", "packing"]  # as the package docstring says
    root = Path(pkg.__file__).parent
    assert sorted(p.stem for p in root.glob("*.py") if p.stem != "__init__") == sorted(order)
    for k, name in enumerate(order):
        tree = ast.parse((root / f"{name}.py").read_text())
        # module-level imports only (a function-level import runs after every module is loaded)
        siblings = {node.module.split(".")[0] for node in tree.body
                    if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module}
        assert siblings <= set(order[:k]), (name, siblings - set(order[:k]))
    assert flock_envs.procedural is procedural  # the old module name is the same module
    for name in ("Scenario", "FlowChannel", "LayoutBatch", "LayoutArrays", "SCENARIOS", "register_scenario",
                 "resolve_layouts", "layout_rng", "tunnel", "start_region", "check_polygon", "ENV_IDS"):
        assert hasattr(pkg, name), name


def test_register_scenario_registers_its_gym_id_too():
    from flock_envs.scenarios import ENV_IDS, env_id

    assert flock_envs.ENV_IDS is ENV_IDS
    assert {n: ENV_IDS[n] for n in ("tunnel", "open", "random", "moving", "channel")} == {
        "tunnel": "GFlock-Tunnel-v0", "open": "GFlock-Open-v0", "random": "GFlock-Random-v0",
        "moving": "GFlock-Moving-v0", "channel": "GFlock-Channel-v0"}
    register_scenario("test-gym-box", box_arena, overwrite=True)
    try:
        assert ENV_IDS["test-gym-box"] == env_id("test-gym-box") == "GFlock-Test-gym-box-v0"
        env = gym.make("GFlock-Test-gym-box-v0", n_agents=5, time_limit=5.0)
        env.reset(seed=0)
        assert env.unwrapped.core.scenario == box_arena(5, SimConfig())
        env.close()
        register_scenario("test-gym-box", box_arena, overwrite=True)  # again: replaced, no duplicate entry
        assert list(ENV_IDS).count("test-gym-box") == 1
    finally:
        SCENARIOS.pop("test-gym-box", None)
        ENV_IDS.pop("test-gym-box", None)
        gym.envs.registration.registry.pop("GFlock-Test-gym-box-v0", None)
