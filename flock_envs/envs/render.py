"""Pillow rendering of a scenario and its swarm, shared by every face.

The static scene (arena, obstacles, start region, target) is drawn once per
:class:`Renderer`; each frame copies it and stamps the robots and their trails with
numpy fancy indexing, so drawing costs no Python loop over robots.

Colours: obstacles grey, target green disc, start region blue outline, robots
blue (flying), red (dead), green (arrived); trails are a lighter tint of the robot
colour.
"""

from __future__ import annotations

import math

import os
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

from ..fileio import atomic_write
from ..params import check_int
from ..params import SimConfig
from ..scenarios import ScenarioSpec, resolve_scenario

BACKGROUND = (255, 255, 255)
OBSTACLE_FILL = (150, 150, 150)
OBSTACLE_EDGE = (90, 90, 90)
FLOW_FILL = (214, 232, 248)  # a flow channel (FlowChannel): pale blue
MOVING_FILL = (230, 150, 60)
TARGET_FILL = (200, 240, 200)
TARGET_EDGE = (40, 160, 40)
START_EDGE = (120, 140, 220)
#: Robot colours by status, row index = :data:`FLYING`, :data:`DEAD`, :data:`ARRIVED`.
ROBOT_COLOURS = np.array([(30, 80, 220), (220, 30, 30), (20, 160, 20)], dtype=np.uint8)
FLYING, DEAD, ARRIVED = 0, 1, 2
#: Trails are the robot colour blended this far towards white.
TRAIL_TINT = 0.55
_TRAIL_COLOURS = (ROBOT_COLOURS + TRAIL_TINT * (255.0 - ROBOT_COLOURS)).astype(np.uint8)
#: Longest trail segment drawn, in pixels (a longer jump is sampled this coarsely).
_MAX_SEGMENT_SAMPLES = 64
#: Widest frame, in pixels (a tunnel frame is then about 8192 x 3000 x 3 bytes, 74 MB).
MAX_WIDTH = 8192
#: Longest trail, in steps.
MAX_TRAIL = 1000
#: Largest set of frames :func:`check_frames_memory` allows, in bytes.
MAX_FRAMES_BYTES = 2 * 1024**3


def _disk_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel offsets (dy, dx) of a filled disc of ``radius`` pixels."""
    r = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    inside = dy * dy + dx * dx <= radius * radius + radius  # "+ radius" rounds the rim nicely
    return dy[inside], dx[inside]


class Renderer:
    """Draws frames of one scenario.

    Args:
        scenario: the arena to draw (a Scenario, or a name / builder resolved with
            ``n_agents`` and ``config``, layout seed 0); its ``bounds`` fix the
            world-to-pixel transform.
        width: image width in pixels (16 .. :data:`MAX_WIDTH`); the height follows the
            arena's aspect ratio (at most ``4 * MAX_WIDTH``).
        trail: how many past positions :meth:`frame_at` / :meth:`frames_from_trajectory`
            draw behind each robot (0 .. :data:`MAX_TRAIL`; 0: no trails).
        dot_radius: robot dot radius in pixels (0 .. 100).
        n_agents, config: what a name or builder is resolved with (default 20 robots, ``SimConfig()``);
            ``config.dt`` also times the moving obstacles of a recorded trajectory.
    """

    def __init__(self, scenario: ScenarioSpec, width: int = 720, trail: int = 20, dot_radius: int = 2,
                 *, n_agents: int = 20, config: SimConfig | None = None):
        self.width = check_int("width (pixels)", width, 16, MAX_WIDTH)
        trail = check_int("trail", trail, 0, MAX_TRAIL)
        dot_radius = check_int("dot_radius", dot_radius, 0, 100)
        config = SimConfig() if config is None else config
        self.scenario = resolve_scenario(scenario, n_agents, config)
        self.dt = config.dt
        xmin, ymin, xmax, ymax = self.scenario.bounds
        self.scale = self.width / (xmax - xmin)  # pixels per metre
        self.height = max(16, int(round((ymax - ymin) * self.scale)))
        if self.height > 4 * MAX_WIDTH:
            raise ValueError(f"a {self.width} pixels wide frame of this arena would be {self.height} pixels high "
                             f"(at most {4 * MAX_WIDTH}); pass a smaller width")
        self.trail = int(trail)
        self._origin = np.array([xmin, ymax])
        self._dot = _disk_offsets(int(dot_radius))
        self._background = self._draw_background()

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(H, W, 3)`` of every frame."""
        return (self.height, self.width, 3)

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """World coordinates ``(..., 2)`` in metres -> float pixel coordinates ``(..., 2)`` as (col, row)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self._origin[0]) * self.scale,
                         (self._origin[1] - xy[..., 1]) * self.scale], axis=-1)

    def _draw_background(self) -> np.ndarray:
        sc = self.scenario
        img = Image.new("RGB", (self.width, self.height), BACKGROUND)
        draw = ImageDraw.Draw(img)
        lo, hi = self.to_pixels(sc.start_low), self.to_pixels(sc.start_high)
        draw.rectangle([lo[0], hi[1], hi[0], lo[1]], outline=START_EDGE, width=1)
        centre = self.to_pixels(sc.target)
        r = sc.target_radius * self.scale
        draw.ellipse([centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r],
                     fill=TARGET_FILL, outline=TARGET_EDGE, width=2)
        xmin, ymin, xmax, ymax = sc.bounds
        reach = 2.0 * math.hypot(xmax - xmin, ymax - ymin)  # a strip longer than the arena, clipped
        for ch in sc.flows:
            px, py, ux, uy, half, _ = ch.params
            corners = np.array([[px - reach * ux - half * uy, py - reach * uy + half * ux],
                                [px + reach * ux - half * uy, py + reach * uy + half * ux],
                                [px + reach * ux + half * uy, py + reach * uy - half * ux],
                                [px - reach * ux + half * uy, py - reach * uy - half * ux]])
            draw.polygon([tuple(p) for p in self.to_pixels(corners)], fill=FLOW_FILL)
        for poly in sc.obstacles:  # a handful of polygons, not a hot loop
            draw.polygon([tuple(p) for p in self.to_pixels(poly)], fill=OBSTACLE_FILL, outline=OBSTACLE_EDGE)
        return np.asarray(img, dtype=np.uint8).copy()

    def _stamp(self, img: np.ndarray, cols: np.ndarray, rows: np.ndarray, colours: np.ndarray) -> None:
        """Paint pixels ``(rows, cols)`` (int arrays, any length) with ``colours (len, 3)``, clipped to the image."""
        keep = (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)
        img[rows[keep], cols[keep]] = colours[keep]

    @staticmethod
    def status(alive: np.ndarray, arrived: np.ndarray) -> np.ndarray:
        """Per-robot status index (:data:`FLYING`, :data:`DEAD`, :data:`ARRIVED`)."""
        alive = np.asarray(alive, dtype=bool)
        arrived = np.asarray(arrived, dtype=bool)
        return np.where(arrived, ARRIVED, np.where(alive, FLYING, DEAD))

    def _draw_moving(self, img: np.ndarray, time: float) -> np.ndarray:
        """``img`` with the scenario's moving obstacles drawn where they are at ``time`` (s)."""
        canvas = Image.fromarray(img)
        draw = ImageDraw.Draw(canvas)
        for m in self.scenario.moving:  # a handful of polygons, not a hot loop
            draw.polygon([tuple(p) for p in self.to_pixels(m.polygon_at(time))], fill=MOVING_FILL,
                         outline=OBSTACLE_EDGE)
        return np.asarray(canvas, dtype=np.uint8).copy()

    def frame(self, pos: np.ndarray, alive: np.ndarray, arrived: np.ndarray,
              trail: Sequence[np.ndarray] | None = None, time: float = 0.0) -> np.ndarray:
        """One RGB frame of the swarm.

        Args:
            pos: ``(N, 2)`` robot positions, metres.
            alive: ``(N,)`` bool.
            arrived: ``(N,)`` bool.
            trail: past positions, oldest first, each ``(N, 2)``; consecutive entries
                are joined by thin lines ending at ``pos``.
            time: the simulated time (s): where the moving obstacles are drawn.

        Returns:
            ``(H, W, 3)`` uint8 image.
        """
        pos = np.asarray(pos, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise ValueError(f"pos must have shape (N, 2), got {pos.shape}")
        n = pos.shape[0]
        alive = np.asarray(alive, dtype=bool)
        arrived = np.asarray(arrived, dtype=bool)
        if alive.shape != (n,) or arrived.shape != (n,):
            raise ValueError(f"alive and arrived must have shape ({n},), got {alive.shape} and {arrived.shape}")
        if not np.isfinite(pos).all():
            raise ValueError("pos contains non-finite values")
        status = self.status(alive, arrived)
        img = self._draw_moving(self._background, time) if self.scenario.moving else self._background.copy()
        if trail is not None and len(trail) > 0:
            self._draw_trails(img, [*trail, pos], status)
        px = np.rint(self.to_pixels(pos)).astype(np.int64)  # (N, 2) (col, row)
        dy, dx = self._dot
        # Dead robots first so flying ones stay visible on top: later writes win.
        order = np.argsort(status != DEAD, kind="stable")
        cols = (px[order, 0, None] + dx[None, :]).ravel()
        rows = (px[order, 1, None] + dy[None, :]).ravel()
        colours = np.repeat(ROBOT_COLOURS[status[order]], dx.size, axis=0)
        self._stamp(img, cols, rows, colours)
        return img

    def _draw_trails(self, img: np.ndarray, points: list[np.ndarray], status: np.ndarray) -> None:
        """Thin polylines through ``points`` (each ``(N, 2)``), all robots and segments at once."""
        pts = self.to_pixels(np.stack([np.asarray(p, dtype=np.float64) for p in points]))  # (L, N, 2)
        if pts.shape[1:] != (status.size, 2):
            raise ValueError(f"every trail entry must have shape ({status.size}, 2), got {pts.shape[1:]}")
        a, b = pts[:-1], pts[1:]  # (L-1, N, 2) segment ends
        length = np.abs(b - a).max(axis=-1)  # Chebyshev length: one sample per pixel step
        samples = int(min(max(np.ceil(length.max(initial=0.0)), 1), _MAX_SEGMENT_SAMPLES)) + 1
        t = np.linspace(0.0, 1.0, samples)[:, None, None, None]
        line = np.rint(a[None] + t * (b - a)[None]).astype(np.int64)  # (S, L-1, N, 2)
        colours = np.broadcast_to(_TRAIL_COLOURS[status], line.shape[:-1] + (3,)).reshape(-1, 3)
        self._stamp(img, line[..., 0].ravel(), line[..., 1].ravel(), colours)

    def check_frames_memory(self, n_frames: int) -> int:
        """The bytes of ``n_frames`` frames; a MemoryError saying so above :data:`MAX_FRAMES_BYTES`."""
        nbytes = int(n_frames) * self.height * self.width * 3
        if nbytes > MAX_FRAMES_BYTES:
            raise MemoryError(f"{n_frames} frames of {self.width} x {self.height} pixels would take "
                              f"{nbytes / 1024**3:.1f} GiB (at most {MAX_FRAMES_BYTES / 1024**3:.0f} GiB); "
                              f"draw fewer frames or a smaller width")
        return nbytes

    def frame_at(self, trajectory: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], k: int,
                 b: int = 0) -> np.ndarray:
        """Frame of step ``k`` of batch member ``b`` of a recorded trajectory, with its trail."""
        T = len(trajectory)
        if T == 0:
            raise ValueError("trajectory is empty (was it recorded? pass record_trajectory=True)")
        if not -T <= k < T:
            raise ValueError(f"step k={k} is outside the trajectory of {T} steps")
        k %= T
        batch = trajectory[0][0].shape[0]
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)) or not 0 <= b < batch:  # names b=...
            raise ValueError(f"batch index b={b!r} is outside [0, {batch})")
        pos, alive, arrived = trajectory[k]
        past = [trajectory[j][0][b] for j in range(max(0, k - self.trail), k)]
        return self.frame(pos[b], alive[b], arrived[b], trail=past, time=k * self.dt)

    def frames_from_trajectory(self, trajectory: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
                               b: int = 0, every: int = 1) -> list[np.ndarray]:
        """Frames of batch member ``b`` of ``Simulator.trajectory`` / ``Evaluation.trajectory``.

        Args:
            trajectory: per step ``(pos (B, N, 2), alive (B, N), arrived (B, N))``.
            b: which episode of the batch to draw.
            every: draw every ``every``-th step; the final step is always included.

        Returns:
            A list of ``(H, W, 3)`` uint8 frames.
        """
        steps = list(range(0, len(trajectory), check_int("every", every, 1)))
        if steps and steps[-1] != len(trajectory) - 1:
            steps.append(len(trajectory) - 1)
        if not steps:
            raise ValueError("trajectory is empty (was it recorded? pass record_trajectory=True)")
        self.check_frames_memory(len(steps))
        return [self.frame_at(trajectory, k, b) for k in steps]


def write_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float = 20) -> str:
    """Write ``frames`` (each ``(H, W, 3)`` uint8) as a looping GIF, atomically.

    Args:
        frames: at least one frame, all of the same shape.
        path: output file.
        fps: frames per second (> 0).

    Returns:
        The path written, as a string.
    """
    if not frames:
        raise ValueError("write_gif needs at least one frame, got none")
    if not (isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps <= 100):
        raise ValueError(f"fps must be a number in (0, 100], got {fps!r}")
    shape = np.shape(frames[0])
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"frames must have shape (H, W, 3), got {shape}")
    for i, f in enumerate(frames):
        if np.shape(f) != shape:
            raise ValueError(f"frame {i} has shape {np.shape(f)}, expected {shape}")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    duration = max(1, int(round(1000.0 / fps)))
    atomic_write(path, lambda tmp: images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                                                  duration=duration, loop=0, optimize=True))
    return os.fspath(path)


#: Backends that cannot open a window; :class:`HumanViewer` only draws off-screen there.
_NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}


class HumanViewer:
    """A matplotlib window showing frames as they come (``render_mode="human"``).

    Under a non-interactive backend (``MPLBACKEND=Agg``, CI) it draws off-screen and
    never blocks.

    Args:
        title: window title.
        fps: display rate; :meth:`show` pauses ``1 / fps`` s on interactive backends.
    """

    def __init__(self, title: str = "flock_envs", fps: float = 20):
        self.title = title
        self.fps = float(fps)
        self._fig = None
        self._image = None

    def show(self, frame: np.ndarray) -> None:
        """Display one ``(H, W, 3)`` frame, opening the window on first use."""
        import matplotlib.pyplot as plt  # lazy: rendering is optional

        if self._fig is None or not plt.fignum_exists(self._fig.number):
            plt.ion()
            self._fig, ax = plt.subplots(num=self.title)
            ax.set_axis_off()
            self._fig.tight_layout(pad=0)
            self._image = ax.imshow(frame)
        else:
            self._image.set_data(frame)
        if plt.get_backend().lower() in _NON_INTERACTIVE:
            self._fig.canvas.draw()
        else:
            plt.pause(1.0 / self.fps)

    def close(self) -> None:
        """Close the window (safe to call twice)."""
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None
            self._image = None
