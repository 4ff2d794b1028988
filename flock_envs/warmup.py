"""Compile (or load) the simulator's kernels ahead of the first run: ``python -m flock_envs.warmup``.

numba compiles each kernel the first time it runs in a fresh environment (a new clone,
a new Python, an emptied ``__pycache__``) and caches the machine code next to the
sources; later processes load it in about a second. Run this once after installing (or
after pulling changes to the kernels) and the first ``evaluate`` starts at once instead
of paying the compilation (about a minute of CPU on this project's 2-core machine).

The kernels come in two groups, one per rule model (:data:`MODELS`): eq. (1)'s (sensing,
action, the run loop, the procedural maps' checks) and ``gflock-brake``'s (its braking
kernel and the run loop that calls it). numba prunes the braking call from eq. (1)'s loop,
so a session that only flies the paper's model never compiles the second group;
``--model NAME`` compiles one group, the default both.

``--parallel`` compiles the action step (with the perception and the maps' checks) in a
second process while this one compiles the sensing step (the two do not depend on each
other), then flies one tiny episode here, which compiles the run loop around them and loads
the rest from the cache. It only pays on a machine with two idle cores: on a shared, busy
one it measured slower than serial (``scripts/bench_sim.py --cold-start both``), so serial
is the default. Results never depend on it: it only fills numba's cache. A compiling
process also makes numba's copy propagation linear (:func:`faster_copy_propagation`).

**The first simulator of a process compiles in a child process** (:func:`ensure_cached`).
Kernels that numba compiled in the running process were measured to run about 1.5x slower
than the same kernels loaded from its cache by a later process (this 2-core machine: the
run loop at N=100, B=32 flew 1.64 M agent-steps/s in the process that compiled it, 2.52 M in
the next one; the cause is not established). So when the cache lacks a model's kernels, the
first :class:`~flock_envs.dynamics.Simulator` to fly that model runs this module in a child
process, waits for it and loads what it cached (eq. (1)'s group compiles in two processes,
``--parallel``, when the machine has at least 1.5 idle cores right then): a first session, a
CI run or a tuning run started on a fresh install flies at full speed from its first
episode, for about 2 s more of start-up.
``FLOCK_ENVS_COMPILE=here`` compiles in the running process instead (numba's default).
Processes that start together (pool workers, pytest-xdist) take turns through a lock file
in numba's cache folder, so the kernels are compiled once.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import subprocess
import sys
import time
import types
import warnings

import numpy as np

#: Where the kernels are compiled when numba's cache lacks them: ``child`` (default: a child
#: process fills the cache, this one loads it) or ``here`` (this process, numba's default).
COMPILE_ENV = "FLOCK_ENVS_COMPILE"
COMPILE_WHERE = ("child", "here")
#: The rule models whose kernels :func:`ensure_cached` has seen to in this process.
_ensured: set[str] = set()
#: This module compiles in this process (:func:`warmup`, :func:`compile_part`): it starts no child.
#: (A ``python -m flock_envs.warmup`` child is kept from starting children of its own by
#: ``FLOCK_ENVS_COMPILE=here``, which ``main`` sets: ``-m`` runs this file as ``__main__``, a
#: second copy of the module.) :func:`warmup` is meant for a process of its own: a process that
#: called it compiles any group it still lacks itself, with the slower in-process code.
_compiler = False

#: The kernel groups, by rule model: each is compiled when a process first flies that model.
#: ``gflock`` (eq. (1) alone): sensing, action, the run loop and the procedural maps' checks;
#: ``gflock-brake``: its braking kernel and the run loop that calls it (numba prunes that call
#: from eq. (1)'s loop, so a paper-model session never compiles it).
MODELS = ("gflock", "gflock-brake")

#: The parts :func:`compile_part` compiles: name -> what.
PARTS = {"act": "the action step (Simulator.step with a given velocity change), the perception and the "
                "procedural maps' checks",
         "gflock-brake": "the gflock-brake model's braking kernel and its compiled loop"}


def _tiny_simulator(**config):
    from .dynamics import Simulator
    from .evaluate import spawn_batch
    from .params import SimConfig
    from .scenarios import resolve_layouts

    cfg = SimConfig(time_limit=1.0, **config)
    layouts = resolve_layouts("tunnel", 4, cfg, [0])
    return Simulator(layouts, cfg, spawn_batch(layouts, 4, cfg, [0]))


def _cached(dispatcher, model: str | None = None) -> bool | None:
    """Whether numba's cache holds code of ``dispatcher`` for this CPU and its current source
    (of ``_run_kernel``: for rule model ``model``, when given, told by its last argument: None
    for ``gflock``, the braking terms for ``gflock-brake``).

    None when that cannot be told (caching off, or numba's cache internals not as expected)."""
    try:
        from numba.core import types as nbtypes

        index = dispatcher._cache._cache_file._load_index()  # {} when missing or stale
        magic = dispatcher.targetctx.codegen().magic_tuple()
        return any(key[1] == magic and (model is None or isinstance(key[0][-1], nbtypes.NoneType) == (model == "gflock"))
                   for key in index)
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


def ensure_cached(model: str = "gflock") -> None:
    """Fill numba's cache in a child process when it lacks the kernels of rule model ``model``
    (one of :data:`MODELS`; see the module docstring).

    Called by :func:`~flock_envs.evaluate` and every :class:`~flock_envs.dynamics.Simulator`
    (``gflock``), and by a simulator's first ``gflock-brake`` flight; only the first call of a
    process for a model does anything. With ``FLOCK_ENVS_COMPILE=here``, where the cache state
    cannot be read, or where no Python interpreter can be started (a frozen application), it
    does nothing: numba then compiles in this process, as it would anyway. A child that fails,
    times out or leaves the cache without the kernels is reported in a warning, and this
    process compiles instead.
    """
    if model not in MODELS:
        raise ValueError(f"no kernel group for rule model {model!r}; groups: {list(MODELS)}")
    if model in _ensured or _compiler:
        return
    where = os.environ.get(COMPILE_ENV, "child")
    if where not in COMPILE_WHERE:
        raise ValueError(f"{COMPILE_ENV}={where!r}: expected one of {list(COMPILE_WHERE)}")
    _ensured.add(model)
    if where == "here" or not sys.executable or getattr(sys, "frozen", False):
        return
    from .dynamics import _run_kernel

    if _cached(_run_kernel, model) is not False:
        return
    with _turn(_run_kernel._cache._cache_path):
        if _cached(_run_kernel, model):  # another process compiled them meanwhile
            return
        if sys.stderr.isatty():
            print(f"flock_envs: compiling the {model} kernels once, in a child process "
                  "(under a minute; numba caches them) ...", file=sys.stderr, flush=True)
        try:
            # eq. (1)'s group splits in two processes on idle cores (measured: 37-41 s against 61 s serial)
            split = ["--parallel"] if model == "gflock" and idle_cores() >= 1.5 else []
            argv, env = _compiler_child("--quiet", "--model", model, *split)
            out = subprocess.run(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 timeout=CHILD_TIMEOUT_S)
            problem = f"failed (exit {out.returncode}): {out.stderr[-500:]}" if out.returncode else None
        except (OSError, subprocess.TimeoutExpired) as exc:
            problem = f"could not finish ({exc})"
    if problem is None and not _cached(_run_kernel, model):
        problem = "finished, but numba's cache still lacks the kernels"
    if problem is not None:
        warnings.warn(f"flock_envs: compiling the {model} kernels in a child process {problem}; "
                      f"compiling them in this process instead", RuntimeWarning, stacklevel=2)


def _immutable_name(x) -> bool:
    """A variable name, or a tuple of them (what numba's copy and alias tables hold)."""
    return type(x) is str or (type(x) is tuple and all(type(e) is str for e in x))


def _copy_of_sets(value):
    """``copy.deepcopy`` for numba's data-flow tables (see :func:`faster_copy_propagation`)."""
    if type(value) is dict and all(type(v) is set and _immutable_name(next(iter(v), ""))
                                   for v in value.values()):
        return {k: set(v) for k, v in value.items()}
    return copy.deepcopy(value)


def faster_copy_propagation() -> bool:
    """Make numba's copy propagation copy its tables in linear time (in this, the compiling, process).

    numba's ``ir_utils.copy_propagate`` deep-copies its table of copies (block label -> set of
    ``(lhs, rhs)`` variable-name pairs) at every round of its fixed-point iteration; on these
    large inlined kernels that deep copy was 11 s of the 80 s a first ``evaluate`` compiled
    (measured with an empty cache, one thread). The names are strings and their pairs tuples:
    immutable, so a new set per block is the same deep copy, and the compiled code is the same
    (the golden fingerprints and the fresh-compile check hold). Anything else goes to
    ``copy.deepcopy``. Returns False, changing nothing, where numba's module is not as expected.
    """
    try:
        from numba.core import ir_utils
    except ImportError:
        return False
    if getattr(ir_utils, "copy", None) is not copy:
        return getattr(getattr(ir_utils, "copy", None), "deepcopy", None) is _copy_of_sets  # (already made)
    shim = types.ModuleType("copy")  # the copy module as it is, but for deepcopy
    shim.__dict__.update(vars(copy))
    shim.deepcopy = _copy_of_sets
    ir_utils.copy = shim
    return True


def _become_compiler() -> None:
    """Mark this process as the one that compiles: no child of its own, numba's copy
    propagation in linear time (:func:`faster_copy_propagation`)."""
    global _compiler
    _compiler = True
    faster_copy_propagation()


def compile_part(name: str) -> None:
    """Compile (or load) the kernels of part ``name`` of :data:`PARTS` in this process."""
    if name not in PARTS:  # before this process is marked the compiler: a bad name changes nothing
        raise ValueError(f"unknown warm-up part {name!r}; parts: {sorted(PARTS)}")
    _become_compiler()
    if name == "act":  # and what the sensing step calls, so that its compile loads them
        from .params import SimConfig
        from .realism import perceive
        from .scenarios import resolve_layouts

        noisy = _tiny_simulator(position_noise=0.1)  # (perception on: its arguments' types are the same)
        S = noisy.state.arrays()
        perceive(0, S.pos, S.vel, noisy.state.active, S.key, noisy.real_params(), noisy._percept)
        _tiny_simulator().step(dv=np.zeros((1, 4, 2)))
        resolve_layouts("random", 4, SimConfig(), [0])  # the procedural maps' generation and checks
    elif name == "gflock-brake":  # the Python path's braking step, then the compiled loop's
        from . import brian_robust, evaluate

        evaluate(brian_robust(), n_agents=4, seeds=1, time_limit=2.0)


def warmup(parallel: bool | None = False, models: tuple[str, ...] = MODELS) -> dict[str, float]:
    """Compile (or load from numba's cache) every kernel that ``evaluate`` runs for ``models``.

    Args:
        parallel: compile eq. (1)'s action step in a second process meanwhile (default False:
            it only pays with two idle cores; None: when this machine has more than one core).
        models: the rule models (of :data:`MODELS`) whose kernels to compile.

    Returns:
        Wall seconds by phase, cumulative: ``sense`` (this process), ``act`` (the second
        process, when ``parallel``, else here), ``run`` (the compiled loop, one tiny episode and
        the procedural maps), ``brake`` (the ``gflock-brake`` kernels), ``total``; a phase of a
        model not asked for takes no time.
    """
    from . import BREAM, evaluate

    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise ValueError(f"no kernel group for rule model(s) {unknown}; groups: {list(MODELS)}")
    _become_compiler()
    if parallel is None:
        parallel = (os.cpu_count() or 1) > 1
    t0 = time.perf_counter()
    times: dict[str, float] = {}
    if "gflock" in models:
        child = None
        if parallel:
            argv, env = _compiler_child("--part", "act")
            child = subprocess.Popen(argv, env=env)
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
    else:
        times["sense"] = times["act"] = times["run"] = 0.0
    if "gflock-brake" in models:
        compile_part("gflock-brake")
    times["brake"] = time.perf_counter() - t0
    times["total"] = times["brake"]
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parallel", action="store_true",
                        help="compile the action step in a second process meanwhile (pays with two idle cores)")
    parser.add_argument("--model", choices=MODELS, action="append",
                        help="only the kernels of this rule model (repeatable; default: every model)")
    parser.add_argument("--part", choices=sorted(PARTS), help=argparse.SUPPRESS)
    parser.add_argument("--quiet", action="store_true", help="print nothing (the child of ensure_cached)")
    args = parser.parse_args(argv)
    os.environ[COMPILE_ENV] = "here"  # this process compiles (``-m`` loads this module twice: a flag would not do)
    if args.part:
        compile_part(args.part)
        return 0
    times = warmup(parallel=args.parallel, models=tuple(args.model or MODELS))
    if not args.quiet:
        print(report(times))
    return 0


def report(times: dict[str, float]) -> str:
    """One line of :func:`warmup`'s phases."""
    return (f"flock_envs kernels ready in {times['total']:.1f} s (sensing {times['sense']:.1f} s, action "
            f"{times['act']:.1f} s, run loop {times['run']:.1f} s, gflock-brake {times['brake']:.1f} s, cumulative)")


if __name__ == "__main__":
    raise SystemExit(main())
