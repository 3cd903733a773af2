"""The attention figure (the paper's Figure 4): a row per sample, a column per run, each panel the
frame with its attention map and the true and predicted paths, on an exact pixel grid."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from n2n.analysis.attention import METHODS, attention_maps, method_caption
from n2n.analysis.attention_samples import sample_key_lookup
from n2n.errors import UserError
from n2n.progress import NO_BAR, Bar

GT_STYLE = {"colour_": "#ffffff", "dashed": True}
PRED_COLOUR = "#ff00ff"

@dataclass
class Panel:
    title: str
    image: np.ndarray | None            # uint8 (H, W, 3)
    heat: np.ndarray | None             # float (H, W) in [0, 1]
    pred: np.ndarray | None = None      # (n, 2) metres, robot frame
    gt: np.ndarray | None = None
    camera: Any = None                  # CameraModel, None: paths not drawn
    note: str = ""
    title_colour: str = "black"         # the run's colour in the report's other plots


@dataclass
class AttentionFigure:
    fig: Any
    width_px: int
    height_px: int
    caption: str
    panels: list[list[Panel]] = field(default_factory=list)

    def save(self, path: str | Path) -> Path:
        from n2n.analysis.plots import save_figure

        return save_figure(self.fig, path, tight=False)


CAPTION_PT = 7
CAPTION_CHAR_PX = 5.0   # average glyph width at 7 pt and 100 dpi, with margin
CAPTION_LINE_PX = 11


def wrap_caption(caption: str, width_px: int) -> list[str]:
    import textwrap

    return textwrap.wrap(caption, max(30, int((width_px - 12) / CAPTION_CHAR_PX))) or [""]


def figure_size(rows: int, cols: int, image_hw: tuple[int, int], panel_px: int = 320, title_px: int = 24,
                caption_lines: int = 3) -> tuple[int, int, int]:
    """(width, height, panel height) in pixels: the figure is laid out on an exact pixel grid."""
    panel_h = int(round(panel_px * image_hw[0] / image_hw[1]))
    return cols * panel_px, rows * (panel_h + title_px) + caption_lines * CAPTION_LINE_PX + 10, panel_h


def draw_attention_figure(panels: list[list[Panel]], caption: str, panel_px: int = 320, dpi: int = 100
                          ) -> AttentionFigure:
    """Rows of panels (a row per sample, a column per run) on an exact pixel grid."""
    from n2n.analysis.plots import draw_projected_path, new_figure

    if panel_px < 64:
        raise UserError(f"--panel-px must be at least 64, got {panel_px}")
    rows, cols = len(panels), max(len(r) for r in panels)
    shape = next((p.image.shape[:2] for r in panels for p in r if p.image is not None), (3, 4))
    title_px = 24
    lines = wrap_caption(caption, cols * panel_px)
    W, H, panel_h = figure_size(rows, cols, shape, panel_px, title_px, len(lines))
    fig = new_figure(W / dpi, H / dpi, dpi)
    for r, row in enumerate(panels):
        for c, p in enumerate(row):
            top = H - r * (panel_h + title_px) - title_px
            ax = fig.add_axes((c * panel_px / W, (top - panel_h) / H, panel_px / W, panel_h / H))
            ax.set_axis_off()
            ax.set_title(p.title, fontsize=8, pad=3, color=p.title_colour, fontweight="bold")
            if p.image is None:
                ax.text(0.5, 0.5, p.note or "no sample", ha="center", va="center", fontsize=8,
                        transform=ax.transAxes)
                continue
            h, w = p.image.shape[:2]
            ax.imshow(p.image, interpolation="nearest", extent=(0, w, h, 0))
            if p.heat is not None:
                ax.imshow(p.heat, cmap="jet", vmin=0.0, vmax=1.0, alpha=0.45, interpolation="bilinear",
                          extent=(0, w, h, 0))
            if p.camera is not None:
                if p.gt is not None:
                    draw_projected_path(ax, p.gt, p.camera, (h, w), **GT_STYLE)
                if p.pred is not None:
                    draw_projected_path(ax, p.pred, p.camera, (h, w), PRED_COLOUR)
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
    fig.text(6 / W, 1 - (rows * (panel_h + title_px) + 4) / H, "\n".join(lines), fontsize=CAPTION_PT,
             va="top", ha="left", linespacing=1.25)
    return AttentionFigure(fig, W, H, caption, panels)


def run_panels(run: Any, keys: Sequence[tuple[str, int]], method: str, split: str = "test",
               device: str = "cpu") -> tuple[list[Panel], str]:
    """One panel per (traj, frame) for a loaded run; the name of the layer used."""
    from n2n.analysis.evaluate import metres_per_unit, split_samples
    from n2n.device import resolve_device
    from n2n.analysis.plots import camera_from_meta
    from n2n.ingest.gnm import read_meta

    samples = split_samples(run.dataset, split)
    unit = metres_per_unit(samples, run.dataset, run.cfg)
    lookup = sample_key_lookup(samples)
    meta = read_meta(run.dataset.root)
    camera = camera_from_meta(meta)
    from n2n.data.datamodule import collate_samples
    from n2n.models.navnet import Observation

    net = run.net.to(resolve_device(device))
    panels, layer = [], ""
    for traj, frame in keys:
        i = lookup.get((traj, int(frame)))
        title = f"{run.label} · {traj} @ {frame}"
        if i is None:
            panels.append(Panel(title, None, None, note=f"({traj}, {frame}) is no sample of this run's\n"
                                                          f"split '{split}' (context/stride differ?)"))
            continue
        s = samples[i]
        res = attention_maps(net, Observation.from_batch(collate_samples([s])), method)
        layer = res.layer
        image = s["past_frames"][-1].permute(1, 2, 0).numpy()
        gt = np.asarray(s["future_waypoints"], dtype=np.float32) * unit
        panels.append(Panel(title, image, res.heat[0], pred=res.pred[0] * unit, gt=gt, camera=camera))
    return panels, layer


def attention_figure(runs: Sequence[Any], keys: Sequence[tuple[str, int]], method: str = "gradcam",
                     split: str = "test", device: str = "cpu", panel_px: int = 320,
                     colours: dict[str, str] | None = None, bar: Bar = NO_BAR) -> AttentionFigure:
    """The Figure-4 grid: a row per sample, a column per run, with a caption naming the method.
    ``colours``: run label -> the colour of its panel titles (the report's variant colours);
    ``bar`` advances by one per run."""
    if method not in METHODS:
        raise UserError(f"unknown attention method '{method}'; valid: {', '.join(METHODS)}")
    columns, layers, no_camera = [], [], []
    for run in runs:
        bar.describe(f"attention maps of {run.label}")
        panels, layer = run_panels(run, keys, method, split, device)
        for p in panels:
            p.title_colour = (colours or {}).get(run.label, p.title_colour)
        bar.advance()
        columns.append(panels)
        layers.append(f"{run.label}: {layer or '-'}")
        if any(p.image is not None and p.camera is None for p in panels):
            no_camera.append(run.label)
    rows = [[col[r] for col in columns] for r in range(len(keys))]
    caption = (f"{method_caption(method)}; Jet colormap, red = highest. White dashed: ground-truth waypoints; "
               f"magenta: predicted waypoints (goal given), projected with the dataset's camera. "
               f"Layers: {'; '.join(layers)}.")
    if no_camera:
        caption += f" No camera in dataset.yaml for {', '.join(no_camera)}: trajectories not drawn."
    return draw_attention_figure(rows, caption, panel_px)
