"""Reproduce the paper's Table I and Figs. 3-4: BREAM vs BRIAN at 20, 60 and 100 robots.

For every swarm size both models fly the same held-out start layouts (seeds that no
optimisation ever sees) in one batched :func:`flock_envs.evaluate` call. The outputs,
all under one folder:

* ``table.md``   Table I's layout (each metric, BREAM and BRIAN, mean +- sd over seeds),
  followed by the relative change of each metric with a paired bootstrap CI and a
  paired sign-flip test, and the paper's reported reductions beside ours;
* ``table.csv``  the same Table I numbers, one row per swarm size;
* ``changes.csv`` one row per (metric, size): means, relative change, CI, p-value, verdict;
* ``results.json`` every per-seed value, the rules used and where they came from;
* ``fig3_traces.png`` traces of both swarms over the map (2 x sizes panels);
* ``fig4_uniformity.png`` gamma_t through time for each experiment, both models.

BRIAN comes from the shipped rules (:func:`flock_envs.brian`), from a folder of rules
files (``brian_dir``), or from fresh GA runs (``optimize=True``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from flock_envs import BREAM, METRIC_NAMES, Evaluation, brian, evaluate, load_rules
from flock_envs.rulesets import GENERALIST_FILE
from flock_envs.params import SimConfig, weights_to_dict

from .stats import ALPHA, Comparison, paired_comparison, sample_sd, sign_flip_p_value  # noqa: F401 -- re-exported
from .results import (BEST_RULES_FILE, HELD_OUT_SEEDS, TRAIN_SEED_LOW, atomic_write_text, read_json,
                      to_jsonable)

MODELS: tuple[str, str] = ("BREAM", "BRIAN")
#: Swarm sizes of Table I.
PAPER_SIZES: tuple[int, ...] = (20, 60, 100)
#: The relative change of each metric the paper reports for BRIAN vs BREAM (Sec. V), in %.
PAPER_CHANGE_PCT: dict[str, float] = {"aggregation": -56.0, "anisotropy": -88.61, "average_time": -32.55,
                                      "uniformity": -89.69, "death_rate": -100.0, "fitness": -99.92}
#: Number of held-out seeds of a full reproduction (``results.HELD_OUT_SEEDS``) and of ``--quick``.
FULL_SEEDS, QUICK_SEEDS = len(HELD_OUT_SEEDS), 3


def check_seed_count(count: int, sizes: Sequence[int], **config: Any) -> None:
    """Refuse up front (one line naming ``--seeds`` and the estimate) a held-out comparison too
    big for the memory limit: BREAM and BRIAN on ``count`` layouts at the largest size, one batch."""
    from .tuning import refuse_batch

    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"number of held-out seeds must be an int >= 1, got {count!r}")
    steps = SimConfig.from_kwargs(**config).max_steps
    refuse_batch(f"--seeds {count}", 2 * count, max(sizes) if sizes else 1, steps)


def held_out_seeds(count: int = FULL_SEEDS, start: int = HELD_OUT_SEEDS[0]) -> tuple[int, ...]:
    """``count`` consecutive start-layout seeds from ``start``; the defaults give ``results.HELD_OUT_SEEDS``.

    Tuners draw their seeds from ``[results.TRAIN_SEED_LOW, ...)``, so layouts below that
    are never seen during optimisation (:func:`reproduce` checks it).
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"number of held-out seeds must be an int >= 1, got {count!r}")
    return tuple(range(int(start), int(start) + int(count)))


# ----------------------------------------------------------------------------- experiments
@dataclass
class SizeResult:
    """Both models at one swarm size."""

    n_agents: int
    weights: np.ndarray  # (2, 20): row 0 BREAM, row 1 BRIAN
    brian_source: str
    evaluation: Evaluation  # rows as ``weights``, all seeds, with the per-step series
    traces: Evaluation  # the first seed again, with trajectories (for Fig. 3)
    comparison: dict[str, Comparison]  # every metric of evaluation.per_seed


@dataclass
class Reproduction:
    """The whole comparison plus the files written."""

    results: list[SizeResult]
    generalist: list[SizeResult]  # the generalist BRIAN vs BREAM at every size (empty if not asked)
    seeds: tuple[int, ...]
    scenario: str
    config: SimConfig
    files: dict[str, Path]
    seconds: float


#: Key of the generalist BRIAN (one rule set tuned on every size at once) in the rules dicts.
GENERALIST = "mixed"
#: Sizes the generalist is also tested at, never seen in its tuning.
UNSEEN_SIZES: tuple[int, ...] = (40, 80, 150)
#: How the shipped BRIAN rules are made (``gflock reproduce --optimize``): CMA-ES from BREAM
#: on the dominance objective; generations per run (per size, and the generalist on all sizes).
SHIPPED_METHOD = "cma"
SHIPPED_GENERATIONS: dict[Any, int] = {20: 150, 60: 100, 100: 100, GENERALIST: 100}
#: Generations of every run of ``--quick --optimize`` (a first look, not a result).
QUICK_GENERATIONS = 3


def brian_source_path(brian_dir: str | Path, n_agents: int | str) -> Path:
    """The BRIAN rules file for ``n_agents`` (or :data:`GENERALIST`) in ``brian_dir``.

    Accepts the shipped layout (``brian_n20.json``, ``brian_mixed.json``) and the layout of
    ``gflock reproduce --optimize --out DIR`` (``n20/best_rules.json``, ``mixed/best_rules.json``).
    """
    folder = Path(brian_dir)
    if n_agents == GENERALIST:
        candidates = [folder / GENERALIST_FILE, folder / GENERALIST / BEST_RULES_FILE]
    else:
        candidates = [folder / f"brian_n{n_agents}.json", folder / f"n{n_agents}" / BEST_RULES_FILE]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"no BRIAN rules for {'the generalist' if n_agents == GENERALIST else f'n_agents={n_agents}'} "
                            f"in {folder}: expected " + " or ".join(str(p) for p in candidates))


def load_brian(sizes: Sequence[int], brian_dir: str | Path | None, *,
               generalist: bool = False) -> dict[Any, tuple[np.ndarray, str]]:
    """BRIAN's 20-vector and its source for every size (and the generalist): shipped, or from ``brian_dir``."""
    out: dict[Any, tuple[np.ndarray, str]] = {}
    for n in [*sizes, *([GENERALIST] if generalist else [])]:
        if brian_dir is None:
            try:
                if n == GENERALIST:
                    out[n] = (brian(), f"shipped flock_envs/rules/{GENERALIST_FILE}")
                else:
                    out[n] = (brian(n), f"shipped flock_envs/rules/brian_n{n}.json")
            except ValueError as exc:
                raise ValueError(f"{exc}; take BRIAN from a folder (brian_dir=, --brian-dir DIR) or "
                                 "from fresh runs (optimize=True, --optimize)") from None
        else:
            path = brian_source_path(brian_dir, n)
            out[n] = (load_rules(path)[0], str(path))
    return out


def _run_or_resume(method: str, config: Any, run_dir: Path, progress: bool) -> np.ndarray:
    """Run ``config`` into ``run_dir``, or resume / re-finalise the same run found there."""
    from .tuning import MACHINE_FIELDS, RUN_FILE, resume_tuning, run_tuning

    run_config = config.run_config()
    if (run_dir / RUN_FILE).exists():
        stored = read_json(run_dir / RUN_FILE, what="run description").get("config") or {}
        wanted = run_config.to_dict()
        differ = {k: (stored.get(k), v) for k, v in wanted.items()
                  if stored.get(k) != v and k not in MACHINE_FIELDS}
        if differ:
            raise ValueError(f"{run_dir} holds a run with another config (key: run's, asked): "
                             f"{differ}; choose another --out or remove it")
        result = resume_tuning(run_dir, progress=progress, workers=config.workers, backend=config.backend,
                               ray_address=config.ray_address)
    else:
        result = run_tuning(run_config, run_dir, progress=progress)
    return np.asarray(result.best_weights, dtype=np.float64)


def optimize_brian(sizes: Sequence[int], out_dir: str | Path, *, method: str = SHIPPED_METHOD,
                   generations: int | Mapping[Any, int] | None = None, population: int | None = None,
                   seed: int = 0, scenario: str = "tunnel", generalist: bool = True, progress: bool = True,
                   objective: Any = "dominance", **config: Any) -> dict[Any, tuple[np.ndarray, str]]:
    """Tune BRIAN for each size (into ``out_dir/n<N>``) and the generalist on all sizes (``out_dir/mixed``).

    Args:
        sizes: swarm sizes, one run each.
        out_dir: parent folder of the runs.
        method: ``"cma"`` (CMA-ES from BREAM, how the shipped rules are made) or ``"ga"``.
        generations: one count for every run, or a mapping size / :data:`GENERALIST` -> count
            (default :data:`SHIPPED_GENERATIONS`, the method's default for other sizes).
        population: candidates per generation (default: the method's).
        seed: the runs' seed.
        generalist: also tune one rule set on all ``sizes`` at once.
        objective: the runs' objective (default ``"dominance"``: beat BREAM on all six metrics).
        **config: :class:`~flock_envs.params.SimConfig` keywords.

    A run already in its folder with the same config is resumed (a finished one is only
    re-finalised), so a killed reproduction picks up where it stopped; one with another
    config is an error rather than silently reused.
    """
    from .cma_es import CMAConfig
    from .ga import GAConfig

    if method not in ("cma", "ga"):
        raise ValueError(f"method must be 'cma' or 'ga', got {method!r}")
    gens = SHIPPED_GENERATIONS if generations is None else generations
    runs: list[tuple[Any, tuple[int, ...]]] = [(n, (n,)) for n in sizes]
    if generalist and len(sizes) > 1:
        runs.append((GENERALIST, tuple(sizes)))
    out: dict[Any, tuple[np.ndarray, str]] = {}
    for key, run_sizes in runs:
        budget: dict[str, Any] = {"seed": seed, "scenario": scenario, "objective": objective, "sim": dict(config)}
        count = gens.get(key) if isinstance(gens, Mapping) else gens
        if count is not None:
            budget["generations"] = count
        if population is not None:
            budget["population"] = population
        if method == "cma":
            run_config = CMAConfig(sizes=run_sizes, **budget)
        else:
            run_config = GAConfig(sizes=run_sizes, init="bream", **budget)
        run_dir = Path(out_dir) / (GENERALIST if key == GENERALIST else f"n{key}")
        out[key] = (_run_or_resume(method, run_config, run_dir, progress), f"{method} run {run_dir}")
    return out


def compare_size(n_agents: int, brian_weights: np.ndarray, brian_source: str, seeds: Sequence[int], *,
                 scenario: str, rng: np.random.Generator, **config: Any) -> SizeResult:
    """Fly BREAM and BRIAN on the same seeds (one batch) and compare every metric."""
    weights = np.stack([np.asarray(BREAM, dtype=np.float64), np.asarray(brian_weights, dtype=np.float64)])
    ev = evaluate(weights, scenario=scenario, n_agents=n_agents, seeds=seeds, return_series=True, **config)
    # Recording every step of every seed would cost T x 2S x N positions; the traces of
    # Fig. 3 need one seed only, so that seed is flown again (same layout, same result).
    traces = evaluate(weights, scenario=scenario, n_agents=n_agents, seeds=seeds[:1],
                      record_trajectory=True, **config)
    comparison = {name: paired_comparison(v[0], v[1], rng=rng, metric=name) for name, v in ev.per_seed.items()}
    return SizeResult(n_agents=n_agents, weights=weights, brian_source=brian_source, evaluation=ev,
                      traces=traces, comparison=comparison)


# ----------------------------------------------------------------------------- tables
def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _title(metric: str) -> str:
    return metric.replace("_", " ").capitalize()


def _pct(x: float) -> str:
    """A relative change as a signed percentage; above +900 % as a factor (x10.0) to stay readable.

    A change that is not finite (the baseline is 0) has no percentage: ``n/a``; the
    change table then shows the absolute change instead (:func:`_change_cell`).
    """
    if not math.isfinite(x):
        return "n/a"
    return f"{100 * x:+.1f} %" if x < 9.0 else f"x{1 + x:.3g}"


def _change_cell(c: Comparison) -> str:
    """One cell of the change table: relative change, CI and verdict, or the absolute
    change BRIAN - BREAM where BREAM's mean is 0 (no relative change exists)."""
    if not math.isfinite(c.change):
        return f"{c.brian_mean - c.bream_mean:+.4g} (absolute; BREAM 0) {_MARK[c.verdict]}"
    return f"{_pct(c.change)} [{_pct(c.ci_low)}, {_pct(c.ci_high)}] {_MARK[c.verdict]}"


def _mean_change(changes: Sequence[float]) -> str:
    """Mean relative change over the sizes that have one (BREAM's mean not 0)."""
    finite = [x for x in changes if math.isfinite(x)]
    if not finite:
        return "n/a"
    left_out = len(changes) - len(finite)
    return _pct(float(np.mean(finite))) + (f" ({left_out} size(s) with BREAM 0 left out)" if left_out else "")


_MARK = {"better": "✓", "better, n.s.": "(✓)", "worse": "✗", "worse, n.s.": "(✗)", "equal": "="}


def table_one(results: Sequence[SizeResult]) -> str:
    """Table I's layout: one row per size, each metric as BREAM and BRIAN mean +- sd."""
    header = ["Evaluation"] + [f"{_title(m)} {model}" for m in METRIC_NAMES for model in MODELS]
    rows = []
    for r in results:
        cells = [f"Num-{r.n_agents}"]
        for m in METRIC_NAMES:
            c = r.comparison[m]
            cells += [f"{c.bream_mean:.4g} ± {c.bream_sd:.2g}", f"{c.brian_mean:.4g} ± {c.brian_sd:.2g}"]
        rows.append(cells)
    return markdown_table(header, rows)


def change_table(results: Sequence[SizeResult]) -> str:
    """Relative change BRIAN vs BREAM per metric and size, with CI, test verdict and the paper's."""
    header = ["Metric"] + [f"Num-{r.n_agents}" for r in results] + ["mean over sizes", "paper"]
    rows = []
    for m in METRIC_NAMES:
        cells = [_title(m)]
        for r in results:
            c = r.comparison[m]
            cells.append(_change_cell(c))
        cells += [_mean_change([r.comparison[m].change for r in results]),
                  f"{PAPER_CHANGE_PCT[m]:+.1f} %"]
        rows.append(cells)
    return markdown_table(header, rows)


def summary_lines(results: Sequence[SizeResult]) -> list[str]:
    """Plain statements of where BRIAN does and does not improve on BREAM."""
    lines = []
    for m in METRIC_NAMES:
        worse = [f"Num-{r.n_agents} ({r.comparison[m].verdict})" for r in results
                 if not r.comparison[m].improves and r.comparison[m].verdict != "equal"]
        equal = [f"Num-{r.n_agents}" for r in results if r.comparison[m].verdict == "equal"]
        if worse:
            lines.append(f"- {_title(m)}: BRIAN does NOT improve on BREAM at " + ", ".join(worse) + ".")
        if equal:
            lines.append(f"- {_title(m)}: BRIAN and BREAM have the same seed mean at " + ", ".join(equal) + ".")
    if not lines:
        lines.append("- BRIAN's seed mean is lower than BREAM's for every metric at every size.")
    return lines


def report_markdown(rep: Reproduction) -> str:
    """The whole ``table.md``."""
    seeds = rep.seeds
    seed_text = f"{seeds[0]}..{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
    parts = [
        f"## Table I: BREAM vs BRIAN on the `{rep.scenario}` scenario",
        "",
        f"Mean ± sd (ddof = 1) over {len(seeds)} held-out seeds ({seed_text}); smaller is better.",
        "",
        table_one(rep.results),
        "",
        "### Relative change of BRIAN vs BREAM",
        "",
        "mean(BRIAN) / mean(BREAM) − 1 with its paired-bootstrap 95 % CI. ✓ / ✗: BRIAN better / worse, "
        f"two-sided paired sign-flip test p < {ALPHA}; (✓) / (✗): not significant; =: same mean.",
        "",
        change_table(rep.results),
        "",
        *summary_lines(rep.results),
        "",
        "BRIAN rules: " + "; ".join(f"n={r.n_agents}: {r.brian_source}" for r in rep.results),
        "",
    ]
    if rep.generalist:
        seen = {r.n_agents for r in rep.results}
        parts += [
            "## The generalist BRIAN: one rule set for every size",
            "",
            f"Tuned on {', '.join(str(n) for n in sorted(seen))} robots at once; "
            f"{', '.join(str(r.n_agents) for r in rep.generalist if r.n_agents not in seen) or 'no'} "
            "robots were never seen in its tuning. Same held-out layouts and statistics.",
            "",
            table_one(rep.generalist),
            "",
            change_table(rep.generalist),
            "",
            *summary_lines(rep.generalist),
            "",
            f"Generalist rules: {rep.generalist[0].brian_source}",
            "",
        ]
    return "\n".join(parts)


def _csv_text(rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def table_csv(results: Sequence[SizeResult]) -> str:
    """Table I as CSV: one row per size, ``<metric>_<model>_mean`` / ``_sd`` columns."""
    header = ["n_agents", "n_seeds"] + [f"{m}_{model}_{stat}" for m in METRIC_NAMES for model in MODELS
                                        for stat in ("mean", "sd")]
    rows: list[list[Any]] = [header]
    for r in results:
        row: list[Any] = [r.n_agents, len(r.evaluation.seeds)]
        for m in METRIC_NAMES:
            c = r.comparison[m]
            row += [repr(c.bream_mean), repr(c.bream_sd), repr(c.brian_mean), repr(c.brian_sd)]
        rows.append(row)
    return _csv_text(rows)


def changes_csv(results: Sequence[SizeResult]) -> str:
    """One row per (metric, size) with every field of its :class:`Comparison`."""
    fields = list(Comparison.__dataclass_fields__)
    rows: list[list[Any]] = [["metric", "n_agents", *fields, "paper_change_pct"]]
    for m in METRIC_NAMES:
        for r in results:
            c = asdict(r.comparison[m])
            rows.append([m, r.n_agents, *(c[f] for f in fields), PAPER_CHANGE_PCT[m]])
    return _csv_text(rows)


def results_document(rep: Reproduction) -> dict[str, Any]:
    """Everything behind the table, JSON-ready."""
    return {
        "scenario": rep.scenario,
        "seeds": list(rep.seeds),
        "config": rep.config.to_dict(),
        "seconds": rep.seconds,
        "sizes": {
            str(r.n_agents): {
                "rules": {model: weights_to_dict(r.weights[i]) for i, model in enumerate(MODELS)},
                "brian_source": r.brian_source,
                "per_seed": {model: {k: v[i] for k, v in r.evaluation.per_seed.items()}
                             for i, model in enumerate(MODELS)},
                "comparison": {k: asdict(c) for k, c in r.comparison.items()},
            } for r in rep.results},
        "generalist": {
            str(r.n_agents): {
                "rules": weights_to_dict(r.weights[1]), "brian_source": r.brian_source,
                "per_seed": {model: {k: v[i] for k, v in r.evaluation.per_seed.items()}
                             for i, model in enumerate(MODELS)},
                "comparison": {k: asdict(c) for k, c in r.comparison.items()},
            } for r in rep.generalist},
    }


# ----------------------------------------------------------------------------- figures
def draw_traces(ax, scenario, trajectory, b: int, title: str) -> None:
    """Draw the map and the full trace of episode ``b`` of a recorded trajectory on ``ax``.

    Obstacles grey, start region dashed, target green; each robot's path as a thin line;
    final positions: arrived green dots, dead robots red crosses, still flying blue dots.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Polygon, Rectangle

    xmin, ymin, xmax, ymax = scenario.bounds
    reach = 2.0 * np.hypot(xmax - xmin, ymax - ymin)  # a strip longer than the arena, clipped by the axes
    for ch in scenario.flows:  # flow channels: pale blue strips, an arrow along the flow
        px, py, ux, uy, half, speed = ch.params
        along, across = np.array([ux, uy]), np.array([-uy, ux])
        centre = np.array([px, py])
        ax.add_patch(Polygon([centre + s * reach * along + t * half * across for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))],
                             closed=True, facecolor="#d6e8f8", edgecolor="none", zorder=0))
        ax.annotate("", xy=centre + 4 * along, xytext=centre - 4 * along,
                    arrowprops=dict(arrowstyle="->", color="tab:blue", lw=1.0))
        ax.text(*(centre + 5 * along + 1.5 * across), f"{speed:g} m/s", fontsize=6, color="tab:blue")
    for poly in scenario.obstacles:
        ax.add_patch(Polygon(poly, closed=True, facecolor="0.6", edgecolor="0.35", linewidth=0.5))
    lo, hi = scenario.start_low, scenario.start_high
    ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, linestyle="--", edgecolor="tab:blue", linewidth=0.7))
    ax.add_patch(Circle(scenario.target, scenario.target_radius, facecolor="#c8f0c8", edgecolor="tab:green"))
    paths = np.stack([step[0][b] for step in trajectory], axis=1)  # (N, T, 2)
    _, alive, arrived = trajectory[-1]
    alive, arrived = alive[b], arrived[b]
    ax.add_collection(LineCollection(paths, colors="tab:blue", linewidths=0.5, alpha=0.35))
    end = paths[:, -1]
    flying = alive & ~arrived
    ax.scatter(*end[arrived].T, s=6, c="tab:green", label=f"arrived {int(arrived.sum())}", zorder=3)
    ax.scatter(*end[~alive].T, s=14, c="tab:red", marker="x", linewidths=0.8,
               label=f"dead {int((~alive).sum())}", zorder=3)
    if flying.any():
        ax.scatter(*end[flying].T, s=6, c="tab:blue", label=f"flying {int(flying.sum())}", zorder=3)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=6, markerscale=1.5, framealpha=0.8)
    ax.tick_params(labelsize=6)


def plot_trace_panels(ev, titles: Sequence[str], suptitle: str, path: Path, shape: tuple[int, int],
                      figsize: tuple[float, float], dpi: int = 110) -> None:
    """One :func:`draw_traces` panel per episode of a recorded evaluation ``ev`` (row by row,
    ``titles[b]`` over episode b), on a ``shape`` grid, saved to ``path`` (atomically)."""
    import matplotlib.pyplot as plt

    from flock_envs.fileio import atomic_savefig

    fig, axes = plt.subplots(*shape, figsize=figsize, squeeze=False)
    for b, (ax, title) in enumerate(zip(axes.flat, titles)):
        draw_traces(ax, ev.layout(b), ev.trajectory, b=b, title=title)
    fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=dpi)
    finally:
        plt.close(fig)


def plot_traces(results: Sequence[SizeResult], path: Path) -> None:
    """Fig. 3: rows BREAM / BRIAN, one column per size, traces of the first held-out seed."""
    import matplotlib.pyplot as plt

    from flock_envs.fileio import atomic_savefig

    fig, axes = plt.subplots(2, len(results), figsize=(4.6 * len(results), 4.4), squeeze=False)
    for j, r in enumerate(results):
        seed = r.traces.seeds[0]
        for i, model in enumerate(MODELS):
            fit = r.traces.per_seed["fitness"][i, 0]
            draw_traces(axes[i, j], r.traces.layout(i), r.traces.trajectory, b=i,
                        title=f"({chr(ord('a') + 2 * j + i)}) {model}, {r.n_agents} robots, "
                              f"seed {seed}: F = {fit:.3g}")
    fig.suptitle("Fig. 3: traces of BREAM and BRIAN swarms", fontsize=11)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=130)
    finally:
        plt.close(fig)


def plot_uniformity(results: Sequence[SizeResult], path: Path) -> None:
    """Fig. 4: gamma_t (mean distance to the flock centroid) through time, both models.

    Thin lines: each seed while its flock has robots in it; bold: the mean over the
    seeds still flying at that time.
    """
    import matplotlib.pyplot as plt

    from flock_envs.fileio import atomic_savefig

    fig, axes = plt.subplots(1, len(results), figsize=(4.6 * len(results), 3.2), squeeze=False, sharey=True)
    colours = {"BREAM": "tab:red", "BRIAN": "tab:blue"}
    for j, r in enumerate(results):
        ax = axes[0, j]
        series, S = r.evaluation.series, len(r.evaluation.seeds)
        t = np.arange(series.length) * r.evaluation.config.dt
        gamma = np.where(series.n_active > 0, series.gamma, np.nan)  # (2S, T+1), row p * S + s
        for i, model in enumerate(MODELS):
            g = gamma[i * S:(i + 1) * S]
            ax.plot(t, g.T, color=colours[model], linewidth=0.4, alpha=0.25)
            flying = np.isfinite(g).any(axis=0)
            mean = np.full(t.shape, np.nan)
            mean[flying] = np.nanmean(g[:, flying], axis=0)
            u = r.evaluation.metrics["uniformity"][i]
            ax.plot(t, mean, color=colours[model], linewidth=1.6, label=f"{model} (U = {u:.3g} m²)")
        ax.set_title(f"{r.n_agents} robots", fontsize=9)
        ax.set_xlabel("time (s)", fontsize=8)
        ax.legend(fontsize=7)
        ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("γ_t: mean distance to centroid (m)", fontsize=8)
    fig.suptitle("Fig. 4: flock spread γ_t through time (uniformity U = its variance)", fontsize=10)
    fig.tight_layout()
    try:
        atomic_savefig(fig, path, dpi=130)
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------------- driver
def reproduce(out_dir: str | Path, *, sizes: Sequence[int] = PAPER_SIZES, seeds: Sequence[int] | None = None,
              scenario: str = "tunnel", brian_dir: str | Path | None = None, optimize: bool = False,
              method: str = SHIPPED_METHOD, generations: int | Mapping[Any, int] | None = None,
              population: int | None = None, ga_seed: int = 0, generalist: bool = True,
              unseen_sizes: Sequence[int] = UNSEEN_SIZES, figures: bool = True,
              progress: bool = True, **config: Any) -> Reproduction:
    """Evaluate BREAM and BRIAN at each size on held-out seeds and write Table I and the figures.

    Args:
        out_dir: folder for ``table.md``, ``table.csv``, ``changes.csv``, ``results.json``
            and the figures (created if missing).
        sizes: swarm sizes (Table I: 20, 60, 100).
        seeds: held-out start-layout seeds (default: ``results.HELD_OUT_SEEDS``, 30 layouts).
        scenario: scenario name.
        brian_dir: take BRIAN from ``brian_n<N>.json`` / ``brian_mixed.json`` or
            ``n<N>/best_rules.json`` / ``mixed/best_rules.json`` in this folder instead of the
            shipped rules.
        optimize: tune BRIAN first (per size into ``out_dir/n<N>``, the generalist into
            ``out_dir/mixed``; see :func:`optimize_brian`) and use the results.
        method, generations, population, ga_seed: the tuning when ``optimize``.
        generalist: also compare the generalist BRIAN (one rule set for all sizes) with BREAM
            at ``sizes`` and at ``unseen_sizes``.
        figures: write Figs. 3 and 4.
        progress: show tqdm progress bars.
        **config: :class:`~flock_envs.params.SimConfig` keywords (``time_limit``, ``dt``, ...).

    Returns:
        The :class:`Reproduction` (results per size and the paths written).
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    cfg = SimConfig.from_kwargs(**config)  # reject unknown keys before any work
    sizes = tuple(sizes)
    if not sizes:
        raise ValueError("sizes must name at least one swarm size")
    if seeds is not None and hasattr(seeds, "__len__"):
        check_seed_count(len(seeds), sizes, **config)  # before a huge range is listed
    seeds = HELD_OUT_SEEDS if seeds is None else tuple(seeds)
    check_seed_count(len(seeds), sizes, **config)
    trained_on = [s for s in seeds if s >= TRAIN_SEED_LOW]
    if trained_on:
        raise ValueError(f"held-out seeds must be below {TRAIN_SEED_LOW} (tuners train on the seeds above), "
                         f"got {trained_on[:5]}")
    if optimize and brian_dir is not None:
        raise ValueError("give either optimize=True or brian_dir, not both")
    generalist = generalist and len(sizes) > 1
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if optimize:
        rules = optimize_brian(sizes, out, method=method, generations=generations, population=population,
                               seed=ga_seed, scenario=scenario, generalist=generalist, progress=progress, **config)
    else:
        rules = load_brian(sizes, brian_dir, generalist=generalist)
    rng = np.random.default_rng(0)  # the bootstrap / permutation draws, fixed for a reproducible table
    results, general = [], []
    jobs = [(n, n) for n in sizes]
    if generalist:
        jobs += [(GENERALIST, n) for n in (*sizes, *[m for m in unseen_sizes if m not in sizes])]
    bar = tqdm(jobs, desc="BREAM vs BRIAN", unit="size", disable=not progress)
    for key, n in bar:
        bar.set_postfix_str(f"n={n}")
        r = compare_size(n, *rules[key], seeds, scenario=scenario, rng=rng, **config)
        (general if key == GENERALIST else results).append(r)
        c = r.comparison["fitness"]
        bar.set_postfix_str(f"n={n} F BREAM {c.bream_mean:.3g} BRIAN {c.brian_mean:.3g}")
    bar.close()
    files = {"table.md": out / "table.md", "table.csv": out / "table.csv", "changes.csv": out / "changes.csv",
             "results.json": out / "results.json"}
    if figures:
        files["fig3_traces.png"] = out / "fig3_traces.png"
        files["fig4_uniformity.png"] = out / "fig4_uniformity.png"
        plot_traces(results, files["fig3_traces.png"])
        plot_uniformity(results, files["fig4_uniformity.png"])
    rep = Reproduction(results=results, generalist=general, seeds=seeds, scenario=scenario, config=cfg,
                       files=files, seconds=time.perf_counter() - start)
    atomic_write_text(files["table.md"], report_markdown(rep))
    atomic_write_text(files["table.csv"], table_csv(results))
    atomic_write_text(files["changes.csv"], changes_csv(results))
    atomic_write_text(files["results.json"], json.dumps(to_jsonable(results_document(rep)), indent=1) + "\n")
    return rep
