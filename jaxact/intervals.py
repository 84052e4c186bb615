"""Uncertainty of evaluation figures: 95% intervals over sampled episodes (numpy + scipy).

Episodes of one layout (several reset keys) are not independent, so intervals bootstrap over
*layouts as clusters*: each resample draws layouts with replacement and keeps all their
episodes. With one episode per layout this is the ordinary percentile bootstrap.
Paired comparisons of two policies on the same layouts and keys resample the same clusters for
both (paired bootstrap of the difference); success is also compared with McNemar's exact test
(a binomial test on the discordant pairs).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

DEFAULT_RESAMPLES = 2000


@dataclasses.dataclass(frozen=True)
class Estimate:
    value: float
    lo: float
    hi: float
    n: int  # episodes
    clusters: int  # layouts

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def fmt(self, pct: bool = False, digits: int = 2) -> str:
        if self.n == 0:
            return "n/a (0 episodes)"
        if pct:
            return (f"{100 * self.value:.1f}% [{100 * self.lo:.1f}, {100 * self.hi:.1f}] "
                    f"(n={self.n})")
        return f"{self.value:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}] (n={self.n})"


def _cluster_index(clusters) -> tuple[np.ndarray, list[np.ndarray]]:
    clusters = np.asarray(clusters)
    ids, inverse = np.unique(clusters, return_inverse=True)
    members = [np.flatnonzero(inverse == i) for i in range(len(ids))]
    return ids, members


def cluster_bootstrap(values, clusters=None, stat: Callable = np.mean,
                      resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                      level: float = 0.95) -> Estimate:
    """stat(values) with a percentile interval from resampling clusters (default: each value
    its own cluster)."""
    values = np.asarray(values, np.float64)
    n = len(values)
    if n == 0:
        return Estimate(float("nan"), float("nan"), float("nan"), 0, 0)
    clusters = np.arange(n) if clusters is None else np.asarray(clusters)
    _, members = _cluster_index(clusters)
    k = len(members)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, k, (resamples, k))
    # Sums and counts per cluster make each resample O(k) for the mean; other statistics
    # gather the episodes.
    if stat is np.mean:
        sums = np.array([values[m].sum() for m in members])
        counts = np.array([len(m) for m in members])
        boot = sums[draws].sum(1) / counts[draws].sum(1)
    else:
        boot = np.array([stat(np.concatenate([values[members[j]] for j in d])) for d in draws])
    a = (1 - level) / 2
    lo, hi = np.quantile(boot, [a, 1 - a])
    return Estimate(float(stat(values)), float(lo), float(hi), n, k)


def paired_difference(a, b, clusters=None, resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                      level: float = 0.95) -> Estimate:
    """mean(a - b) over paired episodes (same layout and key), clusters resampled jointly."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired_difference: shapes differ {a.shape} vs {b.shape}")
    return cluster_bootstrap(a - b, clusters, np.mean, resamples, seed, level)


def mcnemar(success_a, success_b) -> dict:
    """McNemar's exact test of paired successes: {a_only, b_only, p_value}."""
    from scipy.stats import binomtest

    a, b = np.asarray(success_a, bool), np.asarray(success_b, bool)
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    p = 1.0 if a_only + b_only == 0 else float(binomtest(a_only, a_only + b_only, 0.5).pvalue)
    return {"a_only": a_only, "b_only": b_only, "p_value": p}
