"""The sim-to-sim gap: the same rules in our simulator and in MuJoCo, on the held-out layouts.

Flies BREAM and BRIAN (and ``brian-robust`` where it ships) with 20 robots on the 30 held-out
layouts 1000..1029 (``optimizers.reproduce.held_out_seeds``) in our simulator
(``flock_envs.evaluate``) and in MuJoCo (``flock_envs.engines.mujoco``: every robot's
``RobotController`` on MuJoCo's state), under each condition (``--conditions``: ``ideal``, or a
platform name of ``flock_envs.platforms.PLATFORMS``) and each MuJoCo physics (``--physics``:
``default`` = mass 1 kg, drag 0.5 /s, force limit mass * a_max; ``thrust2`` = the same with
twice that force limit; ``stiff`` = no drag, five times the force limit, a 0.01 s velocity loop,
close to an instant actuator; ``kinematic`` = MuJoCo integrating our kinematic model, with our
sampled inertia and velocity kicks, a check of the bookkeeping (no wind); ``first_order`` = the
continuous first-order response of ``relaxation_time`` with no drag and no force limit;
``control_contact`` = the default robots with robot-robot contacts checked only at control steps,
as ours; ``first_order_control_contact`` = both). Writes a Markdown table (arrival, deaths, average time, ours against MuJoCo, and
MuJoCo's deaths by cause) and a CSV of every episode.

Usage::

    python scripts/transfer_gap.py                                   # ideal, default physics (~6 min)
    python scripts/transfer_gap.py --conditions ideal ground_robot --physics default thrust2
    python scripts/transfer_gap.py --rules brian --conditions relaxation_time=0.15 ground_robot,relaxation_time=0 \
        --physics default stiff --out scripts/results/transfer_gap_isolate   # which option makes the gap
    python scripts/transfer_gap.py --seeds 3 --out /tmp/gap          # a quick try
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from pathlib import Path

import numpy as np

from flock_envs import SimConfig, evaluate
from flock_envs.engines.mujoco import MujocoParams, fly_episode
from flock_envs.metrics import episode_metrics
from flock_envs.platforms import PLATFORMS
from flock_envs.rulesets import ruleset
from flock_envs.scenarios import resolve_layouts
from optimizers.reproduce import held_out_seeds

PHYSICS = {"default": MujocoParams(), "thrust2": MujocoParams(thrust=2.0),
           "stiff": MujocoParams(thrust=5.0, drag=0.0, track_time=0.01),
           "kinematic": MujocoParams(kinematic=True, integrator="Euler"),
           # the continuous first-order response of relaxation_time (no drag, no force limit)
           "first_order": MujocoParams(thrust=100.0, drag=0.0),
           # the default robots, robot-robot contacts checked only at control steps (as ours)
           "control_contact": MujocoParams(robot_contact="control"),
           "first_order_control_contact": MujocoParams(thrust=100.0, drag=0.0, robot_contact="control")}
COLUMNS = ("arrival_rate", "death_rate", "average_time")


def condition_fields(cond: str) -> dict:
    """``"ideal"``, a platform name, ``field=value`` or a comma-separated mix -> SimConfig keywords."""
    fields: dict = {}
    for part in cond.split(","):
        if part == "ideal":
            continue
        if "=" in part:
            key, _, value = part.partition("=")
            fields[key] = float(value)
        elif part in PLATFORMS:
            fields["platform"] = part
        else:
            raise ValueError(f"unknown condition {part!r}: 'ideal', a platform ({sorted(PLATFORMS)}) or field=value")
    SimConfig.from_kwargs(**fields)  # an unknown field or a bad value is named
    return fields


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rules", nargs="+", default=["bream", "brian", "brian-robust"],
                   help="rule sets (a missing shipped one is skipped with a note)")
    p.add_argument("--conditions", nargs="+", default=["ideal"],
                   help="'ideal', platform names, field=value, or comma-separated mixes "
                        "('ground_robot,relaxation_time=0')")
    p.add_argument("--physics", nargs="+", default=["default"], choices=sorted(PHYSICS))
    p.add_argument("--n-agents", type=int, default=20)
    p.add_argument("--seeds", type=int, default=30, help="held-out layouts from 1000 (default 30)")
    p.add_argument("--first-seed", type=int, default=None,
                   help="fly layouts first-seed.. instead of the held-out ones (diagnostics off the held-out set)")
    p.add_argument("--scenario", default="tunnel")
    p.add_argument("--out", default="scripts/results", help="folder of transfer_gap.md / .csv")
    args = p.parse_args(argv)
    for cond in args.conditions:
        try:
            condition_fields(cond)
        except ValueError as exc:
            p.error(str(exc))
    seeds = held_out_seeds(args.seeds) if args.first_seed is None else list(range(args.first_seed,
                                                                                   args.first_seed + args.seeds))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start, cpu_start = time.time(), time.process_time()
    rows, table, notes = [], [], []
    for rules_name in args.rules:
        try:
            rules = ruleset(rules_name, args.n_agents)
        except (ValueError, OSError):
            notes.append(f"{rules_name}: skipped (not available in this version of flock_envs)")
            continue
        label = rules.name or rules_name
        for cond in args.conditions:
            fields = condition_fields(cond)
            cfg = SimConfig.from_kwargs(**rules.fields(**fields))
            ours = evaluate(rules, scenario=args.scenario, n_agents=args.n_agents, seeds=seeds, **fields)
            for s_i, seed in enumerate(seeds):
                rows.append({"rules": label, "condition": cond, "engine": "ours", "physics": "", "seed": seed,
                             **{k: float(ours.per_seed[k][0, s_i]) for k in COLUMNS},
                             "deaths_obstacle": "", "deaths_robot": "", "deaths_failure": "", "deaths_wreck": ""})
            layouts = resolve_layouts(args.scenario, args.n_agents, cfg, seeds)
            for phys in args.physics:
                t0 = time.time()
                mj = {k: [] for k in COLUMNS}
                causes = {"obstacle": 0, "robot": 0, "failure": 0, "wreck": 0}
                for seed, layout in zip(seeds, layouts):
                    ep = fly_episode(rules, layout, args.n_agents, seed, cfg, PHYSICS[phys])
                    m = episode_metrics(ep.series, ep.state, cfg)
                    by = ep.deaths_by_cause()
                    for k in COLUMNS:
                        mj[k].append(float(m[k][0]))
                    for k in causes:
                        causes[k] += by[k]
                    rows.append({"rules": label, "condition": cond, "engine": "mujoco", "physics": phys, "seed": seed,
                                 **{k: float(m[k][0]) for k in COLUMNS},
                                 **{f"deaths_{k}": by[k] for k in causes}})
                a = {k: float(np.mean(ours.per_seed[k][0])) for k in COLUMNS}
                b = {k: float(np.mean(v)) for k, v in mj.items()}
                total = args.n_agents * len(seeds)
                table.append(f"| {label} | {cond} | {phys} | {100 * a['arrival_rate']:.1f} | "
                             f"{100 * b['arrival_rate']:.1f} | {100 * (b['arrival_rate'] - a['arrival_rate']):+.1f} | "
                             f"{100 * a['death_rate']:.2f} | {100 * b['death_rate']:.2f} | "
                             f"{causes['obstacle']} / {causes['robot']} / {causes['failure']} / {causes['wreck']} | "
                             f"{a['average_time']:.1f} | "
                             f"{b['average_time']:.1f} |")
                print(table[-1], f"({time.time() - t0:.0f} s, {total} robots)", flush=True)
    command = "python scripts/transfer_gap.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = io.StringIO()
    md.write(f"# Sim-to-sim gap: our simulator against MuJoCo\n\n"
             f"{args.n_agents} robots, scenario `{args.scenario}`, held-out layouts {seeds[0]}..{seeds[-1]} "
             f"({len(seeds)}); the same start layouts in both engines. Arrival and deaths in % of all robots, "
             f"average time in s (a robot that never arrives counts the time limit). MuJoCo deaths by cause: "
             f"obstacle / robot-robot / hardware failure / ran into a failed robot, summed over the layouts.\n\n"
             "| rules | condition | MuJoCo physics | arrival ours | arrival MuJoCo | difference (points) | "
             "deaths ours | deaths MuJoCo | MuJoCo deaths obstacle / robot / failure / wreck | avg time ours | "
             "avg time MuJoCo |\n"
             "|---|---|---|---|---|---|---|---|---|---|---|\n")
    md.write("\n".join(table) + "\n\n")
    for n in notes:
        md.write(f"- {n}\n")
    try:
        load = open("/proc/loadavg").read().split()[0]
    except OSError:
        load = "?"
    md.write(f"\nCommand: `{command.strip()}`: {time.time() - t_start:.0f} s wall, "
             f"{time.process_time() - cpu_start:.0f} s CPU, one process (load average at the end: {load}).\n")
    (out / "transfer_gap.md").write_text(md.getvalue())
    with open(out / "transfer_gap.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out / 'transfer_gap.md'} and {out / 'transfer_gap.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
