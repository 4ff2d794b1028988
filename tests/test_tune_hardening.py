"""Issue 20, the tuners' side: requests too big are refused up front, runs lock their folder,
resume never trusts machine settings or damaged numbers from the files, workers die with the run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import optimizers
from optimizers.cli import main

from conftest import ROOT, kill_after_lines

TINY = ["--n-agents", "5", "--time-limit", "10", "--no-progress"]
BIG = "1000000000"


def _refused(argv, capsys, *needles):
    try:
        rc = main(argv)
    except SystemExit as exc:  # a usage error of argparse
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err  # one line
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.parametrize("flags, needles", [
    (["--eval-seeds", BIG], ["--eval-seeds 1000000000", "GiB", "memory limit"]),
    (["--final-seeds", BIG], ["--final-seeds 1000000000", "GiB", "memory limit"]),
    (["--method", "cma", "--population", "100000000"], ["--population 100000000", "GiB", "memory limit"]),
    (["--method", "ga", "--population", "100000000"], ["--population 100000000", "GiB"]),
    (["--workers", "500"], ["--workers", "= 500", "cores"]),
])
def test_requests_too_big_for_the_machine_are_refused_up_front(flags, needles, tmp_path, capsys):
    out = tmp_path / "run"
    _refused(["optimize", *flags, *TINY, "--out", str(out)], capsys, *needles)
    assert not out.exists()


def test_reproduce_refuses_a_billion_seeds_before_listing_them(tmp_path, capsys):
    _refused(["reproduce", "--seeds", BIG, "--out", str(tmp_path / "r")], capsys, "--seeds 1000000000", "GiB")
    assert not (tmp_path / "r").exists()


def test_simulate_refuses_a_device_or_a_fifo_as_rules_without_reading_it(tmp_path, capsys):
    _refused(["simulate", "--rules", "/dev/zero", "--no-gif"], capsys, "/dev/zero", "not a regular file")
    fifo = tmp_path / "rules.fifo"
    os.mkfifo(fifo)
    done = []
    thread = threading.Thread(target=lambda: done.append(main(["simulate", "--rules", str(fifo), "--no-gif"])),
                              daemon=True)
    thread.start()
    thread.join(20)
    assert done == [2]  # refused, not blocked on open() for ever
    assert "not a regular file" in capsys.readouterr().err
    big = tmp_path / "big.json"
    big.write_bytes(b" " * (2**20 + 1))
    _refused(["simulate", "--rules", str(big), "--no-gif"], capsys, "big.json", "more than a rules file can be")


def test_out_that_is_empty_or_a_dangling_history_link_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _refused(["optimize", "--out", "", *TINY], capsys, "--out: is empty")
    _refused(["optimize", "--resume", " ", *TINY], capsys, "--resume: is empty")
    assert list(tmp_path.iterdir()) == []  # nothing written into the current folder
    with pytest.raises(ValueError, match="--out is empty"):
        optimizers.tune("random", "", progress=False)
    out = tmp_path / "run"
    out.mkdir()
    outside = tmp_path / "outside.jsonl"
    (out / "history.jsonl").symlink_to(outside)  # dangling: exists() is False, the link is there
    _refused(["optimize", "--generations", "1", "--population", "4", "--eval-seeds", "1", "--final-seeds", "0",
              *TINY, "--out", str(out)], capsys, "already holds history.jsonl")
    assert not outside.exists() and not (out / "run.json").exists()


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = dict(line.split(":\t", 1) for line in (entry / "status").read_text().splitlines()
                              if ":\t" in line)
            except OSError:
                continue
            parents[int(entry.name)] = int(fields.get("PPid", "0").strip())
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        state = [line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("State:")]
    except OSError:
        return False
    return not state or "Z" not in state[0].split(":", 1)[1]  # a zombie has exited


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_a_sigkilled_run_leaves_no_pool_worker_or_resource_tracker(tmp_path):
    out = tmp_path / "run"
    children: set[int] = set()
    cmd = [sys.executable, "-m", "optimizers.cli", "optimize", "--workers", "2", "--generations", "30",
           "--population", "4", "--eval-seeds", "2", "--final-seeds", "0", *TINY, "--out", str(out)]
    kill_after_lines(cmd, out, after_lines=1, on_kill=lambda proc: children.update(_descendants(proc.pid)))
    assert len(children) >= 2  # the two workers (and the resource tracker)
    deadline = time.monotonic() + 15
    while any(_alive(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in children if _alive(p)]


RUN = dict(generations=2, population=4, eval_seeds=1, final_seeds=0, sizes=(5,), sim={"time_limit": 10.0})


@pytest.fixture(scope="module")
def finished_runs(tmp_path_factory):
    """A finished tiny CMA-ES and GA run (copied by each test that damages one)."""
    base = tmp_path_factory.mktemp("runs")
    return {m: optimizers.tune(m, base / m, progress=False, **RUN).out_dir for m in ("cma", "ga")}


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_a_run_folder_in_use_is_refused(tmp_path, capsys):
    from optimizers.tuning import RunLock

    out = tmp_path / "run"
    out.mkdir()
    lock = RunLock(out)  # another run holds the folder
    try:
        _refused(["optimize", "--generations", "1", "--population", "4", "--eval-seeds", "1", "--final-seeds", "0",
                  *TINY, "--out", str(out)], capsys, "in use by another run")
        assert not (out / "run.json").exists() and not (out / "history.jsonl").exists()
    finally:
        lock.release()


def test_two_runs_started_together_into_one_folder_one_is_refused(tmp_path):
    out = tmp_path / "same"
    cmd = [sys.executable, "-m", "optimizers.cli", "optimize", "--generations", "3", "--population", "4",
           "--eval-seeds", "1", "--final-seeds", "0", *TINY, "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    codes = sorted(p.wait(timeout=120) for p in procs)
    errors = " ".join(p.stderr.read() for p in procs)
    assert codes == [0, 2], errors
    assert "in use by another run" in errors or "already holds" in errors
    lines = (out / "history.jsonl").read_text().splitlines()
    assert [json.loads(line)["generation"] for line in lines] == [0, 1, 2, 3]  # the GA: 0 + 3; one run's history, not two


@pytest.mark.parametrize("method, key, value", [("cma", "objective", "NaN"), ("cma", "objective", "Infinity"),
                                                 ("ga", "pygad_fitness", "NaN"), ("ga", "scores", "-Infinity")])
def test_a_history_line_with_a_non_finite_number_is_refused_naming_the_line(finished_runs, tmp_path, method, key,
                                                                              value):
    run = _copy(finished_runs[method], tmp_path / "run")
    lines = (run / "history.jsonl").read_text().splitlines()
    rec = json.loads(lines[1])
    rec[key][0] = 0.0  # placeholder, replaced by the bare JSON token below
    text = json.dumps(rec).replace(f'"{key}": [0.0', f'"{key}": [{value}', 1)
    (run / "history.jsonl").write_text("\n".join([lines[0], text, *lines[2:]]) + "\n")
    with pytest.raises(ValueError, match=rf"history.jsonl: line 2: {key} holds a value that is not a finite number"):
        optimizers.tune(None, run, resume=True, progress=False)


def test_cma_resume_checks_the_best_is_in_the_population_and_the_seeds(finished_runs, tmp_path):
    run = _copy(finished_runs["cma"], tmp_path / "run")
    lines = (run / "history.jsonl").read_text().splitlines()

    def resume_with(change) -> None:
        rec = json.loads(lines[0])
        change(rec)
        (run / "history.jsonl").write_text("\n".join([json.dumps(rec), *lines[1:]]) + "\n")
        optimizers.tune(None, run, resume=True, progress=False)

    with pytest.raises(ValueError, match="line 1: best_weights is not a member"):
        resume_with(lambda r: r.update(best_weights=[0.5] * 20))
    with pytest.raises(ValueError, match="line 1: its eval_seeds are not this run's"):
        resume_with(lambda r: r.update(eval_seeds=[10001]))


def test_resume_takes_the_machine_settings_from_the_command_line_never_from_run_json(finished_runs, tmp_path,
                                                                                      monkeypatch):
    run = _copy(finished_runs["cma"], tmp_path / "run")
    info = json.loads((run / "run.json").read_text())
    info["config"].update(backend="ray", ray_address="10.255.255.1:6379", workers=1000000)
    (run / "run.json").write_text(json.dumps(info))
    seen = []
    import optimizers.tuning as tuning

    real = tuning.make_evaluator
    monkeypatch.setattr(tuning, "make_evaluator", lambda spec, workers, backend, address: (
        seen.append((workers, backend, address)), real(spec, workers, backend, address))[1])
    before = json.loads((finished_runs["cma"] / "best_rules.json").read_text())["weights"]
    res = optimizers.tune(None, run, resume=True, progress=False)  # a finished run: re-finalised, locally
    assert seen == [(1, "local", None)] and res.method == "cma"
    assert json.loads((run / "best_rules.json").read_text())["weights"] == before
    assert main(["optimize", "--resume", str(run), "--workers", "2", "--no-progress"]) == 0
    assert seen[-1] == (2, "local", None)


def test_a_refused_evaluator_leaves_no_run_json(tmp_path, monkeypatch):
    import optimizers.tuning as tuning

    def refuse(*args):  # what RayEvaluator does with more actors than the cluster has CPUs
        raise ValueError("8 Ray actors x 1 CPU need 8 CPUs, but the Ray cluster has 2")

    monkeypatch.setattr(tuning, "make_evaluator", refuse)
    with pytest.raises(ValueError, match="8 CPUs"):
        optimizers.tune("cma", tmp_path / "run", progress=False, **RUN)
    assert not (tmp_path / "run").exists()
