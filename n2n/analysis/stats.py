"""Statistics over seeds: Student-t confidence intervals and paired differences.

No SciPy: the t quantile is found by bisection on the t CDF, integrated with Simpson's rule
(accurate to ~1e-9 for the 95% two-sided quantile at any df >= 1).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

CONFIDENCE = 0.95


def _t_cdf(x: float, df: int, steps: int = 4000) -> float:
    """P(T <= x) for x >= 0."""
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    u = np.linspace(0.0, x, steps + 1)
    pdf = np.exp(log_c - (df + 1) / 2 * np.log1p(u * u / df))
    h = x / steps
    return 0.5 + h / 3 * (pdf[0] + pdf[-1] + 4 * pdf[1:-1:2].sum() + 2 * pdf[2:-1:2].sum())


@functools.lru_cache(maxsize=4096)
def t_quantile(p: float, df: int) -> float:
    """The p-quantile (p in (0.5, 1)) of Student's t with ``df`` degrees of freedom."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError(f"t_quantile needs 0.5 < p < 1 and df >= 1, got p={p}, df={df}")
    lo, hi = 0.0, 1.0
    while _t_cdf(hi, df) < p:
        hi *= 2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _t_cdf(mid, df) < p else (lo, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class Summary:
    """Mean, sample std (ddof=1) and the two-sided t-interval of the mean over k values."""

    mean: float
    std: float | None       # None with one value
    k: int
    ci_low: float | None    # None with one value
    ci_high: float | None

    @property
    def excludes_zero(self) -> bool | None:
        if self.ci_low is None or self.ci_high is None:
            return None
        return self.ci_low > 0 or self.ci_high < 0


def summarize(values: Sequence[float], confidence: float = CONFIDENCE) -> Summary | None:
    """``mean ± t_{(1+c)/2, k-1} * std / sqrt(k)``; None for no values."""
    x = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if len(x) == 0:
        return None
    mean = float(x.mean())
    if len(x) < 2:
        return Summary(mean, None, 1, None, None)
    std = float(x.std(ddof=1))
    half = t_quantile((1 + confidence) / 2, len(x) - 1) * std / math.sqrt(len(x))
    return Summary(mean, std, len(x), mean - half, mean + half)


def paired(values: dict[str, float | None], reference: dict[str, float | None],
           confidence: float = CONFIDENCE) -> tuple[Summary | None, list[str]]:
    """The per-seed differences ``values[s] - reference[s]`` over the seeds both have, summarised;
    and those seeds."""
    seeds = [s for s in values if s in reference and values[s] is not None and reference[s] is not None]
    return summarize([values[s] - reference[s] for s in seeds], confidence), seeds
