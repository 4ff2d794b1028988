"""Random search: the simplest tuner of the one loop (and the baseline every method should beat).

Each round asks ``population`` candidates drawn uniformly in the bounds from the run's
generator; the first round's first candidate is the start point (BREAM), so the answer is
never worse on the selection layouts than where the others start. ``tell`` learns nothing:
the loop's final selection picks the best round champion.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .tuning import register_tuner


class RandomSearch:
    """Uniform candidates in the box, ``population`` per round."""

    def __init__(self, dim: int, bounds: Any, rng: np.random.Generator, *, population: int, x0: Any = None):
        if population < 1:
            raise ValueError(f"population must be >= 1, got {population}")
        b = np.asarray(bounds, dtype=np.float64)
        self.lower, self.upper = b[:, 0], b[:, 1]
        self.rng, self.population, self.dim = rng, int(population), int(dim)
        self.x0 = None if x0 is None else np.asarray(x0, dtype=np.float64)
        self.rounds = 0

    def ask(self) -> np.ndarray:
        X = self.rng.uniform(self.lower, self.upper, size=(self.population, self.dim))
        if self.rounds == 0 and self.x0 is not None:
            X[0] = self.x0
        return X

    def tell(self, candidates: Any, scores: Any) -> None:
        self.rounds += 1


register_tuner("random", RandomSearch, description="uniform random search in the box (a baseline)",
               defaults={"generations": 10, "population": 16, "eval_seeds": 3, "objective": "fitness"})
