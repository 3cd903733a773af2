"""The closed-loop table of a sweep: the paper's Table 2 layout over training seeds, with the social metrics.

``n2n sim SWEEP_DIR`` writes ``SWEEP_DIR/sim/closed_loop.json`` (``SIM_RESULTS``): the run
conditions (episodes, simulator seeds, contact radius, each row's capture distance), the metric
definitions and every episode record. ``n2n compare`` reads that file from each input folder and
adds this module's tables to results.md, report.html and the wandb dashboard; a sweep without it
gets none. The intervals come from n2n.analysis.closed_loop_study (seeds x episodes, crossed).
"""
from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from n2n.analysis.closed_loop_study import (BY_COLUMN, COLUMNS, OUTCOMES, PAIRED_COLUMNS, Study, build_study,
                                           paired_interval)
from n2n.analysis.intervals import Interval
from n2n.errors import UserError
from n2n.sim.social_metrics import INTIMATE_M, PERSONAL_M

SIM_RESULTS = Path("sim") / "closed_loop.json"
SCHEMA = "n2n-closed-loop/1"
TITLES = {"crowd": "Crowd", "frontal_approach": "Frontal Approach", "human_following": "Human Following",
          "narrow_passageway": "Narrow Passageway", "intersection": "Intersection", "all": "All"}
TABLE2_COLUMNS = ("collision", "success", "success_without_capture")
SHORT = {"collision": "↓Coll.", "success": "↑Success", "success_without_capture": "↑Success w/o capture"}
DISTANCES = (f"Distances to people are surface to surface (the gap between the robot's and the person's discs; "
             f"0 = touching); intimate space < {INTIMATE_M} m, personal space < {PERSONAL_M} m (intimate included).")


@dataclass
class SimResults:
    """The closed-loop episodes of one or more sweeps and the conditions they ran under."""

    records: list[dict[str, Any]]
    conditions: list[dict[str, Any]] = field(default_factory=list)
    sources: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)   # runs trained again since their episodes (stale_runs)

    def study(self) -> Study:
        return build_study(self.records)


def read_sim_results(dirs: Sequence[str | Path]) -> SimResults | None:
    """Every input folder's ``sim/closed_loop.json`` together; None when none has one."""
    out = SimResults([])
    for d in map(Path, dirs):
        path = d / SIM_RESULTS
        if not path.is_file():
            continue
        try:
            data = json.loads(path.read_text())
        except ValueError as exc:
            raise UserError(f"{path}: not valid JSON ({exc}); run `n2n sim {d}` again") from None
        if not isinstance(data, dict) or data.get("schema") != SCHEMA or not isinstance(data.get("episodes"), list):
            raise UserError(f"{path}: not a closed-loop result of this n2n (schema {SCHEMA!r} with 'episodes'); "
                            f"run `n2n sim {d}` again")
        out.records += data["episodes"]
        out.conditions.append(data.get("conditions") or {})
        out.sources.append(path)
        out.warnings += stale_runs(path, data.get("conditions") or {})
    return out if out.records else None


def stale_runs(path: Path, conditions: dict[str, Any]) -> list[str]:
    """One line per run whose checkpoint is gone or differs from the one its episodes were driven
    with (its digest in ``conditions.runs``): those rows are no longer that run's."""
    from n2n.hashing import file_digest

    out = []
    for run in conditions.get("runs") or []:
        ckpt, digest = run.get("checkpoint"), run.get("digest")
        if not ckpt or not digest:
            continue
        if not Path(ckpt).is_file():
            out.append(f"WARNING: {path}: run {run.get('run')}'s checkpoint {ckpt} is gone; its closed-loop rows are "
                       "of a model no longer there (run n2n sim again)")
        elif file_digest(ckpt) != digest:
            out.append(f"WARNING: {path}: run {run.get('run')} was trained again after its closed loop (checkpoint "
                       f"{ckpt}: digest {file_digest(ckpt)}, driven with {digest}); run n2n sim again")
    return out


def _text(iv: Interval | None, digits: int = 2) -> str:
    return "-" if iv is None else iv.text(digits)


def _capture(study: Study, v: str) -> str:
    return ", ".join(f"{m:g}" for m in study.capture_m[v]) or "0"


def conditions_text(res: SimResults, study: Study) -> list[str]:
    """What the closed-loop numbers mean: the episodes, the seeds, the capture, the distances."""
    lines = list(res.warnings)
    for c in res.conditions:
        if c:
            lines.append(f"{c.get('episodes_per_scenario')} episode(s) per scenario, simulator seeds "
                         f"{c.get('first_seed')}..{c.get('last_seed')} (the same for every training seed), "
                         f"contact radius +{c.get('radius', 0):g} m.")
    driven = sum(1 for e in res.records if (e.get("without_capture") or {}).get("source") in ("rerun", "shared prefix"))
    captured = sum(1 for e in res.records if e.get("capture"))
    lines += ["Final approach (capture): within the row's capture distance of the goal, Pure Pursuit drives straight "
              "to it and the policy is no longer asked; 0 m: none. Capture distance per row: "
              + "; ".join(f"{v}: {_capture(study, v)} m" for v in study.variants) + ".",
              f"Success w/o capture: the same episodes with the capture off; the {driven} episode(s) where the capture "
              f"took over ({captured} in all) were driven on with it off from the step it took over (the loop acts the "
              "same until then), the others are the same episode either way.",
              "Cells: estimate [95% interval] over training seeds x episodes (crossed: every seed drives the same "
              "episodes); one seed: Wilson for rates.", DISTANCES]
    return lines


def table2_markdown(study: Study) -> str:
    """The paper's Table 2 layout: a row per variant; per scenario and All, collision, success and
    success without the capture, each with its interval."""
    cols = [*study.scenarios, "all"]
    head = ["Method", "seeds", "capture (m)"] + [f"{TITLES.get(s, s)} {SHORT[c]}" for s in cols for c in TABLE2_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    for v in study.variants:
        cells = [_text(study.cell(v, s, c)) for s in cols for c in TABLE2_COLUMNS]
        lines.append("| " + " | ".join([v, str(len(study.seeds[v])), _capture(study, v), *cells]) + " |")
    return "\n".join(lines)


def _arrow(direction: str) -> str:
    return "↑" if direction == "higher" else "↓"


def metrics_markdown(study: Study) -> str:
    """All scenarios: a row per variant, a column per metric (the success split first)."""
    head = ["Method", "seeds", "episodes"] + [f"{_arrow(c.direction)}{c.name} ({c.unit})" for c in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    for v in study.variants:
        cells = [_text(study.cell(v, "all", c.name)) for c in COLUMNS]
        total = study.episodes[v] * len(study.scenarios)
        lines.append("| " + " | ".join([v, str(len(study.seeds[v])), str(total), *cells]) + " |")
    return "\n".join(lines)


def definitions_lines(res: SimResults) -> list[str]:
    """One line per column: its title, unit, definition and source (from the JSON that ran them)."""
    from n2n.sim.social_metrics import definitions

    defs = definitions()
    out = [f"- `{c.name}` ({c.unit}): {c.title}." for c in OUTCOMES if c.name != "success"]
    for name, d in defs.items():
        out.append(f"- `{name}` ({d['unit']}, {'higher' if d['direction'] == 'higher' else 'lower'} is better): "
                   f"{d['definition']} Source: {d['source']}.")
    return out


PAIRED_NOTE = ("Each variant minus {ref} over the training seeds both have (paired by seed) and the episodes both "
               "drove, all scenarios [95% interval: seeds crossed with episodes, the fiducial df at every number of "
               "seeds; a rate's coverage is benchmarks/bench_coverage.py's paired closed-loop figure]; * the interval "
               "excludes zero; '-': the two never differ. A row that shares no training seed with it (the expert) is left out.")


def paired_rows(res: SimResults, reference: str) -> list[tuple[str, list[Interval | None]]]:
    """(variant, [interval per PAIRED_COLUMNS]) for every variant but ``reference``, all scenarios."""
    by_variant: dict[str, list[dict[str, Any]]] = {}
    for e in res.records:
        by_variant.setdefault(str(e["variant"]), []).append(e)
    if reference not in by_variant:
        return []
    ref = by_variant[reference]
    rows = [(v, [paired_interval(mine, ref, BY_COLUMN[c]) for c in PAIRED_COLUMNS])
            for v, mine in by_variant.items() if v != reference]
    # the expert, one run beside every variant's seeds, pairs with nothing it could be compared with
    return [(v, ivs) for v, ivs in rows if any(iv is not None and iv.low is not None for iv in ivs)]


def _paired_text(iv: Interval | None) -> str:
    if iv is None or iv.low is None or iv.high is None:
        return "-"
    return f"{iv.estimate:+.2f} [{iv.low:+.2f}, {iv.high:+.2f}]" + (" *" if iv.excludes(0.0) else "")


def paired_markdown(res: SimResults, reference: str) -> list[str]:
    """The closed-loop paired differences against ``reference`` (empty when it drove no episode)."""
    rows = paired_rows(res, reference)
    if not rows:
        return []
    head = ["Method", *(f"Δ{c} ({BY_COLUMN[c].unit})" for c in PAIRED_COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    lines += ["| " + " | ".join([v, *map(_paired_text, ivs)]) + " |" for v, ivs in rows]
    return ["", f"### Paired against {reference} (variant − {reference}, all scenarios)", "",
            PAIRED_NOTE.format(ref=reference), "", *lines]


def closed_loop_markdown(res: SimResults, reference: str | None = None) -> list[str]:
    """The closed-loop section of results.md (with ``reference``: its paired differences too)."""
    study = res.study()
    return ["", "## Closed loop (n2n sim; the paper's Table 2 layout, over training seeds)", "",
            *conditions_text(res, study), "", table2_markdown(study), "",
            "### All scenarios: success split and social metrics", "", metrics_markdown(study), "",
            *(paired_markdown(res, reference) if reference is not None else []), "",
            "Metric definitions:", *definitions_lines(res)]


def _cell_html(iv: Interval | None, digits: int = 2) -> str:
    """Two lines at most, as Table 1's cells: the estimate, and the interval smaller below it."""
    if iv is None:
        return "<td>-</td>"
    second = "" if iv.low is None or iv.high is None else f"<br><small>[{iv.low:.{digits}f}, {iv.high:.{digits}f}]</small>"
    return f"<td><span class=m>{iv.estimate:.{digits}f}</span>{second}</td>"


def _html_table(head: Sequence[str], rows: Sequence[tuple[Sequence[str], Sequence[Interval | None]]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in text) + "".join(map(_cell_html, ivs))
                   + "</tr>" for text, ivs in rows)
    return f"<table class=metric><tr>{th}</tr>{body}</table>"


def closed_loop_html(res: SimResults, reference: str | None = None) -> list[str]:
    """The closed-loop section of report.html: the notes, then a table per Table 2 column (a row per
    variant, a column per scenario and All) and the all-scenario metrics in two tables, so that each
    fits a 1400 px window as Table 1's do."""
    study = res.study()
    cols = [*study.scenarios, "all"]
    parts = ["<h2>Closed loop (Table 2 layout, over training seeds)</h2>",
             "".join(f"<p class=small>{html.escape(t)}</p>" for t in conditions_text(res, study))]
    for c in TABLE2_COLUMNS:
        head = ["Method", "seeds", "capture (m)", *(TITLES.get(s, s) for s in cols)]
        rows = [([v, str(len(study.seeds[v])), _capture(study, v)], [study.cell(v, s, c) for s in cols])
                for v in study.variants]
        parts += [f"<h3>{html.escape(SHORT[c])} ({html.escape(BY_COLUMN[c].title)})</h3>", _html_table(head, rows)]
    parts.append("<h3>All scenarios: success split and social metrics</h3>")
    for group in ([c for c in COLUMNS if c.kind == "rate"], [c for c in COLUMNS if c.kind != "rate"]):
        head = ["Method", *(f"{_arrow(c.direction)}{c.name} ({c.unit})" for c in group)]
        rows = [([v], [study.cell(v, "all", c.name) for c in group]) for v in study.variants]
        parts.append(_html_table(head, rows))
    rows = paired_rows(res, reference) if reference is not None else []
    if rows:
        parts += [f"<h3>Paired against {html.escape(reference or '')} (all scenarios)</h3>",
                  f"<p class=small>{html.escape(PAIRED_NOTE.format(ref=reference))}</p>",
                  _html_table(["Method", *(f"Δ{c}" for c in PAIRED_COLUMNS)],
                              [([v, *map(_paired_text, ivs)], []) for v, ivs in rows])]
    parts.append("<ul>" + "".join(f"<li class=small>{html.escape(t[2:])}</li>" for t in definitions_lines(res))
                 + "</ul>")
    return parts


def closed_loop_rows(res: SimResults) -> tuple[list[str], list[list[Any]]]:
    """A row per (variant, scenario) with every column's estimate, low and high: for dashboards."""
    study = res.study()
    cols = ["variant", "scenario", "seeds", "capture_m"] + [f"{c.name}_{k}" for c in COLUMNS
                                                            for k in ("estimate", "low", "high")]
    rows = []
    for v in study.variants:
        for s in [*study.scenarios, "all"]:
            row: list[Any] = [v, s, len(study.seeds[v]), _capture(study, v)]
            for c in COLUMNS:
                iv = study.cell(v, s, c.name)
                row += [None, None, None] if iv is None else [iv.estimate, iv.low, iv.high]
            rows.append(row)
    return cols, rows
