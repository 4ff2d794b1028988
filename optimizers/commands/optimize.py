"""``gflock optimize``: tune the 20 rule weights (G-flocking GA by default), or resume a run.

    gflock optimize --n-agents 20 --generations 40 --population 32 --seed 0 --out runs/n20
    gflock optimize --resume runs/n20
    gflock optimize --method ars --generations 40 --population 32 --out runs/ars20

Every method writes ``best_rules.json``, ``history.jsonl`` and ``report.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from ..ga import CROSSOVER_TYPES, MUTATION_TYPES, SELECTION_TYPES, GAConfig, resume_ga, run_ga
from ..results import BEST_RULES_FILE, HISTORY_FILE, REPORT_FILE, command_line, load_results
from .common import add_sim_arguments, sim_config

METHODS = ("ga", "ars", "ppo", "sac")
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(GAConfig) if f.name != "sim"}
#: Budget flags every method takes (SB3: iterations x candidates, or episodes = product).
_BUDGET = ("generations", "population", "seed")
#: GAConfig fields with their own flag that only the GA uses.
_GA_ONLY = ("parents_mating", "mutation_rate", "mutation_type", "mutation_eta", "crossover_type", "selection_type", "tournament_size",
            "keep_elitism", "eval_seeds", "final_seeds", "workers")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "optimize", help="tune the 20 rule weights (GA, or ARS/PPO/SAC) or resume a GA run",
        description="Tune the rule weights against the episode fitness and write best_rules.json, "
                    "history.jsonl and report.md (best vs BREAM on held-out seeds) into --out.")
    p.add_argument("--method", choices=METHODS, default="ga", help="tuner (default: %(default)s)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", type=Path, help="output directory of a new run")
    where.add_argument("--resume", type=Path, metavar="DIR",
                       help="continue the killed GA run in DIR from its last checkpoint")
    budget = p.add_argument_group("budget (every method)")
    budget.add_argument("--generations", type=int, help=f"generations M (default {_DEFAULTS['generations']})")
    budget.add_argument("--population", type=int, help=f"individuals per generation N_p (default {_DEFAULTS['population']})")
    budget.add_argument("--seed", type=int, help=f"random seed of the run (default {_DEFAULTS['seed']})")
    ga = p.add_argument_group("GA")
    ga.add_argument("--eval-seeds", type=int, help=f"episodes per individual K (default {_DEFAULTS['eval_seeds']})")
    ga.add_argument("--final-seeds", type=int,
                    help=f"episodes on which the generation champions are compared at the end, 0 = off "
                         f"(default {_DEFAULTS['final_seeds']})")
    ga.add_argument("--parents-mating", type=int, help=f"parents mating N_s (default {_DEFAULTS['parents_mating']})")
    ga.add_argument("--mutation-rate", type=float, help=f"per-gene mutation probability r (default {_DEFAULTS['mutation_rate']})")
    ga.add_argument("--mutation-type", choices=MUTATION_TYPES, help=f"default {_DEFAULTS['mutation_type']}")
    ga.add_argument("--mutation-eta", type=float,
                    help=f"polynomial mutation index, larger = smaller steps (default {_DEFAULTS['mutation_eta']})")
    ga.add_argument("--crossover-type", choices=CROSSOVER_TYPES, help=f"default {_DEFAULTS['crossover_type']}")
    ga.add_argument("--selection-type", choices=SELECTION_TYPES, help=f"default {_DEFAULTS['selection_type']}")
    ga.add_argument("--tournament-size", type=int, help=f"default {_DEFAULTS['tournament_size']}")
    ga.add_argument("--keep-elitism", type=int, help=f"elites kept per generation (default {_DEFAULTS['keep_elitism']})")
    ga.add_argument("--workers", type=int, help=f"evaluation processes (default {_DEFAULTS['workers']})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_sim_arguments(p)
    # None = not given, so --resume can refuse settings it would ignore.
    p.set_defaults(func=run, scenario=None, n_agents=None)


def _given(args: argparse.Namespace) -> list[str]:
    names = [*_BUDGET, *_GA_ONLY, "scenario", "n_agents"]
    flags = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n) is not None]
    return flags + [f"--{k.replace('_', '-')}" for k in sim_config(args)]


def _settings(args: argparse.Namespace, names: tuple[str, ...]) -> dict[str, Any]:
    return {n: _DEFAULTS[n] if getattr(args, n) is None else getattr(args, n) for n in names}


def run(args: argparse.Namespace) -> int:
    # Through the CLI (console script or python -m optimizers.cli) argv is the command typed.
    command = command_line(prog="gflock") if sys.argv[1:2] == ["optimize"] else None
    progress = not args.no_progress
    if args.resume is not None:
        if args.method != "ga":
            raise ValueError(f"--resume is for GA runs, not --method {args.method}")
        if _given(args):
            raise ValueError(f"--resume takes the settings of the run it continues; drop {' '.join(_given(args))}")
        result = resume_ga(args.resume, progress=progress, command=command)
        out = result.out_dir
    elif args.method == "ga":
        config = GAConfig(**_settings(args, (*_BUDGET, *_GA_ONLY, "scenario", "n_agents")), sim=sim_config(args))
        out = run_ga(config, args.out, progress=progress, command=command).out_dir
    else:
        # --eval-seeds is shared: episodes per candidate (SB3: run_sb3's eval_episodes)
        ga_only = [f"--{n.replace('_', '-')}" for n in _GA_ONLY if n != "eval_seeds" and getattr(args, n) is not None]
        if ga_only:
            raise ValueError(f"{' '.join(ga_only)} only apply to --method ga")
        try:
            from ..sb3_tuner import run_sb3  # lazy: Stable-Baselines3 is an optional extra

            episodes = {} if args.eval_seeds is None else {"eval_episodes": args.eval_seeds}
            run_sb3(method=args.method, out_dir=args.out, config=sim_config(args), progress=progress,
                    command=command, **episodes, **_settings(args, (*_BUDGET, "scenario", "n_agents")))
        except ImportError as exc:
            # One line, not a traceback: the sb3 extra is missing (the message says how to install it).
            raise ValueError(f"--method {args.method}: {exc}") from None
        out = args.out
    res = load_results(out)
    held = res.meta.get("held_out", {})
    print(f"best fitness {res.best_fitness:.6g} (training seeds)", end="")
    if "fitness" in held:
        print(f"; held-out seeds: {held['fitness']:.6g} vs BREAM {held['bream_fitness']:.6g}", end="")
    print(f"\noutputs in {out}/: {BEST_RULES_FILE}, {HISTORY_FILE}, {REPORT_FILE}")
    return 0
