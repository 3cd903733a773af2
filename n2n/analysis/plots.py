"""Figures: ground-point projection into the camera, top-down trajectory plots, metric bars and
training curves. Figures are built on ``matplotlib.figure.Figure`` (no pyplot state), so they are
safe to make in a long-running process and in tests.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from n2n.io import atomic_write

# One qualitative palette for the variants: matplotlib's tab10 without green and grey (pedestrians
# are green, the robot's past grey, ground truth black), then eight more from tab20/tab20b/tab20c,
# each picked the farthest (RGB distance) from those before it and from the fixed colours, so the
# first 16 variants each get a colour of their own (pairwise distance > 0.2; tests/test_report.py).
MODEL_COLOURS = ("#1f77b4", "#ff7f0e", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf",
                 "#dbdb8d", "#9edae5", "#393b79", "#d6616b", "#6baed6", "#f7b6d2", "#fdae6b", "#8ca252")
GT_COLOUR = "#111111"


def colour(i: int) -> str:
    return MODEL_COLOURS[i % len(MODEL_COLOURS)]


def variant_colours(variants: Sequence[str]) -> dict[str, str]:
    """A colour per variant, by its place in ``variants`` (the table's order): every plot and
    table marker of one report takes its colours from this one map."""
    return {v: colour(i) for i, v in enumerate(dict.fromkeys(variants))}


# ----------------------------------------------------------------------------- figures

def new_figure(width_in: float, height_in: float, dpi: int = 100):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def figure_png(fig, dpi: int | None = None, tight: bool = True) -> bytes:
    """PNG bytes of a figure; ``tight=False`` keeps the exact figure size in pixels."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi or fig.dpi, bbox_inches="tight" if tight else None)
    return buf.getvalue()


def save_figure(fig, path: str | Path, tight: bool = True) -> Path:
    data = figure_png(fig, tight=tight)
    return atomic_write(path, lambda fh: fh.write(data))


# ----------------------------------------------------------------------------- camera

def camera_from_meta(meta: Mapping[str, Any], image_size: Sequence[int] | None = None):
    """The ``CameraModel`` that ``dataset.yaml`` records (``camera`` + ``image_size``), or None."""
    from n2n.sim.camera import CameraModel

    cam = meta.get("camera") if isinstance(meta, Mapping) else None
    size = image_size or meta.get("image_size")
    if not isinstance(cam, Mapping) or not size:
        return None
    try:
        return CameraModel.from_dict(dict(cam), (int(size[0]), int(size[1])))
    except (KeyError, TypeError, ValueError):
        return None


def as_camera(camera: Any, image_size: Sequence[int] | None = None):
    """A ``CameraModel`` from itself or from dataset.yaml's ``camera`` mapping plus ``image_size``."""
    from n2n.sim.camera import CameraModel

    if isinstance(camera, CameraModel):
        return camera
    size = image_size or camera.get("image_size")
    if size is None:
        raise ValueError("a camera mapping needs the image size [H, W] its intrinsics are for")
    return CameraModel.from_dict(dict(camera), (int(size[0]), int(size[1])))


def project_ground_points(points_xy: np.ndarray, camera: Any, image_size: Sequence[int] | None = None,
                          display_size: Sequence[int] | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot-frame ground points ``(N, 2)`` (x forward, y left, metres) -> ``(u, v, visible)``.

    ``camera``: a ``CameraModel`` or the ``camera`` mapping of dataset.yaml ({fx, fy, cx, cy,
    height_m, pitch_rad}) with ``image_size`` [H, W] (the size the intrinsics are for).
    ``display_size`` [H, W] rescales u, v to a frame shown at another size. (u, v) are continuous
    image coordinates: the point lands in pixel (row floor(v), column floor(u)). ``visible``: in
    front of the camera and inside the image. Uses the simulator's pinhole model
    (``n2n.sim.camera``), so drawing and rendering agree exactly.
    """
    cam = as_camera(camera, image_size)
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    uv, in_front = cam.project(pts)
    u, v = uv[:, 0], uv[:, 1]
    h, w = cam.height, cam.width
    if display_size is not None:
        u = u * display_size[1] / w
        v = v * display_size[0] / h
        h, w = int(display_size[0]), int(display_size[1])
    visible = in_front & np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return u, v, visible


def draw_projected_path(ax, path_xy: np.ndarray, camera: Any, display_size: Sequence[int], colour_: str,
                        label: str | None = None, dashed: bool = False) -> None:
    """Draw a robot-frame ground path, starting at the robot, on an image axis.

    Points in front of the camera are joined; the axis limits clip what falls outside the image
    (the robot's own position projects below the bottom edge, so the path enters from there).
    """
    import matplotlib.patheffects as pe

    cam = as_camera(camera)
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)])
    u, v, _ = project_ground_points(pts, cam, display_size=display_size)
    _, front = cam.project(pts)
    if front.sum() < 2:
        return
    outline = [pe.Stroke(linewidth=3.4, foreground="black"), pe.Normal()]
    ax.plot(u[front], v[front], color=colour_, lw=2.0, ls="--" if dashed else "-", marker="o", ms=3.0,
            label=label, path_effects=outline)


# ----------------------------------------------------------------------------- top-down

@dataclass
class TopDownSample:
    """One sample to draw from above, everything in the robot frame at t, metres."""

    title: str
    past: np.ndarray                 # (n, 2)
    gt: np.ndarray                   # (n, 2)
    preds: dict[str, np.ndarray]     # label -> (n, 2)
    ped_now: np.ndarray              # (P, 2), NaN rows absent
    ped_future: np.ndarray           # (n, P, 2)
    ped_radius: np.ndarray           # (P,)
    goal: np.ndarray | None = None


def topdown_sample(data: Any, i: int, preds: Mapping[str, np.ndarray], title: str | None = None) -> TopDownSample:
    """A ``TopDownSample`` from a ``Predictions`` row and the models' predictions for it."""
    return TopDownSample(title=title or f"{data.traj[i]} @ {int(data.frame[i])} ({data.scenario[i]})",
                         past=data.past[i], gt=data.gt[i], preds=dict(preds), ped_now=data.ped_now[i],
                         ped_future=data.ped_future[i], ped_radius=data.ped_radius[i], goal=data.goal[i])


def _xy(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robot frame -> plot axes: forward up, left on the left."""
    p = np.asarray(p).reshape(-1, 2)
    return -p[:, 1], p[:, 0]


def plot_topdown(ax, s: TopDownSample, legend: bool = True, colours: Mapping[str, str] | None = None) -> None:
    """The robot's past and true future, each model's prediction, pedestrians and their futures.
    ``colours``: label -> colour (the report's variant colours); by default by order."""
    from matplotlib.patches import Circle

    ax.set_aspect("equal")
    ax.plot(*_xy(np.concatenate([s.past, np.zeros((1, 2))])), color="0.55", lw=1.5, marker=".", label="past")
    ax.plot(*_xy(np.concatenate([np.zeros((1, 2)), s.gt])), color=GT_COLOUR, lw=2.2, marker="o", ms=3.5,
            label="ground truth")
    for j, (label, pred) in enumerate(s.preds.items()):
        ax.plot(*_xy(np.concatenate([np.zeros((1, 2)), pred])), color=(colours or {}).get(label, colour(j)),
                lw=1.8, marker="o", ms=3,
                label=label)
    ax.plot([0], [0], marker=(3, 0, 0), ms=11, color="black", ls="none")  # the robot, facing up
    drew_ped = False
    for p in range(s.ped_now.shape[0] if s.ped_now.ndim == 2 else 0):
        now = s.ped_now[p]
        fut = s.ped_future[:, p]
        if not np.isfinite(now).all() and not np.isfinite(fut).any():
            continue
        r = float(s.ped_radius[p]) if np.isfinite(s.ped_radius[p]) else 0.3
        if np.isfinite(now).all():
            x, y = _xy(now)
            ax.add_patch(Circle((x[0], y[0]), r, color="tab:green", alpha=0.35, lw=0))
        track = np.concatenate([now[None], fut])
        track = track[np.isfinite(track).all(-1)]
        if len(track) >= 2:
            ax.plot(*_xy(track), color="tab:green", lw=1.0, ls=":", marker=".", ms=3,
                    label=None if drew_ped else "pedestrians (true future)")
            drew_ped = True
    if s.goal is not None and np.isfinite(s.goal).all():
        ax.plot(*_xy(s.goal), marker="*", ms=10, color="gold", mec="black", ls="none", label="goal")
    pts = [s.past, s.gt, *s.preds.values(), np.zeros((1, 2))]
    allp = np.concatenate([np.asarray(p).reshape(-1, 2) for p in pts])
    lo, hi = allp.min(0) - 1.5, allp.max(0) + 1.5
    ax.set_xlim(-hi[1], -lo[1])
    ax.set_ylim(lo[0], hi[0])
    ax.set_xlabel("right (m)")
    ax.set_ylabel("forward (m)")
    ax.set_title(s.title, fontsize=9)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=7, loc="best")


def topdown_figure(samples: Sequence[TopDownSample], cols: int = 3, panel_in: float = 3.6,
                   colours: Mapping[str, str] | None = None):
    """Panels side by side with one shared legend below them."""
    rows = max(1, -(-len(samples) // cols))
    cols = min(cols, max(1, len(samples)))
    fig = new_figure(panel_in * cols, panel_in * rows + 0.8)
    handles: dict[str, Any] = {}
    for k, s in enumerate(samples):
        ax = fig.add_subplot(rows, cols, k + 1)
        plot_topdown(ax, s, legend=False, colours=colours)
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    fig.tight_layout(rect=(0, 0.8 / (panel_in * rows + 0.8), 1, 1))
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(6, len(handles)), fontsize=8,
               frameon=False)
    return fig


# ----------------------------------------------------------------------------- bars and curves

OUTLIER_FACTOR = 2.5   # a bar this many times the median bar is "far off": the axis is clipped below it
HEADROOM = 1.25        # the clipped axis ends this far above the tallest bar that is not far off


def bar_limit(values: Sequence[float]) -> float | None:
    """The top of a bar axis that keeps ordinary bars readable: None (matplotlib's own) unless a
    bar's top is over ``OUTLIER_FACTOR`` times the median top, else headroom above the rest."""
    tops = np.asarray([v for v in values if np.isfinite(v) and v > 0], dtype=float)
    if len(tops) < 3:
        return None
    far = tops > OUTLIER_FACTOR * np.median(tops)
    if not far.any() or far.all():
        return None
    return float(HEADROOM * tops[~far].max())


def metric_bars(means: Mapping[str, Mapping[str, float | None]], stds: Mapping[str, Mapping[str, float | None]],
                scenarios: Sequence[str], metric: str, ax, colours: Mapping[str, str] | None = None,
                unit: str = "") -> list[str]:
    """Grouped bars: one group per scenario, one bar per variant (error bar: std over seeds).

    A bar far above the others (``bar_limit``) is cut at the axis top, hatched and labelled with
    its value, so one diverged variant does not squash the rest. Returns the variants cut.
    """
    variants = list(means)
    colours = colours or variant_colours(variants)
    width = 0.8 / max(1, len(variants))
    x = np.arange(len(scenarios))
    num = lambda a: np.nan if a is None else float(a)
    tops = [num(means[v].get(s)) + (0.0 if not np.isfinite(num(stds[v].get(s))) else num(stds[v].get(s)))
            for v in variants for s in scenarios]
    limit = bar_limit(tops)
    cut: list[str] = []
    for j, v in enumerate(variants):
        m = np.asarray([num(means[v].get(s)) for s in scenarios])
        e = np.asarray([num(stds[v].get(s)) for s in scenarios])
        e = np.where(np.isfinite(e), e, 0.0)
        xs = x + (j - (len(variants) - 1) / 2) * width
        over = np.isfinite(m) & (m > limit) if limit is not None else np.zeros(len(m), bool)
        ax.bar(xs[~over], m[~over], width, yerr=e[~over], capsize=2, color=colours[v], label=v)
        if over.any():
            cut.append(v)
            ax.bar(xs[over], np.full(over.sum(), limit), width, color=colours[v], hatch="//", edgecolor="white",
                   lw=0)
            for xi, mi in zip(xs[over], m[over]):
                ax.text(xi, limit * 0.98, f"{mi:.2f}", rotation=90, ha="center", va="top", fontsize=7,
                        color="black", bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.85})
    if limit is not None:
        ax.set_ylim(0, limit)
    ax.set_xticks(x)
    ax.set_xticklabels([s.replace("_", "\n") for s in scenarios], fontsize=8)
    ax.set_ylabel(f"{metric.upper()} ({unit})" if unit else metric.upper())
    ax.grid(axis="y", alpha=0.3)
    return cut


def legend_outside(fig, handles: Sequence[Any], labels: Sequence[str], width_in: float) -> None:
    """One legend in a strip of ``width_in`` inches right of every axis, so it covers no data."""
    right = 1 - width_in / fig.get_figwidth()
    fig.tight_layout(rect=(0, 0, right, 1))
    fig.legend(list(handles), list(labels), loc="center left", bbox_to_anchor=(right, 0.5), fontsize=8,
               frameon=False)


def legend_width(labels: Sequence[str]) -> float:
    """Inches a legend of ``labels`` needs at 8 pt (its swatch, and the longest label)."""
    return 0.55 + 0.075 * max((len(x) for x in labels), default=0)


def read_lightning_csv(path: str | Path) -> dict[str, list[float]]:
    """Columns of a Lightning CSVLogger ``metrics.csv``; empty cells become NaN."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols: dict[str, list[float]] = {}
    for row in rows:
        for k, v in row.items():
            if k is None:
                continue
            try:
                cols.setdefault(k, []).append(float(v) if v not in (None, "") else np.nan)
            except ValueError:
                cols.setdefault(k, []).append(np.nan)
    return cols


def epoch_curve(cols: Mapping[str, list[float]], name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(epochs, values) of a logged metric, averaged per epoch (step-level logs included).

    Lightning writes ``name``, or ``name_epoch`` / ``name_step`` when logged both ways.
    """
    for key in (f"{name}_epoch", name, f"{name}_step"):
        if key in cols:
            vals = np.asarray(cols[key], dtype=float)
            break
    else:
        return None
    epochs = np.asarray(cols.get("epoch", np.arange(len(vals))), dtype=float)
    ok = np.isfinite(vals) & np.isfinite(epochs)
    if not ok.any():
        return None
    e, v = epochs[ok], vals[ok]
    uniq = np.unique(e)
    return uniq, np.array([v[e == u].mean() for u in uniq])


CURVE_METRICS = ("train/loss", "val/loss", "val/ade")


LINESTYLES = ("-", "--", ":", "-.")


def curve_ylabel(metric: str, distance_unit: str = "m") -> str:
    """The y label of a training curve, with its unit: a metric in metres (ADE, FDE) in
    ``distance_unit``, losses in arbitrary units (each stage's loss has its own scale)."""
    from n2n.analysis.metrics import metric_info

    name = metric.split("/")[-1]
    split = metric.split("/")[0] if "/" in metric else ""
    info = metric_info(name)
    if info.unit == "metres":
        return f"{split} {info.label} ({distance_unit})".strip()
    if name == "loss":
        return f"{split} loss (a.u.)".strip()
    return metric


def training_curves_figure(logs: Mapping[str, Mapping[str, Mapping[str, list[float]]]],
                           metrics: Sequence[str] = CURVE_METRICS,
                           styles: Mapping[str, tuple[str, str]] | None = None,
                           distance_units: Mapping[str, str] | None = None):
    """``logs[stage][line label] = columns``: a row per stage, a panel per metric the stage logged
    (a metric no line of the stage logged gets no panel), a line per label; None when nothing is
    logged. ``styles[label] = (colour, linestyle)``, by default a colour per label;
    ``distance_units[stage]``: the unit of its ADE/FDE (default metres). One legend, at the right.
    """
    from matplotlib.ticker import MaxNLocator

    curves = {stage: {metric: {label: c for label, cols in logs[stage].items()
                               if (c := epoch_curve(cols, metric)) is not None} for metric in metrics}
              for stage in logs}
    curves = {stage: {m: lines for m, lines in per.items() if lines} for stage, per in curves.items()}
    stages = [s for s in curves if curves[s]]
    if not stages:
        return None
    labels = list(dict.fromkeys(label for s in stages for lines in curves[s].values() for label in lines))
    styles = dict(styles or {})
    for j, label in enumerate(labels):
        styles.setdefault(label, (colour(j), LINESTYLES[(j // len(MODEL_COLOURS)) % len(LINESTYLES)]))
    cols = max(len(curves[s]) for s in stages)
    legend_in = legend_width(labels)
    fig = new_figure(3.6 * cols + legend_in, 2.6 * len(stages))
    handles: dict[str, Any] = {}
    for r, stage in enumerate(stages):
        for c, (metric, lines) in enumerate(curves[stage].items()):
            ax = fig.add_subplot(len(stages), cols, r * cols + c + 1)
            for label, (x, y) in lines.items():
                col, ls = styles[label]
                (line,) = ax.plot(x, y, color=col, ls=ls, lw=1.4, marker="." if len(x) < 8 else None, label=label)
                handles.setdefault(label, line)
            ax.set_title(f"{stage}: {metric}", fontsize=9)
            ax.set_xlabel("epoch")
            ax.set_ylabel(curve_ylabel(metric, (distance_units or {}).get(stage, "m")), fontsize=8)
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
            ax.grid(alpha=0.3)
    legend_outside(fig, list(handles.values()), list(handles), legend_in)
    return fig
