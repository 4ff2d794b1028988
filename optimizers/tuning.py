"""What every tuning method shares: the history line, the final selection, the outputs.

A run of any method (the GA, CMA-ES, ...) is a sequence of generations; generation ``g``
flies its candidates on the fresh training layouts ``training_seeds(seed, g, K)`` at
every size of the run's :class:`~optimizers.evaluators.EpisodeSpec` and scores them
with the spec's objective. Then:

* :func:`generation_record` is the one ``history.jsonl`` line layout (objective and
  fitness of the generation's best, its metrics and weights, the seeds, wall time);
* :func:`select_champion` picks the run's answer: the distinct generation champions are
  flown once more on ``final_seeds`` fresh training layouts (never the held-out ones) and
  the lowest value *of the run's own objective* wins, which limits the winner's curse of
  picking the best of a generation on ``K`` layouts;
* :func:`write_outputs` writes ``report.md`` (the answer vs BREAM on the 30 held-out
  layouts, paired, per size) and ``best_rules.json`` (weights plus provenance).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import results
from .evaluators import BatchResult, EpisodeSpec
from flock_envs.scenarios import scenario_label

from .objectives import describe, objective_from_description
from .results import training_seeds


def config_to_dict(config: Any) -> dict[str, Any]:
    """A method's frozen config dataclass as JSON (its objective described, see :func:`config_from_dict`)."""
    d = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    d["objective"] = describe(config.objective)
    if not isinstance(d["scenario"], str):  # a Scenario or a builder: its label (resume needs it registered)
        d["scenario"] = scenario_label(d["scenario"])
    return results.to_jsonable(d)


def config_from_dict(cls: type, values: Mapping[str, Any], what: str) -> Any:
    """Inverse of :func:`config_to_dict`; unknown keys raise ``ValueError`` naming them."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {what} config key(s) {unknown}; valid keys: {sorted(known)}")
    values = dict(values)
    if isinstance(values.get("objective"), Mapping):
        values["objective"] = objective_from_description(values["objective"])
    for key in ("sizes",):
        if isinstance(values.get(key), list):
            values[key] = tuple(values[key])
    return cls(**values)


#: The files of a run: a new run refuses a folder that holds any of them.
RUN_FILE = "run.json"
RUN_FILES = (RUN_FILE, results.HISTORY_FILE, results.REPORT_FILE, results.BEST_RULES_FILE)


def check_new_run_dir(out: Path) -> None:
    """Refuse an ``--out`` that holds a run's file (a run, or a user's file of that name): nothing is touched."""
    for name in RUN_FILES:
        if (out / name).exists():
            raise ValueError(f"{out} already holds {name} (a run, or a file of yours); resume a run with "
                             f"`gflock optimize --resume {out}` or choose another --out (nothing was touched)")


def read_run(out_dir: Any, *, run_format: str, config_cls: type, what: str) -> tuple[Path, dict[str, Any], Any]:
    """``(folder, run description, config)`` of a run to resume; damage -> an error naming the file.

    Raises:
        FileNotFoundError: ``out_dir`` holds no run.
        ValueError: ``run.json`` is not a ``what`` run of this format, or its config is bad.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such run directory")
    run_path = out / RUN_FILE
    run_info = results.read_json(run_path, what="run description")
    if run_info.get("format") != run_format or not isinstance(run_info.get("config"), dict):
        raise ValueError(f"{run_path}: not a {what} run description")
    try:
        config = config_cls.from_dict(run_info["config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{run_path}: bad config ({exc})") from None
    return out, run_info, config


def generation_record(generation: int, result: BatchResult, weights: np.ndarray, *, wall_s: float,
                      elapsed_s: float, best: int | None = None, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One ``history.jsonl`` line for a generation of ``P`` candidates.

    Args:
        generation: 0-based generation index.
        result: the generation's evaluation (objective, per-size metrics).
        weights: ``(P, 20)`` the candidates, in the order of ``result``.
        wall_s, elapsed_s: seconds for this generation and since the run started.
        best: the candidate the method calls its best (default: lowest objective).
        extra: more fields (e.g. a method's full population for its resume).
    """
    obj = np.asarray(result.objective, dtype=np.float64)
    best = int(np.argmin(obj)) if best is None else int(best)
    return results.to_jsonable({
        "generation": int(generation),
        "best_objective": float(obj[best]),
        "mean_objective": float(obj.mean()),
        "median_objective": float(np.median(obj)),
        "worst_objective": float(obj.max()),
        "best_fitness": float(result.fitness[best]),
        "mean_fitness": float(np.mean(result.fitness)),
        "median_fitness": float(np.median(result.fitness)),
        "worst_fitness": float(np.max(result.fitness)),
        "best_metrics": result.metrics_of(best),
        "best_weights": np.asarray(weights, dtype=np.float64)[best],
        "eval_seeds": [int(s) for s in result.seeds],
        "wall_s": float(wall_s),
        "elapsed_s": float(elapsed_s),
        **dict(extra or {}),
    })


def select_champion(evaluator: Any, history: Sequence[Mapping[str, Any]], *, run_seed: int,
                    final_seeds: int) -> tuple[np.ndarray, float, dict[str, Any]]:
    """The run's answer: the generation champion with the lowest objective on fresh layouts.

    Args:
        evaluator: the run's evaluator (its spec's objective and sizes are used).
        history: the run's records, generations ``0..G``.
        run_seed: the run's seed; the selection flies ``training_seeds(run_seed, G + 1, final_seeds)``.
        final_seeds: layouts of the selection (0: the final generation's best as it is).

    Returns:
        ``(weights, objective value, selection record)``.
    """
    last = history[-1]
    if final_seeds == 0:
        return (np.array(last["best_weights"]), float(last["best_objective"]),
                {"rule": "best of the final generation", "seeds": last["eval_seeds"],
                 "generation": last["generation"]})
    champions: dict[tuple[float, ...], int] = {}
    for record in history:  # first generation in which each distinct champion appeared
        champions.setdefault(tuple(record["best_weights"]), record["generation"])
    weights = np.array(list(champions))
    seeds = training_seeds(run_seed, int(last["generation"]) + 1, final_seeds)
    result = evaluator(weights, seeds)
    k = int(np.argmin(result.objective))
    return weights[k], float(result.objective[k]), {
        "rule": "generation champion with the lowest objective on fresh training layouts",
        "objective": evaluator.spec.objective.name,
        "seeds": list(seeds), "candidates": len(weights),
        "generation": int(list(champions.values())[k]),
        "fitness": float(result.fitness[k]),
        "metrics": result.metrics_of(k)}


def rules_name(spec: EpisodeSpec) -> str:
    """``brian_n20`` / ``brian_n20+60+100`` (tunnel), ``brian_<scenario>_n20`` otherwise (the method is in ``meta``)."""
    sizes = "+".join(map(str, spec.sizes))
    scen = "" if spec.scenario_name == "tunnel" else f"{spec.scenario_name}_"
    return f"brian_{scen}n{sizes}"


def write_outputs(out_dir: str | Path, best: np.ndarray, best_objective: float, *, spec: EpisodeSpec, method: str,
                  run_config: Mapping[str, Any], command: str, meta: Mapping[str, Any]) -> dict[str, Any]:
    """``report.md`` (held-out, paired, per size) and ``best_rules.json``; returns the held-out summary."""
    held = results.write_report(out_dir, best, n_agents=spec.sizes, scenario=spec.scenario, config=spec.config,
                                method=method, run_config=run_config, best_fitness=best_objective,
                                command=command, fitness=spec.fitness, objective=spec.objective.name)
    full = {"method": method, "command": command, "episode": spec.to_dict(), "n_agents": list(spec.sizes),
            "scenario": spec.scenario_name, "config": dict(run_config), "objective": spec.objective.name,
            "best_objective": best_objective, **dict(meta),
            "held_out": {"seeds": held["seeds"], "fitness": held["fitness"], "bream_fitness": held["bream_fitness"],
                         "sizes": {n: {k: v[k] for k in ("fitness", "bream_fitness", "beats_bream_on")}
                                   for n, v in held["sizes"].items()}}}
    results.write_best_rules(out_dir, best, full, name=rules_name(spec))
    return held
