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


def test_cli_refuses_a_realism_option_the_engine_does_not_model(capsys):
    rc = main(["transfer", "--n-agents", "2", "--time-limit", "2", "--no-gif", "--wind-speed", "0.5"])
    assert rc == 2
    assert "does not model wind_speed" in capsys.readouterr().err


def test_lone_zero_weight_robot_flies_the_analytic_straight_line():
    """Zero weights: dv = 0, so the command is the measured velocity; the velocity loop's drag
    feed-forward cancels the joint damping, and the robot keeps its initial velocity:
    p(t) = p0 + v0 t. The implicit damping and the explicit feed-forward differ by O((h drag)^2)
    per physics step, which the loop (gain h / tau = 0.2 per step) corrects: a velocity error
    of about v (h drag)^2 / 0.2 ~ 2e-4 m/s, so well under 1e-2 m after 20 s."""
    sc = Scenario.from_polygons("empty", [[[500, 500], [501, 500], [501, 501]]], start_low=(-1, -1),
                                start_high=(1, 1), target=(-400.0, 0.0), target_radius=1.0)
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
    assert not ep.state.alive[0, 0] and ep.deaths_by_cause() == {"obstacle": 1, "robot": 0}
    assert 9.8 < ep.state.pos[0, 0, 0] <= 9.82 + 1e-9
    assert ep.state.death_time[0, 0] == pytest.approx(4.9, abs=0.011)
    assert ep.series.n_alive[0, ep.series.length - 1] == 0


def test_two_robots_flying_head_on_both_die():
    cfg = SimConfig(time_limit=5.0)
    start = (np.array([[0.0, 0.0], [4.0, 0.0]]), np.array([[1.0, 0.0], [-1.0, 0.0]]))
    ep = fly_episode(np.zeros(20), _box_world(), 2, 0, cfg, MujocoParams(drag=0.0), start=start)
    assert ep.deaths_by_cause() == {"obstacle": 0, "robot": 2}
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
