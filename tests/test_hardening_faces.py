"""Issue 20, the flock_envs side: outputs that are not regular files, the faces' edge cases,
and fixed maps that are built once however many seeds or sub-envs fly them."""

import errno
import os
import socket
import stat
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, evaluate
from flock_envs.envs.param_env import LAYOUT_CACHE, GFlockParamVectorEnv, ParamEpisodes
from flock_envs.envs.parallel_env import GFlockParallelEnv, check_robot_rewards
from flock_envs.evaluate import resolve_seeds
from flock_envs.fileio import (NEW, REGULAR, WRITE_THROUGH, OutputFileError, atomic_write_bytes,
                               atomic_write_text, output_kind, refuse_overwrite)
from flock_envs.params import MemoryLimitError
from flock_envs.scenarios import tunnel
from flock_envs.text import printable

ROOT = Path(__file__).resolve().parents[1]


def _device(folder: Path, name: str, minor: int) -> Path:
    """A character device of the memory driver (major 1) made in ``folder``: minor 3 is a
    /dev/null, 7 a /dev/full. Made here, so a failing test can never replace the real ones."""
    path = folder / name
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, minor))
    except (PermissionError, OSError) as exc:
        pytest.skip(f"cannot make a device node here ({exc}); needs root")
    return path


def _no_leftovers(folder: Path, *keep: str) -> None:
    assert sorted(p.name for p in folder.iterdir()) == sorted(keep)


# ----------------------------------------------------------------------------- files

def test_a_character_device_is_written_through_never_replaced(tmp_path):
    null = _device(tmp_path, "null", 3)
    assert output_kind(null) == WRITE_THROUGH
    atomic_write_text(null, "a GIF, say\n")
    assert stat.S_ISCHR(os.lstat(null).st_mode)  # still the device, not a regular file
    assert os.lstat(null).st_rdev == os.makedev(1, 3)
    _no_leftovers(tmp_path, "null")


def test_a_full_device_is_a_clear_error_and_stays_a_device(tmp_path):
    full = _device(tmp_path, "full", 7)
    with pytest.raises(OSError) as info:
        atomic_write_bytes(full, b"x" * 100_000)
    assert info.value.errno == errno.ENOSPC
    assert str(full) in str(info.value)
    assert stat.S_ISCHR(os.lstat(full).st_mode)
    _no_leftovers(tmp_path, "full")


def test_simulate_gif_and_json_to_devices_keep_them_devices(tmp_path):
    null, full = _device(tmp_path, "null", 3), _device(tmp_path, "full", 7)
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)}
    short = ["--n-agents", "2", "--time-limit", "1", "--seeds", "0"]
    ok = subprocess.run([sys.executable, "-m", "optimizers.cli", "simulate", "--gif", str(null), "--force",
                         *short], capture_output=True, text=True, env=env)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run([sys.executable, "-m", "optimizers.cli", "simulate", "--no-gif", "--json", str(full),
                          "--force", *short], capture_output=True, text=True, env=env)
    assert bad.returncode == 1
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and str(full) in lines[0] and "No space left on device" in lines[0], bad.stderr
    for dev in (null, full):
        assert stat.S_ISCHR(os.lstat(dev).st_mode)
    _no_leftovers(tmp_path, "full", "null")


def test_a_fifo_is_written_through_to_its_reader(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(Path(fifo).read_bytes()), daemon=True)
    reader.start()
    try:
        # the reader opens the FIFO in its own time: retry while nobody reads yet
        for _ in range(1000):
            try:
                atomic_write_text(fifo, "hello\n")
                break
            except OSError as exc:
                assert "no process is reading" in str(exc)
                threading.Event().wait(0.01)
    finally:
        reader.join(timeout=10)
    assert got == [b"hello\n"]
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    _no_leftovers(tmp_path, "pipe")


def test_a_fifo_nobody_reads_is_an_error_not_a_hang(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(OSError, match="it is a FIFO that no process is reading") as info:
        atomic_write_text(fifo, "x")
    assert str(fifo) in str(info.value)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    _no_leftovers(tmp_path, "pipe")


def test_a_dangling_symlink_is_refused_and_nothing_is_created_through_it(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    outside = tmp_path / "elsewhere" / "history.jsonl"
    link = out / "history.jsonl"
    link.symlink_to(outside)
    for write in (lambda: atomic_write_text(link, "{}\n"), lambda: refuse_overwrite(link, True, what="--json")):
        with pytest.raises(OutputFileError, match="is a symbolic link to .*which does not exist") as info:
            write()
        assert str(link) in str(info.value)
    assert link.is_symlink() and not outside.parent.exists()
    _no_leftovers(out, "history.jsonl")


def test_a_symlink_to_a_file_is_neither_replaced_nor_followed(tmp_path):
    real = tmp_path / "real.json"
    real.write_text("the user's file\n")
    link = tmp_path / "out.json"
    link.symlink_to(real)
    with pytest.raises(OutputFileError, match="refusing to replace the link"):
        atomic_write_text(link, "new\n")
    assert link.is_symlink() and real.read_text() == "the user's file\n"


def test_a_symlink_to_a_device_is_written_through(tmp_path):
    null = _device(tmp_path, "null", 3)
    link = tmp_path / "stdout"  # as /dev/stdout -> /proc/self/fd/1 -> a terminal
    link.symlink_to(null)
    atomic_write_text(link, "x")
    assert link.is_symlink() and stat.S_ISCHR(os.lstat(null).st_mode)


def test_a_socket_is_refused(tmp_path):
    folder = Path(tempfile.mkdtemp(dir="/tmp"))  # short: AF_UNIX paths hold at most 107 bytes
    path = folder / "s"
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(path))
        with pytest.raises(OutputFileError, match="is a socket; refusing to write to it"):
            atomic_write_text(path, "x")
        assert stat.S_ISSOCK(os.lstat(path).st_mode)
    finally:
        sock.close()
        path.unlink()
        folder.rmdir()


def test_a_regular_file_is_still_replaced_atomically(tmp_path):
    path = tmp_path / "out.json"
    path.write_text("old\n")
    old_view = tmp_path / "old-link"
    os.link(path, old_view)  # a second name of the old file: a rename leaves it untouched
    assert output_kind(path) == REGULAR and output_kind(tmp_path / "new.json") == NEW
    atomic_write_text(path, "new\n")
    assert path.read_text() == "new\n" and old_view.read_text() == "old\n"
    assert os.stat(path).st_ino != os.stat(old_view).st_ino
    _no_leftovers(tmp_path, "old-link", "out.json")


# ----------------------------------------------------------------------------- faces

@pytest.mark.parametrize("max_cycles", [1, 2, 4])
def test_parallel_env_short_max_cycles_ends_with_its_metrics(max_cycles):
    env = GFlockParallelEnv(n_agents=3, max_cycles=max_cycles)  # dt = 0.2 s: max_cycles * dt < 1 s
    env.reset(seed=0)
    for _ in range(max_cycles):
        _, _, term, trunc, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert env.agents == [] and all(trunc.values()) and not any(term.values())
    # nobody arrives within 0.8 s: each robot counts as the episode's length in average_time
    assert infos["robot_0"]["episode"]["average_time"] == pytest.approx(max_cycles * 0.2, rel=1e-12)
    assert infos["robot_0"]["episode"]["episode_steps"] == max_cycles


def test_parallel_env_short_max_cycles_passes_the_pettingzoo_checker():
    from pettingzoo.test import parallel_api_test
    env = GFlockParallelEnv(n_agents=3)
    parallel_api_test(env, num_cycles=3)  # the checker sets env.max_cycles = num_cycles: 0.6 s
    assert env.max_cycles == 3 and env.horizon == 3


def test_parallel_env_nan_reward_names_the_robot_and_value():
    def nan_for_robot_1(d_before, d_after, died, arrived):
        r = d_before - d_after
        r[1] = np.nan
        return r

    env = GFlockParallelEnv(n_agents=3, reward=nan_for_robot_1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"reward nan_for_robot_1 gave robot_1 the reward nan \(rewards must be finite"):
        env.step({a: np.zeros(2) for a in env.agents})


def test_parallel_env_wrong_reward_shape_is_a_value_error():
    env = GFlockParallelEnv(n_agents=3, reward=lambda d0, d1, died, arrived: np.zeros(5))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"returned shape \(5,\); it must return one reward per robot, shape \(3,\)"):
        env.step({a: np.zeros(2) for a in env.agents})


def test_parallel_env_reward_that_is_not_callable_is_refused():
    with pytest.raises(ValueError, match="reward must be a RewardConfig or a callable.*str"):
        GFlockParallelEnv(n_agents=3, reward="progress")


def test_check_robot_rewards_by_hand():
    active = np.array([True, False, True])
    # a finished robot's NaN is not used: it becomes 0; a scalar is every active robot's
    np.testing.assert_array_equal(check_robot_rewards([1.5, np.nan, -2.0], active), [1.5, 0.0, -2.0])
    np.testing.assert_array_equal(check_robot_rewards(3, active), [3.0, 0.0, 3.0])
    with pytest.raises(ValueError, match=r"gave robot_2 the reward inf .*1 robot\(s\) affected"):
        check_robot_rewards([0.0, 0.0, np.inf], active)
    with pytest.raises(ValueError, match="must be numeric.*strings"):
        check_robot_rewards(["a", "b", "c"], active)
    batched = np.ones((2, 3), dtype=bool)
    with pytest.raises(ValueError, match=r"gave swarm 1, robot_0 the reward -inf"):
        check_robot_rewards([[0, 0, 0], [-np.inf, 0, 0]], batched)


@pytest.mark.parametrize("seeds", [b"ab", bytearray(b"ab"), "ab", memoryview(b"ab")])
def test_seeds_as_text_are_refused(seeds):
    with pytest.raises(ValueError, match=r"seeds must be an int count or a collection of ints >= 0, got "
                                         + type(seeds).__name__):
        evaluate(BREAM, n_agents=2, time_limit=1, seeds=seeds)
    with pytest.raises(ValueError, match="seeds must be"):
        resolve_seeds(seeds)


def test_seeds_that_are_not_iterable_are_named():
    with pytest.raises(ValueError, match="got float 2.0"):
        resolve_seeds(2.0)


@pytest.mark.parametrize("n", [np.int8(5), np.int16(5), np.uint8(5)])
def test_numpy_int_swarm_sizes_fly_as_python_ints(n):
    ev = evaluate(BREAM, n_agents=n, time_limit=1)
    assert ev.n_agents == 5 and type(ev.n_agents) is int
    assert ev.fitness[0] == evaluate(BREAM, n_agents=5, time_limit=1).fitness[0]
    assert len(GFlockParallelEnv(n_agents=n).possible_agents) == 5
    env = gym.make("GFlock-Tunnel-v0", n_agents=n, time_limit=1)
    env.reset(seed=0)
    assert env.step(np.asarray(BREAM, dtype=np.float32))[4]["fitness"] > 0


@pytest.mark.parametrize("n", [True, np.True_])
def test_boolean_swarm_sizes_are_refused(n):
    with pytest.raises((TypeError, ValueError), match="n_agents must be an int"):
        evaluate(BREAM, n_agents=n, time_limit=1)


def test_printable_escapes_what_a_terminal_would_obey():
    assert printable("brian_n20") == "brian_n20"
    assert printable("Zoë 蜂群 v2 (n=20)") == "Zoë 蜂群 v2 (n=20)"
    assert printable("x\x1b[2J\x1b]0;owned\x07y") == "x\\x1b[2J\\x1b]0;owned\\x07y"
    assert printable("a\nb\rc\td\x7f\x9b") == "a\\x0ab\\x0dc\\x09d\\x7f\\x9b"
    assert printable("abc\u202edcba\u200b") == "abc\\u202edcba\\u200b"  # bidi override, zero-width space
    assert printable("line\u2028sep") == "line\\u2028sep"
    assert printable("a\\x1b") == "a\\x1b"  # a backslash the file holds is shown as is
    assert printable("x" * 10, max_len=4) == "xxxx..."
    assert printable(12) == "12"


# ----------------------------------------------------------------------------- layouts built once

def _counting(draws: bool):
    """A builder of the paper's map that counts its calls; ``draws``: it also uses its generator."""
    base = tunnel(2, flock_envs.SimConfig())
    calls = []

    def builder(n_agents, config, rng):
        calls.append(1)
        if draws:
            rng.random()
        return base

    return builder, calls


def test_a_fixed_map_is_built_once_for_all_seeds():
    builder, calls = _counting(draws=False)
    ev = evaluate(BREAM, scenario=builder, n_agents=2, time_limit=1, seeds=40)
    assert len(calls) == 1
    assert len(ev.layouts) == 40 and all(sc is ev.layouts[0] for sc in ev.layouts)
    evaluate(BREAM, scenario=builder, n_agents=2, time_limit=1, seeds=range(100, 140))
    assert len(calls) == 1  # the fixed map is remembered for other seeds too


def test_a_family_is_still_built_per_seed():
    builder, calls = _counting(draws=True)
    evaluate(BREAM, scenario=builder, n_agents=2, time_limit=1, seeds=6)
    assert len(calls) == 6
    spawner, spawned = _counting(draws=False)

    def spawning(n_agents, config, rng):  # draws only through a child generator
        rng.spawn(1)
        return spawner(n_agents, config, rng)

    evaluate(BREAM, scenario=spawning, n_agents=2, time_limit=1, seeds=3)
    assert len(spawned) == 3


def test_the_memory_guard_comes_before_any_layout_is_built():
    def boom(n_agents, config, rng):
        raise AssertionError("a layout was built before the memory check")

    with pytest.raises(MemoryLimitError, match=r"simulating 1 weight vector\(s\) x 10000000 seed\(s\) x 20 robot"):
        evaluate(BREAM, scenario=boom, seeds=10**7)
    with pytest.raises(MemoryLimitError, match=r"x 1000000000000 seed\(s\)"):
        evaluate(BREAM, seeds=10**12)  # refused before a tuple of 10**12 seeds is built


def test_make_vec_refuses_a_batch_too_big_before_reset():
    with pytest.raises(MemoryLimitError, match=r"simulating 10000000 episode\(s\) x 20 robot\(s\)"):
        gym.make_vec("GFlock-Tunnel-v0", num_envs=10**7)


def test_make_vec_of_a_fixed_map_builds_it_once():
    builder, calls = _counting(draws=False)
    env = GFlockParamVectorEnv(num_envs=LAYOUT_CACHE + 76, scenario=builder, n_agents=1, time_limit=1)
    env.reset(seed=0)
    env.step(np.full((LAYOUT_CACHE + 76, 20), 0.5, dtype=np.float32))
    assert len(calls) == 2  # the constructor's layout seed 0, then the fixed map once for every seed


def test_the_layout_cache_keeps_a_batch_larger_than_its_size():
    builder, calls = _counting(draws=True)
    core = ParamEpisodes(builder, n_agents=1)
    calls.clear()
    K = LAYOUT_CACHE + 76
    first = core.layouts(range(K))
    assert len(first) == K and len(calls) == K
    # half the batch again, half new: only the new ones are built (the cache was cleared here)
    second = core.layouts(range(K // 2, K // 2 + K))
    assert len(second) == K and len(calls) == K + K // 2
    core.layouts(range(K // 2, K // 2 + K))  # the step that flies the batch
    assert len(calls) == K + K // 2
