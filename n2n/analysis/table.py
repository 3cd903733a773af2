"""The Table 1 data model shared by ``n2n compare`` and its report: rows, cells with their seed
statistics, and paired differences against a reference variant. The metrics are the ones the rows hold (``n2n.analysis.metrics.metric_names``:
the registered metrics, each with its title, unit and direction), never a fixed list.

Cells are mean ± sample std (ddof=1) over seeds. Their 95% interval treats the study as what it
is, training seeds crossed with one shared test set whose trajectories are the units (a
trajectory's overlapping windows are not independent): ``n2n.analysis.intervals``. Without
per-trajectory values (a results.csv row without its predictions) a cell has no interval, since
one over the seed means alone ignores the test set's variance. Paired differences are variant
minus reference, paired by seed and by trajectory, so a negative difference means the variant is
better (lower) than the reference for a lower-is-better metric. A column's best mean (lowest, or
highest for a metric whose ``direction`` is ``higher``) is marked best only when its paired
interval against every other variant excludes zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from n2n.analysis.intervals import CONFIDENCE, Interval, crossed_mean_interval, seeds_to_resolve
from n2n.analysis.metrics import metric_info, metric_names, scenario_order

# The paper's names of the scenario ids. Every table, plot and line shows the id (the name the
# data, metrics.json and the CSVs use); this map is printed once beside them, to match the paper.
SCENARIO_TITLES = {"crowd": "Navigation in Crowds", "frontal_approach": "Frontal Approach",
                   "human_following": "Human Following", "narrow_passageway": "Narrow Passageway",
                   "intersection": "Intersection", "all": "All"}
# One meaning per mark, in every output (markdown and HTML show the best in bold instead).
BEST_MARK = "•"
SIGNIFICANT_MARK = "*"
RANDOM_MARK = "†"
NOT_CONVERGED_MARK = "‡"
# n2n.analysis.verify: a value in results.csv or metrics.json disagreed with the run's
# predictions.npz (the tables show the value recomputed from the predictions); a row with no
# intact predictions.npz to check it against (taken as written)
RECOMPUTED_MARK = "≠"
UNVERIFIED_MARK = "?"
PAIRED_NOTE = (f"Mean difference over the seeds both have, paired by seed and by test trajectory "
               f"[{CONFIDENCE:.0%} interval, seeds crossed with trajectories]; negative: lower (better) than the "
               f"reference; {SIGNIFICANT_MARK} the interval excludes zero; otherwise not separated, and n≈K: the seeds "
               "on this test set that would resolve a difference of this size (80% power), 'not by seeds': the test "
               "set's own variance is too large for any number of seeds (more test trajectories would).")


def scenario_names_text(scenarios: Sequence[str]) -> str:
    """One line naming the scenario ids shown as the paper names them."""
    named = [f"{s} = {SCENARIO_TITLES[s]}" for s in scenarios if s in SCENARIO_TITLES and s != "all"]
    return ("Scenarios (the paper's Table 1 names): " + "; ".join(named) + "; all = every test sample.") if named else ""


@dataclass
class ResultRow:
    variant: str
    seed: str
    scenario: str
    metrics: dict[str, float | None]
    n: int
    source: str
    training: dict[str, Any] | None = None  # steps, samples, train_seconds, train_gflop, converged


def _ci_text(low: float | None, high: float | None, digits: int) -> str:
    return "" if low is None or high is None else f" [{low:.{digits}f}, {high:.{digits}f}]"


@dataclass(frozen=True)
class UnitValues:
    """One run's metric on one scenario, per test trajectory: the units its interval is made of."""

    units: np.ndarray   # str (J,) trajectory names
    means: np.ndarray   # float (J,) the metric's mean over the trajectory's samples (NaN: none counted)
    counts: np.ndarray  # int (J,) samples counted


# (variant, seed, scenario, metric) -> that run's per-trajectory values
UnitTable = Mapping[tuple[str, str, str, str], UnitValues]


@dataclass
class Cell:
    mean: float | None
    std: float | None       # None with a single seed
    seeds: int
    n: int                  # samples, summed over seeds
    interval: Interval | None = None  # None: one seed, or no per-trajectory values

    @property
    def ci_low(self) -> float | None:
        return None if self.interval is None else self.interval.low

    @property
    def ci_high(self) -> float | None:
        return None if self.interval is None else self.interval.high

    def text(self, digits: int = 3) -> str:
        main, ci = self.lines(digits)
        return f"{main} {ci}" if ci else main

    def lines(self, digits: int = 3) -> tuple[str, str]:
        """(mean ± std, [95% interval]): a two-line cell; the interval is "" where there is none."""
        if self.mean is None:
            return "-", ""
        if self.std is None:
            return f"{self.mean:.{digits}f}", ""
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}", _ci_text(self.ci_low, self.ci_high, digits).strip()


@dataclass
class PairedCell:
    """``variant - reference`` over the seeds both have (and, with per-trajectory values, the
    trajectories both have)."""

    mean: float | None
    std: float | None        # of the per-seed differences; None with one seed
    seeds: list[str]
    interval: Interval | None = None

    @property
    def excludes_zero(self) -> bool | None:
        return None if self.interval is None else self.interval.excludes(0.0)

    @property
    def seeds_needed(self) -> float | None:
        """Seeds on this test set that would resolve this difference (power 0.8); inf: none would."""
        return None if self.interval is None else seeds_to_resolve(self.interval)

    def text(self, digits: int = 3) -> str:
        if self.mean is None:
            return "-"
        iv = self.interval
        if iv is None or iv.low is None:
            return f"{self.mean:+.{digits}f} ({len(self.seeds)} seed{'s' if len(self.seeds) != 1 else ''}, no interval)"
        return f"{self.mean:+.{digits}f}{_ci_text(iv.low, iv.high, digits)}{self._mark()}"

    def _mark(self) -> str:
        """`` *`` where the interval excludes zero, else `` n≈K`` (the seeds that would resolve it)."""
        if self.excludes_zero is None:
            return ""
        if self.excludes_zero:
            return f" {SIGNIFICANT_MARK}"
        return f" {need_text(self.seeds_needed)}" if self.seeds_needed is not None else ""

    def lines(self, digits: int = 3) -> tuple[str, str]:
        """(difference and its mark, [95% interval]): a two-line cell."""
        iv = self.interval
        if iv is None or iv.low is None:
            return self.text(digits), ""
        return f"{self.mean:+.{digits}f}{self._mark()}", _ci_text(iv.low, iv.high, digits).strip()


def need_text(seeds: float | None) -> str:
    """``n≈K`` seeds, or ``not by seeds`` where the test set's variance alone prevents it."""
    if seeds is None:
        return ""
    return "not by seeds" if math.isinf(seeds) else f"n≈{int(seeds)}"


@dataclass
class TrainingSummary:
    """A variant's training over its runs: means per run, and the runs that did not converge
    (stopped at the budget while improving, or diverged) or whose convergence is unknown."""

    runs: int
    steps: float | None
    samples: float | None
    seconds: float | None
    gflop: float | None
    not_converged: list[str]
    unknown: int  # runs that recorded no training (older stores, results.csv without the columns)
    diverged: list[str] = field(default_factory=list)
    incomplete: list[str] = field(default_factory=list)  # runs with a training stage without a record

    @property
    def converged(self) -> bool | None:
        """False with one run not converged or diverged; None with one unknown; else True."""
        if self.not_converged or self.diverged:
            return False
        return None if self.unknown or self.incomplete else True

    def flag(self) -> str:
        """results.csv's spelling (n2n.analysis.training_totals.FLAGS); "" when nothing was recorded."""
        if self.unknown == self.runs:
            return ""
        return "diverged" if self.diverged else {True: "true", False: "false", None: "unknown"}[self.converged]

    def converged_text(self) -> str:
        if self.unknown == self.runs:
            return "not recorded"
        if self.converged is None:
            if self.incomplete:
                return f"{NOT_CONVERGED_MARK} unknown ({', '.join(self.incomplete)})"
            return f"unknown ({self.unknown} run(s) not recorded)"
        if self.converged:
            return "yes"
        why = [*self.not_converged, *(f"{r} diverged" for r in self.diverged)]
        return f"{NOT_CONVERGED_MARK} no ({', '.join(why)})"

    @property
    def marked(self) -> bool:
        """Marked ‡: a run that did not converge, diverged, or lacks a stage's record."""
        return bool(self.not_converged or self.diverged or self.incomplete)

    def cells(self) -> list[str]:
        """runs, steps, samples, seconds, GFLOP, converged: as the training tables show them."""
        num = lambda x, digits: "-" if x is None else f"{x:,.{digits}f}"
        return [str(self.runs), num(self.steps, 0), num(self.samples, 0), num(self.seconds, 1), num(self.gflop, 1),
                self.converged_text()]


@dataclass(frozen=True)
class Separation:
    """A column's lowest mean: the best only where every other variant's paired interval against it
    excludes zero; else the closest variant it is not separated from, and that difference."""

    lowest: str
    separated: bool
    runner_up: str | None = None     # the closest variant not separated from it
    pair: PairedCell | None = None   # runner_up - lowest


@dataclass
class Table:
    variants: list[str]
    scenarios: list[str]
    metrics: tuple[str, ...]
    cells: dict[tuple[str, str, str], Cell]
    best: set[tuple[str, str, str]]
    seeds: dict[str, list[str]]
    reference: str | None = None
    paired: dict[tuple[str, str, str], PairedCell] = field(default_factory=dict)
    random_frozen: dict[str, list[str]] = field(default_factory=dict)  # variant -> "run: encoder" lines
    training: dict[str, TrainingSummary] = field(default_factory=dict)
    separation: dict[tuple[str, str], Separation] = field(default_factory=dict)  # (scenario, metric)
    recomputed: dict[str, list[str]] = field(default_factory=dict)  # variant -> mismatch lines (verify)
    unverified: dict[str, list[str]] = field(default_factory=dict)  # variant -> why its rows are unchecked

    def cell(self, variant: str, scenario: str, metric: str) -> Cell:
        return self.cells.get((variant, scenario, metric), Cell(None, None, 0, 0))

    def is_best(self, variant: str, scenario: str, metric: str) -> bool:
        return (variant, scenario, metric) in self.best

    def pair(self, variant: str, scenario: str, metric: str) -> PairedCell:
        return self.paired.get((variant, scenario, metric), PairedCell(None, None, []))

    def label(self, variant: str) -> str:
        """The variant's name, marked † when one of its runs has a frozen encoder with random
        weights, ‡ when one of its runs stopped at its budget while still improving, diverged, or
        has a stage without a training record, ≠ when a value of its inputs differed from its
        predictions, ? when one of its rows could not be checked."""
        marks = (RANDOM_MARK if self.random_frozen.get(variant) else "") + \
            (NOT_CONVERGED_MARK if self.training.get(variant) and self.training[variant].marked else "") + \
            (RECOMPUTED_MARK if self.recomputed.get(variant) else "") + \
            (UNVERIFIED_MARK if self.unverified.get(variant) else "")
        return f"{variant} {marks}" if marks else variant


def _unit_matrix(units: UnitTable, variant: str, seeds: Sequence[str], scen: str, metric: str,
                 names: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(seeds x trajectories) means, sample counts and trajectory names of ``variant``, laid on
    ``names`` (sorted; default: every trajectory its seeds have; NaN and count 0 where one has
    none); None where a seed has no per-trajectory values."""
    got = [units.get((variant, s, scen, metric)) for s in seeds]
    if not got or any(g is None for g in got):
        return None
    if names is None:
        names = np.array(sorted({str(u) for g in got for u in g.units}))
    z = np.full((len(seeds), len(names)), np.nan)
    n = np.zeros((len(seeds), len(names)))
    for i, g in enumerate(got):
        idx = np.searchsorted(names, np.asarray(g.units).astype(str))
        z[i, idx] = g.means
        n[i, idx] = g.counts
    z[n == 0] = np.nan
    return z, n, names


def _cell_interval(units: UnitTable | None, variant: str, seeds: Sequence[str], scen: str,
                   metric: str) -> Interval | None:
    got = None if units is None else _unit_matrix(units, variant, seeds, scen, metric)
    if got is None or len(seeds) < 2:
        return None
    z, n, _ = got
    floor = metric_info(metric).minimum  # errors and rates are never below zero (a plugin's may be)
    try:
        return crossed_mean_interval(z, n.mean(axis=0), bounds=None if floor is None else (floor, math.inf))
    except ValueError:  # no trajectory has the metric for every seed
        return None


def _paired_cell(by_seed: Mapping[str, ResultRow], ref_by_seed: Mapping[str, ResultRow], variant: str,
                 reference: str, scen: str, metric: str, units: UnitTable | None) -> PairedCell:
    """``variant - reference``: per seed, and with per-trajectory values the crossed interval of the
    differences paired by seed and trajectory."""
    common = [s for s in by_seed if s in ref_by_seed and by_seed[s].metrics.get(metric) is not None
              and ref_by_seed[s].metrics.get(metric) is not None]
    if not common:
        return PairedCell(None, None, [])
    diffs = np.array([by_seed[s].metrics[metric] - ref_by_seed[s].metrics[metric] for s in common], dtype=float)
    std = float(diffs.std(ddof=1)) if len(diffs) > 1 else None
    got = [None if units is None else units.get((v, s, scen, metric)) for v in (variant, reference) for s in common]
    if len(common) < 2 or any(g is None for g in got):
        return PairedCell(float(diffs.mean()), std, common)
    names = np.array(sorted({str(u) for g in got for u in g.units}))
    zv, nv, _ = _unit_matrix(units, variant, common, scen, metric, names)
    zr, nr, _ = _unit_matrix(units, reference, common, scen, metric, names)
    try:
        iv = crossed_mean_interval(zv - zr, (nv.mean(axis=0) + nr.mean(axis=0)) / 2)
    except ValueError:
        return PairedCell(float(diffs.mean()), std, common)
    return PairedCell(iv.estimate, std, common, iv)


def build_table(rows: Sequence[ResultRow], metrics: Sequence[str] | None = None, reference: str | None = None,
                units: UnitTable | None = None) -> Table:
    """Mean and std over seeds per (variant, scenario, metric), with ``units`` (per-trajectory
    values of every run) each cell's crossed 95% interval and each column's separated best; with
    ``reference``, every other variant's paired difference against it. ``metrics``: by default
    every registered metric the rows hold, in table order."""
    if metrics is None:
        metrics = metric_names(m for r in rows for m in r.metrics)
    variants: list[str] = []
    seeds: dict[str, list[str]] = {}
    groups: dict[tuple[str, str], dict[str, ResultRow]] = {}
    for r in rows:
        if r.variant not in variants:
            variants.append(r.variant)
        seeds.setdefault(r.variant, [])
        if r.seed not in seeds[r.variant]:
            seeds[r.variant].append(r.seed)
        groups.setdefault((r.variant, r.scenario), {})[r.seed] = r  # a repeated seed: the last row wins
    scenarios = scenario_order(s for _, s in groups)
    cells: dict[tuple[str, str, str], Cell] = {}
    for (variant, scen), by_seed in groups.items():
        for m in metrics:
            n = sum(r.n for r in by_seed.values())
            have = [(s, r.metrics[m]) for s, r in by_seed.items() if r.metrics.get(m) is not None
                    and not math.isnan(r.metrics[m])]
            if not have:
                cells[(variant, scen, m)] = Cell(None, None, 0, n)
                continue
            x = np.array([v for _, v in have], dtype=float)
            cells[(variant, scen, m)] = Cell(float(x.mean()), float(x.std(ddof=1)) if len(x) > 1 else None, len(x), n,
                                             _cell_interval(units, variant, [s for s, _ in have], scen, m))
    table = Table(variants, scenarios, tuple(metrics), cells, set(), seeds, reference,
                  training=summarise_training(rows))
    for scen in scenarios:
        for m in metrics:
            sep = _separation(table, groups, scen, m, units)
            if sep is not None:
                table.separation[(scen, m)] = sep
                if sep.separated:
                    table.best.add((sep.lowest, scen, m))
    if reference is not None:
        for v in variants:
            if v == reference:
                continue
            for scen in scenarios:
                for m in metrics:
                    table.paired[(v, scen, m)] = _paired_cell(groups.get((v, scen), {}), groups.get((reference, scen), {}),
                                                              v, reference, scen, m, units)
    return table


def _separation(table: Table, groups: Mapping[tuple[str, str], Mapping[str, ResultRow]], scen: str, metric: str,
                units: UnitTable | None) -> Separation | None:
    """Whether the column's best mean (the lowest, or the highest where higher is better) is
    separated from every other variant (each paired 95% interval excludes zero: an
    intersection-union test, valid without a multiplicity correction)."""
    means = {v: table.cells[(v, scen, metric)].mean for v in table.variants
             if (v, scen, metric) in table.cells and table.cells[(v, scen, metric)].mean is not None}
    if not means:
        return None
    sign = 1.0 if metric_info(metric).lower_is_better else -1.0  # distances from the best are positive
    lowest = min(means, key=lambda v: sign * means[v])
    if len(means) == 1:
        return None
    close: list[tuple[float, str, PairedCell]] = []
    for v in means:
        if v == lowest:
            continue
        pc = _paired_cell(groups.get((v, scen), {}), groups.get((lowest, scen), {}), v, lowest, scen, metric, units)
        if not pc.excludes_zero:
            close.append((sign * (means[v] - means[lowest]), v, pc))
    if not close:
        return Separation(lowest, True)
    _, runner_up, pc = min(close, key=lambda c: c[0])
    return Separation(lowest, False, runner_up, pc)


def summarise_training(rows: Sequence[ResultRow]) -> dict[str, TrainingSummary]:
    """Per variant: mean steps, samples, seconds and GFLOP per run, and its unconverged runs."""
    per_run: dict[str, dict[str, dict[str, Any] | None]] = {}
    for r in rows:
        per_run.setdefault(r.variant, {})[r.seed] = r.training
    out = {}
    for variant, runs in per_run.items():
        known = [t for t in runs.values() if t and t.get("converged") is not None]

        def mean(key: str) -> float | None:
            vals = [float(t[key]) for t in known if t.get(key) is not None]
            return sum(vals) / len(vals) if vals else None

        def which(keep) -> list[str]:
            return [f"seed {seed}" for seed, t in runs.items() if t and keep(t)]

        out[variant] = TrainingSummary(
            len(runs), mean("steps"), mean("samples"), mean("train_seconds"), mean("train_gflop"),
            which(lambda t: t.get("converged") is False and not t.get("diverged")),
            sum(1 for t in runs.values() if not t), which(lambda t: t.get("diverged")),
            which(lambda t: t.get("converged") is None))
    return out
