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
