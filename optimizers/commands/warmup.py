"""``gflock warmup``: compile every kernel once after installing, so the first run starts in seconds."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "warmup", help="compile the simulator's kernels once (numba's cache), so later runs start in seconds",
        description="Compile (or load from numba's cache) every kernel the default evaluate runs. A fresh "
                    "install compiles them on first use (minutes of CPU); after this, the first evaluate "
                    "takes about a second.")
    p.add_argument("--parallel", action="store_true",
                   help="compile the action step in a second process meanwhile (pays with two idle cores)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flock_envs.warmup import warmup

    times = warmup(parallel=args.parallel)
    print(f"flock_envs kernels ready in {times['total']:.1f} s (sensing {times['sense']:.1f} s, action "
          f"{times['act']:.1f} s, run loop {times['run']:.1f} s, cumulative)")
    return 0
