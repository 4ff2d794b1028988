"""``gflock warmup``: compile every kernel once after installing, so the first run starts in seconds."""

from __future__ import annotations

import argparse

from flock_envs.warmup import MODELS


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "warmup", help="compile the simulator's kernels once (numba's cache), so later runs start in seconds",
        description="Compile (or load from numba's cache) every kernel evaluate runs, for both rule models. A fresh "
                    "install compiles them on first use (minutes of CPU); after this, the first evaluate "
                    "takes about a second.")
    p.add_argument("--parallel", action="store_true",
                   help="compile the action step in a second process meanwhile (pays with two idle cores)")
    p.add_argument("--model", choices=MODELS, action="append",
                   help="only the kernels of this rule model (repeatable; default: every model)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flock_envs.warmup import report, warmup

    print(report(warmup(parallel=args.parallel, models=tuple(args.model or MODELS))))
    return 0
