"""The one tuning loop: a user's strategy and every built-in method, SIGKILLed midway and resumed.

Each run is tiny (a few robots, short episodes, a handful of rounds); what is checked is the
mechanism: the resumed run ends with the same ``best_rules.json`` and history as an
uninterrupted one, bit for bit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import optimizers
from optimizers.cli import main
from optimizers.results import HISTORY_FILE, History

from conftest import ROOT, kill_after_lines, kill_then_resume

SIM = {"time_limit": 20.0}


class NudgeSearch:
    """A user's strategy: a Gaussian cloud around the best candidate told so far."""

    def __init__(self, dim, bounds, rng, *, population, x0, spread=0.1):
        self.rng, self.population, self.spread = rng, population, spread
        self.lower, self.upper = np.asarray(bounds)[:, 0], np.asarray(bounds)[:, 1]
        self.centre, self.best = np.asarray(x0, dtype=float), np.inf

    def ask(self):
        X = self.centre + self.rng.normal(0.0, self.spread, size=(self.population, len(self.centre)))
        return np.clip(X, self.lower, self.upper)

    def tell(self, candidates, scores):
        k = int(np.argmin(scores))
        if scores[k] < self.best:
            self.best, self.centre = float(scores[k]), np.asarray(candidates[k], dtype=float)


optimizers.register_tuner("nudge", NudgeSearch, description="a test's own strategy", replace=True)
NUDGE = dict(generations=6, population=6, eval_seeds=2, final_seeds=2, sizes=(6,), sim=SIM, seed=5)


def _comparable_rules(out: Path) -> dict:
    doc = json.loads((out / "best_rules.json").read_text())
    meta = {k: v for k, v in doc["meta"].items() if k not in ("command", "resumed_with", "versions")}
    return {**doc, "meta": meta}


def _comparable_history(out: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "elapsed_s")} for r in History(out / HISTORY_FILE).read()]


def test_a_users_strategy_runs_through_the_loop_and_resumes_after_sigkill(tmp_path):
    killed = tmp_path / "killed"
    kill_after_lines([sys.executable, __file__, str(killed)], killed, after_lines=2)
    assert json.loads((killed / "run.json").read_text())["method"] == "nudge"
    resumed = optimizers.tune("nudge", killed, resume=True, progress=False)
    reference = optimizers.tune("nudge", tmp_path / "reference", progress=False, **NUDGE)
    np.testing.assert_array_equal(resumed.best_weights, reference.best_weights)
    assert _comparable_rules(killed) == _comparable_rules(tmp_path / "reference")
    assert _comparable_history(killed) == _comparable_history(tmp_path / "reference")
    assert [r["generation"] for r in resumed.history] == list(range(6))
    assert (killed / "report.md").read_text().startswith("# Tuning report (nudge")
    assert json.loads((killed / "best_rules.json").read_text())["name"] == "nudge_n6"  # named after its run
    with pytest.raises(ValueError, match="holds a nudge run, not cma"):
        optimizers.tune("cma", killed, resume=True, progress=False)


def test_registry_refuses_bad_registrations_and_lists_the_methods():
    with pytest.raises(ValueError, match="already registered"):
        optimizers.register_tuner("nudge", lambda dim, bounds, rng: None)
    with pytest.raises(ValueError, match="tuner name"):
        optimizers.register_tuner("no spaces", NudgeSearch)
    with pytest.raises(ValueError, match="unknown default"):
        optimizers.register_tuner("other", NudgeSearch, defaults={"populaton": 3})
    with pytest.raises(ValueError, match="unknown method 'nope'; registered: ga, nsga2, cma, ars, ppo, sac, random"):
        optimizers.tune("nope", "x")
    help_text = subprocess.run([sys.executable, "-m", "optimizers.cli", "optimize", "--help"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout
    flat = " ".join(help_text.split())
    for method in ("ga", "nsga2", "cma", "ars", "ppo", "sac", "random"):
        assert method in help_text
    assert "NSGA-II" in flat.split("--resume DIR")[-1].split("--generations")[0]  # the --resume help
    # --objective: every method takes it, and its help says so
    assert "for every method (ga, nsga2, cma, ars, ppo, sac, random" in flat


def test_the_final_selection_and_held_out_flights_show_as_progress(tmp_path, capsys):
    optimizers.tune("nudge", tmp_path / "run", progress=True, **{**NUDGE, "generations": 1})
    err = capsys.readouterr().err
    assert "final selection and held-out flights" in err and "held-out n=6 done" in err
    assert err.rindex("final selection") > err.rindex("nudge tunnel n=6")  # after the tuning bar


def test_the_optimize_summary_names_the_method(tmp_path, capsys):
    assert main(["optimize", "--method", "nsga2", "--sizes", "5", "--generations", "1", "--population", "4",
                 "--eval-seeds", "1", "--final-seeds", "0", "--time-limit", "10", "--no-progress",
                 "--out", str(tmp_path / "n")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("method nsga2 (PyGAD NSGA-II") and "outputs in" in out


def test_a_strategy_that_leaves_the_bounds_or_takes_a_wrong_option_is_refused_before_any_write(tmp_path):
    class Wild(NudgeSearch):
        def ask(self):
            return np.full((2, 20), 1.5)

    optimizers.register_tuner("wild", Wild, replace=True)
    with pytest.raises(ValueError, match=r"tuner 'wild', round 0: population\[0\] .* = 1\.5 is outside"):
        optimizers.tune("wild", tmp_path / "w", progress=False, **NUDGE)
    with pytest.raises(ValueError, match="--method nudge: .*unexpected keyword argument 'sprd'"):
        optimizers.tune("nudge", tmp_path / "n", progress=False, sprd=0.2, **NUDGE)
    assert not (tmp_path / "n").exists()


FLAGS = ["--sizes", "6", "--generations", "5", "--eval-seeds", "2", "--final-seeds", "2", "--time-limit", "20",
         "--seed", "4", "--no-progress"]
METHODS = {"ga": ["--population", "6"], "nsga2": ["--population", "6"], "cma": ["--population", "5"],
           "random": ["--population", "5"], "ars": ["--population", "4"], "ppo": ["--population", "4"],
           "sac": ["--population", "4"]}


@pytest.mark.parametrize("method", list(METHODS))
def test_every_builtin_method_resumes_after_sigkill_to_the_uninterrupted_result(method, tmp_path):
    if method in ("ars", "ppo", "sac"):
        pytest.importorskip("sb3_contrib")
    if method == "cma":
        pytest.importorskip("cma")
    flags = ["--method", method, *METHODS[method], *FLAGS]
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    done = kill_then_resume(flags, killed, after_lines=2)
    assert f"method {method}" in done.stdout
    assert main(["optimize", *flags, "--out", str(reference)]) == 0
    assert _comparable_rules(killed) == _comparable_rules(reference)
    assert _comparable_history(killed) == _comparable_history(reference)
    assert "resumed_with" in json.loads((killed / "best_rules.json").read_text())["meta"]


if __name__ == "__main__":  # the killed run of the user's-strategy test: registered here, in this module
    optimizers.tune("nudge", sys.argv[1], progress=False, **NUDGE)


@pytest.mark.parametrize("method", ["cma", "ars"])
def test_results_do_not_depend_on_thread_counts(method, tmp_path):
    """numba's, OpenMP's and BLAS's thread counts (1 vs 2) change nothing but the wall times."""
    if method == "ars":
        pytest.importorskip("sb3_contrib")
    else:
        pytest.importorskip("cma")
    outs = []
    for threads in ("1", "2"):
        out = tmp_path / f"t{threads}"
        env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": threads, "OMP_NUM_THREADS": threads,
               "OPENBLAS_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
        subprocess.run([sys.executable, "-m", "optimizers.cli", "optimize", "--method", method, "--sizes", "6",
                        "--generations", "3", "--population", "4", "--eval-seeds", "3", "--final-seeds", "2",
                        "--time-limit", "10", "--seed", "2", "--no-progress", "--out", str(out)],
                       cwd=ROOT, env=env, check=True, capture_output=True, timeout=300)
        outs.append(out)
    assert _comparable_rules(outs[0]) == _comparable_rules(outs[1])
    assert _comparable_history(outs[0]) == _comparable_history(outs[1])
    report = [(o / "report.md").read_text().replace(str(o), "OUT") for o in outs]
    assert report[0] == report[1]
