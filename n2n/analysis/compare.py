"""``n2n compare``: results of runs and sweeps in the layout of the paper's Table 1.

Inputs are sweep folders holding ``results.csv`` (``variant, seed, scenario``, a column per
metric, ``n``; the runner writes it) and/or run folders holding ``run.json`` (``{"name",
"variant", "seed", "stages": {stage: relative folder}}``; the ``eval`` stage folder holds
``metrics.json``). A folder holding neither is searched two levels down for run folders.

Cells are mean +- sample std (ddof=1) over seeds and the 95% interval of seeds crossed with the
test trajectories (``n2n.analysis.intervals``, recomputed from each run's predictions); with one
seed, or without predictions, only the mean is shown. The metrics are the registered ones the
inputs hold (a plugin's too), each shown with its label, unit and direction
(``n2n.analysis.metrics.metric_info``); a column's best mean is marked (bold in markdown and HTML,
``•`` in the terminal) only where it is separated from every other variant. ``reference``: every other variant's paired difference against
it, paired by seed and trajectory (``n2n.analysis.table``; ``*``: its interval excludes zero). A
variant with a run whose run.json lists ``random_frozen`` encoders is marked ``†``, one stopped at
its budget while still improving ``‡``. Scenarios are named by their ids everywhere.
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from n2n.analysis import report as rep
from n2n.analysis.closed_loop_table import SimResults, closed_loop_html, closed_loop_markdown, read_sim_results
from n2n.analysis.intervals import CONFIDENCE, MEAN_METHOD
from n2n.analysis.metrics import metric_info, metric_names, table1_metrics
from n2n.analysis.table import (BEST_MARK, NOT_CONVERGED_MARK, PAIRED_NOTE, RANDOM_MARK, SCENARIO_TITLES,
                                SIGNIFICANT_MARK, Cell, ResultRow, Separation, Table, UnitValues, build_table,
                                need_text, scenario_names_text)
from n2n.analysis.training_totals import CONVERGED, DIVERGED, FLAGS, TRAINING_COLUMNS, UNKNOWN, run_training
from n2n.analysis.verify import Verification, check_rows, legend_lines, mark_table, verification_text
from n2n.errors import UserError
from n2n.io import atomic_write_text, read_json_file
from n2n.progress import NO_BAR, Bar

__all__ = ["Cell", "ResultRow", "SCENARIO_TITLES", "Table", "build_table", "collect",
           "compare", "markdown_table", "paired_markdown", "read_results_csv", "results_csv_rows", "table_csv",
           "terminal_tables"]

ID_COLUMNS = ("variant", "seed", "scenario")  # then a column per metric, and n
# the metric the terminal summary pairs against the reference and reports the separation of: the
# field's headline number where the table has it, else the first Table 1 metric
HEADLINE_METRIC = "ade"


# ----------------------------------------------------------------------------- inputs

@dataclass
class RunRecord:
    """A run folder: its identity and the absolute folders of its stages."""

    path: Path
    name: str
    variant: str
    seed: str
    stages: dict[str, Path]
    random_frozen: list[str] = field(default_factory=list)  # frozen encoders built with random weights
    training: dict[str, Any] | None = None  # n2n.analysis.training_totals.run_training
    trial: int | None = None  # a tuning trial (n2n tune), not one of a sweep's seed runs

    @property
    def eval_dir(self) -> Path | None:
        return self.stages.get("eval")

    def metrics_file(self) -> Path | None:
        d = self.eval_dir
        return d / "metrics.json" if d is not None and (d / "metrics.json").is_file() else None

    def predictions_file(self) -> Path | None:
        d = self.eval_dir
        if d is None:
            return None
        for name in ("predictions.npz",):
            if (d / name).is_file():
                return d / name
        found = sorted(d.glob("*.npz"))
        return found[0] if found else None


def read_run(path: Path) -> RunRecord:
    rec = read_json_file(path / "run.json", dict, "a JSON object with name, variant, seed, stages")
    stages = {str(k): (path / str(v)).resolve() for k, v in (rec.get("stages") or {}).items() if v}
    name = str(rec.get("name") or path.name)
    frozen = rec.get("random_frozen") or []
    training = run_training(path, rec)
    return RunRecord(path.resolve(), name, str(rec.get("variant") or name), str(rec.get("seed", "0")), stages,
                     [str(x) for x in frozen] if isinstance(frozen, list) else [str(frozen)],
                     training,
                     rec["trial"] if isinstance(rec.get("trial"), int) else None)


def _to_float(value: Any, where: str) -> float | None:
    if value in (None, "", "nan", "NaN", "None", "-"):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{where}: '{value}' is not a number") from None
    return None if math.isnan(x) else x


def read_results_csv(path: Path) -> list[ResultRow]:
    """Rows of a sweep's ``results.csv``; missing metric columns are read as missing values."""
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("variant", "scenario") if c not in cols]
        if missing:
            raise UserError(f"{path}: missing column(s) {', '.join(missing)}; expected {', '.join(ID_COLUMNS)}, a column per metric, n")
        rows = []
        for lineno, rec in enumerate(reader, 2):
            where = f"{path}:{lineno}"
            rows.append(ResultRow(variant=str(rec["variant"]), seed=str(rec.get("seed") or "0"),
                                  scenario=str(rec["scenario"]),
                                  metrics={m: _to_float(rec.get(m), where) for m in metric_names(cols)},
                                  n=int(_to_float(rec.get("n"), where) or 0), source=where,
                                  training=_training_columns(rec, where)))
    return rows


def _training_columns(rec: Mapping[str, Any], where: str) -> dict[str, Any] | None:
    """The training columns of a results.csv row (None where the sweep predates them); its
    ``converged`` is one of FLAGS' values (n2n.analysis.training_totals)."""
    flag = str(rec.get("converged") or "").strip().lower()
    outcome = {v: k for k, v in FLAGS.items()}.get(flag)
    if outcome is None:
        return None
    out: dict[str, Any] = {k: _to_float(rec.get(k), where) for k in TRAINING_COLUMNS if k != "converged"}
    return {**out, "converged": {CONVERGED: True, UNKNOWN: None}.get(outcome, False), "diverged": outcome == DIVERGED}


def rows_from_metrics(metrics: Mapping[str, Any], variant: str, seed: str | int, source: str = "",
                      training: dict[str, Any] | None = None) -> list[ResultRow]:
    """Table rows of one metrics.json (``evaluate``'s result): a row per scenario and ``all``."""
    return [ResultRow(variant, str(seed), scen, {m: row.get(m) for m in metric_names(row)}, int(row.get("n", 0)), source,
                      training)
            for scen, row in metrics.items() if not scen.startswith("_") and isinstance(row, Mapping)]


def results_csv_rows(metrics: Mapping[str, Any], variant: str, seed: str | int) -> list[dict[str, Any]]:
    """Dicts with the ``results.csv`` columns for one run's metrics.json (for the runner)."""
    return [{"variant": r.variant, "seed": r.seed, "scenario": r.scenario, **r.metrics, "n": r.n}
            for r in rows_from_metrics(metrics, variant, seed)]


def find_runs(folder: Path, depth: int = 2) -> list[RunRecord]:
    """``folder`` itself when it is a run, else the run folders up to ``depth`` levels below."""
    if (folder / "run.json").is_file():
        return [read_run(folder)]
    if depth == 0:
        return []
    out: list[RunRecord] = []
    for child in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        out += find_runs(child, depth - 1)
    return out


@dataclass
class Collected:
    rows: list[ResultRow]
    runs: list[RunRecord]
    conventions: dict[str, set[str]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    verification: Verification = field(default_factory=Verification)  # the rows against their predictions
    units: dict[tuple[str, str, str, str], UnitValues] = field(default_factory=dict)  # verified runs' trajectories


def collect(dirs: Sequence[str | Path]) -> Collected:
    """Rows from every results.csv and every run's metrics.json (a run already in a results.csv is
    not counted twice), and the runs found (for curves, plots and attention maps). Every row, and
    every run's metrics.json, is checked against the run's predictions.npz (n2n.analysis.verify):
    a value that differs is replaced by the recomputed one, and ``verification`` says so."""
    if not dirs:
        raise UserError("give at least one sweep folder (with results.csv) or run folder (with run.json)")
    out = Collected([], [])
    have: set[tuple[str, str]] = set()
    seen_runs: set[Path] = set()
    to_check: list[tuple[list[ResultRow], list[RunRecord], bool]] = []  # rows, their runs, in the table
    for d in map(Path, dirs):
        if not d.is_dir():
            raise UserError(f"'{d}' is not a folder; give sweep folders (with results.csv) or run folders (with run.json)")
        csv_path = d / "results.csv"
        runs = find_runs(d)
        if not csv_path.is_file() and not runs:
            raise UserError(f"'{d}' holds no results.csv and no run folder with run.json")
        if csv_path.is_file():
            rows = read_results_csv(csv_path)
            out.rows += rows
            have |= {(r.variant, r.seed) for r in rows}
            # a tuned sweep's table is its seed runs; its trials have their own (tuning/<variant>/)
            trials = [r for r in runs if r.trial is not None]
            if trials:
                out.notes.append(f"{len(trials)} tuning trial runs in {d} left out of the table "
                                 f"(their table: {d / 'tuning'}/<variant>/trials.md)")
                runs = [r for r in runs if r.trial is None]
            to_check.append((rows, runs, True))
        for run in runs:
            if run.path in seen_runs:
                continue
            seen_runs.add(run.path)
            out.runs.append(run)
            mfile = run.metrics_file()
            if mfile is None:
                if (run.variant, run.seed) not in have:
                    out.notes.append(f"run {run.name} ({run.path}) has no eval metrics.json yet; left out")
                continue
            try:
                metrics = json.loads(mfile.read_text())
            except ValueError as exc:
                raise UserError(f"{mfile}: not valid JSON ({exc})") from None
            for k, v in (metrics.get("_conventions") or {}).items():
                out.conventions.setdefault(k, set()).add(str(v))
            run_rows = rows_from_metrics(metrics, run.variant, run.seed, str(mfile), run.training)
            in_table = (run.variant, run.seed) not in have
            to_check.append((run_rows, [run], in_table))
            if in_table:
                out.rows += run_rows
                have.add((run.variant, run.seed))
    loaded = load_run_samples(out.runs) if out.runs else {}
    samples = {key: {scen: values for scen, (values, _, _) in rows.items()} for key, rows in loaded.items()}
    for rows, runs, in_table in to_check:
        added = check_rows(rows, runs, samples, out.verification)
        if in_table:
            out.rows += added
    unchecked = {(u.variant, u.seed) for u in out.verification.unverified}  # predictions not the truth
    out.units = unit_values({key: rows for key, rows in loaded.items() if key not in unchecked})
    if not out.rows:
        raise UserError(f"no results found in {', '.join(map(str, dirs))} (no results.csv rows, no eval metrics.json)")
    return out


# ----------------------------------------------------------------------------- the table

def _label(metric: str) -> str:
    return metric_info(metric).label


def markdown_table(table: Table, metrics: Sequence[str] | None = None, digits: int = 3) -> str:
    """Variants x (scenario, metric) columns, best marked bold; scenario order as in Table 1.
    ``metrics``: by default the table's Table 1 metrics."""
    metrics = table1_metrics(table.metrics) if metrics is None else metrics
    head = ["Method"] + [f"{s} {metric_info(m).arrow}{_label(m)}" for s in table.scenarios for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    for v in table.variants:
        cells = []
        for s in table.scenarios:
            for m in metrics:
                text = table.cell(v, s, m).text(digits)
                cells.append(f"**{text}**" if table.is_best(v, s, m) else text)
        lines.append("| " + " | ".join([table.label(v), *cells]) + " |")
    return "\n".join(lines)


def paired_markdown(table: Table, metrics: Sequence[str] | None = None, digits: int = 3) -> str:
    """Each variant minus the reference, per seed: mean [95% CI], ``*`` where the CI excludes zero."""
    metrics = table1_metrics(table.metrics) if metrics is None else metrics
    head = ["Method"] + [f"{s} Δ{_label(m)}" for s in table.scenarios for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    for v in table.variants:
        if v == table.reference:
            continue
        cells = [table.pair(v, s, m).text(digits) for s in table.scenarios for m in metrics]
        lines.append("| " + " | ".join([table.label(v), *cells]) + " |")
    return "\n".join(lines)


def paired_csv(table: Table) -> str:
    """A row per (variant, scenario, metric): the paired difference against the reference."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["variant", "reference", "scenario", "metric", "seeds", "trajectories", "diff_mean", "diff_std",
                "ci95_low", "ci95_high", "df", "excludes_zero", "seeds_to_resolve"])
    fmt = lambda x: "" if x is None else f"{x:.12g}"
    for (v, scen, m), pc in table.paired.items():
        if pc.mean is None:
            continue
        iv = pc.interval
        need = pc.seeds_needed
        w.writerow([v, table.reference, scen, m, len(pc.seeds), "" if iv is None else iv.units, fmt(pc.mean),
                    fmt(pc.std), fmt(iv and iv.low), fmt(iv and iv.high), fmt(iv and iv.df), "" if pc.excludes_zero is None else str(pc.excludes_zero).lower(),
                    "" if need is None else ("inf" if math.isinf(need) else int(need))])
    return buf.getvalue()


def _text_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    """Aligned plain-text columns: the first left-aligned, the others right-aligned."""
    widths = [max(len(x) for x in col) for col in zip(header, *body)]
    fmt = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *map(fmt, body)]).rstrip()


def _has(table: Table, metric: str, scenarios: Sequence[str] | None = None) -> bool:
    return any(table.cell(v, s, metric).mean is not None for v in table.variants for s in scenarios or table.scenarios)


def terminal_tables(table: Table, metrics: Sequence[str] | None = None, digits: int = 3) -> str:
    """One compact block per metric (variants x scenarios); ``•`` marks the best of a column."""
    blocks = []
    for m in metrics or table.metrics:
        if not _has(table, m):
            continue
        body = [[table.label(v), *(table.cell(v, s, m).text(digits) + (BEST_MARK if table.is_best(v, s, m) else " ")
                                   for s in table.scenarios)] for v in table.variants]
        blocks.append(_text_table([_label(m), *table.scenarios], body))
    return "\n\n".join(blocks)


def headline_scenario(table: Table) -> str:
    """The column the summary shows: ``all`` (every test sample), else the last scenario."""
    return "all" if "all" in table.scenarios else table.scenarios[-1]


def marks_legend(table: Table, best: str = BEST_MARK) -> list[str]:
    """What each mark means (the marks on variants are explained by their own lines)."""
    lines = [f"{best}: the lowest mean of its column, separated from every other variant (each paired "
             f"{CONFIDENCE:.0%} interval against it excludes zero); a lowest mean without the mark is not separated"]
    if table.reference is not None:
        lines.append(f"{SIGNIFICANT_MARK}: the paired 95% interval against {table.reference} excludes zero; "
                     "n≈K: the seeds that would resolve that difference")
    return lines + legend_lines(table)


def summary_text(table: Table, digits: int = 3) -> str:
    """The headline table for the terminal: every variant on the ``headline_scenario``, mean ±
    std per metric, and with a reference the paired ADE difference; the full tables go to files."""
    scen = headline_scenario(table)
    metrics = [m for m in table.metrics if _has(table, m, [scen])]
    header = ["Method", *(f"{_label(m)} ({metric_info(m).symbol})" for m in metrics)]
    first = table1_metrics(metrics)
    headline = HEADLINE_METRIC if HEADLINE_METRIC in metrics else (first[0] if first else None)
    paired = table.reference is not None and headline is not None
    if paired:
        header.append(f"Δ{_label(headline)} vs {table.reference}")
    body = []
    for v in table.variants:
        row = [table.label(v)]
        for m in metrics:
            main, _ = table.cell(v, scen, m).lines(digits)
            row.append(main + (BEST_MARK if table.is_best(v, scen, m) else " "))
        if paired:
            row.append("reference" if v == table.reference else table.pair(v, scen, headline).text(digits))
        body.append(row)
    seeds = sorted({len(s) for s in table.seeds.values()})
    title = (f"Scenario '{scen}', mean ± std over {'/'.join(map(str, seeds))} seed(s); {_better_text(metrics)} "
             "Per-scenario tables with 95% intervals are in results.md and report.html.")
    sep = None if headline is None else table.separation.get((scen, headline))
    tail = [] if sep is None else [f"{_label(headline)}: {'best ' + sep.lowest + ', separated from every other variant' if sep.separated else separation_text(sep, digits, headline)}"]
    return "\n".join([title, _text_table(header, body), *tail])


def table_csv(table: Table) -> str:
    """Aggregated results: a row per (variant, scenario), mean and std per metric."""
    buf = io.StringIO()
    keys = ("mean", "std", "ci95_low", "ci95_high")
    cols = ["variant", "scenario", "seeds", "n"] + [f"{m}_{k}" for m in table.metrics for k in keys] + \
        ["random_frozen", *TRAINING_COLUMNS, "verified"]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for v in table.variants:
        for s in table.scenarios:
            cells = [table.cell(v, s, m) for m in table.metrics]
            if all(c.seeds == 0 and c.n == 0 for c in cells):
                continue
            row: list[Any] = [v, s, max(c.seeds for c in cells), max(c.n for c in cells)]
            for c in cells:
                row += ["" if x is None else f"{x:.12g}" for x in (c.mean, c.std, c.ci_low, c.ci_high)]
            t = table.training.get(v)
            train = ["" if t is None or x is None else f"{x:.6g}" for x in
                     ((t.steps, t.samples, t.seconds, t.gflop) if t else (None,) * 4)]
            flag = "" if t is None else t.flag()
            checked = "recomputed" if table.recomputed.get(v) else "unverified" if table.unverified.get(v) else "yes"
            w.writerow(row + [";".join(table.random_frozen.get(v, [])), *train, flag, checked])
    return buf.getvalue()


def unit_values(loaded: Mapping[tuple[str, str], Mapping[str, tuple[Mapping[str, np.ndarray], np.ndarray]]]
                ) -> dict[tuple[str, str, str, str], UnitValues]:
    """(variant, seed, scenario, metric) -> the metric's mean and counted samples per test
    trajectory (``all``: every scenario's trajectories), from ``load_run_samples``."""
    out: dict[tuple[str, str, str, str], UnitValues] = {}
    for (variant, seed), scen_rows in loaded.items():
        for scen, (values, names, _) in scen_rows.items():
            order = np.argsort(names, kind="stable")
            units, start = np.unique(names[order], return_index=True)
            for metric, vals in values.items():
                v = np.asarray(vals, dtype=float)[order]
                ok = ~np.isnan(v)
                counts = np.add.reduceat(ok.astype(int), start) if len(v) else np.zeros(0, int)
                sums = np.add.reduceat(np.where(ok, v, 0.0), start) if len(v) else np.zeros(0)
                means = np.divide(sums, counts, out=np.full(len(counts), np.nan), where=counts > 0)
                out[(variant, seed, scen, metric)] = UnitValues(units, means, counts)
    return out


RunSamples = dict[str, tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]]  # scenario -> (values, traj, frame)


def load_run_samples(runs: Sequence[RunRecord]) -> dict[tuple[str, str], RunSamples]:
    """(variant, seed) -> scenario (and ``all``) -> (metric -> per-sample values, each sample's
    trajectory and frame), recomputed from each run's predictions file (read once) with the
    metrics and parameters it was evaluated with."""
    from n2n.analysis.evaluate import metric_plugins
    from n2n.analysis.predictions import load_predictions

    out: dict[tuple[str, str], RunSamples] = {}
    for run in runs:
        path = run.predictions_file()
        if path is None:
            continue
        try:
            data = load_predictions(path)
        except UserError:
            continue  # unverified: its rows stay as written, its cells get no interval
        values = {m.name: m.compute(data).values for m in metric_plugins(data)[1]}
        scen = np.asarray(data.scenario).astype(str)
        traj = np.asarray(data.traj).astype(str)
        frame = np.asarray(data.frame)
        rows: RunSamples = {"all": (values, traj, frame)}
        for sc in sorted(set(scen.tolist())):
            keep = scen == sc
            rows[sc] = ({k: np.asarray(v)[keep] for k, v in values.items()}, traj[keep], frame[keep])
        out[(run.variant, run.seed)] = rows
    return out


def separation_markdown(table: Table, metrics: Sequence[str], digits: int = 3) -> list[str]:
    """A line per column whose lowest mean is not separated: from which variant, and by what."""
    lines = []
    for s in table.scenarios:
        for m in metrics:
            sep = table.separation.get((s, m))
            if sep is None or sep.separated or sep.pair is None:
                continue
            lines.append(f"- {s} {_label(m)}: {separation_text(sep, digits, m)}")
    return lines


def separation_text(sep: Separation, digits: int = 3, metric: str | None = None) -> str:
    """'lowest X, not separated from Y (+d [lo, hi]; n≈K)'; 'highest' where higher is better."""
    pc = sep.pair
    best = "lowest" if metric is None or metric_info(metric).lower_is_better else "highest"
    if pc.interval is None or pc.interval.low is None:
        return f"{best} {sep.lowest}, not separated from {sep.runner_up} (no interval: one seed or no predictions)"
    need = need_text(pc.seeds_needed)
    return (f"{best} {sep.lowest}, not separated from {sep.runner_up} ({sep.runner_up} − {sep.lowest} "
            f"{pc.interval.estimate:+.{digits}f} [{pc.interval.low:.{digits}f}, {pc.interval.high:.{digits}f}]"
            + (")" if not need else "; no number of seeds would resolve it on this test set)"
               if math.isinf(pc.seeds_needed) else f"; {need} seeds would resolve it)"))


def training_markdown(table: Table) -> str:
    """A row per variant: what its training cost and whether it converged."""
    lines = ["| Method | runs | steps | samples | train time (s) | train compute (GFLOP) | converged |",
             "|:---|---:|---:|---:|---:|---:|:---|"]
    for v in table.variants:
        t = table.training.get(v)
        if t is None:
            continue
        lines.append("| " + " | ".join([table.label(v), *t.cells()]) + " |")
    return "\n".join(lines)


# the metrics the first line of conventions_text explains in full: no line of their own
LEAD_EXPLAINS = ("ade", "fde")


def conventions_text(collected: Collected, metrics: Sequence[str] | None = None) -> list[str]:
    """What the numbers mean, a line per metric whose runs recorded its convention (``metrics``:
    default every registered one); a warning where runs disagree on a convention."""
    lines = ["ADE and FDE in metres; AOE in radians (CityWalker's arccos of the cosine similarity per "
             "waypoint vector from the current pose). Cells: mean ± sample std over seeds "
             f"[{CONFIDENCE:.0%} {MEAN_METHOD}; none with one seed or without predictions]; "
             + _better_text(metric_names(metrics))]
    for key in metric_names(metrics):
        if key in LEAD_EXPLAINS:
            continue
        values = sorted(collected.conventions.get(key, ()))
        if len(values) == 1:
            lines.append(f"{key.upper()}: {values[0]}.")
        elif len(values) > 1:
            lines.append(f"WARNING: the runs use different {key.upper()} conventions: {' | '.join(values)}.")
    if not collected.conventions:
        lines.append("AOE convention not recorded (rows from results.csv only); n2n's default is the mean over "
                     "waypoints, excluding samples whose final true waypoint is <= 1 m (min_gt_norm=1, CityWalker).")
    return lines


def _better_text(metrics: Sequence[str]) -> str:
    """'lower is better.', naming the metrics where it is not so for every one."""
    higher = [metric_info(m).label for m in metrics if not metric_info(m).lower_is_better]
    return "lower is better." if not higher else f"lower is better, except {', '.join(higher)} (higher is better)."


# ----------------------------------------------------------------------------- the command


@dataclass
class CompareResult:
    table: Table
    collected: Collected
    out: Path
    files: dict[str, Path]
    notes: list[str]
    sim: SimResults | None = None   # the sweep's closed loop (n2n.analysis.closed_loop_table)


def own_sections(table: Table) -> list[str]:
    """The table's metrics outside Table 1 that have a value: each gets a section of its own."""
    return [m for m in table.metrics if not metric_info(m).table1 and _has(table, m)]


def mark_random_frozen(table: Table, collected: Collected) -> None:
    """Mark variants whose runs froze randomly initialised encoders (their figures are not the paper's)."""
    for run in collected.runs:
        if run.random_frozen:
            table.random_frozen.setdefault(run.variant, []).append(f"{run.name}: {', '.join(run.random_frozen)}")


def random_frozen_text(table: Table) -> list[str]:
    return [f"{RANDOM_MARK} {v}: frozen encoder(s) with random weights, not published ones ({'; '.join(lines)})"
            for v, lines in table.random_frozen.items()]


def two_seed_text(table: Table) -> list[str]:
    """The caveat of rows with two seeds: their intervals' coverage is only approximately 95%."""
    two = [v for v, seeds in table.seeds.items() if len(seeds) == 2]
    if not two:
        return []
    return [f"Two seeds ({', '.join(two)}): a seed term with one degree of freedom, so these rows' 95% intervals "
            "are wide by design (the calibrated fiducial interval; at the demo's and the study's variance components it "
            "covered 93.5-96.5% in simulation, benchmarks/bench_coverage.py). A third seed narrows them most."]


def not_converged_text(table: Table) -> list[str]:
    """One line per variant and reason: runs stopped at their budget while their validation still
    improved, runs that diverged, runs whose convergence is unknown."""
    lines = []
    for v, t in table.training.items():
        if t.not_converged:
            lines.append(f"{NOT_CONVERGED_MARK} {v}: not converged: {', '.join(t.not_converged)} stopped at the budget "
                         f"while the validation metric was still improving (its figures are partly the budget's)")
        if t.diverged:
            lines.append(f"{NOT_CONVERGED_MARK} {v}: diverged, not converged: {', '.join(t.diverged)} stopped on a "
                         f"validation value that was not finite (NaN or inf); its artifact is its best finite "
                         f"validation's")
        if t.incomplete:
            lines.append(f"{NOT_CONVERGED_MARK} {v}: convergence unknown: {', '.join(t.incomplete)} has a training "
                         f"stage without a training record")
    return lines


def tuning_text(dirs: Sequence[str | Path]) -> list[str]:
    """A tuned sweep's budget and each variant's chosen values (its ``tuning.md``), for results.md."""
    lines = []
    for d in map(Path, dirs):
        path = d / "tuning.md"
        if path.is_file():
            body = path.read_text().splitlines()
            lines += ["", f"## Tuning ({d.name})", *(body[1:] if body and body[0].startswith("# ") else body)]
    return lines


def compare(dirs: Sequence[str | Path], out: str | Path, report: bool = True, device: str = "cpu",
            attention_samples: int = 2, topdown_samples: int = 3, reference: str | None = None,
            bar: Bar = NO_BAR) -> CompareResult:
    """Collect, tabulate and write results.md, results.csv (and paired.csv with ``reference``), the
    plots and report.html into ``out``; ``bar`` advances at each of these steps."""
    out = Path(out)
    for d in map(Path, dirs):
        if d.is_dir() and out.resolve() == d.resolve() and (d / "results.csv").is_file():
            raise UserError(f"--out {out} is an input sweep folder: writing results.csv there would replace "
                            f"the sweep's own; choose another folder (e.g. {d / 'report'})")
    bar.set_total(4 if report else 3)
    bar.describe("compare: collecting runs")
    collected = collect(dirs)
    bar.advance()
    variants = list(dict.fromkeys(r.variant for r in collected.rows))
    if reference is not None and reference not in variants:
        raise UserError(f"--reference {reference}: no such variant; the variants are {', '.join(variants)}")
    bar.describe("compare: intervals")
    table = build_table(collected.rows, reference=reference, units=collected.units)
    bar.advance()
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    notes = list(collected.notes)
    mark_random_frozen(table, collected)
    mark_table(table, collected.verification)
    conv = conventions_text(collected, table.metrics) + random_frozen_text(table) + not_converged_text(table) + \
        verification_text(table) + two_seed_text(table)

    first = table1_metrics(table.metrics)
    layout = ", ".join(f"{_label(m)} {metric_info(m).symbol}" for m in first)
    md = ["# Results", "", *conv, "", *filter(None, [scenario_names_text(table.scenarios)]),
          *marks_legend(table, "bold"), "", f"## Table 1 layout ({layout})", "", markdown_table(table),
          "", "## Training (means per run; compute = 3 x forward GFLOP per sample x samples seen)", "",
          training_markdown(table)]
    unseparated = separation_markdown(table, first)
    if unseparated:
        md += ["", "## Not separated (the column's lowest mean against its closest variant, paired)", "",
               *unseparated]
    for m in own_sections(table):   # the metrics outside Table 1, a table each
        info = metric_info(m)
        md += ["", f"## {info.title}" + (f" ({info.caption})" if info.caption else ""), "",
               markdown_table(table, (m,))]
    if reference is not None:
        md += ["", f"## Paired differences against {reference} (variant − {reference}, per seed)", "",
               PAIRED_NOTE, "", paired_markdown(table)]
    md += ["", "Seeds per variant: " + "; ".join(f"{v}: {len(s)}" for v, s in table.seeds.items())]
    md += tuning_text(dirs)
    sim = read_sim_results(dirs)   # `n2n sim SWEEP_DIR`'s closed loop, where the sweep has one
    notes += sim.warnings if sim is not None else []
    md += closed_loop_markdown(sim, reference) if sim is not None else []
    files["results.md"] = atomic_write_text(out / "results.md", "\n".join(md) + "\n")
    files["results.csv"] = atomic_write_text(out / "results.csv", table_csv(table))
    if reference is not None:
        files["paired.csv"] = atomic_write_text(out / "paired.csv", paired_csv(table))

    bar.describe("compare: plots")
    images = rep.make_plots(table, collected, out, notes)
    bar.advance()
    if report:
        bar.describe("compare: report (attention maps, trajectories)")
        images.update(rep.report_figures(table, collected, out, notes, device=device,
                                         attention_samples=attention_samples, topdown_samples=topdown_samples))
    files.update(images)
    if report:
        files["report.html"] = rep.write_report(table, out, images, notes, conv,
                                                marks_legend(table, "bold"), dirs,
                                                closed_loop_html(sim, reference) if sim is not None else ())
        bar.advance()
    return CompareResult(table, collected, out, files, notes, sim)


MAX_NOTES_SHOWN = 5


def compare_summary(res: CompareResult) -> str:
    """What ``n2n compare`` prints: the headline table, what its marks mean, convention warnings,
    and where the full tables and the report are."""
    table = res.table
    lines = [summary_text(table), *marks_legend(table), *random_frozen_text(table), *not_converged_text(table),
             *verification_text(table, MAX_NOTES_SHOWN)]
    lines += [c for c in conventions_text(res.collected) if c.startswith("WARNING")]
    names = [p.name for p in res.files.values()]
    lines.append(f"\nwrote to {res.out}: {', '.join(names)}")
    lines.append("  results.md: every scenario, 95% intervals, training and convergence"
                 + (", paired differences" if table.reference else "") + " (results.csv: the same as numbers)")
    if res.sim is not None:
        lines.append(f"  closed loop (n2n sim, {', '.join(map(str, res.sim.sources))}): in results.md and report.html")
    if "report.html" in res.files:
        lines.append(f"  open {res.files['report.html']} for the tables, plots, trajectories and attention maps")
    shown = res.notes[:MAX_NOTES_SHOWN] if "report.html" in res.files else res.notes  # the report lists all
    lines += [f"note: {note}" for note in shown]
    if len(shown) < len(res.notes):
        lines.append(f"note: {len(res.notes) - MAX_NOTES_SHOWN} more in report.html")
    return "\n".join(lines)
