"""Give tuned ``gflock-brake`` rules the hard guard of ``gflock-guard``, its parameters chosen on validation.

Usage::

    python scripts/guard_rules.py --rules brian-robust --out runs/guard      # flock_envs/rules/brian_guard.json
    python scripts/guard_rules.py --rules brian-robust --out /tmp/g --grid guard.wall_offset=0.3,0.5
    python scripts/guard_rules.py --rules brian-guard2 --out runs/crowd --grid crowd_brake=0.5,1,2

The rules' values stay as they are: a ``gflock-brake`` rule set's 34 get the six guard
parameters at the model's defaults (a ``gflock-guard`` rule set keeps its own 40) and
``--grid NAME=V1,V2,...`` (repeatable) names the ones tried, every combination; a grid may also name the guard's controller settings
``crowd_brake``, ``crowd_floor``, ``guard_delay_margin``, ``guard_delay_horizon`` and ``late_own_velocity`` (0 or 1)
(recorded in the rules file's settings). Each
candidate flies the 16 target cells of issue 16 (the paper's map and ``random`` maps, 20 and
100 robots, ideal and each platform but ``robotsim_like``) on the validation layouts
2000..2009 (``--validation-seeds K``: 2000..2000+K-1), never the sealed test layouts. The best
meets the most targets (deaths <= 1 %, arrival >= 95 %), then has the lowest mean death rate
(then the grid's order). Deterministic:
the same command writes the same file bit for bit (``scripts/remake_rules.py``).

Writes ``--out``/``best_rules.json`` (``meta``: the command with its grid, every candidate's
targets met and mean death rate on validation, the chosen one's per-cell rates, the base rules'
vector and own record) and ``--out``/``grid.json`` (every candidate's per-cell rates). ``--rules``
is read when the script runs: a re-tuned ``brian-robust`` makes a different file, which
``scripts/remake_rules.py`` then reports (the base vector is in ``meta``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import flock_envs  # noqa: E402
from flock_envs.conditions import (TARGET_CELLS, VALIDATION_FIRST, VALIDATION_SEEDS,  # noqa: E402
                                   target_rates, validation_seeds)
from flock_envs.fileio import atomic_write_text  # noqa: E402
from flock_envs.models import GUARD, N_WEIGHTS  # noqa: E402
from flock_envs.params import SimConfig, field_bounds  # noqa: E402
from flock_envs.rulesets import save_rules  # noqa: E402

#: The grid of the shipped brian-guard (chosen on validation, see docs/rule-models.md).
DEFAULT_GRID = ("guard.wall_offset=0.25,0.3,0.4", "guard.wall_accel=0.7,1.0,1.5", "guard.neighbour_accel=1.0,1.5,2.0")


#: Controller settings a grid may name besides the guard's parameters (recorded in the rules file).
SETTINGS = ("crowd_brake", "crowd_floor", "guard_delay_margin", "guard_delay_horizon", "late_own_velocity")


def _bounds(name: str) -> tuple[float, float]:
    if name in SETTINGS:
        return field_bounds(name)
    k = GUARD.names.index(name)
    return GUARD.low[k], GUARD.high[k]


def parse_grid(items: list[str]) -> dict[str, list[float]]:
    """``NAME=V1,V2`` items -> {name: values}, each value inside the parameter's (or setting's) bounds."""
    grid: dict[str, list[float]] = {}
    guard_names = GUARD.names[N_WEIGHTS + len(GUARD.extra) - 6:]
    for item in items:
        name, _, values = item.partition("=")
        if name not in guard_names and name not in SETTINGS:
            raise SystemExit(f"--grid {item!r}: {name!r} is neither a guard parameter nor a setting; they are "
                             f"{list(guard_names) + list(SETTINGS)}")
        try:
            vals = [float(v) for v in values.split(",") if v]
        except ValueError:
            raise SystemExit(f"--grid {item!r}: values must be numbers") from None
        low, high = _bounds(name)
        bad = [v for v in vals if not low <= v <= high]
        if not vals or bad:
            raise SystemExit(f"--grid {item!r}: values must lie in [{low:g}, {high:g}], got {values!r}")
        for v in vals if name in SETTINGS else ():  # a setting's own rules beyond its bounds (a switch: 0 or 1)
            try:
                SimConfig.from_kwargs(**{name: v})
            except ValueError as e:
                raise SystemExit(f"--grid {item!r}: {e}") from None
        grid[name] = vals
    return grid


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", default="brian-robust",
                   help="gflock-brake or gflock-guard rules (a shipped name or a file)")
    p.add_argument("--grid", action="append", metavar="NAME=V1,V2", help="guard values tried (default: the shipped grid)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--validation-seeds", type=int, default=len(VALIDATION_SEEDS), metavar="K",
                   help=f"validation layouts {VALIDATION_FIRST}..{VALIDATION_FIRST}+K-1 (1..1000, so never the "
                        f"sealed test's 3000..; default: {len(VALIDATION_SEEDS)})")
    args = p.parse_args(argv)
    try:
        seeds = validation_seeds(args.validation_seeds)
    except ValueError as e:
        p.error(f"--validation-seeds {e}")
    base = flock_envs.ruleset(args.rules)
    if base.model.name not in ("gflock-brake", "gflock-guard"):
        raise SystemExit(f"--rules {args.rules}: its model is {base.model.name!r}, not 'gflock-brake' or "
                         "'gflock-guard'")
    grid = parse_grid(args.grid or list(DEFAULT_GRID))
    # gflock-brake rules get the guard at its defaults; gflock-guard rules keep their own values
    start = (base.vector.copy() if base.model is GUARD
             else np.concatenate([base.vector, GUARD.defaults()[len(base.vector) - N_WEIGHTS:]]))
    names = list(grid)
    rows = []
    t0 = time.perf_counter()
    combos = list(itertools.product(*grid.values()))
    best = None
    for n, values in enumerate(combos, 1):
        v = start.copy()
        config = dict(base.config)
        for name, val in zip(names, values):
            if name in SETTINGS:
                config[name] = val
            else:
                v[GUARD.names.index(name)] = val
        s = {"values": dict(zip(names, values)), **target_rates(v, seeds, model=GUARD, **config)}
        rows.append(s)
        if best is None or (s["met"], -s["mean_death_rate"]) > (best[0]["met"], -best[0]["mean_death_rate"]):
            best = (s, v, config)
        print(f"[{n}/{len(combos)}] {s['values']}: met {s['met']}/16, mean deaths {100 * s['mean_death_rate']:.2f} % "
              f"(best so far: met {best[0]['met']}, {100 * best[0]['mean_death_rate']:.2f} %; "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)
    chosen, vector, config = best
    args.out.mkdir(parents=True, exist_ok=True)
    given = list(argv if argv is not None else sys.argv[1:])
    if args.grid is None:  # the grid in the command itself: a re-make must not depend on DEFAULT_GRID
        given += [w for item in DEFAULT_GRID for w in ("--grid", item)]
    command = "python scripts/guard_rules.py " + shlex.join(given)
    meta = {"command": command, "base_rules": args.rules, "base_vector": base.vector.tolist(),
            "base_meta": base.meta, "grid": grid, "validation_seeds": list(seeds),
            "cells": TARGET_CELLS.labels, "chosen": chosen,
            "candidates": [{"values": r["values"], "met": r["met"], "mean_death_rate": r["mean_death_rate"]}
                           for r in rows],
            "flock_envs_version": flock_envs.__version__, "numpy": np.__version__}
    atomic_write_text(args.out / "grid.json", json.dumps({"grid": grid, "candidates": rows}, indent=1) + "\n")
    save_rules(args.out / "best_rules.json", vector, name=f"{base.name} guarded", meta=meta, model=GUARD,
               config=config)
    print(f"chosen {chosen['values']}: met {chosen['met']}/16 on validation, mean deaths "
          f"{100 * chosen['mean_death_rate']:.2f} %; wrote {args.out / 'best_rules.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
