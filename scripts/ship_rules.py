"""Ship tuned rules: copy a run's ``best_rules.json`` into ``flock_envs/rules/`` under its shipped name.

Usage::

    python scripts/ship_rules.py brian runs/reproduce        # n20, n60, n100 and mixed of gflock reproduce --optimize
    python scripts/ship_rules.py brian runs/reproduce --only n20
    python scripts/ship_rules.py brian-robust runs/robust    # python scripts/tune_robust.py --out runs/robust
    python scripts/ship_rules.py brian-guard runs/guard      # python scripts/guard_rules.py --out runs/guard
    python scripts/ship_rules.py brian-guard2 runs/guard100t8  # tune_robust.py --seeds 1 2 --select targets (its docs)
    python scripts/ship_rules.py brian-guard3 runs/crowd     # guard_rules.py --rules brian-guard2 --out runs/crowd ...
    python scripts/ship_rules.py brian-guard4 runs/margin    # guard_rules.py --rules brian-guard3 --out runs/margin ...
    python scripts/ship_rules.py brian-guard5 runs/lov4      # guard_rules.py --rules brian-guard4 --out runs/lov4 ...

The shipped file is the run's file with two changes only: its ``name`` (``brian_n20``, ...,
``brian_n20+60+100`` for the generalist, ``brian-robust``, ``brian-guard``, ``brian-guard2``, ``brian-guard3``, ``brian-guard4``, ``brian-guard5``) and ``meta.shipped_as`` saying where
it came from. The weights, the model, the controller settings and ``meta.command`` stay as the
run wrote them, so ``python scripts/remake_rules.py flock_envs/rules/<file>`` re-makes the file
from its recipe and checks it bit for bit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RULES = ROOT / "flock_envs" / "rules"
sys.path.insert(0, str(ROOT))

from flock_envs.fileio import atomic_write_text  # noqa: E402
from flock_envs.rulesets import CARRY_OVER, load_ruleset  # noqa: E402

#: What ships from a ``gflock reproduce --optimize`` folder: run subfolder -> (file, name).
BRIAN = {"n20": ("brian_n20.json", "brian_n20"), "n60": ("brian_n60.json", "brian_n60"),
         "n100": ("brian_n100.json", "brian_n100"), "mixed": ("brian_mixed.json", "brian_n20+60+100")}


def ship(source: Path, target: Path, name: str) -> None:
    """Write ``source`` (a validated rules file) to ``target`` with ``name`` and ``meta.shipped_as``."""
    load_ruleset(source)  # refuse a broken file before anything is replaced
    doc = json.loads(source.read_text())
    doc["name"] = name
    rel = target.relative_to(ROOT) if target.is_relative_to(ROOT) else target
    doc.setdefault("meta", {})["shipped_as"] = f"{rel}: {source} of the command, its name set to {name}"
    atomic_write_text(target, json.dumps(doc, indent=2) + "\n")
    print(f"shipped {source} -> {rel} ({name})")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=["brian", *CARRY_OVER])
    p.add_argument("run", type=Path, help="the run folder")
    p.add_argument("--only", nargs="+", choices=sorted(BRIAN), help="ship only these (brian)")
    p.add_argument("--to", type=Path, default=RULES, help="target folder (default: flock_envs/rules)")
    args = p.parse_args(argv)
    if args.what in CARRY_OVER:
        ship(args.run / "best_rules.json", args.to / CARRY_OVER[args.what][0], args.what)
        return 0
    for key in args.only or BRIAN:
        file, name = BRIAN[key]
        ship(args.run / key / "best_rules.json", args.to / file, name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
