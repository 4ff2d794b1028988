"""``python -m flock_envs.warmup``: compiles (or loads) the kernels, serially or in two processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flags", [[], ["--parallel"]])
def test_warmup_runs_and_reports_its_phases(flags):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    out = subprocess.run([sys.executable, "-m", "flock_envs.warmup", *flags], env=env, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("flock_envs kernels ready in ") and "sensing" in line and "run loop" in line


def test_an_unknown_warmup_part_is_named():
    from flock_envs.warmup import compile_part

    with pytest.raises(ValueError, match="unknown warm-up part 'everything'; parts: \\['act'\\]"):
        compile_part("everything")


def test_gflock_warmup_command():
    from optimizers.cli import main

    assert main(["warmup"]) == 0
