"""``gflock optimize``: tune the 20 rule weights (G-flocking GA by default), or resume a run.

    gflock optimize --n-agents 20 --generations 40 --population 32 --seed 0 --out runs/n20
    gflock optimize --resume runs/n20
    gflock optimize --method ars --generations 40 --population 32 --out runs/ars20
    gflock optimize --method cma --objective dominance --sizes 20 60 100 --out runs/cma-mixed

Every method writes ``best_rules.json``, ``history.jsonl`` and ``report.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import flock_envs

from ..cma_es import CMAConfig, is_cma_run, resume_cma, run_cma
from ..ga import CROSSOVER_TYPES, INIT_TYPES, MUTATION_TYPES, SELECTION_TYPES, GAConfig, resume_ga, run_ga
from ..objectives import OBJECTIVES
from ..results import BEST_RULES_FILE, HISTORY_FILE, REPORT_FILE, command_line, load_results
from .common import add_sim_arguments, sim_config

METHODS = ("ga", "cma", "nsga2", "ars", "ppo", "sac")
#: --method nsga2: PyGAD's GA with NSGA-II selection on the six metrics vs BREAM, around BREAM.
_NSGA2 = {"selection_type": "nsga2", "objective": "dominance", "init": "bream"}
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(GAConfig) if f.name != "sim"}
_CMA_DEFAULTS = {f.name: f.default for f in dataclasses.fields(CMAConfig) if f.name != "sim"}
#: Budget flags every method takes (SB3: iterations x candidates, or episodes = product).
_BUDGET = ("generations", "population", "seed")
#: Flags the GA and CMA-ES share (their defaults differ: see --help).
_POPULATION_METHODS = ("eval_seeds", "final_seeds", "workers", "objective", "sizes", "backend", "ray_address")
#: GAConfig fields with their own flag that only the GA uses.
_GA_ONLY = ("parents_mating", "mutation_rate", "mutation_type", "mutation_eta", "crossover_type", "selection_type",
            "tournament_size", "keep_elitism", "init", "init_sigma")
_CMA_ONLY = ("sigma0",)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "optimize", help="tune the 20 rule weights (GA, CMA-ES, or ARS/PPO/SAC) or resume a GA/CMA-ES run",
        description="Tune the rule weights against an objective and write best_rules.json, "
                    "history.jsonl and report.md (best vs BREAM on 30 held-out layouts, paired, per size) into --out.")
    p.add_argument("--method", choices=METHODS, default="ga",
                   help="tuner: ga (PyGAD, the paper's), cma (CMA-ES from BREAM), nsga2 (PyGAD NSGA-II on the "
                        "six metrics vs BREAM, from a population around BREAM), ars/ppo/sac (SB3) "
                        "(default: %(default)s)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", type=Path, help="output directory of a new run")
    where.add_argument("--resume", type=Path, metavar="DIR",
                       help="continue the killed GA or CMA-ES run in DIR (only the generations still owed)")
    budget = p.add_argument_group("budget (every method)")
    budget.add_argument("--generations", type=int,
                        help=f"generations M (default GA {_DEFAULTS['generations']}, CMA-ES {_CMA_DEFAULTS['generations']})")
    budget.add_argument("--population", type=int,
                        help=f"individuals per generation N_p (default GA {_DEFAULTS['population']}, "
                             f"CMA-ES {_CMA_DEFAULTS['population']})")
    budget.add_argument("--seed", type=int, help=f"random seed of the run (default {_DEFAULTS['seed']})")
    shared = p.add_argument_group("GA and CMA-ES")
    shared.add_argument("--objective", choices=sorted(OBJECTIVES),
                        help="what is minimised: fitness (mean F), log_fitness (mean log F) or dominance "
                             "(beat BREAM on all six metrics at every size, on the same layouts) "
                             f"(default GA {_DEFAULTS['objective']}, CMA-ES {_CMA_DEFAULTS['objective']})")
    shared.add_argument("--sizes", type=int, nargs="+", metavar="N",
                        help="tune one rule set on several swarm sizes at once (instead of --n-agents)")
    shared.add_argument("--eval-seeds", type=int,
                        help=f"layouts per individual and generation K, common to the generation "
                             f"(default GA {_DEFAULTS['eval_seeds']}, CMA-ES {_CMA_DEFAULTS['eval_seeds']}; "
                             "ARS: episodes per candidate, default 1)")
    shared.add_argument("--final-seeds", type=int,
                        help=f"layouts on which the generation champions are compared at the end, 0 = off "
                             f"(default {_DEFAULTS['final_seeds']})")
    shared.add_argument("--workers", type=int,
                        help=f"evaluation processes, or Ray actors with --backend ray (default {_DEFAULTS['workers']})")
    shared.add_argument("--backend", choices=("local", "ray"),
                        help="where a generation is flown: this machine's processes (local) or Ray actors, on this "
                             'machine or a cluster (ray; pip install "flock-envs[ray]"); results are the same '
                             f"(default {_DEFAULTS['backend']})")
    shared.add_argument("--ray-address", metavar="ADDR",
                        help="the Ray cluster of --backend ray: auto (the cluster `ray start` joined this machine to) "
                             "or HOST:PORT (default: start Ray on this machine)")
    ga = p.add_argument_group("GA")
    ga.add_argument("--init", choices=INIT_TYPES,
                    help=f"initial population: BREAM + uniform random (random, the paper's) or BREAM + "
                         f"Gaussian perturbations (bream) (default {_DEFAULTS['init']})")
    ga.add_argument("--init-sigma", type=float,
                    help=f"sd of the --init bream perturbations (default {_DEFAULTS['init_sigma']})")
    ga.add_argument("--parents-mating", type=int, help="parents mating N_s (default half the population)")
    ga.add_argument("--mutation-rate", type=float, help=f"per-gene mutation probability r (default {_DEFAULTS['mutation_rate']})")
    ga.add_argument("--mutation-type", choices=MUTATION_TYPES, help=f"default {_DEFAULTS['mutation_type']}")
    ga.add_argument("--mutation-eta", type=float,
                    help=f"polynomial mutation index, larger = smaller steps (default {_DEFAULTS['mutation_eta']})")
    ga.add_argument("--crossover-type", choices=CROSSOVER_TYPES, help=f"default {_DEFAULTS['crossover_type']}")
    ga.add_argument("--selection-type", choices=SELECTION_TYPES, help=f"default {_DEFAULTS['selection_type']}")
    ga.add_argument("--tournament-size", type=int, help="contestants per tournament (default 3, at most the population)")
    ga.add_argument("--keep-elitism", type=int, help="elites kept per generation (default 2, fewer than the population)")
    cm = p.add_argument_group("CMA-ES (pip install cma)")
    cm.add_argument("--sigma0", type=float,
                    help=f"initial step size in weight units, start at BREAM (default {_CMA_DEFAULTS['sigma0']})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_sim_arguments(p)
    # None = not given, so --resume can refuse settings it would ignore.
    p.set_defaults(func=run, scenario=None, n_agents=None)


def _given(args: argparse.Namespace) -> list[str]:
    names = [*_BUDGET, *_POPULATION_METHODS, *_GA_ONLY, *_CMA_ONLY, "scenario", "n_agents"]
    flags = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n) is not None]
    return flags + [f"--{k.replace('_', '-')}" for k in sim_config(args)]


def _settings(args: argparse.Namespace, names: tuple[str, ...], defaults: dict[str, Any]) -> dict[str, Any]:
    """The given flags among ``names`` (the dataclass defaults fill the rest)."""
    out = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
    if "sizes" in out:
        out["sizes"] = tuple(out["sizes"])
    return {k: v for k, v in out.items() if k in defaults}


def _refuse(args: argparse.Namespace, names: tuple[str, ...], method: str) -> None:
    given = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n, None) is not None]
    if given:
        raise ValueError(f"{' '.join(given)} do not apply to --method {method}")


def _sizes(args: argparse.Namespace) -> dict[str, Any]:
    if args.sizes is not None and args.n_agents is not None:
        raise ValueError("give either --n-agents or --sizes, not both")
    if args.sizes is not None:
        return {"sizes": tuple(args.sizes)}
    return {}


def run(args: argparse.Namespace) -> int:
    # Through the CLI (console script or python -m optimizers.cli) argv is the command typed.
    command = command_line(prog="gflock") if sys.argv[1:2] == ["optimize"] else None
    progress = not args.no_progress
    if args.resume is not None:
        if args.method not in ("ga", "cma", "nsga2"):
            raise ValueError(f"--resume is for GA, NSGA-II and CMA-ES runs, not --method {args.method}")
        if _given(args):
            raise ValueError(f"--resume takes the settings of the run it continues; drop {' '.join(_given(args))}")
        if is_cma_run(args.resume):
            out = resume_cma(args.resume, progress=progress, command=command).out_dir
        else:
            out = resume_ga(args.resume, progress=progress, command=command).out_dir
    elif args.method in ("ga", "nsga2"):
        _refuse(args, _CMA_ONLY, args.method)
        settings = _settings(args, (*_BUDGET, *_POPULATION_METHODS, *_GA_ONLY), _DEFAULTS)
        if args.method == "nsga2":
            if args.selection_type is not None:
                raise ValueError("--method nsga2 is the GA with --selection-type nsga2; drop --selection-type")
            settings = {**_NSGA2, **settings}
        settings.update(_sizes(args))
        config = GAConfig(**settings, scenario=args.scenario or "tunnel", n_agents=args.n_agents or 20,
                          sim=sim_config(args))
        try:
            out = run_ga(config, args.out, progress=progress, command=command).out_dir
        except ImportError as exc:  # --backend ray without Ray: one line with the install hint
            raise ValueError(str(exc)) from None
    elif args.method == "cma":
        _refuse(args, _GA_ONLY, "cma")
        settings = _settings(args, (*_BUDGET, *_POPULATION_METHODS, *_CMA_ONLY), _CMA_DEFAULTS)
        settings.update(_sizes(args) or ({"sizes": (args.n_agents,)} if args.n_agents else {}))
        try:
            config = CMAConfig(**settings, scenario=args.scenario or "tunnel", sim=sim_config(args))
            out = run_cma(config, args.out, progress=progress, command=command).out_dir
        except ImportError as exc:
            raise ValueError(str(exc)) from None
    else:
        _refuse(args, (*_GA_ONLY, *_CMA_ONLY, "final_seeds", "workers", "backend", "ray_address"), args.method)
        try:
            from ..sb3_tuner import run_sb3  # lazy: Stable-Baselines3 is an optional extra

            episodes = {} if args.eval_seeds is None else {"eval_episodes": args.eval_seeds}
            budget = {n: getattr(args, n) for n in (*_BUDGET, "objective") if getattr(args, n) is not None}
            budget.update(_sizes(args))
            run_sb3(method=args.method, out_dir=args.out, config=sim_config(args), progress=progress,
                    command=command, scenario=args.scenario or "tunnel", n_agents=args.n_agents or 20,
                    **episodes, **budget)
        except ImportError as exc:
            # One line, not a traceback: the sb3 extra is missing (the message says how to install it).
            raise ValueError(f"--method {args.method}: {exc}") from None
        out = args.out
    res = load_results(out)
    held = res.meta.get("held_out", {})
    objective = res.meta.get("objective", "fitness")
    score = res.meta.get("best_objective", res.best_fitness)
    selection = res.meta.get("selection", {}).get("seeds")
    if selection:
        print(f"selected rules: {objective} {score:.6g} on {len(selection)} fresh selection layouts "
              "(not the progress bar's figure, the best of one generation on its own layouts)")
    else:
        print(f"best rules: {objective} {score:.6g} on the layouts they were flown on in training")
    for n, h in (held.get("sizes") or {}).items():
        missing = [m for m in flock_envs.METRIC_NAMES if m not in h["beats_bream_on"]]
        print(f"held-out n={n}: fitness {h['fitness']:.6g} vs BREAM {h['bream_fitness']:.6g}; "
              + ("better than BREAM on all six metrics" if not missing else f"NOT better on {', '.join(missing)}"))
    if "fitness" in held and not held.get("sizes"):
        print(f"held-out seeds: fitness {held['fitness']:.6g} vs BREAM {held['bream_fitness']:.6g}")
    print(f"outputs in {out}/: {BEST_RULES_FILE}, {HISTORY_FILE}, {REPORT_FILE}")
    return 0
