"""Re-make a rules file from the command in its ``meta`` and check it bit for bit.

Usage::

    python scripts/remake_rules.py flock_envs/rules/brian_n20.json          # the shipped BRIAN(20)
    python scripts/remake_rules.py runs/n20/best_rules.json --work /tmp/re   # any tuned rules file

Every rules file a tuner writes records, in ``meta.command``, the command that made it
(``gflock optimize ...``, ``gflock reproduce --optimize ...`` or ``python scripts/tune_robust.py
...``). This script runs that command again into a fresh folder (``--work``, default a
temporary one; its ``--out`` replaced), finds the rules file it wrote and compares the
weights, the model's parameters and the controller settings with the given file's, bit for bit. For a
``gflock reproduce --optimize`` recipe of one swarm size it adds ``--sizes N`` (that size's
run is the same run with or without the other sizes; the generalist needs them all).

Prints what it ran, how long it took and the verdict; exits 0 when the file is re-made bit for
bit, 1 when it is not (with the largest difference), 2 on a file it cannot re-make.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flock_envs.rulesets import load_rules, load_ruleset, settings_differ  # noqa: E402


def remake_command(command: str, meta: dict, out: Path) -> tuple[list[str], Path]:
    """The argv that re-makes a rules file from its recorded ``command`` into ``out``, and
    where that run writes the rules file.

    Raises:
        ValueError: a command this script does not know how to re-run.
    """
    words = shlex.split(command)
    if not words:
        raise ValueError("meta.command is empty")
    if words[0] == "gflock":
        argv, rest = [sys.executable, "-m", "optimizers.cli"], words[1:]
    elif words[0] in ("python", "python3") and len(words) > 1 and words[1].startswith("scripts/"):
        argv, rest = [sys.executable, str(ROOT / words[1])], words[2:]
    else:
        raise ValueError(f"meta.command {command!r}: not a gflock command nor a scripts/ script")
    kept, skip = [], False
    for w in rest:  # drop --out DIR / --out=DIR, --force and --resume: the re-make is a fresh run
        if skip:
            skip = False
        elif w == "--out":
            skip = True
        elif not (w.startswith("--out=") or w in ("--force", "--resume")):
            kept.append(w)
    sub = kept[0] if kept and words[0] == "gflock" else None
    if sub == "reproduce":
        sizes = list(meta.get("n_agents") or [])
        if "--sizes" not in kept and len(sizes) == 1:
            kept += ["--sizes", str(sizes[0])]
        where = out / ("mixed" if len(sizes) > 1 else f"n{sizes[0]}") / "best_rules.json"
    else:
        where = out / "best_rules.json"
    return [*argv, *kept, "--out", str(out)], where


def compare(given: Path, made: Path) -> tuple[bool, float, list[str]]:
    """Whether two rules files hold the same model, weights, parameters and controller settings
    bit for bit (a setting a file lacks is its default), the largest absolute difference of
    their vectors, and the names of the settings that differ."""
    a = load_ruleset(given)
    b = load_ruleset(made)
    settings = list(settings_differ(a.config, b.config))
    if a.model.name != b.model.name or a.vector.shape != b.vector.shape:
        return False, float("inf"), settings
    diff = float(np.max(np.abs(a.vector - b.vector))) if a.vector.size else 0.0
    return bool(np.array_equal(a.vector, b.vector)) and not settings, diff, settings


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rules", type=Path, help="the rules file to re-make")
    p.add_argument("--work", type=Path, default=None, help="folder of the re-made run (default: a temporary one)")
    args = p.parse_args(argv)
    try:
        _, meta = load_rules(args.rules)
        command = meta.get("command")
        if not isinstance(command, str):
            raise ValueError(f"{args.rules}: meta records no command")
        with tempfile.TemporaryDirectory(prefix="remake-") as tmp:
            out = args.work if args.work is not None else Path(tmp) / "run"
            if out.exists() and any(out.iterdir()):
                raise ValueError(f"--work {out}: not empty; choose a new folder")
            run, made = remake_command(command, meta, out)
            print(f"recorded: {command}\nre-making: {shlex.join(run)}", flush=True)
            t0 = time.perf_counter()
            subprocess.run(run, cwd=ROOT, check=True)
            seconds = time.perf_counter() - t0
            same, diff, settings = compare(args.rules, made)
    except (ValueError, OSError, subprocess.CalledProcessError) as exc:
        print(f"remake_rules: {exc}", file=sys.stderr)
        return 2
    verdict = ("re-made bit for bit" if same else f"NOT re-made: largest weight difference {diff:.3g}"
               + (f", settings {settings} differ" if settings else ""))
    print(f"{args.rules}: {verdict} ({seconds:.0f} s)")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
