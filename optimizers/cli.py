"""``gflock``: the command line, the one place that imports both packages.

Each subcommand lives in ``optimizers/commands/<name>.py`` and exposes
``register(subparsers)``, which adds its parser and sets ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = ("simulate", "optimize", "reproduce", "train_rl")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gflock", description="G-flocking swarm simulator and tuners")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"optimizers.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        # Bad input: one clear line, no traceback.
        print(f"gflock {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
