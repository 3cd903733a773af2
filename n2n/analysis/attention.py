"""Attention maps of a policy's vision encoder (the paper's Figure 4) and the samples to show.

Two methods, both on the encoder's last convolutional / patch layer and the current frame I_t:

* ``gradcam`` (default): Grad-CAM (Selvaraju et al.) with the L2 norm of the predicted waypoints
  as the target: channel weights = spatial mean of d||pred|| / dA, map = ReLU(sum_c w_c A_c).
* ``activation``: the mean absolute activation over channels (``encoder.feature_map``).

The layer is found without knowing the encoder: every submodule whose output has the shape of
``feature_map`` (or, for a ViT, its patch tokens) is recorded during one forward pass, and the last
one the prediction depends on (non-zero gradient on the current frame) is used. Frozen encoders
work too: the gradient is taken with respect to activations (``torch.autograd.grad``, so no
parameter's ``.grad`` changes), with the image itself requiring grad.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from n2n.analysis.metrics import SCENARIO_ORDER
from n2n.errors import UserError
from n2n.progress import NO_BAR, Bar

METHODS = ("gradcam", "activation")
GT_STYLE = {"colour_": "#ffffff", "dashed": True}
PRED_COLOUR = "#ff00ff"


# ----------------------------------------------------------------------------- maps

@dataclass
class AttentionResult:
    heat: np.ndarray      # float32 (B, H, W) in [0, 1] at the input frame size
    pred: np.ndarray      # float32 (B, n, 2) in the model's units
    layer: str            # the module the map was taken from


def _normalise(cam: "Any", size: tuple[int, int]) -> np.ndarray:
    """(B, h, w) -> (B, H, W) bilinear, each map scaled to [0, 1] (a flat map becomes 0)."""
    import torch.nn.functional as F

    up = F.interpolate(cam[:, None].float(), size=size, mode="bilinear", align_corners=False)[:, 0]
    lo = up.flatten(1).min(1).values[:, None, None]
    hi = up.flatten(1).max(1).values[:, None, None]
    span = hi - lo
    out = (up - lo) / span.clamp_min(1e-12)
    return out.where(span > 1e-12, out.new_zeros(())).detach().cpu().numpy().astype(np.float32)


def _module_names(module: Any) -> dict[int, str]:
    return {id(m): name or type(m).__name__ for name, m in module.named_modules()}


def _layer_output_shape(net: Any, layer: Any, obs: Any) -> tuple[tuple[int, ...], int]:
    """(C, h, w) of the attention layer's map, and the batch size it runs at (B, or B*T when it
    encodes each frame on its own)."""
    import torch

    if hasattr(layer, "feature_map"):  # n2n's vision encoders say it themselves
        with torch.no_grad():
            fmap = layer.feature_map(obs.frames[:, -1:])
        return tuple(fmap.shape[1:]), obs.batch_size * min(obs.frames.shape[1], net.context + 1)
    seen: list[Any] = []
    handle = layer.register_forward_hook(lambda _m, _i, out: seen.append(out))
    try:
        with torch.no_grad():
            net.predict(obs)
    finally:
        handle.remove()
    out = seen[-1] if seen else None
    if not isinstance(out, torch.Tensor) or out.dim() != 4:
        raise UserError(f"{type(layer).__name__} (the policy's attention layer) gives no (B, C, h, w) map")
    return tuple(out.shape[1:]), int(out.shape[0])


def attention_layer(net: Any) -> Any:
    """The policy's attention layer, or a one-line error naming why it has none."""
    try:
        return net.gradcam_layer()
    except NotImplementedError as exc:
        raise UserError(f"no attention map for {type(net).__name__}: {exc}") from None


def _unfreeze(module: Any) -> list[Any]:
    """Frozen encoders switch autograd off in forward; Grad-CAM needs it on for the activations."""
    frozen = [m for m in module.modules() if getattr(m, "frozen", False)]
    for m in frozen:
        m.frozen = False
    return frozen


def gradcam(net: Any, obs: Any) -> AttentionResult:
    """Grad-CAM of ||predicted waypoints|| on the current (last) frame, at the policy's attention
    layer (``net.gradcam_layer()``)."""
    import torch
    from dataclasses import replace

    vision = attention_layer(net)
    B = obs.batch_size
    shape, batch_rows = _layer_output_shape(net, vision, obs)
    T = batch_rows // B  # frames encoded one by one (1: frames stacked into one input)
    C, h, w = shape
    names = _module_names(vision)
    seen: list[tuple[str, torch.Tensor, str]] = []

    def hook(mod, _inp, out):
        if not isinstance(out, torch.Tensor) or not out.requires_grad or out.shape[0] != batch_rows:
            return
        if out.dim() == 4 and tuple(out.shape[1:]) == shape:
            kind = "map"
        elif out.dim() == 3 and out.shape[2] == C and out.shape[1] >= h * w:
            kind = "tokens"  # a ViT: prefix tokens, then h*w patch tokens
        else:
            return
        seen.append((names.get(id(mod), type(mod).__name__), out, kind))

    handles = [m.register_forward_hook(hook) for m in vision.modules()]
    was_training = net.training
    frozen = _unfreeze(net)
    try:
        net.eval()
        x = (obs.frames.float() / 255.0 if obs.frames.dtype == torch.uint8 else obs.frames.float()).requires_grad_(True)
        with torch.enable_grad():
            pred = net.predict(replace(obs, frames=x))
            # in-place activations make several records one tensor: ask for each tensor once
            unique = list({id(t): t for _, t, _ in seen}.values())
            grads = torch.autograd.grad(pred.flatten(1).norm(dim=1).sum(), unique, allow_unused=True) if unique else []
    finally:
        for hd in handles:
            hd.remove()
        for m in frozen:
            m.frozen = True
        net.train(was_training)
    grad_of = {id(t): g for t, g in zip(unique, grads)}
    for name, act, kind in reversed(seen):  # the last layer the output depends on (parameters' .grad untouched)
        grad = grad_of.get(id(act))
        if grad is None:
            continue
        if kind == "tokens":  # patch tokens only: after a ViT's last block only the CLS token counts
            act = act[:, -h * w:].transpose(1, 2).reshape(batch_rows, C, h, w)
            grad = grad[:, -h * w:].transpose(1, 2).reshape(batch_rows, C, h, w)
        if not torch.any(grad.view(B, T, C, h, w)[:, -1] != 0):
            continue
        act = act.detach().view(B, T, C, h, w)[:, -1]
        grad = grad.view(B, T, C, h, w)[:, -1]
        weights = grad.mean(dim=(2, 3), keepdim=True)
        raw = (weights * act).sum(1)
        cam = torch.relu(raw)
        flat = cam.flatten(1).amax(1) <= 0
        if flat.any():  # nothing raises the output anywhere: show the magnitude rather than a blank map
            cam = torch.where(flat[:, None, None], raw.abs(), cam)
            name += " (|Grad-CAM| where no positive evidence)"
        return AttentionResult(_normalise(cam, tuple(obs.frames.shape[-2:])), pred.detach().float().cpu().numpy(), name)
    raise UserError(f"Grad-CAM found no layer of the {type(vision).__name__} encoder with a {shape} output that "
                    f"the prediction depends on; use --method activation")


def activation(net: Any, obs: Any) -> AttentionResult:
    """Mean absolute activation over channels of the attention layer's map on the current frame."""
    import torch

    layer = attention_layer(net)
    if not hasattr(layer, "feature_map"):
        raise UserError(f"{type(layer).__name__} has no feature_map; use --method gradcam")
    with torch.no_grad():
        fmap = layer.feature_map(obs.frames[:, -1:])
        pred = net.predict(obs)
    if fmap.dim() != 4:
        raise UserError(f"{type(layer).__name__}.feature_map returned shape {tuple(fmap.shape)}; "
                        f"expected (B, C, h, w)")
    return AttentionResult(_normalise(fmap.abs().mean(1), tuple(obs.frames.shape[-2:])),
                           pred.float().cpu().numpy(), "feature_map")


def attention_maps(net: Any, obs: Any, method: str = "gradcam") -> AttentionResult:
    """Attention maps of a policy's network (a NavigationNet) for an Observation."""
    from dataclasses import fields

    if method not in METHODS:
        raise UserError(f"unknown attention method '{method}'; valid: {', '.join(METHODS)}")
    device = next(net.parameters()).device
    moved = {f.name: getattr(obs, f.name) for f in fields(obs)}
    obs = type(obs)(**{k: v.to(device) if hasattr(v, "to") else v for k, v in moved.items()})
    return (gradcam if method == "gradcam" else activation)(net, obs)


def method_caption(method: str) -> str:
    if method == "gradcam":
        return ("Grad-CAM of the L2 norm of the predicted waypoints with respect to the last layer of each "
                "model's vision encoder, on the current frame")
    return "Mean absolute activation over channels of the last layer of each model's vision encoder, on the current frame"


# ----------------------------------------------------------------------------- choosing samples

@dataclass(frozen=True)
class Candidate:
    index: int
    traj: str
    frame: int
    scenario: str
    score: float       # metres from the nearest visible person to the robot's path (inf: none)


def windows_of(samples: Any) -> list[tuple[int, str, int, str]]:
    """(sample index, traj, frame, scenario) of every sample of a split, without decoding frames."""
    index = getattr(samples, "index", None)
    if index is not None and hasattr(index, "windows") and hasattr(index, "trajectories"):
        trajs = index.trajectories
        return [(i, trajs[int(k)].name, int(t), trajs[int(k)].scenario) for i, (k, t) in enumerate(index.windows)]
    light = samples.with_load_frames("none") if hasattr(samples, "with_load_frames") else samples
    out = []
    for i in range(len(light)):
        s = light[i]
        out.append((i, str(s["traj"]), int(s["frame"]), str(s.get("scenario", "unlabeled"))))
    return out


def future_offsets(samples: Any) -> np.ndarray:
    """Frame offsets of the future steps from t (stride * 1..n)."""
    context, stride = getattr(samples, "context", None), getattr(samples, "stride", None)
    if context is not None and stride is not None:
        return stride * np.arange(1, int(context) + 1)
    s = samples[0]
    return (s["future_frame_ids"] - s["past_frame_ids"][-1]).numpy()


def person_path_distance(path: np.ndarray, people: np.ndarray, now: np.ndarray) -> float:
    """Closest approach (metres) of a person in view at t to the robot's path; inf when none.

    Robot frame at t: ``path`` (k, 2) the robot's positions, ``people`` (k', P, 2) the pedestrians'
    positions over the same window (NaN: absent), ``now`` (P, 2) where they are at t. "In view":
    at least 0.5 m ahead and within about 45 degrees of the heading.
    """
    now = np.asarray(now, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        seen = np.isfinite(now).all(-1) & (now[:, 0] > 0.5) & (np.abs(now[:, 1]) < now[:, 0])
    if not seen.any():
        return math.inf
    people = np.asarray(people, dtype=np.float64)[:, seen]
    d = np.linalg.norm(people[:, None] - np.asarray(path, dtype=np.float64)[None, :, None], axis=-1)
    return float(np.nanmin(d)) if np.isfinite(d).any() else math.inf


def score_candidates(samples: Any, root: str | Path) -> list[Candidate]:
    """How close a person in view at t comes to the robot's true path over t..t+n, per sample."""
    from n2n.analysis.evaluate import SceneData, robot_frame

    scene = SceneData(root)
    offsets = future_offsets(samples)
    out = []
    for i, traj, t, scen in windows_of(samples):
        score = math.inf
        peds = scene.pedestrians(traj)
        if peds is not None:
            pos, yaw = scene.poses(traj)
            steps = t + np.concatenate([[0], offsets])
            steps = steps[steps < len(pos)]
            to_robot = lambda q: robot_frame(q, pos[t], float(yaw[t]))
            score = person_path_distance(to_robot(pos[steps]), to_robot(peds.positions[steps]),
                                         to_robot(peds.positions[t]))
        out.append(Candidate(i, traj, t, scen, score))
    return out


def prediction_candidates(data: Any) -> list[Candidate]:
    """``score_candidates`` from a ``Predictions`` alone (its true paths and pedestrians)."""
    out = []
    for i in range(len(data)):
        score = math.inf
        if data.has_peds[i]:
            path = np.concatenate([np.zeros((1, 2)), data.gt[i]])
            people = np.concatenate([data.ped_now[i][None], data.ped_future[i]])
            score = person_path_distance(path, people, data.ped_now[i])
        out.append(Candidate(i, str(data.traj[i]), int(data.frame[i]), str(data.scenario[i]), score))
    return out


def choose_samples(candidates: Sequence[Candidate], count: int) -> list[Candidate]:
    """``count`` interesting samples: the closest encounters, taken in turn from each scenario
    (best scenario first), one per trajectory while others remain."""
    if count < 1:
        raise UserError(f"--samples must be >= 1, got {count}")
    groups: dict[str, list[Candidate]] = {}
    for c in sorted(candidates, key=lambda c: (c.score, c.traj, c.frame)):
        groups.setdefault(c.scenario, []).append(c)
    for scen, group in groups.items():
        if all(math.isinf(c.score) for c in group):  # no people: spread over the split instead
            step = max(1, len(group) // 8)
            groups[scen] = group[::step] + [c for k, c in enumerate(group) if k % step]
    order = sorted(groups, key=lambda s: (groups[s][0].score, SCENARIO_ORDER.index(s) if s in SCENARIO_ORDER else 99, s))
    chosen: list[Candidate] = []
    used: set[str] = set()
    while len(chosen) < count and any(groups.values()):
        for scen in order:
            group = groups[scen]
            if not group or len(chosen) >= count:
                continue
            pick = next((c for c in group if c.traj not in used), group[0])
            group.remove(pick)
            chosen.append(pick)
            used.add(pick.traj)
    return chosen


def sample_key_lookup(samples: Any) -> dict[tuple[str, int], int]:
    return {(traj, t): i for i, traj, t, _ in windows_of(samples)}


def check_sample(samples: Any, traj: str, frame: int) -> int:
    """The index of sample (traj, frame); a UserError saying what is valid otherwise."""
    windows = windows_of(samples)
    frames = sorted(t for _, name, t, _ in windows if name == traj)
    if not frames:
        names = sorted({name for _, name, _, _ in windows})
        from n2n.errors import did_you_mean

        shown = names if len(names) <= 12 else names[:12] + ["..."]
        hint = did_you_mean(traj, names).split("valid:")[0]
        raise UserError(f"--traj {traj}: not a trajectory of this split; {hint}valid: {', '.join(shown)}")
    for i, name, t, _ in windows:
        if name == traj and t == frame:
            return i
    raise UserError(f"--frame {frame}: not a sample of {traj} (frames with a full window: {frames[0]}..{frames[-1]})")


# ----------------------------------------------------------------------------- the figure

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
