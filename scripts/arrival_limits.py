"""Why swarms miss 95 % arrival on ``random`` maps: too little time, or traps?

Usage::

    python scripts/arrival_limits.py --out runs/arrival_limits               # the docs' table
    python scripts/arrival_limits.py --seeds 3 --n-agents 5 --out /tmp/al    # a tiny try

Flies BREAM and ``brian-robust`` on diagnostic layouts of the ``random`` family, 5000..5099
(``--first``, ``--seeds``): neither training (0..), validation (2000..) nor the sealed test set
(3000..3029), so no design choice looks at them. Ideal robots, 20 of them, first with the
default time limit and then with ``--stretch`` (4) times it, paired: the same layouts and
start positions. Per rule set and time limit: the mean arrival and death rates with bootstrap
intervals, and the layouts where under 50 % and under 95 % of the swarm arrive. A layout where
under half of a swarm arrives even with the longer time is a **trap** for it: eq. (1)'s target
term pulls along the straight line to the target, and a swarm that meets a wall across that
line, whose gap lies well off it, spreads along the wall and stays there. ``brian-robust``
flies its own controller settings, f5 along the way around (``route_lookahead``) included;
BREAM the paper's straight f5.

Outputs in ``--out``: ``arrival_limits.md`` (the table, the traps and the command),
``arrival_limits.json`` (every per-layout value) and ``arrival_limits.png`` (the traces of
``brian-robust`` on up to four of BREAM's traps, or its own worst layouts, with the longer time).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np

from flock_envs import BREAM, SimConfig, evaluate, ruleset
from flock_envs.fileio import atomic_write_text
from optimizers.reproduce import plot_trace_panels
from optimizers.stats import mean_ci

#: A layout where fewer than this share of a swarm arrive with the longer time is a trap for it.
TRAP_ARRIVAL = 0.5


def add_diagnostic_arguments(p: argparse.ArgumentParser) -> None:
    """The diagnosis's rules, layouts, size, time limits and output folder (``route_probe.py`` too)."""
    p.add_argument("--robust", default="brian-robust", help="the robust rules (default: %(default)s)")
    p.add_argument("--first", type=int, default=5000, help="first diagnostic layout (default %(default)s)")
    p.add_argument("--seeds", type=int, default=100, help="diagnostic layouts (default %(default)s)")
    p.add_argument("--n-agents", type=int, default=20, help="robots (default %(default)s)")
    p.add_argument("--stretch", type=float, default=4.0, help="the longer time limit, in default ones (default %(default)s)")
    p.add_argument("--out", type=Path, required=True, help="output folder")


def diagnostic_layouts(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[list[int], tuple[float, float]]:
    """The layout seeds and the two time limits (the default and ``--stretch`` times it); a bad value is named."""
    if args.seeds < 1 or args.n_agents < 1 or not args.stretch > 1.0:
        p.error(f"--seeds and --n-agents must be >= 1 and --stretch > 1 (got {args.seeds}, {args.n_agents}, "
                f"{args.stretch})")
    return list(range(args.first, args.first + args.seeds)), (SimConfig().time_limit, SimConfig().time_limit * args.stretch)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_diagnostic_arguments(p)
    args = p.parse_args(argv)
    seeds, limits = diagnostic_layouts(p, args)
    rule_sets = {"BREAM": BREAM, "brian-robust": ruleset(args.robust)}
    per_layout: dict[str, dict[str, dict[str, list[float]]]] = {}
    for name, rules in rule_sets.items():
        for limit in limits:
            ev = evaluate(rules, scenario="random", n_agents=args.n_agents, seeds=seeds, time_limit=limit)
            per_layout.setdefault(name, {})[f"{limit:g}"] = {
                m: ev.per_seed[m][0].tolist() for m in ("arrival_rate", "death_rate")}
            print(f"{name}, {limit:g} s: arrival {np.mean(ev.per_seed['arrival_rate'][0]):.3f}", flush=True)
    longest = f"{limits[1]:g}"
    traps = {n: [s for s, a in zip(seeds, per_layout[n][longest]["arrival_rate"]) if a < TRAP_ARRIVAL]
             for n in rule_sets}

    rng = np.random.default_rng(0)
    rows = []
    for name in rule_sets:
        for limit in limits:
            v = per_layout[name][f"{limit:g}"]
            a, d = np.array(v["arrival_rate"]), np.array(v["death_rate"])
            am, alo, ahi = mean_ci(a, rng)
            dm, dlo, dhi = mean_ci(d, rng)
            rows.append(f"| {name} | {limit:g} | {am:.1%} [{alo:.1%}, {ahi:.1%}] | {dm:.1%} [{dlo:.1%}, {dhi:.1%}] "
                        f"| {int((a < 0.5).sum())} | {int((a < 0.95).sum())} |")
    command = "python scripts/arrival_limits.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = "\n".join([
        f"# Arrival on `random` maps: time limit or traps ({args.n_agents} robots, ideal, layouts "
        f"{seeds[0]}..{seeds[-1]})", "",
        f"Command: `{command}`", "",
        "| rules | time limit (s) | arrival [95 % CI] | deaths [95 % CI] | layouts < 50 % arrived | layouts < 95 % arrived |",
        "|---|---|---|---|---|---|", *rows, "",
        f"Traps (under {TRAP_ARRIVAL:.0%} of the swarm arrived in {longest} s), of {len(seeds)} layouts: "
        + "; ".join(f"{n} {len(t)}" + (f" ({', '.join(map(str, t))})" if t else "") for n, t in traps.items())
        + ".", ""])
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "arrival_limits.md", text)
    atomic_write_text(args.out / "arrival_limits.json", json.dumps(
        {"command": command, "seeds": seeds, "n_agents": args.n_agents, "time_limits": list(limits),
         "traps": traps, "per_layout": per_layout}, indent=1) + "\n")
    robust = np.array(per_layout["brian-robust"][longest]["arrival_rate"])
    shown = traps["BREAM"][:4] or [seeds[k] for k in np.argsort(robust, kind="stable")[:4]]
    plot_traps(rule_sets["brian-robust"], shown, args.n_agents, limits[1], args.out / "arrival_limits.png",
               "on BREAM's traps" if traps["BREAM"] else "its worst layouts")
    print(text)
    return 0


def plot_traps(rules, seeds: list[int], n_agents: int, limit: float, path: Path, where: str) -> None:
    """The swarm's traces on ``seeds`` (up to four panels); ``where`` names them in the title."""
    ev = evaluate(rules, scenario="random", n_agents=n_agents, seeds=seeds, time_limit=limit, record_trajectory=True)
    plot_trace_panels(ev, [f"random map {s}: {ev.per_seed['arrival_rate'][0, b]:.0%} arrived in {limit:g} s"
                           for b, s in enumerate(seeds)],
                      f"brian-robust, {n_agents} robots, {where}", path, (1, len(seeds)),
                      (4.2 * len(seeds), 3.6))


if __name__ == "__main__":
    raise SystemExit(main())
