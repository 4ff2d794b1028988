"""``gflock optimize``: tune the rule weights with any registered method, or resume a run.

    gflock optimize --n-agents 20 --generations 40 --population 32 --seed 0 --out runs/n20
    gflock optimize --resume runs/n20
    gflock optimize --method ars --generations 40 --population 32 --out runs/ars20
    gflock optimize --method cma --objective dominance --sizes 20 60 100 --out runs/cma-mixed

Every method runs through :func:`optimizers.tuning.tune` and writes ``run.json``,
``history.jsonl``, ``best_rules.json`` and ``report.md`` into ``--out``; every run resumes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import flock_envs
from flock_envs.models import RULE_MODELS

from .. import TUNERS
from ..ga import CROSSOVER_TYPES, GA_OPTIONS, INIT_TYPES, MUTATION_TYPES, SELECTION_TYPES
from ..objectives import OBJECTIVES
from ..results import BEST_RULES_FILE, HISTORY_FILE, REPORT_FILE, command_line, load_results
from ..tuning import MACHINE_FIELDS, get_tuner, resume_tuning, run_tuning, RunConfig, tuners_help
from .common import add_sim_arguments, sim_config

#: Run settings every method takes (their defaults differ per method: see --help).
SHARED = ("generations", "population", "seed", "eval_seeds", "final_seeds", "objective", "sizes",
          "workers", "backend", "ray_address")
#: Each built-in method's own flags (a user's registered method takes none of them).
METHOD_FLAGS = {"ga": GA_OPTIONS, "nsga2": tuple(o for o in GA_OPTIONS if o != "selection_type"),
                "cma": ("sigma0",)}
_ALL_METHOD_FLAGS = tuple(dict.fromkeys(o for opts in METHOD_FLAGS.values() for o in opts))


def _defaults(name: str) -> str:
    """``ga 40, cma 100, ...``: the registered defaults of one shared setting, for the help."""
    from ..tuning import TuningConfig

    base = TuningConfig.__dataclass_fields__[name].default
    values = {m: t.defaults.get(name, base) for m, t in TUNERS.items()}
    return ", ".join(f"{m} {v}" for m, v in values.items())


def _folder(text: str) -> Path:
    """An argparse ``type``: a folder path, never empty (``Path("")`` would be the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("is empty; name the run folder (e.g. runs/n20)")
    return Path(text)


def register(subparsers) -> None:
    methods = list(TUNERS)
    p = subparsers.add_parser(
        "optimize", help=f"tune the 20 rule weights ({', '.join(methods)}) or resume any run",
        description="Tune the rule weights against an objective and write run.json, best_rules.json, "
                    "history.jsonl and report.md (best vs BREAM on 30 held-out layouts, paired, per size) into --out.")
    p.add_argument("--method", choices=methods, default="ga",
                   help=f"tuner, one of the registered methods: {tuners_help()} (default: %(default)s)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", type=_folder, help="output directory of a new run")
    where.add_argument("--resume", type=_folder, metavar="DIR",
                       help=f"continue the killed run in DIR, of any method ({', '.join(methods)}; "
                            "GA, NSGA-II, CMA-ES and the SB3 tuners included): only the generations still owed; "
                            "--workers, --backend and --ray-address are this machine's and may be given")
    budget = p.add_argument_group("run settings (every method)")
    budget.add_argument("--generations", type=int, help=f"generations (default {_defaults('generations')}; "
                                                        "the GA's initial population is generation 0 on top)")
    budget.add_argument("--population", type=int, help=f"candidates per generation (default {_defaults('population')})")
    budget.add_argument("--seed", type=int, help="random seed of the run (default 0)")
    budget.add_argument("--model", choices=sorted(RULE_MODELS),
                        help="the rule model tuned: gflock (the paper's 20 weights, default), gflock-brake (its 20 "
                             "weights and 14 braking parameters) or gflock-guard (those and 6 guard parameters); "
                             "flock_envs.models")
    budget.add_argument("--objective", choices=sorted(OBJECTIVES),
                        help="what is minimised, for every method (" + ", ".join(methods) + "): fitness (mean F), "
                             "log_fitness (mean log F) or dominance (beat BREAM on all six metrics at every size, "
                             f"on the same layouts) (default {_defaults('objective')})")
    budget.add_argument("--sizes", type=int, nargs="+", metavar="N",
                        help="tune one rule set on several swarm sizes at once (instead of --n-agents)")
    budget.add_argument("--eval-seeds", type=int,
                        help=f"layouts per candidate and generation K, common to the generation "
                             f"(default {_defaults('eval_seeds')})")
    budget.add_argument("--final-seeds", type=int,
                        help="layouts on which the generation champions are compared at the end, 0 = off (default 30)")
    budget.add_argument("--workers", type=int,
                        help="evaluation processes, or Ray actors with --backend ray (default 1)")
    budget.add_argument("--backend", choices=("local", "ray"),
                        help="where a generation is flown: this machine's processes (local) or Ray actors, on this "
                             'machine or a cluster (ray; pip install "flock-envs[ray]"); results are the same '
                             "(default local)")
    budget.add_argument("--ray-address", metavar="ADDR",
                        help="the Ray cluster of --backend ray: auto (the cluster `ray start` joined this machine to) "
                             "or HOST:PORT (default: start Ray on this machine)")
    ga = p.add_argument_group("GA and NSGA-II")
    ga.add_argument("--init", choices=INIT_TYPES,
                    help="initial population: BREAM + uniform random (random, the paper's) or BREAM + "
                         "Gaussian perturbations (bream) (default ga random, nsga2 bream)")
    ga.add_argument("--init-sigma", type=float, help="sd of the --init bream perturbations (default 0.05)")
    ga.add_argument("--parents-mating", type=int, help="parents mating N_s (default half the population)")
    ga.add_argument("--mutation-rate", type=float, help="per-gene mutation probability r (default 0.1)")
    ga.add_argument("--mutation-type", choices=MUTATION_TYPES, help="default polynomial")
    ga.add_argument("--mutation-eta", type=float,
                    help="polynomial mutation index, larger = smaller steps (default 20)")
    ga.add_argument("--crossover-type", choices=CROSSOVER_TYPES, help="default uniform")
    ga.add_argument("--selection-type", choices=SELECTION_TYPES, help="GA only (default tournament)")
    ga.add_argument("--tournament-size", type=int, help="contestants per tournament (default 3, at most the population)")
    ga.add_argument("--keep-elitism", type=int, help="elites kept per generation (default 2, fewer than the population)")
    cm = p.add_argument_group("CMA-ES (pip install cma)")
    cm.add_argument("--sigma0", type=float, help="initial step size in weight units, start at BREAM (default 0.05)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_sim_arguments(p)
    # None = not given, so --resume can refuse settings it would ignore.
    p.set_defaults(func=run, scenario=None, n_agents=None)


def _flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


def _given(args: argparse.Namespace, names: Any) -> list[str]:
    return [_flag(n) for n in names if getattr(args, n, None) is not None]


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """The run settings and method options the flags give (the method's defaults fill the rest)."""
    method = args.method
    wrong = _given(args, [o for o in _ALL_METHOD_FLAGS if o not in METHOD_FLAGS.get(method, ())])
    if wrong:
        raise ValueError(f"{' '.join(wrong)} do not apply to --method {method}")
    if args.sizes is not None and args.n_agents is not None:
        raise ValueError("give either --n-agents or --sizes, not both")
    settings = {n: getattr(args, n) for n in (*SHARED, *METHOD_FLAGS.get(method, ())) if getattr(args, n) is not None}
    if args.sizes is not None:
        settings["sizes"] = tuple(args.sizes)
    elif args.n_agents is not None:
        settings["sizes"] = (args.n_agents,)
    if args.scenario is not None:
        settings["scenario"] = args.scenario
    if args.model is not None:
        settings["model"] = args.model
    settings["sim"] = sim_config(args)
    return settings


def run(args: argparse.Namespace) -> int:
    # Through the CLI (console script or python -m optimizers.cli) argv is the command typed.
    command = command_line(prog="gflock") if sys.argv[1:2] == ["optimize"] else None
    progress = not args.no_progress
    try:
        if args.resume is not None:
            given = _given(args, [*SHARED, *_ALL_METHOD_FLAGS, "scenario", "n_agents", "model"])
            given = [g for g in given if g not in [_flag(m) for m in MACHINE_FIELDS]]
            given += [_flag(k) for k in sim_config(args)]
            if given:
                raise ValueError(f"--resume takes the settings of the run it continues; drop {' '.join(given)}")
            machine = {k: getattr(args, k) for k in MACHINE_FIELDS if getattr(args, k) is not None}
            result = resume_tuning(args.resume, progress=progress, command=command, **machine)
        else:
            config = RunConfig.make(args.method, **_settings(args))
            result = run_tuning(config, args.out, progress=progress, command=command)
    except ImportError as exc:  # a missing extra (cma, sb3, ray): one line with the install hint
        raise ValueError(f"--method {args.method}: {exc}") from None
    out = result.out_dir
    res = load_results(out)
    held = res.meta.get("held_out", {})
    objective = res.meta.get("objective", "fitness")
    score = res.meta.get("best_objective", res.best_fitness)
    selection = res.meta.get("selection", {}).get("seeds")
    tuner = get_tuner(result.method)
    print(f"method {tuner.name}" + (f" ({tuner.description})" if tuner.description else ""))
    if selection and res.meta.get("selection", {}).get("candidates"):
        print(f"selected rules: {objective} {score:.6g} on {len(selection)} fresh selection layouts "
              "(not the progress bar's figure, the best of one generation on its own layouts)")
    else:
        print(f"best rules: {objective} {score:.6g} on the layouts they were flown on in training")
    for n, h in (held.get("sizes") or {}).items():
        missing = [m for m in flock_envs.METRIC_NAMES if m not in h["beats_bream_on"]]
        print(f"held-out n={n}: fitness {h['fitness']:.6g} vs BREAM {h['bream_fitness']:.6g}; "
              + ("better than BREAM on all six metrics" if not missing else f"NOT better on {', '.join(missing)}"))
    print(f"outputs in {out}/: run.json, {BEST_RULES_FILE}, {HISTORY_FILE}, {REPORT_FILE}")
    return 0
