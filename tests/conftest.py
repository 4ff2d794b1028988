import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# pytest -n 2 already keeps both cores busy: one numba thread per worker avoids oversubscription.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
import pytest

from flock_envs.geometry import as_polygon, segments_of
from flock_envs.params import SimConfig
from flock_envs.scenarios import Scenario


def make_test_scenario(obstacles, target=(100.0, 0.0), target_radius=2.0):
    """A hand-made arena: given polygons, target far away unless told otherwise."""
    polys = tuple(as_polygon(p) for p in obstacles)
    return Scenario(name="test", obstacles=polys, obstacle_kinds=tuple("test" for _ in polys),
                    start_low=np.array([-5.0, -5.0]), start_high=np.array([5.0, 5.0]),
                    target=np.array(target, dtype=float), target_radius=target_radius,
                    bounds=(-20.0, -20.0, 120.0, 20.0), segments=segments_of(list(polys)))


def rect(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def alive_robots_are_in_free_space(sim):
    """No robot in the flock is outside the arena, inside an obstacle or within robot_radius of an edge."""
    from flock_envs.geometry import inside_polygon, nearest_on_segments
    s = sim.state
    for b, sc in enumerate(sim.layouts):
        p = s.pos[b, s.active[b]]
        if not len(p):
            continue
        xmin, ymin, xmax, ymax = sc.bounds
        assert ((p[:, 0] > xmin) & (p[:, 0] < xmax) & (p[:, 1] > ymin) & (p[:, 1] < ymax)).all()
        for poly in sc.obstacles:
            assert not inside_polygon(p, poly).any()
        seg = sc.segments
        d = np.linalg.norm(nearest_on_segments(p, seg.a, seg.b) - p[:, None, :], axis=-1)
        assert d.min() >= sim.config.robot_radius - 1e-9


@pytest.fixture
def config():
    # Round radii so the hand computations stay readable.
    # The R3 context model (blocked_lookahead = 0): its contexts are computed by hand in the tests;
    # the line-of-sight model has its own in tests/test_contexts.py.
    return SimConfig(r_repulsion=2.0, r_alignment=4.0, r_attraction=8.0, r_obstacle=4.0,
                     r_near_target=15.0, blocked_lookahead=0.0)


ROOT = Path(__file__).resolve().parents[1]


def kill_after_lines(cmd: list[str], out: Path, *, after_lines: int = 2, env: dict | None = None,
                     on_kill=None) -> None:
    """Start ``cmd``, SIGKILL it once ``OUT/history.jsonl`` holds ``after_lines`` lines, check it
    died before finishing (no ``best_rules.json``). ``on_kill(proc)`` runs just before the kill."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    history = out / "history.jsonl"
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if history.exists() and history.read_text().count("\n") >= after_lines:
            if on_kill is not None:
                on_kill(proc)
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    assert not (out / "best_rules.json").exists()


def kill_then_resume(flags: list[str], out: Path, *, after_lines: int = 2, on_kill=None,
                     resume_flags: list[str] = ()) -> subprocess.CompletedProcess:
    """Run ``gflock optimize FLAGS --out OUT``, SIGKILL it once its history holds ``after_lines``
    generations, check it died before finishing, then ``--resume`` it; returns the resume's result."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    gflock = [sys.executable, "-m", "optimizers.cli", "optimize"]
    kill_after_lines([*gflock, *flags, "--out", str(out)], out, after_lines=after_lines, on_kill=on_kill)
    done = subprocess.run([*gflock, "--resume", str(out), "--no-progress", *resume_flags], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done


def run_pettingzoo_checkers(**kwargs) -> None:
    """PettingZoo's ``parallel_api_test`` (warnings are errors), ``parallel_seed_test`` and
    ``render_test`` on ``GFlockParallelEnv(**kwargs)``."""
    import warnings

    from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test
    from pettingzoo.utils import parallel_to_aec

    from flock_envs.envs.parallel_env import GFlockParallelEnv

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(GFlockParallelEnv(**kwargs), num_cycles=200)
    parallel_seed_test(lambda: GFlockParallelEnv(**kwargs), num_cycles=30)
    render_test(lambda render_mode=None: parallel_to_aec(GFlockParallelEnv(render_mode=render_mode, **kwargs)))


def brake_twin_case(model, scenario, seed, **config):
    """A braking model's kernel and its numpy twin (``models.brake_reference``) on one busy state:
    three vectors drawn in the model's box (speed caps 0.3-1), 30 robots pushed into the walls,
    every seventh inactive; ``config``: SimConfig fields. Returns ``(kernel dv, twin dv, active,
    simulator, sensing, weights, extra)``."""
    from flock_envs.dynamics import Simulator
    from flock_envs.models import CAP_FIRST, brake_reference
    from flock_envs.params import N_WEIGHTS
    from flock_envs.realism import episode_keys
    from flock_envs.scenarios import resolve_scenario
    from flock_envs.state import SwarmState

    rng = np.random.default_rng(seed)
    vectors = np.array([model.low + rng.uniform(size=model.dim) * (model.high - model.low) for _ in range(3)])
    vectors[:, N_WEIGHTS + CAP_FIRST:N_WEIGHTS + CAP_FIRST + 4] = rng.uniform(0.3, 1.0, (3, 4))
    cfg = SimConfig.from_kwargs(**config)
    layout = resolve_scenario(scenario, 30, cfg, np.random.default_rng(5))
    state = SwarmState.initial(np.stack([layout.spawn(30, cfg, np.random.default_rng(s))[0] for s in range(3)]),
                               rng.uniform(-2, 2, (3, 30, 2)), episode_keys([np.random.default_rng(s) for s in range(3)]))
    state.pos[:] += rng.normal(0, 3.0, state.pos.shape) + np.array([20.0, 0.0])  # into the tunnel's walls
    state.alive[:, ::7] = False
    sim = Simulator(layout, cfg, state)
    sens = sim.sensing()
    w, x = model.split(vectors)
    got = model.velocity_change(sim, sens, w, x)
    la = sim.layout_arrays()
    want = brake_reference(w, x, state.pos, state.vel, state.active, sens.context, sens.features,
                           la.seg_a, la.seg_b, la.normal, la.seg_poly, cfg)
    return got, want, state.active, sim, sens, w, x
