"""Rendering: the Pillow renderer, GIF writing, and both parameter envs' render modes."""

from __future__ import annotations

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import flock_envs
from flock_envs.envs.render import (ARRIVED, DEAD, FLYING, ROBOT_COLOURS, HumanViewer, Renderer,
                                    write_gif)
from flock_envs.params import SimConfig
from flock_envs.scenarios import make_scenario

gym.register_envs(flock_envs)


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(make_scenario("tunnel", 10, SimConfig()), width=400, trail=5)


def colour_count(img: np.ndarray, colour) -> int:
    return int((img == np.asarray(colour, dtype=np.uint8)).all(axis=-1).sum())


def test_frame_shape_follows_the_arena(renderer):
    xmin, ymin, xmax, ymax = renderer.scenario.bounds
    frame = renderer.frame(np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, bool))
    assert frame.dtype == np.uint8 and frame.shape == renderer.shape
    assert frame.shape[1] == 400
    assert frame.shape[0] == round(400 * (ymax - ymin) / (xmax - xmin))


def test_robots_are_drawn_where_they_are_in_their_status_colour(renderer):
    sc = renderer.scenario
    pos = np.array([(sc.start_low + sc.start_high) / 2.0, [30.0, 10.0], sc.target])
    alive = np.array([True, False, True])
    arrived = np.array([False, False, True])
    empty = renderer.frame(np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, bool))
    frame = renderer.frame(pos, alive, arrived)
    for p, status in zip(pos, (FLYING, DEAD, ARRIVED)):
        col, row = np.rint(renderer.to_pixels(p)).astype(int)
        assert tuple(frame[row, col]) == tuple(ROBOT_COLOURS[status])
        assert colour_count(empty, ROBOT_COLOURS[status]) == 0
        assert colour_count(frame, ROBOT_COLOURS[status]) >= 5  # a dot, not a pixel
    # Everything away from the robots is the untouched scene.
    changed = (frame != empty).any(axis=-1)
    assert 0 < changed.sum() < 100


def test_trails_join_past_positions(renderer):
    pos = np.array([[30.0, 0.0]])
    trail = [np.array([[20.0, 0.0]]), np.array([[25.0, 0.0]])]
    alive, arrived = np.array([True]), np.array([False])
    plain = renderer.frame(pos, alive, arrived)
    with_trail = renderer.frame(pos, alive, arrived, trail=trail)
    c0, row = np.rint(renderer.to_pixels([20.0, 0.0])).astype(int)
    c1, _ = np.rint(renderer.to_pixels([29.0, 0.0])).astype(int)
    line = with_trail[row, c0:c1]
    assert (line != plain[row, c0:c1]).any(axis=-1).all()  # an unbroken line to the robot


def test_frame_rejects_bad_input(renderer):
    with pytest.raises(ValueError, match="shape"):
        renderer.frame(np.zeros((3, 3)), np.ones(3, bool), np.zeros(3, bool))
    with pytest.raises(ValueError, match="alive"):
        renderer.frame(np.zeros((3, 2)), np.ones(2, bool), np.zeros(3, bool))
    with pytest.raises(ValueError, match="non-finite"):
        renderer.frame(np.full((1, 2), np.nan), np.ones(1, bool), np.zeros(1, bool))
    with pytest.raises(ValueError, match="width"):
        Renderer(renderer.scenario, width=3)


@pytest.fixture(scope="module")
def evaluation():
    return flock_envs.evaluate(np.stack([flock_envs.BREAM, np.full(20, 0.3)]), n_agents=10,
                               seeds=[1], time_limit=20, record_trajectory=True)


def test_frames_from_trajectory_and_gif(tmp_path, renderer, evaluation):
    frames = renderer.frames_from_trajectory(evaluation.trajectory, b=1, every=10)
    steps = len(evaluation.trajectory)
    assert len(frames) == len(range(0, steps, 10)) + (0 if (steps - 1) % 10 == 0 else 1)
    assert not np.array_equal(frames[0], frames[-1])
    last = renderer.frame_at(evaluation.trajectory, -1, 1)
    np.testing.assert_array_equal(frames[-1], last)
    path = write_gif(frames, tmp_path / "sub" / "swarm.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.format == "GIF"
        assert gif.size == (renderer.width, renderer.height)
        assert gif.n_frames >= 2
        assert gif.info.get("loop") == 0
        gif.seek(gif.n_frames - 1)
        final = np.asarray(gif.convert("RGB"))
    assert colour_count(final, ROBOT_COLOURS[FLYING]) + colour_count(final, ROBOT_COLOURS[DEAD]) \
        + colour_count(final, ROBOT_COLOURS[ARRIVED]) > 0


def test_trajectory_and_gif_bad_input(tmp_path, renderer, evaluation):
    with pytest.raises(ValueError, match="b=2"):
        renderer.frames_from_trajectory(evaluation.trajectory, b=2)
    with pytest.raises(ValueError, match="every"):
        renderer.frames_from_trajectory(evaluation.trajectory, every=0)
    with pytest.raises(ValueError, match="empty"):
        renderer.frames_from_trajectory([])
    with pytest.raises(ValueError, match="at least one frame"):
        write_gif([], tmp_path / "x.gif")
    frame = renderer.frame(np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, bool))
    with pytest.raises(ValueError, match="fps"):
        write_gif([frame], tmp_path / "x.gif", fps=0)
    with pytest.raises(ValueError, match="frame 1"):
        write_gif([frame, frame[:10]], tmp_path / "x.gif")
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_env_rgb_array_render():
    env = gym.make("GFlock-Tunnel-v0", n_agents=6, time_limit=10, render_mode="rgb_array")
    env.reset(seed=2)
    start = env.render()
    assert start.dtype == np.uint8 and start.ndim == 3 and start.shape[2] == 3
    assert colour_count(start, ROBOT_COLOURS[FLYING]) > 0  # the start layout, before flying
    env.step(flock_envs.BREAM.astype(np.float32))
    end = env.render()
    assert end.shape == start.shape
    assert not np.array_equal(start, end)
    assert sum(colour_count(end, c) for c in ROBOT_COLOURS) > 0
    env.close()


def test_vector_env_render_gives_one_frame_per_sub_env():
    envs = gym.make_vec("GFlock-Tunnel-v0", num_envs=2, n_agents=4, time_limit=10, render_mode="rgb_array")
    envs.reset(seed=0)
    envs.step(np.stack([flock_envs.BREAM, np.full(20, 0.1)]).astype(np.float32))
    frames = envs.render()
    assert isinstance(frames, tuple) and len(frames) == 2
    assert frames[0].shape == frames[1].shape and frames[0].dtype == np.uint8
    assert not np.array_equal(frames[0], frames[1])
    envs.close()


def test_human_mode_is_harmless_headless():
    env = gym.make("GFlock-Tunnel-v0", n_agents=3, time_limit=5, render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    env.step(flock_envs.BREAM.astype(np.float32))
    env.close()
    viewer = HumanViewer()
    viewer.show(np.zeros((20, 30, 3), np.uint8))
    viewer.show(np.full((20, 30, 3), 255, np.uint8))
    viewer.close()
    viewer.close()
