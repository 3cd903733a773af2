"""The Table 1 data model shared by ``n2n compare`` and its report: rows, cells with their seed
statistics, and paired differences against a reference variant.

Cells are mean ± sample std (ddof=1) over seeds with a 95% Student-t interval of the mean
(``n2n.analysis.stats``). Paired differences are per seed (matched by seed name), variant minus
reference, so a negative difference means the variant is better (lower) than the reference.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Sequence


from n2n.analysis.metrics import scenario_order
from n2n.analysis.stats import CONFIDENCE, Summary, paired, summarize

METRICS = ("aoe", "ade", "fde", "collision")
TABLE1_METRICS = ("aoe", "ade", "fde")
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
PAIRED_NOTE = (f"Mean of the per-seed differences (seeds matched by name) [{CONFIDENCE:.0%} Student-t interval]; "
               f"negative: lower (better) than the reference; {SIGNIFICANT_MARK} the interval excludes zero; "
               "n≈K: the seeds that would resolve a difference of this size at this spread "
               "(80% power, two-sided 95%).")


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


@dataclass
class Cell:
    mean: float | None
    std: float | None       # None with a single seed
    seeds: int
    n: int                  # samples, summed over seeds
    ci_low: float | None = None   # 95% t-interval of the mean; None with a single seed
    ci_high: float | None = None

    def text(self, digits: int = 3) -> str:
        main, ci = self.lines(digits)
        return f"{main} {ci}" if ci else main

    def lines(self, digits: int = 3) -> tuple[str, str]:
        """(mean ± std, [95% interval]): a two-line cell; the interval is "" with one seed."""
        if self.mean is None:
            return "-", ""
        if self.std is None:
            return f"{self.mean:.{digits}f}", ""
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}", _ci_text(self.ci_low, self.ci_high, digits).strip()


@dataclass
class PairedCell:
    """``variant - reference`` over the seeds both have."""

    summary: Summary | None
    seeds: list[str]

    @property
    def excludes_zero(self) -> bool | None:
        return None if self.summary is None else self.summary.excludes_zero

    @functools.cached_property
    def seeds_needed(self) -> int | None:
        """Seeds that would resolve this difference at its observed size and spread (power 0.8)."""
        from n2n.analysis.bootstrap import seeds_to_resolve

        s = self.summary
        return None if s is None else seeds_to_resolve(s.mean, s.std)

    def text(self, digits: int = 3) -> str:
        s = self.summary
        if s is None:
            return "-"
        if s.ci_low is None:
            return f"{s.mean:+.{digits}f} (1 seed)"
        return f"{s.mean:+.{digits}f}{_ci_text(s.ci_low, s.ci_high, digits)}{self._mark()}"

    def _mark(self) -> str:
        """`` *`` where the interval excludes zero, else `` n≈K`` (the seeds that would resolve it)."""
        s, need = self.summary, self.seeds_needed
        if s is None or s.ci_low is None:
            return ""
        if s.excludes_zero:
            return f" {SIGNIFICANT_MARK}"
        return "" if need is None else (f" n>{need - 1}" if need > 1000 else f" n≈{need}")

    def lines(self, digits: int = 3) -> tuple[str, str]:
        """(difference and its mark, [95% interval]): a two-line cell."""
        s = self.summary
        if s is None or s.ci_low is None:
            return self.text(digits), ""
        return f"{s.mean:+.{digits}f}{self._mark()}", _ci_text(s.ci_low, s.ci_high, digits).strip()


@dataclass
class TrainingSummary:
    """A variant's training over its runs: means per run, and the runs that did not converge."""

    runs: int
    steps: float | None
    samples: float | None
    seconds: float | None
    gflop: float | None
    not_converged: list[str]
    unknown: int  # runs that recorded no training (older stores, results.csv without the columns)

    @property
    def converged(self) -> bool | None:
        if self.unknown == self.runs:
            return None
        return not self.not_converged

    def converged_text(self) -> str:
        if self.converged is None:
            return "not recorded"
        return "yes" if self.converged else f"{NOT_CONVERGED_MARK} no ({', '.join(self.not_converged)})"

    def cells(self) -> list[str]:
        """runs, steps, samples, seconds, GFLOP, converged: as the training tables show them."""
        num = lambda x, digits: "-" if x is None else f"{x:,.{digits}f}"
        return [str(self.runs), num(self.steps, 0), num(self.samples, 0), num(self.seconds, 1), num(self.gflop, 1),
                self.converged_text()]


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
    recomputed: dict[str, list[str]] = field(default_factory=dict)  # variant -> mismatch lines (verify)
    unverified: dict[str, list[str]] = field(default_factory=dict)  # variant -> why its rows are unchecked

    def cell(self, variant: str, scenario: str, metric: str) -> Cell:
        return self.cells.get((variant, scenario, metric), Cell(None, None, 0, 0))

    def is_best(self, variant: str, scenario: str, metric: str) -> bool:
        return (variant, scenario, metric) in self.best

    def pair(self, variant: str, scenario: str, metric: str) -> PairedCell:
        return self.paired.get((variant, scenario, metric), PairedCell(None, []))

    def label(self, variant: str) -> str:
        """The variant's name, marked † when one of its runs has a frozen encoder with random
        weights, ‡ when one of its runs stopped at its budget while still improving, ≠ when a value
        of its inputs differed from its predictions, ? when one of its rows could not be checked."""
        marks = (RANDOM_MARK if self.random_frozen.get(variant) else "") + \
            (NOT_CONVERGED_MARK if self.training.get(variant) and self.training[variant].not_converged else "") + \
            (RECOMPUTED_MARK if self.recomputed.get(variant) else "") + \
            (UNVERIFIED_MARK if self.unverified.get(variant) else "")
        return f"{variant} {marks}" if marks else variant


def build_table(rows: Sequence[ResultRow], metrics: Sequence[str] = METRICS, reference: str | None = None) -> Table:
    """Mean, std and 95% CI over seeds per (variant, scenario, metric); the best (lowest) mean per
    column; with ``reference``, every other variant's paired difference against it."""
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
            s = summarize([r.metrics.get(m) for r in by_seed.values()])
            cells[(variant, scen, m)] = Cell(None, None, 0, n) if s is None else \
                Cell(s.mean, s.std, s.k, n, s.ci_low, s.ci_high)
    best: set[tuple[str, str, str]] = set()
    for scen in scenarios:
        for m in metrics:
            means = {v: cells[(v, scen, m)].mean for v in variants
                     if (v, scen, m) in cells and cells[(v, scen, m)].mean is not None}
            if means:
                lo = min(means.values())
                best |= {(v, scen, m) for v, x in means.items() if x <= lo + 1e-12}
    pairs: dict[tuple[str, str, str], PairedCell] = {}
    if reference is not None:
        for v in variants:
            if v == reference:
                continue
            for scen in scenarios:
                ref = groups.get((reference, scen), {})
                mine = groups.get((v, scen), {})
                for m in metrics:
                    summary, common = paired({s: r.metrics.get(m) for s, r in mine.items()},
                                             {s: r.metrics.get(m) for s, r in ref.items()})
                    pairs[(v, scen, m)] = PairedCell(summary, common)
    return Table(variants, scenarios, tuple(metrics), cells, best, seeds, reference, pairs,
                 training=summarise_training(rows))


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

        bad = [f"seed {seed}" for seed, t in runs.items() if t and t.get("converged") is False]
        out[variant] = TrainingSummary(len(runs), mean("steps"), mean("samples"), mean("train_seconds"),
                                       mean("train_gflop"), bad, len(runs) - len(known))
    return out
