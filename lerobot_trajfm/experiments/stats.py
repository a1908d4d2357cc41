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


def _bootstrap_indices(sizes: Sequence[int], n_resamples: int, rng: np.random.Generator):
    """Index sets of ``n_resamples`` bootstrap resamples of values laid out cluster after cluster
    (``sizes``: each cluster's count). One cluster: the ordinary bootstrap, as one
    (n_resamples, n) array. Several: two-stage, a list of arrays (draw as many clusters as there
    are with replacement, then each drawn cluster's values with replacement)."""
    if len(sizes) == 1:
        return rng.integers(0, sizes[0], size=(n_resamples, sizes[0]))
    offsets = np.cumsum([0, *sizes[:-1]])
    picks = rng.integers(0, len(sizes), size=(n_resamples, len(sizes)))
    return [np.concatenate([offsets[j] + rng.integers(0, sizes[j], size=sizes[j]) for j in pick]) for pick in picks]


def _resampled_sums(values: np.ndarray, idx) -> np.ndarray:
    """The sum of ``values`` in each resample of :func:`_bootstrap_indices` (vectorised for one cluster)."""
    if isinstance(idx, np.ndarray):
        return values[idx].sum(axis=1)
    return np.array([values[i].sum() for i in idx])


def _percentiles(stats: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1 - confidence) / 2
    low, high = np.quantile(stats, [alpha, 1 - alpha])
    return float(low), float(high)


def bootstrap_mean_interval(
    values: Sequence[float], confidence: float = 0.95, n_resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (seeded: the same input gives the
    same interval)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap_mean_interval needs at least one value")
    idx = _bootstrap_indices([x.size], n_resamples, np.random.default_rng(seed))
    return _percentiles(x[idx].mean(axis=1), confidence)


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
    x = np.concatenate(groups)
    idx = _bootstrap_indices([g.size for g in groups], n_resamples, np.random.default_rng(seed))
    return _percentiles(np.array([x[i].mean() for i in idx]), confidence)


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
    sizes = [len(keys)]
    if cluster is not None:
        groups: dict = {}
        for i, k in enumerate(keys):
            groups.setdefault(cluster(k), []).append(i)
        order = np.concatenate([np.asarray(g) for g in groups.values()])  # cluster after cluster
        x, y, sizes = x[order], y[order], [len(g) for g in groups.values()]
        out["n_clusters"] = len(groups)
    idx = _bootstrap_indices(sizes, n_resamples, np.random.default_rng(seed))
    num, den = _resampled_sums(x, idx), _resampled_sums(y, idx)
    ok = den > 0
    low, high = _percentiles(num[ok] / den[ok], confidence)
    return {**out, "low": low, "high": high}
