"""Action layer, deaths/arrivals, determinism, batching, bad input, no NaN."""

import hashlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import alive_robots_are_in_free_space, make_test_scenario, rect
import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.dynamics import Simulator, decide, validate_dv
from flock_envs.evaluate import spawn_batch
from flock_envs.params import MAX_AGENTS, SimConfig, validate_weights
from flock_envs.scenarios import make_scenario
from flock_envs.sensing import sense
from flock_envs.state import SwarmState


def _sim(pos, vel, scenario, config):
    st_ = SwarmState.initial(np.asarray(pos, float)[None], np.asarray(vel, float)[None])
    return Simulator(scenario, config, st_)


def test_acceleration_and_speed_limits():
    cfg = SimConfig(dt=0.5, a_max=2.0, v_max=1.5, collision_distance=0.0)
    sim = _sim([[0, 0]], [[1.0, 0.0]], make_test_scenario([]), cfg)
    sim.step(dv=np.array([[[100.0, 0.0]]]))
    # |dv| clipped to a_max * dt = 1 -> v = 2, then the speed limit -> 1.5; p = 1.5 * 0.5
    np.testing.assert_allclose(sim.state.vel[0, 0], [1.5, 0.0])
    np.testing.assert_allclose(sim.state.pos[0, 0], [0.75, 0.0])
    sim.step(dv=np.array([[[0.0, -0.3]]]))  # within the limit: applied as is
    np.testing.assert_allclose(sim.state.vel[0, 0], [1.5, -0.3] / np.hypot(1.5, 0.3) * 1.5)


def test_collision_obstacle_death_and_arrival():
    cfg = SimConfig(dt=1.0, collision_distance=0.5, robot_radius=0.2, v_max=10, a_max=10)
    sc = make_test_scenario([rect(10, -1, 12, 1)], target=(0.0, 20.0), target_radius=1.0)
    pos = [[0, 0], [0.8, 0], [9.5, 0], [0, 18.5], [-5, -5]]
    vel = [[0.2, 0], [-0.2, 0], [0.4, 0], [0, 1.0], [0, 0]]
    sim = _sim(pos, vel, sc, cfg)
    sim.step(dv=np.zeros((1, 5, 2)))
    s = sim.state
    # robots 0 and 1 end 0.4 apart (< 0.5): both die; robot 2 ends 0.1 from the block: dies;
    # robot 3 ends 0.5 from the target centre (< 1): arrives; robot 4 stays put.
    assert s.alive[0].tolist() == [False, False, False, True, True]
    assert s.arrived[0].tolist() == [False, False, False, True, False]
    np.testing.assert_allclose(s.death_time[0, :3], 1.0)
    assert s.arrival_time[0, 3] == 1.0 and np.isinf(s.arrival_time[0, 4])
    np.testing.assert_allclose(s.vel[0, :4], 0.0)  # dead and arrived robots stop
    assert sim.series.n_active[0, 1] == 1 and sim.series.n_alive[0, 1] == 2
    sim.step(dv=np.ones((1, 5, 2)))  # inactive robots no longer move
    np.testing.assert_allclose(sim.state.pos[0, :4], s.pos[0, :4])


def test_fast_robot_cannot_tunnel_into_an_obstacle():
    cfg = SimConfig(dt=1.0, v_max=10, a_max=10, robot_radius=0.0, collision_distance=0.0)
    sc = make_test_scenario([rect(10, -5, 20, 5)])
    sim = _sim([[5, 0]], [[10.0, 0]], sc, cfg)
    sim.step(dv=np.zeros((1, 1, 2)))  # lands at x=15, inside the block
    assert not sim.state.alive[0, 0]


def test_decide_uses_the_weights_of_each_robots_context():
    cfg = SimConfig(dt=0.5, gain=2.0, blocked_lookahead=0.0)  # the R3 context model
    sc = make_scenario("tunnel", 2, cfg)
    pos = np.array([[[0.0, 0.0], [45.0, 0.0]]])  # free flight; inside the tunnel (confined)
    s = sense(pos, np.zeros_like(pos), np.ones((1, 2), bool), sc, cfg)
    assert s.context[0].tolist() == [0, 2]
    w = np.zeros((1, 20))
    w[0, 4] = 1.0  # free_flight.target
    w[0, 2 * 5 + 3] = 0.5  # confined.obstacle_avoidance
    dv = decide(w, s, cfg)
    np.testing.assert_allclose(dv[0, 0], 0.5 * 2.0 * s.target[0, 0])
    np.testing.assert_allclose(dv[0, 1], 0.5 * 2.0 * 0.5 * s.obstacle_avoidance[0, 1])


def test_compiled_decision_equals_numpy_combine():
    from flock_envs.dynamics import combine, rule_weights
    cfg = SimConfig()
    sc = make_scenario("tunnel", 30, cfg)
    rng = np.random.default_rng(0)
    pos = rng.uniform([20, -10], [100, 10], size=(4, 30, 2))
    s = sense(pos, rng.normal(size=pos.shape), np.ones((4, 30), bool), sc, cfg)
    w = rng.uniform(0, 1, (4, 20))
    np.testing.assert_array_equal(decide(w, s, cfg), combine(rule_weights(w, s.context), s.features, cfg))


def test_same_seed_same_result_and_batch_equals_single_runs():
    rng = np.random.default_rng(3)
    W = np.vstack([BREAM, rng.uniform(0, 1, (2, 20))])
    kw = dict(n_agents=12, seeds=[4, 9], time_limit=40)
    batch = evaluate(W, **kw)
    again = evaluate(W, **kw)
    for name in batch.per_seed:
        np.testing.assert_array_equal(batch.per_seed[name], again.per_seed[name])
    for p in range(3):
        single = evaluate(W[p], **kw)
        for name in batch.per_seed:
            np.testing.assert_array_equal(batch.per_seed[name][p], single.per_seed[name][0])
    other = evaluate(W[0], n_agents=12, seeds=[5], time_limit=40)
    assert other.fitness[0] != batch.per_seed["fitness"][0, 0]


def test_shortcuts_of_the_step_change_nothing():
    """Clearance-skipped contact tests and the kept x-order give the brute-force episode."""
    cfg = SimConfig(time_limit=60)
    sc = make_scenario("tunnel", 30, cfg)
    rng = np.random.default_rng(5)
    W = np.vstack([BREAM, rng.uniform(0, 1, (5, 20))])  # random rules crash into walls and each other
    state = spawn_batch(sc, 30, cfg, [0] * len(W))
    fast = Simulator(sc, cfg, state.copy())
    fast.run(W)
    slow = Simulator(sc, cfg, state.copy())
    while not slow.done:
        s = slow.state
        slow._order.count[:] = -1  # sort from scratch in every kernel
        dv = decide(W, sense(s.pos, s.vel, s.active, sc, cfg), cfg)
        slow.step(dv=dv)  # no sensing of its own: no clearance, every contact tested
    assert (~fast.state.alive).sum() > 0
    for name in ("pos", "vel", "alive", "arrived", "death_time", "arrival_time"):
        np.testing.assert_array_equal(getattr(fast.state, name), getattr(slow.state, name))
    np.testing.assert_array_equal(fast.series.gamma, slow.series.gamma)


def test_seeds_give_min_spacing_and_layout():
    cfg = SimConfig()
    for n in (1, 20, 100, 1000):
        sc = make_scenario("tunnel", n, cfg)
        pos, vel = sc.spawn(n, cfg, np.random.default_rng(0))
        assert pos.shape == (n, 2)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        assert d.min() >= cfg.spawn_spacing - 1e-12
        assert (pos >= sc.start_low).all() and (pos <= sc.start_high).all()


@pytest.mark.parametrize("bad, match", [
    (np.full(20, np.nan), "nan"),
    (np.ones(19), r"shape \(20,\)"),
    (np.full(20, 1.5), "free_flight.repulsion = 1.5"),
    (np.r_[np.zeros(19), -0.1], "near_target.target = -0.1"),
    ("abc", "numeric"),
])
def test_bad_weights_are_named(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        validate_weights(bad)
    with pytest.raises((ValueError, TypeError), match=match):
        evaluate(bad, n_agents=2, time_limit=1)


def test_bad_config_and_scenario_are_named():
    with pytest.raises(ValueError, match="unknown config key.*'speed'"):
        evaluate(BREAM, n_agents=2, speed=3)
    with pytest.raises(ValueError, match="unknown scenario 'maze'"):
        evaluate(BREAM, scenario="maze")
    with pytest.raises(ValueError, match=rf"n_agents must be in 1\.\.{MAX_AGENTS} .*got 0"):
        evaluate(BREAM, n_agents=0)
    with pytest.raises(ValueError, match="dt = -1"):
        SimConfig(dt=-1)
    with pytest.raises(ValueError, match="time_limit = nan"):
        evaluate(BREAM, time_limit=float("nan"))
    with pytest.raises(ValueError, match=r"index \(0, 1, 0\) is inf"):
        validate_dv(np.array([[[0, 0], [np.inf, 0]]]), (1, 2, 2))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(weights=st.lists(st.floats(0, 1), min_size=20, max_size=20),
       seed=st.integers(0, 2**31 - 1), coincide=st.booleans(), on_edge=st.booleans())
def test_random_weights_and_layouts_never_give_nan(weights, seed, coincide, on_edge):
    rng = np.random.default_rng(seed)
    cfg = SimConfig()
    sc = make_scenario("tunnel", 8, cfg)
    pos = rng.uniform([25, -10], [65, 10], size=(1, 8, 2))
    vel = rng.normal(size=(1, 8, 2)) * rng.integers(0, 2, size=(1, 8, 1))  # some zero velocities
    if coincide:
        pos[0, 1] = pos[0, 0]
    if on_edge:
        pos[0, 2] = [35.0, 5.0]  # exactly on the tunnel block's left edge
    sim = Simulator(sc, cfg, SwarmState.initial(pos, vel))
    w = np.asarray(weights)[None]
    for _ in range(15):
        sim.step(weights=w)
        assert np.isfinite(sim.state.pos).all() and np.isfinite(sim.state.vel).all()
        assert np.isfinite(sim.sensing().features).all()
    se = sim.series.view()
    assert np.isfinite(se.gamma).all() and np.isfinite(se.anisotropy).all()


#: Episodes whose results must not depend on the CPU the kernels were compiled for: ideal,
#: moving obstacles under a platform (noise, delay, inertia), wind and failures.
_MACHINE_CASES = ("dict(n_agents=12, seeds=[3], time_limit=60.0)",
                  "dict(scenario='moving', n_agents=10, seeds=[4], time_limit=30.0, platform='ground_robot')",
                  "dict(n_agents=10, seeds=[5], time_limit=30.0, platform='robotsim_like')",
                  "dict(rules='brian-robust', n_agents=10, seeds=[6], time_limit=30.0, platform='outdoor_drone')")


def _machine_case(kw):
    """A case of ``_MACHINE_CASES``: its rule set (BREAM unless it names one) and evaluate's keywords."""
    kw = dict(kw)
    return (flock_envs.ruleset(kw.pop("rules")) if "rules" in kw else BREAM), kw


def test_results_do_not_depend_on_the_cpu_or_the_cache(tmp_path):
    # The kernels compiled afresh (an empty numba cache) for another CPU give this process's
    # (cached, native) results bit for bit: version 1's fastmath sensing kernel did not (its
    # vectorised sums followed the CPU's vector width), and a cached fastmath callee once
    # differed from a fresh one. On x86-64 the fresh compile targets generic x86-64 (SSE2,
    # no FMA), the oldest CPU a user may have.
    import os
    import platform
    import subprocess
    import sys
    # The fresh process compiles nothing of the simulator itself: its first Simulator has a
    # child process fill the cache, then loads it (flock_envs.warmup.ensure_cached).
    code = ("import flock_envs, hashlib\n"
            "from numba.core import event\n"
            "compiled = set()\n"
            "class Seen(event.Listener):\n"
            "    def on_start(self, ev): compiled.add(ev.data['dispatcher'].py_func.__name__)\n"
            "    def on_end(self, ev): pass\n"
            "event.register('numba:compile', Seen())\n"
            f"for kw in ({', '.join(_MACHINE_CASES)},):\n"
            "    rules = flock_envs.ruleset(kw.pop('rules')) if 'rules' in kw else flock_envs.BREAM\n"
            "    r = flock_envs.evaluate(rules, **kw)\n"
            "    s = r.final_state\n"
            "    print(float(r.fitness[0]).hex(), hashlib.sha256(s.pos.tobytes() + s.vel.tobytes()).hexdigest())\n"
            "print('compiled here:', ' '.join(sorted(compiled)))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    env.pop("FLOCK_ENVS_COMPILE", None)  # the default: a child compiles
    if platform.machine() in ("x86_64", "AMD64"):
        env["NUMBA_CPU_NAME"] = "x86-64"
    fresh = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    here = []
    for kw in map(eval, _MACHINE_CASES):
        rules, kw = _machine_case(kw)
        r = evaluate(rules, **kw)
        s = r.final_state
        here.append(f"{float(r.fitness[0]).hex()} {hashlib.sha256(s.pos.tobytes() + s.vel.tobytes()).hexdigest()}")
    assert fresh.stdout.split("\n")[:len(here)] == here, (
        "kernels compiled afresh for generic x86-64 differ from this process's: a fastmath "
        "licence back in a kernel, or a stale numba cache (flock_envs.numba_cache)")
    compiled_there = fresh.stdout.split("\n")[len(here)].split()[2:]
    assert not {"_run_kernel", "_sense_kernel", "_act_kernel", "_sense_step", "_brake_kernel"} & set(compiled_there), \
        compiled_there


def test_path_contact_matches_dense_sampling():
    from flock_envs.geometry import path_contact, path_contact_reference
    rng = np.random.default_rng(2)
    for r in (0.0, 0.2, 1.5):
        p, q = rng.uniform(-5, 5, (40, 2)), rng.uniform(-5, 5, (40, 2))
        a, b = rng.uniform(-5, 5, (1, 2)), rng.uniform(-5, 5, (1, 2))
        ref = path_contact_reference(p, q, a, b, r)
        got = np.array([path_contact(*p[m], *q[m], *a[0], *b[0], r) for m in range(len(p))])
        np.testing.assert_array_equal(ref <= 1.0, got <= 1.0)  # touches iff segment distance <= r
        assert (got <= 1.0).sum() > 5
        np.testing.assert_allclose(got, ref, atol=2e-4)
    # crossing a thin edge exactly (r = 0), starting inside the capsule, never reaching it
    assert path_contact(0.0, 0.0, 4.0, 0.0, 2.0, -1.0, 2.0, 1.0, 0.0) == pytest.approx(0.5)
    assert path_contact(0.0, 0.0, 4.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.1) == 0.0
    assert path_contact(0.0, 0.0, 4.0, 0.0, 5.0, -1.0, 5.0, 1.0, 0.5) == 2.0
    assert path_contact(0.0, 0.0, 4.0, 0.0, 3.0, 1.0, 9.0, 1.0, 1.0) == pytest.approx(0.75)  # the end cap


def test_a_fast_robot_dies_at_its_first_contact():
    cfg = SimConfig(dt=1.0, v_max=20, a_max=10, robot_radius=0.3, collision_distance=0.0)
    sc = make_test_scenario([rect(10, -5, 11, 5)])  # a wall 1 m thick, crossed in one 20 m step
    sim = _sim([[0, 0], [0, 8]], [[20.0, 0], [20.0, 0]], sc, cfg)
    sim.step(dv=np.zeros((1, 2, 2)))
    assert sim.state.alive[0].tolist() == [False, True]
    np.testing.assert_allclose(sim.state.pos[0, 0], [9.7, 0.0])  # stopped robot_radius before the wall
    np.testing.assert_allclose(sim.state.pos[0, 1], [20.0, 8.0])  # the other one passes above it
    # a graze: the path passes within robot_radius of a corner, both ends are clear
    sim = _sim([[9.0, 5.2]], [[3.0, 0.0]], sc, cfg.replace(v_max=3))
    sim.step(dv=np.zeros((1, 1, 2)))
    assert not sim.state.alive[0, 0]


def test_no_tunnelling_reproducer():
    ev = evaluate(BREAM, n_agents=200, seeds=3, dt=1.0, v_max=20, a_max=50, time_limit=60,
                  record_trajectory=True)
    from flock_envs.geometry import inside_polygon
    sc = ev.scenario
    xmin, ymin, xmax, ymax = sc.bounds
    for pos, alive, arrived in ev.trajectory:
        p = pos[alive & ~arrived]
        assert ((p[:, 0] > xmin) & (p[:, 0] < xmax) & (p[:, 1] > ymin) & (p[:, 1] < ymax)).all()
        for poly in sc.obstacles:
            assert not inside_polygon(p, poly).any()


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(weights=st.lists(st.floats(0, 1), min_size=20, max_size=20), seed=st.integers(0, 2**31 - 1),
       dt=st.floats(0.01, 1.0), v_max=st.floats(0.5, 100.0), a_max=st.floats(0.5, 1000.0),
       robot_radius=st.floats(0.0, 2.0), scenario=st.sampled_from(["tunnel", "open"]))
def test_no_live_robot_is_ever_outside_the_arena_or_inside_an_obstacle(
        weights, seed, dt, v_max, a_max, robot_radius, scenario):
    cfg = SimConfig(dt=dt, v_max=v_max, a_max=a_max, robot_radius=robot_radius)
    sc = make_scenario(scenario, 30, cfg)
    sim = Simulator(sc, cfg, spawn_batch(sc, 30, cfg, [seed % 1000]))
    rng = np.random.default_rng(seed)
    w = np.asarray(weights)[None]
    for k in range(25):
        if k % 2:
            sim.step(weights=w)
        else:  # arbitrary velocity changes, up to the limit
            sim.step(dv=rng.normal(size=(1, 30, 2)) * a_max * dt)
        alive_robots_are_in_free_space(sim)


def test_episode_groups_whose_last_episode_stops_at_a_chunk_end(monkeypatch):
    # every episode stops at the last step of a chunk: the next chunk has no episode to group
    # (numpy's array_split of nothing raised "number sections must be larger than 0")
    import flock_envs
    from flock_envs import dynamics

    cfg = SimConfig()
    sc = make_scenario("tunnel", 6, cfg)
    w = np.tile(flock_envs.brian(20), (2, 1))

    starts = []  # the first column of every chunk the compiled loop flies
    fly_rows = Simulator._fly_rows
    monkeypatch.setattr(Simulator, "_fly_rows", lambda self, k0, *a: starts.append(k0) or fly_rows(self, k0, *a))

    def flown(workers, chunk):
        monkeypatch.setattr(dynamics, "episode_workers", lambda batch, robots: workers)
        monkeypatch.setattr(dynamics, "REBALANCE_STEPS", chunk)
        starts.clear()
        sim = Simulator(sc, cfg, spawn_batch(sc, 6, cfg, [0, 0]))  # two copies of one episode
        sim.run(w)
        return sim

    one = flown(1, dynamics.REBALANCE_STEPS)
    end = one.state.steps
    assert 0 < end < one.max_steps and one.done
    first = starts[0]  # (the compiled loop starts after the steps taken in Python)
    for chunk in (end - first, end):
        two = flown(2, chunk)
        if chunk == end - first:  # the first chunk ends where both episodes stop
            assert starts == [first, first]
        assert two.state.steps == end and two.done
        np.testing.assert_array_equal(two.state.pos, one.state.pos)
        np.testing.assert_array_equal(two.series.n_arrived, one.series.n_arrived)


@pytest.mark.parametrize("model", ["gflock", "gflock-brake"])
def test_episode_groups_and_their_chunks_change_no_result(model, monkeypatch):
    # Simulator.run flies groups of episodes on a pool, REBALANCE_STEPS steps at a time. The
    # braking terms read the step the perception was last sensed at (packet-loss draws); with
    # perception held between refreshes (sense_period) a chunk starting between two refreshes
    # once restarted that counter at the run's first value, so 2 workers gave other results.
    import flock_envs
    from flock_envs import dynamics
    from flock_envs.models import get_rule_model

    m = get_rule_model(model)
    rng = np.random.default_rng(0)
    rows = np.tile(m.embed(flock_envs.brian(20)) if model != "gflock" else flock_envs.brian(20), (8, 1))
    if m.dim > 20:
        rows[:, 20:] = m.low[20:] + rng.random((8, m.dim - 20)) * (m.high[20:] - m.low[20:])
    kw = dict(model=m, n_agents=20, seeds=range(4), time_limit=30.0, sense_period=0.4, packet_loss=0.1,
              delay_compensation=1.0)  # 32 episodes x 20 robots: above SERIAL_BELOW
    out = []
    for workers in (1, 2):
        monkeypatch.setattr(dynamics, "episode_workers", lambda batch, robots, w=workers: w)
        r = evaluate(rows, **kw)
        out.append((r.fitness.tobytes(), r.final_state.pos.tobytes()))
    assert out[0] == out[1]
