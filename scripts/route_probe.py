"""What the target term along the way around (``route_lookahead``) gives on ``random`` maps.

Usage::

    python scripts/route_probe.py --out runs/route_probe                        # the docs' table
    python scripts/route_probe.py --seeds 2 --n-agents 5 --out /tmp/rp         # a tiny try

Eq. (1)'s f5 is the unit vector straight to the target. With ``SimConfig.route_lookahead`` = D
it points at the point D metres ahead on the shortest way around the static obstacles
(:mod:`flock_envs.scenarios.route`), and the context model's line of sight follows it. This
script flies BREAM (weights never tuned for it) and ``brian-robust`` as shipped (tuned with
``route_lookahead`` = 4 m since the ninth session) both ways with :func:`~flock_envs.evaluate`,
on the diagnostic layouts 5000..5099 of
``scripts/arrival_limits.py`` (neither training, validation nor the sealed test set), 20
ideal robots, the default time limit and ``--stretch`` times it. Outputs in ``--out``:
``route_probe.md`` (the table and the command) and ``route_probe.json`` (every per-layout value).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from flock_envs import BREAM, evaluate, ruleset
from flock_envs.fileio import atomic_write_text
from optimizers.stats import mean_ci

sys.path.insert(0, str(Path(__file__).resolve().parent))
from arrival_limits import add_diagnostic_arguments, diagnostic_layouts  # noqa: E402


def fly(rules, seeds: list[int], n_agents: int, time_limit: float, lookahead: float) -> dict[str, np.ndarray]:
    """Arrival and death rate per layout, f5 along the way (``lookahead`` m ahead) or straight (0)."""
    ev = evaluate(rules, scenario="random", n_agents=n_agents, seeds=seeds, time_limit=time_limit,
                  route_lookahead=lookahead)
    return {m: ev.per_seed[m][0] for m in ("arrival_rate", "death_rate")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_diagnostic_arguments(p)
    p.add_argument("--lookahead", type=float, default=4.0,
                   help="route_lookahead: metres ahead on the way that f5 points at (default %(default)s)")
    args = p.parse_args(argv)
    seeds, limits = diagnostic_layouts(p, args)
    if not 0 < args.lookahead <= 100:
        p.error(f"--lookahead must be in (0, 100] m (got {args.lookahead})")
    rule_sets = {"BREAM": BREAM, "brian-robust": ruleset(args.robust)}
    per_layout: dict[str, dict[str, dict[str, list[float]]]] = {}
    rng = np.random.default_rng(0)
    rows = []
    for name, rules in rule_sets.items():
        for limit in limits:
            for guide, look in (("straight", 0.0), (f"way, {args.lookahead:g} m ahead", args.lookahead)):
                r = fly(rules, seeds, args.n_agents, limit, look)
                per_layout.setdefault(name, {})[f"{limit:g} s, {guide}"] = {m: v.tolist() for m, v in r.items()}
                am, alo, ahi = mean_ci(r["arrival_rate"], rng)
                dm, dlo, dhi = mean_ci(r["death_rate"], rng)
                rows.append(f"| {name} | {limit:g} | {guide} | {am:.1%} [{alo:.1%}, {ahi:.1%}] | "
                            f"{dm:.1%} [{dlo:.1%}, {dhi:.1%}] | {int((r['arrival_rate'] < 0.5).sum())} |")
                print(rows[-1], flush=True)
    command = "python scripts/route_probe.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = "\n".join([
        f"# f5 straight or along the way around (`route_lookahead`) ({args.n_agents} robots, ideal, `random` layouts "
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
