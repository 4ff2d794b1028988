"""Platform profiles: named ``SimConfig`` overrides for real kinds of robots, with their sources.

A platform says what a real swarm's robots are like in this model's units: how late and how
noisy their perception is, how fast they respond, how often messages are lost, what the air
does to them. Every face takes ``platform=NAME``; fields given beside it override its values::

    flock_envs.evaluate(w, platform="outdoor_drone", n_agents=20)
    flock_envs.evaluate(w, platform="outdoor_drone", comm_delay=0.4)   # one value changed
    gflock simulate --platform ground_robot --position-noise 0.1

Scaling. This model's robots fly at up to ``v_max`` = 2 m/s with a repulsion radius ``R0`` = 2 m
and die closer than ``collision_distance`` = 0.4 m; its time unit is ``R0 / v_max`` = 1 s. A
real platform has its own speed ``v``, spacing ``d`` and collision distance ``c``. Its values are
carried over by keeping the dimensionless ratios of the robotics literature fixed:

* delays and time constants: ``tau * v / d`` (a delay of one time unit lets a robot fly one
  spacing blind), so ``tau_here = tau_real * (v / d) * (R0 / v_max)``;
* position errors: ``sigma / c`` (an error of one collision distance hides a collision), so
  ``sigma_here = sigma_real * collision_distance / c``;
* speeds (wind, velocity errors): ``u / v``, so ``u_here = u_real * v_max / v``.

Every value, its source and the ratio it keeps are in :data:`PLATFORMS` (``Platform.sources``)
and in the docs (``docs/platforms.md``, generated from this module by :func:`platform_table`).
Delays are rounded to whole steps of ``dt`` (0.2 s) by the simulator: a delay below half a step
is no delay here, and the table says so.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from .params import ROBOTSIM_LIKE, SimConfig


@dataclass(frozen=True)
class Platform:
    """One platform profile.

    Attributes:
        name: the registry key (``"ground_robot"``).
        description: what robots and what setting it stands for.
        overrides: ``SimConfig`` field -> value in this model's units.
        sources: ``SimConfig`` field -> where the value comes from and how it was scaled.
    """

    name: str
    description: str
    overrides: Mapping[str, float]
    sources: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        known = {f.name for f in dataclasses.fields(SimConfig)}
        unknown = sorted(set(self.overrides) - known)
        if unknown:
            raise ValueError(f"platform {self.name!r}: unknown SimConfig field(s) {unknown}")
        undocumented = sorted(set(self.overrides) - set(self.sources))
        if undocumented:
            raise ValueError(f"platform {self.name!r}: no source given for {undocumented}")
        SimConfig.from_kwargs(**self.overrides)  # every value within its bounds

    def config(self, **fields: Any) -> SimConfig:
        """The ``SimConfig`` of this platform, with ``fields`` overriding its values."""
        return SimConfig.from_kwargs(**{**self.overrides, **fields})


INDOOR_QUADROTOR = Platform(
    name="indoor_quadrotor",
    description="palm-sized quadrotors (Crazyflie 2.x class) flown from a motion-capture system in a room: "
                "exact, fast fixes broadcast by radio; inertia of a small quadrotor; no wind",
    overrides={
        "position_noise": 0.002,
        "velocity_noise": 0.01,
        "latency": 0.0,
        "sense_period": 0.0,
        "packet_loss": 0.02,
        "relaxation_time": 0.2,
        "accel_noise": 0.05,
    },
    sources={
        "position_noise": "motion capture (Vicon class) fixes to ~1 mm; Crazyflie collision distance ~0.2 m "
                          "(Crazyswarm, Preiss et al., ICRA 2017): sigma/c = 0.005, times 0.4 m",
        "velocity_noise": "velocity from differentiated 100 Hz mocap fixes, ~0.01 m/s at 1 m/s cruise "
                          "(estimate); u/v kept: 0.01 * 2 / 1",
        "latency": "mocap + radio broadcast ~30 ms (Preiss et al. 2017) at v/d = 1 m/s / 0.5 m: 0.06 s here, "
                   "below half a 0.2 s step, so no delay in this model",
        "sense_period": "fixes at 100 Hz: every step here",
        "packet_loss": "unacknowledged Crazyradio broadcast, a few per cent lost (estimate)",
        "relaxation_time": "velocity response of a Crazyflie ~0.1 s at v/d = 2 /s: 0.2 s here (estimate)",
        "accel_noise": "propeller downwash and ground effect between close quadrotors (estimate)",
    })

GROUND_ROBOT = Platform(
    name="ground_robot",
    description="wheeled robots (Clearpath Jackal class, 0.5 m, up to 2 m/s, cruising at 1 m/s ~3 m apart) "
                "that range each other by ultra-wideband and exchange states by radio",
    overrides={
        "position_noise": 0.06,
        "velocity_noise": 0.1,
        "comm_delay": 0.1,
        "sense_period": 0.0,
        "packet_loss": 0.05,
        "relaxation_time": 0.15,
        "accel_noise": 0.1,
    },
    sources={
        "position_noise": "UWB ranging (Decawave DW1000 datasheet: +-10 cm) against a ~0.7 m collision "
                          "distance of 0.5 m robots: sigma/c = 0.14, times 0.4 m",
        "velocity_noise": "wheel odometry ~0.05 m/s at 1 m/s cruise (estimate); u/v kept: 0.05 * 2 / 1",
        "comm_delay": "radio messages ~0.3 s old on arrival (multi-hop mesh + processing, estimate) at "
                      "v/d = 1/3 /s: 0.1 s here, rounded to no whole step at dt = 0.2 s; raise it to 0.2 "
                      "to fly one step late",
        "sense_period": "UWB ranging at 10 Hz at v/d = 1/3 /s: 0.03 s here, every step",
        "packet_loss": "radio loss ~5 % at the reference distance (estimate, UWB/802.15.4 in the open)",
        "relaxation_time": "wheel velocity loop ~0.45 s (skid steer, estimate) at v/d = 1/3 /s: 0.15 s here",
        "accel_noise": "wheel slip on rough ground (estimate)",
    })

OUTDOOR_DRONE = Platform(
    name="outdoor_drone",
    description="GPS-guided outdoor drones as robotsim models them (Vasarhelyi et al., Science Robotics "
                "2018; robotsim parameters/unitparams.dat, flockingparams.dat), scaled by speed and "
                "spacing: v_flock = 4 m/s, equilibrium distance 25.7 m",
    overrides={
        "position_noise": 0.05,
        "velocity_noise": 0.05,
        "comm_delay": 0.2,
        "sense_period": 0.0,
        "packet_loss": 0.05,
        "relaxation_time": 0.16,
        "accel_noise": 0.3,
        "wind_speed": 0.2,
        "wind_angle": math.pi / 2,
        "wind_gust": 0.1,
    },
    sources={
        "position_noise": "robotsim's GPS error (inner noise, a random walk of 50 cm^2/s^2) is decimetres; "
                          "0.4 m collision distance here vs ~3 m collision radius of the drones: "
                          "~0.4 m GPS error gives sigma/c ~0.13; fixes here are independent per step (harsher "
                          "than GPS's slow drift), so a third of that: 0.05 m (estimate)",
        "velocity_noise": "GPS velocity ~0.1 m/s at v_flock = 4 m/s: u/v = 0.025, times 2 m/s",
        "comm_delay": "robotsim t_del = 1 s at v/d = 4 / 25.7 /s: 0.156 s here, one 0.2 s step",
        "sense_period": "robotsim t_GPS = 0.2 s: 0.03 s here, every step",
        "packet_loss": "robotsim Packet_Loss_Ratio (0 by default) at its 80 m loss distance; 5 % as a "
                       "realistic level (estimate)",
        "relaxation_time": "robotsim tau_PID_XY = 1 s at v/d = 4 / 25.7 /s: 0.16 s here",
        "accel_noise": "robotsim outer noise (2000 cm^2/s^3, a velocity random walk) carried over by u/v: "
                       "~0.3 m/s^2 here (estimate)",
        "wind_speed": "a light breeze, 0.4 m/s at v_flock = 4 m/s: u/v = 0.1, times 2 m/s (robotsim's "
                      "Wind_Magn_Avg is 0 by default)",
        "wind_angle": "across the route (+y)",
        "wind_gust": "gusts of half the mean wind (estimate)",
    })

ROBOTSIM_LIKE_PLATFORM = Platform(
    name="robotsim_like",
    description="flock_envs.params.ROBOTSIM_LIKE: robotsim's unit model with its seconds kept as seconds "
                "(not scaled by speed and spacing), a stress test far harsher than outdoor_drone",
    overrides=dict(ROBOTSIM_LIKE),
    sources={key: "flock_envs.params.ROBOTSIM_LIKE (README of that preset)" for key in ROBOTSIM_LIKE})

#: The registered platforms, by name.
PLATFORMS: dict[str, Platform] = {p.name: p for p in (INDOOR_QUADROTOR, GROUND_ROBOT, OUTDOOR_DRONE,
                                                      ROBOTSIM_LIKE_PLATFORM)}


def register_platform(platform: Platform) -> Platform:
    """Add a user's platform to :data:`PLATFORMS` (by its name; a name taken by another platform is refused)."""
    if not isinstance(platform, Platform):
        raise TypeError(f"register_platform takes a Platform, got {type(platform).__name__}")
    old = PLATFORMS.get(platform.name)
    if old is not None and old != platform:
        raise ValueError(f"platform name {platform.name!r} is already registered")
    PLATFORMS[platform.name] = platform
    return platform


def get_platform(platform: str | Platform) -> Platform:
    """The :class:`Platform` of a name or object; an unknown name is named with the known ones."""
    if isinstance(platform, Platform):
        return platform
    if not isinstance(platform, str) or platform not in PLATFORMS:
        raise ValueError(f"unknown platform {platform!r}; known platforms: {sorted(PLATFORMS)}")
    return PLATFORMS[platform]


def platform_fields(platform: str | Platform | None, **fields: Any) -> dict[str, Any]:
    """The ``SimConfig`` keyword dict of ``platform`` (``None``: none), with ``fields`` overriding it."""
    base = {} if platform is None else dict(get_platform(platform).overrides)
    return {**base, **fields}


def sim_config(platform: str | Platform | None = None, **fields: Any) -> SimConfig:
    """The validated ``SimConfig`` of ``platform`` with ``fields`` overriding its values."""
    return SimConfig.from_kwargs(**platform_fields(platform, **fields))


def ratios(config: SimConfig) -> dict[str, float]:
    """The dimensionless ratios that carry a platform over (see the module docstring).

    Returns:
        ``delay``: (latency + comm_delay, in whole steps) * v_max / R0; ``response``:
        relaxation_time * v_max / R0; ``noise``: position_noise / collision_distance;
        ``wind``: wind_speed / v_max.
    """
    c = config
    unit = c.r_repulsion / c.v_max if c.r_repulsion > 0 else math.inf
    delay = (c.latency_steps + c.comm_delay_steps) * c.dt
    return {"delay": delay / unit, "response": c.relaxation_time / unit,
            "noise": c.position_noise / c.collision_distance if c.collision_distance > 0 else math.inf,
            "wind": c.wind_speed / c.v_max}


def platform_table() -> str:
    """A Markdown table of every platform: each value, its source, and the ratios it keeps."""
    lines = []
    for p in PLATFORMS.values():
        r = ratios(p.config())
        lines += [f"### `{p.name}`", "", p.description + ".", "",
                  f"Ratios: delay x speed / spacing = {r['delay']:.2f}, response x speed / spacing = "
                  f"{r['response']:.2f}, position error / collision distance = {r['noise']:.3f}, "
                  f"wind / speed = {r['wind']:.2f}.", "",
                  "| field | value | source |", "|---|---|---|"]
        lines += [f"| `{k}` | {v:g} | {p.sources[k]} |" for k, v in p.overrides.items()]
        lines.append("")
    return "\n".join(lines)
