"""How do the models cope with imperfect robots? Each realism option alone, from off to beyond robotsim.

Every realism option of :class:`flock_envs.SimConfig` (``flock_envs.params.ROBOTSIM_LIKE`` holds
its robotsim-like level) is swept on its own from off (0) through the robotsim-like level to
twice it (``--multipliers``, default 0 0.5 1 2); ``comm_range``, off (0 = unlimited) in the
preset, is swept over a shrinking range instead (``--comm-ranges``, default off 16 8 4 m);
``wind_angle`` and ``wind_gust_time`` are never swept (they shape ``wind_speed`` and
``wind_gust``: the wind blows at the preset's angle). A last panel, ``all``, scales every option
of the preset together. The models:

* BREAM (``flock_envs.BREAM``), the expert rules;
* BRIAN, the shipped rules tuned under ideal conditions (``flock_envs.brian(n)``; the generalist
  for sizes without their own rules);
* robust BRIAN (``--robust FILE ...``; default, at 20 robots, our runs' rules in ``scripts/results/``):
  ``robust_brian_n20.json``, BRIAN's recipe (``gflock optimize --method cma``, as ``gflock reproduce
  --optimize``) under ``ROBOTSIM_LIKE``; ``robust_brian_n20_nolag.json``, the same under it without
  its delays and inertia (``latency``, ``comm_delay``, ``relaxation_time``: "no lag"); ``robust_brian_n20_nolag_vsbrian.json``, started at
  BRIAN and tuned to beat BRIAN itself on every metric, no lag (each file's ``meta`` has its command);
* PPO: a shared per-robot policy (``--policy PATH``, a zip of ``gflock train-rl``; without it one
  is trained here with ``optimizers.rl.train_ppo``, ``--ppo-timesteps``; skipped, with a message,
  when Stable-Baselines3 is not installed).

All models fly the held-out layouts 1000..1029 (``--seeds``), paired: the same start layouts
and the same noise draws (each episode's noise comes from its own generator keyed by its seed).
With a robust model, the script also compares robust BRIAN with BRIAN (and BREAM, PPO) under
ideal and under robotsim-like conditions: every metric's mean ± sd, and the paired change vs
BRIAN with a bootstrap 95 % interval and a sign-flip test (``optimizers.results.comparison_table``).

Usage::

    # the README section: tune the three robust BRIANs (about 2-7 min), then the sweep (30 s)
    python scripts/robustness.py --tune --policy runs/ppo20.zip --robust-without comm_delay relaxation_time \
        --out runs/robustness
    # the same sweep with our runs' rules (scripts/results/robust_brian_n20*.json, copies of OUT/tune/*/best_rules.json)
    python scripts/robustness.py --policy runs/ppo20.zip --robust-without comm_delay relaxation_time --out runs/rob2
    python scripts/robustness.py --quick --out /tmp/rob                          # a tiny try (< 1 min)
    python scripts/robustness.py --quick --tune --out /tmp/rob-tune              # with tiny robust runs

Outputs in ``--out`` (refused if one of them exists, unless ``--force``; other files are never
touched): ``robustness.png`` (fitness on a log scale, death rate and arrival rate against the level
of each option, mean and bootstrap 95 % interval of the mean over the layouts), ``robustness.csv``
(one row per option, level and model), ``robustness.json`` (every per-layout value and each
condition's config), ``robustness.md`` (the tables printed at the end), ``robust.md`` (robust vs
ideal, with a robust model), ``ppo.zip`` (when a policy is trained here), ``tune/`` (the CMA-ES
runs of ``--tune``, each with ``best_rules.json``, ``history.jsonl``, ``report.md``; a killed one
is resumed by the next ``--tune`` into the same folder).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np

from flock_envs import BREAM, RuleSet, SimConfig, ruleset
from flock_envs.evaluate import evaluate_rule_sets
from flock_envs.fileio import atomic_savefig
from flock_envs.metrics import METRIC_NAMES
from flock_envs.params import ROBOTSIM_LIKE
from flock_envs.rulesets import resolve_rules
from optimizers.commands.common import add_config_arguments, check_output_folder, sim_config
from optimizers.reproduce import held_out_seeds
from optimizers.results import atomic_write_text
from optimizers.stats import Comparison, mean_ci, paired_comparison, sample_sd
from tqdm import tqdm

#: Options that only shape another one and are never swept alone.
NOT_SWEPT = ("wind_angle", "wind_gust_time")
#: Options swept by value rather than by a multiple of the preset (0 in ROBOTSIM_LIKE).
COMM_RANGES = (0.0, 16.0, 8.0, 4.0)
#: ``latency`` (the whole perception late, own fix included): off in the preset, whose delay is
#: robotsim's (``comm_delay``, the messages only); swept by value.
LATENCIES = (0.0, 0.2, 0.5, 1.0)
MULTIPLIERS = (0.0, 0.5, 1.0, 2.0)
QUICK = {"multipliers": (0.0, 1.0), "comm_ranges": (0.0, 8.0), "seeds": 3, "n_agents": 5, "ppo_timesteps": 2560}
#: Metrics plotted (rows of the figure), and the death split that the realism options add.
PLOTTED = ("fitness", "death_rate", "arrival_rate")
DEATH_SPLIT = ("collision_rate", "failure_rate")
#: Metrics kept per layout in the JSON and summarised in the CSV (a missing one is left empty).
KEPT = (*METRIC_NAMES, "arrival_rate", *DEATH_SPLIT)
ALL = "all"
#: Metrics of the "ideal -> robotsim-like" table of each model.
DEGRADATION = ("fitness", "death_rate", "aggregation", "average_time")
OUTPUTS = ("robustness.png", "robustness.csv", "robustness.json", "robustness.md")
ROBUST_OUTPUT = "robust.md"
PPO_FILE = "ppo.zip"
#: Our robust-BRIAN runs' rules (``{n}`` = the swarm size): the README's "Robustness" section.
RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_ROBUST = (("robust BRIAN", str(RESULTS / "robust_brian_n{n}.json")),
                  ("robust BRIAN (no lag)", str(RESULTS / "robust_brian_n{n}_nolag.json")),
                  ("robust BRIAN (no lag, vs BRIAN)", str(RESULTS / "robust_brian_n{n}_nolag_vsbrian.json")))
COLORS = {"BREAM": "tab:red", "BRIAN": "tab:blue", "robust BRIAN": "tab:green", "PPO": "tab:purple"}
EXTRA_COLORS = ("tab:olive", "tab:cyan", "tab:brown", "tab:pink")


def color(name: str, models: list[str]) -> str:
    if name in COLORS:
        return COLORS[name]
    extra = [m for m in models if m not in COLORS]
    return EXTRA_COLORS[extra.index(name) % len(EXTRA_COLORS)]


@dataclasses.dataclass(frozen=True)
class Condition:
    """One point of the sweep: ``option`` at ``level`` (``multiplier`` x the preset, or a value)."""

    option: str  # a SimConfig field, or ALL
    level: float  # the option's value (for ALL: the multiplier)
    multiplier: float | None  # level / preset, None for comm_range
    config: dict[str, float]  # the realism keywords of this point (empty: ideal)

    @property
    def key(self) -> tuple[str, float]:
        return (self.option, self.level)


def swept_options() -> list[str]:
    """Every option of the preset that is swept alone, in the preset's order."""
    return [k for k in ROBOTSIM_LIKE if k not in NOT_SWEPT]


def option_config(option: str, level: float) -> dict[str, float]:
    """The realism keywords that set ``option`` to ``level`` alone (the wind keeps the preset's angle)."""
    if level == 0:
        return {}
    config = {option: float(level)}
    if option == "wind_speed" and "wind_angle" in ROBOTSIM_LIKE:
        config["wind_angle"] = float(ROBOTSIM_LIKE["wind_angle"])
    return config


def all_config(multiplier: float) -> dict[str, float]:
    """Every option of the preset at ``multiplier`` x its level (the angle unscaled)."""
    if multiplier == 0:
        return {}
    return {k: (float(v) if k in NOT_SWEPT else float(v) * multiplier)
            for k, v in ROBOTSIM_LIKE.items() if v != 0 or k in NOT_SWEPT}


def conditions(options: list[str], multipliers: tuple[float, ...], comm_ranges: tuple[float, ...]) -> list[Condition]:
    """The sweep, option by option; the ideal point (level 0) is one shared condition."""
    out: list[Condition] = []
    for option in options:
        if option == ALL:
            out += [Condition(ALL, m, m, all_config(m)) for m in multipliers]
        elif ROBOTSIM_LIKE.get(option, 0) == 0:  # off in the preset (comm_range, latency): swept by value
            levels = comm_ranges if option == "comm_range" else LATENCIES
            out += [Condition(option, r, None, option_config(option, r)) for r in levels]
        else:
            base = float(ROBOTSIM_LIKE[option])
            out += [Condition(option, m * base, m, option_config(option, m * base)) for m in multipliers]
    return out


def unit(option: str) -> str:
    if option == ALL:
        return "x preset"
    return next(f.metadata["unit"] for f in dataclasses.fields(SimConfig) if f.name == option)


def level_label(c: Condition) -> str:
    if c.option == ALL:
        return f"{c.level:g}x"
    if c.level == 0:
        return "off"
    return f"{c.level:g}"


# --------------------------------------------------------------------------- models
def load_ppo(args: argparse.Namespace, out: Path, base: dict[str, Any]):
    """The PPO policy (a loaded model) or None, with a printed reason."""
    if args.no_ppo:
        return None, "PPO left out (--no-ppo)"
    try:
        from optimizers import rl
    except ImportError as exc:
        return None, f"PPO skipped: {exc}"
    if args.policy is not None:
        return rl.load_policy(args.policy), f"PPO policy {args.policy}"
    start = time.perf_counter()
    path = rl.train_ppo(args.n_agents, args.ppo_timesteps, seed=args.ppo_seed, out_path=out / PPO_FILE,
                        progress=not args.no_progress, overwrite=True, **base)
    return rl.load_policy(path), (f"PPO trained here: {args.ppo_timesteps} timesteps, seed {args.ppo_seed}, "
                                  f"{time.perf_counter() - start:.0f} s -> {path}")


def _stem(path: str) -> str:
    p = Path(path)
    return p.parent.name if p.stem == "best_rules" and p.parent.name else p.stem


def robust_rules(args: argparse.Namespace) -> tuple[dict[str, np.ndarray], list[str]]:
    """``{label: 20-vector}`` of the ``--robust`` specs and a note on each.

    A spec is ``none``, a rules file, a shipped name (``brian-robust``) or ``LABEL=SPEC``; the first model is ``robust BRIAN``,
    the others ``robust BRIAN (<file stem>)`` unless labelled. Without ``--robust``: the
    rules of our run in ``scripts/results/`` (:data:`DEFAULT_ROBUST`) that exist for this size.
    """
    models: dict[str, np.ndarray] = {}
    notes = []
    specs = args.robust
    if specs is None:
        specs = [f"{label}={path}".replace("{n}", str(args.n_agents)) for label, path in DEFAULT_ROBUST
                 if Path(path.replace("{n}", str(args.n_agents))).is_file()]
        if not specs:
            notes.append(f"no robust BRIAN: none of our runs' rules in {RESULTS} is for {args.n_agents} robots")
    for spec in specs:
        label, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
        label = label or ("robust BRIAN" if not models else f"robust BRIAN ({_stem(path)})")
        if path == "none":
            notes.append("no robust BRIAN (--robust none)")
            continue
        rs = ruleset(path, args.n_agents)  # a file or a shipped name ("brian-robust"): its model and settings
        vec = rs.vector if rs.model.is_paper and not rs.config else rs
        where = os.path.relpath(path) if os.path.isabs(path) else path
        if label in models or label in ("BREAM", "BRIAN", "PPO"):
            raise ValueError(f"--robust: the label {label!r} is taken; name it with LABEL=FILE")
        models[label] = vec
        notes.append(f"{label}: {where}")
    return models, notes


#: ``--tune``: the robust runs, as (label, run folder, what differs from BRIAN's recipe).
TUNE_RUNS = (("robust BRIAN", "robust_brian", "preset"),
             ("robust BRIAN (no lag)", "robust_brian_nolag", "nolag"),
             ("robust BRIAN (no lag, vs BRIAN)", "robust_brian_nolag_vsbrian", "vsbrian"))
#: Options left out of the "no lag" runs.
NO_LAG = ("latency", "comm_delay", "relaxation_time")
TUNE_DIR = "tune"


def tune_configs(args: argparse.Namespace, base: dict[str, Any], brian_vec: np.ndarray) -> list[tuple[str, str, Any]]:
    """The CMA-ES configs of ``--tune``: BRIAN's recipe (``gflock reproduce --optimize``: CMA-ES from
    BREAM on the dominance objective, 16 x 8, final selection on 30 layouts, seed 0, the shipped
    generations for this size) under ROBOTSIM_LIKE, and under it without its delays and inertia; and,
    without them too, a run from BRIAN that must beat BRIAN itself on every metric (pure max)."""
    from optimizers.cma_es import CMAConfig
    from optimizers.objectives import DominanceObjective
    from optimizers.reproduce import SHIPPED_GENERATIONS

    preset = {**base, **all_config(1.0)}
    nolag = {k: v for k, v in preset.items() if k not in NO_LAG}
    budget = dict(sizes=(args.n_agents,), generations=args.generations or SHIPPED_GENERATIONS.get(args.n_agents, 100),
                  population=16, eval_seeds=8, final_seeds=30, seed=0)
    if args.quick:
        budget.update(generations=args.generations or 2, population=4, eval_seeds=1, final_seeds=2)
    out = []
    for label, folder, kind in TUNE_RUNS:
        if kind == "preset":
            cfg = CMAConfig(objective="dominance", sim=preset, **budget)
        elif kind == "nolag":
            cfg = CMAConfig(objective="dominance", sim=nolag, **budget)
        else:
            cfg = CMAConfig(objective=DominanceObjective(reference=brian_vec, mean_weight=0.0), x0=list(brian_vec),
                            sim=nolag, **budget)
        out.append((label, folder, cfg))
    return out


def tune_robust(args: argparse.Namespace, out: Path, base: dict[str, Any],
                brian_vec: np.ndarray) -> tuple[dict[str, np.ndarray], list[str]]:
    """Run (or resume, or re-read) the ``--tune`` runs into ``out/tune/``; their rules by label."""
    from optimizers.cma_es import resume_cma, run_cma

    models, notes = {}, []
    for label, folder, cfg in tune_configs(args, base, brian_vec):
        run_dir = out / TUNE_DIR / folder
        start = time.perf_counter()
        if (run_dir / "run.json").exists():  # a killed or finished study picks up where it stopped
            res = resume_cma(run_dir, progress=not args.no_progress)
        else:
            res = run_cma(cfg, run_dir, progress=not args.no_progress)
        models[label] = np.asarray(res.best_weights, dtype=np.float64)
        notes.append(f"{label}: tuned here in {time.perf_counter() - start:.0f} s -> {run_dir / 'best_rules.json'}")
    return models, notes


def fly(models: dict[str, Any], cond: Condition, args: argparse.Namespace, base: dict[str, Any],
        seeds: tuple[int, ...]) -> dict[str, dict[str, np.ndarray]]:
    """``{model: {metric: (S,) per-layout values}}`` of every model under ``cond``, paired."""
    config = {**base, **cond.config}
    rules = {k: v for k, v in models.items() if isinstance(v, (np.ndarray, RuleSet))}
    ev = evaluate_rule_sets(list(rules.values()), n_agents=args.n_agents, seeds=list(seeds), **config)
    out = {name: {m: np.asarray(ev.per_seed[m][i]) for m in KEPT if m in ev.per_seed}
           for i, name in enumerate(rules)}
    for name, model in models.items():
        if name not in rules:  # a policy
            from optimizers.rl import evaluate_policy

            pev = evaluate_policy(model, n_agents=args.n_agents, seeds=list(seeds), **config)
            out[name] = {m: np.asarray(pev.per_seed[m][0]) for m in KEPT if m in pev.per_seed}
    return {name: out[name] for name in models}


# --------------------------------------------------------------------------- outputs
def summary_rows(conds: list[Condition], results: dict, models: list[str]) -> list[dict[str, Any]]:
    rows = []
    for c in conds:
        for name in models:
            per_seed = results[c.key][name]
            row: dict[str, Any] = {"option": c.option, "level": c.level, "unit": unit(c.option),
                                   "multiplier": "" if c.multiplier is None else c.multiplier, "model": name,
                                   "n_seeds": len(next(iter(per_seed.values())))}
            rng = np.random.default_rng(0)  # the same resamples of the layouts for every model: paired
            for m in KEPT:
                mean, low, high = mean_ci(per_seed[m], rng) if m in per_seed else ("", "", "")
                row[m], row[f"{m}_ci_low"], row[f"{m}_ci_high"] = mean, low, high
            rows.append(row)
    return rows


def csv_text(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


def _pct(x: float) -> str:
    return f"{100 * x:.3g} %"


def sweep_table(conds: list[Condition], results: dict, models: list[str]) -> str:
    """Markdown: one row per option and level, ``fitness / death rate / arrival rate`` per model."""
    has_split = all(m in results[conds[0].key][models[0]] for m in DEATH_SPLIT)
    lines = ["| option | level | " + " | ".join(models) + " |", "|---|---|" + "---|" * len(models)]
    for c in conds:
        cells = []
        for name in models:
            r = results[c.key][name]
            cell = f"{np.mean(r['fitness']):.3g} / {_pct(np.mean(r['death_rate']))} / {_pct(np.mean(r['arrival_rate']))}"
            if has_split:
                cell += f" ({_pct(np.mean(r['collision_rate']))} coll., {_pct(np.mean(r['failure_rate']))} fail.)"
            cells.append(cell)
        u = "" if c.level == 0 or c.option == ALL or unit(c.option) == "1" else f" {unit(c.option)}"
        lines.append(f"| {c.option} | {level_label(c)}{u} | " + " | ".join(cells) + " |")
    note = ("Cells: mean fitness / death rate / arrival rate over the layouts"
            + (" (deaths by collision or contact, and by hardware failure)" if has_split else "") + ".")
    return "\n".join(lines) + "\n\n" + note + "\n"


def _change(x: float) -> str:
    """A relative change in %, above +900 % as a factor (x12.3) to stay readable."""
    return f"{100 * x:+.3g} %" if x < 9.0 else f"x{1 + x:.3g}"


_MARK = {"better": "✓", "better, n.s.": "(✓)", "worse": "✗", "worse, n.s.": "(✗)", "equal": "="}


def comparison_cell(c: Comparison) -> str:
    """Paired change vs the baseline with its bootstrap 95 % interval and the sign-flip verdict."""
    if c.bream_mean == 0:  # the baseline's mean is 0: the absolute change
        return f"{c.brian_mean - c.bream_mean:+.3g} (abs.) {_MARK[c.verdict]}"
    return f"{_change(c.change)} [{_change(c.ci_low)}, {_change(c.ci_high)}] {_MARK[c.verdict]}"


def robust_section(results: dict, models: list[str], blocks: list[tuple[str, dict]], ideal: Condition,
                   preset: Condition) -> str:
    """Robust BRIAN vs BRIAN (and the others vs BRIAN) under each condition of ``blocks``
    (``(title, {model: {metric: per-layout values}})``), paired, with intervals."""
    parts = []
    metrics = [m for m in (*METRIC_NAMES, *DEATH_SPLIT) if m in results[ideal.key]["BRIAN"]]
    others = [m for m in models if m != "BRIAN"]
    robust = [m for m in models if m.startswith("robust BRIAN")]
    for title, per_seed in blocks:
        lines = ["| metric | " + " | ".join(models) + " | " + " | ".join(f"{m} vs BRIAN" for m in others) + " |",
                 "|---" * (1 + len(models) + len(others)) + "|"]
        verdicts: dict[str, dict[str, str]] = {m: {} for m in robust}
        for metric in (*metrics, "arrival_rate"):
            cells = [f"{np.mean(per_seed[m][metric]):.4g} ± {sample_sd(per_seed[m][metric]):.2g}" for m in models]
            if metric == "arrival_rate":  # larger is better: no smaller-is-better verdict
                lines.append("| arrival_rate (larger is better) | " + " | ".join(cells) + " |" + " – |" * len(others))
                continue
            comps = {m: paired_comparison(per_seed["BRIAN"][metric], per_seed[m][metric], rng=np.random.default_rng(0))
                     for m in others}
            for m in robust:
                verdicts[m][metric] = comps[m].verdict
            lines.append(f"| {metric} | " + " | ".join(cells) + " | "
                         + " | ".join(comparison_cell(comps[m]) for m in others) + " |")
        summary = []
        for m in robust:
            better = [k for k, v in verdicts[m].items() if v == "better"]
            worse = [k for k, v in verdicts[m].items() if v == "worse"]
            unclear = [k for k, v in verdicts[m].items() if v not in ("better", "worse")]
            summary.append(f"{m[0].upper() + m[1:]} vs BRIAN under {title}: significantly better on "
                           f"{', '.join(better) or 'no metric'}; significantly worse on {', '.join(worse) or 'no metric'}; "
                           f"no significant difference on {', '.join(unclear) or 'no metric'} (paired sign-flip test, "
                           "p < 0.05).")
        parts.append(f"#### {title[0].upper() + title[1:]}\n\n" + "\n".join(lines) + "\n\n" + "\n\n".join(summary) + "\n")
    lines = ["| model | " + " | ".join(f"{m}: ideal → robotsim-like" for m in DEGRADATION) + " |",
             "|---" * (1 + len(DEGRADATION)) + "|"]
    for name in models:
        cells = []
        for metric in DEGRADATION:
            a, b = results[ideal.key][name][metric], results[preset.key][name][metric]
            c = paired_comparison(a, b, rng=np.random.default_rng(0))
            cells.append(f"{np.mean(a):.3g} → {np.mean(b):.3g}: {comparison_cell(c)}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    parts.append("#### What the imperfections cost each model (paired over the same layouts; ✗ = worse under "
                 "robotsim-like)\n\n" + "\n".join(lines) + "\n")
    note = ("Mean ± sd over the layouts; change = mean / mean(BRIAN) - 1 with a paired-bootstrap 95 % interval; "
            "✓/✗ better/worse than BRIAN (smaller is better), paired sign-flip test p < 0.05, (✓)/(✗) not "
            "significant, = the same mean.\n")
    return note + "\n" + "\n".join(parts)


def plot(conds: list[Condition], results: dict, models: list[str], options: list[str], path: Path,
         title: str) -> None:
    import matplotlib.pyplot as plt

    ncols = min(len(options), 6)
    blocks = math.ceil(len(options) / ncols)
    fig, axes = plt.subplots(len(PLOTTED) * blocks, ncols, figsize=(3.0 * ncols, 2.3 * len(PLOTTED) * blocks),
                             squeeze=False)
    labels = {"fitness": "fitness (log)", "death_rate": "death rate", "arrival_rate": "arrival rate"}
    for k, option in enumerate(options):
        cs = [c for c in conds if c.option == option]
        x = np.arange(len(cs))
        for r, metric in enumerate(PLOTTED):
            ax = axes[(k // ncols) * len(PLOTTED) + r, k % ncols]
            for j, name in enumerate(models):
                rng = np.random.default_rng(0)
                stats = np.array([mean_ci(results[c.key][name][metric], rng) for c in cs])
                dx = (j - (len(models) - 1) / 2) * 0.06
                ax.plot(x + dx, stats[:, 0], "o-", color=color(name, models), label=name, ms=3, lw=1.2)
                ax.fill_between(x + dx, stats[:, 1], stats[:, 2], color=color(name, models), alpha=0.18, lw=0)
            preset = [i for i, c in enumerate(cs) if c.multiplier == 1.0]
            for i in preset:
                ax.axvline(i, color="0.6", ls=":", lw=1)
            if metric == "fitness":
                ax.set_yscale("log")
                ax.set_title(f"{option} [{unit(option)}]", fontsize=9)
            else:
                ax.set_ylim(-0.03, 1.03)
            ax.set_xticks(x)
            ax.set_xticklabels([level_label(c) for c in cs], fontsize=7)
            ax.tick_params(axis="y", labelsize=7)
            if k % ncols == 0:
                ax.set_ylabel(labels[metric], fontsize=8)
    for k in range(len(options), blocks * ncols):  # unused panels of the last block
        for r in range(len(PLOTTED)):
            axes[(k // ncols) * len(PLOTTED) + r, k % ncols].axis("off")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="upper center", ncol=len(models), fontsize=9, frameon=False,
               bbox_to_anchor=(0.5, 0.985))
    fig.suptitle(title, fontsize=10, y=0.999)
    fig.tight_layout(rect=(0, 0, 1, 0.965))
    try:
        atomic_savefig(fig, path, dpi=100)
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------- main
def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help=f"a tiny try: {QUICK['n_agents']} robots, {QUICK['seeds']} layouts, levels "
                        f"{QUICK['multipliers']} x preset, comm ranges {QUICK['comm_ranges']}, a "
                        f"{QUICK['ppo_timesteps']}-timestep PPO (each overridable)")
    p.add_argument("--n-agents", type=int, default=None, help="robots (default 20)")
    p.add_argument("--seeds", type=int, default=None, help="held-out layouts from 1000 (default 30)")
    p.add_argument("--multipliers", type=float, nargs="+", default=None,
                   help=f"levels as multiples of ROBOTSIM_LIKE (default {MULTIPLIERS})")
    p.add_argument("--comm-ranges", type=float, nargs="+", default=None,
                   help=f"comm_range levels in m, 0 = unlimited (default {COMM_RANGES})")
    p.add_argument("--options", nargs="+", default=None,
                   help=f"options to sweep (default: all of them and {ALL!r}: {' '.join(swept_options())} {ALL})")
    p.add_argument("--policy", type=Path, default=None, help="a PPO policy zip of gflock train-rl (default: train one)")
    p.add_argument("--ppo-timesteps", type=int, default=None, help="timesteps of the PPO trained here (default 3000000)")
    p.add_argument("--ppo-seed", type=int, default=2, help="seed of the PPO trained here (default: %(default)s)")
    p.add_argument("--no-ppo", action="store_true", help="leave the PPO policy out")
    p.add_argument("--robust", nargs="+", default=None, metavar="SPEC",
                   help="robust BRIAN rules: a rules file, LABEL=FILE or 'none'; several give several models "
                        "(default: our runs' scripts/results/robust_brian_n<N>.json, "
                        "robust_brian_n<N>_nolag.json and robust_brian_n<N>_nolag_vsbrian.json, where they exist)")
    p.add_argument("--tune", action="store_true",
                   help="tune the robust BRIAN rules here (three CMA-ES runs into OUT/tune/, resumed if there: "
                        "BRIAN's recipe under ROBOTSIM_LIKE, the same without comm_delay and relaxation_time, and "
                        "a run from BRIAN that must beat BRIAN, without them too) instead of --robust")
    p.add_argument("--generations", type=int, default=None,
                   help="CMA-ES generations of --tune (default: the shipped BRIAN's for this size, 150 at 20 "
                        "robots; --quick: 2)")
    p.add_argument("--robust-without", nargs="+", default=None, metavar="OPTION",
                   help="also compare the models under ROBOTSIM_LIKE without these options (e.g. comm_delay "
                        "relaxation_time), in robust.md")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true", help="overwrite this script's outputs in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_config_arguments(p)
    args = p.parse_args(argv)
    defaults = QUICK if args.quick else {"multipliers": MULTIPLIERS, "comm_ranges": COMM_RANGES, "seeds": 30,
                                         "n_agents": 20, "ppo_timesteps": 3_000_000}
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    args.multipliers, args.comm_ranges = tuple(args.multipliers), tuple(args.comm_ranges)
    if 0.0 not in args.multipliers or 0.0 not in args.comm_ranges:
        p.error("the levels must include 0 (off): the ideal point every curve starts from")
    if args.options is None:
        args.options = [*swept_options(), ALL]
    unknown = sorted(set(args.options) - {*swept_options(), ALL})
    if unknown:
        p.error(f"unknown option(s) {unknown}; choose from {swept_options() + [ALL]}")
    unknown = sorted(set(args.robust_without or ()) - set(swept_options()))
    if unknown:
        p.error(f"--robust-without: unknown option(s) {unknown}; choose from {swept_options()}")
    base = sim_config(args)
    clash = sorted(set(base) & {*ROBOTSIM_LIKE, "comm_range"})
    if clash:
        p.error(f"{', '.join('--' + k.replace('_', '-') for k in clash)}: the sweep sets the realism options itself")
    if args.tune and args.robust is not None:
        p.error("give either --tune or --robust")
    args.base = base
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    out: Path = args.out
    names = [*OUTPUTS, ROBUST_OUTPUT, *(() if args.no_ppo or args.policy is not None else (PPO_FILE,))]
    try:
        check_output_folder(out, names, args.force)
    except (FileExistsError, NotADirectoryError, PermissionError) as exc:
        print(f"robustness.py: error: {exc}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    seeds = held_out_seeds(args.seeds)
    base = args.base
    brian_vec, brian_label = resolve_rules("brian", args.n_agents)
    models: dict[str, Any] = {"BREAM": np.array(BREAM), "BRIAN": brian_vec}
    try:
        robust, robust_notes = tune_robust(args, out, base, brian_vec) if args.tune else robust_rules(args)
    except ValueError as exc:
        print(f"robustness.py: error: {exc}", file=sys.stderr)
        return 2
    models.update(robust)
    out.mkdir(parents=True, exist_ok=True)
    policy, ppo_note = load_ppo(args, out, base)
    if policy is not None:
        models["PPO"] = policy
    for note in (f"BRIAN: {brian_label}", *robust_notes, ppo_note):
        print(note, flush=True)
    conds = conditions(args.options, args.multipliers, args.comm_ranges)
    unique = {tuple(sorted(c.config.items())) for c in conds}
    results: dict[tuple[str, float], dict[str, dict[str, np.ndarray]]] = {}
    flown: dict[tuple, dict] = {}
    bar = tqdm(total=len(unique), desc="conditions", unit="cond", disable=args.no_progress, dynamic_ncols=True)
    for c in conds:
        key = tuple(sorted(c.config.items()))  # the ideal point, shared by every option, flies once
        if key not in flown:
            flown[key] = fly(models, c, args, base, seeds)
            bar.update(1)
        results[c.key] = flown[key]
    bar.close()
    names_ = list(models)
    rows = summary_rows(conds, results, names_)
    title = (f"{args.n_agents} robots, {len(seeds)} held-out layouts {seeds[0]}..{seeds[-1]}: mean and "
             "bootstrap 95 % interval; dotted line = the robotsim-like level")
    plot(conds, results, names_, args.options, out / "robustness.png", title)
    text = "### Each option alone, from off to beyond robotsim\n\n" + sweep_table(conds, results, names_)
    robust_text = ""
    ideal = next((c for c in conds if not c.config), None)
    preset = next((c for c in conds if c.option == ALL and c.multiplier == 1.0), None)
    if robust and ideal is not None and preset is not None:
        blocks = [("ideal conditions", results[ideal.key]),
                  ("all options at the robotsim-like level (ROBOTSIM_LIKE)", results[preset.key])]
        if args.robust_without:
            drop = set(args.robust_without) | ({"wind_angle"} if "wind_speed" in args.robust_without else set())
            extra = Condition("without", 1.0, 1.0, {k: v for k, v in all_config(1.0).items() if k not in drop})
            without = " and ".join(args.robust_without)
            blocks.append((f"ROBOTSIM_LIKE without {without}", fly(models, extra, args, base, seeds)))
        robust_text = ("### Robust BRIAN vs BRIAN (tuned under ideal conditions)\n\n"
                       + robust_section(results, names_, blocks, ideal, preset))
        atomic_write_text(out / ROBUST_OUTPUT, robust_text)
    elif robust:
        print(f"(no robust-vs-ideal table: it needs the option {ALL!r} at multiplier 1 and level 0)")
    doc = {"n_agents": args.n_agents, "seeds": list(seeds), "base_config": base, "robotsim_like": ROBOTSIM_LIKE,
           "models": {"BRIAN": brian_label, "robust": robust_notes, "PPO": ppo_note},
           "rules": {k: (v.tolist() if isinstance(v, np.ndarray) else {"model": v.model.name, "vector": v.vector.tolist(),
                                                                        "config": v.config})
                     for k, v in models.items() if isinstance(v, (np.ndarray, RuleSet))},
           "conditions": [{"option": c.option, "level": c.level, "multiplier": c.multiplier, "config": c.config,
                           "per_seed": {name: {m: v.tolist() for m, v in results[c.key][name].items()}
                                        for name in names_}} for c in conds],
           "seconds": time.perf_counter() - start}
    atomic_write_text(out / "robustness.csv", csv_text(rows))
    atomic_write_text(out / "robustness.json", json.dumps(doc) + "\n")
    atomic_write_text(out / "robustness.md", text + ("\n" + robust_text if robust_text else ""))
    print(text)
    if robust_text:
        print(robust_text)
    written = [out / n for n in (*OUTPUTS, *((ROBUST_OUTPUT,) if robust_text else ()))]
    print(f"wrote {', '.join(str(p) for p in written)} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
