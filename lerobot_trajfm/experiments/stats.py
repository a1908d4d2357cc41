"""Interval arithmetic for the experiment reports, plain numpy.

- :func:`wilson_interval`: the Wilson score interval of a binomial proportion (success rates);
  unlike the normal approximation it stays inside [0, 1] and is sensible at 0 or n successes.
- :func:`bootstrap_mean_interval`: a percentile bootstrap interval of a mean (rewards).
- :func:`cluster_bootstrap_mean_interval`: the same for values that come in clusters (episodes of
  one training seed): it resamples the clusters, then the values within each, so the interval also
  carries the variation between training seeds that a pooled interval ignores.
- :func:`paired_difference`: the mean difference of two methods on the same evaluation episodes
  (matched by evaluation seed), with a percentile bootstrap interval over the matched pairs
  (clustered by training seed when asked).
- :func:`paired_ratio_of_means`: the ratio of two methods' mean rewards on the same evaluation
  episodes, with the same (clustered) bootstrap over the matched pairs: the comparison to make
  when the reward's scale is not the paper's (MetaWorld v3 against the paper's v2).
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


def cluster_bootstrap_mean_interval(
    clusters: Sequence[Sequence[float]], confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Two-stage percentile bootstrap interval of the pooled mean of ``clusters`` (e.g. the
    episodes of each training seed): each resample draws as many clusters as there are, with
    replacement, then each drawn cluster's values with replacement, and pools them. With one
    cluster it is :func:`bootstrap_mean_interval`. With few clusters (2-3 training seeds) it is
    coarse, and wide where the clusters disagree: what a pooled interval hides."""
    groups = [np.asarray(c, dtype=np.float64) for c in clusters]
    if not groups or any(g.size == 0 for g in groups):
        raise ValueError("cluster_bootstrap_mean_interval needs at least one cluster and no empty cluster")
    if len(groups) == 1:
        return bootstrap_mean_interval(groups[0], confidence, n_resamples, seed)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(groups), size=(n_resamples, len(groups)))
    means = np.empty(n_resamples)
    for i, pick in enumerate(picks):
        drawn = [groups[j][rng.integers(0, groups[j].size, size=groups[j].size)] for j in pick]
        means[i] = np.concatenate(drawn).mean()
    alpha = (1 - confidence) / 2
    low, high = np.quantile(means, [alpha, 1 - alpha])
    return float(low), float(high)


def paired_difference(
    a: dict, b: dict, confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0, cluster=None
) -> dict:
    """Mean of ``a[k] - b[k]`` over the keys both share (evaluation seeds), with a bootstrap
    interval over those pairs. ``a`` and ``b`` map a key to a number (1/0 for success).
    ``cluster``: a function of the key naming its cluster (e.g. ``lambda k: k[0]`` for keys
    ``(training seed, evaluation seed)``); pairs of several clusters then get the two-stage
    :func:`cluster_bootstrap_mean_interval`, and ``n_clusters`` says how many there were."""
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("paired_difference: the two results share no evaluation episode")
    diff = np.array([float(a[k]) - float(b[k]) for k in keys])
    out = {"mean": float(diff.mean()), "n_pairs": len(keys)}
    if cluster is None:
        low, high = bootstrap_mean_interval(diff, confidence, n_resamples, seed)
    else:
        groups: dict = {}
        for k, d in zip(keys, diff, strict=True):
            groups.setdefault(cluster(k), []).append(d)
        low, high = cluster_bootstrap_mean_interval(list(groups.values()), confidence, n_resamples, seed)
        out["n_clusters"] = len(groups)
    return {**out, "low": low, "high": high}


def paired_ratio_of_means(
    a: dict, b: dict, confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0, cluster=None
) -> dict | None:
    """``mean(a) / mean(b)`` over the keys both share, with a percentile bootstrap interval that
    resamples the matched pairs (both methods' values of a key stay together), two-stage by
    ``cluster`` as in :func:`paired_difference`. None where ``b``'s mean on the shared keys is not
    positive (a ratio of rewards only means something against a positive reference). Resamples
    whose denominator is not positive are left out of the interval."""
    keys = sorted(set(a) & set(b))
    if not keys:
        raise ValueError("paired_ratio_of_means: the two results share no evaluation episode")
    x = np.array([float(a[k]) for k in keys])
    y = np.array([float(b[k]) for k in keys])
    if y.mean() <= 0:
        return None
    out = {"ratio": float(x.mean() / y.mean()), "n_pairs": len(keys)}
    rng = np.random.default_rng(seed)
    if cluster is None:
        picks = rng.integers(0, len(keys), size=(n_resamples, len(keys)))
        num, den = x[picks].sum(axis=1), y[picks].sum(axis=1)
    else:
        groups: dict = {}
        for i, k in enumerate(keys):
            groups.setdefault(cluster(k), []).append(i)
        members = [np.asarray(g) for g in groups.values()]
        num, den = np.empty(n_resamples), np.empty(n_resamples)
        for r, pick in enumerate(rng.integers(0, len(members), size=(n_resamples, len(members)))):
            idx = np.concatenate([members[j][rng.integers(0, members[j].size, size=members[j].size)] for j in pick])
            num[r], den[r] = x[idx].sum(), y[idx].sum()
        out["n_clusters"] = len(members)
    ok = den > 0
    alpha = (1 - confidence) / 2
    low, high = np.quantile(num[ok] / den[ok], [alpha, 1 - alpha])
    return {**out, "low": float(low), "high": float(high)}
