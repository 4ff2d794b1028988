"""The benchmark and BREAM's grid script, end to end."""

import csv
import importlib.util
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

import flock_envs
from flock_envs.rulesets import BREAM_TERMS

ROOT = Path(__file__).resolve().parents[1]


def script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_script_prints_both_loops(capsys):
    bench = script("bench_sim")
    assert bench.main(["--quick", "--repeats", "1", "--sizes", "6", "--batches", "1", "3",
                       "--compare-at", "6", "2", "--big-swarms", "50", "--load", "1", "--cold-start", "none"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("threading layer ") and lines[0].endswith("1 busy competitor process(es)")
    rows = [line.split() for line in lines if line.split()[:1] == ["6"]]
    assert [r[1] for r in rows] == ["1", "3"]
    for r in rows:  # step loop and run loop, each a positive rate
        assert float(r[2].replace(",", "")) > 0 and float(r[5].replace(",", "")) > 0
    assert any("evaluate 32 weight vectors" in line for line in lines)
    assert [line.split()[1] for line in lines if line.startswith("scenario ")] == ["tunnel", "random", "moving"]
    realism = [line for line in lines if line.startswith("realism N=6 B=2")]
    assert len(realism) == 2 and "no deaths" in realism[1] and all("x the time per agent-step" in r for r in realism)
    assert bench.agent_steps_per_second(6, 2, 5, compiled_loop=True) > 0
    big = [line for line in lines if line.startswith("big swarm N=50 B=1, 20 steps")]
    assert len(big) == 1 and "ns per agent-step, peak RSS" in big[0]
    fresh = [line for line in lines if line.startswith("fresh maps N=6 B=2 40 s: paper's map ")]
    assert len(fresh) == 1 and "never-seen random maps" in fresh[0] and fresh[0].endswith("(target <= 1.3)")
    at = lines.index(next(line for line in lines if line.startswith("targets (load ")))
    assert lines[at + 1].startswith("  fresh maps: ") and lines[at + 1].endswith("(target <= 1.3)")


def test_profile_script_prints_every_phase_and_the_roofline(capsys):
    prof = script("profile_sim")
    assert prof.main(["--n", "8", "--batch", "2", "--snapshots", "2", "--repeats", "1", "--steps", "3",
                      "--memory-mb", "8"]) == 0
    out = capsys.readouterr().out
    for phase in ("sort (x-order repair)", "pair terms", "obstacle tests", "line of sight", "act kernel",
                  "collisions", "metrics", "compiled run loop", "roofline (one core): peak"):
        assert phase in out, phase
    assert "x above the roofline bound" in out


def test_bream_grid_script_picks_bream(capsys):
    grid = script("bream_grid")
    combos, fitness, arrival = grid.grid_fitness([20, 60, 100], seeds=3)
    assert combos.shape == (192, 5) and fitness.shape == arrival.shape == (3, 192)
    np.testing.assert_array_equal(combos[grid.bream_choice(combos, fitness)], BREAM_TERMS)
    assert grid.main(["--n-agents", "4", "--seeds", "1", "--top", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| a | b | c | d | e | worst F |") and len(out) == 5
    assert out[-1].startswith("BREAM's criterion")


def test_context_models_script_tiny_run(tmp_path, capsys):
    ctx = script("context_models")
    out = tmp_path / "ctx"
    assert ctx.main(["--sizes", "5", "--lookaheads", "0", "10", "--generations", "2", "--population", "4",
                     "--eval-seeds", "1", "--final-seeds", "2", "--time-limit", "15", "--no-progress",
                     "--out", str(out)]) == 0
    table = (out / "contexts.md").read_text().splitlines()
    assert [r.split("|")[1].strip() for r in table[2:]] == ["BREAM (any)", "r3", "los10"]
    import json
    rows = json.loads((out / "contexts.json").read_text())
    assert [r["blocked_lookahead"] for r in rows] == [0.0, 10.0]
    meta = json.loads((out / "los10_n5" / "best_rules.json").read_text())["meta"]
    assert meta["episode"]["config"]["blocked_lookahead"] == 10.0  # the run flew its context model


def test_generalization_script_tiny_run(tmp_path, capsys):
    gen = script("generalization")
    out = tmp_path / "gen"
    assert gen.main(["--n-agents", "5", "--generations", "2", "--population", "4", "--eval-seeds", "1",
                     "--final-seeds", "2", "--seeds", "3", "--time-limit", "15", "--no-progress", "--out", str(out)]) == 0
    rows = [r.split("|")[1:3] for r in (out / "generalization.md").read_text().splitlines()[2:]]
    assert [(a.strip(), b.strip()) for a, b in rows] == [(s, m) for s in ("tunnel", "random")
                                                         for m in ("BREAM", "BRIAN(tunnel)", "BRIAN(random)")]
    import json
    doc = json.loads((out / "generalization.json").read_text())
    # the random rows flew the random maps: BREAM's held-out fitness differs between the two scenarios
    assert doc["tunnel"]["BREAM"]["fitness"] != doc["random"]["BREAM"]["fitness"]
    meta = json.loads((out / "random_cma" / "best_rules.json").read_text())["meta"]
    assert meta["scenario"] == "random"
    from PIL import Image
    with Image.open(out / "random_traces.png") as img:
        assert img.format == "PNG"

def _vmas_rows(lines):
    return [line.split() for line in lines if line.split()[:1] == ["6"]]


def test_bench_vs_vmas_quick_without_vmas(capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "vmas", None)  # as if VMAS were not installed
    bench = script("bench_vs_vmas")
    assert bench.main(["--quick", "--sizes", "6", "--batches", "1", "--ratio-at", "6", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "pip install vmas" in lines[0]
    rows = _vmas_rows(lines)
    assert [r[1] for r in rows] == ["1", "2"]  # the --ratio-at cell is added
    for r in rows:
        assert float(r[3].replace(",", "")) > 0 and r[4] == "-"
    assert lines[-1].startswith("ratio N=6 B=2: n/a") and "pip install vmas" in lines[-1]


def test_bench_vs_vmas_quick_with_vmas(capsys):
    import pytest

    pytest.importorskip("vmas")
    bench = script("bench_vs_vmas")
    assert bench.main(["--quick", "--sizes", "6", "--batches", "2", "--steps", "5", "--vmas-budget", "2",
                       "--ratio-at", "6", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    (row,) = _vmas_rows(lines)
    assert float(row[3].replace(",", "")) > 0 and float(row[4].replace(",", "")) > 0
    assert lines[-1].startswith("ratio N=6 B=2: ") and float(lines[-1].split(": ")[1].replace(",", "")) > 0


def test_remake_rules_re_makes_a_tuned_file_bit_for_bit_and_catches_a_changed_one(tmp_path, capsys):
    # the mechanism behind "a fresh clone re-makes brian_n20.json from its meta.command",
    # at a reduced budget: a tiny CMA-ES run's rules file, re-made from its own meta
    import json
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "optimizers.cli", "optimize", "--method", "cma", "--generations", "2",
                    "--population", "4", "--eval-seeds", "1", "--final-seeds", "2", "--n-agents", "5",
                    "--time-limit", "20", "--no-progress", "--out", str(tmp_path / "run")],
                   cwd=ROOT, check=True, capture_output=True)
    made = tmp_path / "run" / "best_rules.json"
    remake = script("remake_rules")
    assert remake.main([str(made), "--work", str(tmp_path / "again")]) == 0
    assert "re-made bit for bit" in capsys.readouterr().out
    doc = json.loads(made.read_text())
    w = doc["weights"]["confined"]["target"]
    doc["weights"]["confined"]["target"] = float(np.nextafter(w, 1.0 if w < 0.5 else 0.0))  # inside the box
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(doc))
    assert remake.main([str(changed), "--work", str(tmp_path / "third")]) == 1  # one ulp off: caught
    assert "NOT re-made: largest weight difference" in capsys.readouterr().out
    doc["weights"]["confined"]["target"] = w  # the weights as made, a controller setting changed
    doc["config"] = {**doc.get("config", {}), "crowd_brake": 0.5}
    changed.write_text(json.dumps(doc))
    assert remake.main([str(changed), "--work", str(tmp_path / "fourth")]) == 1
    assert "settings ['crowd_brake'] differ" in capsys.readouterr().out
    del doc["meta"]["command"]
    changed.write_text(json.dumps(doc))
    assert remake.main([str(changed)]) == 2
    assert "meta records no command" in capsys.readouterr().err


def test_remake_command_of_the_shipped_recipes():
    remake = script("remake_rules")
    argv, where = remake.remake_command("gflock reproduce --optimize --out runs/reproduce", {"n_agents": [20]},
                                        Path("/w"))
    assert argv[-6:] == ["reproduce", "--optimize", "--sizes", "20", "--out", "/w"] and where == Path("/w/n20/best_rules.json")
    _, where = remake.remake_command("gflock reproduce --optimize --force --out runs/r", {"n_agents": [20, 60, 100]},
                                     Path("/w"))
    assert where == Path("/w/mixed/best_rules.json")
    argv, where = remake.remake_command("python scripts/tune_robust.py --out runs/robust --generations 30", {},
                                        Path("/w"))
    assert argv[1].endswith("scripts/tune_robust.py") and argv[2:] == ["--generations", "30", "--out", "/w"]
    assert where == Path("/w/best_rules.json")


def test_arrival_limits_script_tiny_run(tmp_path):
    al = script("arrival_limits")
    out = tmp_path / "al"
    assert al.main(["--first", "2006", "--seeds", "2", "--n-agents", "6", "--stretch", "1.5", "--out", str(out)]) == 0
    import json
    doc = json.loads((out / "arrival_limits.json").read_text())
    assert doc["seeds"] == [2006, 2007] and doc["time_limits"] == [200.0, 300.0]
    for name in ("BREAM", "brian-robust"):
        for limit in ("200", "300"):
            assert len(doc["per_layout"][name][limit]["arrival_rate"]) == 2
    # a trap of a swarm is a layout where under half of it arrived with the longer time
    longest = {n: doc["per_layout"][n]["300"]["arrival_rate"] for n in ("BREAM", "brian-robust")}
    assert doc["traps"] == {n: [s for k, s in enumerate(doc["seeds"]) if v[k] < 0.5] for n, v in longest.items()}
    text = (out / "arrival_limits.md").read_text()
    assert "Command: `python scripts/arrival_limits.py --first 2006" in text and text.count("| BREAM |") == 2
    from PIL import Image
    with Image.open(out / "arrival_limits.png") as img:
        assert img.format == "PNG"


def test_arrival_limits_script_names_a_bad_argument(capsys):
    import pytest

    with pytest.raises(SystemExit):
        script("arrival_limits").main(["--stretch", "1", "--out", "/tmp/x"])
    assert "--stretch > 1 (got 100, 20, 1.0)" in capsys.readouterr().err


def test_route_probe_script_tiny_run(tmp_path):
    rp = script("route_probe")
    out = tmp_path / "rp"
    assert rp.main(["--first", "5025", "--seeds", "2", "--n-agents", "6", "--stretch", "1.5", "--out", str(out)]) == 0
    import json
    doc = json.loads((out / "route_probe.json").read_text())
    assert doc["seeds"] == [5025, 5026] and doc["lookahead"] == 4.0
    assert sorted(doc["per_layout"]["BREAM"]) == ["200 s, straight", "200 s, way, 4 m ahead",
                                                  "300 s, straight", "300 s, way, 4 m ahead"]
    from flock_envs import BREAM, evaluate
    way = evaluate(BREAM, scenario="random", n_agents=6, seeds=[5025, 5026], time_limit=300.0, route_lookahead=4.0)
    assert doc["per_layout"]["BREAM"]["300 s, way, 4 m ahead"]["arrival_rate"] == way.per_seed["arrival_rate"][0].tolist()
    assert "Command: `python scripts/route_probe.py --first 5025" in (out / "route_probe.md").read_text()


def test_route_probe_names_a_bad_lookahead(capsys):
    import pytest

    with pytest.raises(SystemExit):
        script("route_probe").main(["--lookahead", "0", "--out", "/tmp/x"])
    assert "--lookahead must be in (0, 100] m (got 0.0)" in capsys.readouterr().err


def test_tune_robust_death_hinge_is_checked_and_recorded(capsys):
    tr = script("tune_robust")
    base = ["--out", "/tmp/unused", "--preset", "tiny"]
    for bad, says in ((["--death-target", "0.01"], "go together"), (["--excess-weight", "5"], "go together"),
                      (["--death-target", "2", "--excess-weight", "5"], "got 2.0 and 5.0"),
                      (["--death-target", "0.01", "--excess-weight", "-1"], "got 0.01 and -1.0"),
                      (["--death-target", "0.01", "--excess-weight", "inf"], "got 0.01 and inf")):
        with pytest.raises(SystemExit):
            tr.parse_args(base + bad)
        assert says in capsys.readouterr().err
    args = tr.parse_args(base + ["--death-target", "0.01", "--excess-weight", "200"])
    assert tr.hinge_of(args) == {"death_target": 0.01, "excess_weight": 200.0}
    record = tr.run_record(args, tr.PRESETS["tiny"], None)
    assert record["death_target"] == 0.01 and record["excess_weight"] == 200.0
    plain = tr.parse_args(base)  # runs without the hinge record none (their run.json stays resumable)
    assert tr.hinge_of(plain) == {} and "excess_weight" not in tr.run_record(plain, tr.PRESETS["tiny"], None)


def test_tune_robust_crowd_brake_is_checked_and_recorded(capsys):
    tr = script("tune_robust")
    base = ["--out", "/tmp/unused", "--preset", "tiny"]
    for bad, says in ((["--model", "gflock-guard", "--crowd-brake", "11"], "--crowd-brake must be in [0, 10] s/m, got 11.0"),
                      (["--crowd-brake", "1"], "gflock-guard's neighbour guard only, not on --model gflock-brake")):
        with pytest.raises(SystemExit):
            tr.parse_args(base + bad)
        assert says in capsys.readouterr().err
    args = tr.parse_args(base + ["--model", "gflock-guard", "--crowd-brake", "1"])
    assert tr.controller(args)["crowd_brake"] == 1.0
    assert tr.run_record(args, tr.PRESETS["tiny"], None)["controller"]["crowd_brake"] == 1.0
    assert "crowd_brake" not in tr.controller(tr.parse_args(base))  # runs without it record none


def test_tune_robust_guard_delay_margin_is_checked_and_recorded_and_a_start_names_its_settings(capsys):
    tr = script("tune_robust")
    base = ["--out", "/tmp/unused", "--preset", "tiny"]
    for bad, says in ((["--model", "gflock-guard", "--guard-delay-margin", "5"], "--guard-delay-margin must be in [0, 4], got 5.0"),
                      (["--guard-delay-margin", "0.3"], "gflock-guard's neighbour guard only, not on --model gflock-brake")):
        with pytest.raises(SystemExit):
            tr.parse_args(base + bad)
        assert says in capsys.readouterr().err
    guard = base + ["--model", "gflock-guard", "--route-lookahead", "4", "--route-margin", "5"]
    args = tr.parse_args(guard + ["--crowd-brake", "1", "--guard-delay-margin", "0.35", "--late-own-velocity", "1",
                                  "--start", "flock_envs/rules/brian_guard4.json"])
    assert tr.controller(args)["guard_delay_margin"] == 0.35
    assert tr.run_record(args, tr.PRESETS["tiny"], None)["controller"]["guard_delay_margin"] == 0.35
    assert "guard_delay_margin" not in tr.controller(tr.parse_args(base))
    # brian-guard4 started with its own settings: no warning; without the two guard settings: both named
    rules = flock_envs.brian_guard4()
    assert tr.start_settings_warning(args, rules) is None
    bare = tr.parse_args(guard + ["--start", "flock_envs/rules/brian_guard4.json"])
    said = tr.start_settings_warning(bare, rules)
    assert "crowd_brake 1 (here 0)" in said and "guard_delay_margin 0.35 (here 0)" in said
    assert "late_own_velocity 1 (here 0)" in said  # (it was tuned with flock_envs 0.1's own velocity)


def test_tune_robust_late_own_velocity_is_checked_and_recorded_and_the_shipped_recipes_name_it(capsys):
    tr = script("tune_robust")
    base = ["--out", "/tmp/unused", "--preset", "tiny"]
    for bad, says in ((["--late-own-velocity", "2"], "invalid choice: 2"),
                      (["--model", "gflock", "--late-own-velocity", "1"], "own velocity only, not on --model gflock"),
                      (["--model", "nope"], "--model: unknown rule model 'nope'")):
        with pytest.raises(SystemExit):
            tr.parse_args(base + bad)
        assert says in capsys.readouterr().err
    for value in (0, 1):
        args = tr.parse_args(base + ["--late-own-velocity", str(value)])
        assert tr.controller(args)["late_own_velocity"] == value
        assert tr.run_record(args, tr.PRESETS["tiny"], None)["controller"]["late_own_velocity"] == value
    assert "late_own_velocity" not in tr.controller(tr.parse_args(base))  # runs without it record none
    # the two shipped tune_robust rule sets were made by flock_envs 0.1: their command re-makes them with 1
    for name in ("brian-robust", "brian-guard2"):
        rules = flock_envs.ruleset(name)
        words = shlex.split(rules.meta["command"])
        assert words[:2] == ["python", "scripts/tune_robust.py"] and rules.config["late_own_velocity"] == 1.0
        assert tr.controller(tr.parse_args(words[2:]))["late_own_velocity"] == 1.0
        assert rules.meta["command"].replace(" --late-own-velocity 1", "") == rules.meta["command_as_run"]


def test_knockout_script_switches_each_option_group_off(tmp_path, capsys):
    ko = script("knockout")
    groups = dict(ko.option_groups("outdoor_drone"))
    assert list(groups) == ["fix noise", "comm_delay", "packet_loss", "relaxation_time", "accel_noise", "wind"]
    assert groups["wind"] == {"wind_speed": 0.0, "wind_angle": 0.0, "wind_gust": 0.0}
    assert "latency" not in dict(ko.option_groups("robotsim_like"))  # (its 0 is the default: nothing to switch off)
    out = tmp_path / "ko"
    assert ko.main(["--platform", "robotsim_like", "--scenarios", "tunnel", "--sizes", "10", "--validation-seeds", "2",
                    "--no-collisions", "--no-progress", "--out", str(out)]) == 0
    with open(out / "knockout.csv") as fh:
        rows = list(csv.DictReader(fh))
    n_rows = 1 + len(ko.option_groups("robotsim_like"))
    assert len(rows) == n_rows * 2 and {r["variant"] for r in rows} == {"as is", "no robot collisions"}
    deaths = {(r["switched_off"], r["variant"]): float(r["death_rate"]) for r in rows}
    assert len({v for (_, variant), v in deaths.items() if variant == "as is"}) > 1  # the rows really differ
    # a row is the platform with that group at its defaults: the same as flying it so, on the same layouts
    from flock_envs.conditions import Condition, evaluate_conditions
    rs = flock_envs.ruleset("brian-guard")
    for label, extra in (("nothing", {}), ("wind", {"wind_speed": 0.0, "wind_angle": 0.0, "wind_gust": 0.0})):
        direct = evaluate_conditions(rs.vector[None], [Condition("tunnel", 10, "robotsim_like", extra)],
                                     seeds=(2000, 2001), model=rs.model, reference=None, **rs.config)
        assert deaths[label, "as is"] == round(float(direct.metric("death_rate")[0, 0]), 6)
    record = json.loads((out / "run.json").read_text())
    assert record["command"].startswith("python scripts/knockout.py --platform robotsim_like")
    assert record["rows"]["comm_delay"] == {"comm_delay": 0.0} and (out / "knockout.png").stat().st_size > 0
    for bad, says in ((["--platform", "moon_rover"], "unknown platform 'moon_rover'"),
                      (["--scenarios", "nomap"], "unknown scenario(s) ['nomap']"),
                      (["--validation-seeds", "1001"], "got 1001")):
        with pytest.raises(SystemExit):
            ko.main([*bad, "--out", str(out)])
        assert says in capsys.readouterr().err


def test_carry_over_script_flies_two_robust_rule_sets_paired(tmp_path):
    co = script("carry_over")
    out = tmp_path / "co"
    assert co.main(["--robust", "brian-guard2", "--versus", "brian-guard", "--quick", "--out", str(out)]) == 0
    doc = json.loads((out / "carry_over.json").read_text())
    assert len(doc["cells"]) == 2 * 5 and doc["seeds"] == [3000, 3001, 3002, 3003]  # sealed test layouts
    text = (out / "carry_over.md").read_text()
    assert "`BRIAN-guard2` minus `BRIAN-guard`" in text and (out / "carry_over.png").stat().st_size > 0
    cell = doc["cells"][3]  # tunnel, 6 outdoor drones
    assert (cell["scenario"], cell["platform"]) == ("tunnel", "outdoor_drone")
    mine, theirs = (np.array(cell["rules"][k]["death_rate"]) for k in ("BRIAN-guard2", "BRIAN-guard"))
    row = next(line for line in text.splitlines() if line.startswith("| tunnel | 6 | outdoor_drone |")
               and line.count("|") == 7)
    assert f"| {mine.mean():.1%} | {theirs.mean():.1%} | {(mine - theirs).mean():+.1%} [" in row
    # each rule set flew with its own model and settings: the row equals flying it alone
    rs = flock_envs.ruleset("brian-guard")
    alone = flock_envs.evaluate(rs, scenario="tunnel", n_agents=6, seeds=doc["seeds"], platform="outdoor_drone",
                                time_limit=40.0)
    np.testing.assert_array_equal(alone.per_seed["death_rate"][0], theirs)
    for clash in (["--robust", "brian-guard", "--versus", "brian-guard"], ["--robust", "brian"]):  # a row's name twice
        with pytest.raises(SystemExit):
            co.main([*clash, "--quick", "--out", str(tmp_path / "x")])


def test_guard_rules_grid_takes_late_own_velocity_as_a_switch():
    gr = script("guard_rules")
    assert gr.parse_grid(["late_own_velocity=0,1"]) == {"late_own_velocity": [0.0, 1.0]}
    with pytest.raises(SystemExit, match=r"'late_own_velocity=0,0.5': config late_own_velocity = 0.5 must be 0 or 1"):
        gr.parse_grid(["late_own_velocity=0,0.5"])
