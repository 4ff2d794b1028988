"""Issue 12: no silent wrong numbers, no tracebacks, no lost or overwritten files, bounded sizes."""

import json
import math
import os
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

import flock_envs
from flock_envs import BREAM, ProductFitness, evaluate
from flock_envs.dynamics import validate_dv
from flock_envs.fileio import (atomic_savefig, atomic_write, atomic_write_text, check_writable_folder,
                               refuse_overwrite, remove_stale_temporaries, temporary_path)
from flock_envs.metrics import check_fitness_output
from flock_envs.params import MAX_AGENTS, MAX_STEPS, SimConfig, check_int, check_number, validate_weights
from flock_envs.rulesets import RulesFileError, load_rules, rules_document
from optimizers import cli
from optimizers.reproduce import Comparison, _pct, change_table, paired_comparison
from optimizers.results import History

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--n-agents", "3", "--time-limit", "5"]


def _gflock(*argv, cwd=None, env=None, stdin=None):
    """Run the CLI in a subprocess (what a user sees: stdout, stderr, exit status)."""
    full_env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "optimizers.cli", *argv], capture_output=True, text=True,
                          cwd=cwd, env=full_env, stdin=stdin)


def _one_line_error(result, command):
    """The CLI failed with exactly one line on stderr, ``gflock <command>: error: ...``, no traceback."""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"gflock {command}: error:"), result.stderr
    return lines[0]


# ----------------------------------------------------------------------------- silent wrong numbers

@pytest.mark.parametrize("value", [1e6, 1e155, 1e300, 1.7976931348623157e308])
def test_huge_velocity_change_is_clipped_to_the_limit_not_to_zero(value):
    e = flock_envs.parallel_env(n_agents=5)
    e.reset(seed=0)
    e.step({a: np.array([value, 0.0]) for a in e.agents})
    speed = np.hypot(*e.simulator.state.vel[0].T)
    np.testing.assert_allclose(speed, 0.8, rtol=1e-15)  # a_max * dt = 4 * 0.2, from rest
    np.testing.assert_allclose(e.simulator.state.vel[0, :, 1], 0.0, atol=0)


def test_product_fitness_overflow_is_an_error_naming_it():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning either
        with pytest.raises(ValueError, match=r"ProductFitness output 'fitness' of episode 0 is inf"):
            evaluate(BREAM, n_agents=1, fitness=ProductFitness(kappa=1000))


@pytest.mark.parametrize("fitness, match", [
    (lambda m: {"fitness": m["average_time"] * np.nan}, r"'fitness' of episode 0 is nan"),
    (lambda m: {}, r"returned no 'fitness' entry"),
    (lambda m: [1.0], r"must return a dict"),
    (lambda m: {"fitness": np.ones(3)}, r"'fitness' must have shape \(2,\)"),
    (lambda m: {"fitness": m["average_time"], "extra": np.array([1.0, np.inf])}, r"'extra' of episode 1 is inf"),
    (lambda m: {"fitness": np.array(["a", "b"])}, r"'fitness' must be numeric"),
    (lambda m: {"fitness": m["average_time"], "death_rate": m["death_rate"] + 1}, r"'death_rate' with other"),
])
def test_bad_fitness_output_is_named(fitness, match):
    with pytest.raises(ValueError, match=match):
        evaluate(BREAM, n_agents=3, seeds=2, time_limit=5, fitness=fitness)


def test_fitness_that_is_not_callable_is_named():
    with pytest.raises(ValueError, match="fitness must be callable .* got int: 3"):
        evaluate(BREAM, n_agents=2, time_limit=2, fitness=3)


def test_good_fitness_outputs_pass_unchanged():
    ev = evaluate(BREAM, n_agents=3, seeds=2, time_limit=5,
                  fitness=lambda m: {**m, "fitness": m["average_time"] * 2.0})  # order parameters handed back
    np.testing.assert_array_equal(ev.per_seed["fitness"], 2.0 * ev.per_seed["average_time"])
    out = check_fitness_output({"fitness": 3.0}, 2)  # a scalar is every episode's
    np.testing.assert_array_equal(out["fitness"], [3.0, 3.0])


def test_nan_fitness_is_refused_by_the_gym_and_pettingzoo_faces():
    import gymnasium as gym

    def nan_fitness(m):
        return {"fitness": np.full_like(m["average_time"], np.nan)}

    env = gym.make("GFlock-Tunnel-v0", n_agents=3, time_limit=5, fitness=nan_fitness)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="nan_fitness output 'fitness' of episode 0 is nan"):
        env.step(BREAM.astype(np.float32))
    pz = flock_envs.parallel_env(n_agents=3, time_limit=1.0, fitness=nan_fitness)
    pz.reset(seed=0)
    with pytest.raises(ValueError, match="is nan"):
        while pz.agents:
            pz.step({a: np.zeros(2) for a in pz.agents})


@pytest.mark.parametrize("bad, match", [
    (["0.5"] * 20, "strings"),
    ([True] * 20, "booleans"),
    (BREAM + 1j, "complex"),
    (np.ma.masked_array(BREAM, mask=[True] + [False] * 19), "masked"),
    ([10**400] + [0.5] * 19, "Python objects"),
    (np.array([0.5] * 20, dtype=object), "Python objects"),
])
def test_weights_that_are_not_real_numbers_are_refused(bad, match):
    with pytest.raises(TypeError, match=match):
        validate_weights(bad)
    with pytest.raises(TypeError, match=match):
        evaluate(bad, n_agents=2, time_limit=2)


def test_real_weights_of_any_real_dtype_are_accepted_as_float64():
    for good in ([0.5] * 20, [0] * 20, np.full(20, 0.5, np.float32), np.zeros(20, np.int8), list(BREAM)):
        w = validate_weights(good)
        assert w.dtype == np.float64 and w.shape == (1, 20)


@pytest.mark.parametrize("bad, match", [
    (np.array(["0.5", "0"]), "strings"),
    (np.array([True, False]), "booleans"),
    (np.array([0.5 + 1j, 0.0]), "complex"),
    (np.ma.masked_array([0.5, 0.0], mask=[True, False]), "masked"),
    ([1j, 0], "complex"),
])
def test_pettingzoo_dv_that_is_not_real_numbers_is_refused(bad, match):
    e = flock_envs.parallel_env(n_agents=2)
    e.reset(seed=0)
    actions = {"robot_0": bad, "robot_1": np.zeros(2)}
    with pytest.raises(ValueError, match=rf"action for robot_0 .*{match}"):
        e.step(actions)
    full = np.ma.stack([bad, np.zeros(2)])[None] if np.ma.isMaskedArray(bad) else \
        np.stack([np.asarray(bad), np.zeros(2, dtype=np.asarray(bad).dtype)])[None]
    with pytest.raises(TypeError, match=match):  # the Simulator's own check (SB3 adapter, step(dv=))
        validate_dv(full, (1, 2, 2))


def test_numbers_beyond_float_range_are_named_not_overflow_errors():
    with pytest.raises(ValueError, match=r"time_limit = an int of 401 digits is outside"):
        SimConfig(time_limit=10**400)
    with pytest.raises(ValueError, match=r"time_limit = an int of 401 digits is outside"):
        evaluate(BREAM, n_agents=2, time_limit=10**400)
    with pytest.raises(ValueError, match="kappa must be a finite number"):
        ProductFitness(kappa=10**400)
    with pytest.raises(ValueError, match="must be an int in"):
        check_int("n_agents", 10**30, 1, MAX_AGENTS)
    with pytest.raises(ValueError, match=r"n_agents must be an int in \[1, 100000\], got an int of 31 digits"):
        flock_envs.parallel_env(n_agents=10**30)
    with pytest.raises(ValueError, match="n_agents must be an int in"):
        flock_envs.parallel_env(n_agents=2**63)
    assert check_number("x", np.float32(0.5)) == 0.5


def test_episode_length_is_bounded():
    with pytest.raises(ValueError, match=f"exceeds the maximum of {MAX_STEPS} steps"):
        SimConfig(time_limit=1e5, dt=1e-3)
    assert SimConfig(time_limit=1e5, dt=0.1).max_steps == 10**6


def test_train_rl_resume_refuses_other_settings(tmp_path):
    pytest.importorskip("stable_baselines3")
    from optimizers.rl import manifest_path, train_ppo

    kw = dict(n_agents=3, seed=1, out_path=tmp_path / "p.zip", n_swarms=1, time_limit=2.0, progress=False,
              ppo_kwargs=dict(n_steps=8, batch_size=8, n_epochs=1))
    first = train_ppo(timesteps=24, **kw)
    os.replace(first, tmp_path / "p.ckpt.zip")  # as if the run had stopped there
    os.replace(manifest_path(first), manifest_path(tmp_path / "p.ckpt.zip"))
    from flock_envs.envs.parallel_env import RewardConfig
    with pytest.raises(ValueError, match=r"reward\.death_penalty=50\.0 \(asked for 5\.0\)"):
        train_ppo(timesteps=48, resume=True, **kw, reward=RewardConfig(death_penalty=5.0))
    with pytest.raises(ValueError, match=r"config\.time_limit=2\.0 \(asked for 3\.0\)"):
        train_ppo(timesteps=48, resume=True, **{**kw, "time_limit": 3.0})
    with pytest.raises(ValueError, match=r"n_swarms=1 \(asked for 2\)"):
        train_ppo(timesteps=48, resume=True, **{**kw, "n_swarms": 2})
    assert (tmp_path / "p.ckpt.zip").is_file()  # a refused resume leaves the checkpoint alone


def test_train_ppo_leaves_a_checkpoint_it_did_not_write(tmp_path):
    pytest.importorskip("stable_baselines3")
    from optimizers.rl import train_ppo

    other = tmp_path / "p.ckpt.zip"
    other.write_bytes(b"someone else's file")
    train_ppo(n_agents=2, timesteps=16, seed=0, out_path=tmp_path / "p.zip", n_swarms=1, time_limit=1.0,
              progress=False, ppo_kwargs=dict(n_steps=8, batch_size=8, n_epochs=1))
    assert other.read_bytes() == b"someone else's file"
    assert not list(tmp_path.glob(".*tmp-*"))  # no temporary file left behind


# ----------------------------------------------------------------------------- one clear line

def test_version():
    result = _gflock("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"gflock (flock_envs) {flock_envs.__version__}"


@pytest.mark.parametrize("argv, match", [
    (["simulate", "--gif", "{dir}", *SHORT], "--gif {dir} is a folder, not a file"),
    (["simulate", "--no-gif", "--json", "{dir}", *SHORT], "--json {dir} is a folder, not a file"),
    (["simulate", "--png", "{file}/x.png", "--no-gif", *SHORT], "{file} is a file, not a folder"),
    (["train-rl", "--out", "{file}/p.zip"], "--out {file}/p.zip: {file} is a file, not a folder"),
    (["reproduce", "--out", "{file}", "--quick"], "--out {file} is a file, not a folder"),
    (["reproduce", "--out", "{file}/below", "--quick"], "{file} is a file, not a folder"),
    (["simulate", "--n-agents", str(10**30)], "--n-agents: must be an int in [1, 100000]"),
    (["simulate", "--n-agents", str(2**63)], "--n-agents: must be an int in [1, 100000]"),
    (["simulate", "--time-limit", "1e400", "--no-gif"], "time_limit = inf must be finite"),
    (["simulate", "--width", str(10**6)], "--width: must be an int in [16, 8192]"),
    (["simulate", "--rules", "{huge}", "--no-gif", *SHORT], "must be a number in [0, 1], got an int of 401 digits"),
    (["simulate", "--rules", "{nested}", "--no-gif", *SHORT], "JSON nested too deeply"),
    (["simulate", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_cli_usage_errors_are_one_line_and_exit_2(tmp_path, argv, match):
    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("a user's file")
    doc = json.dumps(rules_document(BREAM, name="x")).replace("1.0", str(10**400), 1)
    (tmp_path / "huge.json").write_text(doc)
    (tmp_path / "nested.json").write_text("[" * 100_000 + "]" * 100_000)
    names = {k: str(tmp_path / k) for k in ("dir", "file")}
    names.update(huge=str(tmp_path / "huge.json"), nested=str(tmp_path / "nested.json"))
    result = _gflock(*(a.format(**names) for a in argv), cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    line = _one_line_error(result, argv[0])
    assert match.format(**names) in line
    assert (tmp_path / "file").read_text() == "a user's file"


def test_cli_runtime_errors_exit_1(tmp_path, monkeypatch, capsys):
    def fail(args):
        raise OSError(28, "No space left on device", str(tmp_path / "x.gif"))

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    for action in parser._subparsers._group_actions[0].choices.values():
        action.set_defaults(func=fail)
    assert cli.main(["simulate"]) == 1
    assert capsys.readouterr().err.strip() == f"gflock simulate: error: {tmp_path / 'x.gif'}: No space left on device"
    for exc, text in ((RecursionError(), "nested too deeply"), (MemoryError("big"), "out of memory: big"),
                      (OverflowError("int too large"), "int too large"), (RuntimeError("kernel\nfailed"),
                                                                            "kernel failed")):
        def raise_it(args, exc=exc):
            raise exc
        for action in parser._subparsers._group_actions[0].choices.values():
            action.set_defaults(func=raise_it)
        assert cli.main(["reproduce"]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and text in err

    def bug(args):
        return {}["missing"]

    for action in parser._subparsers._group_actions[0].choices.values():
        action.set_defaults(func=bug)
    assert cli.main(["simulate"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error, please report it (KeyError: 'missing'" in err
    monkeypatch.setenv("GFLOCK_TRACEBACK", "1")
    with pytest.raises(KeyError):
        cli.main(["simulate"])


def test_read_only_output_folder_is_named(tmp_path, monkeypatch):
    folder = tmp_path / "ro"
    folder.mkdir()
    monkeypatch.setattr(os, "access", lambda path, mode: Path(path) != folder)  # root ignores chmod
    with pytest.raises(PermissionError, match=f"folder {folder} is not writable"):
        check_writable_folder(folder / "sub", what="--out")
    with pytest.raises(PermissionError, match="not writable"):
        refuse_overwrite(folder / "x.gif", False, what="--gif")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_cli_read_only_folder_exits_1(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        result = _gflock("simulate", "--gif", str(folder / "x.gif"), *SHORT)
    finally:
        folder.chmod(0o700)
    assert result.returncode == 1 and "not writable" in _one_line_error(result, "simulate")


def test_broken_pipe_ends_quietly(tmp_path):
    code = ("import subprocess, sys\n"
            f"p = subprocess.Popen([sys.executable, '-m', 'optimizers.cli', 'simulate', '--no-gif', "
            f"'--n-agents', '3', '--time-limit', '5', '--seeds', *map(str, range(8))], "
            "stdout=subprocess.PIPE, stderr=subprocess.PIPE)\n"
            "p.stdout.readline(); p.stdout.close()\n"
            "err = p.stderr.read().decode(); p.wait()\n"
            "print(repr(err))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True).stdout
    assert out.strip() == "''"  # nothing on stderr: no BrokenPipeError traceback


def test_simulate_policy_without_sb3_is_one_line_with_the_cpu_torch_hint(tmp_path):
    code = ("import sys; sys.modules['stable_baselines3'] = None\n"
            "from optimizers import cli\n"
            "raise SystemExit(cli.main(sys.argv[1:]))\n")
    result = subprocess.run([sys.executable, "-c", code, "simulate", "--policy", "p.zip", "--no-gif", *SHORT],
                            capture_output=True, text=True, cwd=tmp_path,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 1
    line = _one_line_error(result, "simulate")
    assert "--policy" in line and 'pip install "flock-envs[sb3]"' in line
    assert "pip install torch==2.13.0" in line and "https://download.pytorch.org/whl/cpu" in line


def test_help_shows_every_default():
    parser = cli.build_parser()
    for name, sub in parser._subparsers._group_actions[0].choices.items():
        if name == "optimize":  # its flags default to the GA config (checked with the GA)
            continue
        for action in sub._actions:
            if action.help in (None, "==SUPPRESS==") or action.option_strings == ["-h", "--help"]:
                continue
            if action.default not in (None, False) or action.dest.startswith("cfg_"):
                assert "default" in action.help, f"gflock {name} {action.option_strings}: {action.help}"


# ----------------------------------------------------------------------------- rules files and history

def test_rules_file_with_huge_int_or_deep_nesting_is_a_rules_file_error(tmp_path):
    doc = json.dumps(rules_document(BREAM, name="x")).replace("0.4", str(10**400), 1)
    (tmp_path / "a.json").write_text(doc)
    with pytest.raises(RulesFileError, match=r"\['alignment'\] must be a number in \[0, 1\], got an int of 401"):
        load_rules(tmp_path / "a.json")
    (tmp_path / "b.json").write_text("{\"a\": " * 50_000 + "1" + "}" * 50_000)
    with pytest.raises(RulesFileError, match="nested too deeply"):
        load_rules(tmp_path / "b.json")
    (tmp_path / "c.json").write_bytes(b"\xff\xfe binary")
    with pytest.raises(RulesFileError, match="not UTF-8"):
        load_rules(tmp_path / "c.json")


@pytest.mark.parametrize("line, match", [
    ('[1, 2]', r"line 2 is not a history record \(a JSON list, not an object\)"),
    ('"text"', r"line 2 is not a history record \(a JSON str"),
    ('{"best_fitness": 3.0}', r"line 2 has no 'generation'"),
    ('{"generation": "1"}', r"line 2 has 'generation' = \"1\" \(must be an int >= 0\)"),
    ('{"generation": -1}', r"line 2 has 'generation' = -1"),
    ('{"generation": true}', r"line 2 has 'generation' = true"),
    ("[" * 100_000 + "]" * 100_000, r"line 2 is not a history record \(unreadable JSON\)"),
])
def test_history_line_integrity(tmp_path, line, match):
    path = tmp_path / "history.jsonl"
    path.write_text('{"generation": 0, "best_fitness": 1.0}\n' + line + "\n")
    with pytest.raises(ValueError, match=match) as info:
        History(path).read()
    assert str(path) in str(info.value)


# ----------------------------------------------------------------------------- files

def test_atomic_write_keeps_the_old_file_when_the_write_is_killed(tmp_path):
    target = tmp_path / "fig.png"
    target.write_bytes(b"old figure")

    def killed(tmp):
        Path(tmp).write_bytes(b"half")
        raise KeyboardInterrupt  # what a kill during the write looks like from inside

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, killed)
    assert target.read_bytes() == b"old figure"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]


def test_a_sigkilled_figure_write_leaves_the_old_figure_and_the_next_write_cleans_up(tmp_path):
    import signal
    import time

    target = tmp_path / "fig3_traces.png"
    target.write_bytes(b"old figure")
    code = ("import sys, time\n"
            "from flock_envs.fileio import atomic_write\n"
            "def slow(tmp):\n"
            "    open(tmp, 'wb').write(b'half a png'); print('writing', flush=True); time.sleep(60)\n"
            f"atomic_write({str(target)!r}, slow)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout.readline().strip() == b"writing"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = tmp_path / f".fig3_traces.png.tmp-{proc.pid}"
    assert target.read_bytes() == b"old figure" and left.read_bytes() == b"half a png"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the pid is gone once reaped
        try:
            os.kill(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    atomic_write_text(target, "new figure")
    assert target.read_text() == "new figure" and not left.exists()


def test_atomic_savefig_writes_the_format_of_the_suffix(tmp_path):
    import matplotlib.pyplot as plt
    from PIL import Image

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    target = tmp_path / "a" / "fig.png"
    target.parent.mkdir()
    target.write_bytes(b"")  # the 0-byte leftover of an earlier in-place write
    atomic_savefig(fig, target, dpi=50)
    plt.close(fig)
    with Image.open(target) as im:
        assert im.format == "PNG"
    assert sorted(p.name for p in target.parent.iterdir()) == ["fig.png"]


def test_stale_temporaries_of_dead_processes_are_removed_on_the_next_write(tmp_path):
    target = tmp_path / "table.md"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    stale = tmp_path / f".table.md.tmp-{dead}"
    stale.write_text("interrupted")
    live = tmp_path / f".table.md.tmp-{os.getppid()}"  # a running process's write in progress
    live.write_text("in progress")
    other = tmp_path / f".other.md.tmp-{dead}"  # another target's: not this write's business
    other.write_text("x")
    user = tmp_path / ".table.md.tmp-notes"  # not a pid: a user's file
    user.write_text("mine")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    assert not stale.exists() and live.exists() and other.exists() and user.exists()
    assert temporary_path(target).name == f".table.md.tmp-{os.getpid()}"
    assert remove_stale_temporaries(target) == []


def test_simulate_refuses_to_overwrite_without_force(tmp_path):
    gif, js, png = tmp_path / "simulate.gif", tmp_path / "m.json", tmp_path / "f.png"
    for path in (gif, js, png):
        path.write_bytes(b"a user's file")
    for flag, path in (("--gif", gif), ("--json", js), ("--png", png)):
        argv = ["simulate", *SHORT, flag, str(path)] + (["--no-gif"] if flag != "--gif" else [])
        result = _gflock(*argv, cwd=tmp_path)
        assert result.returncode == 2
        assert f"{flag} {path} exists; pass --force to overwrite it" in _one_line_error(result, "simulate")
        assert path.read_bytes() == b"a user's file"
    result = _gflock("simulate", *SHORT, cwd=tmp_path)  # the default simulate.gif in the current folder
    assert result.returncode == 2 and gif.read_bytes() == b"a user's file"
    result = _gflock("simulate", *SHORT, "--json", str(js), "--png", str(png), "--force", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert gif.read_bytes()[:3] == b"GIF" and json.loads(js.read_text())["n_agents"] == 3
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.png", "m.json", "simulate.gif"]


def test_simulate_refuses_one_file_for_two_outputs(tmp_path):
    result = _gflock("simulate", *SHORT, "--gif", "x", "--png", "./x", cwd=tmp_path)
    assert result.returncode == 2 and "name the same file" in _one_line_error(result, "simulate")


def test_train_rl_refuses_to_overwrite_a_policy(tmp_path):
    (tmp_path / "ppo_swarm.zip").write_bytes(b"a user's policy")
    result = _gflock("train-rl", "--timesteps", "8", cwd=tmp_path)
    assert result.returncode == 2
    assert "--out ppo_swarm.zip exists; pass --force" in _one_line_error(result, "train-rl")
    (tmp_path / "p.ckpt.zip").write_bytes(b"another run's checkpoint")
    result = _gflock("train-rl", "--out", "p", "--checkpoint-every", "8", "--timesteps", "8", cwd=tmp_path)
    assert result.returncode == 2 and "the checkpoint p.ckpt.zip exists" in result.stderr
    assert (tmp_path / "p.ckpt.zip").read_bytes() == b"another run's checkpoint"


def test_reproduce_refuses_to_overwrite_and_never_touches_other_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "table.md").write_text("a user's table")
    (out / "report.md").write_text("a user's report")
    (out / "checkpoint_g9999.pkl").write_bytes(b"a user's checkpoint")
    argv = ["reproduce", "--quick", "--sizes", "20", "--seeds", "2", "--time-limit", "5", "--no-progress",
            "--no-figures", "--out", str(out)]
    result = _gflock(*argv)
    assert result.returncode == 2
    assert f"--out {out} already holds table.md; pass --force" in _one_line_error(result, "reproduce")
    assert (out / "table.md").read_text() == "a user's table"
    result = _gflock(*argv, "--force")
    assert result.returncode == 0, result.stderr
    assert (out / "table.md").read_text().startswith("## Table I")
    assert (out / "report.md").read_text() == "a user's report"
    assert (out / "checkpoint_g9999.pkl").read_bytes() == b"a user's checkpoint"
    assert not list(out.glob(".*"))  # no temporary file left


# ----------------------------------------------------------------------------- memory and limits

def test_render_sizes_are_bounded():
    with pytest.raises(ValueError, match=r"render_width \(pixels\) must be an int in \[16, 8192\], got 1000000"):
        flock_envs.parallel_env(render_mode="rgb_array", render_width=10**6)
    with pytest.raises(ValueError, match=r"trail must be an int in \[0, 1000\]"):
        flock_envs.parallel_env(render_mode="rgb_array", trail=10**9)
    from flock_envs.envs.render import Renderer

    r = Renderer(flock_envs.make_scenario("tunnel", 3, SimConfig()), width=8192)
    assert r.frame(np.zeros((3, 2)), np.ones(3, bool), np.zeros(3, bool)).shape == r.shape
    with pytest.raises(MemoryError, match=r"10000 frames of 8192 x \d+ pixels would take"):
        r.check_frames_memory(10_000)


def test_simulate_checks_the_trajectory_estimate_before_flying(tmp_path):
    result = _gflock("simulate", "--n-agents", "100000", "--seeds", *map(str, range(20)), "--time-limit", "1000",
                     cwd=tmp_path)
    assert result.returncode == 1
    assert "would take up to" in _one_line_error(result, "simulate") and "GiB" in result.stderr
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- first steps

def test_change_table_reports_the_absolute_change_where_bream_lost_nobody():
    c = paired_comparison([0.0, 0.0], [0.05, 0.0], rng=np.random.default_rng(0))
    assert math.isinf(c.change)
    finite = paired_comparison([1.0, 2.0], [0.5, 1.0], rng=np.random.default_rng(0))
    results = [types.SimpleNamespace(n_agents=20, comparison={m: c for m in flock_envs.METRIC_NAMES}),
               types.SimpleNamespace(n_agents=60, comparison={m: finite for m in flock_envs.METRIC_NAMES})]
    table = change_table(results)
    assert "inf" not in table
    assert "+0.025 (absolute; BREAM 0)" in table
    assert "-50.0 % (1 size(s) with BREAM 0 left out)" in table
    assert _pct(float("inf")) == "n/a" and _pct(0.25) == "+25.0 %"
    assert isinstance(c, Comparison)


@pytest.mark.parametrize("n", [10**30, 2**63, 0])
def test_absurd_swarm_sizes_are_named_from_python_too(n):
    with pytest.raises(ValueError, match=f"n_agents must be in 1..100000.*got {n}"):
        flock_envs.evaluate(flock_envs.BREAM, n_agents=n)
