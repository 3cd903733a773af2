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

# one colour per model, ground truth always black/white
MODEL_COLOURS = ("#e6194b", "#4363d8", "#f58231", "#911eb4", "#3cb44b", "#f032e6", "#008080", "#9a6324")
GT_COLOUR = "#111111"


def colour(i: int) -> str:
    return MODEL_COLOURS[i % len(MODEL_COLOURS)]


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
    from n2n.data.sim.camera import CameraModel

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
    from n2n.data.sim.camera import CameraModel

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
    (``n2n.data.sim.camera``), so drawing and rendering agree exactly.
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


def plot_topdown(ax, s: TopDownSample, legend: bool = True) -> None:
    """The robot's past and true future, each model's prediction, pedestrians and their futures."""
    from matplotlib.patches import Circle

    ax.set_aspect("equal")
    ax.plot(*_xy(np.concatenate([s.past, np.zeros((1, 2))])), color="0.55", lw=1.5, marker=".", label="past")
    ax.plot(*_xy(np.concatenate([np.zeros((1, 2)), s.gt])), color=GT_COLOUR, lw=2.2, marker="o", ms=3.5,
            label="ground truth")
    for j, (label, pred) in enumerate(s.preds.items()):
        ax.plot(*_xy(np.concatenate([np.zeros((1, 2)), pred])), color=colour(j), lw=1.8, marker="o", ms=3,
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


def topdown_figure(samples: Sequence[TopDownSample], cols: int = 3, panel_in: float = 3.6):
    """Panels side by side with one shared legend below them."""
    rows = max(1, -(-len(samples) // cols))
    cols = min(cols, max(1, len(samples)))
    fig = new_figure(panel_in * cols, panel_in * rows + 0.8)
    handles: dict[str, Any] = {}
    for k, s in enumerate(samples):
        ax = fig.add_subplot(rows, cols, k + 1)
        plot_topdown(ax, s, legend=False)
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    fig.tight_layout(rect=(0, 0.8 / (panel_in * rows + 0.8), 1, 1))
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(6, len(handles)), fontsize=8,
               frameon=False)
    return fig


# ----------------------------------------------------------------------------- bars and curves

def metric_bars(means: Mapping[str, Mapping[str, float | None]], stds: Mapping[str, Mapping[str, float | None]],
                scenarios: Sequence[str], metric: str, ax) -> None:
    """Grouped bars: one group per scenario, one bar per variant (error bar: std over seeds)."""
    variants = list(means)
    width = 0.8 / max(1, len(variants))
    x = np.arange(len(scenarios))
    for j, v in enumerate(variants):
        m = [means[v].get(s) for s in scenarios]
        e = [stds[v].get(s) for s in scenarios]
        ax.bar(x + (j - (len(variants) - 1) / 2) * width, [np.nan if a is None else a for a in m], width,
               yerr=[0 if b is None or np.isnan(b) else b for b in e], capsize=2, color=colour(j), label=v)
    ax.set_xticks(x)
    ax.set_xticklabels([s.replace("_", "\n") for s in scenarios], fontsize=8)
    ax.set_ylabel(f"{metric.upper()} (m)" if metric in ("ade", "fde") else metric.upper())
    ax.grid(axis="y", alpha=0.3)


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


def training_curves_figure(logs: Mapping[str, Mapping[str, Mapping[str, list[float]]]],
                           metrics: Sequence[str] = CURVE_METRICS,
                           styles: Mapping[str, tuple[str, str]] | None = None):
    """``logs[stage][line label] = columns``: a row per stage, a column per metric, a line per label.

    ``styles[label] = (colour, linestyle)``; by default a colour per label. One legend, at the right.
    """
    stages = [s for s in logs if logs[s]]
    if not stages:
        return None
    labels = list(dict.fromkeys(label for s in stages for label in logs[s]))
    styles = dict(styles or {})
    for j, label in enumerate(labels):
        styles.setdefault(label, (colour(j), LINESTYLES[(j // len(MODEL_COLOURS)) % len(LINESTYLES)]))
    legend_in = 0.3 + 0.075 * max(len(x) for x in labels)
    fig = new_figure(3.6 * len(metrics) + legend_in, 2.6 * len(stages))
    handles: dict[str, Any] = {}
    for r, stage in enumerate(stages):
        for c, metric in enumerate(metrics):
            ax = fig.add_subplot(len(stages), len(metrics), r * len(metrics) + c + 1)
            drew = False
            for label, cols in logs[stage].items():
                curve = epoch_curve(cols, metric)
                if curve is not None:
                    col, ls = styles[label]
                    (line,) = ax.plot(*curve, color=col, ls=ls, lw=1.4, label=label)
                    handles.setdefault(label, line)
                    drew = True
            ax.set_title(f"{stage}: {metric}", fontsize=9)
            ax.set_xlabel("epoch")
            ax.grid(alpha=0.3)
            if not drew:
                ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes, color="0.5")
    right = 1 - legend_in / (3.6 * len(metrics) + legend_in)
    fig.tight_layout(rect=(0, 0, right, 1))
    fig.legend(list(handles.values()), list(handles), loc="center left", bbox_to_anchor=(right, 0.5), fontsize=7,
               frameon=False)
    return fig
