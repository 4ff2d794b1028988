"""Where a step's time goes at N robots x B episodes, and how far it is from this machine's peak.

Usage: python scripts/profile_sim.py [--n 100] [--batch 32] [--snapshots 8] [--repeats 5] [--load K]

The swarm (BREAM on the paper's map) is flown and its state kept at ``--snapshots`` steps
along the episode (the start, the tunnel, the pocket, the arrival). On those same states, the
shipped compiled kernels are timed with parts of their work switched off through their inputs
(no copy of a kernel, no other code):

* **sort + rows**: the sensing kernel with no neighbour window (R2 = 0), no obstacle edge
  and no line of sight: what is left is the x-order repair, the headings and the windows;
* **pair terms**: the sensing kernel with R2 restored, minus the above;
* **obstacle tests**: with the map's edges (its edge grid) minus without them (line of sight off in both);
* **line of sight**: the context model's lookahead on minus off;
* **target, context, writes**: the rest of the sensing kernel (the no-work floor minus the sort,
  timed alone);
* **act**: the action kernel (decision, limits, integration, swept contact, collisions,
  arrivals, the per-step series), timed in a Python loop of steps after a cached sensing;
  within it the **collisions** and **metrics** (the series column) timed alone on the same state;
* **run-loop overhead**: the compiled run loop's time per step minus sense + act.

Each figure is the median of ``--repeats`` timings, per active agent-step (ns). Then a roofline
estimate: the machine's peak (a compiled fused-multiply-add loop in L1, a streaming triad in
memory) against the work (neighbour pairs, listed edges, sight tests per robot, counted on the
same states) and bytes per agent-step.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flock_envs import BREAM  # noqa: E402
from flock_envs.dynamics import Simulator, _collisions, _record  # noqa: E402
from flock_envs.evaluate import spawn_batch  # noqa: E402
from flock_envs.params import SimConfig  # noqa: E402
from flock_envs.realism import RealParams  # noqa: E402
from flock_envs.scenarios import LayoutArrays, LayoutBatch, Scenario, resolve_layouts  # noqa: E402
from flock_envs.sensing import SenseParams, Sensing, SortedSwarm, _sense_kernel, _sort_by_x  # noqa: E402
from flock_envs.state import Series, SwarmState  # noqa: E402


def snapshots(n: int, b: int, count: int, cfg: SimConfig, scenario: str = "tunnel") -> tuple[list[SwarmState], Simulator]:
    """States of the flight at ``count`` steps spread over the episode (copies), and the simulator."""
    seeds = list(range(b))
    layouts = resolve_layouts(scenario, n, cfg, seeds)
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n, cfg, seeds))
    w = np.tile(BREAM, (b, 1))
    keep = set(np.linspace(1, cfg.max_steps // 2, count).astype(int).tolist())
    out = []
    while not sim.done and len(out) < count:
        sim.step(weights=w)
        if sim.state.steps in keep and sim.state.active.any():
            out.append(sim.state.copy())
    return out, sim


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def sense_time(states, layouts: LayoutBatch, P: SenseParams, R: RealParams, repeats: int) -> float:
    """Seconds of the sensing kernel over every snapshot (the x-order reused between calls, as in a run)."""
    B, N = states[0].alive.shape
    out = Sensing.empty(B, N)
    orders = [SortedSwarm.empty(B, N) for _ in states]
    L = LayoutArrays.of(layouts)

    def once():
        for s, order in zip(states, orders):
            _sense_kernel(0.0, 0, s.pos, s.vel, s.active, s.pos, L, P, R, s.arrays(), order.rows(),
                          out.features, out.context, out.clearance)
    once()  # orders sorted once: later calls repair them (nothing moved: one pass, as a step)
    return median_time(once, repeats)


def sort_time(states, repeats: int) -> float:
    """Seconds of the x-order repair alone over every snapshot (already sorted: one pass each)."""
    B, N = states[0].alive.shape
    orders = [SortedSwarm.empty(B, N) for _ in states]

    def once():
        for s, o in zip(states, orders):
            r = o.rows()
            for b in range(B):
                _sort_by_x(b, s.pos, s.active[b], r.index, r.count, r.x)
    once()
    return median_time(once, repeats)


def act_parts(states, sim: Simulator, cfg: SimConfig, repeats: int) -> tuple[float, float]:
    """Seconds of the collision sweep and of the series column over every snapshot (all members)."""
    B, N = states[0].alive.shape
    orders = []
    for s in states:
        o = SortedSwarm.empty(B, N)
        r = o.rows()
        for b in range(B):
            _sort_by_x(b, s.pos, s.active[b], r.index, r.count, r.x)
        orders.append(r)
    dies = np.zeros(N, dtype=np.bool_)
    cd2 = cfg.collision_distance ** 2
    series = Series.empty(B, 2)
    cols = series.columns()

    def collisions():
        for s, r in zip(states, orders):
            for b in range(B):
                _collisions(b, s.pos, r.index, r.x, int(r.count[b]), cd2, dies)

    def metrics():
        for s in states:
            for b in range(B):
                _record(b, 1, s.pos, s.vel, s.alive, s.arrived, cfg.heading_min_speed, cols)
    collisions()
    metrics()
    return median_time(collisions, repeats), median_time(metrics, repeats)


def step_split(n: int, b: int, cfg: SimConfig, steps: int, repeats: int,
               scenario: str = "tunnel") -> tuple[float, float, float]:
    """ns per active agent-step of (sensing, act kernel) in a Python loop of ``steps`` steps from the
    start, and of the compiled run loop over the same steps (at least 1 s), medians of ``repeats``."""
    seeds = list(range(b))
    layouts = resolve_layouts(scenario, n, cfg, seeds)
    w = np.tile(BREAM, (b, 1))
    short = dataclasses.replace(cfg, time_limit=max(1.0, (steps + 1) * cfg.dt))
    sense, act, run = [], [], []
    for _ in range(repeats):
        sim = Simulator(layouts, cfg, spawn_batch(layouts, n, cfg, seeds))
        sim.step(weights=w)
        ts = ta = 0.0
        for _ in range(steps):
            t0 = time.perf_counter()
            sim.sensing()
            t1 = time.perf_counter()
            sim.step(weights=w)
            t2 = time.perf_counter()
            ts += t1 - t0
            ta += t2 - t1
        active = float(sim.series.n_active[:, 1:1 + steps].sum())
        sense.append(1e9 * ts / active)
        act.append(1e9 * ta / active)
        sim2 = Simulator(layouts, short, spawn_batch(layouts, n, short, seeds))
        sim2.step(weights=w)
        t0 = time.perf_counter()
        sim2.run(w)
        elapsed = time.perf_counter() - t0
        run.append(1e9 * elapsed / float(sim2.series.n_active[:, 1:sim2.state.steps].sum()))
    return float(np.median(sense)), float(np.median(act)), float(np.median(run))


# not cached: the tests load this file under another module name, which a cached entry records
@nb.njit(fastmath=True)
def _fma_loop(a, x, y, turns):
    """``turns`` passes of 8 independent multiply-add chains over ``a`` (in L1): 2 flops each."""
    for _ in range(turns):
        for i in range(a.shape[0]):
            a[i] = a[i] * x + y
    return a[0]


@nb.njit
def _triad(a, b, c, s):
    for i in range(a.shape[0]):
        a[i] = b[i] + s * c[i]


def machine_peak(memory_mb: float = 160.0) -> tuple[float, float, float]:
    """(GFLOP/s of one core, GB/s of its triad in L2, GB/s of its triad from memory: arrays of
    ``memory_mb`` MB each), best of 5."""
    a = np.ones(512)
    _fma_loop(a, 0.999999, 1e-9, 1)
    turns = 20000
    best = min(median_time(lambda: _fma_loop(a, 0.999999, 1e-9, turns), 1) for _ in range(5))
    gflops = 2.0 * a.size * turns / best / 1e9
    rates = []
    for m, passes in ((40_000, 200), (int(memory_mb * 1e6 / 8), 1)):  # 3 x 320 KB (in L2), 3 x memory_mb
        x, y, z = np.zeros(m), np.ones(m), np.ones(m)
        _triad(x, y, z, 2.0)

        def run(passes=passes, x=x, y=y, z=z):
            for _ in range(passes):
                _triad(x, y, z, 2.0)
        best = min(median_time(run, 1) for _ in range(5))
        rates.append(3 * 8 * m * passes / best / 1e9)
    return gflops, rates[0], rates[1]


def work_counts(states, layouts: LayoutBatch, cfg: SimConfig) -> dict[str, float]:
    """Per active robot and step: neighbour pairs in the x-window, pairs within R2, listed edges."""
    r2 = cfg.r_attraction
    pairs = within = edges = robots = 0
    for s in states:
        for b in range(s.pos.shape[0]):
            act = s.active[b]
            p = s.pos[b][act]
            if len(p) == 0:
                continue
            xs = np.sort(p[:, 0])
            window = np.searchsorted(xs, p[:, 0] + r2, "right") - np.searchsorted(xs, p[:, 0] - r2, "left")
            pairs += int(window.sum())
            d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
            within += int((d <= r2).sum())
            lay = layouts.member[b]
            f = (p - layouts.grid_origin[lay]) / layouts.grid_cell[lay]
            ix, iy = f[:, 0].astype(int), f[:, 1].astype(int)
            ok = (f[:, 0] >= 0) & (f[:, 1] >= 0) & (ix < layouts.grid_nx[lay]) & (iy < layouts.grid_ny[lay])
            c = layouts.grid_first[lay] + ix[ok] * layouts.grid_ny[lay] + iy[ok]
            edges += int((layouts.grid_start[c + 1] - layouts.grid_start[c]).sum())
            robots += len(p)
    return {"window": pairs / robots, "within": within / robots, "edges": edges / robots,
            "static_edges": float(np.mean(np.diff(layouts.layout_seg)))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--snapshots", type=int, default=8)
    parser.add_argument("--scenario", default="tunnel", help="a registered scenario name (default tunnel)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=60, help="steps of the sense / act split")
    parser.add_argument("--memory-mb", type=float, default=160.0, help="size of each array of the memory triad")
    parser.add_argument("--load", type=int, default=0, metavar="K", help="busy competitor processes meanwhile")
    args = parser.parse_args(argv)
    competitors = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        return _profile(args)
    finally:
        for p in competitors:
            p.kill()
            p.wait()


def _profile(args: argparse.Namespace) -> int:
    n, b = args.n, args.batch
    cfg = SimConfig()
    with open("/proc/loadavg") as fh:
        load = fh.read().split()[:3]
    print(f"profile N={n} B={b}, BREAM on {args.scenario}, {nb.get_num_threads()} numba thread(s), load {' '.join(load)} "
          f"(+{args.load} busy competitors), median of {args.repeats}")
    states, sim = snapshots(n, b, args.snapshots, cfg, args.scenario)
    robots = float(sum(s.active.sum() for s in states))  # active agent-steps per pass over the snapshots
    layouts = sim.layout_batch
    empty = Scenario.from_polygons("empty", [], layouts.layouts[0].start_low, layouts.layouts[0].start_high,
                                   layouts.layouts[0].target, layouts.layouts[0].target_radius,
                                   bounds=layouts.layouts[0].bounds)
    bare = LayoutBatch.of(empty, b, reach=cfg.r_obstacle)
    P = SenseParams.of(cfg)
    R = RealParams.of(cfg)
    no_los = P._replace(lookahead=0.0)
    t_full = sense_time(states, layouts, P, R, args.repeats)
    t_no_los = sense_time(states, layouts, no_los, R, args.repeats)
    t_no_obs = sense_time(states, bare, no_los, R, args.repeats)
    t_floor = sense_time(states, bare, no_los._replace(r0=0.0, r1=0.0, r2=0.0), R, args.repeats)
    t_sort = sort_time(states, args.repeats)
    t_coll, t_metrics = act_parts(states, sim, cfg, args.repeats)
    ns = 1e9 / robots
    s_sense, s_act, s_run = step_split(n, b, cfg, args.steps, args.repeats, args.scenario)
    rows = [
        ("sort (x-order repair)", t_sort * ns),
        ("rows: headings, windows, target, context, writes", (t_floor - t_sort) * ns),
        ("pair terms (repulsion, alignment, attraction)", (t_no_obs - t_floor) * ns),
        ("obstacle tests (listed edges)", (t_no_los - t_no_obs) * ns),
        ("line of sight (context model)", (t_full - t_no_los) * ns),
    ]
    print(f"\nsensing kernel on {len(states)} snapshots ({robots:.0f} active robots), ns per active agent-step:")
    for name, v in rows:
        print(f"  {name:<52} {v:8.1f}")
    print(f"  {'sensing kernel, total':<52} {t_full * ns:8.1f}")
    print(f"\nstep split over the first {args.steps} steps (Python loop of steps), ns per active agent-step:")
    print(f"  {'sensing (Simulator.sensing)':<52} {s_sense:8.1f}")
    print(f"  {'act kernel (Simulator.step after it)':<52} {s_act:8.1f}")
    print(f"    {'of which collisions (sweep, timed alone)':<50} {t_coll * ns:8.1f}")
    print(f"    {'of which metrics (series column, timed alone)':<50} {t_metrics * ns:8.1f}")
    print(f"  {'compiled run loop (Simulator.run), whole step':<52} {s_run:8.1f}")
    print(f"  {'Python step loop minus run loop':<52} {s_sense + s_act - s_run:8.1f}")
    work = work_counts(states, layouts, cfg)
    gflops, l2, dram = machine_peak(args.memory_mb)
    # work model per active robot and step (flops counted by hand from the kernels' inner loops):
    # a window pair: dx, dy, d2, compare (4) + for the ~within share: sqrt, divide, 3 terms (~20);
    # a listed edge: nearest point (~14) + distance, compare (~4) + within R3: sqrt, divide (~6);
    # a sight test: 2 x cross products and divides per static edge (~14), an upper bound (not every
    # robot looks: near the target or confined it does not); the rest (headings, target, limits,
    # integration, contact of the few near an edge, series) ~60.
    flops = 4 * work["window"] + 20 * work["within"] + 20 * work["edges"] + 14 * work["static_edges"] + 60
    # bytes: 5 numbers per window pair (x, y, heading x, y, index), 5 per listed edge and 4 per sight
    # edge, read from L1/L2 (a batch's rows fit in L2); the state and outputs (440 B) once
    bytes_ = 8 * 5 * work["window"] + 8 * 5 * work["edges"] + 8 * 4 * work["static_edges"] + 440
    t_step_ns = s_run
    bound = max(flops / gflops, bytes_ / l2)
    print(f"\nroofline (one core): peak {gflops:.1f} GFLOP/s (compiled FMA loop in L1), triad {l2:.1f} GB/s in L2, "
          f"{dram:.1f} GB/s from memory")
    print(f"  work per active agent-step: {work['window']:.1f} robots in the x-window, {work['within']:.1f} within R2, "
          f"{work['edges']:.1f} listed edges, {work['static_edges']:.0f} edges per sight test")
    print(f"  about {flops:.0f} flops and {bytes_:.0f} bytes (from L1/L2) per agent-step: {flops / bytes_:.2f} flop/byte")
    print(f"  at peak: {flops / gflops:.1f} ns (compute), {bytes_ / l2:.1f} ns (L2 bandwidth) per agent-step; "
          f"measured {t_step_ns:.0f} ns (run loop): {t_step_ns / bound:.0f}x above the roofline bound")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
