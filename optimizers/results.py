"""The output of a tuning run, shared by every tuner (the GA, the SB3 tuners).

A run directory holds::

    best_rules.json   the best 20 weights, named by rule and term (flock_envs rules format),
                      with provenance in "meta": command, seed, package version, config,
                      best fitness, held-out fitness
    history.jsonl     one JSON object per generation / iteration, appended and fsync'ed
    report.md         best rules vs BREAM on the held-out seeds (mean +- sd per metric)

plus each tuner's checkpoint files. Seeds: tuners draw their training seeds from
:func:`training_seeds` (all >= :data:`TRAIN_SEED_LOW`), so the :data:`HELD_OUT_SEEDS`
used by the report are never seen during optimisation.
"""

from __future__ import annotations


import json
import os
import shlex
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from tqdm.auto import tqdm

import flock_envs
from flock_envs.fileio import atomic_write_text  # noqa: F401 -- re-exported for the tuners
from flock_envs import BREAM, METRIC_NAMES, evaluate
from flock_envs.params import WEIGHT_NAMES
from flock_envs.models import get_rule_model
from flock_envs.rulesets import load_rules, save_rules
from flock_envs.scenarios import scenario_label

from .stats import HIGHER_IS_BETTER, Comparison, paired_comparison  # noqa: F401

#: Start-layout seeds of the final comparison; never used while optimising.
HELD_OUT_SEEDS: tuple[int, ...] = tuple(range(1000, 1030))
#: Training seeds are drawn from [TRAIN_SEED_LOW, TRAIN_SEED_HIGH), disjoint from HELD_OUT_SEEDS.
TRAIN_SEED_LOW = 10_000
TRAIN_SEED_HIGH = 2**31 - 1

#: How to install the sb3 extra without pulling a multi-GB CUDA build of torch (for the
#: errors of every module that needs Stable-Baselines3; importable without it).
SB3_INSTALL_HINT = ("install it with: pip install torch==2.13.0 && pip install \"flock-envs[sb3]\" "
                    "(torch first, CPU build; where that pin is not available: "
                    "pip install torch --index-url https://download.pytorch.org/whl/cpu)")

BEST_RULES_FILE = "best_rules.json"
HISTORY_FILE = "history.jsonl"
REPORT_FILE = "report.md"


def training_seeds(run_seed: int, generation: int, count: int) -> tuple[int, ...]:
    """The ``count`` distinct start-layout seeds of one generation of run ``run_seed``.

    Generation ``g`` uses child ``g`` of the run's ``SeedSequence(run_seed)`` (the
    sequence ``SeedSequence(run_seed).spawn(g + 1)[g]`` would give): fresh seeds every
    generation, yet a pure function of ``(run_seed, generation)``, so a resumed run
    meets exactly the seeds the uninterrupted one met.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    rng = np.random.default_rng(np.random.SeedSequence(run_seed, spawn_key=(generation,)))
    draws = rng.choice(TRAIN_SEED_HIGH - TRAIN_SEED_LOW, size=count, replace=False)
    return tuple(int(s) + TRAIN_SEED_LOW for s in draws)


def command_line(argv: Sequence[str] | None = None, *, prog: str | None = None) -> str:
    """The command that is running, shell-quoted; ``prog`` replaces ``argv[0]``'s name."""
    argv = list(sys.argv if argv is None else argv)
    return shlex.join([prog or (Path(argv[0]).name if argv else "python"), *argv[1:]])




def read_json(path: str | os.PathLike, *, what: str) -> dict[str, Any]:
    """Read a JSON object; a missing, unreadable or malformed file -> ValueError naming it."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no {what} file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: {what} is corrupt (not valid JSON: {exc})") from None
    except RecursionError:
        raise ValueError(f"{path}: {what} is corrupt (JSON nested too deeply)") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: {what} must hold a JSON object, got {type(doc).__name__}")
    return doc


def to_jsonable(value: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain JSON types (recursively)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


class History:
    """An append-only JSONL log, one record per generation.

    Each :meth:`append` writes one line and fsyncs it, so a killed run loses at most
    the line being written; :meth:`read` drops such a torn last line.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def append(self, record: Mapping[str, Any]) -> None:
        line = json.dumps(to_jsonable(record), allow_nan=False) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # never through a symbolic link (a planted link would send the history elsewhere)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        with os.fdopen(fd, "a") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())

    def read(self) -> list[dict[str, Any]]:
        """All complete records; a malformed line other than a torn last one -> ValueError.

        Every record must be a JSON object with an int ``"generation"`` >= 0; the error
        names the file and the line.
        """
        if not self.path.exists():
            return []
        try:
            text = self.path.read_text()
        except UnicodeDecodeError:
            raise ValueError(f"{self.path}: history is corrupt (not UTF-8 text)") from None
        lines = text.split("\n")
        records = []
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                torn = number == len(lines) and not text.endswith("\n")
                if torn:  # the write a kill interrupted
                    break
                raise ValueError(f"{self.path}: line {number} is not valid JSON ({exc.msg})") from None
            except (RecursionError, ValueError):  # nested too deeply; an int beyond the digit limit
                raise ValueError(f"{self.path}: line {number} is not a history record (unreadable JSON)") from None
            if not isinstance(record, dict):
                raise ValueError(f"{self.path}: line {number} is not a history record "
                                 f"(a JSON {type(record).__name__}, not an object)")
            generation = record.get("generation")
            if isinstance(generation, bool) or not isinstance(generation, int) or generation < 0:
                what = "has no 'generation'" if "generation" not in record else \
                    f"has 'generation' = {json.dumps(generation)[:40]} (must be an int >= 0)"
                raise ValueError(f"{self.path}: line {number} {what}")
            records.append(record)
        return records

    def truncate(self, last_generation: int) -> list[dict[str, Any]]:
        """Keep the records with ``generation <= last_generation`` (atomic rewrite).

        A run killed between appending a generation's line and checkpointing it
        wrote a line its checkpoint does not cover; the resumed run writes it again.
        """
        keep = [r for r in self.read() if r["generation"] <= last_generation]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in keep))
        return keep


def progress_bar(total: int, *, initial: int = 0, desc: str, enabled: bool = True) -> tqdm:
    """The progress display every tuner uses; update it with :func:`progress_postfix`."""
    return tqdm(total=total, initial=initial, desc=desc, unit="gen", disable=not enabled,
                dynamic_ncols=True)


def progress_postfix(bar: tqdm, generation: int, best: float, mean: float) -> None:
    bar.set_postfix_str(f"gen={generation} best={best:.4g} mean={mean:.4g}", refresh=True)


# --------------------------------------------------------------------------- comparison

def held_out_comparison(weights: Mapping[str, Any], *, n_agents: int, scenario: Any,
                        config: Mapping[str, Any] | None = None,
                        seeds: Iterable[int] = HELD_OUT_SEEDS, fitness: Any = None,
                        model: Any = None) -> dict[str, dict[str, np.ndarray]]:
    """Fly each labelled vector of ``model`` on the held-out seeds, all in one batch.

    A 20-vector (BREAM) beside the vectors of a model with own parameters flies as that model
    with its parameters at their defaults (the paper's model, bit for bit, for the shipped ones).

    Returns:
        ``{label: {metric: (S,) per-seed values}}``.
    """
    m = get_rule_model(model)
    labels = list(weights)
    stack = np.vstack([m.embed(weights[k])[0] if not m.is_paper and np.size(weights[k]) == len(WEIGHT_NAMES)
                       else m.validate(weights[k], name=k)[0] for k in labels])
    ev = evaluate(stack, model=m, scenario=scenario, n_agents=n_agents, seeds=list(seeds), fitness=fitness,
                  **dict(config or {}))
    return {label: {k: v[i] for k, v in ev.per_seed.items()} for i, label in enumerate(labels)}


def _sd(values: np.ndarray) -> float:
    """Sample standard deviation over seeds (0 for a single seed)."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def _fmt_change(c: Comparison) -> str:
    """Relative change with its interval and verdict; the absolute change where BREAM's mean is 0."""
    mark = {"better": "✓", "better, n.s.": "(✓)", "worse": "✗", "worse, n.s.": "(✗)", "equal": "="}[c.verdict]
    if c.bream_mean == 0:
        return f"{c.brian_mean - c.bream_mean:+.3g} (abs.) {mark}"
    return f"{100 * c.change:+.1f} % [{100 * c.ci_low:+.1f}, {100 * c.ci_high:+.1f}] {mark}"


#: Metrics where larger is better (every other one: smaller is better).
def comparison_table(per_seed: Mapping[str, Mapping[str, np.ndarray]], *, baseline: str,
                     metrics: Sequence[str] = METRIC_NAMES, rng: np.random.Generator | None = None) -> str:
    """Markdown: one row per metric, ``mean ± sd`` per label, paired change vs ``baseline``.

    The change is ``mean / mean(baseline) - 1`` with a paired-bootstrap 95 % interval and
    the verdict of a paired sign-flip test (✓/✗ p < 0.05, (✓)/(✗) not significant), oriented
    by :data:`HIGHER_IS_BETTER` (a higher arrival rate is a ✓).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    labels = list(per_seed)
    others = [lb for lb in labels if lb != baseline]
    head = "| metric | " + " | ".join(labels) + " | " + " | ".join(f"{lb} vs {baseline}" for lb in others) + " |"
    lines = [head, "|---" * (1 + len(labels) + len(others)) + "|"]
    for m in metrics:
        cells = [f"{np.mean(per_seed[lb][m]):.4g} ± {_sd(per_seed[lb][m]):.2g}" for lb in labels]
        changes = [_fmt_change(paired_comparison(per_seed[baseline][m], per_seed[lb][m], rng=rng, metric=m))
                   for lb in others]
        lines.append(f"| {m} | " + " | ".join(cells) + " | " + " | ".join(changes) + " |")
    return "\n".join(lines)


def write_report(out_dir: str | os.PathLike, best_weights: Any, *, n_agents: int | Sequence[int], scenario: Any,
                 config: Mapping[str, Any] | None, method: str, run_config: Mapping[str, Any] | None = None,
                 best_fitness: float | None = None, command: str | None = None,
                 seeds: Sequence[int] = HELD_OUT_SEEDS, fitness: Any = None,
                 objective: str | None = None, on_size: Any = None, model: Any = None) -> dict[str, Any]:
    """Compare the best rules with BREAM on held-out seeds, paired, at every size; write ``report.md``.

    Args:
        out_dir: the run directory.
        best_weights: the tuned 20-vector.
        n_agents: the run's swarm size, or its sizes (a table per size).
        scenario, config, fitness: the episode setting of the run (``config`` are
            SimConfig keyword arguments).
        method: tuner name shown in the report ("ga", "cma", "ars", ...).
        run_config: the tuner's configuration, listed in the report.
        best_fitness: the run's best training score (its objective on the selection seeds).
        command: the command line that produced the run.
        seeds: held-out seeds (default :data:`HELD_OUT_SEEDS`, 30 layouts).
        objective: the objective's name, shown in the report.
        on_size: called with each size once its held-out flights are done (progress).

    Returns:
        ``{"seeds", "fitness", "bream_fitness", "metrics", "bream_metrics", "sizes"}``: the
        top-level values are means over the sizes, ``sizes[str(n)]`` holds each size's
        seed means and per-metric paired comparison.
    """
    sizes = [int(n_agents)] if isinstance(n_agents, (int, np.integer)) else [int(n) for n in n_agents]
    seeds = list(seeds)
    label = f"best ({method})"
    rng = np.random.default_rng(0)
    vec = get_rule_model(model).validate(best_weights)[0]
    summary: dict[str, Any] = {"seeds": seeds, "sizes": {}}
    tables = []
    for n in sizes:
        per_seed = held_out_comparison({"BREAM": BREAM, label: vec}, n_agents=n, scenario=scenario,
                                       config=config, seeds=seeds, fitness=fitness, model=model)
        comp = {m: paired_comparison(per_seed["BREAM"][m], per_seed[label][m], rng=np.random.default_rng(0),
                                     metric=m) for m in (*METRIC_NAMES, "arrival_rate")}
        summary["sizes"][str(n)] = {
            "fitness": float(np.mean(per_seed[label]["fitness"])),
            "bream_fitness": float(np.mean(per_seed["BREAM"]["fitness"])),
            "metrics": {k: float(np.mean(v)) for k, v in per_seed[label].items()},
            "bream_metrics": {k: float(np.mean(v)) for k, v in per_seed["BREAM"].items()},
            "comparison": {m: asdict(c) for m, c in comp.items()},
            "beats_bream_on": [m for m in METRIC_NAMES if comp[m].brian_mean < comp[m].bream_mean],
        }
        tables += [f"## {n} robots: held-out metrics (mean ± sd over {len(seeds)} layouts)", "",
                   comparison_table(per_seed, baseline="BREAM", metrics=(*METRIC_NAMES, "arrival_rate"), rng=rng),
                   ""]
        if on_size is not None:
            on_size(n)
    per_size = summary["sizes"].values()
    summary["fitness"] = float(np.mean([v["fitness"] for v in per_size]))
    summary["bream_fitness"] = float(np.mean([v["bream_fitness"] for v in per_size]))
    summary["metrics"] = {k: float(np.mean([v["metrics"][k] for v in per_size])) for k in METRIC_NAMES}
    summary["bream_metrics"] = {k: float(np.mean([v["bream_metrics"][k] for v in per_size])) for k in METRIC_NAMES}
    size_text = ", ".join(map(str, sizes))
    where = scenario_label(scenario)
    lines = [f"# Tuning report ({method}, {where}, {size_text} robots)", ""]
    for n in sizes:
        s = summary["sizes"][str(n)]
        wins = s["beats_bream_on"]
        missing = [m for m in METRIC_NAMES if m not in wins]
        verdict = ("beat BREAM on all six metrics" if not missing else
                   f"beat BREAM on {len(wins)} of 6 metrics; NOT on {', '.join(missing)}")
        lines.append(f"- {n} robots: the best rules {verdict} (means over the {len(seeds)} held-out layouts "
                     f"{seeds[0]}..{seeds[-1]}, never used in tuning or selection); fitness "
                     f"{s['fitness']:.4g} vs {s['bream_fitness']:.4g} (smaller is better).")
    lines.append("")
    if best_fitness is not None:
        what = f"objective `{objective}`" if objective else "fitness"
        lines += [f"Best training score ({what} on the layouts that selected it): {best_fitness:.4g}", ""]
    lines += tables
    lines += ["Change: mean / mean(BREAM) − 1 with a paired-bootstrap 95 % interval; ✓ / ✗ better / worse "
              "by a paired sign-flip test (p < 0.05), (✓) / (✗) not significant.", "",
              "## Best weights", "", "| weight | value |", "|---|---|"]
    lines += [f"| {name} | {vec[i]:.6f} |" for i, name in enumerate(WEIGHT_NAMES)]
    lines += ["", "## Setting", "", f"- scenario: {where}", f"- robots: {size_text}",
              f"- simulation config overrides: {json.dumps(dict(config or {}))}"]
    if objective is not None:
        lines.append(f"- objective: {objective}")
    if run_config is not None:
        lines.append(f"- {method} config: `{json.dumps(to_jsonable(run_config))}`")
    if command is not None:
        lines.append(f"- command: `{command}`")
    lines.append(f"- flock_envs {flock_envs.__version__}")
    atomic_write_text(Path(out_dir) / REPORT_FILE, "\n".join(lines) + "\n")
    return summary


def write_best_rules(out_dir: str | os.PathLike, weights: Any, meta: Mapping[str, Any], *,
                     name: str, model: Any = None, config: Any = None) -> Path:
    """Write ``best_rules.json`` (atomic): the vector of ``model`` and the controller settings of
    ``config`` (the run's SimConfig) it was tuned with; ``meta`` gets the package version added."""
    full = {"flock_envs_version": flock_envs.__version__, **to_jsonable(dict(meta))}
    return save_rules(Path(out_dir) / BEST_RULES_FILE, weights, name=name, meta=full, model=model, config=config)


@dataclass
class RunResults:
    """What :func:`load_results` reads back from a run directory."""

    out_dir: Path
    best_weights: np.ndarray  # (20,)
    meta: dict[str, Any]
    history: list[dict[str, Any]]
    report: str | None

    @property
    def best_fitness(self) -> float | None:
        return self.meta.get("best_fitness")


def load_results(out_dir: str | os.PathLike) -> RunResults:
    """Read a finished run: best rules (validated), history and report."""
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"{out}: no such run directory")
    vec, meta = load_rules(out / BEST_RULES_FILE)
    report = out / REPORT_FILE
    return RunResults(out_dir=out, best_weights=vec, meta=meta, history=History(out / HISTORY_FILE).read(),
                      report=report.read_text() if report.exists() else None)
