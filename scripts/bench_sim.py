"""Throughput of the batched simulator (agent-steps per second) and of ``evaluate``.

Usage: python scripts/bench_sim.py [--quick] [--repeats K] [--sizes N ...] [--batches B ...]
                                   [--scenarios NAME ...] [--compare-at N B] [--big-swarms N ...]
                                   [--load K]

Each (N, B) cell steps B episodes of N robots flying BREAM from their start layout for a
fixed number of steps after one warm-up step, twice: as a Python loop of
``Simulator.step`` (the PettingZoo path) and as ``Simulator.run``, the same kernels in a
compiled loop (the path of ``evaluate``, the optimizers and both Gymnasium envs). Only
robots still in the flock (alive, not arrived) count as agent-steps. Each cell is measured
``--repeats`` times (fresh episodes each time) and reported as the median with the range,
since a shared machine's speed drifts from run to run. Then the run loop on each of
``--scenarios`` (default ``tunnel random moving``) at ``--compare-at N B`` (default 100 32), the
scenarios measured in turn within each repeat so that they meet the same machine speed;
``random`` flies a different procedural map in every episode of the batch, ``moving`` the paper's map
with three moving obstacles. The last line
reads ``agent_steps_per_s N=100 B=32: <median of the run loop>``. Before it, one swarm of each
``--big-swarms`` size (default 1,000, 100,000 and 1,000,000 robots) flies 100 steps (``--quick``: 20) of
the run loop in a fresh subprocess, which reports the cost per agent-step and its peak
resident memory (``resource.getrusage``), so the memory is that of one swarm alone. Then
(``--cold-start``) the first ``evaluate`` in a fresh process with an empty numba cache, without
and with ``python -m flock_envs.warmup``. The run ends with the four targets of issue 19 (fresh
maps, a million robots, the cold start, the throughput) and the machine's load.

``--load K`` starts K busy competitor processes (one spinning Python loop each) for the
whole run, to see how the threads degrade under contention; the first line names the
numba threading layer (``NUMBA_THREADING_LAYER``: ``workqueue``, ``omp``, ``tbb``) and the
thread count in use.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import flock_envs

from flock_envs import BREAM, evaluate
from flock_envs.dynamics import Simulator
from flock_envs.evaluate import spawn_batch
from flock_envs.params import ROBOTSIM_LIKE, SimConfig, check_int
from flock_envs.scenarios import resolve_layouts


def agent_steps_per_second(n_agents: int, batch: int, steps: int, compiled_loop: bool = False,
                           scenario: str = "tunnel", **config: float) -> float:
    """Agent-steps per second over ``steps`` steps after one warm-up step.

    ``compiled_loop=False`` times a Python loop of ``Simulator.step`` (the PettingZoo
    path); True times ``Simulator.run``, the same kernels in a compiled loop (the path of
    ``evaluate`` and both Gymnasium envs), stopped by the time limit after as many steps.
    ``config``: other SimConfig fields (e.g. the realism options).
    """
    cfg = SimConfig.from_kwargs(time_limit=(steps + 1) * SimConfig().dt, **config)
    seeds = list(range(batch))
    layouts = resolve_layouts(scenario, n_agents, cfg, seeds)  # one per episode (all equal for tunnel)
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n_agents, cfg, seeds))
    w = np.tile(BREAM, (batch, 1))
    sim.step(weights=w)  # warm-up (compilation, caches)
    start = time.perf_counter()
    if compiled_loop:
        sim.run(w)
    else:
        for _ in range(steps):
            sim.step(weights=w)
    elapsed = time.perf_counter() - start
    # count only robots that were active (in the flock) at the start of each timed step
    active = sim.series.n_active[:, 1:1 + steps].sum()
    return float(active) / elapsed


def one_swarm(n_agents: int, steps: int) -> dict[str, float]:
    """Fly one swarm of ``n_agents`` for ``steps`` run-loop steps (after a warm-up step) in this process.

    Returns the nanoseconds per agent-step (robots in the flock only) and this process's
    peak resident memory in MiB.
    """
    rate = agent_steps_per_second(n_agents, 1, steps, compiled_loop=True)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {"n_agents": n_agents, "steps": steps, "ns_per_agent_step": 1e9 / rate, "peak_rss_mib": peak_kib / 1024}


def big_swarm(n_agents: int, steps: int) -> dict[str, float]:
    """:func:`one_swarm` in a fresh subprocess (its peak memory is that swarm's alone)."""
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    out = subprocess.run([sys.executable, __file__, "--one-swarm", str(n_agents), str(steps)], env=env,
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


#: The thread policies ``--contention`` compares: name -> environment of a fresh process
#: (the wait policy must be set before numba starts its threads). ``None`` = all of numba's threads.
POLICIES = {
    "default (episodes, short spin)": {},
    "steps, auto threads, short spin": {"FLOCK_ENVS_PARALLEL": "steps"},
    "steps, auto threads, passive wait": {"FLOCK_ENVS_PARALLEL": "steps", "OMP_WAIT_POLICY": "PASSIVE"},
    "steps, all threads, OpenMP's spin (old)": {"FLOCK_ENVS_PARALLEL": "steps", "FLOCK_ENVS_WAIT_POLICY": "numba",
                                                "FLOCK_ENVS_THREADS": None},
}
_SIMULATION = ("import numpy as np\nfrom flock_envs import BREAM, evaluate\nW = np.tile(BREAM, (32, 1))\n"
               "while True: evaluate(W, n_agents=60, seeds=3)")
#: Competitors: name -> (code, environment overrides): a busy Python loop; another simulation
#: with this package's defaults (a second flock_envs job); another one on all of numba's threads
#: with OpenMP's own spin (the neighbour that collapses spinning workers).
COMPETITORS = {
    "busy loop": ("while True: pass", {}),
    "flock_envs job": (_SIMULATION, {}),
    "spinning simulation": (_SIMULATION, {"FLOCK_ENVS_WAIT_POLICY": "numba", "FLOCK_ENVS_THREADS": None,
                                          "FLOCK_ENVS_PARALLEL": "steps"}),
}


def _policy_env(overrides: dict) -> dict:
    """A clean environment (no wait policy or thread setting of ours) with ``overrides`` applied."""
    import numba

    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "FLOCK_ENVS_WAIT_POLICY", "FLOCK_ENVS_THREADS",
                        "FLOCK_ENVS_PARALLEL")}
    for key, value in overrides.items():
        env[key] = str(numba.config.NUMBA_NUM_THREADS) if value is None else value
    return env


def contention_worker(kind: str, k: int, repeats: int) -> dict[str, float]:
    """In this process (its policy set by the parent): ``evaluate`` 32 x 3 at N = 20, idle, then with k competitors."""
    import numba

    from flock_envs.threads import WAIT_POLICY

    rng = np.random.default_rng(0)
    weights = np.clip(BREAM + rng.normal(0.0, 0.05, (32, 20)), 0.0, 1.0)
    evaluate(weights[:2], n_agents=20, seeds=3)  # compile / load the kernels

    def timed() -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            evaluate(weights, n_agents=20, seeds=3)
            times.append(time.perf_counter() - start)
        return float(np.median(times))

    idle = timed()
    code, overrides = COMPETITORS[kind]
    competitors = [subprocess.Popen([sys.executable, "-c", code], env=_policy_env(overrides)) for _ in range(k)]
    try:
        time.sleep(0.5 if code == COMPETITORS["busy loop"][0] else 5.0)  # the simulations compile / load first
        loaded = timed()
    finally:
        for p in competitors:
            p.kill()
            p.wait()
    return {"idle": idle, "loaded": loaded, "layer": numba.threading_layer(), "wait": WAIT_POLICY}


def contention(k: int, repeats: int = 5) -> int:
    """Print the wall time of one ``evaluate`` (32 x 3 episodes, N = 20) idle and with ``k`` busy competitors.

    For every thread policy of :data:`POLICIES`, in a fresh process each (the wait policy is
    fixed when numba starts), against both kinds of :data:`COMPETITORS`: the median of
    ``repeats`` calls idle, then the same with the competitors running, back to back.
    """
    import numba

    print(f"evaluate 32 weight vectors x 3 seeds, N=20; {numba.config.NUMBA_NUM_THREADS} threads configured; "
          f"{k} competitor process(es) when loaded; median of {repeats}")
    for kind in COMPETITORS:
        for name, overrides in POLICIES.items():
            out = subprocess.run([sys.executable, __file__, "--contention-worker", kind, str(k), str(repeats)],
                                 env=_policy_env(overrides), capture_output=True, text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{kind:19} x{k}, {name:40} ({r['layer']}, {r['wait']}): idle {r['idle']:.3f} s, "
                  f"loaded {r['loaded']:.3f} s: {r['loaded'] / r['idle']:.1f}x", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps per cell")
    parser.add_argument("--repeats", type=int, default=3, help="measurements per cell (median reported)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[20, 60, 100, 1000], help="swarm sizes N")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32, 256], help="batch sizes B")
    parser.add_argument("--scenarios", nargs="+", default=["tunnel", "random", "moving"],
                        help="scenarios compared with the run loop at --compare-at")
    parser.add_argument("--compare-at", type=int, nargs=2, default=[100, 32], metavar=("N", "B"),
                        help="swarm and batch size of the scenario comparison")
    parser.add_argument("--cold-start", choices=["both", "plain", "warmup", "none"], default="both",
                        help="time the first evaluate in a fresh process with an empty numba cache, without "
                             "and/or with the warm-up (minutes of CPU each; default both)")
    parser.add_argument("--big-swarms", type=int, nargs="*", default=[1000, 100_000, 1_000_000], metavar="N",
                        help="swarms flown alone in a subprocess: cost per agent-step and peak memory "
                             "(none: skip)")
    parser.add_argument("--load", type=int, default=0, metavar="K",
                        help="busy competitor processes running during the measurements (default 0)")
    parser.add_argument("--contention", type=int, nargs="?", const=2, default=None, metavar="K",
                        help="only the contention figure: evaluate 32 weight vectors x 3 seeds at N=20, idle "
                             "and with K (default 2) busy competitor processes, for FLOCK_ENVS_THREADS=auto "
                             "and for all of numba's threads, in one run")
    parser.add_argument("--one-swarm", type=int, nargs=2, metavar=("N", "STEPS"), help=argparse.SUPPRESS)
    parser.add_argument("--contention-worker", nargs=3, metavar=("KIND", "K", "REPEATS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.contention_worker:  # the subprocess of contention
        kind, k, repeats = args.contention_worker
        print(json.dumps(contention_worker(kind, int(k), int(repeats))))
        return 0
    if args.one_swarm:  # the subprocess of big_swarm
        print(json.dumps(one_swarm(*args.one_swarm)))
        return 0
    if args.contention is not None:
        return contention(check_int("--contention", args.contention, 1), repeats=max(3, args.repeats))
    if args.load < 0:
        parser.error(f"--load must be >= 0, got {args.load}")
    competitors = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        return _measure(args)
    finally:
        for p in competitors:
            p.kill()
            p.wait()


#: Every realism option on: the robotsim-like levels, plus a communication range (off in
#: that preset) short enough to cut links inside the attraction zone.
ALL_REALISM = {**ROBOTSIM_LIKE, "comm_range": 6.0}


def realism_comparison(n: int, b: int, steps: int, repeats: int) -> None:
    """Print the run-loop throughput at ``N=n, B=b`` with every realism option off and on, interleaved.

    Throughput counts the robots still in the flock at each step, so an episode that loses
    robots faster is not counted as faster.
    """
    agent_steps_per_second(n, b, 5, True, **ALL_REALISM)  # compile the realism branches
    # Under ALL_REALISM most robots die, and the late-perceiving swarm flies denser: a different
    # workload. The second line flies both with deaths turned off (no contact, no collisions), so
    # the same swarm shape is timed with and without the options: the cost of the code itself.
    for label, extra in (("", {}), (", no deaths", {"collision_distance": 0.0, "robot_radius": 0.0})):
        off, on = [], []
        for _ in range(repeats):
            off.append(agent_steps_per_second(n, b, steps, True, **extra))
            on.append(agent_steps_per_second(n, b, steps, True, **ALL_REALISM, **extra))
        m_off, m_on = float(np.median(off)), float(np.median(on))
        print(f"realism N={n} B={b} (run loop{label}): all options off {m_off:,.0f} agent-steps/s, all on "
              f"{m_on:,.0f} ({min(on) / 1e6:.2f}-{max(on) / 1e6:.2f} M): {m_off / m_on:.2f}x the time per agent-step")


def rule_models_comparison(n: int, b: int, repeats: int, time_limit: float = 40.0) -> None:
    """Print the throughput of the paper's model (BRIAN(20)), of ``gflock-brake`` (brian-robust) and of
    ``gflock-guard`` (brian-guard), interleaved.

    Both fly ``b`` episodes of ``n`` robots on the paper's map through ``evaluate`` (the compiled
    loop), on ``b`` different seeds: ``b`` copies of one episode (as until the seventh session)
    repeat every branch pattern ``b`` times, which the CPU's branch predictor learns, and made
    the branchy braking kernel of then look 1.59x where different seeds measured 2.0-2.2x; throughput counts the robots still in the flock at each step, so the models' different
    swarms are compared per agent-step actually flown.
    """
    robust = flock_envs.brian_robust()
    guard = flock_envs.brian_guard()
    rows = {"gflock (BRIAN)": (flock_envs.brian(20), "gflock"), "gflock-brake (brian-robust)": (robust.vector, robust.model),
            "gflock-guard (brian-guard)": (guard.vector, guard.model)}
    for v, model in rows.values():  # compile / load both loops
        evaluate(v, model=model, n_agents=n, seeds=1, time_limit=2.0)
    rates: dict[str, list[float]] = {k: [] for k in rows}
    for _ in range(repeats):
        for name, (v, model) in rows.items():
            start = time.perf_counter()
            ev = evaluate(v, model=model, n_agents=n, seeds=b, time_limit=time_limit,  # b different layouts:
                          return_series=True, **robust.config)  # b copies of one would train the branch predictor
            rates[name].append(float(ev.series.n_active.sum()) / (time.perf_counter() - start))
    paper, brake, guarded = (float(np.median(r)) for r in rates.values())
    print(f"rule models N={n} B={b} (run loop, {time_limit:g} s episodes): gflock {paper:,.0f} agent-steps/s, "
          f"gflock-brake {brake:,.0f}: {paper / brake:.2f}x the time per agent-step, "
          f"gflock-guard {guarded:,.0f}: {paper / guarded:.2f}x")


#: Layout seeds of the fresh-map comparison start here and move on each repeat: never seen
#: by this process, so every map is generated and checked inside the timing.
FRESH_SEED0 = 1_000_000


def fresh_maps_comparison(n: int, b: int, repeats: int, time_limit: float = 40.0) -> float:
    """Print the wall time of ``evaluate(BREAM)`` over ``b`` episodes of ``n`` robots for
    ``time_limit`` s on the paper's map, on ``b`` never-seen ``random`` maps (generation and
    solvability check included) and on the same maps again (cached: the flight alone),
    interleaved; returns the median ratio fresh / paper's map (target <= 1.3)."""
    evaluate(BREAM, n_agents=n, seeds=2, time_limit=5.0, scenario="random")  # compile / load
    tunnel, fresh, again = [], [], []
    for r in range(repeats):
        start = time.perf_counter()
        evaluate(BREAM, n_agents=n, seeds=b, time_limit=time_limit)
        tunnel.append(time.perf_counter() - start)
        seeds = range(FRESH_SEED0 + r * b, FRESH_SEED0 + (r + 1) * b)
        for out in (fresh, again):
            start = time.perf_counter()
            evaluate(BREAM, n_agents=n, seeds=seeds, time_limit=time_limit, scenario="random")
            out.append(time.perf_counter() - start)
    ratio = float(np.median(np.array(fresh) / np.array(tunnel)))
    print(f"fresh maps N={n} B={b} {time_limit:.0f} s: paper's map {np.median(tunnel):.3f} s, {b} never-seen "
          f"random maps {np.median(fresh):.3f} s (generation included; the same maps again: "
          f"{np.median(again):.3f} s): {ratio:.2f}x (target <= 1.3)")
    return ratio


_COLD_CODE = ("import time; t = time.perf_counter(); import flock_envs; "
              "flock_envs.evaluate(flock_envs.BREAM, n_agents=20, seeds=1, time_limit=20); "
              "print(time.perf_counter() - t)")


def cold_start(warmup: bool) -> tuple[float, float, float]:
    """(warm-up wall s, first-evaluate wall s, CPU s of both) of the first ``evaluate(BREAM,
    n_agents=20, seeds=1, time_limit=20)`` in a fresh process with an empty numba cache
    (``NUMBA_CACHE_DIR`` a new temporary folder): what a new clone pays. ``warmup``:
    ``python -m flock_envs.warmup`` first, in its own process (else its wall time is 0)."""
    import tempfile

    root = str(Path(__file__).resolve().parents[1])
    with tempfile.TemporaryDirectory(prefix="flock_envs_cold_") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache,
               "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        if warmup:
            subprocess.run([sys.executable, "-m", "flock_envs.warmup"], env=env, check=True, capture_output=True)
        warm = time.perf_counter() - start
        subprocess.run([sys.executable, "-c", _COLD_CODE], env=env, check=True, capture_output=True)
        first = time.perf_counter() - start - warm
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return warm, first, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _measure(args: argparse.Namespace) -> int:
    import numba

    budget = 2e6 if args.quick else 1e7  # agent-steps per measurement
    agent_steps_per_second(600, 2, 5, compiled_loop=True)  # compile / load the kernels, start the threads
    print(f"threading layer {numba.threading_layer()}, {numba.get_num_threads()} threads, "
          f"{args.load} busy competitor process(es)")
    print(f"{'N':>6} {'B':>5} {'step loop':>12} {'(range)':>13} {'run loop':>12} {'(range)':>13}   "
          f"agent-steps/s, median of {args.repeats}")
    results = {}
    for n in args.sizes:
        for b in args.batches:
            steps = int(np.clip(budget / (n * b), 5, 500))
            if n == 1000 and b == 256:
                steps = 5
            line = f"{n:>6} {b:>5}"
            for compiled in (False, True):
                rates = [agent_steps_per_second(n, b, steps, compiled) for _ in range(args.repeats)]
                results[(n, b, compiled)] = float(np.median(rates))
                line += f" {results[(n, b, compiled)]:>12,.0f} {min(rates) / 1e6:>5.2f}-{max(rates) / 1e6:.2f} M"
            print(line)
    evaluate(BREAM, n_agents=100, seeds=[0])  # warm-up of the compiled episode loop
    start = time.perf_counter()
    single = evaluate(BREAM, n_agents=100, seeds=[0])
    print(f"one full 100-robot BREAM episode ({single['episode_time'][0]:.0f} s simulated, "
          f"{int(single['episode_steps'][0])} steps): {time.perf_counter() - start:.3f} s wall")
    rng = np.random.default_rng(0)
    W = np.vstack([BREAM, rng.uniform(0, 1, (31, 20))])
    start = time.perf_counter()
    res = evaluate(W, n_agents=100, seeds=3)
    print(f"evaluate 32 weight vectors x 3 seeds, N=100: {time.perf_counter() - start:.2f} s wall "
          f"(mean episode {res['episode_time'].mean():.0f} s simulated)")
    n, b = args.compare_at
    steps = int(np.clip(budget / (n * b), 5, 500))
    rates: dict[str, list[float]] = {name: [] for name in args.scenarios}
    for name in args.scenarios:
        agent_steps_per_second(n, b, 5, True, scenario=name)  # builds (and caches) the layouts
    for _ in range(args.repeats):
        for name in args.scenarios:
            rates[name].append(agent_steps_per_second(n, b, steps, True, scenario=name))
    base = float(np.median(rates[args.scenarios[0]]))
    for name in args.scenarios:
        med = float(np.median(rates[name]))
        print(f"scenario {name:<8} N={n} B={b} (run loop): {med:,.0f} agent-steps/s "
              f"({min(rates[name]) / 1e6:.2f}-{max(rates[name]) / 1e6:.2f} M), "
              f"{base / med:.2f}x the time of {args.scenarios[0]}")
    targets = [f"fresh maps: {fresh_maps_comparison(n, b, max(3, args.repeats)):.2f}x the paper's map's time "
               f"(target <= 1.3)"]
    realism_comparison(n, b, steps, args.repeats)
    rule_models_comparison(n, b, args.repeats)
    swarms = {}
    for n_big in args.big_swarms:
        r = swarms[n_big] = big_swarm(n_big, 20 if args.quick else 100)
        print(f"big swarm N={n_big:,} B=1, {r['steps']} steps (run loop, own process): "
              f"{r['ns_per_agent_step']:.0f} ns per agent-step, peak RSS {r['peak_rss_mib']:,.0f} MiB")
    if 1_000_000 in swarms and 100_000 in swarms:
        big, ref = swarms[1_000_000], swarms[100_000]
        targets.append(f"a million robots: {big['ns_per_agent_step'] / ref['ns_per_agent_step']:.2f}x the cost per "
                       f"agent-step of 100,000 (target <= 1.5), peak RSS {big['peak_rss_mib']:,.0f} MiB "
                       f"(target < 4096)")
    if args.cold_start != "none":
        for warm in (False, True) if args.cold_start == "both" else (args.cold_start == "warmup",):
            setup, first, cpu = cold_start(warm)
            if warm:
                line = (f"python -m flock_envs.warmup {setup:.1f} s wall, then the first evaluate {first:.1f} s wall "
                        f"({cpu:.1f} s CPU in all)")
            else:
                line = f"the first evaluate {first:.1f} s wall, {cpu:.1f} s CPU"
            print(f"cold start (empty numba cache): {line}")
            targets.append(f"cold start: {line} (target: first evaluate <= 30 s wall)")
    if (100, 32, True) in results:
        print(f"agent_steps_per_s N=100 B=32 (step loop): {results[(100, 32, False)]:.0f}")
        targets.append(f"throughput N=100 B=32: {results[(100, 32, True)]:,.0f} agent-steps/s in the run loop "
                       f"(the VMAS ratio: scripts/bench_vs_vmas.py; target >= 2000x)")
    with open("/proc/loadavg") as fh:
        load = " ".join(fh.read().split()[:3])
    print(f"targets (load {load} at the end, {args.load} busy competitor process(es)):")
    for line in targets:
        print(f"  {line}")
    if (100, 32, True) in results:
        print(f"agent_steps_per_s N=100 B=32: {results[(100, 32, True)]:.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
