"""Objectives on hand-checkable cases, and as every evaluator applies them."""

import math

import numpy as np
import pytest

from flock_envs import BREAM, METRIC_NAMES, evaluate
from optimizers.evaluators import EpisodeSpec, InProcessEvaluator
from optimizers.objectives import (CallableObjective, DominanceObjective, FitnessObjective, LogFitnessObjective,
                                   SizeScores, describe, make_objective, objective_from_description, score)


def _scores(n, cand, ref=None):
    """SizeScores from {metric: [[per layout] per candidate]} (other metrics filled with 1)."""
    full = {m: np.ones_like(np.asarray(cand["fitness"], dtype=float)) for m in METRIC_NAMES}
    full.update({k: np.asarray(v, dtype=float) for k, v in cand.items()})
    r = None
    if ref is not None:
        r = {m: np.ones(full["fitness"].shape[1]) for m in METRIC_NAMES}
        r.update({k: np.asarray(v, dtype=float) for k, v in ref.items()})
    return SizeScores(n, full, r)


def test_fitness_and_log_fitness_by_hand():
    # Two candidates, two sizes, two layouts each.
    a = _scores(20, {"fitness": [[10.0, 1000.0], [100.0, 100.0]]})
    b = _scores(60, {"fitness": [[10.0, 10.0], [100.0, 100.0]]})
    np.testing.assert_allclose(FitnessObjective()([a, b]), [(10 + 1000 + 10 + 10) / 4, 100.0])
    # mean of log10 would be (1 + 3 + 1 + 1) / 4 = 1.5 decades: one bad layout no longer rules
    np.testing.assert_allclose(LogFitnessObjective()([a, b]), [1.5 * math.log(10), 2 * math.log(10)])


def test_dominance_by_hand():
    obj = DominanceObjective(metrics=("fitness", "death_rate"), mean_weight=0.5, death_floor=0.5)
    # n = 10 robots: death floor 0.5 / 10 = 0.05; the fitness floor 1e-9 is negligible here.
    cand = {"fitness": [[50.0, 150.0], [400.0, 400.0]], "death_rate": [[0.0, 0.0], [0.1, 0.0]]}
    ref = {"fitness": [100.0, 300.0], "death_rate": [0.1, 0.0]}
    s = _scores(10, cand, ref)
    r_fit = [math.log(100 / 200), math.log(400 / 200)]
    r_dead = [math.log(0.05 / 0.1), math.log(0.1 / 0.1)]
    np.testing.assert_allclose(obj.ratios([s])[0], [r_fit, r_dead], rtol=1e-9, atol=1e-12)
    expect = [max(r_fit[p], r_dead[p]) + 0.5 * (r_fit[p] + r_dead[p]) / 2 for p in range(2)]
    np.testing.assert_allclose(obj([s]), expect, rtol=1e-9)
    assert obj([s])[0] < 0 < obj([s])[1]  # below 0 only when better on every metric
    # A required improvement: the fitness must be 90 % lower to count as beaten.
    strict = DominanceObjective(metrics=("fitness", "death_rate"), mean_weight=0.0, required={"fitness": 0.9})
    assert strict([s])[0] == pytest.approx(math.log(0.5) - math.log(0.1))  # halved is not enough: > 0
    # Worst size counts: candidate 0 is better at n = 10 but worse at n = 20.
    worse = _scores(20, {"fitness": [[500.0, 500.0], [1.0, 1.0]], "death_rate": [[0.0, 0.0], [0.0, 0.0]]},
                    {"fitness": [100.0, 100.0], "death_rate": [0.0, 0.0]})
    both = DominanceObjective(metrics=("fitness", "death_rate"), mean_weight=0.0)([s, worse])
    assert both[0] == pytest.approx(math.log(5.0))


def test_dominance_of_the_reference_itself_is_zero():
    spec = EpisodeSpec(sizes=(5,), config={"time_limit": 15.0}, objective="dominance")
    res = InProcessEvaluator(spec)(np.vstack([BREAM, BREAM]), (3, 4))
    np.testing.assert_allclose(res.objective, 0.0, atol=1e-12)
    # the reference was flown on the same layouts: it is evaluate(BREAM) there
    ev = evaluate(BREAM, n_agents=5, seeds=[3, 4], time_limit=15.0)
    for k, v in ev.per_seed.items():
        np.testing.assert_array_equal(res.reference[5][k], v[0])


def test_objective_errors_and_round_trip():
    with pytest.raises(ValueError, match="unknown objective 'fitnes'"):
        make_objective("fitnes")
    with pytest.raises(ValueError, match="required"):
        DominanceObjective(required={"fitness": 1.0})
    with pytest.raises(ValueError, match="reference"):
        DominanceObjective(reference=np.full(20, 2.0))
    s = [_scores(5, {"fitness": [[1.0], [2.0]]})]
    with pytest.raises(ValueError, match="candidate 1 the value nan"):
        score(CallableObjective(lambda sizes: np.array([0.0, np.nan])), s)
    with pytest.raises(ValueError, match=r"shape \(3,\), expected \(2,\)"):
        score(CallableObjective(lambda sizes: np.zeros(3)), s)
    with pytest.raises(ValueError, match="did not return numbers"):
        score(CallableObjective(lambda sizes: {}), s)
    for obj in (FitnessObjective(), LogFitnessObjective(), DominanceObjective(mean_weight=0.3, required={"fitness": 0.5})):
        back = objective_from_description(describe(obj))
        assert describe(back) == describe(obj)
    with pytest.raises(ValueError, match="only the shipped objectives"):
        objective_from_description(describe(CallableObjective(lambda sizes: 0)))


def _spread(sizes):
    # A user's objective: the mean aggregation over every size (a module-level function).
    return np.mean([s.candidates["aggregation"].mean(axis=1) for s in sizes], axis=0)


def test_a_users_callable_is_an_objective():
    spec = EpisodeSpec(sizes=(5, 6), config={"time_limit": 15.0}, objective=_spread)
    assert spec.objective.name == "_spread" and spec.objective.reference is None
    W = np.vstack([BREAM, np.full(20, 0.5)])
    res = InProcessEvaluator(spec)(W, (1,))
    expect = np.mean([evaluate(W, n_agents=n, seeds=[1], time_limit=15.0).metrics["aggregation"] for n in (5, 6)], 0)
    np.testing.assert_allclose(res.objective, expect, rtol=1e-12)
