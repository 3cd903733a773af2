"""How often an interval method covers the truth, by simulating studies shaped like a real one.

A simulated open-loop study has ``k`` training seeds, each evaluated on the same ``J`` test
trajectories of overlapping windows: per window, ``y = mu + a[s] + b[j] + c[s, j] + e[s, j, w]``,
the window errors an AR(1) series along the trajectory (neighbouring windows share most of their
frames). The variance components come from a finished sweep (``estimate_components``), so the
coverage printed is the coverage of a study like that one. A simulated closed-loop study has ``k``
seeds crossed with the same ``E`` episodes, each outcome Bernoulli with a logit-normal seed and
episode effect. ``benchmarks/bench_coverage.py`` prints both; a fast test runs a small version.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from n2n.analysis.intervals import (CONFIDENCE, batch_mean_intervals, components, crossed_mean_interval,
                                    mean_variance, proportion_interval, standard_studies, t_quantile)

# A method: (per-window values per seed, trajectory index per window) -> (low, high), or None
Method = Callable[[list[np.ndarray], np.ndarray], "tuple[float, float] | None"]


@dataclass(frozen=True)
class StudyShape:
    """Variance components of one metric, per test trajectory, and the windows' structure."""

    seed_sd: float        # sa: training seeds
    unit_sd: float        # sb: test trajectories (the difficulty every seed shares)
    interaction_sd: float  # sc: seed x trajectory
    window_sd: float      # within a trajectory, around its mean
    window_rho: float     # lag-1 correlation of neighbouring windows
    windows: int          # windows per trajectory (mean)
    label: str = ""


@dataclass(frozen=True)
class Coverage:
    hits: int
    studies: int

    @property
    def rate(self) -> float:
        return self.hits / self.studies if self.studies else float("nan")

    def text(self) -> str:
        return f"{100 * self.rate:.1f}%"


def estimate_shape(unit_means: np.ndarray, window_values: Sequence[Sequence[np.ndarray]], label: str = "") -> StudyShape:
    """Components from a (seeds, trajectories) table of trajectory means and, per seed and
    trajectory, the window values in frame order (for the within-trajectory sd and correlation)."""
    comp = components(unit_means)
    if comp is None:
        raise ValueError(f"{label}: need at least 2 seeds and 2 trajectories to estimate components")
    sc2 = comp.residual
    sa2 = max(comp.seed_var - comp.w2 * sc2, 0.0)
    sb2 = max(comp.unit_var - sc2 / comp.k, 0.0)
    resid, lag = [], []
    for per_seed in window_values:
        for w in per_seed:
            w = np.asarray(w, dtype=float)
            w = w[~np.isnan(w)]
            if len(w) < 3:
                continue
            r = w - w.mean()
            resid.append(r)
            lag.append((r[:-1], r[1:]))
    window_sd = float(np.sqrt(np.mean(np.concatenate(resid) ** 2))) if resid else 0.0
    x = np.concatenate([a for a, _ in lag]) if lag else np.zeros(0)
    y = np.concatenate([b for _, b in lag]) if lag else np.zeros(0)
    rho = float(np.clip((x * y).sum() / max((x * x).sum(), 1e-300), 0.0, 0.99)) if len(x) else 0.0
    windows = int(round(np.mean([len(w) for s in window_values for w in s]))) if window_values else 1
    # the trajectory means already hold the windows' own noise: take it out of the interaction
    own = window_sd ** 2 * _ar1_mean_factor(windows, rho) / windows
    return StudyShape(math.sqrt(sa2), math.sqrt(sb2), math.sqrt(max(sc2 - own, 0.0)), window_sd, rho, windows, label)


@functools.lru_cache(maxsize=65536)
def _ar1_mean_factor(n: int, rho: float) -> float:
    """Var(mean of n AR(1) values) * n / Var(value)."""
    if n <= 1 or rho == 0:
        return 1.0
    lags = np.arange(1, n)
    return float(1 + 2 * np.sum((1 - lags / n) * rho ** lags))


def simulate_windows(shape: StudyShape, k: int, units: int, rng: np.random.Generator,
                     mu: float = 0.0) -> tuple[list[np.ndarray], np.ndarray]:
    """One study: per seed the values of every window, and each window's trajectory index."""
    counts = np.maximum(2, rng.poisson(shape.windows, units))
    traj = np.repeat(np.arange(units), counts)
    a = rng.normal(0, shape.seed_sd, k)
    b = rng.normal(0, shape.unit_sd, units)
    c = rng.normal(0, shape.interaction_sd, (k, units))
    out = []
    for s in range(k):
        e = _ar1(rng, len(traj), shape.window_rho, shape.window_sd, starts=np.r_[0, np.cumsum(counts)[:-1]])
        out.append(mu + a[s] + b[traj] + c[s, traj] + e)
    return out, traj


def _ar1(rng: np.random.Generator, n: int, rho: float, sd: float, starts: np.ndarray) -> np.ndarray:
    """Stationary AR(1) noise restarted at every trajectory start."""
    eps = rng.normal(0, sd * math.sqrt(1 - rho * rho), n)
    x = np.empty(n)
    fresh = np.zeros(n, bool)
    fresh[starts] = True
    prev = 0.0
    for i in range(n):
        prev = rng.normal(0, sd) if fresh[i] else rho * prev + eps[i]
        x[i] = prev
    return x


def simulate_units(shape: StudyShape, k: int, units: int, rng: np.random.Generator,
                   studies: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``studies`` studies reduced to their (seeds, trajectories) means and window counts, drawn
    directly: a trajectory's mean of AR(1) windows is normal with the variance
    ``_ar1_mean_factor`` gives, so this is the window simulation's distribution of the table at a
    fraction of its cost. Shapes (studies, k, units) and (studies, units)."""
    counts = np.maximum(2, rng.poisson(shape.windows, (studies, units)))
    factor = np.vectorize(lambda n: _ar1_mean_factor(int(n), shape.window_rho))(counts)
    own = shape.window_sd * np.sqrt(factor / counts)
    z = (rng.normal(0, shape.seed_sd, (studies, k, 1)) + rng.normal(0, shape.unit_sd, (studies, 1, units))
         + rng.normal(0, shape.interaction_sd, (studies, k, units))
         + rng.normal(0, 1, (studies, k, units)) * own[:, None, :])
    return z, counts


def unit_coverage(shape: StudyShape, k: int, units: int, studies: int, seed: int = 0,
                  batch: int = 500, fiducial: bool = True, calibrated: bool = True) -> Coverage:
    """Coverage of n2n's crossed interval (``batch_mean_intervals``, the same arithmetic as
    ``crossed_mean_interval``; ``fiducial=False``: Satterthwaite's df at two and three seeds too;
    ``calibrated=False``: the fiducial interval at its nominal level) over studies drawn with
    ``simulate_units``."""
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, studies, batch):
        z, counts = simulate_units(shape, k, units, rng, min(batch, studies - start))
        estimate, half = batch_mean_intervals(z, counts, fiducial=fiducial, calibrated=calibrated)
        hits += int(np.sum(np.abs(estimate) <= half))
    return Coverage(hits, studies)


def unit_table(per_seed: list[np.ndarray], traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(seeds, trajectories) means and each trajectory's window count."""
    counts = np.bincount(traj)
    z = np.stack([np.bincount(traj, weights=v) / counts for v in per_seed])
    return z, counts


def crossed_method(per_seed: list[np.ndarray], traj: np.ndarray) -> tuple[float, float] | None:
    """n2n's interval: seeds crossed with trajectories (``crossed_mean_interval``)."""
    z, counts = unit_table(per_seed, traj)
    iv = crossed_mean_interval(z, counts)
    return None if iv.low is None else (iv.low, iv.high)


def seed_t_method(per_seed: list[np.ndarray], traj: np.ndarray) -> tuple[float, float] | None:
    """A Student-t interval over the seed means alone (ignores the shared test set)."""
    m = np.array([v.mean() for v in per_seed])
    if len(m) < 2:
        return None
    half = t_quantile((1 + CONFIDENCE) / 2, len(m) - 1) * m.std(ddof=1) / math.sqrt(len(m))
    return float(m.mean() - half), float(m.mean() + half)


def window_bootstrap_method(per_seed: list[np.ndarray], traj: np.ndarray, replicates: int = 400,
                            seed: int = 0) -> tuple[float, float] | None:
    """n2n's interval before this module: seeds, then windows within each seed, resampled as if
    every window were independent (a two-level percentile bootstrap)."""
    rng = np.random.default_rng(seed)
    k = len(per_seed)
    if k < 2:
        return None
    means = np.empty((replicates, k))
    for j, g in enumerate(per_seed):
        means[:, j] = g[rng.integers(0, len(g), size=(replicates, len(g)))].mean(axis=1)
    picks = rng.integers(0, k, size=(replicates, k))
    reps = np.take_along_axis(means, picks, axis=1).mean(axis=1)
    alpha = (1 - CONFIDENCE) / 2
    return float(np.quantile(reps, alpha)), float(np.quantile(reps, 1 - alpha))


def coverage(shape: StudyShape, k: int, units: int, studies: int, method: Method = crossed_method,
             seed: int = 0) -> Coverage:
    """The share of ``studies`` simulated studies whose interval covers the true mean (0)."""
    rng = np.random.default_rng(seed)
    hits = made = 0
    for _ in range(studies):
        per_seed, traj = simulate_windows(shape, k, units, rng)
        ci = method(per_seed, traj)
        if ci is None:
            continue
        made += 1
        hits += ci[0] <= 0.0 <= ci[1]
    return Coverage(hits, made)


@dataclass(frozen=True)
class BinaryShape:
    """A success rate's components on the logit scale: logit p = m + a[s] + b[e]."""

    logit_mean: float
    seed_sd: float
    episode_sd: float
    label: str = ""

    def true_rate(self, draws: int = 400_000, seed: int = 12345) -> float:
        rng = np.random.default_rng(seed)
        x = self.logit_mean + rng.normal(0, self.seed_sd, draws) + rng.normal(0, self.episode_sd, draws)
        return float(np.mean(1 / (1 + np.exp(-x))))


def binary_coverage(shape: BinaryShape, k: int, episodes: int, studies: int, seed: int = 0) -> Coverage:
    """Coverage of ``proportion_interval`` over simulated (seeds, episodes) outcome tables. With
    several seeds the truth is the policy's rate over training seeds and episodes; with one seed
    it is that trained model's own rate over episodes (all one seed can speak for)."""
    rng = np.random.default_rng(seed)
    truth = shape.true_rate()
    hits = made = 0
    for _ in range(studies):
        a = rng.normal(0, shape.seed_sd, k)
        logit = shape.logit_mean + a[:, None] + rng.normal(0, shape.episode_sd, episodes)[None, :]
        y = (rng.random((k, episodes)) < 1 / (1 + np.exp(-logit))).astype(float)
        iv = proportion_interval(y)
        if iv.low is None:
            continue
        if k == 1:
            b = rng.normal(0, shape.episode_sd, 20_000)
            truth = float(np.mean(1 / (1 + np.exp(-(shape.logit_mean + a[0] + b)))))
        made += 1
        hits += iv.low <= truth <= iv.high
    return Coverage(hits, made)


def paired_binary_coverage(variant: BinaryShape, reference: BinaryShape, k: int, episodes: int, studies: int,
                           seed: int = 0) -> Coverage:
    """Coverage of ``paired_rate_interval`` (n2n.analysis.closed_loop_study) over simulated pairs
    of (seeds, episodes) outcome tables: each variant its own seed effects, the same episodes for
    both with one episode effect for both (the same scene is as hard for either). The truth is the difference of the two policies' rates over
    training seeds and episodes. A study whose tables do not differ anywhere has no interval."""
    from n2n.analysis.closed_loop_study import paired_rate_interval

    rng = np.random.default_rng(seed)
    truth = variant.true_rate() - reference.true_rate()
    hits = made = 0
    for _ in range(studies):
        b = rng.normal(0, 1, episodes)
        tables = []
        for shape in (variant, reference):
            logit = shape.logit_mean + rng.normal(0, shape.seed_sd, k)[:, None] + shape.episode_sd * b[None, :]
            tables.append((rng.random((k, episodes)) < 1 / (1 + np.exp(-logit))).astype(float))
        iv = paired_rate_interval(tables[0] - tables[1])
        if iv.low is None:
            continue
        made += 1
        hits += iv.low <= truth <= iv.high
    return Coverage(hits, made)


# ----------------------------------------------------------------------------- shapes of a finished sweep

def run_windows(runs: Sequence, metric: str, scenario: str = "all") -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """(variant, seed) -> trajectory -> the metric's per-window values in frame order, from each
    run's predictions (``runs``: n2n.analysis.compare.RunRecord)."""
    from n2n.analysis.compare import load_run_samples

    out: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for key, rows in load_run_samples(runs).items():
        if scenario not in rows or metric not in rows[scenario][0]:
            continue
        values, traj, frame = rows[scenario]
        vals = np.asarray(values[metric], dtype=float)
        out[key] = {t: vals[traj == t][np.argsort(frame[traj == t], kind="stable")] for t in sorted(set(traj.tolist()))}
    return out


def sweep_shapes(windows: dict[tuple[str, str], dict[str, np.ndarray]], reference: str | None = None
                 ) -> tuple[list[StudyShape], list[StudyShape]]:
    """The study shape of every variant's cells, and of every variant's paired difference against
    ``reference`` (windows paired by seed, trajectory and position)."""
    by_variant: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for (variant, seed), trajs in windows.items():
        by_variant.setdefault(variant, {})[seed] = trajs

    def shape(per_seed: dict[str, dict[str, np.ndarray]], label: str) -> StudyShape | None:
        seeds = sorted(per_seed)
        names = sorted(set.intersection(*(set(per_seed[s]) for s in seeds))) if seeds else []
        if len(seeds) < 2 or len(names) < 2:
            return None
        z = np.array([[np.nanmean(per_seed[s][t]) if np.isfinite(per_seed[s][t]).any() else np.nan for t in names]
                      for s in seeds])
        keep = ~np.isnan(z).any(axis=0)
        return estimate_shape(z[:, keep], [[per_seed[s][t] for t, k in zip(names, keep) if k] for s in seeds], label)

    cells = [s for v, per_seed in by_variant.items() if (s := shape(per_seed, v)) is not None]
    pairs = []
    if reference is not None and reference in by_variant:
        ref = by_variant[reference]
        for v, per_seed in by_variant.items():
            if v == reference:
                continue
            diff = {s: {t: per_seed[s][t] - ref[s][t] for t in per_seed[s] if t in ref[s]
                        and len(ref[s][t]) == len(per_seed[s][t])} for s in per_seed if s in ref}
            got = shape(diff, f"{v} − {reference}")
            if got is not None:
                pairs.append(got)
    return cells, pairs


def share_coverage(k: int, units: int, seed_share: float, residual_share: float, studies: int, seed: int = 0,
                   calibrated: bool = True) -> Coverage:
    """Coverage of the crossed interval (``mean_variance``) on balanced normal studies drawn as their
    mean squares, with the variance of the mean 1: the seed term beyond the residual's is
    ``seed_share`` of it, the residual term ``residual_share`` (at most ``1 - seed_share``, the
    unit term's mean being at least the residual's), drawn as the calibration's table draws its
    own (``standard_studies``). Spans components no sweep has shown yet."""
    if not 0 <= residual_share <= 1 - seed_share:
        raise ValueError(f"need 0 <= residual_share <= 1 - seed_share, got {residual_share}, {seed_share}")
    x1, x2, x3, z = standard_studies(k, units, studies, seed)
    seed_term, unit_term, resid_term = (seed_share + residual_share) * x1, (1 - seed_share) * x2, residual_share * x3
    w2 = 1.0 / units
    var, df = mean_variance(k, units, w2, seed_term * k, unit_term / w2, resid_term * k / w2, calibrated=calibrated)
    half = t_quantile((1 + CONFIDENCE) / 2, df) * np.sqrt(var)
    return Coverage(int(np.sum(z <= half)), studies)
