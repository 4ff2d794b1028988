"""``gflock transfer``: fly a rule set in another physics engine (MuJoCo), print the same metrics as ``simulate``.

Every robot runs its own :class:`flock_envs.RobotController` on the engine's state; the
world is built from the scenario (``flock_envs/engines/mujoco.py``). ``--compare`` also flies
our simulator on the same seeds and prints both side by side.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from flock_envs import evaluate
from flock_envs.params import SimConfig, weights_to_dict
from flock_envs.rulesets import SHIPPED_NAMES, ruleset

from ..reproduce import markdown_table, sample_sd
from ..results import atomic_write_text, to_jsonable
from .common import add_sim_arguments, check_outputs, int_in, sim_config
from .simulate import (add_output_arguments, check_trajectory_memory, metric_names, metrics_table, _write_gif,
                       _write_png)

ENGINES = ("mujoco",)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "transfer", help="fly rules in another physics engine (MuJoCo), print the metrics",
        description="Fly a rule set in MuJoCo: every robot runs its own RobotController on MuJoCo's state; "
                    "walls are geoms, moving obstacles mocap bodies, robots bodies with mass, drag and a "
                    "force-limited velocity loop. Prints the same metrics as gflock simulate.")
    p.add_argument("--engine", default="mujoco", choices=ENGINES, help="physics engine (default: %(default)s)")
    p.add_argument("--rules", default="bream",
                   help=f"a shipped name ({', '.join(SHIPPED_NAMES)}; 'brian': the rules for --n-agents) "
                        "or a rules JSON file (default: %(default)s)")
    add_sim_arguments(p)
    p.add_argument("--seeds", type=int_in(0), nargs="+", default=[0], help="start-layout seeds (default: 0)")
    p.add_argument("--compare", action="store_true", help="also fly our simulator on the same seeds and print both")
    phys = p.add_argument_group("the robots' physics in the engine")
    phys.add_argument("--mass", type=float, default=1.0, help="robot mass, kg (default: %(default)s)")
    phys.add_argument("--drag", type=float, default=0.5,
                      help="linear drag per unit mass, 1/s (joint damping = mass * drag, relative to the air in "
                           "wind; default: %(default)s)")
    phys.add_argument("--substeps", type=int_in(1, 10_000), default=20,
                      help="physics steps per control period dt (default: %(default)s)")
    phys.add_argument("--track-time", type=float, default=0.05,
                      help="time constant of the velocity loop when relaxation_time is 0, s (default: %(default)s)")
    phys.add_argument("--thrust", type=float, default=1.0,
                      help="force limit as a multiple of mass * a_max (default: %(default)s)")
    phys.add_argument("--kinematic", action="store_true",
                      help="check mode: set each velocity to what ours gives it (command, inertia, kicks), no "
                           "forces (MuJoCo integrates our model; no wind)")
    phys.add_argument("--robot-contact", choices=("physics", "control"), default="physics",
                      help="check robot-robot contacts at every physics step or only at control steps, as ours "
                           "(a diagnostic; default: %(default)s)")
    add_output_arguments(p, "transfer.gif")
    p.set_defaults(func=run)


def comparison_table(ours: dict[str, np.ndarray], theirs: dict[str, np.ndarray], engine: str) -> str:
    """Markdown: every metric's mean and sd in our simulator and in the engine."""
    rows = []
    for name in metric_names(theirs):
        a = np.asarray(ours[name], dtype=np.float64)
        b = np.asarray(theirs[name], dtype=np.float64)
        rows.append([name, f"{a.mean():.4g}", f"{sample_sd(a):.2g}", f"{b.mean():.4g}", f"{sample_sd(b):.2g}"])
    return markdown_table(["metric", "ours", "sd", engine, "sd"], rows)


def run(args: argparse.Namespace) -> int:
    from flock_envs.engines.mujoco import MujocoParams, import_mujoco, transfer  # lazy: the [mujoco] extra

    if not 0 < args.fps <= 100:
        raise ValueError(f"--fps must be in (0, 100], got {args.fps}")
    params = MujocoParams(mass=args.mass, drag=args.drag, substeps=args.substeps, track_time=args.track_time,
                          thrust=args.thrust, kinematic=args.kinematic, robot_contact=args.robot_contact)
    import_mujoco()  # fail before any work when the extra is missing
    cfg = sim_config(args)
    seeds = tuple(args.seeds)
    gif = None if args.no_gif else args.gif
    check_outputs({"--gif": gif, "--png": args.png, "--json": args.json}, args.force)
    record = bool(gif or args.png)
    rules = ruleset(args.rules, args.n_agents)
    if record:
        check_trajectory_memory(SimConfig.from_kwargs(**rules.fields(**cfg)), args.n_agents, 1)
    ev = transfer(rules, scenario=args.scenario, n_agents=args.n_agents, seeds=seeds, params=params,
                  record_trajectory=record, **cfg)
    label = rules.name or "custom"
    per_seed = {k: v[0] for k, v in ev.per_seed.items()}
    print(f"## {label} in {args.engine}: {args.n_agents} robots, scenario {args.scenario!r}, seeds {list(seeds)}"
          + (f", platform {cfg['platform']}" if "platform" in cfg else "") + "\n")
    print(metrics_table(per_seed, seeds))
    ours_seed = None
    if args.compare:
        ours = evaluate(rules, scenario=args.scenario, n_agents=args.n_agents, seeds=seeds, **cfg)
        ours_seed = {k: v[0] for k, v in ours.per_seed.items()}
        print(f"\n## ours against {args.engine} (mean and sd over {len(seeds)} seed(s))\n")
        print(comparison_table(ours_seed, per_seed, args.engine))
    if gif:
        print(f"\nwrote {gif} ({_write_gif(ev, gif, args)}; seed {seeds[0]})")
    if args.png:
        _write_png(ev, args.png, f"{label} in {args.engine}", seeds[0])
        print(f"wrote {args.png}")
    if args.json:
        doc = {"label": label, "engine": args.engine, "engine_params": params.to_dict(), "scenario": args.scenario,
               "n_agents": args.n_agents, "seeds": list(seeds), "platform": cfg.get("platform"),
               "config": ev.config.to_dict(), "model": rules.model.name,
               "weights": weights_to_dict(rules.weights), "metrics": ev.row(0), "per_seed": per_seed}
        if ours_seed is not None:
            doc["ours"] = {"metrics": {k: float(np.mean(v)) for k, v in ours_seed.items()}, "per_seed": ours_seed}
        atomic_write_text(args.json, json.dumps(to_jsonable(doc), indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
