"""Paired statistics for "rule set A vs rule set B on the same layouts".

Smaller is better for every metric but those in :data:`HIGHER_IS_BETTER` (the arrival
rate): pass ``metric=`` (or ``higher_is_better=``) and the verdict says "better" for a
higher value there.

Both rule sets fly the same start layouts, so each layout gives one paired difference.
:func:`paired_comparison` reports the relative change of the means with a paired
bootstrap interval and a paired sign-flip (permutation) test, which assumes nothing
about the distribution of the differences (fitness values span decades).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: Metrics where a larger value is better (every other metric: smaller is better).
HIGHER_IS_BETTER = frozenset({"arrival_rate"})
#: Significance level of the paired test behind each verdict.
ALPHA = 0.05
#: Sign vectors are enumerated exactly up to this many seeds, sampled above it.
_EXACT_SIGN_FLIP = 16


@dataclass(frozen=True)
class Comparison:
    """BRIAN vs BREAM on one metric, paired over the seeds (smaller is better).

    ``change`` is ``mean(BRIAN) / mean(BREAM) - 1`` (-0.56: BRIAN 56 % lower);
    ``ci_low``/``ci_high`` its paired-bootstrap 95 % interval; ``p_value`` the two-sided
    sign-flip test of the mean paired difference; ``verdict`` one of ``better``,
    ``worse`` (significant at :data:`ALPHA`), ``better, n.s.``, ``worse, n.s.``, ``equal``
    (the same seed mean).
    """

    bream_mean: float
    bream_sd: float
    brian_mean: float
    brian_sd: float
    change: float
    ci_low: float
    ci_high: float
    p_value: float
    verdict: str
    higher_is_better: bool = False

    @property
    def improves(self) -> bool:
        """BRIAN's seed mean is strictly better than BREAM's (lower, or higher where higher is better)."""
        if self.higher_is_better:
            return self.brian_mean > self.bream_mean
        return self.brian_mean < self.bream_mean


def mean_ci(values: Sequence[float], rng: np.random.Generator, n_boot: int = 2000) -> tuple[float, float, float]:
    """Mean and percentile-bootstrap 95 % interval of the mean over the layouts (one layout: the value itself)."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 1:
        return float(values[0]), float(values[0]), float(values[0])
    means = values[rng.integers(0, values.size, size=(n_boot, values.size))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(values.mean()), float(low), float(high)


def sample_sd(x: np.ndarray) -> float:
    """Sample standard deviation (ddof = 1); 0 for a single seed."""
    return float(np.std(x, ddof=1)) if x.size > 1 else 0.0


def _relative_change(bream_mean: np.ndarray, brian_mean: np.ndarray) -> np.ndarray:
    """``brian / bream - 1``; 0 where both are 0, +inf where only BREAM is 0."""
    bream_mean, brian_mean = np.asarray(bream_mean, float), np.asarray(brian_mean, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        change = brian_mean / bream_mean - 1.0
    return np.where((bream_mean == 0) & (brian_mean == 0), 0.0, change)


def sign_flip_p_value(diff: np.ndarray, rng: np.random.Generator, n_samples: int = 20_000) -> float:
    """Two-sided paired sign-flip (permutation) test of ``mean(diff) == 0``.

    Under the null each paired difference is as likely positive as negative. Up to
    :data:`_EXACT_SIGN_FLIP` pairs every sign vector is enumerated (exact p-value); above
    that ``n_samples`` random ones are drawn and the observed one is counted in.
    """
    diff = np.asarray(diff, dtype=np.float64)
    observed = abs(diff.mean())
    if observed == 0.0:
        return 1.0
    S = diff.size
    if S <= _EXACT_SIGN_FLIP:
        bits = (np.arange(2 ** S)[:, None] >> np.arange(S)[None, :]) & 1
        means = np.abs((1 - 2 * bits) @ diff) / S
        # A relative tolerance so the observed vector itself always counts despite rounding.
        return float(np.mean(means >= observed * (1 - 1e-12)))
    signs = rng.choice(np.array([-1.0, 1.0]), size=(n_samples, S))
    means = np.abs(signs @ diff) / S
    return float((1 + np.sum(means >= observed * (1 - 1e-12))) / (1 + n_samples))


def paired_comparison(bream_values: Sequence[float], brian_values: Sequence[float], *,
                      rng: np.random.Generator, n_boot: int = 4000, alpha: float = ALPHA,
                      metric: str | None = None, higher_is_better: bool | None = None) -> Comparison:
    """Compare per-seed values of BREAM and BRIAN flown on the same seeds.

    Args:
        bream_values: ``(S,)`` BREAM's value on each seed.
        brian_values: ``(S,)`` BRIAN's value on the same seeds.
        rng: the generator of the bootstrap and of a sampled sign-flip test.
        n_boot: bootstrap resamples of the seeds (pairs kept together).
        alpha: significance level of the verdict.
        metric: the metric's name; a metric of :data:`HIGHER_IS_BETTER` makes a higher
            value "better".
        higher_is_better: say so directly (default: from ``metric``; else smaller is better).
    """
    if higher_is_better is None:
        higher_is_better = metric in HIGHER_IS_BETTER
    a = np.asarray(bream_values, dtype=np.float64)
    b = np.asarray(brian_values, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 1:
        raise ValueError(f"paired values need equal 1-D shapes, got {a.shape} and {b.shape}")
    change = float(_relative_change(a.mean(), b.mean()))
    idx = rng.integers(0, a.size, size=(n_boot, a.size))
    boot = _relative_change(a[idx].mean(axis=1), b[idx].mean(axis=1))
    boot = boot[np.isfinite(boot)]
    ci_low, ci_high = (np.percentile(boot, [100 * alpha / 2, 100 * (1 - alpha / 2)]) if boot.size
                       else (change, change))
    diff = b - a
    p = sign_flip_p_value(diff, rng)
    if diff.mean() == 0:
        verdict = "equal"
    else:
        verdict = "better" if (diff.mean() > 0) == bool(higher_is_better) else "worse"
        if p >= alpha:
            verdict += ", n.s."
    return Comparison(bream_mean=float(a.mean()), bream_sd=sample_sd(a), brian_mean=float(b.mean()),
                      brian_sd=sample_sd(b), change=change, ci_low=float(ci_low), ci_high=float(ci_high),
                      p_value=p, verdict=verdict, higher_is_better=bool(higher_is_better))
