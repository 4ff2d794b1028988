"""gflock-guard: the hard braking-curve guard, by hand, against its numpy twin and the one-robot controller."""

import math

import numpy as np
import pytest

import flock_envs
from flock_envs import evaluate
from flock_envs.dynamics import Simulator
from flock_envs.evaluate import spawn_batch
from flock_envs.models import (BRAKE, G_NB_ACCEL, G_NB_OFFSET, G_NB_RANGE, G_SLOPE, G_WALL_ACCEL, G_WALL_OFFSET,
                               GUARD, guard_reference)
from flock_envs.params import N_WEIGHTS, SimConfig
from flock_envs.realism import episode_keys
from flock_envs.robot import RobotController, acceleration_limited
from flock_envs.rulesets import RuleSet, load_ruleset, save_rules
from flock_envs.scenarios import resolve_layouts
from flock_envs.state import SwarmState

from conftest import brake_twin_case, make_test_scenario, rect

#: Index of each guard parameter in a gflock-guard vector.
G = {"wall_offset": G_WALL_OFFSET, "wall_accel": G_WALL_ACCEL, "nb_offset": G_NB_OFFSET, "nb_accel": G_NB_ACCEL,
     "nb_range": G_NB_RANGE, "slope": G_SLOPE}


def guard_vector(weights=None, **guard):
    """A gflock-guard vector: eq. (1) weights (default 0), no braking terms, the guard's values by name."""
    v = GUARD.embed(np.zeros(N_WEIGHTS) if weights is None else weights)[0]
    for k, value in guard.items():
        v[N_WEIGHTS + G[k]] = value
    return v


def dv_at(scenario, pos, vel, vector, **config):
    cfg = SimConfig.from_kwargs(**config)
    state = SwarmState.initial(np.asarray(pos, float)[None], np.asarray(vel, float)[None],
                               episode_keys([np.random.default_rng(0)]))
    sim = Simulator(scenario, cfg, state)
    w, x = GUARD.split(vector)
    return GUARD.velocity_change(sim, sim.sensing(), w, x)[0]


def test_wall_guard_by_hand():
    # a wall y <= 0, the robot 2 m above it diving at 2 m/s; allowed D(2 - 0.5, a=1, p=2):
    # r p = 3 >= a / p = 0.5, so sqrt(2 * 1 * 1.5 - 1 / 4) = sqrt(2.75); the cut is 2 - sqrt(2.75), upwards
    sc = make_test_scenario([rect(-50.0, -10.0, 50.0, 0.0)])
    v = guard_vector(wall_offset=0.5, wall_accel=1.0, slope=2.0, nb_range=0.0)
    np.testing.assert_allclose(dv_at(sc, [[0.0, 2.0]], [[0.0, -2.0]], v), [[0.0, 2.0 - math.sqrt(2.75)]], atol=1e-15)
    # slower than allowed, or moving away: no cut; beyond R3 (4 m): no cut
    np.testing.assert_array_equal(dv_at(sc, [[0.0, 2.0]], [[0.0, -1.5]], v), 0.0)
    np.testing.assert_array_equal(dv_at(sc, [[0.0, 2.0]], [[1.0, 1.0]], v), 0.0)
    np.testing.assert_array_equal(dv_at(sc, [[0.0, 4.5]], [[0.0, -2.0]], v), 0.0)
    # inside the offset nothing may approach: the whole approach speed is cut, within a_max dt = 0.8
    np.testing.assert_allclose(dv_at(sc, [[0.0, 0.4]], [[0.0, -0.5]], v), [[0.0, 0.5]], atol=1e-15)
    np.testing.assert_allclose(dv_at(sc, [[0.0, 0.4]], [[0.0, -2.0]], v), [[0.0, 0.8]], atol=1e-15)


def test_wall_cut_keeps_its_share_of_the_acceleration_limit():
    # eq. (1) asks for 1 m/s sideways (target term at weight 5: dt * gain * 5 * f5 with |f5| = 1 ->
    # 0.2 * 5 * 1 = 1.0, limited to 0.8); the wall needs 0.5 upwards: that is kept, the rest shortened
    # to sqrt(0.8^2 - 0.5^2) sideways
    sc = make_test_scenario([rect(-50.0, -10.0, 50.0, 0.0)], target=(100.0, 0.4), target_radius=1.0)
    w = np.zeros(N_WEIGHTS)
    w[4::5] = 1.0  # the target term of every rule
    v = guard_vector(w, wall_offset=0.5, wall_accel=1.0, slope=2.0, nb_range=0.0)
    dv = dv_at(sc, [[0.0, 0.4]], [[0.0, -0.5]], v)
    np.testing.assert_allclose(dv, [[math.sqrt(0.8 ** 2 - 0.5 ** 2), 0.5]], atol=1e-12)


def test_neighbour_guard_of_two_robots_closing_head_on():
    # 1.5 m apart, closing at 2 m/s; allowed D(1.5 - 0.4, a=2, p=2) = sqrt(4.4 - 1) = sqrt(3.4):
    # each robot cuts its own closing speed to that (relative to the other's velocity)
    sc = make_test_scenario([])
    v = guard_vector(nb_offset=0.4, nb_accel=2.0, slope=2.0, nb_range=2.0)
    cut = 2.0 - math.sqrt(3.4)
    dv = dv_at(sc, [[0.0, 0.0], [1.5, 0.0]], [[1.0, 0.0], [-1.0, 0.0]], v)
    np.testing.assert_allclose(dv, [[-cut, 0.0], [cut, 0.0]], atol=1e-15)
    # beyond the guard's range, or a range of 0: nothing
    np.testing.assert_array_equal(dv_at(sc, [[0.0, 0.0], [2.5, 0.0]], [[1.0, 0.0], [-1.0, 0.0]], v), 0.0)
    v[N_WEIGHTS + G_NB_RANGE] = 0.0
    np.testing.assert_array_equal(dv_at(sc, [[0.0, 0.0], [1.5, 0.0]], [[1.0, 0.0], [-1.0, 0.0]], v), 0.0)


def test_neighbour_guard_lists_only_neighbours_strictly_within_its_range():
    # robot 0 as above (robot 2 1.5 m ahead, closing at 2 m/s: cut 2 - sqrt(3.4)); robot 1 sits exactly
    # on robot 0 (no direction to cut along: left out, not a NaN) and robot 3 closes in from behind
    # exactly at the 2 m range at 3 m/s, faster than D(1.6) = sqrt(5.4) (left out: the range is strict)
    sc = make_test_scenario([])
    v = guard_vector(nb_offset=0.4, nb_accel=2.0, slope=2.0, nb_range=2.0)
    cut = 2.0 - math.sqrt(3.4)
    dv = dv_at(sc, [[0.0, 0.0], [0.0, 0.0], [1.5, 0.0], [-2.0, 0.0]],
               [[1.0, 0.0], [-1.0, 0.5], [-1.0, 0.0], [4.0, 0.0]], v)
    assert np.isfinite(dv).all()
    np.testing.assert_allclose(dv[0], [-cut, 0.0], atol=1e-15)


def test_guard_delay_margin_by_hand():
    # the head-on pair with one step (0.2 s) of message delay: margin 0.25 * a_max 4 * 0.2 s = 0.2 m/s
    # more approach speed, so each cut is 2 + 0.2 - sqrt(3.4); without a delay the margin is 0
    sc = make_test_scenario([])
    v = guard_vector(nb_offset=0.4, nb_accel=2.0, slope=2.0, nb_range=2.0)
    pos, vel = [[0.0, 0.0], [1.5, 0.0]], [[1.0, 0.0], [-1.0, 0.0]]
    cut = 2.2 - math.sqrt(3.4)
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, comm_delay=0.2, guard_delay_margin=0.25),
                               [[-cut, 0.0], [cut, 0.0]], atol=1e-15)
    np.testing.assert_array_equal(dv_at(sc, pos, vel, v, guard_delay_margin=0.25), dv_at(sc, pos, vel, v))
    # a neighbour that keeps its distance is pushed off only where D(d - 0.4) < the margin: at
    # 0.45 m, D = 0.05 * 2 = 0.1, so the cut is 0.2 - 0.1 = 0.1 m/s; at 1.5 m none
    still = [[0.0, 0.0], [0.0, 0.0]]
    np.testing.assert_allclose(dv_at(sc, [[0.0, 0.0], [0.45, 0.0]], still, v, comm_delay=0.2, guard_delay_margin=0.25),
                               [[-0.1, 0.0], [0.1, 0.0]], atol=1e-15)
    np.testing.assert_array_equal(dv_at(sc, pos, still, v, comm_delay=0.2, guard_delay_margin=0.25), 0.0)
    # the age counted stops at guard_delay_horizon (default 0.2 s): two steps of delay count as one
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, comm_delay=0.4, guard_delay_margin=0.25),
                               [[-cut, 0.0], [cut, 0.0]], atol=1e-15)
    cut2 = 2.4 - math.sqrt(3.4)  # a horizon of 0.4 s counts both: 0.25 * 4 * 0.4 = 0.4 m/s
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, comm_delay=0.4, guard_delay_margin=0.25, guard_delay_horizon=0.4),
                               [[-cut2, 0.0], [cut2, 0.0]], atol=1e-15)
    with pytest.raises(ValueError, match="guard_delay_margin"):
        SimConfig.from_kwargs(guard_delay_margin=-0.1)


def test_guard_reference_by_hand():
    # the numpy twin alone: the same wall case as above, with a neighbour out of range
    cfg = SimConfig()
    x = guard_vector(wall_offset=0.5, wall_accel=1.0, slope=2.0, nb_range=2.0)[N_WEIGHTS:]
    got = guard_reference(np.zeros(2), np.array([0.0, -2.0]), np.array([[5.0, 0.0, 0.0, 0.0]]),
                          np.array([[0.0, 2.0, 0.0, 1.0]]), x, cfg)
    np.testing.assert_allclose(got, [0.0, 2.0 - math.sqrt(2.75)], atol=1e-15)


def test_crowd_brake_by_hand():
    # robot 0 at the origin flying +x at 1 m/s; robots 1 and 2 1 m above and below, closing in at
    # 1.8 m/s. Each cut: 1.8 - D(1 - 0.4, a=2, p=2) = 1.8 - sqrt(2 * 2 * 0.6 - 1) = 1.8 - sqrt(1.4), and
    # the two cancel: without crowd_brake robot 0 changes nothing. With crowd_brake 0.5 the cancelled
    # 2 cut caps its speed at 2 * max(0.3, 1 - 0.5 * 2 cut) = 2 - 2 cut (0.766): 2 - 2 cut - 1 along x.
    # Robots 1 and 2 see one cut each (2 m apart from each other: out of the guard's 2 m range).
    sc = make_test_scenario([])
    v = guard_vector(nb_offset=0.4, nb_accel=2.0, slope=2.0, nb_range=2.0)
    pos = [[0.0, 0.0], [0.0, 1.0], [0.0, -1.0]]
    vel = [[1.0, 0.0], [1.0, -1.8], [1.0, 1.8]]
    cut = 1.8 - math.sqrt(1.4)
    alone = [[0.0, cut], [0.0, -cut]]
    np.testing.assert_allclose(dv_at(sc, pos, vel, v), [[0.0, 0.0], *alone], atol=1e-15)
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, crowd_brake=0.5), [[1.0 - 2.0 * cut, 0.0], *alone], atol=1e-15)
    # a milder brake: cap 2 * (1 - 0.2 * 2 cut) = 1.51 > 1 m/s: nothing; a floor of 0.8: cap 1.6, nothing;
    # a floor of 0.4: cap 2 * max(0.4, 1 - 2 cut = 0.383) = 0.8: -0.2
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, crowd_brake=0.2)[0], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, crowd_brake=0.5, crowd_floor=0.8)[0], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(dv_at(sc, pos, vel, v, crowd_brake=0.5, crowd_floor=0.4)[0], [-0.2, 0.0], atol=1e-15)
    # the numpy twin alone, the same robot 0
    cfg = SimConfig.from_kwargs(crowd_brake=0.5)
    got = guard_reference(np.zeros(2), np.array([1.0, 0.0]), np.array([[0.0, -1.0, 1.0, -1.8], [0.0, 1.0, 1.0, 1.8]]),
                          np.zeros((0, 4)), v[N_WEIGHTS:], cfg)
    np.testing.assert_allclose(got, [1.0 - 2.0 * cut, 0.0], atol=1e-15)
    with pytest.raises(ValueError, match="crowd_brake"):
        SimConfig.from_kwargs(crowd_brake=-1.0)
    # the one-robot controller (and so MuJoCo) brakes the same: the setting comes with its rule set
    rules = RuleSet(v, GUARD, {"crowd_brake": 0.5})
    ctl = RobotController(rules, scenario=sc)
    neighbours = np.array([[0.0, 1.0, 1.0, -1.8], [0.0, -1.0, 1.0, 1.8]])
    np.testing.assert_allclose(ctl.command(np.zeros(2), np.array([1.0, 0.0]), neighbours, t=0.0),
                               [1.0 - 2.0 * cut, 0.0], atol=1e-15)
    plain = RobotController(RuleSet(v, GUARD), scenario=sc)
    np.testing.assert_allclose(plain.command(np.zeros(2), np.array([1.0, 0.0]), neighbours, t=0.0), 0.0, atol=1e-15)


@pytest.mark.parametrize("scenario", ["tunnel", "random"])
def test_kernel_matches_its_numpy_twin_with_the_crowd_brake(scenario):
    got, want, active, *_ = brake_twin_case(GUARD, scenario, seed=4, crowd_brake=1.0)
    np.testing.assert_allclose(got[active], want[active], rtol=0, atol=1e-12)
    plain, *_ = brake_twin_case(GUARD, scenario, seed=4)
    assert np.abs(got - plain)[active].max() > 0.05  # it capped someone in this crowd


@pytest.mark.parametrize("scenario", ["tunnel", "random"])
def test_kernel_matches_its_numpy_twin_with_the_delay_margin(scenario):
    # two steps of message delay, margin 0.5, both counted: 0.5 * 4 * 0.4 = 0.8 m/s more approach speed
    got, want, active, *_ = brake_twin_case(GUARD, scenario, seed=4, comm_delay=0.4, guard_delay_margin=0.5,
                                            guard_delay_horizon=0.4)
    np.testing.assert_allclose(got[active], want[active], rtol=0, atol=1e-12)
    plain, *_ = brake_twin_case(GUARD, scenario, seed=4, comm_delay=0.4)
    assert np.abs(got - plain)[active].max() > 0.05  # it cut someone more


@pytest.mark.parametrize("scenario", ["tunnel", "random"])
def test_kernel_matches_its_numpy_twin(scenario):
    got, want, active, sim, sens, w, x = brake_twin_case(GUARD, scenario, seed=4)
    np.testing.assert_allclose(got[active], want[active], rtol=0, atol=1e-12)
    # the guard really cut: it differs from gflock-brake's change of the same 34 values
    plain = BRAKE.velocity_change(sim, sens, w, x[:, :len(BRAKE.extra)])
    assert np.abs(got - plain)[active].max() > 0.05


@pytest.mark.parametrize("relaxation", [0.0, 0.3])
def test_controller_equals_the_simulator_for_every_robot_at_every_step(relaxation):
    # brian-guard one robot at a time against the kernel; with inertia the controller is told the command
    rules = flock_envs.brian_guard()
    cfg = SimConfig.from_kwargs(relaxation_time=relaxation, **rules.config)
    layouts = resolve_layouts("random", 20, cfg, [3])
    ctl = RobotController(rules, scenario=layouts[0], relaxation_time=relaxation)
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 20, cfg, [3]))
    w, x = GUARD.split(rules.vector[None])
    worst, calls = 0.0, 0
    while not sim.done:
        k = sim.state.steps
        kernel = GUARD.velocity_change(sim, sim.sensing(), w, x)[0]
        pos, vel, active, _, _ = sim.perceived()
        act = np.flatnonzero(active[0])
        for i in act:
            others = act[act != i]
            neighbours = np.concatenate([pos[0, others], vel[0, others]], axis=1)
            dv = ctl.command(pos[0, i], vel[0, i], neighbours, t=k * cfg.dt,
                             commanded=sim.state.cmd[0, i] if relaxation else None)
            worst = max(worst, float(np.abs(dv - acceleration_limited(kernel[i], cfg.a_max * cfg.dt)).max()))
            calls += 1
        sim.step(dv=kernel[None])
    assert calls > 20 * 50
    assert worst <= 1e-9, f"max |dv difference| {worst:.3g} m/s"


def test_brian_guard_ships_with_its_model_settings_and_recipe(tmp_path):
    rules = flock_envs.ruleset("brian-guard")
    assert rules.model is GUARD and rules.name == "BRIAN-guard"
    robust = flock_envs.brian_robust()
    np.testing.assert_array_equal(rules.vector[:BRAKE.dim], robust.vector)  # brian-robust's 34 values
    assert rules.config == robust.config
    assert rules.meta["command"].startswith("python scripts/guard_rules.py")
    path = save_rules(tmp_path / "g.json", rules.vector, name="g", model="gflock-guard", config=rules.config)
    again = load_ruleset(path)
    assert again.model is GUARD
    np.testing.assert_array_equal(again.vector, rules.vector)


def test_brian_guard2_ships_with_its_recipe_and_choice():
    # brian-guard's 40 values re-tuned (tune_robust.py from brian_guard.json), the seed chosen by targets met
    rules = flock_envs.ruleset("brian-guard2")
    assert rules.model is GUARD and rules.name == "BRIAN-guard2" and flock_envs.brian_guard2().name == "brian-guard2"
    guard = flock_envs.brian_guard()
    assert rules.config == guard.config and not np.array_equal(rules.vector, guard.vector)
    meta = rules.meta
    assert meta["command"].startswith("python scripts/tune_robust.py --model gflock-guard")
    assert "--start flock_envs/rules/brian_guard.json" in meta["command"] and "--select targets" in meta["command"]
    np.testing.assert_array_equal(meta["run"]["start"], guard.vector)  # started from the shipped brian-guard
    assert meta["select"] == "targets" and meta["chosen_seed"] == 1
    met = {s: t["met"] for s, t in meta["seed_targets"].items()}
    assert met["1"] > met["2"] and meta["seed_scores"]["1"] > meta["seed_scores"]["2"]  # the score would take 2
    assert not set(meta["train_seeds"]) & set(meta["validation_seeds"]) and min(meta["validation_seeds"]) == 2000


def test_guard_cuts_deaths_and_is_deterministic():
    # 100 robots on three random maps: the same 34 values lose more robots without the guard
    robust = flock_envs.brian_robust()
    guard = flock_envs.brian_guard()
    kw = dict(scenario="random", n_agents=100, seeds=[2000, 2001, 2002], **robust.config)
    plain = evaluate(robust.vector, model=robust.model, **kw)
    runs = [evaluate(guard.vector, model=guard.model, **kw) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].per_seed["fitness"], runs[1].per_seed["fitness"])
    assert runs[0].per_seed["death_rate"].sum() < plain.per_seed["death_rate"].sum()


def test_guard_parameters_are_validated_by_name():
    v = guard_vector()
    v[N_WEIGHTS + G_WALL_ACCEL] = 0.0
    with pytest.raises(ValueError, match=r"guard.wall_accel = 0.0 is outside \[0.05, 8\]"):
        evaluate(v, model="gflock-guard", n_agents=3, time_limit=2)
    with pytest.raises(ValueError, match=r"\(40,\) or \(P, 40\)"):
        evaluate(v[:-1], model="gflock-guard", n_agents=3, time_limit=2)


def test_guard_rules_script_end_to_end(tmp_path):
    # one candidate on two validation layouts: the file it writes is a gflock-guard rule set with its recipe
    import subprocess
    import sys

    out = tmp_path / "g"
    cmd = [sys.executable, "scripts/guard_rules.py", "--rules", "brian-robust", "--out", str(out), "--validation-seeds",
           "2", "--grid", "guard.wall_offset=0.3", "--grid", "guard.neighbour_accel=2.0"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=flock_envs.__file__.rsplit("/flock_envs/", 1)[0])
    assert done.returncode == 0, done.stderr[-2000:]
    rules = load_ruleset(out / "best_rules.json")
    assert rules.model is GUARD
    assert rules.vector[N_WEIGHTS + G_WALL_OFFSET] == 0.3 and rules.vector[N_WEIGHTS + G_NB_ACCEL] == 2.0
    assert rules.meta["chosen"]["met"] >= 0 and "--grid guard.wall_offset=0.3" in rules.meta["command"]
    assert rules.meta["validation_seeds"] == [2000, 2001] and "--validation-seeds 2" in rules.meta["command"]
    bad = subprocess.run(cmd[:-2] + ["--grid", "guard.wall_accel=99"], capture_output=True, text=True,
                         cwd=flock_envs.__file__.rsplit("/flock_envs/", 1)[0])
    assert bad.returncode != 0 and "guard.wall_accel=99" in bad.stderr and "[0.05, 8]" in bad.stderr
    far = subprocess.run(cmd[:6] + ["--validation-seeds", "1001"], capture_output=True, text=True,
                         cwd=flock_envs.__file__.rsplit("/flock_envs/", 1)[0])  # would reach the sealed test's layouts
    assert far.returncode != 0 and "--validation-seeds must be in [1, 1000], got 1001" in far.stderr


def test_stateful_controller_with_held_perception_and_inertia_equals_the_simulator():
    # perception held for 0.6 s (3 steps) while the command moves (inertia 0.3 s): the kernel's guard
    # reads each step's command, and so must the controller's step between its refreshes
    fields = dict(relaxation_time=0.3, sense_period=0.6, time_limit=10.0)
    cfg = SimConfig.from_kwargs(**fields)
    sc = make_test_scenario([rect(-50.0, -10.0, 50.0, 0.0)])
    v = guard_vector(wall_offset=0.5, wall_accel=1.0, slope=2.0)
    state = SwarmState.initial(np.array([[[0.0, 6.0]]]), np.array([[[0.0, -2.0]]]),
                               episode_keys([np.random.default_rng(0)]))
    sim = Simulator(sc, cfg, state)
    ctl = RobotController(v, scenario=sc, model="gflock-guard", **fields)
    w, x = GUARD.split(v[None])
    cuts = 0
    for k in range(40):
        if sim.done:
            break
        kernel = GUARD.velocity_change(sim, sim.sensing(), w, x)[0, 0]
        dv = ctl.step(sim.state.pos[0, 0], sim.state.vel[0, 0], t=k * cfg.dt)
        np.testing.assert_allclose(dv, acceleration_limited(kernel, cfg.a_max * cfg.dt), rtol=0, atol=1e-9,
                                   err_msg=f"step {k}")
        cuts += bool(np.abs(kernel).max() > 0)
        sim.step(dv=kernel[None, None])
    assert cuts >= 3, cuts  # the guard cut at several steps (held positions: it may still reach the wall)


@pytest.mark.parametrize("late_own", [0.0, 1.0])
def test_controllers_with_late_messages_and_the_delay_margin_equal_the_simulator(late_own):
    # brian-guard4 with one step (0.2 s) of message delay, so its margin acts: every robot's controller
    # receives the stamped broadcasts of the step before (its own too: with late_own_velocity it reads
    # its own velocity from it, as the kernel reads the late buffer) and flies as the kernel, robot by robot
    rules = flock_envs.brian_guard4()
    assert rules.config["late_own_velocity"] == 1.0  # as it was tuned (flock_envs 0.1)
    fields = dict(comm_delay=0.2, time_limit=30.0, late_own_velocity=late_own)
    cfg = SimConfig.from_kwargs(**{**rules.config, **fields})
    assert cfg.guard_delay_age == 0.2 and cfg.guard_delay_margin > 0
    n = 12
    layouts = resolve_layouts("tunnel", n, cfg, [5])
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n, cfg, [5]))
    ctls = [RobotController(rules, scenario=layouts[0], robot_id=i, **fields) for i in range(n)]
    w, x = GUARD.split(rules.vector[None])
    history = []  # (pos, vel, active) of every step: the broadcasts
    lag = cfg.comm_delay_steps
    worst, compared = 0.0, 0
    while not sim.done:
        s, k = sim.state, sim.state.steps
        history.append((s.pos[0].copy(), s.vel[0].copy(), s.active[0].copy()))
        kernel = GUARD.velocity_change(sim, sim.sensing(), w, x)[0]
        pos_j, vel_j, act_j = history[max(0, k - lag)]
        for i in np.flatnonzero(s.active[0]):
            for m in np.flatnonzero(act_j):
                ctls[i].receive(int(m), np.r_[pos_j[m], vel_j[m]], stamp=max(0, k - lag) * cfg.dt)
            dv = ctls[i].step(s.pos[0, i], s.vel[0, i], t=k * cfg.dt)
            if k >= lag:  # (before, the simulator reckons step 0's messages as one step old)
                worst = max(worst, float(np.abs(dv - acceleration_limited(kernel[i], cfg.a_max * cfg.dt)).max()))
                compared += 1
        sim.step(dv=kernel[None])
    assert compared > n * 100 and worst <= 1e-9, worst


def test_a_failed_robot_is_a_wall_to_the_controller():
    # a wreck 1.5 m below: a wall row (robot minus wreck, normal (1, 0)), which the guard cuts against
    ctl = RobotController(guard_vector(wall_offset=0.5, wall_accel=1.0, slope=2.0), scenario=make_test_scenario([]),
                          model="gflock-guard")
    ctl.set_wrecks([[0.0, -1.5]])
    p = ctl.sense([0.0, 0.0], [0.0, -2.0])
    np.testing.assert_allclose(p.walls, [[0.0, 1.5, 1.0, 0.0]])
    # allowed D(1.5 - 0.5, 1, 2): r p = 2 >= a / p = 0.5, so sqrt(2 - 0.25); the cut is upwards
    np.testing.assert_allclose(ctl.command([0.0, 0.0], [0.0, -2.0]), [0.0, 2.0 - math.sqrt(1.75)], atol=1e-12)


def test_guard_rules_grid_of_the_crowd_brake_keeps_a_guard_base(tmp_path):
    # a gflock-guard base keeps its own 40 values; the crowd brake is a setting, recorded in the file
    import subprocess
    import sys

    root = flock_envs.__file__.rsplit("/flock_envs/", 1)[0]
    out = tmp_path / "c"
    cmd = [sys.executable, "scripts/guard_rules.py", "--rules", "brian-guard2", "--out", str(out), "--validation-seeds",
           "1", "--grid", "crowd_brake=0.7"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    rules = load_ruleset(out / "best_rules.json")
    base = flock_envs.brian_guard2()
    np.testing.assert_array_equal(rules.vector, base.vector)
    assert rules.config["crowd_brake"] == 0.7 and rules.config["crowd_floor"] == 0.3
    assert rules.meta["chosen"]["values"] == {"crowd_brake": 0.7}
    # the file flies with its crowd brake: the same as the base with the setting given, not as the base
    # (a layout where two streams merge: the brake acts)
    kw = dict(scenario="random", n_agents=100, seeds=[2166], platform="indoor_quadrotor")
    mine = evaluate(rules, **kw)
    np.testing.assert_array_equal(mine.final_state.pos, evaluate(base, crowd_brake=0.7, **kw).final_state.pos)
    assert not np.array_equal(mine.final_state.pos, evaluate(base, **kw).final_state.pos)
    bad = subprocess.run(cmd[:-1] + ["crowd_brake=11"], capture_output=True, text=True, cwd=root)
    assert bad.returncode != 0 and "crowd_brake=11" in bad.stderr and "[0, 10]" in bad.stderr


def test_the_crowd_brake_and_the_delay_margin_leave_the_other_models_alone():
    # gflock-guard settings: gflock-brake and the paper's model fly bit for bit as without them (the
    # outdoor drones' 0.2 s message delay, so a margin would act)
    kw = dict(scenario="random", n_agents=30, seeds=[2166], platform="outdoor_drone", time_limit=60)
    for rules in (flock_envs.brian_robust(), flock_envs.ruleset("bream")):
        a = evaluate(rules, **kw)
        b = evaluate(rules, crowd_brake=5.0, crowd_floor=0.0, guard_delay_margin=1.0, guard_delay_horizon=1.0, **kw)
        np.testing.assert_array_equal(a.final_state.pos, b.final_state.pos)


def test_brian_guard3_is_brian_guard2_with_the_crowd_brake():
    rules = flock_envs.ruleset("brian-guard3")
    base = flock_envs.brian_guard2()
    assert rules.model is GUARD and rules.name == "BRIAN-guard3" and flock_envs.brian_guard3().name == "brian-guard3"
    np.testing.assert_array_equal(rules.vector, base.vector)
    assert rules.config == {**base.config, "crowd_brake": rules.meta["chosen"]["values"]["crowd_brake"],
                            "crowd_floor": 0.3}
    assert rules.config["crowd_brake"] > 0
    assert rules.meta["command"].startswith("python scripts/guard_rules.py --rules brian-guard2")
    # it slows robots squeezed between neighbours: on three validation maps it loses fewer than brian-guard2
    kw = dict(scenario="random", n_agents=100, seeds=[2053, 2147, 2166], platform="indoor_quadrotor")
    assert (evaluate(rules, **kw).per_seed["death_rate"].sum() < evaluate(base, **kw).per_seed["death_rate"].sum())


def test_brian_guard4_is_brian_guard3_with_the_delay_margin():
    rules = flock_envs.ruleset("brian-guard4")
    base = flock_envs.brian_guard3()
    assert rules.model is GUARD and rules.name == "BRIAN-guard4" and flock_envs.brian_guard4().name == "brian-guard4"
    np.testing.assert_array_equal(rules.vector, base.vector)
    chosen = rules.meta["chosen"]["values"]["guard_delay_margin"]
    assert chosen > 0
    assert rules.config == {**base.config, "guard_delay_margin": chosen, "guard_delay_horizon": 0.2}
    assert rules.meta["command"].startswith("python scripts/guard_rules.py --rules brian-guard3")
    # without a message delay the margin is 0: the same flight as brian-guard3, bit for bit
    kw = dict(scenario="random", n_agents=30, seeds=[2166], platform="indoor_quadrotor", time_limit=60)
    np.testing.assert_array_equal(evaluate(rules, **kw).final_state.pos, evaluate(base, **kw).final_state.pos)
    # with the outdoor drones' 0.2 s it keeps late neighbours further off: on validation layout 2004
    # of the paper's map brian-guard3 loses 4 of 100 drones, brian-guard4 none
    kw = dict(scenario="tunnel", n_agents=100, seeds=[2004], platform="outdoor_drone")
    assert evaluate(rules, **kw).per_seed["death_rate"].sum() == 0.0
    assert evaluate(base, **kw).per_seed["death_rate"].sum() == pytest.approx(0.04)


def test_late_own_velocity_is_a_switch_that_acts_only_under_a_message_delay():
    # flock_envs 0.1's braking kernel read each robot's own velocity from the late messages (1);
    # 0.2 reads it from the robot's own fix (0). The shipped braking rule sets were tuned with 1
    with pytest.raises(ValueError, match=r"late_own_velocity = 0.5 must be 0 or 1"):
        SimConfig(late_own_velocity=0.5)
    rules = flock_envs.brian_guard4()
    assert rules.config["late_own_velocity"] == 1.0
    kw = dict(scenario="random", n_agents=30, seeds=[2166], time_limit=60)

    def pos(**fields):
        return evaluate(rules, **kw, **fields).final_state.pos

    # no message delay: the own fix is the message's (noise and a sensing lag too), the same flight bit for bit
    lagged = dict(position_noise=0.1, velocity_noise=0.1, latency=0.2)
    np.testing.assert_array_equal(pos(late_own_velocity=0.0, **lagged), pos(late_own_velocity=1.0, **lagged))
    np.testing.assert_array_equal(pos(late_own_velocity=0.0), pos(late_own_velocity=1.0))
    # 0.2 s of message delay: its own velocity is a step older with 1, another flight
    late = dict(comm_delay=0.2)
    assert np.abs(pos(late_own_velocity=0.0, **late) - pos(late_own_velocity=1.0, **late)).max() > 0.1
    np.testing.assert_array_equal(pos(**late), pos(late_own_velocity=1.0, **late))  # the file's setting
    # the paper's model reads no own velocity: the switch leaves it alone
    bream = flock_envs.ruleset("bream")
    a, b = (evaluate(bream, **kw, comm_delay=0.2, late_own_velocity=x).final_state.pos for x in (0.0, 1.0))
    np.testing.assert_array_equal(a, b)


def test_a_braking_rules_file_that_names_no_late_own_velocity_flies_as_flock_envs_0_1(tmp_path):
    from flock_envs.rulesets import parse_ruleset

    doc = json_of(flock_envs.brian_robust())
    del doc["config"]["late_own_velocity"]  # a file written before 0.2
    assert parse_ruleset(doc).config["late_own_velocity"] == 1.0
    doc["config"]["late_own_velocity"] = 0.0  # named: as named
    assert parse_ruleset(doc).config["late_own_velocity"] == 0.0
    paper = json_of(flock_envs.ruleset("bream"))  # the paper's model reads no own velocity: its default
    del paper["config"]["late_own_velocity"]
    assert "late_own_velocity" not in parse_ruleset(paper).config


def json_of(rules):
    import json

    from flock_envs.rulesets import rules_document
    return json.loads(json.dumps(rules_document(rules.vector, name=rules.name, model=rules.model.name,
                                                config=rules.config)))


def test_brian_guard5_is_brian_guard4_reading_its_own_velocity_fresh():
    rules = flock_envs.ruleset("brian-guard5")
    base = flock_envs.brian_guard4()
    assert rules.model is GUARD and rules.name == "BRIAN-guard5" and flock_envs.brian_guard5().name == "brian-guard5"
    np.testing.assert_array_equal(rules.vector, base.vector)
    assert rules.meta["chosen"]["values"] == {"late_own_velocity": 0.0}
    assert rules.config == {**base.config, "late_own_velocity": 0.0}
    assert rules.meta["command"].startswith("python scripts/guard_rules.py --rules brian-guard4")
    # without a message delay: brian-guard4's flight bit for bit
    kw = dict(scenario="random", n_agents=30, seeds=[2166], platform="indoor_quadrotor", time_limit=60)
    np.testing.assert_array_equal(evaluate(rules, **kw).final_state.pos, evaluate(base, **kw).final_state.pos)
    # 1 s of message delay, 20 robots on validation layout 2000 of the paper's map: brian-guard4, braking
    # against the velocity it had a second ago, loses 6 of them; brian-guard5 none
    kw = dict(scenario="tunnel", n_agents=20, seeds=[2000], comm_delay=1.0)
    assert evaluate(base, **kw).per_seed["death_rate"].sum() == pytest.approx(0.3)
    assert evaluate(rules, **kw).per_seed["death_rate"].sum() == 0.0
