"""The realism options (issue 10): each one alone, hand-checked where a hand case exists.

With every option off an episode is bit for bit the ideal one of the code before the
options (the fingerprints in ``tests/data/ideal_golden.json``, see ``tests/golden_ideal.py``).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

import flock_envs as fe
from flock_envs import BREAM, brian, evaluate
from flock_envs.dynamics import Simulator, decide
from flock_envs.evaluate import spawn_batch
from flock_envs.params import ROBOTSIM_LIKE, SimConfig
from flock_envs.realism import RealParams
from flock_envs.scenarios import FlowChannel, Scenario, resolve_scenario
from flock_envs.sensing import ATTRACTION, OBSTACLE_AVOIDANCE, sense
from flock_envs.state import SwarmState

from golden_ideal import GOLDEN, fingerprints

#: A moderate level of each option, for "changes the episode" (wind_angle and wind_gust_time
#: only shape the wind: they are tested with it).
MODERATE = {"position_noise": 0.2, "velocity_noise": 0.1, "latency": 0.4, "comm_delay": 0.4, "sense_period": 0.6,
            "comm_range": 5.0, "packet_loss": 0.3, "accel_noise": 0.3, "wind_speed": 0.3, "wind_gust": 0.3,
            "relaxation_time": 1.0, "failure_rate": 0.01}
#: A lone robot far from every wall of the open arena, and the arena.
LONE = np.array([[[80.0, 0.0]]])


def open_arena() -> Scenario:
    return resolve_scenario("open", 1, SimConfig())


def zeros() -> np.ndarray:
    return np.zeros(20)


# ----------------------------------------------------------------------------- off = ideal
def test_every_option_off_is_bit_for_bit_the_code_before_the_options():
    want = json.loads(GOLDEN.read_text())
    got = fingerprints()
    assert {case: {k: got[case].get(k) for k in fields} for case, fields in want.items()} == want


def test_config_knows_which_options_are_on():
    assert SimConfig().ideal and SimConfig().perception_ideal
    assert SimConfig(wind_angle=1.0, wind_gust_time=3.0).ideal  # they only shape a wind that is off
    for name, value in MODERATE.items():
        cfg = SimConfig(**{name: value})
        assert not cfg.ideal, name
        assert RealParams.of(cfg).on
    assert SimConfig(latency=0.4).latency_steps == 2 and SimConfig(sense_period=0.1).sense_period_steps == 1
    with pytest.raises(ValueError, match="packet_loss = 1.5"):
        SimConfig(packet_loss=1.5)
    with pytest.raises(ValueError, match="latency = -1"):
        evaluate(BREAM, latency=-1.0)


@pytest.mark.parametrize("name", sorted(MODERATE))
def test_each_option_alone_changes_the_episode_and_stays_deterministic(name):
    kw = dict(n_agents=12, seeds=[1000, 1001], time_limit=60.0)
    w = np.stack([BREAM, brian()])
    ideal = evaluate(w, **kw)
    a = evaluate(w, **kw, **{name: MODERATE[name]})
    b = evaluate(w, **kw, **{name: MODERATE[name]})
    assert not np.array_equal(a.final_state.pos, ideal.final_state.pos), name
    np.testing.assert_array_equal(a.final_state.pos, b.final_state.pos)  # same seed, same episode
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])


def test_with_every_option_on_a_row_alone_equals_the_row_in_its_batch():
    cfg = {**ROBOTSIM_LIKE, "comm_range": 6.0, "failure_rate": 0.005, "time_limit": 60.0}
    w = np.stack([BREAM, brian(), np.full(20, 0.5)])
    batch = evaluate(w, n_agents=15, seeds=[3, 4], **cfg)
    for p in range(3):
        for s, seed in enumerate((3, 4)):
            alone = evaluate(w[p], n_agents=15, seeds=[seed], **cfg)
            for k in batch.per_seed:
                assert alone.per_seed[k][0, 0] == batch.per_seed[k][p, s], (p, seed, k)


def test_the_python_step_loop_and_the_compiled_loop_agree_with_every_option_on():
    cfg = SimConfig(**{**ROBOTSIM_LIKE, "comm_range": 6.0, "failure_rate": 0.01, "time_limit": 30.0})
    sc = resolve_scenario("tunnel", 10, cfg)
    w = np.tile(brian(), (2, 1))
    runs = []
    for loop in ("compiled", "python"):
        sim = Simulator(sc, cfg, spawn_batch(sc, 10, cfg, [5, 6]))
        if loop == "compiled":
            sim.run(w)
        else:
            while not sim.done:
                sim.step(weights=w)
        runs.append(sim.state)
    for field in ("pos", "vel", "alive", "failed", "death_time", "arrival_time"):
        np.testing.assert_array_equal(getattr(runs[0], field), getattr(runs[1], field), err_msg=field)


# ----------------------------------------------------------------------------- perception
def test_latency_of_one_step_acts_on_the_ideal_rule_of_the_previous_state():
    """dv at step t is what the ideal rule computes from the state of step t - 1 (hand case of the issue)."""
    lagged = SimConfig(latency=SimConfig().dt, time_limit=20.0)
    ideal = SimConfig(time_limit=20.0)
    sc = resolve_scenario("tunnel", 8, ideal)
    w = brian()[None]
    sim = Simulator(sc, lagged, spawn_batch(sc, 8, lagged, [2]))
    states = [sim.state.copy()]
    for t in range(1, 25):
        sim.step(weights=w)
        states.append(sim.state.copy())
        before, older = states[t - 1], states[max(0, t - 2)]
        # the ideal step from the state of t - 1, driven by the rule of the state of t - 2
        # (the state the lagged robots perceived), must land exactly where the lagged one did
        seen = sense(older.pos, older.vel, older.active, sc, ideal)
        dv = decide(w, seen, ideal)
        check = Simulator(sc, ideal, before.copy())
        check.step(dv=np.where(before.active[..., None], dv, 0.0))
        np.testing.assert_array_equal(check.state.pos, sim.state.pos, err_msg=f"step {t}")
        np.testing.assert_array_equal(check.state.vel, sim.state.vel, err_msg=f"step {t}")


def test_comm_delay_shows_the_neighbours_late_and_the_robot_itself_now():
    """Three robots in the open, a message delay of one step: robot 0 feels its neighbours where they
    were one step ago, from where it is now (hand formulas of eq. (1)), and dead reckoning moves them on."""
    dt = SimConfig().dt
    pos = np.array([[[80.0, 0.0], [81.5, 0.0], [80.0, 6.0]]])  # 1: repulsion zone (< 2 m), 2: attraction ring
    vel = np.array([[[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0]]])
    for compensation in (0.0, 1.0):
        cfg = SimConfig(comm_delay=dt, delay_compensation=compensation)
        sim = Simulator(open_arena(), cfg, SwarmState.initial(pos, vel))
        before = sim.state.copy()
        sim.step(dv=np.zeros((1, 3, 2)))  # constant velocities
        seen = sim.sensing()
        me = sim.state.pos[0, 0]  # now
        late = before.pos[0] + compensation * dt * before.vel[0]  # the neighbours a step ago (+ reckoning)
        r1, r2 = np.linalg.norm(late[1] - me), np.linalg.norm(late[2] - me)
        R0, R2 = cfg.r_repulsion, cfg.r_attraction
        np.testing.assert_allclose(seen.features[0, 0, 0], (R0 - r1) * (me - late[1]) / r1, rtol=1e-12)
        np.testing.assert_allclose(seen.features[0, 0, ATTRACTION], (R2 - r2) * (late[2] - me) / r2, rtol=1e-12)
    np.testing.assert_allclose(late[1], sim.state.pos[0, 1], rtol=1e-15)  # full reckoning of straight flight: exact


def test_sense_period_holds_what_the_robots_perceive_between_refreshes():
    cfg = SimConfig(sense_period=3 * SimConfig().dt)
    sc = resolve_scenario("tunnel", 6, cfg)
    sim = Simulator(sc, cfg, spawn_batch(sc, 6, cfg, [0]))
    seen = []
    for _ in range(7):
        seen.append(sim.sensing().features.copy())
        sim.step(dv=np.full((1, 6, 2), 0.05))
    assert np.array_equal(seen[0], seen[1]) and np.array_equal(seen[0], seen[2])
    assert not np.array_equal(seen[2], seen[3])  # refreshed at step 3 ...
    assert np.array_equal(seen[3], seen[5]) and not np.array_equal(seen[5], seen[6])  # ... and 6


def test_position_noise_is_a_gaussian_fix_error_of_the_configured_sd():
    sd = 0.3
    cfg = SimConfig(position_noise=sd, velocity_noise=0.05)
    n = 3000
    sc = resolve_scenario("open", n, cfg)
    sim = Simulator(sc, cfg, spawn_batch(sc, n, cfg, [1]))
    sim.sensing()
    err = sim._percept.pos - sim.state.pos
    assert np.std(err) == pytest.approx(sd, rel=0.05)
    assert abs(np.mean(err)) < 4 * sd / math.sqrt(err.size)
    assert np.std(sim._percept.vel - sim.state.vel) == pytest.approx(0.05, rel=0.05)


def test_comm_range_removes_a_neighbour_from_every_zone():
    """Two robots 5 m apart: in the attraction ring (R1 = 4 <= 5 < R2 = 8) unless comm_range < 5."""
    pos = np.array([[[0.0, 0.0], [5.0, 0.0]]])
    vel = np.zeros_like(pos)
    active = np.ones((1, 2), bool)
    sc = open_arena()
    ideal = sense(pos + 80, vel, active, sc, SimConfig())
    np.testing.assert_allclose(ideal.features[0, 0, ATTRACTION], [3.0, 0.0])  # (R2 - r) * unit
    near = sense(pos + 80, vel, active, sc, SimConfig(comm_range=6.0))
    np.testing.assert_allclose(near.features[0, 0, ATTRACTION], [3.0, 0.0])
    cut = sense(pos + 80, vel, active, sc, SimConfig(comm_range=4.9))
    np.testing.assert_array_equal(cut.features[0, :, ATTRACTION], 0.0)


def test_packet_loss_grows_with_distance_squared():
    """loss = packet_loss * (r / r_ref)^2: with packet_loss 1, r = 4, r_ref = R2 = 8, a quarter is lost."""
    pos = np.array([[[80.0, 0.0], [84.0, 0.0]]])
    vel = np.zeros_like(pos)
    active = np.ones((1, 2), bool)
    sc = open_arena()
    cfg = SimConfig(packet_loss=1.0)
    state = SwarmState.initial(pos, vel, key=[12345])
    lost = [not sense(pos, vel, active, sc, cfg, state=state, sample=s).features[0, 0, ATTRACTION].any()
            for s in range(4000)]
    assert np.mean(lost) == pytest.approx(0.25, abs=0.025)
    near = SimConfig(packet_loss=1.0, comm_range=16.0)  # reference distance 16 m: 1/16 lost
    lost = [not sense(pos, vel, active, sc, near, state=state, sample=s).features[0, 0, ATTRACTION].any()
            for s in range(4000)]
    assert np.mean(lost) == pytest.approx(1 / 16, abs=0.012)


# ----------------------------------------------------------------------------- actuation, environment
def lone_robot(cfg: SimConfig, scenario: Scenario | None = None, pos: np.ndarray = LONE, key: int = 7) -> Simulator:
    return Simulator(scenario or open_arena(), cfg,
                     SwarmState.initial(pos, np.zeros_like(pos), key=np.full(pos.shape[0], key)))


def test_wind_carries_a_lone_robot_with_zero_weights_by_wind_speed_times_t():
    speed, angle = 0.7, 0.6
    sim = lone_robot(SimConfig(wind_speed=speed, wind_angle=angle))
    steps = 50
    for _ in range(steps):
        sim.step(weights=zeros()[None])
    t = steps * sim.config.dt
    np.testing.assert_allclose(sim.state.pos[0, 0] - LONE[0, 0], speed * t * np.array([math.cos(angle), math.sin(angle)]),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(sim.state.vel, 0.0)  # carried, not flying


def test_gusts_are_shared_by_an_episode_and_correlated_in_time():
    pos = np.array([[[80.0, -10.0], [80.0, 10.0]], [[80.0, -10.0], [80.0, 10.0]]])
    sim = Simulator(open_arena(), SimConfig(wind_gust=0.5, wind_gust_time=5.0),
                    SwarmState.initial(pos, np.zeros_like(pos), key=[1, 2]))
    gusts = []
    for k in range(400):
        sim.step(weights=np.zeros((2, 20)))
        gusts.append(sim.state.gust.copy())
        if k == 49:  # 10 s: all four robots are still far from the walls
            moved = sim.state.pos - pos
    np.testing.assert_allclose(moved[:, 0], moved[:, 1], atol=1e-9)  # both robots of an episode alike
    assert not np.allclose(moved[0], moved[1])  # other episode, other gust
    g = np.array(gusts)[:, 0, 0]
    lag1 = np.corrcoef(g[:-1], g[1:])[0, 1]
    assert lag1 == pytest.approx(math.exp(-0.2 / 5.0), abs=0.05)


def test_accel_noise_kicks_the_velocity_by_accel_noise_times_dt():
    n = 4000
    pos = np.stack([np.zeros(n) + 80.0, np.linspace(-25, 25, n)], -1)[:, None, :]  # one robot per episode
    cfg = SimConfig(accel_noise=0.5)
    sim = Simulator(open_arena(), cfg, SwarmState.initial(pos, np.zeros_like(pos), key=np.arange(n)))
    sim.step(weights=np.zeros((n, 20)))
    assert np.std(sim.state.vel) == pytest.approx(0.5 * cfg.dt, rel=0.05)


def test_relaxation_time_reaches_a_share_of_the_command_per_step():
    tau = 1.0
    cfg = SimConfig(relaxation_time=tau)
    w = np.zeros(20)
    w[4] = 1.0  # free_flight.target: the unit vector to the target
    sim = lone_robot(cfg)
    share = 1.0 - math.exp(-cfg.dt / tau)
    sensed = sim.sensing().features[0, 0, 4]
    command = cfg.dt * cfg.gain * sensed  # |dv| = dt * gain = 1 m/s, limited to a_max * dt = 0.8 m/s
    command *= min(1.0, cfg.a_max * cfg.dt / np.linalg.norm(command))
    start = sim.state.pos[0, 0].copy()
    sim.step(weights=w[None])
    np.testing.assert_allclose(sim.state.vel[0, 0], share * command, rtol=1e-12)
    np.testing.assert_allclose(sim.state.cmd[0, 0], command, rtol=1e-12)
    # the move is the exact integral of v(t) = command (1 - exp(-t / tau)) over the step, from rest:
    # command (dt - tau (1 - exp(-dt / tau))), here 0.0187 of command * 1 s, not share * dt = 0.0363
    moved = sim.state.pos[0, 0] - start
    np.testing.assert_allclose(moved, command * (cfg.dt - tau * share), rtol=1e-12)
    ideal = lone_robot(SimConfig())
    ideal.step(weights=w[None])
    np.testing.assert_allclose(ideal.state.vel[0, 0], command, rtol=1e-12)


def test_a_flow_channel_carries_only_the_robots_inside_it():
    channel = FlowChannel(point=(80.0, 0.0), angle=math.pi / 2, half_width=2.0, speed=0.8)
    sc = open_arena().with_flows(channel)
    pos = np.array([[[80.5, 0.0]], [[83.0, 0.0]]])  # inside, outside
    sim = lone_robot(SimConfig(), scenario=sc, pos=pos)
    sim.step(weights=np.zeros((2, 20)))
    moved = sim.state.pos - pos
    np.testing.assert_allclose(moved[0, 0], [0.0, 0.8 * sim.config.dt], atol=1e-15)
    np.testing.assert_array_equal(moved[1, 0], 0.0)
    np.testing.assert_allclose(channel.velocity_at(pos[:, 0]), moved[:, 0] / sim.config.dt, atol=1e-12)
    with pytest.raises(ValueError, match="half_width"):
        FlowChannel((0, 0), 0.0, 0.0, 1.0)
    assert sc != open_arena() and sc.fingerprint() != open_arena().fingerprint()


def test_the_channel_scenario_pushes_the_swarm_off_its_route():
    tunnel = evaluate(brian(), scenario="tunnel", n_agents=20, seeds=[1000, 1001])
    channel = evaluate(brian(), scenario="channel", n_agents=20, seeds=[1000, 1001])
    assert channel.fitness[0] != tunnel.fitness[0]
    env = fe.ENV_IDS["channel"]
    assert env == "GFlock-Channel-v0"


# ----------------------------------------------------------------------------- failures
def test_a_failed_robot_stops_counts_dead_apart_and_is_an_obstacle():
    pos = np.array([[[80.0, 0.0], [82.0, 0.0]]])
    state = SwarmState.initial(pos, np.zeros_like(pos))
    state.alive[0, 0] = False
    state.failed[0, 0] = True
    state.fail_index[0, 0] = 0
    state.fail_count[0] = 1
    cfg = SimConfig(failure_rate=1e-9)
    seen = sense(pos, np.zeros_like(pos), state.active, open_arena(), cfg, state=state)
    # robot 1 at distance d = 2 < R3 = 4: (R3 - d) / d * (p1 - p0) = (2 / 2) * (2, 0)
    np.testing.assert_allclose(seen.features[0, 1, OBSTACLE_AVOIDANCE], [2.0, 0.0])
    # running into it kills (collision distance 0.4)
    sim = Simulator(open_arena(), cfg, state)
    sim.step(dv=np.array([[[0.0, 0.0], [-0.8, 0.0]]]))  # 1 -> speed 0.8 towards robot 0
    for _ in range(12):
        if sim.state.active.any():
            sim.step(dv=np.zeros((1, 2, 2)))
    assert not sim.state.alive[0, 1] and not sim.state.failed[0, 1]
    np.testing.assert_array_equal(sim.state.pos[0, 0], pos[0, 0])


def test_failures_happen_at_the_configured_rate_and_are_reported_apart():
    rate = 0.05
    ev = evaluate(np.zeros(20), scenario="open", n_agents=50, seeds=range(8), failure_rate=rate, time_limit=10.0)
    failed = ev.final_state.failed
    assert failed.mean() == pytest.approx(1 - math.exp(-rate * 10.0), abs=0.04)
    np.testing.assert_allclose(ev.per_seed["death_rate"], ev.per_seed["failure_rate"] + ev.per_seed["collision_rate"])
    assert (ev.final_state.death_time[failed] <= 10.0).all() and not ev.final_state.alive[failed].any()
    np.testing.assert_array_equal(ev.final_state.vel[failed], 0.0)


# ----------------------------------------------------------------------------- every face
def test_options_are_keywords_of_every_face():
    import gymnasium as gym

    gym.register_envs(fe)
    env = gym.make("GFlock-Tunnel-v0", n_agents=6, time_limit=20.0, **ROBOTSIM_LIKE)
    assert env.unwrapped.core.config.latency == ROBOTSIM_LIKE["latency"]
    check_env(env.unwrapped, skip_render_check=True)
    vec = gym.make_vec("GFlock-Tunnel-v0", num_envs=2, vectorization_mode="vector_entry_point", n_agents=6,
                       time_limit=20.0, failure_rate=0.01)
    obs, _ = vec.reset(seed=0)
    vec.step(np.tile(BREAM, (2, 1)).astype(np.float32))
    vec.close()
    par = fe.parallel_env(n_agents=5, time_limit=10.0, **ROBOTSIM_LIKE)
    parallel_api_test(par, num_cycles=30)
    parallel_seed_test(lambda: fe.parallel_env(n_agents=5, time_limit=10.0, **ROBOTSIM_LIKE))
    from optimizers.commands.common import add_config_arguments, sim_config

    import argparse

    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--position-noise", "0.2", "--packet_loss", "0.1", "--wind-angle", "1"])
    assert sim_config(args) == {"position_noise": 0.2, "packet_loss": 0.1, "wind_angle": 1.0}

