"""Order parameters and fitness on hand-made series and states."""

import math

import numpy as np
import pytest

from flock_envs.dynamics import _record_all
from flock_envs.metrics import ProductFitness, episode_metrics, order_parameters
from flock_envs.params import SimConfig
from flock_envs.state import Series, SwarmState


def _record(pos, vel, alive=None, arrived=None):
    pos = np.asarray(pos, dtype=float)[None]
    vel = np.asarray(vel, dtype=float)[None]
    n = pos.shape[1]
    alive = np.ones((1, n), bool) if alive is None else np.asarray(alive)[None]
    arrived = np.zeros((1, n), bool) if arrived is None else np.asarray(arrived)[None]
    se = Series.empty(1, 0)
    _record_all(0, pos, vel, alive, arrived, 1e-6, se.gamma, se.heading, se.anisotropy,
                se.n_active, se.n_moving, se.n_alive, se.n_arrived)
    return se


def test_gamma_heading_and_anisotropy_by_hand():
    # Four robots on the unit circle: centroid 0, gamma = 1. Headings 0, 0, pi/2, 0.
    se = _record([[1, 0], [-1, 0], [0, 1], [0, -1]], [[1, 0], [2, 0], [0, 1], [1, 0]])
    assert se.gamma[0, 0] == pytest.approx(1.0)
    delta = math.atan2(1.0, 3.0)  # circular mean of the unit headings (3, 1) / 4
    assert se.heading[0, 0] == pytest.approx(delta)
    expect = (3 * delta**2 + (math.pi / 2 - delta) ** 2) / 4
    assert se.anisotropy[0, 0] == pytest.approx(expect)
    assert (se.n_active[0, 0], se.n_moving[0, 0]) == (4, 4)


def test_anisotropy_wraps_angles():
    # Headings +-(pi - 0.01): deviation from the flock heading (pi) is +-0.01, not ~2 pi.
    se = _record([[0, 0], [3, 0]], [[-1, math.tan(0.01)], [-1, -math.tan(0.01)]])
    assert se.anisotropy[0, 0] == pytest.approx(1e-4, rel=1e-6)


def test_dead_arrived_and_still_robots_are_left_out():
    se = _record([[0, 0], [2, 0], [50, 50], [-50, 0]], [[1, 0], [0, 0], [0, 1], [0, 1]],
                 alive=[True, True, False, True], arrived=[False, False, False, True])
    assert se.n_active[0, 0] == 2 and se.n_moving[0, 0] == 1
    assert se.gamma[0, 0] == pytest.approx(1.0)  # robots at 0 and 2 about centroid 1
    assert se.anisotropy[0, 0] == 0.0  # one heading equals the flock heading
    assert (se.n_alive[0, 0], se.n_arrived[0, 0]) == (3, 1)


def _state(arrival, alive, arrived):
    n = len(arrival)
    return SwarmState(pos=np.zeros((1, n, 2)), vel=np.zeros((1, n, 2)), alive=np.array([alive]),
                      arrived=np.array([arrived]), death_time=np.full((1, n), np.inf),
                      arrival_time=np.array([arrival], dtype=float), steps=4)


def test_order_parameters_by_hand():
    cfg = SimConfig(time_limit=100.0, dt=0.5)
    se = Series.empty(1, 5)
    se.gamma[0, :4] = [1.0, 2.0, 3.0, 2.0]
    se.n_active[0, :4] = [3, 3, 2, 1]
    se.n_moving[0, :4] = [0, 3, 2, 1]
    se.anisotropy[0, :4] = [0.0, 0.3, 0.6, 0.0]
    se.length = 5  # column 4: flock empty (the last robot arrived at step 4)
    st = _state([10.0, 20.0, np.inf], [True, True, False], [True, True, False])
    m = order_parameters(se, st, cfg)
    assert m["aggregation"][0] == pytest.approx(2.0)  # mean of 1, 2, 3, 2
    assert m["uniformity"][0] == pytest.approx(0.5)  # (1 + 0 + 1 + 0) / 4
    assert m["anisotropy"][0] == pytest.approx(0.3)  # mean over the 3 steps with headings
    assert m["average_time"][0] == pytest.approx((10 + 20 + 100) / 3)  # never-arrived counts 100 s
    assert m["death_rate"][0] == pytest.approx(1 / 3)
    assert m["arrival_rate"][0] == pytest.approx(2 / 3)
    assert m["episode_steps"][0] == 4 and m["episode_time"][0] == pytest.approx(2.0)


def test_product_fitness_is_the_documented_product():
    m = {"average_time": np.array([50.0]), "death_rate": np.array([0.25]),
         "aggregation": np.array([2.0]), "uniformity": np.array([0.4]),
         "anisotropy": np.array([0.15]), "arrival_rate": np.array([0.5])}
    f = ProductFitness(alpha=2.0, aggregation_floor=0.0, uniformity_floor=0.1,
                       anisotropy_floor=0.05, kappa=2.0)(m)
    expect = 2.0 * 50 * 1.25 * 2.0 * 0.5 * 0.2 * math.exp(2.0 * 0.5)
    assert f["fitness"][0] == pytest.approx(expect)
    assert f["death_factor"][0] == pytest.approx(1.25)
    assert f["arrival_factor"][0] == pytest.approx(math.e)
    bare = ProductFitness(aggregation_floor=0, uniformity_floor=0, anisotropy_floor=0, kappa=0)(m)
    assert bare["fitness"][0] == pytest.approx(50 * 1.25 * 2.0 * 0.4 * 0.15)


def test_frozen_swarm_is_worse_than_a_flying_one():
    # The degenerate optimum of the bare product (no motion: U = Theta = 0) must not win.
    from flock_envs import BREAM, evaluate
    flying = evaluate(BREAM, n_agents=10, seeds=[0])
    frozen = evaluate(np.zeros(20), n_agents=10, seeds=[0])
    assert frozen["uniformity"][0] == pytest.approx(0.0, abs=1e-20)
    assert frozen["anisotropy"][0] == 0.0 and flying["arrival_rate"][0] > 0
    assert frozen.fitness[0] > flying.fitness[0]


def test_bad_fitness_parameters():
    with pytest.raises(ValueError, match="kappa"):
        ProductFitness(kappa=float("nan"))


def test_episode_metrics_contains_every_name():
    from flock_envs import METRIC_NAMES
    se = Series.empty(1, 2)
    se.length = 1
    se.n_active[0, 0] = 2
    m = episode_metrics(se, _state([np.inf, np.inf], [True, True], [False, False]), SimConfig())
    assert set(METRIC_NAMES) <= set(m)
    assert all(np.isfinite(v).all() for v in m.values())
