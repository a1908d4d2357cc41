"""Interval arithmetic for the experiment reports, plain numpy.

- :func:`wilson_interval`: the Wilson score interval of a binomial proportion (success rates);
  unlike the normal approximation it stays inside [0, 1] and is sensible at 0 or n successes.
- :func:`bootstrap_mean_interval`: a percentile bootstrap interval of a mean (rewards).
- :func:`paired_difference`: the mean difference of two methods on the same evaluation episodes
  (matched by evaluation seed), with a percentile bootstrap interval over the matched pairs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for ``successes`` out of ``n`` trials, as fractions in [0, 1]
    (scipy's ``binomtest(...).proportion_ci(method="wilson")``, with this project's errors)."""
    from scipy.stats import binomtest

    if n <= 0:
        raise ValueError(f"wilson_interval needs n >= 1 trials, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def bootstrap_mean_interval(
    values: Sequence[float], confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (seeded: the same input gives the
    same interval)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap_mean_interval needs at least one value")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_resamples, x.size))].mean(axis=1)
    alpha = (1 - confidence) / 2
    low, high = np.quantile(means, [alpha, 1 - alpha])
    return float(low), float(high)


def paired_difference(
    a: dict, b: dict, confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0
) -> dict:
    """Mean of ``a[k] - b[k]`` over the keys both share (evaluation seeds), with a bootstrap
    interval over those pairs. ``a`` and ``b`` map a key to a number (1/0 for success)."""
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("paired_difference: the two results share no evaluation episode")
    diff = np.array([float(a[k]) - float(b[k]) for k in keys])
    low, high = bootstrap_mean_interval(diff, confidence, n_resamples, seed)
    return {"mean": float(diff.mean()), "low": low, "high": high, "n_pairs": len(keys)}
