"""Hand-checked statistics and objectives (issue 20: planted bugs these tests must catch)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from optimizers import reproduce as rp
from optimizers.objectives import DominanceObjective, SizeScores
from optimizers.results import HELD_OUT_SEEDS
from optimizers.stats import paired_comparison


def test_the_bootstrap_keeps_the_pairs_together():
    # BRIAN is exactly twice BREAM on every layout: every paired resample has mean ratio 2, so the
    # paired interval of the change is the single point +100 %. Resampling the two independently
    # (an unpaired bootstrap) mixes layouts 1 and 10 and gives a wide interval.
    a = np.array([1.0, 2.0, 3.0, 10.0])
    c = paired_comparison(a, 2 * a, rng=np.random.default_rng(0))
    assert c.change == 1.0 and c.ci_low == 1.0 and c.ci_high == 1.0
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, 4, size=(2, 4000, 4))
    unpaired = (2 * a)[j].mean(axis=1) / a[i].mean(axis=1) - 1
    assert np.percentile(unpaired, 97.5) - np.percentile(unpaired, 2.5) > 1.0  # what a planted bug would give


def test_a_higher_arrival_rate_is_better_at_the_source():
    bream, brian = [0.5, 0.4, 0.6, 0.5, 0.5, 0.4], [0.9, 0.8, 1.0, 0.9, 0.9, 0.8]
    c = paired_comparison(bream, brian, rng=np.random.default_rng(0), metric="arrival_rate")
    assert c.verdict == "better" and c.improves and c.higher_is_better
    # the same numbers as a smaller-is-better metric (e.g. the death rate) are worse
    d = paired_comparison(bream, brian, rng=np.random.default_rng(0), metric="death_rate")
    assert d.verdict == "worse" and not d.improves
    # gflock reproduce's comparison (what results.json stores) carries the orientation
    res = rp.compare_size(3, np.array(rp.BREAM), "BREAM", [1000, 1001], scenario="tunnel",
                          rng=np.random.default_rng(0), time_limit=2.0)
    assert res.comparison["arrival_rate"].higher_is_better and not res.comparison["fitness"].higher_is_better


def _scores(n, cand, ref):
    return [SizeScores(n, {k: np.array([[v] for v in vals]) for k, vals in cand.items()},
                       {k: np.array([v]) for k, v in ref.items()})]


def test_dominance_maximises_a_higher_is_better_metric_and_refuses_unknown_names():
    obj = DominanceObjective(metrics=("arrival_rate",), mean_weight=0.0)
    score = obj(_scores(10, {"arrival_rate": [0.9, 0.2]}, {"arrival_rate": 0.5}))
    # r = log((ref + floor) / (cand + floor)), floor 1e-3: below 0 when the candidate arrives more
    assert score[0] == pytest.approx(math.log(0.501 / 0.901), rel=1e-12)
    assert score[1] == pytest.approx(math.log(0.501 / 0.201), rel=1e-12)
    assert score[0] < 0 < score[1]
    with pytest.raises(ValueError, match=r"unknown metric\(s\) \['arival_rate'\]"):
        DominanceObjective(metrics=("arival_rate",))


def test_the_held_out_seeds_are_the_thirty_layouts_1000_to_1029():
    assert HELD_OUT_SEEDS == tuple(range(1000, 1030)) and len(HELD_OUT_SEEDS) == 30
    assert rp.FULL_SEEDS == 30 and rp.held_out_seeds() == HELD_OUT_SEEDS == rp.HELD_OUT_SEEDS
