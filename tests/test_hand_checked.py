"""Expected values derived by hand (or by an independent numpy reference) for the rules
that a plausible one-line bug could break without any other test noticing."""

import math

import numpy as np
import pytest

from conftest import make_test_scenario, rect
from flock_envs.dynamics import Simulator, _record_all, decide
from flock_envs.metrics import order_parameters
from flock_envs.params import SimConfig
from flock_envs.scenarios import make_scenario
from flock_envs.sensing import CONFINED, FREE_FLIGHT, NEAR_TARGET, OBSTACLE_SIDE, sense, sense_reference
from flock_envs.state import Series, SwarmState


def _sim(pos, vel, scenario, config):
    state = SwarmState.initial(np.asarray(pos, float)[None], np.asarray(vel, float)[None])
    return Simulator(scenario, config, state)


# ----------------------------------------------------------------------------- contexts

def test_near_target_takes_precedence_over_confined_and_obstacle_side(config):
    # Target at (0, 20) in the middle of a corridor y in (18, 22) whose walls are 2 m away
    # (confined if it were not near the target), and a block 2 m from a second robot.
    upper, lower = rect(-5, 22, 5, 30), rect(-5, 10, 5, 18)
    block = rect(8, 19, 10, 21)
    sc = make_test_scenario([upper, lower, block], target=(0.0, 20.0))
    pos = np.array([[[0.0, 20.0], [12.0, 20.0], [0.0, 40.0], [30.0, 20.0]]])
    s = sense(pos, np.zeros_like(pos), np.ones((1, 4), bool), sc, config)
    # robot 0: on the target, between two walls 2 m away -> near_target, not confined;
    # robot 1: 12 m from the target (< 15), block 2 m away, walls 7 m -> near_target, not obstacle_side;
    # robot 2: 20 m from the target, nothing within R3 -> free flight;
    # robot 3: 30 m from the target, nothing within R3 -> free flight.
    assert s.context[0].tolist() == [NEAR_TARGET, NEAR_TARGET, FREE_FLIGHT, FREE_FLIGHT]
    # ...and without the target nearby the same spots are confined / obstacle_side:
    far = make_test_scenario([upper, lower, block], target=(0.0, -80.0))
    s_far = sense(pos, np.zeros_like(pos), np.ones((1, 4), bool), far, config)
    assert s_far.context[0, :2].tolist() == [CONFINED, OBSTACLE_SIDE]


def _mixed_scenario():
    """A target between obstacles, and a corridor and a block far from it."""
    upper, lower = rect(-5, 22, 5, 30), rect(-5, 10, 5, 18)  # corridor y in (18, 22) through the target
    block = rect(8, 19, 10, 21)
    far_upper, far_lower = rect(25, 42, 35, 50), rect(25, 30, 35, 38)  # corridor y in (38, 42)
    far_block = rect(-27, -2, -23, 2)
    return make_test_scenario([upper, lower, block, far_upper, far_lower, far_block], target=(0.0, 20.0))


def _mixed_layout(rng, B, n):
    """Random robots near the target (among obstacles), in the far corridor and anywhere."""
    k = n // 3
    pos = rng.uniform([-30.0, -10.0], [40.0, 50.0], size=(B, n, 2))
    pos[:, :k] = rng.uniform([-8.0, 14.0], [14.0, 26.0], size=(B, k, 2))
    pos[:, k:2 * k] = rng.uniform([24.0, 37.0], [36.0, 43.0], size=(B, k, 2))
    vel = rng.normal(size=(B, n, 2)) * (rng.random((B, n, 1)) < 0.8)
    active = rng.random((B, n)) < 0.9
    return pos, vel, active


@pytest.mark.parametrize("n", [12, 40])
def test_kernel_matches_the_reference_in_every_context(n, config):
    """The numpy reference and the kernel agree on layouts where all four contexts occur,
    including robots near the target that also have obstacles within R3."""
    sc = _mixed_scenario()
    rng = np.random.default_rng(n)
    pos, vel, active = _mixed_layout(rng, 3, n)
    fast = sense(pos, vel, active, sc, config)
    ref = sense_reference(pos, vel, active, sc, config)
    np.testing.assert_array_equal(fast.context, ref.context)
    np.testing.assert_allclose(fast.features, ref.features, rtol=1e-10, atol=1e-10)
    contexts = set(ref.context[active].tolist())
    assert contexts == {FREE_FLIGHT, OBSTACLE_SIDE, CONFINED, NEAR_TARGET}
    # The precedence is exercised: robots near the target that sense obstacles.
    no_target = sense_reference(pos, vel, active, sc, config.replace(r_near_target=0.0))
    overridden = active & (ref.context == NEAR_TARGET)
    assert set(no_target.context[overridden].tolist()) >= {OBSTACLE_SIDE, CONFINED}


def test_tunnel_reference_covers_every_context(config):
    """The tunnel scenario with robots along the whole route, near-target ones included."""
    n = 60
    sc = make_scenario("tunnel", n, config)
    rng = np.random.default_rng(5)
    xs = np.linspace(20, 150, n)
    pos = np.stack([np.stack([xs + rng.uniform(-1, 1, n), rng.uniform(-10, 10, n)], -1) for _ in range(2)])
    pos[:, :8] = rng.uniform([46, -2.5], [59, 2.5], size=(2, 8, 2))  # inside the corridor
    vel = rng.normal(size=pos.shape)
    active = np.ones((2, n), bool)
    fast = sense(pos, vel, active, sc, config)
    ref = sense_reference(pos, vel, active, sc, config)
    np.testing.assert_array_equal(fast.context, ref.context)
    np.testing.assert_allclose(fast.features, ref.features, rtol=1e-10, atol=1e-10)
    assert set(ref.context.ravel().tolist()) == {FREE_FLIGHT, OBSTACLE_SIDE, CONFINED, NEAR_TARGET}


# ----------------------------------------------------------------------------- deaths and arrivals

def test_death_wins_over_arrival_in_the_same_step():
    # Two robots fly into the target circle (centre (0, 20), radius 1) and end 0.4 m apart,
    # closer than the collision distance 0.5: both die there, neither arrives.
    cfg = SimConfig(dt=1.0, collision_distance=0.5, robot_radius=0.2, v_max=10, a_max=10)
    sc = make_test_scenario([], target=(0.0, 20.0), target_radius=1.0)
    sim = _sim([[-0.5, 18.5], [0.5, 18.5], [5.0, 20.5]], [[0.3, 1.5], [-0.3, 1.5], [-4.5, 0.0]], sc, cfg)
    sim.step(dv=np.zeros((1, 3, 2)))
    s = sim.state
    np.testing.assert_allclose(s.pos[0, :2], [[-0.2, 20.0], [0.2, 20.0]])
    assert s.alive[0].tolist() == [False, False, True]
    assert s.arrived[0].tolist() == [False, False, True]  # robot 2 lands alone at (0.5, 20.5), 0.58 m from robot 1
    assert s.death_time[0, :2].tolist() == [1.0, 1.0] and np.isinf(s.arrival_time[0, :2]).all()
    assert sim.series.n_arrived[0, 1] == 1 and sim.series.n_alive[0, 1] == 1


def test_obstacle_contact_inside_the_target_is_a_death():
    cfg = SimConfig(dt=1.0, collision_distance=0.0, robot_radius=0.2, v_max=10, a_max=10)
    sc = make_test_scenario([rect(0.1, 19, 1, 21)], target=(0.0, 20.0), target_radius=1.0)
    sim = _sim([[-1.0, 20.0]], [[1.0, 0.0]], sc, cfg)  # lands at (0, 20), 0.1 m from the block
    sim.step(dv=np.zeros((1, 1, 2)))
    assert not sim.state.alive[0, 0] and not sim.state.arrived[0, 0]


# ----------------------------------------------------------------------------- the acceleration limit

@pytest.mark.parametrize("dv, expect", [
    ((3.0, 4.0), (0.6, 0.8)),  # |dv| = 5 -> scaled to the disc of radius 1 (a box would give (1, 1))
    ((-0.6, 0.8), (-0.6, 0.8)),  # on the disc: unchanged
    ((0.9, 0.9), (0.9 / math.sqrt(1.62), 0.9 / math.sqrt(1.62))),  # inside the box, outside the disc
    ((1e155, 0.0), (1.0, 0.0)),  # the squares would overflow
    ((1e308, -1e308), (math.sqrt(0.5), -math.sqrt(0.5))),
    ((-1e-200, 0.0), (-1e-200, 0.0)),  # tiny: as is
])
def test_acceleration_limit_is_a_disc(dv, expect):
    # a_max * dt = 1; v_max = 100 never binds, so the velocity is exactly the limited dv.
    cfg = SimConfig(dt=1.0, a_max=1.0, v_max=100.0, collision_distance=0.0)
    sim = _sim([[0.0, 0.0]], [[0.0, 0.0]], make_test_scenario([]), cfg)
    sim.step(dv=np.array([[dv]], dtype=float))
    np.testing.assert_allclose(sim.state.vel[0, 0], expect, rtol=1e-15, atol=0)
    assert np.hypot(*sim.state.vel[0, 0]) <= 1.0 + 1e-15


def test_rule_decision_is_limited_like_an_external_dv(config):
    """The fused decision in the action kernel limits |dv| to a_max * dt like dv from outside:
    independent numpy reference ``dv * min(1, a_max dt / |dv|)`` from rest, v_max not binding."""
    cfg = SimConfig(dt=0.5, a_max=1.0, gain=20.0, v_max=100.0, collision_distance=0.0)
    sc = make_scenario("tunnel", 12, cfg)
    rng = np.random.default_rng(3)
    pos = rng.uniform([5, -10], [25, 10], size=(1, 12, 2))
    weights = rng.uniform(0.2, 1.0, size=(1, 20))
    state = SwarmState.initial(pos.copy(), np.zeros_like(pos))
    sim = Simulator(sc, cfg, state)
    raw = decide(weights, sim.sensing(), cfg)[0]
    norm = np.hypot(raw[:, 0], raw[:, 1])
    limit = cfg.a_max * cfg.dt
    assert (norm > limit).sum() >= 3 and (np.abs(raw) > limit).any()  # the limit matters here
    expect = raw * np.minimum(1.0, limit / norm)[:, None]
    sim.step(weights=weights)
    alive = sim.state.alive[0]
    np.testing.assert_allclose(sim.state.vel[0, alive], expect[alive], rtol=1e-12, atol=1e-15)
    assert (np.hypot(*sim.state.vel[0].T) <= limit * (1 + 1e-12)).all()


def test_speed_limit_applies_after_the_acceleration_limit():
    # v = (1.5, 0), dv = (0, 5) -> limited to (0, 1) -> v = (1.5, 1), |v| = 1.803 > v_max = 1.5
    cfg = SimConfig(dt=1.0, a_max=1.0, v_max=1.5, collision_distance=0.0)
    sim = _sim([[0.0, 0.0]], [[1.5, 0.0]], make_test_scenario([]), cfg)
    sim.step(dv=np.array([[[0.0, 5.0]]]))
    np.testing.assert_allclose(sim.state.vel[0, 0], np.array([1.5, 1.0]) * 1.5 / math.hypot(1.5, 1.0))


# ----------------------------------------------------------------------------- anisotropy

def _record(pos, vel, alive=None):
    pos = np.asarray(pos, dtype=float)[None]
    vel = np.asarray(vel, dtype=float)[None]
    n = pos.shape[1]
    alive = np.ones((1, n), bool) if alive is None else np.asarray(alive)[None]
    se = Series.empty(1, 0)
    _record_all(0, pos, vel, alive, np.zeros((1, n), bool), 1e-6, *se.columns())
    return se


def test_anisotropy_is_the_mean_over_the_moving_robots():
    # Three robots in the flock, two moving (headings 0 and pi/2), one at rest.
    # delta = pi/4; deviations -pi/4, +pi/4 -> mean over the 2 moving robots (pi/4)^2
    # (over the 3 active ones it would be 2 (pi/4)^2 / 3).
    se = _record([[0, 0], [5, 0], [0, 5]], [[1, 0], [0, 2], [0, 0]])
    assert (se.n_active[0, 0], se.n_moving[0, 0]) == (3, 2)
    assert se.heading[0, 0] == pytest.approx(math.pi / 4)
    assert se.anisotropy[0, 0] == pytest.approx((math.pi / 4) ** 2, rel=1e-12)
    # a dead robot's heading counts nowhere
    se = _record([[0, 0], [5, 0], [0, 5]], [[1, 0], [0, 2], [-1, 0]], alive=[True, True, False])
    assert se.anisotropy[0, 0] == pytest.approx((math.pi / 4) ** 2, rel=1e-12)


def test_episode_anisotropy_leaves_out_steps_without_a_moving_robot():
    cfg = SimConfig(time_limit=1.0, dt=0.25)  # 4 steps
    se = Series.empty(1, 4)
    se.length = 5
    se.n_active[0] = [3, 3, 3, 3, 3]
    se.n_moving[0] = [0, 2, 3, 0, 1]
    se.anisotropy[0] = [0.0, 0.4, 0.1, 0.0, 0.7]
    se.gamma[0] = [1.0, 1.0, 1.0, 1.0, 1.0]
    state = SwarmState.initial(np.zeros((1, 3, 2)), np.zeros((1, 3, 2)))
    m = order_parameters(se, state, cfg)
    # mean over the 3 steps with a moving robot, not over all 5 steps with robots in the flock
    assert m["anisotropy"][0] == pytest.approx((0.4 + 0.1 + 0.7) / 3, rel=1e-12)


def test_comparison_table_marks_a_higher_arrival_rate_as_better_and_lower_metrics_as_before():
    from optimizers.results import comparison_table

    base = {"arrival_rate": np.array([0.5, 0.6, 0.7, 0.5, 0.6, 0.6, 0.5]), "death_rate": np.full(7, 0.5)}
    more = {"arrival_rate": base["arrival_rate"] + 0.3, "death_rate": np.full(7, 0.2)}
    rows = comparison_table({"A": base, "B": more}, baseline="A", metrics=("arrival_rate", "death_rate")).splitlines()
    assert rows[2].startswith("| arrival_rate") and rows[2].endswith(" ✓ |")  # +0.3 arrivals: better
    assert rows[3].startswith("| death_rate") and rows[3].endswith(" ✓ |")  # fewer deaths: better
    rows = comparison_table({"A": more, "B": base}, baseline="A", metrics=("arrival_rate",)).splitlines()
    assert rows[2].endswith(" ✗ |")
