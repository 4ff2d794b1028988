"""``gflock simulate``: fly a rule set (or a learned policy), print its metrics, write a GIF.

With no arguments: BREAM, 20 robots, the ``tunnel`` scenario, seed 0, ``simulate.gif``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from flock_envs import METRIC_NAMES, evaluate
from flock_envs.envs.render import MAX_TRAIL, MAX_WIDTH
from flock_envs.fileio import atomic_savefig
from flock_envs.params import SimConfig, weights_to_dict
from flock_envs.rulesets import SHIPPED_NAMES, ruleset
from flock_envs.text import printable

from ..reproduce import draw_traces, markdown_table, sample_sd
from ..results import atomic_write_text, to_jsonable
from .common import add_force_argument, add_sim_arguments, check_input_file, check_outputs, int_in, sim_config

#: Most GIF frames.
MAX_FRAMES = 10_000
#: Largest recorded trajectory (positions and flags of every step), in bytes.
MAX_TRAJECTORY_BYTES = 2 * 1024**3

#: Per-seed columns are printed up to this many seeds (mean and sd always).
_MAX_SEED_COLUMNS = 6


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="fly rules or a policy, print the metrics, write a GIF",
        description="Fly a rule set (or a learned policy) on the given seeds, print every metric "
                    "(mean, sd and per seed) and draw the first seed's episode as a GIF / PNG.")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--rules", default="bream",
                      help=f"a shipped name ({', '.join(SHIPPED_NAMES)}; 'brian': the rules for --n-agents) "
                           "or a rules JSON file (default: %(default)s)")
    what.add_argument("--policy", default=None, metavar="ZIP",
                      help="a learned per-robot policy (.zip from gflock train-rl) instead of rules; "
                           "it holds pickled Python objects: load only files from a trusted source")
    add_sim_arguments(p)
    p.add_argument("--seeds", type=int_in(0), nargs="+", default=[0], help="start-layout seeds (default: 0)")
    add_output_arguments(p, "simulate.gif")
    p.set_defaults(func=run)


def add_output_arguments(p: argparse.ArgumentParser, gif: str) -> None:
    """The output flags of ``simulate`` and ``transfer``: the GIF (default ``gif``) and its
    frames, size and trail, a PNG, the metrics JSON, ``--force``."""
    p.add_argument("--gif", default=gif, help="animation of the first seed (default: %(default)s)")
    p.add_argument("--no-gif", action="store_true", help="do not write the GIF")
    p.add_argument("--png", default=None, help="also write the final frame with every robot's trace (default: none)")
    p.add_argument("--json", default=None, help="also write the metrics (mean and per seed) as JSON (default: none)")
    add_force_argument(p, "--gif, --png and --json files (default: refuse)")
    p.add_argument("--max-frames", type=int_in(2, MAX_FRAMES), default=150,
                   help=f"GIF frames at most, 2..{MAX_FRAMES}; steps are subsampled evenly (default: %(default)s)")
    p.add_argument("--fps", type=float, default=20.0, help="GIF frame rate, (0, 100] (default: %(default)s)")
    p.add_argument("--width", type=int_in(16, MAX_WIDTH), default=720,
                   help=f"GIF width in pixels, 16..{MAX_WIDTH} (default: %(default)s)")
    p.add_argument("--trail", type=int_in(0, MAX_TRAIL), default=20,
                   help=f"GIF trail length in steps, 0..{MAX_TRAIL} (default: %(default)s)")


def metric_names(metrics: dict[str, Any]) -> list[str]:
    """The paper's metrics first (Table I order), then the rest (arrival rate, episode time, factors)."""
    return [*METRIC_NAMES, *(k for k in metrics if k not in METRIC_NAMES)]


def metrics_table(per_seed: dict[str, np.ndarray], seeds: tuple[int, ...]) -> str:
    """Markdown table of every metric of one evaluated row: mean, sd and each seed."""
    show = len(seeds) <= _MAX_SEED_COLUMNS
    header = ["metric", "mean", "sd"] + ([f"seed {s}" for s in seeds] if show else [])
    rows = []
    for name in metric_names(per_seed):
        v = np.asarray(per_seed[name], dtype=np.float64)
        rows.append([name, f"{v.mean():.4g}", f"{sample_sd(v):.2g}"] + ([f"{x:.4g}" for x in v] if show else []))
    return markdown_table(header, rows)


def _write_gif(ev, path: str, args: argparse.Namespace) -> str:
    from flock_envs.envs.render import Renderer, write_gif

    # Frames 0, every, 2 * every, ... plus the last step: at most max_frames in all.
    every = max(1, math.ceil((len(ev.trajectory) - 1) / (args.max_frames - 1)))
    # the first seed's own map (a family draws one per seed) and the config's dt (moving obstacles)
    frames = Renderer(ev.layout(0), width=args.width, trail=args.trail, config=ev.config).frames_from_trajectory(
        ev.trajectory, b=0, every=every)
    write_gif(frames, path, fps=args.fps)
    return f"{len(frames)} frames, every {every} steps, {Path(path).stat().st_size / 1e6:.2f} MB"


def _write_png(ev, path: str, label: str, seed: int) -> None:
    import matplotlib.pyplot as plt  # lazy: only --png needs matplotlib

    layout = ev.layout(0)  # the first seed's own map
    xmin, ymin, xmax, ymax = layout.bounds
    fig, ax = plt.subplots(figsize=(10, 10 * (ymax - ymin) / (xmax - xmin) + 0.6))
    draw_traces(ax, layout, ev.trajectory, b=0,
                title=f"{label}, {ev.trajectory[0][0].shape[1]} robots, seed {seed}")
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=130)
    finally:
        plt.close(fig)


def check_trajectory_memory(config: SimConfig, n_agents: int, n_episodes: int) -> int:
    """Bytes a recorded trajectory may take; a MemoryError saying so above :data:`MAX_TRAJECTORY_BYTES`."""
    nbytes = (config.max_steps + 1) * n_episodes * n_agents * (2 * 8 + 2)  # positions, alive, arrived
    if nbytes > MAX_TRAJECTORY_BYTES:
        raise MemoryError(f"recording {config.max_steps + 1} steps of {n_episodes} x {n_agents} robots for the "
                          f"GIF / PNG would take up to {nbytes / 1024**3:.1f} GiB (at most "
                          f"{MAX_TRAJECTORY_BYTES / 1024**3:.0f} GiB); use fewer --seeds, robots or steps, "
                          f"or --no-gif without --png")
    return nbytes


def run(args: argparse.Namespace) -> int:
    if args.max_frames < 2:
        raise ValueError(f"--max-frames must be >= 2 (first and last step), got {args.max_frames}")
    if not 0 < args.fps <= 100:
        raise ValueError(f"--fps must be in (0, 100], got {args.fps}")
    cfg = sim_config(args)
    seeds = tuple(args.seeds)
    gif = None if args.no_gif else args.gif
    check_outputs({"--gif": gif, "--png": args.png, "--json": args.json}, args.force)
    record = bool(gif or args.png)
    if record:
        check_trajectory_memory(SimConfig.from_kwargs(**cfg), args.n_agents, len(seeds))
    weights = None
    if args.policy is not None:
        try:
            from ..rl import evaluate_policy  # lazy: needs the sb3 extra
        except ImportError as exc:
            raise ImportError(f"--policy: {exc}") from None

        ev = evaluate_policy(args.policy, scenario=args.scenario, n_agents=args.n_agents, seeds=seeds,
                             record_trajectory=record, **cfg)
        label = f"policy {Path(args.policy).name}"
    else:
        if str(args.rules).lower() not in SHIPPED_NAMES:
            check_input_file(args.rules, "--rules")
        rules = ruleset(args.rules, args.n_agents)  # its model and controller settings apply; flags override
        weights, label = rules.vector, printable(rules.name)
        ev = evaluate(rules, scenario=args.scenario, n_agents=args.n_agents, seeds=seeds,
                      record_trajectory=record, **cfg)
    per_seed = {k: v[0] for k, v in ev.per_seed.items()}  # one row: the rules or the policy
    print(f"## {label}: {args.n_agents} robots, scenario {args.scenario!r}, seeds {list(seeds)}\n")
    print(metrics_table(per_seed, seeds))
    if gif:
        print(f"\nwrote {gif} ({_write_gif(ev, gif, args)}; seed {seeds[0]})")
    if args.png:
        _write_png(ev, args.png, label, seeds[0])
        print(f"wrote {args.png}")
    if args.json:
        doc = {"label": label, "scenario": args.scenario, "n_agents": args.n_agents, "seeds": list(seeds),
               "config": ev.config.to_dict(),
               "model": None if weights is None else rules.model.name,
               "weights": None if weights is None else weights_to_dict(weights[:20]),
               "params": None if weights is None or rules.model.is_paper else rules.model.params_to_dict(weights),
               "metrics": ev.row(0), "per_seed": per_seed}
        atomic_write_text(args.json, json.dumps(to_jsonable(doc), indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
