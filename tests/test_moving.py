"""Moving obstacles: poses as functions of time, sensing and contact where they are, the
``moving`` scenario and its faces."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import alive_robots_are_in_free_space, run_pettingzoo_checkers, rect
import flock_envs
from flock_envs import BREAM, Scenario, SimConfig, evaluate
from flock_envs.dynamics import Simulator
from flock_envs.envs.render import Renderer
from flock_envs.evaluate import spawn_batch
from flock_envs.geometry import MovingObstacle, inside_polygon
from flock_envs.scenarios import make_scenario
from flock_envs.sensing import sense, sense_reference
from flock_envs.state import SwarmState

gym.register_envs(flock_envs)
SMALL = dict(n_agents=6, time_limit=12.0)
SQUARE = np.array(rect(-1, -1, 1, 1), dtype=float)


def arena(*movers):
    walls = [rect(-22, -22, 62, -20), rect(-22, 20, 62, 22), rect(-22, -20, -20, 20), rect(60, -20, 62, 20)]
    return Scenario.from_polygons("arena", walls, (-15, -5), (-5, 5), (50, 0), 4, moving=movers)


def test_poses_are_pure_functions_of_time():
    m = MovingObstacle.line(SQUARE, (0, 0), (10, 0), speed=2.0, phase=0.0)
    np.testing.assert_allclose([m.offset(t) for t in (0, 2.5, 5, 7.5, 10, 12.5)],
                               [[0, 0], [5, 0], [10, 0], [5, 0], [0, 0], [5, 0]], atol=1e-12)
    assert m.offset(3.0).tolist() == m.offset(3.0).tolist()
    half = MovingObstacle.line(SQUARE, (0, 0), (10, 0), speed=2.0, phase=0.5)
    np.testing.assert_allclose(half.offset(0.0), [10, 0])
    c = MovingObstacle.circle(SQUARE, (5, 5), 2.0, speed=np.pi, phase=0.25)  # a quarter turn per second
    np.testing.assert_allclose([c.offset(0.0), c.offset(1.0)], [[5, 7], [3, 5]], atol=1e-12)
    with pytest.raises(ValueError, match="phase in"):
        MovingObstacle.line(SQUARE, (0, 0), (1, 0), speed=1.0, phase=1.5)
    with pytest.raises(ValueError, match="a != b"):
        MovingObstacle.line(SQUARE, (0, 0), (0, 0), speed=1.0)
    with pytest.raises(ValueError, match="moving obstacle 0 .*not simple"):
        arena(MovingObstacle.line([[0, 0], [2, 2], [2, 0], [0, 2]], (0, 0), (1, 0), 1.0))


def test_sensing_sees_moving_obstacles_where_they_are():
    cfg = SimConfig()
    sc = arena(MovingObstacle.line(SQUARE, (10, -10), (10, 10), speed=2.0),
               MovingObstacle.circle(SQUARE, (30, 0), 5.0, speed=1.0, phase=0.3))
    rng = np.random.default_rng(1)
    pos = rng.uniform([5, -12], [37, 12], size=(2, 40, 2))
    vel = rng.normal(size=pos.shape)
    active = rng.random((2, 40)) < 0.9
    sight = SimConfig(blocked_lookahead=30.0)  # the line-of-sight context model sees them too
    for t, c in ((0.0, cfg), (3.3, cfg), (11.0, cfg), (3.3, sight)):
        fast = sense(pos, vel, active, sc, c, time=t)
        ref = sense_reference(pos, vel, active, sc, c, time=t)
        np.testing.assert_allclose(fast.features, ref.features, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(fast.context, ref.context)
        np.testing.assert_allclose(fast.clearance, ref.clearance, rtol=1e-9, atol=1e-9)
    robot = np.array([[[10.0, 3.0]]])  # at t = 7.5 the square (from y = -10 at 2 m/s) spans y 4..6
    near = sense(robot, np.zeros_like(robot), np.ones((1, 1), bool), sc, cfg, time=7.5)
    far = sense(robot, np.zeros_like(robot), np.ones((1, 1), bool), sc, cfg, time=0.0)
    np.testing.assert_allclose(near.obstacle_avoidance[0, 0], [0.0, -3.0], atol=1e-9)  # (R3 - 1) downwards
    assert far.context[0, 0] == 0  # at t = 0 it is 12 m away


def test_a_robot_hit_by_a_moving_obstacle_dies():
    cfg = SimConfig(dt=0.5, collision_distance=0.0)
    # a square sweeping +x at 4 m/s from x = 0 meets a robot standing at x = 5 (and one at y = 8 it misses)
    sc = arena(MovingObstacle.line(SQUARE, (0, 0), (40, 0), speed=4.0))
    st_ = SwarmState.initial(np.array([[[5.0, 0.0], [5.0, 8.0]]]), np.zeros((1, 2, 2)))
    sim = Simulator(sc, cfg, st_)
    for _ in range(4):
        sim.step(dv=np.zeros((1, 2, 2)))
    # front edge at x = 1 + 4 t reaches x = 5 - robot_radius at t = 0.95 s: step 2 (0.5 .. 1.0 s)
    assert sim.state.alive[0].tolist() == [False, True]
    assert sim.state.death_time[0, 0] == 1.0
    np.testing.assert_array_equal(sim.state.pos[0, 0], [5.0, 0.0])  # it stood still: it died where it stood
    # a fast obstacle cannot jump over a robot either: 40 m/s, dt 1 s
    fast = arena(MovingObstacle.line(SQUARE, (0, 0), (58, 0), speed=40.0))
    sim = Simulator(fast, SimConfig(dt=1.0, collision_distance=0.0),
                    SwarmState.initial(np.array([[[20.0, 0.0]]]), np.zeros((1, 1, 2))))
    sim.step(dv=np.zeros((1, 1, 2)))
    assert not sim.state.alive[0, 0]


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), dt=st.floats(0.05, 1.0), v_max=st.floats(1.0, 50.0),
       speed=st.floats(0.5, 30.0))
def test_no_live_robot_is_ever_inside_a_moving_obstacle(seed, dt, v_max, speed):
    cfg = SimConfig(dt=dt, v_max=v_max, a_max=100.0, collision_distance=0.0)
    big = np.array(rect(-3, -3, 3, 3), dtype=float)
    sc = arena(MovingObstacle.line(big, (-12, -15), (-12, 15), speed=speed, phase=0.1),
               MovingObstacle.circle(big, (20, 0), 8.0, speed=speed))
    sim = Simulator(sc, cfg, spawn_batch(sc, 20, cfg, [seed]))
    rng = np.random.default_rng(seed)
    for _ in range(20):
        sim.step(dv=rng.normal(size=(1, 20, 2)) * 100.0 * dt)
        alive_robots_are_in_free_space(sim)
        p = sim.state.pos[0, sim.state.active[0]]
        for poly in sc.obstacles_at(sim.state.steps * dt)[len(sc.obstacles):]:
            assert not inside_polygon(p, poly).any()


def test_moving_scenario_batch_equals_rows_alone_and_renders_the_motion():
    rng = np.random.default_rng(0)
    W = np.vstack([BREAM, rng.uniform(0, 1, (1, 20))])
    batch = evaluate(W, scenario="moving", n_agents=10, seeds=[0, 1], time_limit=60)
    for p in range(2):
        alone = evaluate(W[p], scenario="moving", n_agents=10, seeds=[1], time_limit=60)
        np.testing.assert_array_equal(batch.per_seed["fitness"][p, 1], alone.per_seed["fitness"][0])
    sc = make_scenario("moving", 10, SimConfig())
    tunnel = make_scenario("tunnel", 10, SimConfig())
    assert len(sc.moving) == 3 and len(sc.obstacles) == len(tunnel.obstacles)
    assert all(np.array_equal(a, b) for a, b in zip(sc.obstacles, tunnel.obstacles))
    ev = evaluate(BREAM, scenario="moving", n_agents=10, seeds=[0], time_limit=20, record_trajectory=True)
    r = Renderer(ev.scenario, width=300, trail=0, config=ev.config)
    none = np.zeros((0, 2))
    first = r.frame(none, np.zeros(0, bool), np.zeros(0, bool), time=0.0)
    later = r.frame(none, np.zeros(0, bool), np.zeros(0, bool), time=10.0)
    assert not np.array_equal(first, later)  # only the moving obstacles differ
    np.testing.assert_array_equal(r.frame_at(ev.trajectory, 50, 0),
                                  r.frame(*(a[0] for a in ev.trajectory[50]), time=50 * ev.config.dt))


def test_moving_env_faces_pass_the_checkers():
    env = gym.make("GFlock-Moving-v0", **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        check_env(env.unwrapped)
    run_pettingzoo_checkers(scenario="moving", **SMALL)


def test_moving_env_passes_sb3s_checker():
    from gymnasium.wrappers import RescaleAction

    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = RescaleAction(gym.make("GFlock-Moving-v0", **SMALL), np.float32(-1), np.float32(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        sb3_checker.check_env(env, warn=True)
