"""Rule models as objects: the paper's and gflock-brake, hand-checked terms, the registry, rules files."""

import json
import math

import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.dynamics import Simulator
from flock_envs.models import (BRAKE, CAP_FIRST, F_ACCEL, F_GAIN, F_OFFSET, F_SLACK, F_SLOPE, PAPER, RULE_MODELS,
                               S_ACCEL, S_GAIN, S_OFFSET, S_SLOPE, S_SPEED, RuleModel, braking_curve,
                               get_rule_model, register_rule_model)
from flock_envs.params import N_WEIGHTS, SimConfig
from flock_envs.realism import episode_keys
from flock_envs.rulesets import (CONTROLLER_FIELDS, RuleSet, RulesFileError, load_rules, load_ruleset,
                                 parse_ruleset, ruleset, save_rules)
from flock_envs.state import SwarmState

from conftest import brake_twin_case, make_test_scenario, rect


def brake_vector(weights=None, **own):
    """A gflock-brake vector: ``weights`` (default all 0) and own parameters by index name."""
    v = BRAKE.embed(np.zeros(N_WEIGHTS) if weights is None else weights)[0]
    for k, value in own.items():
        v[N_WEIGHTS + {"f_gain": F_GAIN, "f_offset": F_OFFSET, "f_accel": F_ACCEL, "f_slope": F_SLOPE,
                       "f_slack": F_SLACK, "s_gain": S_GAIN, "s_offset": S_OFFSET, "s_accel": S_ACCEL,
                       "s_slope": S_SLOPE, "s_speed": S_SPEED}.get(k, k if isinstance(k, int) else -1)] = value
    return v


def dv_at(scenario, pos, vel, vector, **config):
    """gflock-brake's velocity change of a one-episode state (ideal perception)."""
    cfg = SimConfig.from_kwargs(**config)
    pos = np.asarray(pos, dtype=float)[None]
    vel = np.asarray(vel, dtype=float)[None]
    state = SwarmState.initial(pos, vel, episode_keys([np.random.default_rng(0)]))
    sim = Simulator(scenario, cfg, state)
    w, x = BRAKE.split(vector)
    return BRAKE.velocity_change(sim, sim.sensing(), w, x)[0], sim


def test_braking_curve_by_hand():
    # a = 2 m/s^2, p = 1 /s: linear r p up to r = a / p^2 = 2 m, then sqrt(2 a r - a^2 / p^2)
    assert braking_curve(-1.0, 2.0, 1.0) == 0.0
    assert braking_curve(0.0, 2.0, 1.0) == 0.0
    assert braking_curve(1.0, 2.0, 1.0) == 1.0
    assert braking_curve(4.0, 2.0, 1.0) == pytest.approx(math.sqrt(12.0))
    assert braking_curve(2.0, 2.0, 1.0) == pytest.approx(2.0)  # continuous where the pieces meet


def test_friction_of_two_robots_closing_head_on():
    # 3 m apart, closing at 3 m/s; allowed: max(0.5, D(3 - 1, 2, 1)) = D(2) = sqrt(8 - 4) = 2 m/s:
    # the excess 1 m/s is damped at gain 1 /s: dv = -0.2 s * 1 /s * 1 m/s along the closing direction
    sc = make_test_scenario([])
    v = brake_vector(f_gain=1.0, f_offset=1.0, f_accel=2.0, f_slope=1.0, f_slack=0.5)
    dv, _ = dv_at(sc, [[0.0, 0.0], [3.0, 0.0]], [[1.5, 0.0], [-1.5, 0.0]], v)
    np.testing.assert_allclose(dv, [[-0.2, 0.0], [0.2, 0.0]], atol=1e-15)
    # slower than allowed: nothing; beyond R2 (8 m): nothing
    dv, _ = dv_at(sc, [[0.0, 0.0], [3.0, 0.0]], [[0.9, 0.0], [-0.9, 0.0]], v)
    np.testing.assert_array_equal(dv, 0.0)
    dv, _ = dv_at(sc, [[0.0, 0.0], [8.5, 0.0]], [[1.9, 0.0], [-1.9, 0.0]], v)
    np.testing.assert_array_equal(dv, 0.0)


def test_wall_braking_by_hand():
    # a wall y <= 0 (a wide block), robot 2 m above it diving at 1.5 m/s; the shill moves up at
    # 0.5 m/s: relative speed 2 m/s against allowed D(2 - 0.5, 2, 1) = 1.5 m/s: excess 0.5 m/s
    sc = make_test_scenario([rect(-50.0, -10.0, 50.0, 0.0)])
    v = brake_vector(s_gain=1.0, s_offset=0.5, s_accel=2.0, s_slope=1.0, s_speed=0.5)
    dv, _ = dv_at(sc, [[0.0, 2.0]], [[0.0, -1.5]], v)
    np.testing.assert_allclose(dv, [[0.0, 0.2 * 0.5]], atol=1e-15)
    dv, _ = dv_at(sc, [[0.0, 5.0]], [[0.0, -1.5]], v)  # beyond R3 = 4 m: no shill
    np.testing.assert_array_equal(dv, 0.0)


def test_speed_cap_of_the_context():
    sc = make_test_scenario([])
    v = brake_vector()
    v[N_WEIGHTS + CAP_FIRST + flock_envs.RULES.index("free_flight")] = 0.5  # 1 m/s of v_max = 2
    dv, sim = dv_at(sc, [[0.0, 0.0]], [[2.0, 0.0]], v)
    assert sim.sensing().context[0, 0] == flock_envs.RULES.index("free_flight")
    np.testing.assert_allclose(dv, [[-1.0, 0.0]])  # brake by the excess (the action layer limits it)


@pytest.mark.parametrize("scenario", ["tunnel", "random"])
def test_kernel_matches_its_numpy_twin(scenario):
    got, want, active, *_ = brake_twin_case(BRAKE, scenario, seed=3)
    np.testing.assert_allclose(got[active], want[active], rtol=0, atol=1e-12)
    assert np.abs(want[active]).max() > 0.1  # the terms were really exercised


@pytest.mark.parametrize("platform", [None, "robotsim_like"])
def test_brake_model_with_its_terms_off_is_the_paper_model_bit_for_bit(platform):
    for scenario in ("tunnel", "moving"):
        a = evaluate(np.vstack([BREAM, flock_envs.brian(20)]), n_agents=15, seeds=2, time_limit=40,
                     scenario=scenario, platform=platform)
        b = evaluate(BRAKE.embed(np.vstack([BREAM, flock_envs.brian(20)])), model="gflock-brake", n_agents=15,
                     seeds=2, time_limit=40, scenario=scenario, platform=platform)
        for k in a.per_seed:
            np.testing.assert_array_equal(a.per_seed[k], b.per_seed[k], err_msg=k)


def test_brake_terms_change_the_episode_and_are_deterministic():
    v = brake_vector(BREAM, f_gain=2.0, s_gain=2.0)
    runs = [evaluate(v, model="gflock-brake", n_agents=15, seeds=2, time_limit=40) for _ in range(2)]
    base = evaluate(BREAM, n_agents=15, seeds=2, time_limit=40)
    np.testing.assert_array_equal(runs[0].per_seed["fitness"], runs[1].per_seed["fitness"])
    assert not np.array_equal(runs[0].per_seed["fitness"], base.per_seed["fitness"])


def test_validation_names_the_parameter():
    v = brake_vector()
    v[N_WEIGHTS + F_GAIN] = 9.0
    with pytest.raises(ValueError, match=r"friction.gain = 9.0 is outside \[0, 5\]"):
        evaluate(v, model="gflock-brake", n_agents=3, time_limit=2)
    with pytest.raises(ValueError, match=r"shape \(34,\) or \(P, 34\)"):
        evaluate(BREAM, model="gflock-brake", n_agents=3, time_limit=2)
    with pytest.raises(ValueError, match=r"unknown rule model 'nope'; known rule models"):
        get_rule_model("nope")
    assert get_rule_model(None) is PAPER and RULE_MODELS["gflock-brake"] is BRAKE
    assert BRAKE.dim == 34 and len(BRAKE.names) == 34 and len(BRAKE.bounds()) == 34


def test_a_users_rule_model_flies_and_its_output_is_checked():
    class Still(RuleModel):  # brakes every robot to a halt: nobody arrives, nobody dies
        name = "test-still"

        def velocity_change(self, sim, sensing, weights, extra):
            _, vel, _, _, _ = sim.perceived()
            return -vel.copy()

    class Broken(Still):
        name = "test-broken"

        def velocity_change(self, sim, sensing, weights, extra):
            return np.full((sim.state.batch_size, sim.state.n_agents, 2), np.nan)

    still = register_rule_model(Still())
    res = evaluate(BREAM, model=still, n_agents=5, time_limit=4, initial_speed=1.0)
    assert res.metrics["arrival_rate"][0] == 0.0 and res.metrics["death_rate"][0] == 0.0
    assert np.abs(res.final_state.vel).max() == 0.0  # BREAM itself would still be flying
    assert np.abs(evaluate(BREAM, n_agents=5, time_limit=4, initial_speed=1.0).final_state.vel).max() > 0.5
    with pytest.raises(ValueError, match="velocity change at index .* is nan"):
        evaluate(BREAM, model=Broken(), n_agents=5, time_limit=4)
    with pytest.raises(ValueError, match="already registered"):
        register_rule_model(Still())
    RULE_MODELS.pop("test-still")


def test_rules_file_round_trips_its_model_params_and_settings(tmp_path):
    v = brake_vector(BREAM, f_gain=1.5, s_gain=0.5)
    cfg = SimConfig(blocked_lookahead=6.0, delay_compensation=1.0, position_noise=0.1)
    path = save_rules(tmp_path / "r.json", v, name="robust-test", model="gflock-brake", config=cfg,
                      meta={"command": "test"})
    doc = json.loads(path.read_text())
    assert doc["model"] == "gflock-brake" and doc["params"]["friction.gain"] == 1.5
    assert set(doc["config"]) == set(CONTROLLER_FIELDS)  # the world (noise) is no part of a rule set
    assert doc["config"]["blocked_lookahead"] == 6.0 and doc["config"]["delay_compensation"] == 1.0
    rs = load_ruleset(path)
    assert rs.model is BRAKE and rs.name == "robust-test" and rs.meta == {"command": "test"}
    np.testing.assert_array_equal(rs.vector, v)
    # flown, the settings apply; the caller's values win
    direct = evaluate(v, model="gflock-brake", n_agents=8, seeds=1, time_limit=30, blocked_lookahead=6.0,
                      delay_compensation=1.0)
    via_file = evaluate(rs, n_agents=8, seeds=1, time_limit=30)
    assert via_file.config.blocked_lookahead == 6.0
    np.testing.assert_array_equal(direct.per_seed["fitness"], via_file.per_seed["fitness"])
    assert evaluate(rs, n_agents=8, seeds=1, time_limit=30, blocked_lookahead=0.0).config.blocked_lookahead == 0.0
    vec, meta = load_rules(path)
    assert vec.shape == (34,) and meta["model"] == "gflock-brake"


def test_old_rules_file_loads_as_the_paper_model(tmp_path):
    doc = {"format": "flock_envs.rules/1", "name": "old",
           "weights": flock_envs.params.weights_to_dict(BREAM), "meta": {}}
    rs = parse_ruleset(doc)
    assert rs.model is PAPER and rs.config == {}
    np.testing.assert_array_equal(rs.vector, BREAM)
    assert ruleset("brian", 20).model is PAPER
    bad = dict(doc, model="gflock-brake")  # its params are missing
    with pytest.raises(RulesFileError, match=r"missing \['friction.accel'"):
        parse_ruleset(bad)
    with pytest.raises(RulesFileError, match="unknown rule model"):
        parse_ruleset(dict(doc, model="zzz"))
    with pytest.raises(ValueError, match="config may only hold controller settings"):
        RuleSet(BREAM, config={"position_noise": 0.1})


def test_gym_face_takes_a_rule_model():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = gym.make("GFlock-Tunnel-v0", n_agents=5, time_limit=10, model="gflock-brake")
    assert env.action_space.shape == (34,)
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    v = brake_vector(BREAM, f_gain=2.0).astype(np.float32)
    _, reward, *_ , info = env.step(v)
    direct = evaluate(v.astype(np.float64), model="gflock-brake", n_agents=5, time_limit=10,
                      seeds=[info["layout_seed"]])
    assert reward == pytest.approx(-direct.fitness[0])
    with pytest.raises(ValueError, match=r"action must have shape \(34,\)"):
        env.step(BREAM.astype(np.float32))


def test_pettingzoo_rule_controller_flies_a_model_like_evaluate():
    from flock_envs.controllers import RuleController

    v = brake_vector(BREAM, f_gain=2.0, s_gain=1.0)
    v[N_WEIGHTS + CAP_FIRST + 2] = 0.6
    env = flock_envs.parallel_env(n_agents=6, time_limit=20, platform="ground_robot")
    env.reset(seed=0)
    ctrl = RuleController(RuleSet(v, BRAKE))
    while env.agents:
        env.step(ctrl(env))
    seed = env.layout_seed
    direct = evaluate(v, model=BRAKE, n_agents=6, time_limit=20, seeds=[seed], platform="ground_robot")
    np.testing.assert_array_equal(env.simulator.state.pos, direct.final_state.pos)


@pytest.mark.parametrize("platform", [None, "outdoor_drone", "robotsim_like"])
def test_the_compiled_loop_flies_the_brake_terms_as_the_step_loop_does(platform):
    # Simulator.run(weights, extra) (evaluate's path) against BrakeModel.velocity_change stepped
    # from Python (the PettingZoo face's path): the same episodes bit for bit
    from flock_envs.evaluate import spawn_batch
    from flock_envs.scenarios import resolve_layouts

    v = brake_vector(flock_envs.brian(20), f_gain=3.0, f_offset=1.0, s_gain=2.0, s_speed=0.5)
    v[N_WEIGHTS + CAP_FIRST + 2] = 0.7
    compiled = evaluate(np.vstack([v, BRAKE.embed(BREAM)[0]]), model=BRAKE, n_agents=12, seeds=[0, 1],
                        time_limit=60, scenario="random", platform=platform)
    cfg = SimConfig.from_kwargs(platform=platform, time_limit=60)
    layouts = resolve_layouts("random", 12, cfg, [0, 1])
    state = spawn_batch(layouts, 12, cfg, [0, 1], repeat=2)
    sim = Simulator(layouts * 2, cfg, state)
    X = np.repeat(np.vstack([v, BRAKE.embed(BREAM)[0]]), 2, axis=0)
    while not sim.done:
        sim.step(dv=BRAKE.velocity_change(sim, sim.sensing(), *BRAKE.split(X)))
    np.testing.assert_array_equal(sim.state.pos, compiled.final_state.pos)
    np.testing.assert_array_equal(sim.state.alive, compiled.final_state.alive)


# brian-robust's flights as shipped (fitness, and the first 16 hex digits of the SHA-256 of the
# final positions and velocities), with its controller settings (f5 along the way included):
# recorded for the brian-robust shipped in the tenth session, tuned with route_lookahead, route_margin
# and the exact first-order inertia; any change to gflock-brake's arithmetic, the route or the inertia
# shows here.
_ROBUST_FLIGHTS = [
    (dict(n_agents=20, seeds=[1, 2], time_limit=60.0), "0x1.a69f179d8e5bcp+24", "f8c39db4c1c2d692"),
    (dict(n_agents=100, seeds=[3], time_limit=40.0, platform="ground_robot"), "0x1.56e14a8f7158dp+33",
     "06a4f21a52b224b6"),
    (dict(scenario="moving", n_agents=30, seeds=[4], time_limit=40.0, platform="robotsim_like"),
     "0x1.9bdeddee0b0d9p+31", "8473a7f9e1a095cc"),
    (dict(scenario="random", n_agents=40, seeds=[5], time_limit=40.0, platform="outdoor_drone"),
     "0x1.372756751f02cp+31", "2a686ed465b70bed"),
    (dict(n_agents=50, seeds=[6], time_limit=40.0, platform="indoor_quadrotor"), "0x1.33e3cbdd5b279p+31",
     "3b38437fb6fd47b1"),
]


@pytest.mark.parametrize("case, fitness, digest", _ROBUST_FLIGHTS)
def test_brian_robust_flies_as_shipped(case, fitness, digest):
    import hashlib

    r = flock_envs.brian_robust()
    ev = evaluate(r.vector, model=r.model, **case, **{k: v for k, v in r.config.items() if k not in case})
    s = ev.final_state
    assert [float(f).hex() for f in np.ravel(ev.fitness)] == [fitness]
    assert hashlib.sha256(s.pos.tobytes() + s.vel.tobytes()).hexdigest()[:16] == digest
