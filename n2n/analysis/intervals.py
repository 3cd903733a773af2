"""Intervals for a study of training seeds crossed with one shared test set.

Every variant and seed is evaluated on the same test units: test trajectories (open loop; a
trajectory's overlapping windows are one unit, never independent samples) or simulator episodes
(closed loop). A per-unit value ``z[s, j]`` (seed ``s``, unit ``j``) then follows the two-way
crossed random-effects model

    z[s, j] = mu + a[s] + b[j] + c[s, j],    Var a = sa2, Var b = sb2, Var c = sc2,

and a cell's estimate, the mean over seeds of each seed's unit-weighted mean (unit ``j`` weighs
``w[j]``, its share of the test samples, so the estimate is the usual mean over samples), has

    Var = sa2 / k + W2 * sb2 + W2 * sc2 / k,    W2 = sum(w**2).

The variance is estimated from the ANOVA mean squares (Cornfield and Tukey's crossed design): the
spread of the seed means estimates ``sa2 + W2 sc2``, the spread of the unit means over seeds
``sb2 + sc2 / k`` and the two-way residual ``sc2``; the interval is Student-t with the
Welch-Satterthwaite degrees of freedom of that linear combination, with two small-sample
corrections (``measured_variance``); with at most ``FIDUCIAL_SEEDS`` seeds, where the seed mean
square has one or two df, the df of the calibrated fiducial interval instead (``fiducial_df``,
``calibrated_level``). A zero spread over seeds is
therefore never certainty while the test set is finite: the unit term remains. A paired
difference is the same interval over ``z_variant[s, j] - z_reference[s, j]``, paired by seed and by
unit, so the test set's shared difficulty cancels.

Anchors: Bouthillier et al. 2021 ("Accounting for Variance in Machine Learning Benchmarks",
MLSys): seeds and the data sample are both sources of variance; Owen 2007 ("The pigeonhole
bootstrap", Ann. Appl. Stat.): resampling two crossed factors overstates the variance, and the
seed factor has only 2-10 levels, so no bootstrap here; Agarwal et al. 2021 ("Deep RL at the Edge
of the Statistical Precipice", NeurIPS): few runs need intervals whose coverage is checked, not
assumed. ``benchmarks/bench_coverage.py`` measures the coverage of these intervals by simulation.

Proportions (closed-loop success) use the Wilson score interval (scipy's ``binomtest``) on one
seed, and on several the Wilson interval at the design's effective sample size ``k E / deff``
(``deff`` = the crossed variance over the binomial one, at least 1) with the Student-t quantile
at the Satterthwaite degrees of freedom (Korn and Graubard 1998, "Confidence intervals for
proportions with small expected number of positive counts estimated from survey data").
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import special, stats

from n2n.analysis.calibration_table import LEVELS

CONFIDENCE = 0.95
POWER = 0.8  # seeds_to_resolve: the chance a study of that many seeds separates the difference
FIDUCIAL_SEEDS = 3   # studies of at most this many seeds get the (calibrated) fiducial interval
MOST_SEEDS = 1000
MEAN_METHOD = ("Student-t interval over seeds crossed with test trajectories (two-way random effects, "
               "Satterthwaite df)")
PROPORTION_METHOD = "Wilson interval at the seeds-by-episodes design's effective sample size"


def t_quantile(p: float, df: np.ndarray | float) -> np.ndarray:
    """Student's t quantile: ``scipy.stats.t.ppf(p, df)`` to the bit (its ``_ppf`` is this special
    function) without the distribution object's argument handling, 18x faster a call; the df
    bisection calls it 60 times for every interval a report prints."""
    return special.stdtrit(df, p)


@dataclass(frozen=True)
class Components:
    """Mean squares of a (seeds x units) table, the quantities its interval is made of."""

    k: int              # seeds
    units: int          # test units every seed has
    w2: float           # sum of the squared unit weights
    seed_var: float     # spread (ddof=1) of the seed means: estimates sa2 + W2 sc2
    unit_var: float     # spread (ddof=1) of the unit means over seeds: estimates sb2 + sc2 / k
    residual: float     # two-way residual mean square: estimates sc2

    def variance(self, k: int | None = None, fiducial_seeds: int = FIDUCIAL_SEEDS,
                 floor: bool = True, calibrated: bool = True) -> tuple[float, float]:
        """(variance of the estimate, its df) for a study of ``k`` seeds (default: this one's) on
        the same test set: this study's own as its mean's interval uses them (``mean_variance``:
        the fiducial df up to ``fiducial_seeds`` seeds, ``calibrated`` or at its nominal level;
        0: Satterthwaite's df throughout, as the proportions use, with ``floor=False``: their
        Wilson interval is never zero-wide), or
        projected to another ``k`` with the variance components floored at zero."""
        k_now, k = self.k, self.k if k is None else k
        if k == k_now:
            var, df = mean_variance(self.k, self.units, self.w2, self.seed_var, self.unit_var, self.residual,
                                    fiducial_seeds=fiducial_seeds, floor=floor, calibrated=calibrated)
            return float(np.squeeze(var)), float(np.squeeze(df))
        # projected to k seeds: each component at the df it was measured with
        sc2 = self.residual
        sa2 = max(self.seed_var - self.w2 * sc2, 0.0)
        sb2 = max(self.unit_var - sc2 / k_now, 0.0)
        terms = [(sa2 / k, k_now - 1), (self.w2 * sb2, self.units - 1),
                 (self.w2 * sc2 / k, (k_now - 1) * (self.units - 1))]
        var = sum(t for t, _ in terms)
        denom = sum(t * t / df for t, df in terms if t != 0)
        return var, (var * var / denom if denom > 0 else math.inf)


def measured_variance(k: int, units: int, w2: np.ndarray | float, seed_var: np.ndarray | float,
                      unit_var: np.ndarray | float, residual: np.ndarray | float,
                      floor: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The estimate's variance and degrees of freedom from a study's mean squares (arrays: one per
    study): ``seed_var / k + W2 (unit_var - residual / k)``, never below half its seed term, with
    Satterthwaite's df. Two small-sample corrections, each chosen by bench_coverage's simulation:
    the trajectory part may be negative (truncating it at zero biases the variance up where the
    test set adds little), and the df see the seed term at its median-unbiased size
    ``(k - 1) / chi2.ppf(0.5, k - 1)`` times its estimate (2.2 with two seeds): a one-df mean
    square falls below half its mean half the time, and plain Satterthwaite then takes the seed
    term as negligible and the df as large exactly when it is underestimated. ``floor``: a
    variance that comes out zero takes the units' term (below); off for the proportions, whose
    Wilson interval has a width of its own."""
    seed_term = np.asarray(seed_var, dtype=float) / k
    unit_term = w2 * np.asarray(unit_var, dtype=float)
    resid_term = w2 * np.asarray(residual, dtype=float) / k
    var = np.maximum(seed_term + unit_term - resid_term, seed_term / 2)
    seed_df_term = seed_term * (k - 1) / stats.chi2.ppf(0.5, k - 1)
    keep = unit_term > resid_term
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = seed_df_term ** 2 / (k - 1) + np.where(keep, unit_term ** 2 / (units - 1)
                                                       + resid_term ** 2 / ((k - 1) * (units - 1)), 0.0)
        total = seed_df_term + np.where(keep, unit_term - resid_term, 0.0)
        df = np.where(denom > 0, total * total / denom, np.inf)
    # no combination has fewer df than its least-measured term (the subtracted residual could
    # otherwise drive them towards 0 where the trajectory part nearly cancels)
    df = np.maximum(df, min(k - 1, units - 1))
    if not floor:
        return var, df
    # seeds that tie on their means (common with 0/1 or count outcomes) leave no seed term, and the
    # estimate is zero (within rounding: tied means come out ~1e-34 apart) where the units' term
    # falls below the residual's; a zero seed spread is no certainty while the test set is finite,
    # so such a study gets the units' own term, at its df (the residual's where the units' means
    # agree too; nothing for a constant table)
    by_units = unit_term > 0
    lowest = np.where(by_units, unit_term, resid_term)
    zero = (var <= ROUNDING * (seed_term + unit_term + resid_term)) & (lowest > 0)
    return np.where(zero, lowest, var), np.where(zero, np.where(by_units, units - 1, (k - 1) * (units - 1)), df)


ROUNDING = 1e-12   # a mean square this small beside the others is zero, not a measured spread


FIDUCIAL_DRAWS = 2000


@functools.lru_cache(maxsize=64)
def _pivot_draws(k: int, units: int, draws: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each mean square's ``df / chi2_df`` at the midpoints of ``draws`` equal-probability strata
    (a quadrature over the seed term's chi-square, whose one df gives the pivot its heavy tail),
    the other two in a fixed shuffled order (PCG64 from a fixed seed is the same on every
    machine, so a printed interval is too)."""
    rng = np.random.default_rng(20_230_611)
    mid = (np.arange(draws) + 0.5) / draws
    dfs = (k - 1, units - 1, (k - 1) * (units - 1))
    return tuple(df / stats.chi2.ppf(mid if i == 0 else rng.permutation(mid), df) for i, df in enumerate(dfs))


def _v_star(seed_term: np.ndarray, unit_term: np.ndarray, resid_term: np.ndarray,
            pivots: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """(studies, draws) draws of the generalized pivot V*, floored at half its seed part."""
    s1, s2, s3 = pivots
    seed_part = seed_term[:, None] * s1
    return np.maximum(seed_part + unit_term[:, None] * s2 - resid_term[:, None] * s3, seed_part / 2)


def _fiducial_quantile(k: int, units: int, seed_term: np.ndarray, unit_term: np.ndarray, resid_term: np.ndarray,
                       scale: np.ndarray, level: np.ndarray, draws: int = FIDUCIAL_DRAWS) -> np.ndarray:
    """Per study, the ``q`` with ``P(|Z| sqrt(V*) <= q scale) = level`` (``fiducial_df``'s V*)."""
    v_star = _v_star(seed_term, unit_term, resid_term, _pivot_draws(k, units, draws))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = scale[:, None] / np.sqrt(v_star)
    lo, hi = np.full(len(scale), math.log(1e-3)), np.full(len(scale), math.log(1e4))
    for _ in range(32):   # bisection on log q (to 1e-8 relative)
        mid = (lo + hi) / 2
        covered = _pivot_level(np.exp(mid), ratio) >= level
        lo, hi = np.where(covered, lo, mid), np.where(covered, mid, hi)
    return np.exp((lo + hi) / 2)


def _pivot_level(q: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Per study, ``P(|Z| sqrt(V*) <= q scale) = mean over draws of 2 Phi(q ratio) - 1``, where
    ``ratio`` (studies, draws) is ``scale / sqrt(V*)``: the fiducial level of a half-width ``q scale``."""
    return np.mean(2 * special.ndtr(q[:, None] * ratio) - 1, axis=1)


def fiducial_df(k: int, units: int, w2: np.ndarray | float, seed_var: np.ndarray | float,
                unit_var: np.ndarray | float, residual: np.ndarray | float, var: np.ndarray,
                confidence: float = CONFIDENCE, draws: int = FIDUCIAL_DRAWS,
                calibrated: bool = True) -> np.ndarray:
    """The df whose t quantile times ``sqrt(var)`` is the generalized (fiducial) interval's
    half-width (Weerahandi 1993; Hannig, Iyer and Patterson 2006): a quantile of
    ``|Z| sqrt(V*)``, ``V* = seed_term S1 + unit_term S2 - resid_term S3`` with each
    ``S = df / chi2_df``, floored at half its seed part as ``measured_variance`` is; ``Z`` is
    integrated out exactly. With two seeds the seed mean square has one df; the fiducial
    interval integrates over its chi-square instead of judging its size from the one draw, so it
    is not liberal where the seed term dominates (Satterthwaite's df, even corrected, covered 90%
    there). At its nominal level it is conservative where the seed term is small (up to 99%);
    ``calibrated`` takes the quantile at ``calibrated_level`` instead, the level that covers
    ``confidence`` at the seed term's upper confidence bound. A quantile below the normal one
    gives infinite df (the normal interval: wider, never narrower)."""
    seed_term = np.atleast_1d(np.asarray(seed_var, dtype=float) / k)
    unit_term = np.atleast_1d(w2 * np.asarray(unit_var, dtype=float))
    resid_term = np.atleast_1d(w2 * np.asarray(residual, dtype=float) / k)
    scale = np.sqrt(np.atleast_1d(np.asarray(var, dtype=float)))
    level = (calibrated_level(k, units, seed_term, unit_term, resid_term, confidence) if calibrated
             else np.full(len(scale), confidence))
    q = _fiducial_quantile(k, units, seed_term, unit_term, resid_term, scale, level, draws)
    return _df_of_quantile(np.where(scale > 0, q, np.nan), confidence)


# The calibration (Loh 1987, "Calibrating confidence coefficients", JASA): the fiducial level that
# covers `confidence` in studies of known components, tabulated over the seed term's share of the
# variance beyond the residual's (d) and the residual term's share (c), each study normalised to
# variance 1; looked up at the seed term's one-sided CALIBRATION_BOUND upper confidence bound, the
# side where too low a level would be liberal (Berger and Boos 1994: the nuisance parameter at the
# edge of its confidence set, not at its one-df estimate, which is small half the time)
CALIBRATION_BOUND = 0.85
CALIBRATION_STUDIES = 2000
_SHARES_D = np.linspace(0.0, 1.0, 11)
_SHARES_C = np.linspace(0.0, 1.0, 6)


CALIBRATION_SEED = 19_870_301


@functools.lru_cache(maxsize=16)
def standard_studies(k: int, units: int, studies: int, seed: int = CALIBRATION_SEED
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each mean square's ``chi2_df / df`` and ``|Z|`` for ``studies`` balanced normal studies (the
    calibration's fixed PCG64 seed by default: one table on every machine, and every node of it
    from the same studies, so it is smooth)."""
    rng = np.random.default_rng(seed)
    dfs = (k - 1, units - 1, (k - 1) * (units - 1))
    x1, x2, x3 = (rng.chisquare(df, studies) / df for df in dfs)
    return x1, x2, x3, np.abs(rng.standard_normal(studies))


@functools.lru_cache(maxsize=4096)
def _calibration_node(k: int, units: int, d_index: int, c_index: int, confidence: float) -> float:
    """The fiducial level that covers ``confidence`` of the studies at one node of the table."""
    d = float(_SHARES_D[d_index])
    c = min(float(_SHARES_C[c_index]), 1.0 - d)   # the unit term's mean is at least the residual's
    if d == 0.0 and c == 0.0:   # the units' term alone: the pivot is Student-t on its df, exact
        return confidence
    x1, x2, x3, y = standard_studies(k, units, CALIBRATION_STUDIES)
    seed_term, unit_term, resid_term = (d + c) * x1, (1.0 - d) * x2, c * x3
    pivots = _pivot_draws(k, units, FIDUCIAL_DRAWS)
    level = np.empty(len(y))   # the fiducial level at which a study's interval just reaches the truth
    for start in range(0, len(y), 250):
        part = slice(start, start + 250)
        v_star = _v_star(seed_term[part], unit_term[part], resid_term[part], pivots)
        with np.errstate(divide="ignore"):
            level[part] = _pivot_level(y[part], 1 / np.sqrt(v_star))
    return float(np.quantile(level, confidence))


# the test units the table holds (a scenario's 3 trajectories, the demo's 15, 60): others interpolate
# linearly in 1 / (units - 1) between their neighbours, and beyond the last take the last
CALIBRATION_UNITS = (2, 3, 4, 5, 6, 8, 10, 15, 20, 30, 45, 60, 90, 120)


@functools.lru_cache(maxsize=64)
def calibration_table(k: int, units: int, confidence: float = CONFIDENCE) -> np.ndarray:
    """The (d, c) table of calibrated levels for ``k`` seeds and ``units`` test units (read-only):
    the shipped one (n2n/analysis/calibration_table.py, written by ``write_calibration_table``)
    where it has these, else computed node by node here (the same numbers)."""
    shipped = LEVELS.get((k, units)) if confidence == CONFIDENCE else None
    table = (np.asarray(shipped, dtype=float) if shipped is not None else
             np.array([[_calibration_node(k, units, i, j, confidence) for j in range(len(_SHARES_C))]
                       for i in range(len(_SHARES_D))]))
    table.flags.writeable = False
    return table


def _units_weights(units: int) -> list[tuple[int, float]]:
    """The table's units either side of ``units`` and their weights (linear in 1 / (units - 1))."""
    grid = CALIBRATION_UNITS
    if units in grid or units >= grid[-1]:
        return [(min(units, grid[-1]), 1.0)]
    if units < grid[0]:
        raise ValueError(f"no calibration with {units} test unit(s); need at least {grid[0]}")
    hi = next(u for u in grid if u > units)
    lo = grid[grid.index(hi) - 1]
    x, x0, x1 = 1 / (units - 1), 1 / (lo - 1), 1 / (hi - 1)
    t = (x0 - x) / (x0 - x1)
    return [(lo, 1 - t), (hi, t)]


def calibrated_level(k: int, units: int, seed_term: np.ndarray, unit_term: np.ndarray, resid_term: np.ndarray,
                     confidence: float = CONFIDENCE) -> np.ndarray:
    """Per study, the fiducial level that covers ``confidence`` (bilinear in the table's shares,
    linear in 1 / (units - 1) between its units) at the seed term's ``CALIBRATION_BOUND`` upper
    confidence bound ``seed_term (k-1) / chi2.ppf(1 - bound, k-1)`` (28 times its one-df estimate
    with two seeds). ``confidence`` itself where the bounded variance is not positive (the floors of
    ``measured_variance`` then decide)."""
    seed_term, unit_term, resid_term = (np.atleast_1d(np.asarray(t, dtype=float)) for t in
                                        (seed_term, unit_term, resid_term))
    bounded = seed_term * (k - 1) / stats.chi2.ppf(1 - CALIBRATION_BOUND, k - 1)
    total = np.maximum(bounded + unit_term - resid_term, bounded / 2)
    ok = total > 0
    safe = np.where(ok, total, 1.0)
    d = np.clip(np.maximum(bounded - resid_term, 0.0) / safe, 0.0, 1.0) / _SHARES_D[1]
    c = np.clip(resid_term / safe, 0.0, 1.0) / _SHARES_C[1]
    i0 = np.minimum(d.astype(int), len(_SHARES_D) - 2)
    j0 = np.minimum(c.astype(int), len(_SHARES_C) - 2)
    td, tc = d - i0, c - j0
    table = sum(w * calibration_table(k, u, confidence) for u, w in _units_weights(units))
    level = ((1 - td) * (1 - tc) * table[i0, j0] + td * (1 - tc) * table[i0 + 1, j0]
             + (1 - td) * tc * table[i0, j0 + 1] + td * tc * table[i0 + 1, j0 + 1])
    return np.where(ok, level, confidence)


def _df_of_quantile(q: np.ndarray, confidence: float) -> np.ndarray:
    """The df at which the two-sided t quantile is ``q`` (bisection on log df; inf where ``q`` is
    at or below the normal quantile)."""
    p = (1 + confidence) / 2
    lo, hi = np.full(q.shape, math.log(0.05)), np.full(q.shape, math.log(1e7))
    for _ in range(60):
        mid = (lo + hi) / 2
        above = t_quantile(p, np.exp(mid)) > q
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    df = np.exp((lo + hi) / 2)
    return np.where(q <= stats.norm.ppf(p), np.inf, np.where(np.isfinite(q), df, np.nan))


def mean_variance(k: int, units: int, w2: np.ndarray | float, seed_var: np.ndarray | float,
                  unit_var: np.ndarray | float, residual: np.ndarray | float,
                  confidence: float = CONFIDENCE, fiducial_seeds: int = FIDUCIAL_SEEDS,
                  floor: bool = True, calibrated: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The variance and df a mean's interval uses: ``measured_variance``, with the df of the
    calibrated fiducial interval for studies of at most ``fiducial_seeds`` seeds (0: Satterthwaite's
    df throughout, what bench_coverage compares it with; the paired rate differences use it at
    every k; ``calibrated=False``: the fiducial at its nominal level, as n2n printed it before). A
    zero variance (a constant table) keeps its df: no interval is made of it."""
    var, df = measured_variance(k, units, w2, seed_var, unit_var, residual, floor)
    if k <= fiducial_seeds:
        fid = fiducial_df(k, units, w2, seed_var, unit_var, residual, var, confidence,
                          calibrated=calibrated).reshape(np.shape(var))
        df = np.where(np.asarray(var) > 0, fid, df)
    return var, df


def batch_mean_intervals(z: np.ndarray, weights: np.ndarray, confidence: float = CONFIDENCE,
                         fiducial: bool = True, calibrated: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``crossed_mean_interval`` for many complete studies at once: ``z`` (studies, seeds, units),
    ``weights`` (studies, units); returns each study's estimate and half-width (``fiducial`` and
    ``calibrated`` False: the intervals bench_coverage compares n2n's with)."""
    z = np.asarray(z, dtype=float)
    b, k, units = z.shape
    w = np.asarray(weights, dtype=float)
    w = w / w.sum(axis=1, keepdims=True)
    seed_means = np.einsum("bsj,bj->bs", z, w)
    unit_means = z.mean(axis=1)
    resid = z - z.mean(axis=2, keepdims=True) - unit_means[:, None, :] + z.mean(axis=(1, 2))[:, None, None]
    var, df = mean_variance(k, units, (w * w).sum(axis=1), seed_means.var(axis=1, ddof=1),
                            unit_means.var(axis=1, ddof=1),
                            (resid * resid).sum(axis=(1, 2)) / ((k - 1) * (units - 1)), confidence,
                            FIDUCIAL_SEEDS if fiducial else 0, calibrated=calibrated)
    return seed_means.mean(axis=1), t_quantile((1 + confidence) / 2, df) * np.sqrt(var)


@dataclass(frozen=True)
class Interval:
    """An estimate and its two-sided interval; ``low``/``high`` None where it is not estimable
    (one seed, or one test unit)."""

    estimate: float
    low: float | None
    high: float | None
    seeds: int
    units: int
    method: str
    df: float | None = None
    components: Components | None = None

    def excludes(self, value: float = 0.0) -> bool | None:
        if self.low is None or self.high is None:
            return None
        return self.low > value or self.high < value

    def text(self, digits: int = 3) -> str:
        if self.low is None or self.high is None:
            return f"{self.estimate:.{digits}f}"
        return f"{self.estimate:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def _table(values: np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The units every seed has (a unit missing for one seed is dropped) and their weights."""
    z = np.asarray(values, dtype=float)
    if z.ndim != 2:
        raise ValueError(f"need a (seeds, units) table, got shape {z.shape}")
    keep = ~np.isnan(z).any(axis=0)
    w = np.ones(z.shape[1]) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (z.shape[1],) or (w < 0).any():
        raise ValueError(f"need {z.shape[1]} non-negative unit weights, got {w.shape}")
    keep &= w > 0
    z, w = z[:, keep], w[keep]
    return z, (w / w.sum() if len(w) else w)


def components(values: np.ndarray, weights: np.ndarray | None = None) -> Components | None:
    """The mean squares of a (seeds, units) table; None with fewer than 2 seeds or 2 units."""
    z, w = _table(values, weights)
    k, units = z.shape
    if k < 2 or units < 2:
        return None
    seed_means = z @ w
    unit_means = z.mean(axis=0)
    resid = z - z.mean(axis=1, keepdims=True) - unit_means[None, :] + z.mean()
    # equal means come out a few ulps apart: a mean square within rounding of the values is zero
    noise = (ROUNDING * float(np.abs(z).max())) ** 2
    squares = (seed_means.var(ddof=1), unit_means.var(ddof=1), (resid * resid).sum() / ((k - 1) * (units - 1)))
    return Components(k, units, float((w * w).sum()), *(float(m) if m > noise else 0.0 for m in squares))


def crossed_mean_interval(values: np.ndarray, weights: np.ndarray | None = None,
                          confidence: float = CONFIDENCE, bounds: tuple[float, float] | None = None,
                          fiducial_seeds: int = FIDUCIAL_SEEDS, method: str = MEAN_METHOD,
                          calibrated: bool = True) -> Interval:
    """The interval of the mean over seeds of ``values`` (seeds, units; NaN: missing) weighted by
    ``weights`` per unit (default equal): estimate +- t_df * sqrt(Var) as in the module's model
    (the fiducial df up to ``fiducial_seeds`` seeds, ``calibrated`` or at the nominal level), cut to ``bounds``, the quantity's possible
    range (which holds the truth, so cutting there leaves the coverage as it is: an SPL interval
    never passes 1, a distance's never 0). A table with one value throughout has no interval: it
    measures no spread of any kind."""
    z, w = _table(values, weights)
    k, units = z.shape
    if units == 0:
        raise ValueError("no test unit is present for every seed")
    estimate = float((z @ w).mean())
    comp = components(z, w)
    if comp is None:
        return Interval(estimate, None, None, k, units, method)
    var, df = comp.variance(fiducial_seeds=fiducial_seeds, calibrated=calibrated)
    if not var > 0:
        return Interval(estimate, None, None, k, units, method, None, comp)
    half = float(t_quantile((1 + confidence) / 2, df)) * math.sqrt(var)
    low, high = estimate - half, estimate + half
    if bounds is not None:
        low, high = max(low, bounds[0]), min(high, bounds[1])
    return Interval(estimate, low, high, k, units, method, df, comp)


def wilson(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float] | None:
    """The Wilson score interval of ``successes`` in ``n`` trials; None for no trial."""
    if n <= 0:
        return None
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def _wilson_at(p: float, n_eff: float, q: float) -> tuple[float, float]:
    """Wilson's score interval at a real-valued effective size ``n_eff`` and quantile ``q`` (the
    survey form; scipy's binomtest takes integer counts only)."""
    q2n = q * q / n_eff
    centre = (p + q2n / 2) / (1 + q2n)
    half = q * math.sqrt(p * (1 - p) / n_eff + q2n / (4 * n_eff)) / (1 + q2n)
    return max(0.0, centre - half), min(1.0, centre + half)


def proportion_interval(outcomes: np.ndarray, confidence: float = CONFIDENCE) -> Interval:
    """The interval of a success rate from (seeds, episodes) outcomes of 0/1, the same episodes
    for every seed (NaN: not run)."""
    z, w = _table(outcomes, None)
    k, units = z.shape
    if units == 0:
        raise ValueError("no episode is present for every seed")
    p = float(z.mean())
    if k == 1:
        low, high = wilson(int(round(z.sum())), units, confidence)
        return Interval(p, low, high, 1, units, "Wilson score interval")
    comp = components(z, w)
    n = k * units
    var, df = comp.variance(fiducial_seeds=0, floor=False) if comp is not None else (0.0, math.inf)
    binomial = p * (1 - p) / n
    deff = max(1.0, var / binomial) if binomial > 0 else 1.0
    q = float(t_quantile((1 + confidence) / 2, df)) if math.isfinite(df) else float(stats.norm.ppf((1 + confidence) / 2))
    low, high = _wilson_at(p, n / deff, q)
    return Interval(p, low, high, k, units, PROPORTION_METHOD, df, comp)


def seeds_to_resolve(interval: Interval, confidence: float = CONFIDENCE, power: float = POWER,
                     most: int = MOST_SEEDS) -> float | None:
    """The least number of seeds (on this test set) whose paired interval would exclude zero with
    probability ``power`` at this difference and these variance components: the least k with
    ``|d| / sqrt(Var(k)) >= t_{(1+c)/2, df} + t_{power, df}``. ``math.inf`` where no number of
    seeds can (the test set's own variance is too large: more test trajectories would); None
    where nothing is measured (one seed, no difference)."""
    comp, effect = interval.components, interval.estimate
    if comp is None or effect == 0 or not math.isfinite(effect):
        return None

    def resolves(k: int) -> bool:
        var, df = comp.variance(k)
        if var <= 0:
            return True
        need = t_quantile((1 + confidence) / 2, df) + t_quantile(power, df)
        return abs(effect) / math.sqrt(var) >= need

    if not resolves(most):
        return math.inf
    lo, hi = 1, most
    while hi - lo > 1:  # monotone in k: the variance falls and the df rise with k
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if resolves(mid) else (mid, hi)
    return float(max(hi, 2))


def write_calibration_table() -> None:
    """Compute every shipped node again and rewrite n2n/analysis/calibration_table.py (atomically)."""
    from pathlib import Path

    from n2n.io import atomic_write_text

    path = Path(__file__).with_name("calibration_table.py")
    text = path.read_text()
    head = text.split("LEVELS: dict")[0]
    body = "LEVELS: dict[tuple[int, int], tuple[tuple[float, ...], ...]] = {\n"
    for k in range(2, FIDUCIAL_SEEDS + 1):
        for units in CALIBRATION_UNITS:
            rows = tuple(tuple(round(_calibration_node(k, units, i, j, CONFIDENCE), 6) for j in range(len(_SHARES_C)))
                         for i in range(len(_SHARES_D)))
            body += f"    {(k, units)}: (\n" + "".join(f"        {row},\n" for row in rows) + "    ),\n"
            print(f"k={k} units={units}", flush=True)
    atomic_write_text(path, head + body + "}\n")


if __name__ == "__main__":
    write_calibration_table()
