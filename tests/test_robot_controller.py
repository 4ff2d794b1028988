"""RobotController: the rule model of one robot, against the batched simulator and by hand."""

from __future__ import annotations

import numpy as np
import pytest

import flock_envs
import flock_envs.platforms
from flock_envs import RobotController, SimConfig
from flock_envs.dynamics import Simulator, decide
from flock_envs.evaluate import spawn_batch
from flock_envs.robot import PaperRobotModel, acceleration_limited
from flock_envs.scenarios import resolve_layouts

from conftest import make_test_scenario, rect

#: numpy's sums and the kernel's (neighbour order) round differently: the two agree to rounding.
TOLERANCE = 1e-9


def _fly_and_compare(scenario: str, weights: np.ndarray, seed: int, n_agents: int = 20, **fields):
    """Fly one whole episode with the Simulator; at every step feed every active robot's controller
    the true states of the other active robots. Returns (worst |dv| difference, steps, robot-steps)."""
    cfg = SimConfig.from_kwargs(**fields)
    layouts = resolve_layouts(scenario, n_agents, cfg, [seed])
    ctl = RobotController(weights, scenario=layouts[0], **fields)
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n_agents, cfg, [seed]))
    W = np.asarray(weights, dtype=np.float64)[None]
    worst, calls = 0.0, 0
    dv_max = cfg.a_max * cfg.dt
    while not sim.done:
        s, k = sim.state, sim.state.steps
        sensing = sim.sensing()
        rule = decide(W, sensing, cfg)[0]  # the compiled decision layer (the act kernel's sum)
        act = np.flatnonzero(s.active[0])
        pos, vel = s.pos[0], s.vel[0]
        if cfg.failure_rate > 0:  # the failed robots, in the order the kernel senses them
            ctl.set_wrecks(pos[s.fail_index[0, :s.fail_count[0]]])
        for i in act:
            others = act[act != i]
            neighbours = np.concatenate([pos[others], vel[others]], axis=1)
            percept = ctl.sense(pos[i], vel[i], neighbours, t=k * cfg.dt)
            # the same context: a flip would be a modelling difference, not rounding
            assert percept.context == sensing.context[0, i], (scenario, k, i)
            dv = ctl.command(pos[i], vel[i], neighbours, t=k * cfg.dt)
            worst = max(worst, float(np.abs(dv - acceleration_limited(rule[i], dv_max)).max()))
            calls += 1
        sim.step(W)
    return worst, sim.state.steps, calls


@pytest.mark.parametrize("scenario,seed", [("tunnel", 0), ("random", 3), ("moving", 1)])
@pytest.mark.parametrize("rules", ["bream", "brian"])
def test_controller_equals_the_simulator_for_every_robot_at_every_step(scenario, seed, rules):
    weights = flock_envs.BREAM if rules == "bream" else flock_envs.brian(20)
    worst, steps, calls = _fly_and_compare(scenario, weights, seed)
    assert calls > 20 * 100  # a whole episode was compared, not a few steps
    assert worst <= TOLERANCE, f"{scenario} {rules}: max |dv difference| {worst:.3g} m/s over {steps} steps"


def test_controller_equals_the_simulator_with_the_r3_context_model():
    worst, _, calls = _fly_and_compare("tunnel", flock_envs.brian(20), 2, n_agents=12, blocked_lookahead=0.0,
                                       time_limit=60.0)
    assert calls > 12 * 100 and worst <= TOLERANCE


def test_controller_senses_failed_robots_as_the_simulator_does():
    """failure_rate: the failed robots are point obstacles (obstacle term, confined, line of sight);
    told where they are (set_wrecks), the controller equals the simulator again."""
    worst, _, calls = _fly_and_compare("tunnel", flock_envs.brian(20), 0, failure_rate=0.05)
    assert calls > 1000 and worst < TOLERANCE
    assert flock_envs.evaluate(flock_envs.brian(20), seeds=[0], failure_rate=0.05).metrics["failure_rate"][0] > 0
    # by hand: a wreck 1 m ahead (+x) in the tunnel's start region pushes back by (R3 - 1) / 1
    ctl = RobotController("brian", scenario="tunnel")
    free = ctl.sense([20.0, 0.0], [1.0, 0.0])
    ctl.set_wrecks([[21.0, 0.0]])
    hit = ctl.sense([20.0, 0.0], [1.0, 0.0])
    r3 = ctl.config.r_obstacle
    np.testing.assert_allclose(hit.features[3] - free.features[3], [-(r3 - 1.0), 0.0], atol=1e-12)
    ctl.set_wrecks(None)
    np.testing.assert_array_equal(ctl.sense([20.0, 0.0], [1.0, 0.0]).features, free.features)
    with pytest.raises(ValueError, match="wrecks must be a finite"):
        ctl.set_wrecks([[1.0, np.nan]])


def test_stateful_controller_with_delay_compensation_and_held_perception_equals_the_simulator():
    """comm_delay 0.4 s (2 steps) with dead reckoning, perception held for 0.6 s (3 steps): every
    robot's controller receives the stamped broadcasts of two steps ago and holds between refreshes."""
    fields = dict(comm_delay=0.4, delay_compensation=0.7, sense_period=0.6, time_limit=40.0, initial_speed=1.0)
    cfg = SimConfig.from_kwargs(**fields)
    n = 12
    layouts = resolve_layouts("tunnel", n, cfg, [5])
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n, cfg, [5]))
    ctls = [RobotController("bream", scenario=layouts[0], robot_id=i, **fields) for i in range(n)]
    W = flock_envs.BREAM[None]
    history = []  # (pos, vel, active) of every step: the broadcasts
    lag, period = cfg.comm_delay_steps, cfg.sense_period_steps
    # before the first refresh with lag steps of history, the simulator reckons step 0's messages
    # as if they were lag steps old (they are younger): compare from there on
    first = -(-lag // period) * period
    worst, compared, worst_k = 0.0, 0, None
    while not sim.done:
        s, k = sim.state, sim.state.steps
        history.append((s.pos[0].copy(), s.vel[0].copy(), s.active[0].copy()))
        rule = decide(W, sim.sensing(), cfg)[0]
        j = max(0, k - lag)
        pos_j, vel_j, act_j = history[j]
        for i in np.flatnonzero(s.active[0]):
            for m in np.flatnonzero(act_j):
                ctls[i].receive(int(m), np.r_[pos_j[m], vel_j[m]], stamp=j * cfg.dt)
            dv = ctls[i].step(s.pos[0, i], s.vel[0, i], t=k * cfg.dt)
            if k >= first:
                diff = float(np.abs(dv - acceleration_limited(rule[i], cfg.a_max * cfg.dt)).max())
                if diff > worst:
                    worst, worst_k = diff, (k, int(i))
                compared += 1
        sim.step(W)
    assert compared > n * 100 and worst <= TOLERANCE, (worst, worst_k)


def test_two_robots_5_m_apart_attract_with_r2_minus_r(config):
    """Hand computed: neighbour 5 m to the right, R2 = 8: f3 = (8 - 5) * (1, 0); no obstacle in range."""
    sc = make_test_scenario([rect(40, 40, 41, 41)], target=(100.0, 0.0))
    ctl = RobotController(np.zeros(20), scenario=sc, **config.to_dict())
    p = ctl.sense([0.0, 0.0], [0.0, 0.0], [[5.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(p.terms()["attraction"], [3.0, 0.0])
    np.testing.assert_allclose(p.terms()["repulsion"], [0.0, 0.0])
    np.testing.assert_allclose(p.terms()["target"], [1.0, 0.0])
    assert p.context_name == "free_flight"
    # 1 m away: repulsion (2 - 1) * (-1, 0); 3 m: alignment to its heading (0, 1)
    p = ctl.sense([0.0, 0.0], [0.0, 0.0], [[1.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 2.0], [9.0, 0.0, 1.0, 0.0]])
    np.testing.assert_allclose(p.terms()["repulsion"], [-1.0, 0.0])
    np.testing.assert_allclose(p.terms()["alignment"], [0.0, 1.0])
    np.testing.assert_allclose(p.terms()["attraction"], [0.0, 0.0])  # 9 m: beyond R2
    assert len(p.neighbours) == 2


def test_wall_2_m_below_pushes_up_and_the_limit_caps_dv(config):
    """A wall whose top edge is 2 m below: f4 = (R3 - 2) * (0, 1) = (0, 2); R3 model: obstacle_side."""
    sc = make_test_scenario([rect(-50, -10, 50, -2)])
    w = np.zeros(20)
    w[5 * 1 + 3] = 1.0  # obstacle_side.obstacle_avoidance
    ctl = RobotController(w, scenario=sc, **config.to_dict())
    p = ctl.sense([0.0, 0.0], [0.0, 0.0])
    np.testing.assert_allclose(p.terms()["obstacle_avoidance"], [0.0, 2.0])
    assert p.context_name == "obstacle_side"
    # dv = dt * gain * 2 = 0.2 * 5 * 2 = 2 m/s, limited to a_max * dt = 0.8 m/s
    np.testing.assert_allclose(ctl.command([0.0, 0.0], [0.0, 0.0]), [0.0, 0.8])
    np.testing.assert_allclose(ctl.next_velocity([0.0, 0.0], [1.9, 0.0]), np.array([1.9, 0.8]) * 2 / np.hypot(1.9, 0.8))


def test_a_custom_model_object_supplies_its_own_maths():
    class Straight:
        def velocity_change(self, percept, config):
            return 0.1 * percept.features[4]  # only the target term

    ctl = RobotController("bream", scenario="open", robot_model=Straight())
    dv = ctl.command([0.0, 0.0], [0.0, 0.0])
    target = ctl.scenario.target
    np.testing.assert_allclose(dv, 0.1 * target / np.linalg.norm(target))
    assert isinstance(RobotController("bream").model, PaperRobotModel)


@pytest.mark.parametrize("call,match", [
    (lambda c: c.command([0.0], [0.0, 0.0]), r"position must have shape \(2,\)"),
    (lambda c: c.command([0.0, np.nan], [0.0, 0.0]), r"position is \[0.0, nan\]"),
    (lambda c: c.command([0.0, 0.0], [0.0, 0.0], [[1.0, 2.0, 3.0]]), r"neighbours must have shape \(k, 4\)"),
    (lambda c: c.command([0.0, 0.0], [0.0, 0.0], [[1.0, 2.0, np.inf, 0.0]]), r"neighbours\[0\] vx is inf"),
    (lambda c: c.command([0.0, 0.0], [0.0, 0.0], t=float("nan")), r"t must be a finite number"),
    (lambda c: c.receive(3, [1.0, 2.0], 0.0), r"message from robot 3 must be \[x, y, vx, vy\]"),
    (lambda c: c.receive(3, [1.0, 2.0, 0.0, 0.0], np.inf), r"stamp of the message from robot 3"),
])
def test_bad_inputs_name_the_value(call, match):
    ctl = RobotController("bream")
    with pytest.raises(ValueError, match=match):
        call(ctl)


def test_bad_rules_and_config_are_refused():
    with pytest.raises(ValueError, match="outside"):
        RobotController(np.full(20, 2.0))
    with pytest.raises(ValueError, match="unknown config key"):
        RobotController("bream", r_nope=3.0)


def test_stale_messages_are_forgotten_and_late_ones_dead_reckoned():
    ctl = RobotController("bream", comm_delay=0.4, delay_compensation=1.0)
    assert ctl.max_age == pytest.approx(0.5)
    ctl.receive(1, [10.0, 0.0, 1.0, 0.0], stamp=1.0)
    ctl.receive(2, [0.0, 5.0, 0.0, 0.0], stamp=0.5)
    nb, ids = ctl.perceived(1.4)  # robot 1: 0.4 s old, moved on 0.4 m; robot 2: 0.9 s old, dropped
    assert ids == [1]
    np.testing.assert_allclose(nb, [[10.4, 0.0, 1.0, 0.0]])
    ctl.receive(1, [0.0, 0.0, 0.0, 0.0], stamp=0.9)  # older than the one held: ignored
    np.testing.assert_allclose(ctl.perceived(1.4)[0], [[10.4, 0.0, 1.0, 0.0]])


def test_platform_values_come_first_and_fields_override_them():
    ctl = RobotController("bream", platform="ground_robot", packet_loss=0.0)
    assert ctl.config.relaxation_time == flock_envs.platforms.PLATFORMS["ground_robot"].overrides["relaxation_time"]
    assert ctl.config.packet_loss == 0.0
    with pytest.raises(ValueError, match="unknown platform 'mars_rover'"):
        RobotController("bream", platform="mars_rover")


def test_a_rule_model_without_per_robot_maths_is_named():
    from flock_envs.models import RuleModel

    class NoRobot(RuleModel):
        name = "test-no-robot"
        extra = flock_envs.models.BRAKE.extra

        def velocity_change(self, sim, sensing, weights, extra):
            return np.zeros((sim.state.batch_size, sim.state.n_agents, 2))

    with pytest.raises(ValueError, match="rule model 'test-no-robot' has no per-robot maths"):
        RobotController(flock_envs.models.BRAKE.embed(flock_envs.BREAM)[0], model=NoRobot())


@pytest.mark.parametrize("scenario,seed,noise", [("tunnel", 0, 0.0), ("moving", 1, 0.0), ("random", 3, 0.0),
                                                 ("tunnel", 2, 0.05)])
def test_brake_model_controller_equals_the_simulator_for_every_robot_at_every_step(scenario, seed, noise):
    # gflock-brake (its terms on, as brian-robust) one robot at a time against the braking kernel;
    # with fix errors, the controller is fed what the kernel perceived
    from flock_envs.models import BRAKE

    rules = flock_envs.brian_robust()
    cfg = SimConfig.from_kwargs(position_noise=noise, velocity_noise=noise, **rules.config)
    layouts = resolve_layouts(scenario, 20, cfg, [seed])
    ctl = RobotController(rules, scenario=layouts[0])
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 20, cfg, [seed]))
    w, x = BRAKE.split(rules.vector[None])
    worst, calls = 0.0, 0
    dv_max = cfg.a_max * cfg.dt
    while not sim.done:
        k = sim.state.steps
        sensing = sim.sensing()
        kernel = BRAKE.velocity_change(sim, sensing, w, x)[0]
        pos, vel, active, _, _ = sim.perceived()
        act = np.flatnonzero(active[0])
        for i in act:
            others = act[act != i]
            neighbours = np.concatenate([pos[0, others], vel[0, others]], axis=1)
            dv = ctl.command(pos[0, i], vel[0, i], neighbours, t=k * cfg.dt)
            worst = max(worst, float(np.abs(dv - acceleration_limited(kernel[i], dv_max)).max()))
            calls += 1
        sim.step(dv=kernel[None])
    assert calls > 20 * 50
    assert worst <= TOLERANCE, f"{scenario}: max |dv difference| {worst:.3g} m/s"
