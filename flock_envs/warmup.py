"""Compile (or load) the simulator's kernels ahead of the first run: ``python -m flock_envs.warmup``.

numba compiles each kernel the first time it runs in a fresh environment (a new clone,
a new Python, an emptied ``__pycache__``) and caches the machine code next to the
sources; later processes load it in about a second. Run this once after installing (or
after pulling changes to the kernels) and the first ``evaluate`` starts at once instead
of paying the compilation (about 75 s of CPU on this project's 2-core machine).

``--parallel`` compiles the action step in a second process while this one compiles the
sensing step (the two do not depend on each other), then flies one tiny episode here,
which compiles the run loop around them and loads the two from the cache. It only pays
on a machine with two idle cores: on a shared, busy one it measured slower than serial
(``scripts/bench_sim.py --cold-start both``), so serial is the default. Results never
depend on it: it only fills numba's cache.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

#: The parts :func:`warmup` may hand to a second process: name -> what it compiles.
PARTS = {"act": "the action step (Simulator.step with a given velocity change)"}


def _tiny_simulator():
    from .dynamics import Simulator
    from .evaluate import spawn_batch
    from .params import SimConfig
    from .scenarios import resolve_layouts

    cfg = SimConfig(time_limit=1.0)
    layouts = resolve_layouts("tunnel", 4, cfg, [0])
    return Simulator(layouts, cfg, spawn_batch(layouts, 4, cfg, [0]))


def compile_part(name: str) -> None:
    """Compile (or load) the kernels of part ``name`` of :data:`PARTS` in this process."""
    if name == "act":
        sim = _tiny_simulator()
        sim.step(dv=np.zeros((1, 4, 2)))
    else:
        raise ValueError(f"unknown warm-up part {name!r}; parts: {sorted(PARTS)}")


def warmup(parallel: bool | None = False) -> dict[str, float]:
    """Compile (or load from numba's cache) every kernel the default ``evaluate`` runs.

    Args:
        parallel: compile the action step in a second process meanwhile (default False:
            it only pays with two idle cores; None: when this machine has more than one core).

    Returns:
        Wall seconds by phase: ``sense`` (this process), ``act`` (the second process, when
        ``parallel``, else here), ``run`` (the compiled loop and one tiny episode), ``total``.
    """
    from . import BREAM, evaluate

    if parallel is None:
        parallel = (os.cpu_count() or 1) > 1
    t0 = time.perf_counter()
    child = None
    if parallel:
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        child = subprocess.Popen([sys.executable, "-m", "flock_envs.warmup", "--part", "act"], env=env)
    times: dict[str, float] = {}
    sim = _tiny_simulator()
    sim.sensing()
    times["sense"] = time.perf_counter() - t0
    if child is not None:
        if child.wait() != 0:
            raise RuntimeError(f"the warm-up process compiling {PARTS['act']} failed (exit {child.returncode})")
    else:
        compile_part("act")
    times["act"] = time.perf_counter() - t0
    evaluate(BREAM, n_agents=4, seeds=1, time_limit=2.0)
    times["run"] = time.perf_counter() - t0
    times["total"] = times["run"]
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parallel", action="store_true",
                        help="compile the action step in a second process meanwhile (pays with two idle cores)")
    parser.add_argument("--part", choices=sorted(PARTS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.part:
        compile_part(args.part)
        return 0
    times = warmup(parallel=args.parallel)
    print(f"flock_envs kernels ready in {times['total']:.1f} s "
          f"(sensing {times['sense']:.1f} s, action {times['act']:.1f} s, run loop {times['run']:.1f} s, cumulative)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
