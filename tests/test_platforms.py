"""Platform profiles: valid, sourced, change the episode, reach every face, flags override them."""

import math

import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.params import ROBOTSIM_LIKE, SimConfig
from flock_envs.platforms import PLATFORMS, Platform, platform_table, ratios, register_platform, sim_config


def test_the_four_platforms_are_valid_and_sourced():
    assert {"indoor_quadrotor", "ground_robot", "outdoor_drone", "robotsim_like"} <= set(PLATFORMS)
    assert dict(PLATFORMS["robotsim_like"].overrides) == ROBOTSIM_LIKE
    for p in PLATFORMS.values():
        cfg = p.config()
        assert not cfg.ideal, p.name
        assert set(p.sources) == set(p.overrides) and all(p.sources.values())
    table = platform_table()
    for p in PLATFORMS.values():
        assert f"`{p.name}`" in table


def test_ratios_by_hand():
    # one 0.2 s step of message delay at v_max 2 m/s and R0 2 m: 0.2 time units;
    # 0.05 m error against a 0.4 m collision distance: 0.125
    r = ratios(SimConfig(comm_delay=0.2, position_noise=0.05, wind_speed=0.5, relaxation_time=0.3))
    assert r["delay"] == pytest.approx(0.2) and r["noise"] == pytest.approx(0.125)
    assert r["wind"] == pytest.approx(0.25) and r["response"] == pytest.approx(0.3)
    assert ratios(SimConfig(comm_delay=0.09))["delay"] == 0.0  # below half a step: no delay here


@pytest.mark.parametrize("name", sorted(PLATFORMS))
def test_each_platform_changes_the_episode(name):
    ideal = evaluate(BREAM, n_agents=10, seeds=2, time_limit=30)
    real = evaluate(BREAM, n_agents=10, seeds=2, time_limit=30, platform=name)
    assert real.config == PLATFORMS[name].config(time_limit=30)
    assert not np.array_equal(ideal.per_seed["aggregation"], real.per_seed["aggregation"])


def test_fields_beside_a_platform_override_it():
    cfg = SimConfig.from_kwargs(platform="outdoor_drone", comm_delay=0.4)
    assert cfg.comm_delay == 0.4 and cfg.position_noise == PLATFORMS["outdoor_drone"].overrides["position_noise"]
    assert sim_config("ground_robot", packet_loss=0.0).packet_loss == 0.0
    assert sim_config(None) == SimConfig()
    with pytest.raises(ValueError, match=r"unknown platform 'mars_rover'; known platforms: \["):
        evaluate(BREAM, n_agents=3, platform="mars_rover")


def test_platform_reaches_the_gym_and_pettingzoo_faces():
    import gymnasium as gym

    env = gym.make("GFlock-Tunnel-v0", n_agents=4, time_limit=5, platform="ground_robot")
    assert env.unwrapped.core.config.packet_loss == PLATFORMS["ground_robot"].overrides["packet_loss"]
    penv = flock_envs.parallel_env(n_agents=4, time_limit=5, platform="indoor_quadrotor")
    assert penv.config.relaxation_time == PLATFORMS["indoor_quadrotor"].overrides["relaxation_time"]


def test_a_users_platform_registers_and_checks_its_values():
    mine = Platform("test_boat", "a boat", {"wind_speed": 0.5}, {"wind_speed": "a guess"})
    register_platform(mine)
    try:
        assert SimConfig.from_kwargs(platform="test_boat").wind_speed == 0.5
        with pytest.raises(ValueError, match="already registered"):
            register_platform(Platform("test_boat", "another", {"wind_speed": 0.1}, {"wind_speed": "x"}))
    finally:
        PLATFORMS.pop("test_boat")
    with pytest.raises(ValueError, match=r"no source given for \['latency'\]"):
        Platform("x", "x", {"latency": 0.2})
    with pytest.raises(ValueError, match="unknown SimConfig field"):
        Platform("x", "x", {"lag": 0.2}, {"lag": "?"})
    with pytest.raises(ValueError, match="outside"):
        Platform("x", "x", {"packet_loss": 2.0}, {"packet_loss": "?"})


def test_cli_platform_flag():
    from optimizers.cli import build_parser

    args = build_parser().parse_args(["simulate", "--platform", "outdoor_drone", "--comm-delay", "0.4"])
    from optimizers.commands.common import sim_config as cli_config
    assert cli_config(args) == {"platform": "outdoor_drone", "comm_delay": 0.4}
    cfg = SimConfig.from_kwargs(**cli_config(args))
    assert cfg.comm_delay == 0.4 and math.isclose(cfg.wind_angle, math.pi / 2)


def test_the_docs_page_holds_the_current_table():
    from conftest import ROOT

    page = (ROOT / "docs" / "platforms.md").read_text()
    inner = page.split("<!-- platform-table:start -->\n", 1)[1].split("\n<!-- platform-table:end -->", 1)[0]
    assert inner == platform_table()
