"""The thread and load policy: how numba's workers wait, how many a run uses, who flies which episodes.

**How numba's worker threads wait** (set before numba starts its threading layer).

numba's ``omp`` layer (GNU OpenMP here) lets idle workers spin for a while after every
parallel region (``GOMP_SPINCOUNT``, 300,000 turns by default) before they sleep. On an
idle machine that saves a wake-up per region; on a busy one a spinning worker takes the
core another process, or this process's own main thread, needs, and every region waits
for the slowest worker: the collapse measured on a shared 2-core machine (10-150x slower
than one thread). So, unless you chose a policy yourself (``OMP_WAIT_POLICY`` or
``GOMP_SPINCOUNT`` already set), importing :mod:`flock_envs` sets a short spin
(:data:`SPIN_COUNT`, see :func:`apply_wait_policy`). It must happen before numba first
runs a parallel kernel, so import ``flock_envs`` first; ``FLOCK_ENVS_WAIT_POLICY=numba``
keeps OpenMP's defaults. ``scripts/bench_sim.py --contention 2`` measures both.

**How many threads a run uses** (:func:`threads_wanted`, :func:`episode_workers`): small
batches run on one thread; ``Simulator.run`` flies groups of whole episodes side by side on
a pool of threads (:func:`episode_workers`), or spreads every step over numba's threads
(``FLOCK_ENVS_PARALLEL=steps``), reading the machine's load (:func:`other_runnable_threads`)
so that a crowded machine gets one thread (``FLOCK_ENVS_THREADS``).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import os
import time

#: ``FLOCK_ENVS_WAIT_POLICY``: ``short`` (default) or ``numba`` (leave OpenMP's defaults).
WAIT_POLICY_ENV = "FLOCK_ENVS_WAIT_POLICY"
#: Spin turns of an idle OpenMP worker before it sleeps (``GOMP_SPINCOUNT``).
SPIN_COUNT = "10000"


def apply_wait_policy() -> str:
    """Set the OpenMP wait policy in the environment, unless the user set one; returns what applies."""
    setting = os.environ.get(WAIT_POLICY_ENV, "short").strip().lower()
    if setting not in ("short", "numba"):
        raise ValueError(f"{WAIT_POLICY_ENV} must be 'short' or 'numba', got {setting!r}")
    if "OMP_WAIT_POLICY" in os.environ or "GOMP_SPINCOUNT" in os.environ:
        return "user: " + ", ".join(f"{k}={os.environ[k]}" for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
                                    if k in os.environ)
    if setting == "short":
        os.environ["GOMP_SPINCOUNT"] = SPIN_COUNT
        return f"GOMP_SPINCOUNT={SPIN_COUNT}"
    return "numba defaults"


#: What :func:`apply_wait_policy` applied when :mod:`flock_envs` was imported.
WAIT_POLICY = apply_wait_policy()


def _nb():
    """numba, imported when first needed: importing it here at the top would come before
    :data:`WAIT_POLICY` is applied (numba reads the environment when it starts its threads)."""
    import numba

    return numba


#: Batches with fewer robots than this run the kernels on one thread: below it, waking
#: numba's worker threads costs more than it saves (and a busy machine makes it worse).
SERIAL_BELOW = 512


#: ``FLOCK_ENVS_THREADS``: ``auto`` (default) picks the thread count from the cores other
#: processes leave free at the start of each run; an int N >= 1 always uses N (at most numba's).
THREADS_ENV = "FLOCK_ENVS_THREADS"


def _own_running_threads() -> int:
    """Threads of this process that are runnable now (``/proc/self/task/*/stat`` state ``R``)."""
    count = 0
    for task in os.scandir("/proc/self/task"):
        try:
            with open(f"{task.path}/stat") as fh:
                count += fh.read().rsplit(")", 1)[1].split()[0] == "R"
        except (OSError, IndexError):
            continue
    return max(1, count)


def other_runnable_threads() -> int | None:
    """Runnable threads of other processes right now (Linux), or None elsewhere.

    The fourth field of ``/proc/loadavg`` counts the runnable threads of the whole machine
    at this instant; this process's own (the caller, numba workers still spinning from the
    last run) are taken off, so only other work counts.
    """
    try:
        with open("/proc/loadavg") as fh:
            running = int(fh.read().split()[3].split("/")[0])
        return max(0, running - _own_running_threads())
    except (OSError, ValueError, IndexError):
        return None


#: How long (s) a reading of the other processes' runnable threads is reused: a Python step
#: loop (the PettingZoo face) would otherwise read ``/proc`` at every step (about 100 us).
LOAD_READING_TTL = 0.5
_last_reading: list = [-math.inf, None]  # [time.monotonic() of the reading, its value]


def _recent_other_threads() -> int | None:
    """:func:`other_runnable_threads`, read at most every :data:`LOAD_READING_TTL` seconds."""
    now = time.monotonic()
    if now - _last_reading[0] > LOAD_READING_TTL:
        _last_reading[:] = [now, other_runnable_threads()]
    return _last_reading[1]


#: ``auto`` keeps all of numba's threads while they and the other processes' runnable threads
#: come to at most this many per core; beyond it, one thread.
OVERSUBSCRIPTION = 2


def threads_wanted(n_robots: int) -> int:
    """The numba threads a run of ``n_robots`` (all episodes) should use.

    Small batches run on one thread (waking workers costs more than it saves). Larger ones
    use numba's configured count, unless (``auto``) the machine is crowded: when this
    run's threads and the other processes' runnable ones exceed :data:`OVERSUBSCRIPTION`
    per core, one thread. Measured on a
    2-core machine (``scripts/bench_sim.py --contention 2``): against two busy single-threaded
    processes both threads win (the idle workers sleep after a short spin, see
    :mod:`flock_envs.threads`, and the scheduler shares cores per thread); against two
    simulations that spin all their threads, one thread does (a thread that must share its
    core stalls every parallel region).
    """
    configured = _nb().get_num_threads()
    if n_robots < SERIAL_BELOW or configured == 1:
        return 1
    setting = os.environ.get(THREADS_ENV, "auto").strip().lower()
    if setting != "auto":
        try:
            wanted = int(setting)
        except ValueError:
            raise ValueError(f"{THREADS_ENV} must be 'auto' or an int >= 1, got {setting!r}") from None
        if wanted < 1:
            raise ValueError(f"{THREADS_ENV} must be 'auto' or an int >= 1, got {setting!r}")
        return min(wanted, _nb().config.NUMBA_NUM_THREADS)
    others = _recent_other_threads()
    if others is None:
        return configured
    crowded = others + configured > OVERSUBSCRIPTION * (os.cpu_count() or 1)
    return 1 if crowded else configured


#: ``Simulator.run`` flies one group of episodes per worker: more would cost more than uneven
#: lengths do, since every group pays numba's launch of the two parallel kernels at every step
#: (measured: 2 groups 0.15 s, 8 groups 0.20 s, 32 groups 0.35 s for the same 96 episodes).
#: Steps the episode groups of ``Simulator.run`` fly before the episodes still flying are
#: cut into groups again (a few dispatches per chunk against milliseconds of work).
REBALANCE_STEPS = 64
#: ``FLOCK_ENVS_PARALLEL``: ``episodes`` (default: ``Simulator.run`` flies groups of whole
#: episodes side by side, see :func:`episode_workers`) or ``steps`` (every step's kernels
#: spread over numba's threads, the way of one big swarm).
PARALLEL_ENV = "FLOCK_ENVS_PARALLEL"


def episode_workers(batch_size: int, n_robots: int) -> int:
    """Worker threads of ``Simulator.run`` that fly groups of whole episodes side by side.

    With more than one, each thread runs the compiled episode loop over its own episodes on
    one numba thread: no thread ever waits for another within a step, so a thread that has to
    share its core with other work slows only its own episodes (the per-step parallel kernels
    wait for their slowest thread at every step; on a busy 2-core machine that made them
    10-150x slower). Results are the same either way. One batch member, or fewer robots than
    :data:`SERIAL_BELOW`, or ``FLOCK_ENVS_PARALLEL=steps``, use the per-step path
    (:func:`threads_wanted`). The count is numba's thread count, or ``FLOCK_ENVS_THREADS=N``.
    """
    mode = os.environ.get(PARALLEL_ENV, "episodes").strip().lower()
    if mode not in ("episodes", "steps"):
        raise ValueError(f"{PARALLEL_ENV} must be 'episodes' or 'steps', got {mode!r}")
    if batch_size < 2 or n_robots < SERIAL_BELOW or mode == "steps":
        return 1
    setting = os.environ.get(THREADS_ENV, "auto").strip().lower()
    if setting == "auto":
        return min(batch_size, _nb().get_num_threads())
    return min(batch_size, threads_wanted(n_robots))


_POOLS: dict[int, concurrent.futures.ThreadPoolExecutor] = {}


def _pool(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """A pool of ``workers`` threads, made once per size and kept (threads that fly episode groups)."""
    if workers not in _POOLS:
        _POOLS[workers] = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="flock_envs")
    return _POOLS[workers]


@contextlib.contextmanager
def _threads_for(n_robots: int):
    """Run with :func:`threads_wanted` numba threads, restoring the caller's count after.

    Changing numba's thread count costs microseconds, so it is changed (and restored)
    only when the wanted count differs from the current one.
    """
    previous = _nb().get_num_threads()
    wanted = threads_wanted(n_robots)
    if wanted == previous:
        yield
        return
    _nb().set_num_threads(wanted)
    try:
        yield
    finally:
        _nb().set_num_threads(previous)
