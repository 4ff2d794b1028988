"""The built-in maps: ``tunnel`` (the paper's), ``open``, ``moving`` and ``channel``."""

from __future__ import annotations

import math

import numpy as np

from ..geometry import MovingObstacle, as_polygon
from ..params import SimConfig
from .model import FlowChannel, Scenario


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return as_polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def start_region(n_agents: int, config: SimConfig, right: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """The start rectangle of ``n_agents`` robots, right edge at x = ``right``, centred on y = 0.

    About 1.5 lattice cells per robot, 10-40 m high, growing to the left with the swarm.
    """
    area = n_agents / config.spawn_density * 1.5  # 1/3 of the lattice cells stay free
    cell = max(config.spawn_spacing, math.sqrt(1.0 / config.spawn_density))
    height = min(max(math.sqrt(area), 10.0), 40.0)
    height = max(height, cell)
    width = max(area / height, 8.0)
    # Enough whole cells for n_agents (the lattice floors the sizes).
    while (int(width // cell)) * (int(height // cell)) < n_agents:
        width += cell
    return np.array([right - width, -height / 2.0]), np.array([right, height / 2.0])


def tunnel(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The paper's test scenery: tunnel, non-convex pocket, convex obstacle, target.

    Left to right (metres): the start region (its right edge at x = 25, growing to the
    left with the swarm), a tunnel through a wall that spans the arena: a funnel from a
    24 m wide mouth at x = 35 narrowing to a 6 m wide, 15 m long corridor (x 45-60), a
    C-shaped obstacle (x 80-92, y -3..17) whose 8 m deep pocket (y 1..13) opens towards
    the incoming swarm, a convex hexagon of radius 7 centred at
    (112, 0), and the circular target of radius 6 centred at (140, 0). ``rng`` is unused
    (the layout is fixed).
    """
    start_low, start_high = start_region(n_agents, config)
    height = start_high[1] - start_low[1]
    half_h = max(30.0, height / 2.0 + 5.0)
    x_left = start_low[0] - 5.0
    x_right = 150.0
    t = 2.0  # arena wall thickness
    gap = 3.0  # tunnel half-width
    obstacles = [
        _rect(x_left - t, -half_h - t, x_right + t, -half_h),  # bottom wall
        _rect(x_left - t, half_h, x_right + t, half_h + t),  # top wall
        _rect(x_left - t, -half_h, x_left, half_h),  # left wall
        _rect(x_right, -half_h, x_right + t, half_h),  # right wall
        # tunnel: a funnel (x 35-45, mouth 24 m wide) narrowing into the 6 m corridor (x 45-60)
        as_polygon([[35.0, -half_h], [60.0, -half_h], [60.0, -gap], [45.0, -gap], [35.0, -12.0]]),
        as_polygon([[35.0, 12.0], [45.0, gap], [60.0, gap], [60.0, half_h], [35.0, half_h]]),
        as_polygon([[80.0, -3.0], [92.0, -3.0], [92.0, 17.0], [80.0, 17.0], [80.0, 13.0],
                    [88.0, 13.0], [88.0, 1.0], [80.0, 1.0]]),  # C-shape, pocket opens to -x
        as_polygon([[112.0 + 7.0 * math.cos(a), 7.0 * math.sin(a)]
                    for a in np.linspace(0.0, 2.0 * math.pi, 6, endpoint=False) + math.pi / 6]),
    ]
    kinds = ("wall", "wall", "wall", "wall", "tunnel", "tunnel", "non_convex", "convex")
    return Scenario.from_polygons("tunnel", obstacles, start_low, start_high, target=(140.0, 0.0),
                                  target_radius=6.0, kinds=kinds,
                                  bounds=(x_left - t, -half_h - t, x_right + t, half_h + t))


def open_field(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """No obstacles but the arena walls: a control scenario for pure flocking."""
    base = tunnel(n_agents, config)
    return Scenario.from_polygons("open", base.obstacles[:4], base.start_low, base.start_high,
                                  base.target, base.target_radius, kinds=base.obstacle_kinds[:4],
                                  bounds=base.bounds)


def _regular(n: int, radius: float, angle: float = 0.0) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False) + angle
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


def moving(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The paper's map (``tunnel``) plus three moving convex obstacles crossing the route.

    A 3 m square going up and down between the tunnel exit and the C-shape (x = 70,
    y -14..14, 1.2 m/s), a pentagon of radius 2.5 going up and down between the C-shape
    and the hexagon (x = 98.5, y -15..10, 1 m/s), and a triangle of radius 1.5 circling
    (127, 0) at radius 5 before the target (1 m/s). ``rng`` is unused (fixed motions).
    """
    base = tunnel(n_agents, config)
    movers = (
        MovingObstacle.line(_regular(4, 1.5 * math.sqrt(2.0), math.pi / 4), (70.0, -14.0), (70.0, 14.0),
                            speed=1.2, phase=0.25),
        MovingObstacle.line(_regular(5, 2.5, math.pi / 2), (98.5, -15.0), (98.5, 10.0), speed=1.0, phase=0.6),
        MovingObstacle.circle(_regular(3, 1.5), (127.0, 0.0), 5.0, speed=1.0, phase=0.0),
    )
    return Scenario.from_polygons("moving", base.obstacles, base.start_low, base.start_high, base.target,
                                  base.target_radius, kinds=base.obstacle_kinds, bounds=base.bounds,
                                  moving=movers)


def channel(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """The paper's map (``tunnel``) with a flow channel across the route: a 10 m wide strip
    between the tunnel exit and the C-shape (centred on x = 70) where the air flows towards
    +y at 1 m/s (half of ``v_max``). ``rng`` is unused (fixed layout)."""
    return tunnel(n_agents, config).with_flows(
        FlowChannel(point=(70.0, 0.0), angle=math.pi / 2, half_width=5.0, speed=1.0), name="channel")


for _fixed in (tunnel, open_field, moving, channel):
    _fixed.fixed_layout = True  # their layout ignores the generator: resolve_layouts builds it once
