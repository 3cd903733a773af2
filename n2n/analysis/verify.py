"""Numbers tied to their predictions: every results.csv row and every run's metrics.json checked
against the run's eval ``predictions.npz``, for ``n2n compare`` and ``n2n runs verify``.

The source of truth is a run's ``predictions.npz`` while its size and SHA-256 still match the
record its eval stage wrote into ``stage.json`` when it finished (n2n.runner.pipeline's
``artifact_record``). From it every metric is recomputed per scenario and for ``all`` with the
metric plugins and parameters it was evaluated with (``compare.load_run_samples``) and averaged
as evaluation averages them (``metrics._mean``). A value that differs by more than ``REL_TOL`` is
a mismatch: one line naming the file, the run, the metric and both values; the recomputed value
replaces it, and the tables mark the variant ``≠``. A row without intact predictions to check it
against (no run folder, no predictions.npz, no recorded checksum, or a file changed since its
evaluation) is unverified: it stays as written and the tables mark the variant ``?``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Protocol, Sequence

import numpy as np

from n2n.analysis.metrics import _mean as counted_mean  # evaluation's average: NaN (excluded) samples skipped
from n2n.analysis.metrics import metric_names
from n2n.analysis.table import RECOMPUTED_MARK, UNVERIFIED_MARK, ResultRow, Table
from n2n.io import read_json_or_none

# results.csv is written with Python's shortest round-trip repr and compare's tables with 12
# significant digits (relative round-off <= 5e-12); a recomputation of the same file in another
# numpy build differs by ~1e-16. An edit by hand (0.420 -> 0.421 is 2.4e-3) is far above 1e-9.
REL_TOL = 1e-9
ABS_TOL = 1e-12  # a value of zero (no collision) against a rounded zero
PREDICTIONS = "predictions.npz"

SampleValues = Mapping[str, Mapping[str, np.ndarray]]  # scenario (and "all") -> metric -> per-sample values


class RunFiles(Protocol):
    """What a check needs of a run folder (n2n.analysis.compare.RunRecord)."""

    name: str
    variant: str
    seed: str

    @property
    def eval_dir(self) -> Path | None: ...

    def predictions_file(self) -> Path | None: ...


def agrees(said: float | None, recomputed: float | None) -> bool:
    """Whether a stored value is the recomputed one, up to the CSV's and JSON's round-off."""
    if said is None or recomputed is None:
        return said is None and recomputed is None
    return math.isclose(float(said), float(recomputed), rel_tol=REL_TOL, abs_tol=ABS_TOL)


def _fmt(value: float | None, metric: str) -> str:
    if value is None:
        return "-"
    return str(int(value)) if metric == "n" else f"{value:.12g}"


def split_source(source: str) -> tuple[str, int | None]:
    """A row's source, ``path`` or ``path:line``, as (path, line)."""
    head, _, tail = source.rpartition(":")
    return (head, int(tail)) if head and tail.isdigit() else (source, None)


@dataclass(frozen=True)
class Mismatch:
    """A stored value that its run's predictions do not give."""

    where: str                 # the file, with the line for a results.csv row
    run: str
    variant: str
    metric: str
    scenario: str
    said: float | None         # None with ``missing``: the file has no row for this scenario
    recomputed: float | None
    missing: bool = False

    def text(self) -> str:
        name = Path(split_source(self.where)[0]).name
        says = "has no row" if self.missing else f"says {_fmt(self.said, self.metric)}"
        return (f"{self.where} run {self.run} metric {self.metric} scenario {self.scenario}: {name} {says}, "
                f"{PREDICTIONS} gives {_fmt(self.recomputed, self.metric)}")


@dataclass(frozen=True)
class Unverified:
    """Rows of one (variant, seed) with no intact predictions to check them against."""

    where: str
    variant: str
    seed: str
    why: str

    def text(self) -> str:
        return f"{self.where}: {self.variant} seed {self.seed}: {self.why}; taken as written, unverified"


@dataclass
class Verification:
    mismatches: list[Mismatch] = field(default_factory=list)
    unverified: list[Unverified] = field(default_factory=list)
    checked: int = 0  # values compared with a recomputation

    @property
    def ok(self) -> bool:
        return not self.mismatches and not self.unverified


def recompute(values: SampleValues) -> dict[str, dict[str, float | None]]:
    """scenario -> metric (and ``n``) -> the value evaluation gives from these per-sample values."""
    out: dict[str, dict[str, float | None]] = {}
    for scen, by_metric in values.items():
        row: dict[str, float | None] = {m: counted_mean(np.asarray(v, dtype=np.float64)) for m, v in by_metric.items()}
        if by_metric:
            row["n"] = len(next(iter(by_metric.values())))
        out[scen] = row
    return out


def predictions_problem(run: RunFiles) -> str | None:
    """Why ``run``'s predictions cannot serve as the truth, or None when they match the checksum
    their eval stage recorded."""
    from n2n.artifacts import STAGE_RECORD
    from n2n.hashing import damaged_artifacts

    path = run.predictions_file()
    if path is None:
        return f"run {run.name} has {'no eval stage' if run.eval_dir is None else 'no ' + PREDICTIONS}"
    want = ((read_json_or_none(path.parent / STAGE_RECORD) or {}).get("artifacts") or {}).get(path.name)
    if not want:
        return f"{path}: no checksum recorded at evaluation (its {STAGE_RECORD} lists none)"
    bad = damaged_artifacts(path.parent, {"artifacts": {path.name: want}})
    if bad:
        return f"{path} changed after its evaluation ({bad[0]}, against {path.parent / STAGE_RECORD})"
    return None


def check_rows(rows: Sequence[ResultRow], runs: Sequence[RunFiles], samples: Mapping[tuple[str, str], SampleValues],
               report: Verification) -> list[ResultRow]:
    """Check ``rows`` (one file's) against the predictions of the run of each (variant, seed) in
    ``runs``; every mismatched value is replaced by the recomputed one, in place, and recorded in
    ``report``. Returns the rows the predictions have and the file lacks (to add to the table)."""
    by_key = {(r.variant, r.seed): r for r in runs}
    groups: dict[tuple[str, str], list[ResultRow]] = {}
    for row in rows:
        groups.setdefault((row.variant, row.seed), []).append(row)
    added: list[ResultRow] = []
    for (variant, seed), group in groups.items():
        file = split_source(group[0].source)[0]
        run = by_key.get((variant, seed))
        if run is None:
            report.unverified.append(Unverified(file, variant, seed, "no run folder (run.json) to check it against"))
            continue
        problem = predictions_problem(run)
        if problem is None and (variant, seed) not in samples:
            problem = f"{run.predictions_file()} could not be read"
        if problem is not None:
            if not any((u.variant, u.seed) == (variant, seed) for u in report.unverified):  # once a run
                report.unverified.append(Unverified(file, variant, seed, problem))
            continue
        truth = recompute(samples[(variant, seed)])
        for row in group:
            _check_row(row, truth.get(row.scenario), run, report)
        for scen in sorted(set(truth) - {r.scenario for r in group}):
            values = truth[scen]
            report.mismatches.append(Mismatch(file, run.name, variant, "n", scen, None, values.get("n"), missing=True))
            added.append(ResultRow(variant, seed, scen, {m: values.get(m) for m in metric_names(values)},
                                   int(values.get("n") or 0),
                                   str(run.predictions_file()), group[0].training))
    return added


def _check_row(row: ResultRow, truth: Mapping[str, float | None] | None, run: RunFiles, report: Verification) -> None:
    truth = truth or {"n": 0}  # a scenario the predictions have no sample of
    # every metric the row or its predictions have (a plugin's too), then the sample count
    for metric in (*metric_names([*row.metrics, *truth]), "n"):
        said = float(row.n) if metric == "n" else row.metrics.get(metric)
        value = truth.get(metric)
        report.checked += 1
        if agrees(said, value):
            continue
        report.mismatches.append(Mismatch(row.source, run.name, row.variant, metric, row.scenario, said, value))
        if metric == "n":
            row.n = int(value or 0)
        else:
            row.metrics[metric] = value


# ----------------------------------------------------------------------------- the tables

def mark_table(table: Table, report: Verification) -> None:
    """Mark the variants whose inputs disagreed with their predictions, or could not be checked."""
    for m in report.mismatches:
        table.recomputed.setdefault(m.variant, []).append(m.text())
    for u in report.unverified:
        table.unverified.setdefault(u.variant, []).append(u.text())


def legend_lines(table: Table) -> list[str]:
    """What ≠ and ? mean, where the table has them."""
    lines = []
    if table.recomputed:
        lines.append(f"{RECOMPUTED_MARK}: a value in results.csv or metrics.json differed from the run's {PREDICTIONS}; "
                     f"the tables show the value recomputed from {PREDICTIONS}")
    if table.unverified:
        lines.append(f"{UNVERIFIED_MARK}: unverified, a row with no intact {PREDICTIONS} to check it against "
                     "(taken as written)")
    return lines


def verification_text(table: Table, limit: int | None = None) -> list[str]:
    """One line per mismatch and per unverified run, marked as the tables mark them; with
    ``limit``, that many and a count of the rest."""
    lines = [f"{RECOMPUTED_MARK} {line}" for v in table.variants for line in table.recomputed.get(v, [])]
    lines += [f"{UNVERIFIED_MARK} {line}" for v in table.variants for line in table.unverified.get(v, [])]
    if limit is not None and len(lines) > limit:
        lines = lines[:limit] + [f"... {len(lines) - limit} more verification line(s) in results.md"]
    return lines
