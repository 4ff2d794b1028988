"""The MuJoCo transfer: the CLI, analytic flights, deaths by our rules, and the engine's bookkeeping."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

import flock_envs  # noqa: E402
from flock_envs import Scenario, SimConfig, evaluate  # noqa: E402
from flock_envs.engines.mujoco import MujocoParams, build_mjcf, fly_episode, transfer  # noqa: E402
from optimizers.cli import main  # noqa: E402


def _box_world(target=(200.0, 0.0)):
    """One wall at x = 10 (a 2 m thick slab), a far target, a small start box."""
    wall = [[10.0, -20.0], [12.0, -20.0], [12.0, 20.0], [10.0, 20.0]]
    return Scenario.from_polygons("slab", [wall], start_low=(-2.0, -2.0), start_high=(2.0, 2.0),
                                  target=target, target_radius=2.0)


def test_tiny_episode_through_the_cli_writes_the_simulate_metrics_json(tmp_path, capsys):
    out = tmp_path / "m.json"
    rc = main(["transfer", "--engine", "mujoco", "--rules", "bream", "--n-agents", "4", "--seeds", "0",
               "--time-limit", "6", "--no-gif", "--json", str(out), "--compare"])
    assert rc == 0
    doc = json.loads(out.read_text())
    ours = evaluate(flock_envs.BREAM, n_agents=4, seeds=[0], time_limit=6)
    assert set(doc["metrics"]) == set(ours.row(0))  # the same metric names as gflock simulate
    assert doc["engine"] == "mujoco" and doc["metrics"]["episode_steps"] == 30  # 6 s / 0.2 s, nobody arrives
    assert "ours against mujoco" in capsys.readouterr().out


def test_cli_refuses_flow_channels_by_name(capsys):
    rc = main(["transfer", "--scenario", "channel", "--n-agents", "2", "--time-limit", "2", "--no-gif"])
    assert rc == 2
    assert "does not model flow channels" in capsys.readouterr().err


def test_kinematic_mode_refuses_the_options_it_cannot_model():
    with pytest.raises(ValueError, match="models none of wind_speed"):
        fly_episode(np.zeros(20), _box_world(), 1, 0, SimConfig(time_limit=1.0, wind_speed=0.5),
                    MujocoParams(kinematic=True))


def _open_map():
    return Scenario.from_polygons("empty", [[[500, 500], [501, 500], [501, 501]]], start_low=(-10, -10),
                                  start_high=(10, 10), target=(-400.0, 0.0), target_radius=1.0)


def test_constant_wind_pushes_a_lone_robot_through_its_drag_as_predicted():
    """Zero weights, inertia tau = relaxation_time: the command stays v0. The air at W pulls with
    mass drag (W - v) while the loop feeds forward mass drag v, so dv/dt = (v0 - v) / tau + drag W:
    v(t) = v0 + tau drag W (1 - exp(-t / tau)), p(t) = v0 t + tau drag W (t - tau (1 - exp(-t / tau)))."""
    tau, drag, T = 0.2, 0.5, 20.0
    W = 1.0 * np.array([np.cos(0.7), np.sin(0.7)])
    cfg = SimConfig(time_limit=T, relaxation_time=tau, wind_speed=1.0, wind_angle=0.7)
    v0 = np.array([[1.0, -0.5]])
    ep = fly_episode(np.zeros(20), _open_map(), 1, 0, cfg, MujocoParams(drag=drag),
                     start=(np.zeros((1, 2)), v0))
    decay = np.exp(-T / tau)
    np.testing.assert_allclose(ep.state.vel[0, 0], v0[0] + tau * drag * W * (1 - decay), atol=1e-6)
    np.testing.assert_allclose(ep.state.pos[0, 0], v0[0] * T + tau * drag * W * (T - tau * (1 - decay)),
                               atol=2e-3)  # the transient, integrated at 0.01 s steps
    # without drag the air has no hold on the robot
    ep = fly_episode(np.zeros(20), _open_map(), 1, 0, cfg, MujocoParams(drag=0.0), start=(np.zeros((1, 2)), v0))
    np.testing.assert_allclose(ep.state.pos[0, 0], v0[0] * T, atol=1e-9)


def test_constant_wind_ratchets_the_command_of_a_robot_without_inertia():
    """Without inertia the command is the measured velocity plus dv (= 0): each control period
    starts with v = command and the push adds tau drag W (1 - exp(-dt / tau)) (tau = track_time),
    which the next command keeps: v_k = k tau drag W (1 - exp(-dt / tau)) from rest."""
    tau, drag, dt, K = 0.05, 0.5, 0.2, 40
    cfg = SimConfig(time_limit=K * dt, wind_speed=1.0)
    ep = fly_episode(np.zeros(20), _open_map(), 1, 0, cfg, MujocoParams(drag=drag, track_time=tau, substeps=200),
                     start=(np.zeros((1, 2)), np.zeros((1, 2))))
    step = tau * drag * (1 - np.exp(-dt / tau))
    np.testing.assert_allclose(ep.state.vel[0, 0], [K * step, 0.0], rtol=5e-3, atol=1e-9)


def test_gust_has_our_simulators_law_and_is_drawn_from_the_episode_seed():
    """Stationary sd wind_gust per axis and correlation exp(-lag / wind_gust_time), as ours."""
    from flock_envs.engines.mujoco import Gust
    cfg = SimConfig(wind_gust=0.3, wind_gust_time=2.0)
    h = 0.2
    first, lagged = [], []
    for seed in range(400):
        g = Gust(cfg, seed, h)
        a = g.value.copy()
        for _ in range(5):  # 1 s later
            g.advance()
        first.append(a)
        lagged.append(g.value.copy())
    first, lagged = np.array(first), np.array(lagged)
    assert np.std(first) == pytest.approx(0.3, rel=0.06) and np.std(lagged) == pytest.approx(0.3, rel=0.06)
    corr = (first * lagged).mean() / first.var()
    assert corr == pytest.approx(np.exp(-1.0 / 2.0), abs=0.06)
    np.testing.assert_array_equal(Gust(cfg, 7, h).advance(), Gust(cfg, 7, h).advance())
    assert not np.array_equal(Gust(cfg, 7, h).value, Gust(cfg, 8, h).value)
    assert not Gust(SimConfig(), 7, h).advance().any()


def test_gusty_episode_is_reproducible_and_differs_from_the_calm_one():
    cfg = SimConfig(time_limit=4.0, wind_gust=0.5, relaxation_time=0.2)
    a = fly_episode(np.zeros(20), _box_world(), 2, 3, cfg)
    b = fly_episode(np.zeros(20), _box_world(), 2, 3, cfg)
    calm = fly_episode(np.zeros(20), _box_world(), 2, 3, SimConfig(time_limit=4.0, relaxation_time=0.2))
    np.testing.assert_array_equal(a.state.pos, b.state.pos)
    assert np.abs(a.state.pos - calm.state.pos).max() > 1e-3


def _target_only():
    w = np.zeros(20)
    w[4] = 1.0  # free_flight.target: dv = dt gain x unit vector to the target, the same every step
    return w


@pytest.mark.parametrize("kinematic", [True, False])
def test_latency_of_k_steps_delays_the_response_by_k_steps(kinematic):
    """From rest, a lone robot accelerating along a constant direction: with latency L steps it
    stays put for L control steps, then flies exactly the latency-free flight, L steps late."""
    params = MujocoParams(kinematic=True, integrator="Euler") if kinematic else MujocoParams(drag=0.0)
    start = (np.zeros((1, 2)), np.zeros((1, 2)))
    L = 3
    runs = [fly_episode(_target_only(), _open_map(), 1, 0, SimConfig(time_limit=6.0, latency=lat), params,
                        record_trajectory=True, start=start) for lat in (0.0, L * 0.2)]
    p0 = np.array([t[0][0, 0] for t in runs[0].trajectory])
    pL = np.array([t[0][0, 0] for t in runs[1].trajectory])
    assert len(p0) == len(pL) == 31
    np.testing.assert_array_equal(pL[:L + 1], 0.0)
    np.testing.assert_allclose(pL[L:], p0[:len(p0) - L], atol=1e-12)
    assert p0[L, 0] < -0.1  # it did move towards the target at (-400, 0)


def _failure_draws(seed, n, steps, rate, dt=0.2):
    from flock_envs.engines.mujoco import FAILURE_TAG
    rng = np.random.default_rng([FAILURE_TAG, seed])
    return rng.random((steps, n)) < -np.expm1(-rate * dt)


def test_failures_follow_the_per_step_chance_and_the_failed_stay_put():
    cfg = SimConfig(time_limit=1.0, failure_rate=3.0)  # a chance 1 - exp(-0.6) = 0.45 per step
    start = (np.column_stack([np.arange(12) * 3.0, np.zeros(12)]), np.full((12, 2), 0.5))
    ep = fly_episode(np.zeros(20), _open_map(), 12, 4, cfg, MujocoParams(drag=0.0), start=start)
    draws = _failure_draws(4, 12, 5, 3.0)
    first = np.argmax(draws, axis=0).astype(float)
    first[~draws.any(axis=0)] = np.inf
    failed = np.isfinite(first)
    np.testing.assert_array_equal(ep.state.failed[0], failed)
    np.testing.assert_allclose(ep.state.death_time[0, failed], first[failed] * 0.2)
    # it stopped where it was when it failed: flown at 0.5 m/s until then
    np.testing.assert_allclose(ep.state.pos[0, failed], start[0][failed] + 0.5 * 0.2 * first[failed, None],
                               atol=1e-9)
    assert (ep.death_cause[failed] == 3).all() and not ep.state.alive[0, failed].any()
    from flock_envs.metrics import episode_metrics
    m = episode_metrics(ep.series, ep.state, cfg)
    assert m["failure_rate"][0] == pytest.approx(failed.mean())


def test_failure_rate_at_its_maximum_stops_nearly_everyone_at_the_first_step():
    cfg = SimConfig(time_limit=1.0, failure_rate=10.0)
    start = (np.column_stack([np.arange(8) * 3.0, np.zeros(8)]), np.zeros((8, 2)))
    ep = fly_episode(np.zeros(20), _open_map(), 8, 1, cfg, start=start)
    np.testing.assert_array_equal(ep.state.failed[0] & (ep.state.death_time[0] == 0.0),
                                  _failure_draws(1, 8, 1, 10.0)[0])


def test_a_robot_flying_into_a_failed_one_dies_on_the_wreck():
    """Robot 0 fails at the first step at the origin; robot 1 flies at it from x = 4 at 1 m/s
    (zero weights: it does not swerve) and dies within a physics step of collision_distance."""
    rate = 0.5
    seed = next(s for s in range(5000) if (lambda d: d[0, 0] and not d[:, 1].any())(_failure_draws(s, 2, 20, rate)))
    cfg = SimConfig(time_limit=4.0, failure_rate=rate)
    start = (np.array([[0.0, 0.0], [4.0, 0.0]]), np.array([[0.0, 0.0], [-1.0, 0.0]]))
    ep = fly_episode(np.zeros(20), _box_world(), 2, seed, cfg, MujocoParams(drag=0.0), start=start)
    assert ep.deaths_by_cause() == {"obstacle": 0, "robot": 0, "failure": 1, "wreck": 1}
    assert ep.state.failed[0].tolist() == [True, False]
    assert cfg.collision_distance - 0.01 <= ep.state.pos[0, 1, 0] < cfg.collision_distance
    assert ep.state.death_time[0, 1] == pytest.approx(3.6, abs=0.011)


def test_lone_zero_weight_robot_flies_the_analytic_straight_line():
    """Zero weights: dv = 0, so the command is the measured velocity; the velocity loop's drag
    feed-forward cancels the joint damping, and the robot keeps its initial velocity:
    p(t) = p0 + v0 t. The implicit damping and the explicit feed-forward differ by O((h drag)^2)
    per physics step, which the loop (gain h / tau = 0.2 per step) corrects: a velocity error
    of about v (h drag)^2 / 0.2 ~ 2e-4 m/s, so well under 1e-2 m after 20 s."""
    sc = _open_map()
    cfg = SimConfig(time_limit=20.0)
    v0 = np.array([[1.5, -0.4]])
    ep = fly_episode(np.zeros(20), sc, 1, 0, cfg, MujocoParams(drag=0.5), start=(np.zeros((1, 2)), v0))
    assert ep.state.alive.all() and not ep.state.arrived.any()
    np.testing.assert_allclose(ep.state.pos[0, 0], v0[0] * 20.0, atol=1e-2)
    np.testing.assert_allclose(ep.state.vel[0, 0], v0[0], atol=1e-3)
    # without drag there is nothing to correct: exact to rounding
    ep = fly_episode(np.zeros(20), sc, 1, 0, cfg, MujocoParams(drag=0.0), start=(np.zeros((1, 2)), v0))
    np.testing.assert_allclose(ep.state.pos[0, 0], v0[0] * 20.0, atol=1e-9)


def test_robot_driven_into_a_wall_dies_at_robot_radius():
    """At 2 m/s towards the slab's face at x = 10 from x = 0: it dies at the first physics step
    that ends within robot_radius (0.2 m) of it, at x in (9.8, 9.82] (a step is 2 cm), t ~ 4.9 s."""
    cfg = SimConfig(time_limit=10.0)
    ep = fly_episode(np.zeros(20), _box_world(), 1, 0, cfg, MujocoParams(drag=0.0),
                     start=(np.zeros((1, 2)), np.array([[2.0, 0.0]])))
    assert not ep.state.alive[0, 0] and ep.deaths_by_cause() == {"obstacle": 1, "robot": 0, "failure": 0, "wreck": 0}
    assert 9.8 < ep.state.pos[0, 0, 0] <= 9.82 + 1e-9
    assert ep.state.death_time[0, 0] == pytest.approx(4.9, abs=0.011)
    assert ep.series.n_alive[0, ep.series.length - 1] == 0


def test_two_robots_flying_head_on_both_die():
    cfg = SimConfig(time_limit=5.0)
    start = (np.array([[0.0, 0.0], [4.0, 0.0]]), np.array([[1.0, 0.0], [-1.0, 0.0]]))
    ep = fly_episode(np.zeros(20), _box_world(), 2, 0, cfg, MujocoParams(drag=0.0), start=start)
    assert ep.deaths_by_cause() == {"obstacle": 0, "robot": 2, "failure": 0, "wreck": 0}
    gap = ep.state.pos[0, 1, 0] - ep.state.pos[0, 0, 0]
    assert cfg.collision_distance - 0.04 <= gap < cfg.collision_distance  # within one physics step of each


def test_kinematic_mode_integrates_our_model_exactly():
    """With velocities set to the commands and no forces, MuJoCo flies our kinematic model: the
    swarm's positions agree with the simulator's to rounding (before chaos amplifies it)."""
    cfg = SimConfig(time_limit=15.0)
    layout = flock_envs.resolve_layouts("moving", 10, cfg, [1])[0]
    ep = fly_episode(flock_envs.brian(20), layout, 10, 1, cfg, MujocoParams(kinematic=True, integrator="Euler"))
    ours = evaluate(flock_envs.brian(20), scenario="moving", n_agents=10, seeds=[1], time_limit=15.0)
    np.testing.assert_allclose(ep.state.pos[0], ours.final_state.pos[0], atol=1e-6)
    assert ep.series.length == ours.final_state.steps + 1


def test_kinematic_mode_flies_our_inertia_exactly():
    """relaxation_time in the check mode: our sampled first-order step, set as the velocity."""
    cfg = SimConfig(time_limit=10.0, relaxation_time=0.3)
    layout = flock_envs.resolve_layouts("moving", 8, cfg, [2])[0]
    ep = fly_episode(flock_envs.brian(20), layout, 8, 2, cfg, MujocoParams(kinematic=True, integrator="Euler"))
    ours = evaluate(flock_envs.brian(20), scenario="moving", n_agents=8, seeds=[2], time_limit=10.0,
                    relaxation_time=0.3)
    np.testing.assert_allclose(ep.state.pos[0], ours.final_state.pos[0], atol=1e-6)
    plain = fly_episode(flock_envs.brian(20), layout, 8, 2, SimConfig(time_limit=10.0),
                        MujocoParams(kinematic=True, integrator="Euler"))
    assert np.abs(plain.state.pos[0] - ep.state.pos[0]).max() > 0.1  # the inertia does change the flight


def test_mjcf_has_a_box_per_edge_a_mocap_body_per_mover_and_two_joints_per_robot():
    cfg = SimConfig()
    sc = flock_envs.resolve_scenario("moving", 3, cfg)
    xml = build_mjcf(sc, 3, cfg)
    assert xml.count('type="box"') == len(sc.segments.a) + sum(len(m.shape) for m in sc.moving)
    assert xml.count('mocap="true"') == len(sc.moving) == 3
    assert xml.count('type="slide"') == 6 and xml.count("<motor") == 6


def test_transfer_returns_an_evaluation_like_evaluate():
    ev = transfer("bream", n_agents=3, seeds=[0, 1], time_limit=4.0)
    assert ev.per_seed["death_rate"].shape == (1, 2) and ev.metrics["episode_steps"][0] == 20


def test_importing_flock_envs_never_imports_mujoco():
    import subprocess
    import sys
    code = "import sys, flock_envs, flock_envs.engines.mujoco; assert 'mujoco' not in sys.modules, 'imported'"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def test_a_missing_mujoco_gives_the_install_hint(monkeypatch):
    import sys
    from flock_envs.engines.mujoco import import_mujoco
    monkeypatch.setitem(sys.modules, "mujoco", None)  # what an uninstalled package looks like to import
    with pytest.raises(ImportError, match=r'pip install "flock-envs\[mujoco\]"'):
        import_mujoco()
