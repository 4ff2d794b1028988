"""``gflock reproduce``: the paper's Table I and Figs. 3-4 (see :mod:`optimizers.reproduce`)."""

from __future__ import annotations

import argparse

from flock_envs.scenarios import SCENARIOS

from .. import reproduce as rp
from .common import add_config_arguments, add_force_argument, check_output_folder, sim_config

#: The files ``reproduce`` writes into ``--out``.
OUTPUT_FILES = ("table.md", "table.csv", "changes.csv", "results.json")
FIGURE_FILES = ("fig3_traces.png", "fig4_uniformity.png")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce", help="Table I and Figs. 3-4: BREAM vs BRIAN at 20, 60, 100 robots (and the generalist)",
        description="Evaluate BREAM and BRIAN on held-out seeds at each swarm size; write table.md, "
                    "table.csv, changes.csv, results.json, fig3_traces.png and fig4_uniformity.png.")
    p.add_argument("--out", default=None,
                   help="output folder (default: runs/reproduce, --quick runs/reproduce-quick)")
    p.add_argument("--quick", action="store_true",
                   help=f"a first look: {rp.QUICK_SEEDS} seeds (and a tiny GA budget with --optimize)")
    p.add_argument("--sizes", type=int, nargs="+", default=list(rp.PAPER_SIZES), metavar="N",
                   help="swarm sizes (default: %(default)s)")
    p.add_argument("--seeds", type=int, default=None, metavar="K",
                   help=f"number of held-out seeds from --first-seed (default {rp.FULL_SEEDS}, "
                        f"--quick {rp.QUICK_SEEDS})")
    p.add_argument("--first-seed", type=int, default=rp.HELD_OUT_SEEDS[0],
                   help="first held-out seed (default: %(default)s; keep it clear of the GA's seeds)")
    p.add_argument("--scenario", default="tunnel", choices=sorted(SCENARIOS), help="scenario name (default: %(default)s)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--brian-dir", default=None, metavar="DIR",
                        help="BRIAN rules from DIR/brian_n<N>.json or DIR/n<N>/best_rules.json "
                             "instead of the shipped ones")
    source.add_argument("--optimize", action="store_true",
                        help="tune BRIAN first (per size into OUT/n<N>, the generalist on all sizes into "
                             "OUT/mixed) and use the results: how the shipped rules are made")
    p.add_argument("--method", choices=("cma", "ga"), default=rp.SHIPPED_METHOD,
                   help="tuner of --optimize (default: %(default)s)")
    p.add_argument("--generations", type=int, default=None,
                   help="generations of every --optimize run (default "
                        + ", ".join(f"{k if k == rp.GENERALIST else f'n={k}'}: {v}" for k, v in rp.SHIPPED_GENERATIONS.items())
                        + f"; --quick {rp.QUICK_GENERATIONS})")
    p.add_argument("--population", type=int, default=None,
                   help="candidates per generation of --optimize (default: the method's)")
    p.add_argument("--no-generalist", action="store_true",
                   help="skip the generalist BRIAN (one rule set for all sizes, also tested at "
                        f"{', '.join(map(str, rp.UNSEEN_SIZES))} robots)")
    p.add_argument("--ga-seed", type=int, default=0, help="seed of the --optimize runs (default: %(default)s)")
    p.add_argument("--no-figures", action="store_true", help="skip Figs. 3 and 4")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_force_argument(p, "results in --out (default: refuse; other files there are never touched)")
    add_config_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    n_seeds = args.seeds if args.seeds is not None else (rp.QUICK_SEEDS if args.quick else rp.FULL_SEEDS)
    generations = args.generations if args.generations is not None else (rp.QUICK_GENERATIONS if args.quick else None)
    population = args.population
    out = args.out or ("runs/reproduce-quick" if args.quick else "runs/reproduce")
    names = [*OUTPUT_FILES, *(() if args.no_figures else FIGURE_FILES),
             *((*(f"n{n}" for n in args.sizes), rp.GENERALIST) if args.optimize else ())]
    rp.check_seed_count(n_seeds, args.sizes, **sim_config(args))  # before the seeds are even listed
    check_output_folder(out, names, args.force)
    rep = rp.reproduce(out, sizes=args.sizes, seeds=rp.held_out_seeds(n_seeds, args.first_seed),
                       scenario=args.scenario, brian_dir=args.brian_dir, optimize=args.optimize,
                       method=args.method, generations=generations, population=population, ga_seed=args.ga_seed,
                       generalist=not args.no_generalist, figures=not args.no_figures, progress=not args.no_progress, **sim_config(args))
    print(rp.report_markdown(rep))
    print("### Table I (CSV)\n")
    print(rep.files["table.csv"].read_text())
    print(f"wrote {', '.join(str(p) for p in rep.files.values())} in {rep.seconds:.1f} s")
    return 0
