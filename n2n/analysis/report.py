"""The comparison report: PNG plots beside results.md and one self-contained ``report.html``.

The HTML embeds every image as base64, so the file can be mailed or attached alone; the images are
also written beside it (``n2n compare --wandb`` logs them). Every variant keeps one colour
(``plots.variant_colours`` of the table's order) in every plot and as the swatch by its name in the
tables; Table 1 is a table per metric whose cells hold two lines at most, so it fits a 1400 px window. Top-down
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

from n2n.analysis.metrics import metric_info, table1_metrics
from n2n.analysis.table import PAIRED_NOTE, Table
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


def curve_logs(runs: Sequence[Any], colours: Mapping[str, str] | None = None
               ) -> tuple[dict[str, dict[str, Any]], dict[str, tuple[str, str]]]:
    """Curves per stage and line label, and a style per label: the variant's colour
    (``colours``, by default by order of appearance), a line style per seed. A stage folder shared
    by several runs (sweeps reuse stages) is drawn once."""
    from n2n.analysis.plots import LINESTYLES, variant_colours

    colours = colours or variant_colours([r.variant for r in runs])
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
            styles[label] = (colours.get(run.variant, "#000000"), LINESTYLES[seeds.index(run.seed) % len(LINESTYLES)])
    return logs, styles


def distance_units(runs: Sequence[Any]) -> dict[str, str]:
    """Per stage, the unit its training ADE/FDE are logged in: metres, or waypoint spacings where
    the stage's config.yaml normalises the data (``data.normalize``); both where runs differ."""
    import yaml

    units: dict[str, set[str]] = {}
    for run in runs:
        for stage, folder in run.stages.items():
            try:
                cfg = yaml.safe_load((folder / "config.yaml").read_text()) or {}
            except (OSError, yaml.YAMLError):
                continue
            normalised = bool((cfg.get("data") or {}).get("normalize")) if isinstance(cfg, dict) else False
            units.setdefault(stage, set()).add("waypoint spacings" if normalised else "m")
    return {stage: " or ".join(sorted(u)) for stage, u in units.items()}


STAGE_ORDER = ("teacher", "pretrain", "finetune", "train")


def _has(table: Any, metric: str) -> bool:
    return any(table.cell(v, s, metric).mean is not None for v in table.variants for s in table.scenarios)


def bar_figures(table: Any) -> dict[str, list[str]]:
    """``{file name: metrics}``: the bar figures of the table's metrics with a value, each metric in
    the figure its ``figure`` names (``ade_fde``: ADE and FDE; a plugin's own by default)."""
    out: dict[str, list[str]] = {}
    for m in table.metrics:
        figure = metric_info(m).figure
        figure = m if figure is None else figure
        if figure and _has(table, m):
            out.setdefault(f"{figure}.png", []).append(m)
    return out


def make_plots(table: Any, collected: Any, out: Path, notes: list[str]) -> dict[str, Path]:
    """The bar figures (``bar_figures``: per-scenario bars per variant) and ``curves.png``
    (training curves), each variant in its colour of ``variant_colours(table.variants)``."""
    from n2n.analysis.plots import (legend_outside, legend_width, metric_bars, new_figure, save_figure,
                                    training_curves_figure, variant_colours)

    colours = variant_colours(table.variants)
    files: dict[str, Path] = {}
    for name, metrics in bar_figures(table).items():
        legend_in = legend_width(table.variants)
        fig = new_figure(max(6.0, 1.3 * len(table.scenarios) * max(1, len(table.variants)) ** 0.5) + legend_in,
                         3.2 * len(metrics))
        handles: dict[str, Any] = {}
        for k, m in enumerate(metrics):
            ax = fig.add_subplot(len(metrics), 1, k + 1)
            means = {v: {s: table.cell(v, s, m).mean for s in table.scenarios} for v in table.variants}
            stds = {v: {s: table.cell(v, s, m).std for s in table.scenarios} for v in table.variants}
            cut = metric_bars(means, stds, table.scenarios, m, ax, colours, unit=metric_info(m).symbol)
            if cut:
                notes.append(f"{name}: {m.upper()} of {', '.join(cut)} is cut at the axis top (hatched, "
                             f"labelled with its value) so the other variants stay readable")
            for h, label in zip(*ax.get_legend_handles_labels()):
                handles.setdefault(label, h)
        legend_outside(fig, list(handles.values()), list(handles), legend_in)
        files[name] = save_figure(fig, out / name)
    logs, styles = curve_logs(collected.runs, colours)
    order = [s for s in STAGE_ORDER if s in logs] + sorted(set(logs) - set(STAGE_ORDER))
    fig = training_curves_figure({s: logs[s] for s in order}, styles=styles,
                                 distance_units=distance_units(collected.runs))
    if fig is not None:
        files["curves.png"] = save_figure(fig, out / "curves.png")
    elif collected.runs:
        notes.append("no training curves: no Lightning CSV log (<stage>/logs/**/metrics.csv) holds train/loss, "
                     "val/loss or val/ade")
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


def topdown_from_predictions(datas: Mapping[str, Any], count: int,
                             colours: Mapping[str, str] | None = None) -> bytes | None:
    """Top-down plots of ``count`` close encounters (chosen from the first ``Predictions``) with
    each label's prediction for them; None when no sample is in every file."""
    from n2n.analysis.attention_samples import choose_samples, prediction_candidates

    if not datas:
        return None
    base = next(iter(datas.values()))
    keys = [(c.traj, c.frame) for c in choose_samples(prediction_candidates(base), count)]
    return _topdown_panels(base, datas, keys, colours)


def _topdown_panels(base: Any, datas: Mapping[str, Any], keys: Sequence[tuple[str, int]],
                    colours: Mapping[str, str] | None) -> bytes | None:
    from n2n.analysis.plots import figure_png, topdown_figure, topdown_sample

    panels = []
    for traj, frame in keys:
        i = base.find(traj, frame)
        if i is None:
            continue
        preds = {label: d.pred[j] for label, d in datas.items() if (j := d.find(traj, frame)) is not None}
        panels.append(topdown_sample(base, i, preds))
    if not panels:
        return None
    return figure_png(topdown_figure(panels, colours=colours))


def topdown_png(reps: Sequence[Any], count: int, notes: list[str], device: str = "cpu",
                colours: Mapping[str, str] | None = None) -> bytes | None:
    """Top-down plots of ``count`` close encounters with every variant's prediction: from the
    runs' predictions files, else from their checkpoints run on those samples."""
    from n2n.analysis.attention_samples import choose_samples, sample_key_lookup, score_candidates
    from n2n.analysis.evaluate import collect_predictions, split_samples
    from n2n.analysis.predictions import load_predictions

    datas: dict[str, Any] = {}
    for rep in reps[:MAX_RUNS_SHOWN]:
        f = rep.predictions_file()
        if f is not None:
            try:
                datas[rep.variant] = load_predictions(f)
            except UserError as exc:
                notes.append(f"top-down plots: {exc}")
    if datas:
        return topdown_from_predictions(datas, count, colours)
    loaded = loadable_runs(reps, notes, "top-down plots")
    if not loaded:
        notes.append("top-down plots skipped: no run has predictions.npz in its eval stage, "
                     "nor a checkpoint with its dataset on disk")
        return None
    first = split_samples(loaded[0].dataset, "test")
    keys = [(c.traj, c.frame) for c in choose_samples(score_candidates(first, loaded[0].dataset.scenes()), count)]
    for run in loaded:
        samples = split_samples(run.dataset, "test")
        lookup = sample_key_lookup(samples)
        idx = [lookup[k] for k in keys if k in lookup]
        if idx:
            datas[run.label] = collect_predictions(run.net, run.dataset, run.cfg, "test", device=device, indices=idx)
    if not datas:
        return None
    return _topdown_panels(next(iter(datas.values())), datas, keys, colours)


ATTENTION_WIDTH_PX = 960  # the attention grid is at least this wide, so one run's heat map still reads
MAX_PANEL_PX = 640


def attention_png(reps: Sequence[Any], count: int, notes: list[str], device: str = "cpu",
                  colours: Mapping[str, str] | None = None) -> bytes | None:
    from n2n.analysis.attention_figure import attention_figure
    from n2n.analysis.attention_samples import choose_samples, score_candidates
    from n2n.analysis.evaluate import split_samples

    loaded = loadable_runs(reps, notes, "attention grid")
    if not loaded:
        notes.append("attention grid skipped: no run with a loadable checkpoint and its dataset on disk")
        return None
    try:
        first = split_samples(loaded[0].dataset, "test")
        picks = choose_samples(score_candidates(first, loaded[0].dataset.scenes()), count)
        panel_px = max(320, min(MAX_PANEL_PX, ATTENTION_WIDTH_PX // len(loaded)))
        fig = attention_figure(loaded, [(c.traj, c.frame) for c in picks], "gradcam", "test", device, panel_px,
                               dict(colours or {}))
    except UserError as exc:
        notes.append(f"attention grid skipped: {exc}")
        return None
    from n2n.analysis.plots import figure_png

    return figure_png(fig.fig, tight=False)


# ----------------------------------------------------------------------------- HTML

# The tables' font is named, not left to the browser: the layout test measures text in DejaVu
# Sans (as wide as any common sans), so a table that fits in it fits in the narrower fallbacks.
TABLE_FONT_PX = 13
CELL_PAD_PX = 7
PAGE_WIDTH_PX = 1400      # Table 1 fits a window this wide without a horizontal scrollbar
BODY_MARGIN_PX = 32
CSS = f"""
body {{ font-family: system-ui, sans-serif; margin: 2em {BODY_MARGIN_PX}px; max-width: {PAGE_WIDTH_PX}px; color: #222; }}
table {{ border-collapse: collapse; margin: 0.6em 0 1.2em; font: {TABLE_FONT_PX}px/1.35 "DejaVu Sans", Verdana, sans-serif; }}
th, td {{ border: 1px solid #ccc; padding: 3px {CELL_PAD_PX}px; text-align: right; white-space: nowrap; }}
th {{ background: #f2f2f2; }} td:first-child, th:first-child {{ text-align: left; }}
td.best {{ background: #eaf6ea; }} td.best .m {{ font-weight: bold; }}
td small {{ color: #555; font-size: 11px; }}
.sw {{ display: inline-block; width: 0.8em; height: 0.8em; margin-right: 0.4em; border-radius: 2px; }}
img {{ max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }}
.note {{ color: #8a5a00; }} .small {{ color: #666; font-size: 0.85em; }}
pre {{ font-size: 0.8em; background: #f7f7f7; padding: 0.6em; overflow-x: auto; }}
"""


def _img(data: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def _method_cell(table: Table, variant: str, colours: Mapping[str, str]) -> str:
    """The variant's name and marks, after a swatch of its colour in the plots."""
    swatch = f'<span class=sw style="background:{colours.get(variant, "#000")}"></span>'
    return f"<td>{swatch}{html.escape(table.label(variant))}</td>"


def _two_line_cell(main: str, interval: str, best: bool) -> str:
    """A cell of at most two lines: the figure (and its mark) on one, its interval on a smaller second."""
    second = f"<br><small>{html.escape(interval)}</small>" if interval else ""
    return f"<td class=\"{'best' if best else ''}\"><span class=m>{html.escape(main)}</span>{second}</td>"


def _scenario_header(scenario: str) -> str:
    """The scenario id, allowed to break after an underscore (never more than once: ids have at
    most one), so a long id takes two short header lines."""
    head, sep, tail = scenario.partition("_")
    return f"<th>{html.escape(head)}{sep}<wbr>{html.escape(tail)}</th>" if sep else f"<th>{html.escape(scenario)}</th>"


def html_table(table: Table, metric: str, paired: bool = False, colours: Mapping[str, str] | None = None) -> str:
    """One metric: a row per variant, a column per scenario; cells mean ± std over a [95% interval]
    line, the best in bold. ``paired``: each variant minus the reference instead, ``*`` where the
    interval excludes zero."""
    from n2n.analysis.plots import variant_colours

    colours = colours or variant_colours(table.variants)
    head = "<tr><th>Method</th>" + "".join(_scenario_header(s) for s in table.scenarios) + "</tr>"
    body = []
    for v in table.variants:
        if paired and v == table.reference:
            continue
        if paired:
            cells = "".join(_two_line_cell(*table.pair(v, s, metric).lines(), bool(table.pair(v, s, metric).excludes_zero))
                            for s in table.scenarios)
        else:
            cells = "".join(_two_line_cell(*table.cell(v, s, metric).lines(), table.is_best(v, s, metric))
                            for s in table.scenarios)
        body.append(f"<tr>{_method_cell(table, v, colours)}{cells}</tr>")
    return f"<table class=metric>{head}{''.join(body)}</table>"


def metric_tables(table: Table, metrics: Sequence[str], paired: bool = False,
                  colours: Mapping[str, str] | None = None) -> list[str]:
    """A heading and a table per metric (one wide Table 1 would not fit a window)."""
    return [part for m in metrics for part in (f"<h3>{'Δ' if paired else metric_info(m).arrow}{html.escape(metric_info(m).title)}</h3>",
                                               html_table(table, m, paired, colours))]


def training_html(table: Table, colours: Mapping[str, str] | None = None) -> str:
    """Per variant: steps, samples, time and compute per run, and whether every run converged."""
    from n2n.analysis.plots import variant_colours

    colours = colours or variant_colours(table.variants)
    head = ("<tr><th>Method</th><th>runs</th><th>steps</th><th>samples</th><th>train time (s)</th>"
            "<th>compute (GFLOP)</th><th>converged</th></tr>")
    body = []
    for v in table.variants:
        t = table.training.get(v)
        if t is None:
            continue
        cells = t.cells()
        body.append(f"<tr>{_method_cell(table, v, colours)}" + "".join(f"<td>{html.escape(c)}</td>" for c in cells)
                    + "</tr>")
    return f"<table>{head}{''.join(body)}</table>"


FIGURE_CAPTIONS = {
    "ade_fde.png": ("ADE and FDE per scenario", "Bars: mean over seeds; error bars: std over seeds. A hatched bar "
                    "is cut at the axis top and labelled with its value."),
    "curves.png": ("Training curves", "Per stage, each metric the stage logged, averaged per epoch; colour: the "
                   "variant, line style: the seed."),
    "topdown.png": ("Trajectories (top-down)",
                    "Robot frame at t, forward up. Black: ground truth; colours: each variant's prediction (goal "
                    "given); green: pedestrians at t and their true future positions. Samples: the closest "
                    "encounters between a person in view and the robot's path, one per scenario in turn."),
    "attention.png": ("Attention maps",
                      "Grad-CAM of the norm of the predicted waypoints on the last layer of each variant's vision "
                      "encoder (Jet, red = highest); white dashed: ground truth, magenta: prediction; titles in the "
                      "variant's colour."),
}


BARS_CAPTION = FIGURE_CAPTIONS["ade_fde.png"][1]


def figure_captions(images: Mapping[str, Any], table: Any) -> list[tuple[str, str, str]]:
    """(file name, title, caption) of each image the report shows, in order: every bar figure
    where ``ade_fde.png`` stands, then the others of ``FIGURE_CAPTIONS``."""
    bars = bar_figures(table)
    out = []
    for name, (title, caption) in FIGURE_CAPTIONS.items():
        if name == "ade_fde.png":
            out += [(n, FIGURE_CAPTIONS[n][0] if n in FIGURE_CAPTIONS else
                     " and ".join(metric_info(m).title for m in ms) + " per scenario", BARS_CAPTION)
                    for n, ms in bars.items() if n in images]
        elif name in images:
            out.append((name, title, caption))
    return out


def report_figures(table: Any, collected: Any, out: Path, notes: list[str], device: str = "cpu",
                   attention_samples: int = 2, topdown_samples: int = 3) -> dict[str, Path]:
    """``topdown.png`` and ``attention.png`` in ``out`` (what can be drawn from the runs; the rest
    is skipped with a note): the report embeds them and ``n2n compare --wandb`` logs them."""
    from n2n.analysis.plots import variant_colours
    from n2n.io import atomic_write_bytes

    reps = representatives(collected.runs)
    if not reps:
        notes.append("no run folders (run.json) found: no trajectories, attention maps or training curves")
        return {}
    colours = variant_colours(table.variants)
    files: dict[str, Path] = {}
    for name, make, count in (("topdown.png", topdown_png, topdown_samples),
                              ("attention.png", attention_png, attention_samples)):
        title = FIGURE_CAPTIONS[name][0]
        try:
            png = make(reps, count, notes, device, colours)
        except Exception as exc:  # a figure must never cost the whole report
            log.warning("report: %s failed", title, exc_info=True)
            notes.append(f"{title} skipped: {type(exc).__name__}: {exc}")
            png = None
        if png:
            files[name] = atomic_write_bytes(out / name, png)
    return files


def tuning_html(dirs: Sequence[str | Path]) -> list[str]:
    """A tuned sweep's budget and chosen values (its ``tuning.md``), as the sweep wrote them."""
    parts = []
    for d in map(Path, dirs):
        path = d / "tuning.md"
        if path.is_file():
            parts += [f"<h2>Tuning ({html.escape(d.name)})</h2>", f"<pre>{html.escape(path.read_text())}</pre>"]
    return parts


def write_report(table: Any, out: Path, images: Mapping[str, Path], notes: list[str],
                 conventions: Sequence[str], legend: Sequence[str] = (), dirs: Sequence[str | Path] = (),
                 closed_loop: Sequence[str] = ()) -> Path:
    """``out/report.html``: tables, conventions, marks, plots, trajectories and attention, all
    embedded; ``images`` by file name (``FIGURE_CAPTIONS``); ``closed_loop``: the closed-loop
    section's HTML (n2n.analysis.closed_loop_table.closed_loop_html), after the paired differences."""
    from n2n.analysis.plots import variant_colours
    from n2n.analysis.table import scenario_names_text

    colours = variant_colours(table.variants)
    metrics = [m for m in table1_metrics(table.metrics) if _has(table, m)]
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>n2n comparison</title>",
             f"<style>{CSS}</style></head><body><h1>n2n comparison</h1>",
             "".join(f"<p class=small>{html.escape(c)}</p>" for c in
                     [*conventions, scenario_names_text(table.scenarios), *legend] if c),
             f"<h2>{html.escape(' / '.join(metric_info(m).label for m in metrics))} per scenario (Table 1)</h2>",
             *metric_tables(table, metrics, colours=colours)]
    parts += ["<h2>Training</h2>", training_html(table, colours)]
    for m in table.metrics:   # the metrics outside Table 1, a table each
        if not metric_info(m).table1 and _has(table, m):
            parts += [f"<h2>{html.escape(metric_info(m).title)}</h2>", html_table(table, m, colours=colours)]
    if table.reference is not None:
        parts += [f"<h2>Paired differences against {html.escape(table.reference)}</h2>",
                  f"<p class=small>{html.escape(PAIRED_NOTE)}</p>",
                  *metric_tables(table, metrics, paired=True, colours=colours)]
    parts += list(closed_loop)
    parts.append("<p class=small>Seeds: " + html.escape("; ".join(f"{v}: {', '.join(s)}" for v, s in table.seeds.items()))
                 + "</p>")
    parts += tuning_html(dirs)
    for name, title, caption in figure_captions(images, table):
        parts += [f"<h2>{html.escape(title)}</h2>", _img(Path(images[name]).read_bytes(), title),
                  f"<p class=small>{html.escape(caption)}</p>"]
    if notes:
        parts += ["<h2>Notes</h2><ul>", *(f"<li class=note>{html.escape(n)}</li>" for n in notes), "</ul>"]
    parts.append("</body></html>")
    return atomic_write_text(out / "report.html", "\n".join(parts))
