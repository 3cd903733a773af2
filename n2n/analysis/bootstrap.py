"""Intervals of a mean over seeds that respect the metric's range: a two-level bootstrap.

Each replicate draws the seeds with replacement, then, within each drawn seed, its test samples
with replacement, and averages the per-seed means; the interval is the 2.5th and 97.5th
percentiles of the replicates. It reflects both sources of spread (training seeds and the finite
test set), and, being made of observed values, never leaves their range: an ADE interval never
reaches below zero, as a Student-t interval over two seeds does. Where a row has no per-sample
values (a results.csv row without its run folder), only the seeds are resampled.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from n2n.analysis.stats import CONFIDENCE, t_quantile

REPLICATES = 2000
METHOD = (f"{CONFIDENCE:.0%} two-level bootstrap interval ({REPLICATES} replicates: seeds, then test samples "
          "within each seed, drawn with replacement)")


def hierarchical_interval(per_seed: Sequence[np.ndarray], confidence: float = CONFIDENCE,
                          replicates: int = REPLICATES, seed: int = 0) -> tuple[float, float] | None:
    """Percentile interval of the mean of per-seed means; ``per_seed``: each seed's per-sample
    values (NaN: not counted; a one-element array: that seed's mean alone)."""
    groups = [np.asarray(v, dtype=float) for v in per_seed]
    groups = [g[~np.isnan(g)] for g in groups]
    groups = [g for g in groups if len(g)]
    if len(groups) < 2:
        return None
    rng = np.random.default_rng(seed)
    k = len(groups)
    # the per-seed means of each replicate: within-seed resampling, one column per seed
    means = np.empty((replicates, k))
    for j, g in enumerate(groups):
        idx = rng.integers(0, len(g), size=(replicates, len(g)))
        means[:, j] = g[idx].mean(axis=1)
    picks = rng.integers(0, k, size=(replicates, k))
    reps = np.take_along_axis(means, picks, axis=1).mean(axis=1)
    alpha = (1 - confidence) / 2
    return float(np.quantile(reps, alpha)), float(np.quantile(reps, 1 - alpha))


def seeds_to_resolve(effect: float, std: float | None, confidence: float = CONFIDENCE, power: float = 0.8,
                     most: int = 1000) -> int | None:
    """How many seeds a paired difference of mean ``effect`` and per-seed std ``std`` needs for its
    two-sided ``confidence`` interval to exclude zero with probability ``power``: the least k >= 2
    with ``sqrt(k) |effect| / std >= t_{(1+c)/2, k-1} + t_{power, k-1}``. None: no effect to resolve
    (zero) or no spread measured (one seed)."""
    if std is None or not math.isfinite(std) or effect == 0 or not math.isfinite(effect):
        return None
    if std == 0:
        return 2
    ratio = abs(effect) / std

    def resolves(k: int) -> bool:  # monotone in k: sqrt(k) grows while both quantiles shrink
        return math.sqrt(k) * ratio >= t_quantile((1 + confidence) / 2, k - 1) + t_quantile(power, k - 1)

    if not resolves(most):
        return most + 1  # more than ``most``: in practice, no effect at this spread
    lo, hi = 1, most  # resolves(hi) holds; the least such k lies in (lo, hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if resolves(mid) else (mid, hi)
    return hi
