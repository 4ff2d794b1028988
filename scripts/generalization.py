"""Do tuned rules carry over to maps they never saw? BREAM, BRIAN(tunnel), BRIAN(random) on both.

BRIAN(tunnel) is the shipped ``flock_envs.brian(n)`` (tuned on the paper's map); BRIAN(random)
is tuned here with the same pipeline (CMA-ES from BREAM, dominance objective) on the
procedural family ``random``, a fresh map for every training layout. All three fly the 30
held-out tunnel layouts 1000..1029 and the 30 held-out random maps 1000..1029 (map s, start
layout s: never used in tuning or selection). The table gives each metric's mean and, for
fitness and death rate, the paired change against BREAM with a bootstrap interval and the
sign-flip test. ``random_traces.png`` shows six held-out random maps with BRIAN(random)'s swarm.

Usage::

    python scripts/generalization.py --out runs/generalization          # the README section
    python scripts/generalization.py --n-agents 5 --generations 2 --population 4 --eval-seeds 1 \\
        --final-seeds 2 --seeds 4 --time-limit 15 --out /tmp/gen              # a tiny try
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from flock_envs import BREAM, METRIC_NAMES, brian, evaluate, ruleset
from flock_envs.evaluate import evaluate_rule_sets
from optimizers.cma_es import CMAConfig, resume_cma, run_cma
from optimizers.commands.common import add_config_arguments, sim_config
from optimizers.reproduce import plot_trace_panels
from optimizers.results import atomic_write_text
from optimizers.stats import paired_comparison

SCENARIOS = ("tunnel", "random")


def _pct(x: float) -> str:
    """A relative change in %, above +900 % as a factor (x12.3) to stay readable."""
    return f"{100 * x:+.0f} %" if x < 9.0 else f"x{1 + x:.3g}"


def tuned_on_random(args: argparse.Namespace, config: dict) -> np.ndarray:
    run_dir = args.out / "random_cma"
    if (run_dir / "run.json").exists():  # a killed study picks up where it stopped
        return resume_cma(run_dir, progress=not args.no_progress).best_weights
    cfg = CMAConfig(scenario="random", sizes=(args.n_agents,), generations=args.generations,
                    population=args.population, eval_seeds=args.eval_seeds, final_seeds=args.final_seeds,
                    seed=args.seed, sim=config)
    return run_cma(cfg, run_dir, progress=not args.no_progress).best_weights


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-agents", type=int, default=20, help="robots (default: %(default)s)")
    p.add_argument("--generations", type=int, default=100, help="CMA-ES generations on random (default: %(default)s)")
    p.add_argument("--population", type=int, default=16, help="candidates per generation (default: %(default)s)")
    p.add_argument("--eval-seeds", type=int, default=8, help="maps per candidate (default: %(default)s)")
    p.add_argument("--final-seeds", type=int, default=30, help="maps of the final selection (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=30, help="held-out layouts / maps (default: %(default)s)")
    p.add_argument("--first-seed", type=int, default=1000,
                   help="first held-out layout (default: %(default)s; 3000 = the sealed test set of brian-robust)")
    p.add_argument("--rules", nargs="+", default=[], metavar="SPEC",
                   help="more rule sets to fly beside them: shipped names ('brian-robust') or rules files, each "
                        "with its own model and settings")
    p.add_argument("--brian-tunnel", type=Path, default=None,
                   help="rules file of BRIAN(tunnel) (default: the shipped brian(n), or BREAM's if none ships)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_config_arguments(p)
    args = p.parse_args(argv)
    config = sim_config(args)
    if args.brian_tunnel is not None:
        from flock_envs import load_rules
        tunnel_rules = load_rules(args.brian_tunnel)[0]
    else:
        try:
            tunnel_rules = brian(args.n_agents)
        except ValueError:
            tunnel_rules = brian()  # the generalist for sizes without their own rules
    models = {"BREAM": np.array(BREAM), "BRIAN(tunnel)": tunnel_rules, "BRIAN(random)": tuned_on_random(args, config)}
    for spec in args.rules:
        rs = ruleset(spec, args.n_agents)
        models[rs.name] = rs
    held = list(range(args.first_seed, args.first_seed + args.seeds))
    rows, doc = [], {"held_out": held, "n_agents": args.n_agents,
                     "rules": {k: np.asarray(getattr(v, "vector", v)).tolist() for k, v in models.items()}}
    for scenario in SCENARIOS:
        ev = evaluate_rule_sets(list(models.values()), scenario=scenario, n_agents=args.n_agents, seeds=held,
                                **config)
        doc[scenario] = {name: {m: ev.per_seed[m][i].tolist() for m in (*METRIC_NAMES, "arrival_rate")}
                         for i, name in enumerate(models)}
        for i, name in enumerate(models):
            cells = [f"{ev.metrics[m][i]:.4g}" for m in METRIC_NAMES]
            for m in ("fitness", "death_rate"):
                if i == 0:
                    cells.append("–")
                    continue
                c = paired_comparison(ev.per_seed[m][0], ev.per_seed[m][i], rng=np.random.default_rng(0))
                cells.append(f"{c.brian_mean - c.bream_mean:+.3g} (abs.)" if c.bream_mean == 0 else
                             f"{_pct(c.change)} [{_pct(c.ci_low)}, {_pct(c.ci_high)}] {c.verdict}")
            rows.append(f"| {scenario} | {name} | " + " | ".join(cells) + " |")
    header = ("| held-out maps | rules | " + " | ".join(METRIC_NAMES)
              + " | fitness vs BREAM | death rate vs BREAM |")
    text = "\n".join([header, "|---" * (len(METRIC_NAMES) + 4) + "|", *rows]) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "generalization.md", text)
    atomic_write_text(args.out / "generalization.json", json.dumps(doc) + "\n")
    plot_random_traces(models["BRIAN(random)"], args, config, args.out / "random_traces.png")
    print(text)
    print(f"wrote {args.out / 'generalization.md'}, {args.out / 'random_traces.png'}")
    return 0


def plot_random_traces(weights: np.ndarray, args: argparse.Namespace, config: dict, path: Path) -> None:
    """Six held-out random maps with the swarm's traces (2 x 3 panels)."""
    seeds = list(range(1000, 1006))
    ev = evaluate(weights, scenario="random", n_agents=args.n_agents, seeds=seeds, record_trajectory=True, **config)
    plot_trace_panels(ev, [f"random map {s}: F = {ev.per_seed['fitness'][0, b]:.3g}" for b, s in enumerate(seeds)],
                      f"BRIAN(random), {args.n_agents} robots, on six held-out random maps", path, (2, 3), (13, 6.2))


if __name__ == "__main__":
    sys.exit(main())
