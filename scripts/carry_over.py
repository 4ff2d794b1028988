"""Do the rules carry over? Deaths and arrivals on the sealed test layouts, per map family, size and platform.

Usage::

    python scripts/carry_over.py --out runs/carry_over                       # the docs' table (sealed test set)
    python scripts/carry_over.py --quick --out /tmp/co                       # a tiny try
    python scripts/carry_over.py --robust brian-guard2 --versus brian-guard --out runs/co2   # two of them, paired

Flies BREAM, BRIAN (the shipped per-size rules) and ``brian-robust`` (``--robust``: a shipped name
or a rules file, with its own model and controller settings) on the sealed test layouts
3000..3029 (``--seeds``), which no tuning or design choice looked at, paired: every rule set
meets the same start layouts and the same noise (``--versus``: a second robust rule set beside
it, and the paired difference of the two's death rates per cell). Cells: the paper's map and the ``random``
family, 20 and 100 robots, ideal robots and each platform. Then the paper's claim under ideal
conditions on the paper's map at 20, 60 and 100 robots: every one of the six metrics of
``brian-robust`` against BREAM, paired (``optimizers.stats.paired_comparison``).

Outputs in ``--out``: ``carry_over.md`` (both tables and the targets met or missed),
``carry_over.csv`` (one row per cell and rule set), ``carry_over.json`` (every per-layout value)
and ``carry_over.png`` (death and arrival rates per cell).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np

from flock_envs import BREAM, METRIC_NAMES, ruleset
from flock_envs.conditions import TARGETS, TEST_SEEDS
from flock_envs.evaluate import evaluate_rule_sets
from flock_envs.fileio import atomic_savefig, atomic_write_text
from optimizers.stats import mean_ci, paired_comparison

PLATFORM_NAMES = tuple(TARGETS)  # ideal robots, the three platforms and robotsim_like


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robust", default="brian-robust", help="the robust rules (default: %(default)s)")
    p.add_argument("--versus", default=None, metavar="RULES",
                   help="a second robust rule set flown beside it (a shipped name or a file): the paired "
                        "difference of their death rates per cell, with a 95 %% interval (default: none)")
    p.add_argument("--seeds", type=int, default=len(TEST_SEEDS), help="sealed test layouts from 3000 (default 30)")
    p.add_argument("--sizes", type=int, nargs="+", default=[20, 100], help="swarm sizes (default: 20 100)")
    p.add_argument("--claim-sizes", type=int, nargs="+", default=[20, 60, 100],
                   help="sizes of the ideal six-metric comparison (default: 20 60 100)")
    p.add_argument("--quick", action="store_true", help="4 layouts, 6 robots, 40 s episodes")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    args = p.parse_args(argv)
    seeds = list(TEST_SEEDS[:args.seeds]) if not args.quick else list(TEST_SEEDS[:4])
    sizes = args.sizes if not args.quick else [6]
    claim_sizes = args.claim_sizes if not args.quick else [6]
    extra = {"time_limit": 40.0} if args.quick else {}
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    rows, doc, lines = [], {"seeds": seeds, "cells": []}, []
    lines += ["| map | robots | platform | rules | death rate [95 % CI] | arrival rate [95 % CI] | target |",
              "|---|---|---|---|---|---|---|"]
    missed, versus_lines = [], []
    for scenario in ("tunnel", "random"):
        for n in sizes:
            robust = ruleset(args.robust, n)
            models = {"BREAM": BREAM, ruleset("brian", n).name: ruleset("brian", n)}
            for flag, spec, rules in (("--robust", args.robust, robust),
                                      ("--versus", args.versus, None if args.versus is None else ruleset(args.versus, n))):
                if rules is None:
                    continue
                if rules.name in models:
                    p.error(f"{flag} {spec!r}: its name {rules.name!r} is taken by another row")
                models[rules.name] = rules
            for plat in PLATFORM_NAMES:
                ev = evaluate_rule_sets(list(models.values()), scenario=scenario, n_agents=n, seeds=seeds,
                                        platform=plat, **extra)
                cell = {"scenario": scenario, "n_agents": n, "platform": plat or "ideal", "rules": {}}
                for i, name in enumerate(models):
                    d = ev.per_seed["death_rate"][i]
                    a = ev.per_seed["arrival_rate"][i]
                    dm, dlo, dhi = mean_ci(d, rng)
                    am, alo, ahi = mean_ci(a, rng)
                    target = ""
                    if models[name] is robust:
                        max_d, min_a = TARGETS[plat]
                        ok = dm <= max_d and am >= min_a
                        target = ("met" if ok else "missed") + f" (deaths <= {max_d:.0%}" + (
                            f", arrival >= {min_a:.0%})" if min_a else ")")
                        if not ok:
                            missed.append(f"{scenario} n={n} {plat or 'ideal'}: deaths {dm:.1%}, arrival {am:.1%}")
                    lines.append(f"| {scenario} | {n} | {plat or 'ideal'} | {name} | {dm:.1%} [{dlo:.1%}, {dhi:.1%}] "
                                 f"| {am:.1%} [{alo:.1%}, {ahi:.1%}] | {target} |")
                    rows.append({"scenario": scenario, "n_agents": n, "platform": plat or "ideal", "rules": name,
                                 "death_rate": dm, "death_low": dlo, "death_high": dhi, "arrival_rate": am,
                                 "arrival_low": alo, "arrival_high": ahi})
                    cell["rules"][name] = {m: ev.per_seed[m][i].tolist() for m in (*METRIC_NAMES, "arrival_rate")}
                if args.versus is not None:  # paired: the same layouts and noise for both
                    d_rob, d_vs = ev.per_seed["death_rate"][2], ev.per_seed["death_rate"][3]  # (models' order)
                    dm, dlo, dhi = mean_ci(d_rob - d_vs, rng)
                    versus_lines.append(f"| {scenario} | {n} | {plat or 'ideal'} | {d_rob.mean():.1%} | "
                                        f"{d_vs.mean():.1%} | {dm:+.1%} [{dlo:+.1%}, {dhi:+.1%}] |")
                doc["cells"].append(cell)
                print(f"{scenario} n={n} {plat or 'ideal'}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
    claim = ["", "| robots | metric | BREAM | robust | change [95 % CI] | verdict |", "|---|---|---|---|---|---|"]
    claim_ok = True
    for n in claim_sizes:
        robust = ruleset(args.robust, n)
        ev = evaluate_rule_sets([BREAM, robust], scenario="tunnel", n_agents=n, seeds=seeds, **extra)
        for m in METRIC_NAMES:
            c = paired_comparison(ev.per_seed[m][0], ev.per_seed[m][1], rng=np.random.default_rng(0))
            claim_ok &= c.verdict == "better"
            claim.append(f"| {n} | {m} | {c.bream_mean:.4g} | {c.brian_mean:.4g} | {c.change:+.1%} "
                         f"[{c.ci_low:+.1%}, {c.ci_high:+.1%}] | {c.verdict} |")
    args.out.mkdir(parents=True, exist_ok=True)
    head = [f"# Carry-over of `{args.robust}` on sealed test layouts {seeds[0]}..{seeds[-1]}", "",
            f"Command: `python scripts/carry_over.py {' '.join(argv if argv is not None else sys.argv[1:])}`", "",
            "Targets met in every cell." if not missed else "Targets missed: " + "; ".join(missed) + ".", "",
            f"Ideal, paper's map: {'better than BREAM on all six metrics at every size' if claim_ok else 'NOT better than BREAM on every metric at every size (see below)'}.",
            ""]
    if versus_lines:
        names = list(models)[2:]
        claim += ["", f"Paired death rates, `{names[0]}` minus `{names[1]}` (the same layouts; 95 % bootstrap interval):",
                  "", f"| map | robots | platform | {names[0]} | {names[1]} | difference [95 % CI] |",
                  "|---|---|---|---|---|---|", *versus_lines]
    text = "\n".join(head + lines + claim) + "\n"
    atomic_write_text(args.out / "carry_over.md", text)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(args.out / "carry_over.csv", buf.getvalue())
    atomic_write_text(args.out / "carry_over.json", json.dumps(doc) + "\n")
    plot(rows, args.out / "carry_over.png")
    print(text)
    print(f"{time.perf_counter() - start:.0f} s; wrote {args.out}/carry_over.{{md,csv,json,png}}", file=sys.stderr)
    return 0


def plot(rows: list[dict], path: Path) -> None:
    """Death and arrival rate per cell, one bar per rule set."""
    import matplotlib.pyplot as plt

    cells = list(dict.fromkeys((r["scenario"], r["n_agents"], r["platform"]) for r in rows))
    names = list(dict.fromkeys(r["rules"] if not r["rules"].startswith("BRIAN (") else "BRIAN" for r in rows))
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 0.55 * len(cells)), 6.5), sharex=True)
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        sel = [next(r for r in rows if (r["scenario"], r["n_agents"], r["platform"]) == c and
                    (r["rules"] == name or (name == "BRIAN" and r["rules"].startswith("BRIAN ("))))
               for c in cells]
        x = np.arange(len(cells)) + (k - (len(names) - 1) / 2) * width
        for ax, key in zip(axes, ("death_rate", "arrival_rate")):
            mean = np.array([r[key] for r in sel])
            err = np.array([[r[key] - r[key.replace("_rate", "_low")], r[key.replace("_rate", "_high")] - r[key]]
                            for r in sel]).T
            ax.bar(x, mean, width, yerr=err, label=name, capsize=2)
    axes[0].set_ylabel("death rate")
    axes[1].set_ylabel("arrival rate")
    axes[0].legend(ncol=len(names), fontsize=8)
    axes[1].set_xticks(np.arange(len(cells)))
    axes[1].set_xticklabels([f"{s} n={n}\n{p}" for s, n, p in cells], rotation=60, fontsize=7)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=110)
    finally:
        plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
