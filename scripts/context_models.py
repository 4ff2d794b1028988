"""Which definition of the four contexts lets tuned rules beat BREAM? (README, "Decision layer").

The paper names four rules R1..R4 without defining when each applies. This script tunes
one rule set per context model and swarm size with the pipeline that makes the shipped
BRIAN (CMA-ES from BREAM on the dominance objective, :mod:`optimizers.cma_es`) and flies
each answer and BREAM on the 30 held-out layouts 1000..1029. Context models
(``SimConfig.blocked_lookahead``, the rest of the config as given):

* ``r3``: ``obstacle_side`` when an obstacle is within R3 (``blocked_lookahead = 0``);
* ``los<L>``: ``obstacle_side`` when an obstacle edge crosses the straight line to the
  target within L metres (line of sight; the default model is ``los10``).

BREAM has the same weights in every context, so the context model does not change it.

Usage::

    python scripts/context_models.py --out runs/contexts                   # the README table
    python scripts/context_models.py --sizes 5 --lookaheads 0 10 --generations 2 --population 4 \\
        --eval-seeds 1 --final-seeds 2 --time-limit 15 --out /tmp/ctx      # a tiny try

Outputs in ``--out``: ``contexts.md`` (the table), ``contexts.json`` and one run folder per
(model, size).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from flock_envs import METRIC_NAMES
from optimizers.cma_es import CMAConfig, resume_cma, run_cma
from optimizers.commands.common import add_config_arguments, sim_config
from optimizers.results import atomic_write_text


def label(lookahead: float) -> str:
    return "r3" if lookahead == 0 else f"los{lookahead:g}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[20, 60, 100], help="swarm sizes (default: %(default)s)")
    p.add_argument("--lookaheads", type=float, nargs="+", default=[0.0, 10.0, 25.0],
                   help="context models: 0 = r3, L > 0 = line of sight over L m (default: %(default)s)")
    p.add_argument("--generations", type=int, default=100, help="CMA-ES generations per run (default: %(default)s)")
    p.add_argument("--population", type=int, default=16, help="candidates per generation (default: %(default)s)")
    p.add_argument("--eval-seeds", type=int, default=8, help="layouts per candidate (default: %(default)s)")
    p.add_argument("--final-seeds", type=int, default=30, help="layouts of the final selection (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default: %(default)s)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_config_arguments(p)
    args = p.parse_args(argv)
    config = sim_config(args)
    if "blocked_lookahead" in config:
        p.error("give the context models with --lookaheads, not --blocked-lookahead")
    rows = []
    for lookahead in args.lookaheads:
        for n in args.sizes:
            run_dir = args.out / f"{label(lookahead)}_n{n}"
            cfg = CMAConfig(sizes=(n,), generations=args.generations, population=args.population,
                            eval_seeds=args.eval_seeds, final_seeds=args.final_seeds, seed=args.seed,
                            sim={**config, "blocked_lookahead": lookahead})
            start = time.perf_counter()
            if (run_dir / "run.json").exists():  # a killed comparison picks up where it stopped
                res = resume_cma(run_dir, progress=not args.no_progress)
            else:
                res = run_cma(cfg, run_dir, progress=not args.no_progress)
            held = res.held_out["sizes"][str(n)]
            rows.append({"model": label(lookahead), "blocked_lookahead": lookahead, "n_agents": n,
                         "bream": held["bream_metrics"], "tuned": held["metrics"],
                         "comparison": {m: held["comparison"][m] for m in METRIC_NAMES},
                         "beats_bream_on": held["beats_bream_on"], "seconds": time.perf_counter() - start,
                         "run": str(run_dir)})
            print(f"{label(lookahead)} n={n}: beats BREAM on {len(held['beats_bream_on'])}/6, fitness "
                  f"{held['metrics']['fitness']:.4g} vs {held['bream_metrics']['fitness']:.4g}", flush=True)
    lines = ["| context model | robots | " + " | ".join(METRIC_NAMES) + " | beats BREAM on |",
             "|---|---|" + "---|" * len(METRIC_NAMES) + "---|"]
    for n in args.sizes:
        first = next(r for r in rows if r["n_agents"] == n)
        lines.append(f"| BREAM (any) | {n} | " + " | ".join(f"{first['bream'][m]:.4g}" for m in METRIC_NAMES) + " | – |")
        for r in (r for r in rows if r["n_agents"] == n):
            lines.append(f"| {r['model']} | {n} | " + " | ".join(f"{r['tuned'][m]:.4g}" for m in METRIC_NAMES)
                         + f" | {len(r['beats_bream_on'])}/6 |")
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "contexts.md", text)
    atomic_write_text(args.out / "contexts.json", json.dumps(rows, indent=1, default=float) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
