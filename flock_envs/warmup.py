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

**The first simulator of a process compiles in a child process** (:func:`ensure_cached`).
Kernels that numba compiled in the running process were measured to run about 1.5x slower
than the same kernels loaded from its cache by a later process (this 2-core machine: the
run loop at N=100, B=32 flew 1.64 M agent-steps/s in the process that compiled it, 2.52 M in
the next one; the cause is not established). So when the cache lacks the kernels, the
first :class:`~flock_envs.dynamics.Simulator` runs this module in a child process, waits
for it and loads what it cached (the child compiles in two processes, ``--parallel``, when
the machine has at least 1.5 idle cores right then): a first session, a CI run or a
tuning run started on a fresh install flies at full speed from its first episode, for about
2 s more of start-up.
``FLOCK_ENVS_COMPILE=here`` compiles in the running process instead (numba's default).
Processes that start together (pool workers, pytest-xdist) take turns through a lock file
in numba's cache folder, so the kernels are compiled once.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
import warnings

import numpy as np

#: Where the kernels are compiled when numba's cache lacks them: ``child`` (default: a child
#: process fills the cache, this one loads it) or ``here`` (this process, numba's default).
COMPILE_ENV = "FLOCK_ENVS_COMPILE"
COMPILE_WHERE = ("child", "here")
_ensured = False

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


def _cached(dispatcher) -> bool | None:
    """Whether numba's cache holds code of ``dispatcher`` for this CPU and its current source.

    None when that cannot be told (caching off, or numba's cache internals not as expected)."""
    try:
        index = dispatcher._cache._cache_file._load_index()  # {} when missing or stale
        magic = dispatcher.targetctx.codegen().magic_tuple()
        return any(key[1] == magic for key in index)
    except Exception:
        return None


@contextlib.contextmanager
def _turn(folder: str):
    """Hold an exclusive lock on ``folder``/flock_envs_compile.lock; without one where fcntl is
    missing (Windows) or the lock file cannot be opened or locked (another user's, NFS)."""
    try:
        import fcntl

        os.makedirs(folder, exist_ok=True)
        fd = os.open(os.path.join(folder, "flock_envs_compile.lock"), os.O_RDONLY | os.O_CREAT, 0o666)
    except (ImportError, OSError):
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass  # no lock to be had: processes starting together may then compile twice
        yield
    finally:
        os.close(fd)  # (releases the lock)


def idle_cores() -> float:
    """This machine's cores minus the runnable threads of other processes (the most of three
    readings of ``/proc/loadavg``, 50 ms apart; elsewhere the 1-minute load average; 0 where
    neither can be read)."""
    from .threads import other_runnable_threads

    readings = []
    for k in range(3):
        if k:
            time.sleep(0.05)
        readings.append(other_runnable_threads())
    try:
        busy = max(readings) if None not in readings else os.getloadavg()[0]
    except (AttributeError, OSError):
        return 0.0
    return (os.cpu_count() or 1) - busy


def _compiler_child(*args: str) -> tuple[list[str], dict[str, str]]:
    """The command line and environment of a child process that runs this module with ``args``
    and compiles in itself (``FLOCK_ENVS_COMPILE=here``), importing this very checkout (its root
    first on ``PYTHONPATH``; ``-P``: not the working folder first)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, COMPILE_ENV: "here",
           "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    isolate = ["-P"] if sys.version_info >= (3, 11) else []
    return [sys.executable, *isolate, "-m", "flock_envs.warmup", *args], env


#: The longest a child may compile before this process gives up on it and compiles itself.
CHILD_TIMEOUT_S = 1800.0


def ensure_cached() -> None:
    """Fill numba's cache in a child process when it lacks the kernels (see the module docstring).

    Called by :func:`~flock_envs.evaluate` and every :class:`~flock_envs.dynamics.Simulator`;
    only the first call of a process does anything. With ``FLOCK_ENVS_COMPILE=here``, where
    the cache state cannot be read, or where no Python interpreter can be started (a frozen
    application), it does nothing: numba then compiles in this process, as it would anyway. A
    child that fails, times out or leaves the cache without the kernels is reported in a
    warning, and this process compiles instead.
    """
    global _ensured
    if _ensured:
        return
    where = os.environ.get(COMPILE_ENV, "child")
    if where not in COMPILE_WHERE:
        raise ValueError(f"{COMPILE_ENV}={where!r}: expected one of {list(COMPILE_WHERE)}")
    _ensured = True
    if where == "here" or not sys.executable or getattr(sys, "frozen", False):
        return
    from .dynamics import _run_kernel

    if _cached(_run_kernel) is not False:
        return
    with _turn(_run_kernel._cache._cache_path):
        if _cached(_run_kernel):  # another process compiled them meanwhile
            return
        if sys.stderr.isatty():
            print("flock_envs: compiling the simulator's kernels once, in a child process "
                  "(about a minute; numba caches them) ...", file=sys.stderr, flush=True)
        try:
            split = ["--parallel"] if idle_cores() >= 1.5 else []  # (measured: 61 s against 84 s, 2 idle cores)
            argv, env = _compiler_child("--quiet", *split)
            out = subprocess.run(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 timeout=CHILD_TIMEOUT_S)
            problem = f"failed (exit {out.returncode}): {out.stderr[-500:]}" if out.returncode else None
        except (OSError, subprocess.TimeoutExpired) as exc:
            problem = f"could not finish ({exc})"
    if problem is None and not _cached(_run_kernel):
        problem = "finished, but numba's cache still lacks the kernels"
    if problem is not None:
        warnings.warn(f"flock_envs: compiling the kernels in a child process {problem}; "
                      f"compiling them in this process instead", RuntimeWarning, stacklevel=2)


def compile_part(name: str) -> None:
    """Compile (or load) the kernels of part ``name`` of :data:`PARTS` in this process."""
    global _ensured
    _ensured = True  # this process is the compiler: no child of its own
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
    from .params import SimConfig
    from .scenarios import resolve_layouts

    global _ensured
    _ensured = True  # this process is the compiler: no child of its own
    if parallel is None:
        parallel = (os.cpu_count() or 1) > 1
    t0 = time.perf_counter()
    child = None
    if parallel:
        argv, env = _compiler_child("--part", "act")
        child = subprocess.Popen(argv, env=env)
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
    resolve_layouts("random", 4, SimConfig(), [0])  # the procedural maps' generation and checks
    times["run"] = time.perf_counter() - t0
    times["total"] = times["run"]
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parallel", action="store_true",
                        help="compile the action step in a second process meanwhile (pays with two idle cores)")
    parser.add_argument("--part", choices=sorted(PARTS), help=argparse.SUPPRESS)
    parser.add_argument("--quiet", action="store_true", help="print nothing (the child of ensure_cached)")
    args = parser.parse_args(argv)
    os.environ[COMPILE_ENV] = "here"  # this process compiles (``-m`` loads this module twice: a flag would not do)
    if args.part:
        compile_part(args.part)
        return 0
    times = warmup(parallel=args.parallel)
    if not args.quiet:
        print(f"flock_envs kernels ready in {times['total']:.1f} s "
              f"(sensing {times['sense']:.1f} s, action {times['act']:.1f} s, run loop {times['run']:.1f} s, "
              f"cumulative)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
