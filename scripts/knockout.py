"""Which of a platform's realism options costs a rule set its robots: each switched off in turn.

Usage::

    python scripts/knockout.py --rules brian-guard --platform robotsim_like --out runs/knockout_robotsim
    python scripts/knockout.py --rules brian-guard --platform outdoor_drone --sizes 100 \\
        --validation-seeds 30 --out runs/knockout_outdoor

The rules fly every cell (``--scenarios`` x ``--sizes``) under the platform, once with all its
options (the first row), then once per option group with that group back at ``SimConfig``'s
default and the rest of the platform kept. The groups are the platform's overrides, one each,
except the fix noise (``position_noise`` and ``velocity_noise``) and the wind (``wind_speed``,
``wind_angle``, ``wind_gust`` and ``wind_gust_time``), which go together; an override equal to
the default gets no row. (An override that changes nothing in this model, such as a delay below
half a step, gets a row equal to the first.) ``--no-collisions`` flies every row again
with ``collision_distance = 0`` (robots pass through each other: what is left are wall contacts
and hardware failures), so the table also splits the deaths by kind.

A diagnosis, not a choice: it flies the validation layouts 2000.. (``--validation-seeds K``:
2000..2000+K-1, at most 1000, so never the sealed test's 3000..). All rows fly the same layouts
(common random numbers), the rules with their own model and controller settings.

Writes ``--out``/``knockout.md`` (the table, the command), ``knockout.csv`` (every row, variant
and cell: death and arrival rates), ``knockout.png`` (the mean deaths per row) and ``run.json``
(every setting). Deterministic: the same command writes the same files.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flock_envs  # noqa: E402
from flock_envs.conditions import (VALIDATION_FIRST, VALIDATION_SEEDS, Condition, Conditions,  # noqa: E402
                                   evaluate_conditions, validation_seeds)
from flock_envs.fileio import atomic_write_text  # noqa: E402
from flock_envs.params import SimConfig  # noqa: E402
from flock_envs.platforms import get_platform  # noqa: E402
from flock_envs.scenarios.registry import SCENARIOS  # noqa: E402

#: Options switched off together (a platform's other overrides each make a group of their own).
GROUPS = {"fix noise": ("position_noise", "velocity_noise"),
          "wind": ("wind_speed", "wind_angle", "wind_gust", "wind_gust_time")}
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(SimConfig)}


def option_groups(platform: str) -> list[tuple[str, dict[str, float]]]:
    """``(label, fields back at their defaults)`` for each option group that ``platform`` changes, in its order."""
    overrides = get_platform(platform).overrides
    changed = [k for k, v in overrides.items() if v != _DEFAULTS[k]]
    out, seen = [], set()
    for key in changed:
        if key in seen:
            continue
        label = next((g for g, keys in GROUPS.items() if key in keys), key)
        keys = GROUPS.get(label, (key,))
        seen.update(keys)
        out.append((label, {k: _DEFAULTS[k] for k in keys if k in overrides}))
    return out


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", default="brian-guard",
                   help="a shipped rule set's name or a rules file (default: brian-guard)")
    p.add_argument("--platform", default="robotsim_like",
                   help="the platform whose options are switched off (default: robotsim_like)")
    p.add_argument("--scenarios", nargs="+", default=["tunnel", "random"], help="map families (default: tunnel random)")
    p.add_argument("--sizes", nargs="+", type=int, default=[20, 100], help="swarm sizes (default: 20 100)")
    p.add_argument("--validation-seeds", type=int, default=len(VALIDATION_SEEDS), metavar="K",
                   help=f"validation layouts {VALIDATION_FIRST}..{VALIDATION_FIRST}+K-1 (1..1000; "
                        f"default: {len(VALIDATION_SEEDS)})")
    p.add_argument("--no-collisions", action="store_true", help="every row again with collision_distance = 0")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        validation_seeds(args.validation_seeds)
    except ValueError as e:
        p.error(f"--validation-seeds {e}")
    try:
        get_platform(args.platform)
    except (KeyError, ValueError) as e:
        p.error(str(e))
    bad = [n for n in args.sizes if n < 1]
    if bad:
        p.error(f"--sizes must be >= 1, got {bad}")
    unknown = [sc for sc in args.scenarios if sc not in SCENARIOS]
    if unknown:
        p.error(f"unknown scenario(s) {unknown}; available: {sorted(SCENARIOS)}")
    try:  # before anything flies: a bad rules name or file fails here, naming itself
        flock_envs.ruleset(args.rules)
    except (KeyError, ValueError, OSError) as e:
        p.error(f"--rules {args.rules}: {e}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    given = list(argv if argv is not None else sys.argv[1:])
    rules = flock_envs.ruleset(args.rules)
    seeds = validation_seeds(args.validation_seeds)
    cells = [(sc, n) for sc in args.scenarios for n in args.sizes]
    rows = [("nothing", {})] + option_groups(args.platform)
    variants = [("as is", {})] + ([("no robot collisions", {"collision_distance": 0.0})] if args.no_collisions else [])
    jobs = [(r, v) for r in rows for v in variants]
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), desc=f"knockout {args.platform}", unit="row")
    t0 = time.perf_counter()
    results = {}  # (row label, variant label) -> (deaths (cells,), arrivals (cells,))
    for (label, off), (vlabel, extra) in jobs:
        conds = Conditions(tuple(Condition(sc, n, args.platform, {**off, **extra}) for sc, n in cells))
        res = evaluate_conditions(rules.vector[None], conds, seeds=seeds, model=rules.model, reference=None,
                                  **rules.config)
        results[label, vlabel] = (res.metric("death_rate")[0], res.metric("arrival_rate")[0])
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{label}: {100 * results[label, vlabel][0].mean():.1f} % lost")
    if bar is not None:
        bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    command = "python scripts/knockout.py " + shlex.join(given)
    record = {"command": command, "rules": args.rules, "model": rules.model.name, "vector": rules.vector.tolist(),
              "config": rules.config, "platform": args.platform,
              "overrides": dict(get_platform(args.platform).overrides),
              "cells": [f"{sc} n={n}" for sc, n in cells], "validation_seeds": list(seeds),
              "rows": {label: off for label, off in rows}, "variants": {v: e for v, e in variants},
              "flock_envs_version": flock_envs.__version__, "numpy": np.__version__}
    atomic_write_text(args.out / "run.json", json.dumps(record, indent=2) + "\n")
    lines = [f"# What kills {args.rules} under `{args.platform}`: its options switched off in turn", "",
             f"`{command}`", "",
             f"Deaths (% of robots), validation layouts {seeds[0]}..{seeds[-1]}; each row switches the named "
             f"options back to SimConfig's defaults and keeps the rest of `{args.platform}`.", ""]
    for vlabel, _ in variants:
        lines += [f"**{vlabel}**", "", "| switched off | " + " | ".join(record["cells"]) + " | mean | arrival |",
                  "|---|" + "---|" * (len(cells) + 2)]
        for label, _ in rows:
            d, a = results[label, vlabel]
            lines.append(f"| {label} | " + " | ".join(f"{100 * x:.1f}" for x in d)
                         + f" | {100 * d.mean():.1f} | {100 * a.mean():.1f} |")
        lines.append("")
    atomic_write_text(args.out / "knockout.md", "\n".join(lines))
    with open(args.out / "knockout.csv.tmp", "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["switched_off", "variant", "cell", "death_rate", "arrival_rate"])
        for (label, vlabel), (d, a) in results.items():
            for cell, dd, aa in zip(record["cells"], d, a):
                w.writerow([label, vlabel, cell, f"{dd:.6f}", f"{aa:.6f}"])
    os.replace(args.out / "knockout.csv.tmp", args.out / "knockout.csv")
    plot(args, rows, variants, results)
    print(f"wrote {args.out}/knockout.md, .csv, .png ({time.perf_counter() - t0:.0f} s)")
    return 0


def plot(args: argparse.Namespace, rows, variants, results) -> None:
    """Horizontal bars: the mean deaths of each row, one bar per variant."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 0.45 * len(rows) * len(variants) + 1.2))
    height = 0.8 / len(variants)
    y = np.arange(len(rows))
    for k, (vlabel, _) in enumerate(variants):
        means = [100 * results[label, vlabel][0].mean() for label, _ in rows]
        ax.barh(y + k * height, means, height, label=vlabel)
    ax.set_yticks(y + height * (len(variants) - 1) / 2, [label for label, _ in rows])
    ax.invert_yaxis()
    ax.set_xlabel("robots lost (%, mean over the cells)")
    ax.set_title(f"{args.rules} under {args.platform}: each option switched off")
    ax.legend(loc="lower right")
    fig.tight_layout()
    tmp = args.out / "knockout.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, args.out / "knockout.png")


if __name__ == "__main__":
    raise SystemExit(main())
