"""Memory follows what an episode keeps: growing series (bit-identical), a limit with clear errors."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import flock_envs.dynamics as dynamics
from flock_envs import BREAM, evaluate
from flock_envs.dynamics import SERIES_CHUNK, Simulator
from flock_envs.evaluate import spawn_batch
from flock_envs.params import MEMORY_LIMIT_ENV, MemoryLimitError, SimConfig, memory_limit
from flock_envs.scenarios import resolve_layouts

W = np.vstack([BREAM, np.random.default_rng(3).uniform(0, 1, (2, 20))])


def flown(**kw):
    ev = evaluate(W, n_agents=6, seeds=[0, 1], return_series=True, time_limit=40.0, **kw)
    return ev.per_seed, ev.series, ev.final_state


def assert_same(a, b) -> None:
    (ma, sa, fa), (mb, sb, fb) = a, b
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k])
    assert sa.length == sb.length
    for x, y in zip(sa.columns(), sb.columns()):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(fa.pos, fb.pos)
    np.testing.assert_array_equal(fa.death_time, fb.death_time)


def test_growing_series_change_no_number(monkeypatch):
    whole = flown()  # 200 steps: one chunk
    assert whole[1].length > 20
    monkeypatch.setattr(dynamics, "SERIES_CHUNK", 3)  # grown many times, in the run loop
    assert_same(flown(), whole)


def test_python_steps_grow_the_series_too(monkeypatch):
    monkeypatch.setattr(dynamics, "SERIES_CHUNK", 2)
    cfg = SimConfig(time_limit=4.0)
    layouts = resolve_layouts("tunnel", 5, cfg, [0])
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 5, cfg, [0]))
    assert sim.series.capacity == 3
    for _ in range(cfg.max_steps):
        sim.step(weights=BREAM[None])
    assert sim.series.length == cfg.max_steps + 1 and sim.series.capacity == cfg.max_steps + 1
    monkeypatch.setattr(dynamics, "SERIES_CHUNK", SERIES_CHUNK)
    ref = Simulator(layouts, cfg, spawn_batch(layouts, 5, cfg, [0]))
    ref.run(BREAM[None])
    for x, y in zip(sim.series.view().columns(), ref.series.view().columns()):
        np.testing.assert_array_equal(x, y)


def test_a_long_time_limit_allocates_nothing_up_front():
    cfg = SimConfig(time_limit=1e5, dt=0.1)  # 10**6 steps: 56 MB of series per episode if preallocated
    layouts = resolve_layouts("tunnel", 3, cfg, list(range(64)))
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 3, cfg, list(range(64))))
    assert sim.series.capacity == SERIES_CHUNK + 1
    assert sum(a.nbytes for a in sim.series.columns()) < 4e6  # not 64 x 56 MB


def test_requests_above_the_limit_fail_at_once_naming_the_memory(monkeypatch):
    with pytest.raises(ValueError, match=r"steps exceeds the maximum.*would need up to 5.22 GiB"):
        evaluate(BREAM, n_agents=1, time_limit=1e5, dt=1e-3)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "1M")
    assert memory_limit() == 2**20
    # 1001 steps x 100 robots x (2 floats + 2 flags) = 1.72 MiB, plus the state and series
    with pytest.raises(MemoryLimitError, match=r"trajectory of 1 weight vector\(s\) x 1 seed\(s\) x 100 robot\(s\)"
                                               r".*would need 1.8\d MiB .*above the memory limit of 1 MiB"):
        evaluate(BREAM, n_agents=100, record_trajectory=True)
    with pytest.raises(MemoryError, match="FLOCK_ENVS_MEMORY_LIMIT"):  # a MemoryError and a ValueError
        evaluate(np.tile(BREAM, (40, 1)), n_agents=100, seeds=3)
    evaluate(BREAM, n_agents=100)  # the same swarm without the trajectory fits
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "lots")
    with pytest.raises(ValueError, match="FLOCK_ENVS_MEMORY_LIMIT = 'lots' is not a memory size"):
        memory_limit()
    monkeypatch.delenv(MEMORY_LIMIT_ENV)
    monkeypatch.setattr("flock_envs.params.MEMORY_LIMIT_BYTES", 10**9)
    assert memory_limit() == 10**9


def test_series_that_outgrow_the_limit_stop_with_the_estimate(monkeypatch):
    monkeypatch.setattr(dynamics, "SERIES_CHUNK", 4)
    cfg = SimConfig(time_limit=1e5, dt=0.1)
    layouts = resolve_layouts("tunnel", 2, cfg, [0])
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "4K")  # the state and 5 columns fit, 2000 columns do not
    sim = Simulator(layouts, cfg, spawn_batch(layouts, 2, cfg, [0]))
    with pytest.raises(MemoryLimitError, match=r"keeping \d+ steps of the series of 1 episode\(s\) x 2 robot\(s\)"):
        sim.run(np.zeros((1, 20)))  # zero weights: the robots never reach the target


def test_thread_count_follows_the_setting_and_the_load(monkeypatch):
    import numba

    from flock_envs import threads as dynamics  # the thread policy's module

    monkeypatch.setattr(numba, "get_num_threads", lambda: 4)
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 4)
    assert dynamics.threads_wanted(dynamics.SERIAL_BELOW - 1) == 1  # small batches: one thread
    monkeypatch.setenv(dynamics.THREADS_ENV, "auto")
    monkeypatch.setattr(dynamics.os, "cpu_count", lambda: 4)
    monkeypatch.setattr(dynamics, "LOAD_READING_TTL", -1.0)  # read every time
    for others, wanted in ((0, 4), (3, 4), (4, 4), (5, 1), (12, 1)):  # 4 + others threads on 4 cores
        monkeypatch.setattr(dynamics, "other_runnable_threads", lambda: others)
        assert dynamics.threads_wanted(10_000) == wanted, others  # crowded (> 2 per core): one thread
    monkeypatch.setattr(dynamics, "other_runnable_threads", lambda: None)  # not Linux: numba's count
    assert dynamics.threads_wanted(10_000) == 4
    monkeypatch.setenv(dynamics.THREADS_ENV, "2")
    assert dynamics.threads_wanted(10_000) == 2
    monkeypatch.setenv(dynamics.THREADS_ENV, "64")
    assert dynamics.threads_wanted(10_000) == 4  # never above numba's configured maximum
    for bad in ("0", "many"):
        monkeypatch.setenv(dynamics.THREADS_ENV, bad)
        with pytest.raises(ValueError, match="FLOCK_ENVS_THREADS must be 'auto' or an int >= 1"):
            dynamics.threads_wanted(10_000)


def test_other_runnable_threads_reads_this_machine():
    from flock_envs.dynamics import other_runnable_threads

    others = other_runnable_threads()
    assert others is None or others >= 0


def test_importing_flock_envs_sets_a_short_openmp_spin_unless_told_otherwise():
    import subprocess
    import sys

    code = "import os, flock_envs.threads as t; print(os.environ.get('GOMP_SPINCOUNT'), '|', t.WAIT_POLICY)"
    clean = {k: v for k, v in os.environ.items()
             if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "FLOCK_ENVS_WAIT_POLICY")}

    def run(**extra):
        out = subprocess.run([sys.executable, "-c", code], env={**clean, **extra}, capture_output=True, text=True)
        return out.returncode, out.stdout.strip() + out.stderr.strip()

    from flock_envs.threads import SPIN_COUNT

    assert run() == (0, f"{SPIN_COUNT} | GOMP_SPINCOUNT={SPIN_COUNT}")
    assert run(OMP_WAIT_POLICY="PASSIVE") == (0, "None | user: OMP_WAIT_POLICY=PASSIVE")  # the user's choice stands
    assert run(FLOCK_ENVS_WAIT_POLICY="numba") == (0, "None | numba defaults")
    rc, text = run(FLOCK_ENVS_WAIT_POLICY="fast")
    assert rc == 1 and "FLOCK_ENVS_WAIT_POLICY must be 'short' or 'numba', got 'fast'" in text


@pytest.mark.parametrize("realism", [False, True])
def test_episode_groups_fly_exactly_like_one_batch(monkeypatch, realism):
    """``Simulator.run`` flies groups of episodes on a thread pool: the same numbers as one batch."""
    import flock_envs
    from flock_envs import dynamics
    from flock_envs.params import ROBOTSIM_LIKE

    config = {**ROBOTSIM_LIKE, "failure_rate": 0.01} if realism else {}
    w = np.stack([flock_envs.BREAM, flock_envs.brian(), np.full(20, 0.5)])
    kw = dict(n_agents=60, seeds=[1, 2, 3], time_limit=40.0, return_series=True, **config)  # 540 robots
    monkeypatch.setenv(dynamics.PARALLEL_ENV, "steps")
    assert dynamics.episode_workers(9, 540) == 1
    whole = flock_envs.evaluate(w, **kw)
    monkeypatch.setenv(dynamics.PARALLEL_ENV, "episodes")
    monkeypatch.setattr(dynamics, "episode_workers", lambda batch, robots: 4)  # 4 uneven groups, any machine
    grouped = flock_envs.evaluate(w, **kw)
    for k in whole.per_seed:
        np.testing.assert_array_equal(grouped.per_seed[k], whole.per_seed[k], err_msg=k)
    for name in ("pos", "vel", "alive", "failed", "death_time", "arrival_time"):
        np.testing.assert_array_equal(getattr(grouped.final_state, name), getattr(whole.final_state, name))
    for a, b in zip(grouped.series.columns(), whole.series.columns()):
        np.testing.assert_array_equal(a, b)
    monkeypatch.undo()
    monkeypatch.setenv(dynamics.PARALLEL_ENV, "sideways")
    with pytest.raises(ValueError, match="FLOCK_ENVS_PARALLEL must be 'episodes' or 'steps', got 'sideways'"):
        dynamics.episode_workers(9, 540)


def test_episode_groups_leave_the_callers_thread_count_alone():
    """Only the pool's threads run on one numba thread, also when the last episode flies alone.

    In a subprocess with two numba threads (the suite runs on one, where nothing could change).
    """
    import subprocess
    import sys

    code = """
import numba, numpy as np, flock_envs
from flock_envs import dynamics
dynamics.episode_workers = lambda batch, robots: 2  # groups on any machine
before = numba.get_num_threads()
last_alone = np.vstack([np.tile(flock_envs.BREAM, (25, 1)), np.zeros(20)])  # zero weights: never arrive
ev = flock_envs.evaluate(last_alone, scenario="open", n_agents=20, seeds=[0])
assert ev.per_seed["arrival_rate"][:25].min() == 1.0 and ev.per_seed["arrival_rate"][25, 0] == 0.0
print(before, numba.get_num_threads())
"""
    env = {**os.environ, "NUMBA_NUM_THREADS": "2", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["2", "2"]


def test_a_million_robots_may_be_asked_for_and_too_many_of_them_are_refused_naming_the_estimate():
    from flock_envs.dynamics import BYTES_PER_ROBOT
    from flock_envs.params import MAX_AGENTS

    assert MAX_AGENTS >= 1_000_000
    # 32 swarms of a million: at least 32e6 robots x BYTES_PER_ROBOT, above the 8 GiB default
    assert 32 * MAX_AGENTS * BYTES_PER_ROBOT > memory_limit()
    with pytest.raises(MemoryLimitError, match=r"simulating 1 weight vector\(s\) x 32 seed\(s\) x 1000000 robot\(s\) "
                                               r"would need 1\d.\d GiB \(1\d,\d{3},\d{3},\d{3} bytes\)"):
        evaluate(BREAM, n_agents=1_000_000, seeds=32)
    with pytest.raises(ValueError, match=rf"n_agents must be in 1..{MAX_AGENTS}"):
        evaluate(BREAM, n_agents=MAX_AGENTS + 1)
