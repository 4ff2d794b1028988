"""Scenarios as data: obstacles, start region, target; spawning from a Generator.

The paper's test scenery (Sec. V) has three elements on the way from start to
target: a tunnel obstacle, a non-convex obstacle and a convex obstacle. The
``tunnel`` scenario lays them out left to right; its start region grows with the
number of robots so that any swarm size spawns at the configured density.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .geometry import EdgeGrid, Segments, as_polygon, segments_of
from .params import SimConfig


@dataclass(frozen=True)
class Scenario:
    """A 2-D arena. Lengths in metres."""

    name: str
    obstacles: tuple[np.ndarray, ...]  # each (V, 2): polygon vertices, counter-clockwise
    obstacle_kinds: tuple[str, ...]  # one label per obstacle ("wall", "tunnel", "non_convex", "convex")
    start_low: np.ndarray  # (2,) lower-left corner of the start rectangle
    start_high: np.ndarray  # (2,) upper-right corner of the start rectangle
    target: np.ndarray  # (2,) centre of the circular target area
    target_radius: float
    bounds: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) for rendering
    segments: Segments  # all obstacle edges, flattened for the kernels
    _grids: dict = field(default_factory=dict, compare=False, repr=False)  # reach -> EdgeGrid

    def edge_grid(self, reach: float) -> EdgeGrid:
        """The edges near each cell of the arena, for queries of radius ``reach`` (built once)."""
        if reach not in self._grids:
            self._grids[reach] = EdgeGrid.build(self.segments, reach)
        return self._grids[reach]

    def spawn(self, n_agents: int, config: SimConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Random start positions with minimum spacing, and initial velocities.

        A jittered lattice: the start rectangle is cut into square cells no smaller than
        ``spawn_spacing``; ``n_agents`` distinct cells are drawn and each robot is placed
        uniformly in its cell shrunk by ``spawn_spacing / 2`` on every side, so any two
        robots are at least ``spawn_spacing`` apart.

        Returns:
            pos ``(N, 2)`` and vel ``(N, 2)`` float64 arrays.
        """
        size = self.start_high - self.start_low
        cell = max(config.spawn_spacing, 1e-9, math.sqrt(1.0 / config.spawn_density))
        nx = max(1, int(size[0] // cell))
        ny = max(1, int(size[1] // cell))
        if nx * ny < n_agents:
            raise ValueError(
                f"start region of scenario {self.name!r} holds {nx * ny} robots at spacing "
                f"{cell:.3g} m, asked for n_agents={n_agents}")
        cells = rng.choice(nx * ny, size=n_agents, replace=False)
        cx, cy = cells % nx, cells // nx
        margin = min(config.spawn_spacing / 2.0, cell / 2.0)
        jitter = rng.uniform(margin, cell - margin, size=(n_agents, 2)) if cell > 2 * margin \
            else np.full((n_agents, 2), cell / 2.0)
        pos = self.start_low + np.stack([cx, cy], axis=1) * cell + jitter
        angle = rng.uniform(-math.pi, math.pi, size=n_agents)
        vel = config.initial_speed * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        return pos, vel


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return as_polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def tunnel(n_agents: int, config: SimConfig) -> Scenario:
    """The paper's test scenery: tunnel, non-convex pocket, convex obstacle, target.

    Left to right (metres): the start region (its right edge at x = 25, growing to the
    left with the swarm), a tunnel through a wall that spans the arena: a funnel from a
    24 m wide mouth at x = 35 narrowing to a 6 m wide, 15 m long corridor (x 45-60), a
    C-shaped obstacle (x 80-92, y -3..17) whose 8 m deep pocket (y 1..13) opens towards
    the incoming swarm, a convex hexagon of radius 7 centred at
    (112, 0), and the circular target of radius 6 centred at (140, 0).
    """
    area = n_agents / config.spawn_density * 1.5  # 1/3 of the lattice cells stay free
    cell = max(config.spawn_spacing, math.sqrt(1.0 / config.spawn_density))
    height = min(max(math.sqrt(area), 10.0), 40.0)
    height = max(height, cell)
    width = max(area / height, 8.0)
    # Enough whole cells for n_agents (the lattice floors the sizes).
    while (int(width // cell)) * (int(height // cell)) < n_agents:
        width += cell
    start_high = np.array([25.0, height / 2.0])
    start_low = np.array([25.0 - width, -height / 2.0])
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
    return Scenario(
        name="tunnel",
        obstacles=tuple(obstacles),
        obstacle_kinds=kinds,
        start_low=start_low,
        start_high=start_high,
        target=np.array([140.0, 0.0]),
        target_radius=6.0,
        bounds=(x_left - t, -half_h - t, x_right + t, half_h + t),
        segments=segments_of(obstacles),
    )


def open_field(n_agents: int, config: SimConfig) -> Scenario:
    """No obstacles but the arena walls: a control scenario for pure flocking."""
    base = tunnel(n_agents, config)
    walls = base.obstacles[:4]
    return Scenario(name="open", obstacles=walls, obstacle_kinds=base.obstacle_kinds[:4],
                    start_low=base.start_low, start_high=base.start_high, target=base.target,
                    target_radius=base.target_radius, bounds=base.bounds, segments=segments_of(list(walls)))


#: Registered scenario builders: ``name -> f(n_agents, config) -> Scenario``.
SCENARIOS: dict[str, Callable[[int, SimConfig], Scenario]] = {"tunnel": tunnel, "open": open_field}


def make_scenario(name: str, n_agents: int, config: SimConfig) -> Scenario:
    """Build a registered scenario; unknown names and bad sizes raise ``ValueError``."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; available: {sorted(SCENARIOS)}")
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)):
        raise TypeError(f"n_agents must be an int, got {n_agents!r}")
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    return SCENARIOS[name](int(n_agents), config)
