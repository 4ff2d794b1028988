"""scripts/robustness.py end to end: a --quick sweep in a subprocess, its files and their rows."""

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from flock_envs import brian, save_rules
from flock_envs.params import ROBOTSIM_LIKE

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "robustness.py"


def _run(args, timeout=600):  # generous: a cold numba cache compiles the kernels first
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "NUMBA_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], env=env, cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def _module():
    spec = importlib.util.spec_from_file_location("robustness", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["robustness"] = module  # its dataclass looks its module up
    spec.loader.exec_module(module)
    return module


def test_levels_of_the_sweep():
    rob = _module()
    conds = rob.conditions(["comm_delay", "latency", "comm_range", "wind_speed", "all"], (0.0, 0.5, 1.0, 2.0),
                           (0.0, 16.0, 8.0))
    levels = {}
    for c in conds:
        levels.setdefault(c.option, []).append(c.level)
    assert levels == {"comm_delay": [0.0, 0.5 * ROBOTSIM_LIKE["comm_delay"], ROBOTSIM_LIKE["comm_delay"],
                                     2 * ROBOTSIM_LIKE["comm_delay"]],
                      "latency": list(rob.LATENCIES),  # off in the preset: by value
                      "comm_range": [0.0, 16.0, 8.0], "wind_speed": [0.0, 0.15, 0.3, 0.6], "all": [0.0, 0.5, 1.0, 2.0]}
    by_key = {c.key: c.config for c in conds}
    assert by_key[("comm_delay", 0.0)] == {} and by_key[("comm_delay", 2.0)] == {"comm_delay": 2.0}
    assert by_key[("latency", 0.5)] == {"latency": 0.5}
    assert by_key[("wind_speed", 0.6)] == {"wind_speed": 0.6, "wind_angle": ROBOTSIM_LIKE["wind_angle"]}
    preset = {k: v for k, v in ROBOTSIM_LIKE.items() if v != 0}
    assert by_key[("all", 1.0)] == preset
    assert by_key[("all", 2.0)]["wind_angle"] == ROBOTSIM_LIKE["wind_angle"]  # the direction is not scaled
    assert by_key[("all", 2.0)]["position_noise"] == 2 * ROBOTSIM_LIKE["position_noise"]
    assert "wind_angle" not in rob.swept_options() and "comm_range" in rob.swept_options()


def test_quick_run_writes_the_figure_and_tables(tmp_path):
    # "robust BRIAN" is given BRIAN's own weights: paired episodes (same layouts, same noise) must then
    # give it exactly BRIAN's values under every condition.
    rules = save_rules(tmp_path / "same.json", brian(), name="same as BRIAN")
    out = tmp_path / "rob"
    proc = _run(["--quick", "--no-progress", "--robust", str(rules), "--robust-without", "comm_delay", "wind_speed",
                 "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    from PIL import Image
    with Image.open(out / "robustness.png") as img:
        assert img.format == "PNG" and img.size[0] > 1000 and img.size[1] > 600

    rob = _module()
    options = [*rob.swept_options(), "all"]
    try:
        import stable_baselines3  # noqa: F401
        models = ["BREAM", "BRIAN", "robust BRIAN", "PPO"]
    except ImportError:
        models = ["BREAM", "BRIAN", "robust BRIAN"]
        assert "PPO skipped" in proc.stdout
    with open(out / "robustness.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    expected = []
    for option in options:
        if option == "all":
            levels = [0.0, 1.0]
        elif option == "comm_range":
            levels = [0.0, 8.0]
        elif option == "latency":  # off in the preset: its own levels
            levels = list(_module().LATENCIES)
        else:
            levels = [0.0, ROBOTSIM_LIKE[option]]
        expected += [(option, level, model) for level in levels for model in models]
    assert [(r["option"], float(r["level"]), r["model"]) for r in rows] == expected
    for r in rows:
        assert int(r["n_seeds"]) == 3
        assert float(r["fitness"]) > 0 and float(r["fitness_ci_low"]) <= float(r["fitness"]) <= float(r["fitness_ci_high"])
        death, arrival = float(r["death_rate"]), float(r["arrival_rate"])
        assert 0 <= death <= 1 and 0 <= arrival <= 1 and death + arrival <= 1 + 1e-12
    ideal = {(r["model"]): r for r in rows if r["option"] == "position_noise" and float(r["level"]) == 0}
    for r in rows:  # level 0 of every option is the one ideal point
        if float(r["level"]) == 0:
            assert r["fitness"] == ideal[r["model"]]["fitness"] and r["death_rate"] == ideal[r["model"]]["death_rate"]

    doc = json.loads((out / "robustness.json").read_text())
    assert doc["seeds"] == [1000, 1001, 1002] and doc["n_agents"] == 5
    conds = {(c["option"], c["level"]): c for c in doc["conditions"]}
    assert conds[("all", 1.0)]["config"] == {k: v for k, v in ROBOTSIM_LIKE.items() if v != 0}
    assert conds[("wind_speed", ROBOTSIM_LIKE["wind_speed"])]["config"]["wind_angle"] == ROBOTSIM_LIKE["wind_angle"]
    # the options reach the simulator: all of them at the preset level change BREAM's episodes
    assert conds[("all", 1.0)]["per_seed"]["BREAM"] != conds[("all", 0.0)]["per_seed"]["BREAM"]
    for c in doc["conditions"]:
        assert c["per_seed"]["robust BRIAN"] == c["per_seed"]["BRIAN"], c["option"]
        assert c["per_seed"]["BREAM"]["fitness"] != c["per_seed"]["BRIAN"]["fitness"]

    robust = (out / "robust.md").read_text()
    assert robust.count("| metric | ") == 3 and "#### Ideal conditions" in robust
    assert "#### ROBOTSIM_LIKE without comm_delay and wind_speed" in robust
    assert robust.count("Robust BRIAN vs BRIAN under") == 3
    assert "significantly better on no metric; significantly worse on no metric" in robust
    md = (out / "robustness.md").read_text()
    assert md.count("| position_noise |") == 2 and "| all | 1x |" in md
    assert proc.stdout.count("| all | 1x |") == 1  # the table is printed at the end

    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    again = _run(["--quick", "--no-progress", "--no-ppo", "--robust", "none", "--out", str(out)])
    assert again.returncode == 2 and "--force" in again.stderr and "robustness.png" in again.stderr
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # nothing was touched


@pytest.mark.parametrize("argv, message", [
    (["--latency", "1"], "the sweep sets the realism options itself"),
    (["--options", "wind_angle"], "unknown option"),
    (["--multipliers", "1", "2"], "must include 0"),
    (["--robust-without", "wind_angle"], "--robust-without: unknown option"),
    (["--robust", "BRIAN=flock_envs/rules/brian_n20.json"], "the label 'BRIAN' is taken"),
])
def test_bad_arguments_are_usage_errors(tmp_path, argv, message):
    proc = _run(["--quick", "--no-ppo", "--out", str(tmp_path / "x"), *argv])
    assert proc.returncode == 2 and message in proc.stderr
    assert not (tmp_path / "x").exists()


def test_quick_tune_runs_the_three_robust_recipes(tmp_path):
    pytest.importorskip("cma")
    out = tmp_path / "tune"
    proc = _run(["--quick", "--tune", "--no-progress", "--no-ppo", "--options", "all", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr[-3000:]
    preset = {k: v for k, v in ROBOTSIM_LIKE.items() if v != 0}
    nolag = {k: v for k, v in preset.items() if k not in ("latency", "comm_delay", "relaxation_time")}
    generalist = [float(v) for v in brian()]  # 5 robots: BRIAN is the generalist
    runs = {}
    for name in ("robust_brian", "robust_brian_nolag", "robust_brian_nolag_vsbrian"):
        assert (out / "tune" / name / "best_rules.json").is_file()
        runs[name] = json.loads((out / "tune" / name / "run.json").read_text())["config"]
    assert runs["robust_brian"]["sim"] == preset and runs["robust_brian"]["options"]["x0"] == "bream"
    assert runs["robust_brian_nolag"]["sim"] == nolag and runs["robust_brian_nolag"]["objective"]["mean_weight"] == 0.3
    vs = runs["robust_brian_nolag_vsbrian"]
    assert vs["sim"] == nolag and vs["options"]["x0"] == generalist and vs["objective"]["reference"] == generalist
    assert vs["objective"]["mean_weight"] == 0.0
    rows = [line.split("|")[1].strip() for line in (out / "robustness.md").read_text().splitlines()
            if line.startswith("| all |")]
    assert len(rows) == 2
    robust = (out / "robust.md").read_text()
    for label in ("Robust BRIAN vs BRIAN under", "Robust BRIAN (no lag) vs BRIAN under",
                  "Robust BRIAN (no lag, vs BRIAN) vs BRIAN under"):
        assert robust.count(label) == 2, label  # ideal and ROBOTSIM_LIKE
