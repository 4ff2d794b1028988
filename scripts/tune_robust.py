"""Tune rules that carry over: CMA-ES on a rule model over mixed maps, sizes and platforms.

Usage::

    python scripts/tune_robust.py --out runs/robust_seeds --generations 30 --seeds 1 2 3 --late-own-velocity 1   # brian-robust's recipe
    python scripts/tune_robust.py --out runs/robust                  # one run (one CMA-ES seed)
    python scripts/tune_robust.py --out runs/robust --resume         # after a kill: replays history.jsonl
    python scripts/tune_robust.py --preset tiny --generations 2 --population 4 --out /tmp/r   # a tiny try
    python scripts/tune_robust.py --out runs/g --model gflock-guard --preset robust100 \\
        --start flock_envs/rules/brian_guard.json --route-lookahead 4 --route-margin 5 \\
        --death-target 0.01 --excess-weight 200   # each cell's deaths above 1 % cost 200 more per unit
    python scripts/tune_robust.py ... --seeds 1 2 --select targets     # the seed meeting the most targets ships

Every generation flies each candidate, and BREAM beside it, in every cell of the preset's
:class:`~flock_envs.conditions.Conditions` (scenario family x swarm size x platform, some with
realism options drawn per layout) on the training layouts, and minimises
:func:`~flock_envs.conditions.carry_over_score` (deaths and arrivals first, then the swarm's
quality against BREAM under the same conditions). CMA-ES searches the model's box scaled to
``[0, 1]^dim``, from BRIAN(20)'s weights (``--base``: or the generalist's, or BREAM's) with the
model's own parameters mid-range.

Seed sets (disjoint): training layouts ``--train-seeds`` (default 0..3, fixed for the run),
validation 2000..2009 (``--validation-seeds K``: 2000..2000+K-1; the final choice among the best candidates),
and the sealed test set 3000..3029 that no choice here looks at (``scripts/robustness.py``
and ``scripts/generalization.py`` report on it).

Outputs in ``--out``: ``run.json`` (every setting), ``history.jsonl`` (one line per generation:
candidates and scores; the checkpoint: resume replays it and checks every line bit for bit),
``best_rules.json`` (model, parameters, controller settings, and in ``meta`` the command,
versions and conditions) and ``report.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform as _platform
import sys
import time
from pathlib import Path

import numpy as np

import flock_envs
from flock_envs.conditions import (TARGET_CELLS, TEST_SEEDS, VALIDATION_FIRST, VALIDATION_SEEDS, Condition,
                                   Conditions, carry_over_score, conditions_from_dicts, evaluate_conditions,
                                   target_rates, validation_seeds)
from flock_envs.fileio import atomic_write_text
from flock_envs.models import BrakeModel, get_rule_model
from flock_envs.params import N_WEIGHTS, field_bounds
from flock_envs.rulesets import RuleSet, controller_settings, save_rules, settings_differ

#: The most training layouts (0..K-1): below the held-out layouts 1000.. and every evidence set.
MAX_TRAIN = 1000
#: Controller settings every candidate flies with (recorded in the rules file).
CONTROLLER = {"delay_compensation": 1.0}

_OUTDOOR_RANGES = {"comm_delay": (0.0, 0.4), "relaxation_time": (0.0, 0.3), "position_noise": (0.0, 0.1)}

#: What brian-robust is tuned on: both families the targets name, both sizes, every platform.
_ROBUST = Conditions((
    Condition("tunnel", 20), Condition("random", 20),
    Condition("tunnel", 20, "indoor_quadrotor"), Condition("random", 20, "indoor_quadrotor"),
    Condition("tunnel", 20, "ground_robot"), Condition("random", 20, "ground_robot"),
    Condition("tunnel", 20, "outdoor_drone"), Condition("random", 20, "outdoor_drone", ranges=_OUTDOOR_RANGES),
    Condition("tunnel", 20, "robotsim_like"),
    Condition("tunnel", 100, "outdoor_drone"), Condition("random", 100),
))

PRESETS: dict[str, Conditions] = {
    "robust": _ROBUST,
    # the same, and 100 robots on random maps on each of the three realistic platforms (the cells
    # the sealed test found deadliest; tried in the tenth session, not shipped: docs/rule-models.md)
    "robust100": Conditions(_ROBUST.cells + tuple(Condition("random", 100, p)
                                                  for p in ("indoor_quadrotor", "ground_robot", "outdoor_drone"))),
    # the test suite's: 2 families x 2 sizes x 2 platforms, small and short
    "tiny": Conditions.grid(("tunnel", "random"), (4, 6), (None, "outdoor_drone")),
}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out (replays its history)")
    p.add_argument("--preset", default="robust", choices=sorted(PRESETS), help="conditions (default: robust)")
    p.add_argument("--model", default="gflock-brake", help="rule model (default: gflock-brake)")
    p.add_argument("--generations", type=int, default=40, help="CMA-ES generations (default: 40)")
    p.add_argument("--population", type=int, default=16, help="candidates per generation (default: 16)")
    p.add_argument("--sigma", type=float, default=0.15, help="initial step size in the unit box (default: 0.15)")
    p.add_argument("--warm-start", type=int, default=48,
                   help="random candidates (the --base weights, the model's own parameters drawn in their box) "
                        "flown first; CMA-ES starts at the best (default: 48; 0 = start mid-box)")
    p.add_argument("--base", default="brian20", choices=sorted(BASES),
                   help="the 20 rule weights of the warm start and of CMA-ES's mean (default: brian20)")
    p.add_argument("--start", default=None, metavar="RULES",
                   help="a rules file of the same model to start CMA-ES at (a second stage; no warm start); "
                        "its vector is recorded in run.json")
    p.add_argument("--train-seeds", type=int, default=4,
                   help=f"training layouts 0..K-1, K <= {MAX_TRAIN} (below every evidence set; default: 4)")
    p.add_argument("--validation-seeds", type=int, default=len(VALIDATION_SEEDS),
                   help=f"validation layouts {VALIDATION_FIRST}..{VALIDATION_FIRST}+K-1 (at most 1000, so never the "
                        f"sealed test's; default: {len(VALIDATION_SEEDS)})")
    p.add_argument("--finalists", type=int, default=5, help="best candidates re-flown on validation (default: 5)")
    p.add_argument("--time-limit", type=float, default=None, help="episode time limit (default: SimConfig's)")
    p.add_argument("--route-lookahead", type=float, default=0.0,
                   help="route_lookahead of every candidate (m): f5 along the way around the obstacles; recorded "
                        "in the rules file's controller settings (default 0: straight at the target, the paper)")
    p.add_argument("--route-margin", type=float, default=0.0,
                   help="route_margin of every candidate (m, with --route-lookahead): the way keeps to the middle "
                        "of passages; recorded in the rules file (default 0: the shortest way)")
    p.add_argument("--route-margin-cost", type=float, default=None,
                   help="route_margin_cost with --route-margin (default: SimConfig's)")
    p.add_argument("--crowd-brake", type=float, default=0.0, metavar="S_PER_M",
                   help="crowd_brake of every candidate (gflock-guard's speed cap where its neighbour cuts "
                        "cancel; recorded in the rules file's settings; default 0: off)")
    p.add_argument("--guard-delay-margin", type=float, default=0.0, metavar="K",
                   help="guard_delay_margin of every candidate (gflock-guard's neighbour guard counts a neighbour "
                        "heard late as K * a_max * its message's age faster; recorded in the rules file's settings; "
                        "default 0: off)")
    p.add_argument("--late-own-velocity", type=int, default=None, choices=(0, 1),
                   help="late_own_velocity of every candidate (gflock-brake and gflock-guard, with comm_delay): 1 = "
                        "the robot reads its own velocity from its own late broadcast, as flock_envs 0.1 did (how "
                        "brian-robust and brian-guard2 were tuned); 0 = from its own fix (default: 0; recorded in "
                        "the run's settings when given; every rules file records it)")
    p.add_argument("--death-target", type=float, default=None, metavar="RATE",
                   help="with --excess-weight: each cell's death rate above RATE (e.g. 0.01) costs EXCESS_WEIGHT "
                        "more per unit (carry_over_score's hinge; default: none)")
    p.add_argument("--excess-weight", type=float, default=None, metavar="EXCESS_WEIGHT",
                   help="the hinge's weight per unit of death rate above --death-target, finite and >= 0 "
                        "(default: none)")
    p.add_argument("--seed", type=int, default=1, help="CMA-ES seed (>= 1; default: 1)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="one run per CMA-ES seed (into OUT/seed<SEED>, each resumable); the run chosen on "
                        "validation (--select) is OUT/best_rules.json (the seed is a design choice)")
    p.add_argument("--select", default="score", choices=("score", "targets"),
                   help="with --seeds, how the run is chosen: 'score', the lowest validation score; 'targets', "
                        "the most of issue 16's 16 target cells met on the validation layouts, then the lowest "
                        "mean death rate there, then the score (default: score)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    for name, low in (("generations", 1), ("population", 2), ("train_seeds", 1), ("validation_seeds", 1),
                      ("finalists", 1), ("seed", 1)):
        if getattr(args, name) < low:
            p.error(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    if args.train_seeds > MAX_TRAIN:
        p.error(f"--train-seeds must be <= {MAX_TRAIN} (the held-out layouts start at 1000), got {args.train_seeds}")
    if args.select != "score" and args.seeds is None:
        p.error("--select chooses among --seeds runs; give --seeds")
    if not 0 <= args.route_lookahead <= 100:
        p.error(f"--route-lookahead must be in [0, 100] m, got {args.route_lookahead}")
    if (args.death_target is None) != (args.excess_weight is None):
        p.error("--death-target and --excess-weight go together")
    if args.excess_weight is not None and not (0 <= args.death_target <= 1 and 0 <= args.excess_weight < math.inf):
        p.error(f"--death-target must be in [0, 1] and --excess-weight finite and >= 0, got {args.death_target} and "
                f"{args.excess_weight}")
    try:
        validation_seeds(args.validation_seeds)
    except ValueError as e:
        p.error(f"--validation-seeds {e}")
    if args.route_margin and not args.route_lookahead:
        p.error("--route-margin needs --route-lookahead (the margin is a property of the way)")
    if args.route_margin_cost is not None and not args.route_margin:
        p.error("--route-margin-cost needs --route-margin")
    if not 0 <= args.route_margin <= 50:
        p.error(f"--route-margin must be in [0, 50] m, got {args.route_margin}")
    for name, unit in (("crowd_brake", " s/m"), ("guard_delay_margin", "")):  # gflock-guard's settings
        flag, value = "--" + name.replace("_", "-"), getattr(args, name)
        low, high = field_bounds(name)
        if not low <= value <= high:
            p.error(f"{flag} must be in [{low:g}, {high:g}]{unit}, got {value}")
        if value and args.model != "gflock-guard":
            p.error(f"{flag} acts on gflock-guard's neighbour guard only, not on --model {args.model}")
    try:
        model = get_rule_model(args.model)
    except (KeyError, ValueError) as e:
        p.error(f"--model: {e}")
    if args.late_own_velocity is not None and not isinstance(model, BrakeModel):  # (gflock-guard is one)
        p.error(f"--late-own-velocity acts on the braking models' own velocity only, not on --model {args.model}")
    if args.route_margin_cost is not None and not 0 <= args.route_margin_cost <= 1000:
        p.error(f"--route-margin-cost must be in [0, 1000], got {args.route_margin_cost}")
    if not 0 < args.sigma <= 1:
        p.error(f"--sigma must be in (0, 1], got {args.sigma}")
    if args.seeds is not None and (min(args.seeds) < 1 or len(set(args.seeds)) != len(args.seeds)):
        p.error(f"--seeds must be distinct seeds >= 1, got {args.seeds}")
    return args


def run_seeds(args: argparse.Namespace, argv: list[str]) -> int:
    """``--seeds``: the recipe once per seed, then the run chosen on validation ships (``--select``:
    the lowest validation score, or the most targets met, then the lowest mean death rate).

    Each run is this script with ``--seed S --out OUT/seedS`` (resumed if its folder holds an
    unfinished run, reused if finished: runs are deterministic); ``OUT/best_rules.json`` is the
    chosen run's file with this command and every run's validation score in ``meta``.
    """
    out = Path(args.out)
    rest, k = [], 0
    while k < len(argv):  # the shared settings: everything but --seeds, --seed, --out, --select and --resume
        a = argv[k]
        k += 1
        if a == "--seeds":
            while k < len(argv) and argv[k].lstrip("-").isdigit():
                k += 1
        elif a in ("--seed", "--out", "--select"):
            k += 1
        elif not (a == "--resume" or a.startswith(("--seeds=", "--seed=", "--out=", "--select="))):
            rest.append(a)
    scores, targets = {}, {}
    for seed in args.seeds:
        run = out / f"seed{seed}"
        if not (run / "best_rules.json").is_file():
            code = main([*rest, "--seed", str(seed), "--out", str(run),
                         *(["--resume"] if (run / "run.json").is_file() else [])])
            if code:
                return code
        scores[seed] = float(json.loads((run / "best_rules.json").read_text())["meta"]["validation_score"])
        if args.select == "targets":
            targets[seed] = seed_targets(run / "best_rules.json", validation_seeds(args.validation_seeds),
                                         {} if args.time_limit is None else {"time_limit": args.time_limit})
    if args.select == "targets":
        chosen = min(scores, key=lambda k: (-targets[k]["met"], targets[k]["mean_death_rate"], scores[k],
                                            args.seeds.index(k)))
    else:
        chosen = min(scores, key=lambda k: (scores[k], args.seeds.index(k)))
    doc = json.loads((out / f"seed{chosen}" / "best_rules.json").read_text())
    doc["meta"]["seed_run"] = doc["meta"]["command"]
    doc["meta"]["command"] = "python scripts/tune_robust.py " + " ".join(a for a in argv if a != "--resume")
    doc["meta"]["seed_scores"] = {str(k): v for k, v in scores.items()}
    if targets:  # (runs chosen by the score record none)
        doc["meta"]["select"] = args.select
        doc["meta"]["seed_targets"] = {str(k): v for k, v in targets.items()}
    doc["meta"]["chosen_seed"] = chosen
    atomic_write_text(out / "best_rules.json", json.dumps(doc, indent=2) + "\n")
    n_cells = len(TARGET_CELLS.cells)
    head = "| seed | validation score |" + (f" targets met (of {n_cells}) | mean death rate |" if targets else "")
    lines = [f"# tune_robust: {len(scores)} seeds, chosen by {args.select}", "", head,
             "|---|---|" + ("---|---|" if targets else "")]
    for k, v in scores.items():
        extra = f" {targets[k]['met']} | {100 * targets[k]['mean_death_rate']:.2f} % |" if targets else ""
        lines.append(f"| {k}{' (chosen)' if k == chosen else ''} | {v:.4f} |{extra}")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    print(f"best_rules.json: seed {chosen}, validation score {scores[chosen]:.4f} "
          f"(seeds: {', '.join(f'{k} {v:.4f}' for k, v in scores.items())})", file=sys.stderr)
    return 0


def seed_targets(rules: Path, seeds: tuple[int, ...], extra: dict) -> dict:
    """A run's rules on issue 16's target cells (:data:`~flock_envs.conditions.TARGET_CELLS`) and
    the validation layouts ``seeds`` (``extra``: the run's ``--time-limit``): targets met, the mean
    death rate and each cell's rates."""
    rs = flock_envs.load_ruleset(rules)
    return target_rates(rs.vector, seeds, model=rs.model, **{**rs.config, **extra})


SETTINGS = ("preset", "model", "generations", "population", "sigma", "warm_start", "train_seeds", "validation_seeds",
            "finalists", "time_limit", "seed")
#: Where the warm start's rule weights come from (``--base``): a shipped rule set.
BASES = {"brian20": lambda: flock_envs.brian(20), "brian-generalist": lambda: flock_envs.brian(),
         "bream": lambda: flock_envs.BREAM}


def controller(args: argparse.Namespace) -> dict[str, float]:
    """The controller settings every candidate flies with: :data:`CONTROLLER`, and ``--route-lookahead``,
    ``--route-margin``, ``--route-margin-cost``, ``--crowd-brake`` and ``--guard-delay-margin`` when given
    (runs without them record none), and ``--late-own-velocity`` when given."""
    out = dict(CONTROLLER)
    for name in ("route_lookahead", "route_margin", "crowd_brake", "guard_delay_margin"):  # (0: off, recorded as absent)
        if getattr(args, name):
            out[name] = getattr(args, name)
    if args.route_margin_cost is not None:  # (0 is a cost: recorded)
        out["route_margin_cost"] = args.route_margin_cost
    if args.late_own_velocity is not None:  # (runs before it record none: 0, or flock_envs 0.1's 1 in its files)
        out["late_own_velocity"] = float(args.late_own_velocity)
    return out


def start_settings_warning(args: argparse.Namespace, rules: RuleSet) -> str | None:
    """A warning naming the controller settings in which the ``--start`` rule set differs from what this
    run flies (e.g. brian-guard4 started without ``--crowd-brake`` and ``--guard-delay-margin``), or None."""
    differ = settings_differ(rules.config, controller(args))
    if not differ:
        return None
    return (f"warning: --start {args.start} was made with other controller settings than this run flies: "
            + ", ".join(f"{k} {theirs:g} (here {mine:g})" for k, (theirs, mine) in sorted(differ.items())))


def hinge_of(args: argparse.Namespace) -> dict[str, float]:
    """carry_over_score's death hinge of ``--death-target`` / ``--excess-weight`` (none when not given)."""
    if args.excess_weight is None:
        return {}
    return {"death_target": args.death_target, "excess_weight": args.excess_weight}


def run_record(args: argparse.Namespace, conditions: Conditions, start: np.ndarray | None) -> dict:
    base = {} if args.base == "brian20" else {"base": args.base}  # runs before --base record none
    hinge = hinge_of(args)  # (runs before it record none)
    return {"script": "scripts/tune_robust.py", **{k: getattr(args, k) for k in SETTINGS}, **base, **hinge,
            "start": None if start is None else start.tolist(), "controller": controller(args),
            "conditions": conditions.to_dict()}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.seeds is not None:
        return run_seeds(args, argv)
    try:
        import cma
    except ImportError:
        print('tune_robust.py needs the cma package: pip install "flock-envs[cma]"', file=sys.stderr)
        return 2
    out = Path(args.out)
    model = get_rule_model(args.model)
    conditions = PRESETS[args.preset]
    start = None
    if args.start is not None:
        rs = flock_envs.load_ruleset(args.start)
        if rs.model is not model:
            print(f"--start {args.start}: its model is {rs.model.name!r}, not {model.name!r}", file=sys.stderr)
            return 2
        start = rs.vector
        args.warm_start = 0
        warning = start_settings_warning(args, rs)
        if warning:
            print(warning, file=sys.stderr)
    record = run_record(args, conditions, start)
    run_file, hist_file = out / "run.json", out / "history.jsonl"
    if args.resume:
        if not run_file.is_file():
            print(f"--resume: {run_file} does not exist", file=sys.stderr)
            return 2
        recorded = json.loads(run_file.read_text())
        if recorded != json.loads(json.dumps(record)):
            now = json.loads(json.dumps(record))
            diff = sorted(k for k in set(now) | set(recorded) if recorded.get(k) != now.get(k))
            print(f"--resume: the settings differ from {run_file}: {diff}", file=sys.stderr)
            return 2
        conditions = conditions_from_dicts(recorded["conditions"])
    else:
        if out.exists() and any(out.iterdir()):
            print(f"--out {out} is not empty; pass --resume to continue that run", file=sys.stderr)
            return 2
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_file, json.dumps(record, indent=2) + "\n")
    extra_cfg = {} if args.time_limit is None else {"time_limit": args.time_limit}
    low, high = model.low, model.high
    u0 = np.full(model.dim, 0.5)
    u0[:N_WEIGHTS] = (BASES[args.base]() - low[:N_WEIGHTS]) / (high[:N_WEIGHTS] - low[:N_WEIGHTS])
    caps = [k for k, n in enumerate(model.names) if n.startswith("speed_cap.")]
    u0[caps] = 0.8
    if start is not None:
        u0 = np.clip((start - low) / (high - low), 0.0, 1.0)
    train = tuple(range(args.train_seeds))

    def score(vectors: np.ndarray, seeds) -> np.ndarray:
        res = evaluate_conditions(vectors, conditions, seeds=seeds, model=model, **controller(args), **extra_cfg)
        return carry_over_score(res, **hinge_of(args))

    lines = hist_file.read_text().splitlines() if hist_file.exists() else []
    history: list[dict] = []
    if args.warm_start:  # line 0 of the history: the warm start, drawn from the run's seed
        rng = np.random.default_rng(args.seed)
        warm = np.tile(u0, (args.warm_start, 1))
        warm[:, N_WEIGHTS:] = rng.random((args.warm_start, model.dim - N_WEIGHTS))
        warm[:, caps] = 0.4 + 0.6 * warm[:, caps]  # no cap below 40 % of v_max: the swarm must arrive in time
        rec = json.loads(lines[0]) if lines else None
        if rec is not None and (rec.get("generation") != "warm" or not np.array_equal(rec["unit"], warm)):
            print(f"{hist_file}: line 1 is not this run's warm start; start a new --out", file=sys.stderr)
            return 2
        if rec is None:
            rec = {"generation": "warm", "unit": warm.tolist(), "scores": score(low + warm * (high - low), train).tolist()}
            with open(hist_file, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        history.append(rec)
        lines = lines[1:]
        u0 = warm[int(np.argmin(rec["scores"]))]
    es = cma.CMAEvolutionStrategy(u0.tolist(), args.sigma, {"bounds": [0.0, 1.0], "popsize": args.population,
                                                             "seed": args.seed, "verbose": -9})
    first = len(history)
    for k, line in enumerate(lines):  # replay: every recorded generation must come out bit for bit
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if k == len(lines) - 1:  # a line cut by a kill: dropped, the generation is flown again
                break
            print(f"{hist_file}: line {first + k + 1} is not JSON", file=sys.stderr)
            return 2
        u = np.array(es.ask())
        if rec.get("generation") != k or np.array(rec["unit"]).shape != u.shape or not np.array_equal(rec["unit"], u):
            print(f"{hist_file}: line {first + k + 1} is not what this run asks at generation {k} (another run's "
                  "history, or a changed code); start a new --out", file=sys.stderr)
            return 2
        f = np.array(rec["scores"], dtype=float)
        if f.shape != (len(u),) or not np.isfinite(f).all():
            print(f"{hist_file}: line {first + k + 1} has bad scores {rec['scores']!r}", file=sys.stderr)
            return 2
        es.tell(list(u), f.tolist())
        history.append(rec)
    if len(history) < first + len(lines):  # rewrite without the cut line
        atomic_write_text(hist_file, "".join(json.dumps(r) + "\n" for r in history))
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=args.generations, initial=len(history) - first, desc=f"tune_robust {args.preset}",
                   unit="gen")
    t0 = time.time()
    with open(hist_file, "a") as fh:
        for g in range(len(history) - first, args.generations):
            u = np.array(es.ask())
            x = low + u * (high - low)
            f = score(x, train)
            es.tell(list(u), f.tolist())
            rec = {"generation": g, "unit": u.tolist(), "scores": f.tolist()}
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            history.append(rec)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=f"{min(min(r['scores']) for r in history):.4f}")
    if bar is not None:
        bar.close()
    # final choice on the validation layouts among the best training candidates
    flat = [(s, g, i) for g, r in enumerate(history) for i, s in enumerate(r["scores"])]
    flat.sort()
    finalists = [low + np.array(history[g]["unit"][i]) * (high - low) for _, g, i in flat[:args.finalists]]
    val_seeds = validation_seeds(args.validation_seeds)
    print(f"validating {len(finalists)} finalists on {len(val_seeds)} layouts ...", file=sys.stderr)
    val = score(np.array(finalists), val_seeds)
    best = int(np.argmin(val))
    vector = finalists[best]
    given = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--resume"]
    meta = {"command": "python scripts/tune_robust.py " + " ".join(given),
            "run": record, "training_score": flat[best][0], "validation_score": float(val[best]),
            "validation_seeds": list(val_seeds), "train_seeds": list(train), "sealed_test_seeds": list(TEST_SEEDS),
            "flock_envs_version": flock_envs.__version__, "numpy": np.__version__, "cma": cma.__version__,
            "python": _platform.python_version()}
    cfg = flock_envs.SimConfig.from_kwargs(**controller(args), **extra_cfg)
    save_rules(out / "best_rules.json", vector, name=f"robust_{args.preset}_{model.name}", meta=meta,
               model=model, config=cfg)
    lines = [f"# tune_robust {args.preset}", "", f"- model: `{model.name}`, {model.dim} parameters",
             f"- {len(history)} generations x {args.population}; training layouts {list(train)}",
             f"- validation layouts {list(val_seeds)}: finalists' scores {np.round(val, 4).tolist()}, chose {best}",
             f"- controller settings: {controller_settings(cfg)}", "", "| cell |", "|---|"]
    lines += [f"| {label} |" for label in conditions.labels]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    print(f"best_rules.json: validation score {val[best]:.4f} (training {flat[best][0]:.4f}); "
          f"{time.time() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
