"""A fair comparison of tuners: GA vs NSGA-II vs ARS vs random search vs CMA-ES at equal episode budgets.

Needs the ``sb3`` extra for ARS (``pip install "flock-envs[sb3]"``) and ``cma`` for CMA-ES
(``pip install cma``; without it the CMA-ES rows are left out).

Usage::

    python scripts/compare_optimizers.py --workers 2 --out runs/compare
        # the real run (the defaults: --budget 3840 --population 32 --eval-seeds 3 --n-agents 20
        # --seeds 0 1 2, the GA's default budget; about 7 min on 2 cores)
    python scripts/compare_optimizers.py --budget 8 --population 4 --eval-seeds 1 --n-agents 5 \\
        --time-limit 15 --seeds 0 --out /tmp/compare          # a tiny try
    ... --policy runs/ppo/policy.zip                          # add the PPO policy's row

Every method spends the same number of episodes (one episode = one swarm flight on
one start layout), ``population x eval_seeds`` per generation, and scores a candidate
by the run's ``--objective`` (``optimizers.objectives``; default ``dominance``, the
objective of the shipped BRIAN; the reference flown beside the candidates is not charged
to the budget) over ``--eval-seeds`` fresh training layouts:

* ``ga``: the G-flocking GA (``optimizers.ga``, the paper's initial population of BREAM and
  random rule sets), ``budget / (population x eval_seeds) - 1`` generations after the
  initial population;
* ``nsga2``: the same GA with NSGA-II selection on the six metrics (``--method nsga2``: a
  population around BREAM);
* ``ars``: Augmented Random Search (``optimizers.sb3_tuner``, from BREAM),
  ``budget / (population x eval_seeds)`` iterations of ``population`` candidates;
* ``random``: uniform random search (first candidate BREAM), through
  ``optimizers.external.BatchObjective``;
* ``cma``: CMA-ES from BREAM (``scripts/tune_cma.py``).

The GA, random search and CMA-ES fly all candidates of a generation on the same
layouts (common random numbers); ARS, stepping the Gymnasium env, draws fresh layouts
per episode.

Each method runs once per optimizer seed. Picking the best of many candidates scored
on one or two layouts flatters the winner, so every method gets the GA's final
selection: the champions of its generations (each generation's best candidate) within
``b`` episodes are flown on ``--final-seeds`` fresh training layouts (the GA's default,
the same for every method; these episodes are reported, not charged to the budget)
and the lowest mean wins. ``--final-seeds 0`` takes each method's unaided answer
instead: the GA's best of its last generation, the others' best candidate seen.
Every answer, and BREAM, is flown on the held-out seeds ``optimizers.results.HELD_OUT_SEEDS`` (never used in
training) in one batch. Outputs in ``--out``: ``compare.md`` (the tables), ``compare.json``
(all numbers), ``convergence.png`` (training best-so-far vs episodes, and held-out
fitness vs budget) and each run's directory under ``runs/``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import multiprocessing
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np

from flock_envs import BREAM, METRIC_NAMES
from flock_envs.fileio import atomic_savefig
from flock_envs.params import check_int
from optimizers.commands.common import add_sim_arguments, sim_config
from optimizers.evaluators import EpisodeSpec, InProcessEvaluator
from optimizers.ga import GAConfig
from optimizers.objectives import OBJECTIVES
from optimizers.results import HELD_OUT_SEEDS, History, atomic_write_text, held_out_comparison, training_seeds

METHODS = ("ga", "nsga2", "cma", "ars", "random")
LABELS = {"ga": "GA (PyGAD)", "nsga2": "NSGA-II (PyGAD)", "ars": "ARS (sb3-contrib)", "random": "random search",
          "cma": "CMA-ES",
          "bream": "BREAM (expert)", "ppo": "PPO policy"}
SCRIPTS = Path(__file__).resolve().parent


def _script(name: str) -> Any:
    """A sibling script as a module (scripts/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _flags(setting: dict[str, Any]) -> list[str]:
    """``--scenario``, ``--n-agents`` and the SimConfig flags of the episode setting."""
    out = ["--scenario", setting["scenario"], "--n-agents", str(setting["n_agents"])]
    for key, value in setting["config"].items():
        out += [f"--{key.replace('_', '-')}", repr(value)]
    return out


def run_one(method: str, seed: int, setting: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """One tuning run; returns its history (read back from ``run_dir/history.jsonl``)."""
    budget, population, k = setting["budget"], setting["population"], setting["eval_seeds"]
    generations = budget // (population * k)
    start = time.perf_counter()
    if method in ("ga", "nsga2"):
        from optimizers.ga import run_ga

        # NSGA-II ranks the dominance objective's per-metric ratios (its scalar form picks the answer)
        pareto = {"selection_type": "nsga2", "init": "bream"} if method == "nsga2" else {}
        if method == "nsga2" and setting["objective"] != "dominance":
            raise ValueError(f"nsga2 needs --objective dominance, got {setting['objective']!r}")
        config = GAConfig(n_agents=setting["n_agents"], scenario=setting["scenario"],
                          generations=generations - 1, population=population,
                          parents_mating=max(2, population // 2), eval_seeds=k, seed=seed,
                          final_seeds=setting["final_seeds"], objective=setting["objective"],
                          sim=setting["config"], **pareto)
        run_ga(config, run_dir, progress=False)
    elif method in ("ars", "random"):
        from optimizers import tune

        # the one tuning loop; its own final selection is redone below on the same seeds
        tune(method, run_dir, generations=generations, population=population, seed=seed, eval_seeds=k,
             final_seeds=0, sizes=(setting["n_agents"],), scenario=setting["scenario"], sim=setting["config"],
             objective=setting["objective"], progress=False)
    else:
        common = ["--budget", str(budget), "--population", str(population), "--eval-seeds", str(k),
                  "--seed", str(seed), "--objective", setting["objective"],
                  "--out", run_dir, "--no-progress", *_flags(setting)]
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        with open(Path(run_dir) / "log.txt", "w") as log, contextlib.redirect_stdout(log):
            rc = _script("tune_cma").main(common)
        if rc != 0:
            raise RuntimeError(f"{method} seed {seed} failed with exit code {rc}")
    records = History(Path(run_dir) / "history.jsonl").read()
    for r in records:  # the GA's lines do not count episodes: P x K per generation, from generation 0
        r.setdefault("episodes", (r["generation"] + 1) * population * len(r["eval_seeds"]))
    wall = time.perf_counter() - start  # the tuning run itself, without the selection below
    return {"method": method, "seed": seed, "records": records, "champions": champions(records, setting, seed),
            "wall_s": wall}


def score_of(record: dict[str, Any]) -> float:
    """A history line's best score: its objective (GA, NSGA-II), else what the tuner logged (BatchObjective
    and SB3 log the run's objective as ``best_fitness``)."""
    return float(record.get("best_objective", record["best_fitness"]))


def champions(records: list[dict[str, Any]], setting: dict[str, Any], seed: int) -> list[dict[str, Any]]:
    """Each distinct generation champion, when it first appeared and its selection score.

    With ``final_seeds = F > 0`` every champion is flown once more on ``F`` fresh training
    layouts, ``training_seeds(seed, G, F)`` for a run of ``G`` generations (the GA's own
    final selection, :func:`optimizers.tuning.select_champion`, uses the same seeds), and
    its objective there (the reference flown beside it) is its selection score; with
    ``F = 0`` it is the champion's training score.
    """
    first: dict[tuple[float, ...], dict[str, Any]] = {}
    for r in records:
        first.setdefault(tuple(r["best_weights"]), {"episodes": r["episodes"], "generation": r["generation"],
                                                    "training_fitness": score_of(r)})
    weights = np.array(list(first))
    out = [{"weights": w, **info} for w, info in zip(weights, first.values())]
    if setting["final_seeds"]:
        generations = setting["budget"] // (setting["population"] * setting["eval_seeds"])
        spec = EpisodeSpec(scenario=setting["scenario"], sizes=(setting["n_agents"],), config=setting["config"],
                           objective=setting["objective"])
        res = InProcessEvaluator(spec)(weights, training_seeds(seed, generations, setting["final_seeds"]))
        for c, f in zip(out, res.objective):
            c["selection_fitness"] = float(f)
    return out


def answer(method: str, run: dict[str, Any], budget: int, final_seeds: int) -> tuple[np.ndarray, float] | None:
    """The method's answer after ``budget`` episodes: (weights, its training or selection fitness).

    With ``final_seeds > 0``: the champion (of the generations within ``budget``) with the
    lowest selection fitness, for every method. With 0: what each method returns
    unaided: the GA the best of its last generation, the others the best candidate seen.
    """
    done = [c for c in run["champions"] if c["episodes"] <= budget]
    if not done:
        return None
    if final_seeds:
        pick = min(done, key=lambda c: c["selection_fitness"])
        return pick["weights"], pick["selection_fitness"]
    if method in ("ga", "nsga2"):
        last = [r for r in run["records"] if r["episodes"] <= budget][-1]
        return np.array(last["best_weights"]), score_of(last)
    pick = min(done, key=lambda c: c["training_fitness"])
    return pick["weights"], pick["training_fitness"]


def best_so_far(records: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Training convergence curve: episodes and the running minimum of each batch's best."""
    episodes = np.array([r["episodes"] for r in records])
    return episodes, np.minimum.accumulate([score_of(r) for r in records])


def layout_summary(per_layout: dict[str, np.ndarray]) -> dict[str, float]:
    """Means over the held-out layouts (the tuners' objective), plus the median fitness:
    one layout where robots fail to arrive can dominate a mean of F."""
    out = {k: float(np.mean(v)) for k, v in per_layout.items()}
    out["median_fitness"] = float(np.median(per_layout["fitness"]))
    return out


def mean_sd(values: Any) -> str:
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 1:
        return f"{v.mean():.4g}"
    sd = v.std() if v.std() > 1e-9 * abs(v.mean()) else 0.0  # equal values: no rounding-noise spread
    return f"{v.mean():.4g} ± {sd:.2g}"


def tables(summary: dict[str, Any]) -> str:
    """The Markdown tables of a comparison summary."""
    budgets, seeds = summary["budgets"], summary["seeds"]
    final = budgets[-1]
    s = summary["setting"]
    lines = [f"# Tuner comparison ({s['scenario']}, {s['n_agents']} robots, {final} episodes, "
             f"optimizer seeds {seeds})", "",
             f"Held-out fitness: mean over the {len(summary['held_out_seeds'])} held-out layouts "
             f"{summary['held_out_seeds'][0]}..{summary['held_out_seeds'][-1]} (never used in training); "
             f"± is the sd over optimizer seeds; 'best seed' is the best optimizer seed; 'held-out "
             f"median' the median over the layouts; 'beats BREAM on' counts the six metrics whose held-out "
             f"mean is below BREAM's (per optimizer seed); the selection score is the answer's objective "
             f"(`{s.get('objective', 'fitness')}`) on the "
             f"{s['final_seeds']} fresh training layouts of the final selection (its training score "
             f"if 0). Smaller is better. Candidates scored on {s['eval_seeds']} layout(s) "
             f"each, {s['population']} per generation.", "",
             "## At the full budget", "",
             "| method | episodes | held-out fitness | best seed | held-out median | beats BREAM on | arrival rate | "
             "death rate | average time (s) | selection score | wall time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    bream = next(r for r in summary["rows"] if r["method"] == "bream")["held_out"][0]
    for row in summary["rows"]:
        h = row["held_out"][str(final)] if "budget" not in row else row["held_out"]
        fit = [x["fitness"] for x in h]
        wins = [sum(x[m] < bream[m] for m in METRIC_NAMES) for x in h]
        lines.append(
            f"| {LABELS[row['method']]} | {row.get('episodes', final)} | {mean_sd(fit)} | {min(fit):.4g} | "
            f"{mean_sd([x['median_fitness'] for x in h])} | "
            f"{'–' if row['method'] == 'bream' else f'{min(wins)}-{max(wins)} of 6'} | "
            f"{mean_sd([x['arrival_rate'] for x in h])} | {mean_sd([x['death_rate'] for x in h])} | "
            f"{mean_sd([x['average_time'] for x in h])} | "
            f"{mean_sd(row['training'][str(final)]) if 'training' in row else '-'} | "
            f"{mean_sd(row['wall_s']) if 'wall_s' in row else '-'} |")
    lines += ["", "## Held-out fitness by budget (episodes)", "",
              "| method | " + " | ".join(str(b) for b in budgets) + " |",
              "|---" * (len(budgets) + 1) + "|"]
    for row in summary["rows"]:
        if "budget" in row:
            continue
        cells = [mean_sd([x["fitness"] for x in row["held_out"][str(b)]]) for b in budgets]
        lines.append(f"| {LABELS[row['method']]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], runs: list[dict[str, Any]], path: Path) -> None:
    """Training best-so-far vs episodes (left) and held-out fitness vs budget (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_train, ax_held) = plt.subplots(1, 2, figsize=(11, 4.2))
    budgets = np.array(summary["budgets"])
    for k, method in enumerate(m for m in METHODS if any(r["method"] == m for r in runs)):
        color = f"C{k}"
        for i, run in enumerate(r for r in runs if r["method"] == method):
            x, y = best_so_far(run["records"])
            ax_train.step(x, y, where="post", color=color, alpha=0.8, label=LABELS[method] if i == 0 else None)
        row = next(r for r in summary["rows"] if r["method"] == method)
        held = np.array([[x["fitness"] for x in row["held_out"][str(b)]] for b in budgets])  # (budgets, seeds)
        mid = np.median(held, axis=1)
        # On a log axis a mean ± sd bar of a fitness spanning decades goes below zero: median, min-max.
        ax_held.errorbar(budgets, mid, yerr=[mid - held.min(axis=1), held.max(axis=1) - mid], color=color,
                         marker="o", capsize=3, label=LABELS[method])
    for row, style in ((r, "--" if r["method"] == "bream" else ":") for r in summary["rows"] if "budget" in r):
        ax_held.axhline(np.mean([x["fitness"] for x in row["held_out"]]), color="k", ls=style,
                        label=LABELS[row["method"]])
    objective = summary["setting"].get("objective", "fitness")
    # the fitness spans decades (log axis); the other objectives are logs already (and may be < 0)
    ax_train.set(xlabel="episodes", ylabel=f"best training {objective} so far",
                 yscale="log" if objective == "fitness" else "linear",
                 title="convergence (one line per optimizer seed)")
    ax_held.set(xlabel="budget (episodes)", ylabel="held-out fitness of the answer", yscale="log",
                title="held-out fitness (median and range over seeds)")
    ax_train.legend(fontsize=8)
    ax_held.legend(fontsize=8)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=110)
    finally:
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", type=int, default=3840, help="episodes per run; default %(default)s")
    parser.add_argument("--population", type=int, default=32,
                        help="candidates per generation / iteration / batch (even, for ARS); default %(default)s")
    parser.add_argument("--eval-seeds", type=int, default=3,
                        help="training layouts per candidate (K); default %(default)s")
    parser.add_argument("--final-seeds", type=int, default=GAConfig().final_seeds,
                        help="fresh layouts on which each run's generation champions are compared to pick "
                             "its answer (the GA's final selection, for every method); 0 = each method's "
                             "own answer; default %(default)s")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="optimizer seeds; default 0 1 2")
    parser.add_argument("--objective", choices=sorted(OBJECTIVES), default="dominance",
                        help="what every method minimises; default %(default)s")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--checkpoints", type=float, nargs="+", default=[0.25, 0.5, 1.0],
                        help="budget fractions at which the answers are evaluated; default 0.25 0.5 1")
    parser.add_argument("--policy", type=Path, help="a PPO policy (gflock train-rl) to put in the table")
    parser.add_argument("--workers", type=int, default=1, help="runs in parallel (processes); default 1")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    add_sim_arguments(parser)
    args = parser.parse_args(argv)

    check_int("--population", args.population, 4)
    check_int("--workers", args.workers, 1)
    per_generation = args.population * check_int("--eval-seeds", args.eval_seeds, 1)
    if args.population % 2:
        parser.error(f"--population must be even (ARS flies 2 x n_delta candidates), got {args.population}")
    if check_int("--budget", args.budget, 1) % per_generation or args.budget < 2 * per_generation:
        parser.error(f"--budget {args.budget} must be a multiple of --population x --eval-seeds = "
                     f"{per_generation}, at least two generations (the GA's initial one and one more)")
    if any(not 0 < c <= 1 for c in args.checkpoints):
        parser.error(f"--checkpoints must lie in (0, 1], got {args.checkpoints}")
    methods = list(args.methods)
    if "cma" in methods and importlib.util.find_spec("cma") is None:
        print("cma is not installed (pip install cma): leaving CMA-ES out", file=sys.stderr)
        methods.remove("cma")
    if "nsga2" in methods and args.objective != "dominance":
        print("NSGA-II ranks the dominance objective's metrics: leaving it out for --objective "
              f"{args.objective}", file=sys.stderr)
        methods.remove("nsga2")
    # Budgets on the generation grid; the GA needs two generations (initial + one).
    budgets = sorted({max(2, round(c * args.budget / per_generation)) * per_generation
                      for c in args.checkpoints})
    check_int("--final-seeds", args.final_seeds, 0)
    setting = {"budget": args.budget, "population": args.population, "eval_seeds": args.eval_seeds,
               "final_seeds": args.final_seeds, "objective": args.objective,
               "n_agents": args.n_agents,
               "scenario": args.scenario, "config": sim_config(args)}
    out = args.out
    jobs = [(m, s, setting, str(out / "runs" / f"{m}_seed{s}")) for m in methods for s in args.seeds]
    for *_, run_dir in jobs:
        if Path(run_dir).exists():
            parser.error(f"{run_dir} exists; choose a fresh --out")

    start = time.perf_counter()
    if args.workers == 1:
        runs = [run_one(*job) for job in jobs]
    else:
        # Each worker gets its share of the cores: numba reads NUMBA_NUM_THREADS when a
        # spawned worker imports it (the simulator's thread cap); this process has read it.
        saved = os.environ.get("NUMBA_NUM_THREADS")
        os.environ["NUMBA_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // args.workers))
        # `kill` (SIGTERM) unwinds like Ctrl-C, so that leaving the pool's block
        # terminates the workers instead of leaving them running on their own.
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
        try:
            with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
                runs = pool.starmap(run_one, jobs, chunksize=1)
                pool.close()  # let the workers exit on their own (leaving the block terminates them)
                pool.join()
        finally:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            if saved is None:
                os.environ.pop("NUMBA_NUM_THREADS")
            else:
                os.environ["NUMBA_NUM_THREADS"] = saved
        for job, run in zip(jobs, runs):
            print(f"{job[0]} seed {job[1]}: {run['wall_s']:.0f} s", file=sys.stderr)

    # Every answer at every budget, plus BREAM, on the held-out seeds in one batch.
    candidates: dict[str, np.ndarray] = {"bream": np.array(BREAM)}
    training: dict[tuple[str, int], float] = {}
    for run in runs:
        for b in budgets:
            picked = answer(run["method"], run, b, args.final_seeds)
            if picked is None:
                raise RuntimeError(f"{run['method']} seed {run['seed']} recorded nothing within {b} episodes")
            candidates[f"{run['method']}|{run['seed']}|{b}"] = picked[0]
            training[(run["method"], run["seed"], b)] = picked[1]
    # An answer that did not change between budgets is flown once.
    unique: dict[bytes, str] = {}
    for label, w in candidates.items():
        unique.setdefault(w.tobytes(), label)
    flown = held_out_comparison({label: candidates[label] for label in unique.values()},
                                n_agents=args.n_agents, scenario=args.scenario, config=setting["config"])
    per_seed = {label: flown[unique[w.tobytes()]] for label, w in candidates.items()}

    def held(label: str) -> dict[str, float]:
        return layout_summary(per_seed[label])

    rows = [{"method": "bream", "budget": 0, "episodes": 0, "held_out": [held("bream")]}]
    for m in methods:
        mine = [r for r in runs if r["method"] == m]
        rows.append({"method": m,
                     "held_out": {str(b): [held(f"{m}|{r['seed']}|{b}") for r in mine] for b in budgets},
                     "training": {str(b): [training[(m, r["seed"], b)] for r in mine] for b in budgets},
                     "wall_s": [r["wall_s"] for r in mine]})
    if args.policy is not None:
        from optimizers.rl import evaluate_policy

        ev = evaluate_policy(args.policy, scenario=args.scenario, n_agents=args.n_agents,
                             seeds=list(HELD_OUT_SEEDS), **setting["config"])
        rows.append({"method": "ppo", "budget": 0, "episodes": "trained separately",
                     "policy": str(args.policy),
                     "held_out": [layout_summary({k: v[0] for k, v in ev.per_seed.items()})]})
    summary = {"setting": setting, "seeds": list(args.seeds), "budgets": budgets, "methods": methods,
               "held_out_seeds": list(HELD_OUT_SEEDS), "rows": rows,
               "wall_s": time.perf_counter() - start, "command": " ".join(sys.argv)}
    out.mkdir(parents=True, exist_ok=True)
    text = tables(summary)
    atomic_write_text(out / "compare.md", text)
    atomic_write_text(out / "compare.json", json.dumps(summary, indent=2) + "\n")
    plot(summary, runs, out / "convergence.png")
    print(text)
    print(f"wrote {out / 'compare.md'}, {out / 'compare.json'}, {out / 'convergence.png'} "
          f"({summary['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
