"""The comparison report: PNG plots beside results.md and one self-contained ``report.html``.

The HTML embeds every image as base64, so the file can be mailed or attached alone. Top-down
trajectory plots come from the runs' ``predictions.npz`` (written by the eval stage) or, failing
that, from the checkpoints run on a few samples; the attention grid needs checkpoints and their
dataset. Whatever is unavailable is skipped with a note in the report.
"""
from __future__ import annotations

import base64
import html
import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

from n2n.analysis.table import PAIRED_NOTE, SCENARIO_TITLES, Table
from n2n.errors import UserError
from n2n.io import atomic_write_text

log = logging.getLogger("n2n.analysis")
MAX_RUNS_SHOWN = 4


# ----------------------------------------------------------------------------- PNG plots

def _seed_key(seed: str) -> tuple[int, float | str]:
    try:
        return (0, float(seed))
    except ValueError:
        return (1, seed)


def representatives(runs: Sequence[Any]) -> list[Any]:
    """One run per variant (its lowest seed), in order of first appearance."""
    by_variant: dict[str, list[Any]] = {}
    for r in runs:
        by_variant.setdefault(r.variant, []).append(r)
    return [sorted(rs, key=lambda r: _seed_key(r.seed))[0] for rs in by_variant.values()]


def stage_logs(run: Any) -> dict[str, dict[str, list[float]]]:
    """``{stage: columns}`` of each stage's newest Lightning ``logs/**/metrics.csv``."""
    from n2n.analysis.plots import read_lightning_csv

    out = {}
    for stage, folder in run.stages.items():
        files = sorted((folder / "logs").glob("**/metrics.csv"), key=lambda p: p.stat().st_mtime) \
            if (folder / "logs").is_dir() else []
        if files:
            try:
                out[stage] = read_lightning_csv(files[-1])
            except (OSError, ValueError) as exc:
                log.warning("cannot read %s: %s", files[-1], exc)
    return out


def curve_logs(runs: Sequence[Any]) -> tuple[dict[str, dict[str, Any]], dict[str, tuple[str, str]]]:
    """Curves per stage and line label, and a style per label: a colour per variant, a line style
    per seed. A stage folder shared by several runs (sweeps reuse stages) is drawn once."""
    from n2n.analysis.plots import LINESTYLES, colour

    variants = list(dict.fromkeys(r.variant for r in runs))
    seeds = sorted({r.seed for r in runs}, key=_seed_key)
    logs: dict[str, dict[str, Any]] = {}
    styles: dict[str, tuple[str, str]] = {}
    users: dict[Path, list[Any]] = {}
    for run in runs:
        for folder in run.stages.values():
            users.setdefault(folder, []).append(run)
    drawn: set[Path] = set()
    for run in runs:
        for stage, cols in stage_logs(run).items():
            folder = run.stages[stage]
            if folder in drawn:
                continue
            drawn.add(folder)
            others = len(users[folder]) - 1
            label = f"{run.variant} s{run.seed}" + (f" (+{others} sharing it)" if others else "")
            logs.setdefault(stage, {})[label] = cols
            styles[label] = (colour(variants.index(run.variant)), LINESTYLES[seeds.index(run.seed) % len(LINESTYLES)])
    return logs, styles


def make_plots(table: Any, collected: Any, out: Path, notes: list[str]) -> dict[str, Path]:
    """``ade_fde.png`` (per-scenario bars per variant) and ``curves.png`` (training curves)."""
    from n2n.analysis.plots import metric_bars, new_figure, save_figure, training_curves_figure

    files: dict[str, Path] = {}
    metrics = [m for m in ("ade", "fde") if any(table.cell(v, s, m).mean is not None
                                                for v in table.variants for s in table.scenarios)]
    if metrics:
        fig = new_figure(max(6.0, 1.3 * len(table.scenarios) * max(1, len(table.variants)) ** 0.5), 3.2 * len(metrics))
        for k, m in enumerate(metrics):
            ax = fig.add_subplot(len(metrics), 1, k + 1)
            means = {v: {s: table.cell(v, s, m).mean for s in table.scenarios} for v in table.variants}
            stds = {v: {s: table.cell(v, s, m).std for s in table.scenarios} for v in table.variants}
            metric_bars(means, stds, table.scenarios, m, ax)
            if k == 0:
                ax.legend(fontsize=8, ncol=min(4, len(table.variants)))
        fig.tight_layout()
        files["ade_fde.png"] = save_figure(fig, out / "ade_fde.png")
    logs, styles = curve_logs(collected.runs)
    order = [s for s in ("teacher", "pretrain", "finetune") if s in logs] + sorted(set(logs) - {"teacher", "pretrain", "finetune"})
    fig = training_curves_figure({s: logs[s] for s in order}, styles=styles)
    if fig is not None:
        files["curves.png"] = save_figure(fig, out / "curves.png")
    elif collected.runs:
        notes.append("no Lightning CSV logs (<stage>/logs/**/metrics.csv) found: no training curves")
    return files


# ----------------------------------------------------------------------------- from runs

def dataset_ready(cfg: Mapping[str, Any]) -> tuple[Any | None, str]:
    """The run's dataset plugin when its data is on disk (a synthetic dataset is never generated
    for a report), else (None, why)."""
    from n2n.analysis.evaluate import dataset_for_run

    try:
        plugin = dataset_for_run(cfg)
    except UserError as exc:
        return None, str(exc)
    try:  # .target() says where a synthetic dataset would be without generating it
        target = plugin.target() if hasattr(plugin, "target") else plugin.root
    except UserError as exc:
        return None, str(exc)
    target = Path(target)
    if hasattr(plugin, "target") and not (target / "dataset.yaml").is_file():
        return None, f"its synthetic dataset is not generated at {target}"
    if not target.is_dir():
        return None, f"its dataset folder {target} does not exist"
    return plugin, ""


def loadable_runs(reps: Sequence[Any], notes: list[str], purpose: str) -> list[Any]:
    """``LoadedRun``s of the representatives whose checkpoint and dataset are available."""
    from n2n.analysis.evaluate import LoadedRun
    from n2n.policies import load_policy

    loaded = []
    for rep in reps[:MAX_RUNS_SHOWN]:
        try:
            policy = load_policy(rep.path)
            net, cfg, art = policy.net, policy.cfg, policy.artifact
        except UserError as exc:
            notes.append(f"{purpose}: {rep.variant} skipped ({exc})")
            continue
        plugin, why = dataset_ready(cfg)
        if plugin is None:
            notes.append(f"{purpose}: {rep.variant} skipped ({why})")
            continue
        loaded.append(LoadedRun(rep.variant, rep.path, net, cfg, art, plugin))
    return loaded


def topdown_png(reps: Sequence[Any], count: int, notes: list[str], device: str = "cpu") -> bytes | None:
    """Top-down plots of ``count`` close encounters with every variant's prediction."""
    from n2n.analysis.attention import choose_samples, prediction_candidates, sample_key_lookup, score_candidates
    from n2n.analysis.evaluate import collect_predictions, split_samples
    from n2n.analysis.predictions import load_predictions
    from n2n.analysis.plots import figure_png, topdown_figure, topdown_sample

    datas: dict[str, Any] = {}
    for rep in reps[:MAX_RUNS_SHOWN]:
        f = rep.predictions_file()
        if f is not None:
            try:
                datas[rep.variant] = load_predictions(f)
            except UserError as exc:
                notes.append(f"top-down plots: {exc}")
    if datas:
        base = next(iter(datas.values()))
        picks = choose_samples(prediction_candidates(base), count)
        keys = [(c.traj, c.frame) for c in picks]
    else:
        loaded = loadable_runs(reps, notes, "top-down plots")
        if not loaded:
            notes.append("top-down plots skipped: no run has predictions.npz in its eval stage, "
                         "nor a checkpoint with its dataset on disk")
            return None
        first = split_samples(loaded[0].dataset, "test")
        picks = choose_samples(score_candidates(first, loaded[0].dataset.root), count)
        keys = [(c.traj, c.frame) for c in picks]
        for run in loaded:
            samples = split_samples(run.dataset, "test")
            lookup = sample_key_lookup(samples)
            idx = [lookup[k] for k in keys if k in lookup]
            if idx:
                datas[run.label] = collect_predictions(run.net, run.dataset, run.cfg, "test", device=device,
                                                       indices=idx)
        if not datas:
            return None
        base = next(iter(datas.values()))
    panels = []
    for traj, frame in keys:
        i = base.find(traj, frame)
        if i is None:
            continue
        preds = {label: d.pred[j] for label, d in datas.items() if (j := d.find(traj, frame)) is not None}
        panels.append(topdown_sample(base, i, preds))
    if not panels:
        return None
    return figure_png(topdown_figure(panels))


def attention_png(reps: Sequence[Any], count: int, notes: list[str], device: str = "cpu") -> bytes | None:
    from n2n.analysis.attention import attention_figure, choose_samples, score_candidates
    from n2n.analysis.evaluate import split_samples

    loaded = loadable_runs(reps, notes, "attention grid")
    if not loaded:
        notes.append("attention grid skipped: no run with a loadable checkpoint and its dataset on disk")
        return None
    try:
        first = split_samples(loaded[0].dataset, "test")
        picks = choose_samples(score_candidates(first, loaded[0].dataset.root), count)
        fig = attention_figure(loaded, [(c.traj, c.frame) for c in picks], "gradcam", "test", device)
    except UserError as exc:
        notes.append(f"attention grid skipped: {exc}")
        return None
    from n2n.analysis.plots import figure_png

    return figure_png(fig.fig, tight=False)


# ----------------------------------------------------------------------------- HTML

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1400px; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 3px 7px; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
td.best { font-weight: bold; background: #eaf6ea; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
.note { color: #8a5a00; } .small { color: #666; font-size: 0.85em; }
"""


def _img(data: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def html_table(table: Table, metrics: Sequence[str], paired: bool = False) -> str:
    """Table 1 cells (mean ± std [95% CI]); ``paired``: each variant minus the reference instead."""
    head1 = "<tr><th rowspan=2>Method</th>" + "".join(
        f"<th colspan={len(metrics)}>{html.escape(SCENARIO_TITLES.get(s, s))}</th>" for s in table.scenarios) + "</tr>"
    sign = "Δ" if paired else "↓"
    head2 = "<tr>" + "".join(f"<th>{sign}{html.escape(m.upper())}</th>" for _ in table.scenarios for m in metrics) + "</tr>"
    body = []
    for v in table.variants:
        if paired and v == table.reference:
            continue
        if paired:
            cells = "".join(
                f"<td class=\"{'best' if table.pair(v, s, m).excludes_zero else ''}\">"
                f"{html.escape(table.pair(v, s, m).text())}</td>" for s in table.scenarios for m in metrics)
        else:
            cells = "".join(
                f"<td class=\"{'best' if table.is_best(v, s, m) else ''}\">{html.escape(table.cell(v, s, m).text())}</td>"
                for s in table.scenarios for m in metrics)
        body.append(f"<tr><td>{html.escape(table.label(v))}</td>{cells}</tr>")
    return f"<table>{head1}{head2}{''.join(body)}</table>"


def training_html(table: Table) -> str:
    """Per variant: steps, samples, time and compute per run, and whether every run converged."""
    head = ("<tr><th>Method</th><th>runs</th><th>steps</th><th>samples</th><th>train time (s)</th>"
            "<th>compute (GFLOP)</th><th>converged</th></tr>")
    body = []
    for v in table.variants:
        t = table.training.get(v)
        if t is None:
            continue
        cells = t.cells()
        body.append(f"<tr><td>{html.escape(table.label(v))}</td>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells)
                    + "</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def write_report(table: Any, collected: Any, out: Path, images: Mapping[str, Path], notes: list[str],
                 conventions: Sequence[str], device: str = "cpu", attention_samples: int = 2,
                 topdown_samples: int = 3) -> Path:
    """``out/report.html``: tables, conventions, plots, trajectories and attention, all embedded."""
    reps = representatives(collected.runs)
    extra: list[tuple[str, bytes, str]] = []
    if reps:
        for title, make, count, caption in (
                ("Trajectories (top-down)", topdown_png, topdown_samples,
                 "Robot frame at t, forward up. Black: ground truth; colours: each variant's prediction (goal "
                 "given); green: pedestrians at t and their true future positions. Samples: the closest "
                 "encounters between a person in view and the robot's path, one per scenario in turn."),
                ("Attention maps", attention_png, attention_samples,
                 "Grad-CAM of the norm of the predicted waypoints on the last layer of each variant's vision "
                 "encoder (Jet, red = highest); white dashed: ground truth, magenta: prediction.")):
            try:
                png = make(reps, count, notes, device)
            except Exception as exc:  # a figure must never cost the whole report
                log.warning("report: %s failed", title, exc_info=True)
                notes.append(f"{title} skipped: {type(exc).__name__}: {exc}")
                png = None
            if png:
                extra.append((title, png, caption))
    else:
        notes.append("no run folders (run.json) found: no trajectories, attention maps or training curves")
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>n2n comparison</title>",
             f"<style>{CSS}</style></head><body><h1>n2n comparison</h1>",
             "".join(f"<p class=small>{html.escape(c)}</p>" for c in conventions),
             "<h2>AOE / ADE / FDE (Table 1 layout)</h2>", html_table(table, ("aoe", "ade", "fde"))]
    parts += ["<h2>Training</h2>", training_html(table)]
    if any(table.cell(v, s, "collision").mean is not None for v in table.variants for s in table.scenarios):
        parts += ["<h2>Collision rate</h2>", html_table(table, ("collision",))]
    if table.reference is not None:
        parts += [f"<h2>Paired differences against {html.escape(table.reference)}</h2>",
                  f"<p class=small>{html.escape(PAIRED_NOTE)}</p>", html_table(table, ("aoe", "ade", "fde"), paired=True)]
    parts.append("<p class=small>Seeds: " + html.escape("; ".join(f"{v}: {', '.join(s)}" for v, s in table.seeds.items()))
                 + "</p>")
    for name, title in (("ade_fde.png", "ADE and FDE per scenario"), ("curves.png", "Training curves")):
        if name in images:
            parts += [f"<h2>{title}</h2>", _img(Path(images[name]).read_bytes(), title)]
    for title, png, caption in extra:
        parts += [f"<h2>{html.escape(title)}</h2>", _img(png, title), f"<p class=small>{html.escape(caption)}</p>"]
    if notes:
        parts += ["<h2>Notes</h2><ul>", *(f"<li class=note>{html.escape(n)}</li>" for n in notes), "</ul>"]
    parts.append("</body></html>")
    return atomic_write_text(out / "report.html", "\n".join(parts))
