"""Confidence intervals: success rates (Wilson), ratios of paired sums (bootstrap)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval (95 % by default) for a binomial proportion; (0, 1) with no trials."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # at p = 0 or 1 one bound is exact; keep rounding from nudging it past the observed rate
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def ratio_interval(numerators: Sequence[float], denominators: Sequence[float], *, resamples: int = 2000,
                   seed: int = 0, level: float = 0.95) -> tuple[float, float]:  # fmt: skip
    """A percentile bootstrap interval for Σ numerators / Σ denominators, resampling the pairs (the rounds:
    the network's and the teacher's score on the same seed) with a generator seeded by `seed`.

    Resamples whose denominator sums to 0 are dropped; (0, inf) when there are no pairs.
    """
    x = np.asarray(numerators, dtype=np.float64)
    y = np.asarray(denominators, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"numerators and denominators must be two lists of one length, got {x.shape}, {y.shape}")
    if len(x) == 0:
        return 0.0, math.inf
    picks = np.random.default_rng(seed).integers(0, len(x), size=(resamples, len(x)))
    top, bottom = x[picks].sum(axis=1), y[picks].sum(axis=1)
    ratios = top[bottom > 0] / bottom[bottom > 0]
    if len(ratios) == 0:
        return 0.0, math.inf
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(ratios, [tail, 100 - tail])
    return float(low), float(high)


def mcnemar_p(won: int, lost: int) -> float:
    """The exact two-sided McNemar p-value for paired outcomes: of the rounds where two players differ, one
    won `won` and the other `lost`; the chance of a split at least this uneven if either were as likely."""
    n = won + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(won, lost) + 1)) / 2**n
    return min(1.0, 2 * tail)
