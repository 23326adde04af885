"""The null law of the pooled z statistic the Monte Carlo comparisons use: the mean of n
squared Student's t variables (each bin's z from the engine's batch errors), and its upper
quantile. E + 4 sd of that mean is no safe bound for a few bins: t^2 is skewed, and at n = 14
(15 degrees of freedom) the mean exceeds it with probability 3e-3, not 3e-5."""
from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=None)
def mean_t_squared_bound(n: int, dof: int, false_alarm: float = 1e-4, draws: int = 400_000) -> float:
    """The value the mean of ``n`` independent t^2 (``dof`` degrees of freedom) exceeds with
    probability ``false_alarm``, from ``draws`` simulated means (fixed seed: the same bound
    every run)."""
    rng = np.random.default_rng(12345)
    chunk = max(1, 4_000_000 // n)
    means = np.concatenate([(rng.standard_t(dof, size=(min(chunk, draws - i), n)) ** 2).mean(axis=1)
                            for i in range(0, draws, chunk)])
    return float(np.quantile(means, 1.0 - false_alarm))
