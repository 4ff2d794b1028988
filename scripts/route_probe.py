"""Would a target term that follows the way around lift arrival on ``random`` maps? A probe.

Usage::

    python scripts/route_probe.py --out runs/route_probe                        # the docs' table
    python scripts/route_probe.py --seeds 2 --n-agents 5 --out /tmp/rp         # a tiny try

Eq. (1)'s f5 is the unit vector straight to the target. This probe replaces it, at every step,
by the direction of the way around the obstacles: the steepest descent of the distance to the
target over the map's free cells (:func:`route_field`: the grid of the ``random`` family's
solvability check, 8-connected, diagonal steps sqrt(2) long, never between two blocked sides),
looked ``--lookahead`` cells ahead along it. Nothing else changes: the contexts, the other four
terms and the weights are those of BREAM and ``brian-robust`` as shipped, not re-tuned. The
swarm flies step by step from Python (``Simulator.sensing``, the f5 rows rewritten,
``decide`` or ``Simulator.brake``, ``Simulator.step``); with ``--lookahead 0`` nothing is
rewritten and every per-layout value equals ``evaluate``'s (the script checks that for the
first rule set).

Flies the diagnostic layouts 5000..5099 of ``scripts/arrival_limits.py`` (neither training,
validation nor the sealed test set), 20 ideal robots, the default time limit and ``--stretch``
times it. Outputs in ``--out``: ``route_probe.md`` (the table and the command) and
``route_probe.json`` (every per-layout value).
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import sys
from pathlib import Path

import numpy as np

from flock_envs import BREAM, SimConfig, evaluate, ruleset
from flock_envs.dynamics import Simulator, decide
from flock_envs.evaluate import spawn_batch
from flock_envs.fileio import atomic_write_text
from flock_envs.params import TERMS
from flock_envs.rulesets import RuleSet
from flock_envs.scenarios import resolve_layouts
from flock_envs.scenarios.grid import GRID_CELL, free_grid
from optimizers.stats import mean_ci

sys.path.insert(0, str(Path(__file__).resolve().parent))
from arrival_limits import add_diagnostic_arguments, diagnostic_layouts  # noqa: E402

TARGET = TERMS.index("target")
#: A cell without a way of its own leads to the nearest one with a way within this many cells.
REACH = 3
#: The 8 neighbour steps of a cell, and their lengths (cells).
STEPS = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]


def route_field(scenario, clearance: float, cell: float = GRID_CELL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xs, ys, nxt)``: the cell centres and, per cell, the flat index of the next cell on its
    shortest way to the target (-1: none, or in the target).

    Dijkstra over the free cells of :func:`~flock_envs.scenarios.grid.free_grid`, from the free
    cells inside the target circle; a diagonal step needs both side cells free. A cell without
    a way (blocked, or cut off) leads to the nearest cell with one within :data:`REACH` cells.
    """
    xs, ys, free = free_grid(scenario, clearance, cell)
    nx, ny = free.shape
    dist = np.full(nx * ny, np.inf)
    nxt = np.full(nx * ny, -1, dtype=np.int64)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    goal = free & ((gx - scenario.target[0]) ** 2 + (gy - scenario.target[1]) ** 2 <= scenario.target_radius ** 2)
    heap = [(0.0, int(k)) for k in np.flatnonzero(goal.ravel())]
    for _, k in heap:
        dist[k] = 0.0
    heapq.heapify(heap)
    while heap:
        d, k = heapq.heappop(heap)
        if d > dist[k]:
            continue
        i, j = divmod(k, ny)
        for di, dj, step in STEPS:
            a, b = i + di, j + dj
            if not (0 <= a < nx and 0 <= b < ny and free[a, b]) or (di and dj and not (free[i + di, j] and free[i, j + dj])):
                continue
            q = a * ny + b
            if d + step < dist[q]:
                dist[q] = d + step
                nxt[q] = k
                heapq.heappush(heap, (d + step, q))
    # a cell without a way (blocked: a robot next to a wall is in one) leads to the nearest cell
    # with one within REACH cells, nearer offsets first, so a swarm pressed against a wall still
    # knows the way
    has_way = (dist < np.inf).reshape(nx, ny)
    lead = np.full((nx, ny), -1, dtype=np.int64)
    flat = np.arange(nx * ny).reshape(nx, ny)
    offsets = sorted(((di, dj) for di in range(-REACH, REACH + 1) for dj in range(-REACH, REACH + 1) if di or dj),
                     key=lambda o: (o[0] ** 2 + o[1] ** 2, o))
    for di, dj in offsets:
        src = np.zeros((nx, ny), dtype=bool)  # cells whose neighbour at (di, dj) has a way
        dst = np.full((nx, ny), -1, dtype=np.int64)
        a0, a1 = max(0, -di), min(nx, nx - di)
        b0, b1 = max(0, -dj), min(ny, ny - dj)
        src[a0:a1, b0:b1] = has_way[a0 + di:a1 + di, b0 + dj:b1 + dj]
        dst[a0:a1, b0:b1] = flat[a0 + di:a1 + di, b0 + dj:b1 + dj]
        take = src & (lead < 0) & ~has_way
        lead[take] = dst[take]
    wayless = ~has_way.ravel()
    nxt[wayless] = lead.ravel()[wayless]
    return xs, ys, nxt


def route_directions(pos: np.ndarray, field, lookahead: int) -> np.ndarray:
    """``(N, 2)`` unit vectors from each position to the cell ``lookahead`` cells ahead on its way
    (NaN where the position's nearest cell has no way: then f5 stays the straight one)."""
    xs, ys, nxt = field
    ny = len(ys)
    cell = xs[1] - xs[0]
    i = np.clip(np.rint((pos[:, 0] - xs[0]) / cell).astype(np.int64), 0, len(xs) - 1)
    j = np.clip(np.rint((pos[:, 1] - ys[0]) / cell).astype(np.int64), 0, ny - 1)
    k = i * ny + j
    out = np.full(pos.shape, np.nan)
    ahead = k.copy()
    has_way = nxt[k] >= 0
    for _ in range(lookahead):  # (a target cell's next is -1: the walk stays there)
        step = nxt[ahead]
        ahead = np.where(step >= 0, step, ahead)
    d = np.stack([xs[ahead // ny], ys[ahead % ny]], axis=1) - pos
    norm = np.hypot(d[:, 0], d[:, 1])
    ok = has_way & (norm > 0)
    out[ok] = d[ok] / norm[ok, None]
    return out


def fly(rules: RuleSet, seeds: list[int], n_agents: int, time_limit: float, lookahead: int) -> dict[str, np.ndarray]:
    """Arrival and death rate per layout, f5 along the way (``lookahead`` cells) or straight (0)."""
    cfg = SimConfig.from_kwargs(**rules.fields(time_limit=time_limit))
    layouts = resolve_layouts("random", n_agents, cfg, seeds)
    sim = Simulator(layouts, cfg, spawn_batch(layouts, n_agents, cfg, seeds))
    clearance = cfg.robot_radius + cfg.collision_distance
    fields = [route_field(sc, clearance) for sc in layouts] if lookahead else []
    weights, extra = rules.model.split(rules.vector[None, :])
    weights, extra = np.repeat(weights, len(seeds), axis=0), np.repeat(extra, len(seeds), axis=0)
    dv = np.empty((len(seeds), n_agents, 2))
    while not sim.done:
        sensing = sim.sensing()
        for b, field in enumerate(fields):
            way = route_directions(sim.state.pos[b], field, lookahead)
            ok = ~np.isnan(way[:, 0]) & sim.state.active[b]
            sensing.features[b, ok, TARGET, :] = way[ok]
        if rules.model.is_paper:
            dv = decide(weights, sensing, cfg)
        else:
            sim.brake(weights, extra, sensing, dv)
        sim.step(dv=dv)
    s = sim.state
    return {"arrival_rate": s.arrived.mean(axis=1), "death_rate": (~s.alive).mean(axis=1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_diagnostic_arguments(p)
    p.add_argument("--lookahead", type=int, default=4, help="cells ahead on the way that f5 points at (default %(default)s)")
    args = p.parse_args(argv)
    seeds, limits = diagnostic_layouts(p, args)
    if args.lookahead < 1:
        p.error(f"--lookahead must be >= 1 (got {args.lookahead})")
    rule_sets = {"BREAM": RuleSet(np.asarray(BREAM, dtype=np.float64)), "brian-robust": ruleset(args.robust)}
    # the step-by-step loop with f5 untouched is evaluate's flight, value for value
    check = fly(rule_sets["BREAM"], seeds, args.n_agents, limits[0], 0)
    ref = evaluate(BREAM, scenario="random", n_agents=args.n_agents, seeds=seeds, time_limit=limits[0])
    if not all(np.array_equal(check[m], ref.per_seed[m][0]) for m in check):
        raise RuntimeError("route probe: the step loop with straight f5 differs from evaluate")
    per_layout: dict[str, dict[str, dict[str, list[float]]]] = {}
    rng = np.random.default_rng(0)
    rows = []
    for name, rules in rule_sets.items():
        for limit in limits:
            for guide, look in (("straight", 0), (f"way, {args.lookahead} cells ahead", args.lookahead)):
                r = fly(rules, seeds, args.n_agents, limit, look)
                per_layout.setdefault(name, {})[f"{limit:g} s, {guide}"] = {m: v.tolist() for m, v in r.items()}
                am, alo, ahi = mean_ci(r["arrival_rate"], rng)
                dm, dlo, dhi = mean_ci(r["death_rate"], rng)
                rows.append(f"| {name} | {limit:g} | {guide} | {am:.1%} [{alo:.1%}, {ahi:.1%}] | "
                            f"{dm:.1%} [{dlo:.1%}, {dhi:.1%}] | {int((r['arrival_rate'] < 0.5).sum())} |")
                print(rows[-1], flush=True)
    command = "python scripts/route_probe.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = "\n".join([
        f"# f5 along the way around, not re-tuned ({args.n_agents} robots, ideal, `random` layouts "
        f"{seeds[0]}..{seeds[-1]})", "", f"Command: `{command}`", "",
        "| rules | time limit (s) | f5 | arrival [95 % CI] | deaths [95 % CI] | layouts < 50 % arrived |",
        "|---|---|---|---|---|---|", *rows, ""])
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "route_probe.md", text)
    atomic_write_text(args.out / "route_probe.json", json.dumps(
        {"command": command, "seeds": seeds, "n_agents": args.n_agents, "time_limits": list(limits),
         "lookahead": args.lookahead, "per_layout": per_layout}, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
