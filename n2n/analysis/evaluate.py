"""Offline evaluation of a Student on a dataset split: predictions, metrics.json, predictions .npz.

``evaluate`` runs the Student goal-directed on every sample of a split, converts waypoints to
metres in the robot frame, looks up each pedestrian's true future position (``pedestrians.npz``)
and aggregates the metric plugins per scenario and for ``all``. ``save_predictions`` writes every
array the metrics need, so ``metrics_from_predictions(path)`` recomputes the same figures from that
file alone.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from n2n.analysis.metrics import DEFAULT_METRICS, aggregate, build_metrics, conventions, metric_names, scenario_order
from n2n.analysis.predictions import Predictions, load_predictions, save_predictions_npz
from n2n.device import resolve_device
from n2n.errors import UserError
from n2n.io import atomic_write_json
from n2n.progress import NO_BAR, Bar

# ----------------------------------------------------------------------------- scene data

def robot_frame(points: np.ndarray, position: np.ndarray, yaw: float) -> np.ndarray:
    """World points (..., 2) into the robot frame at (position, yaw): ``R(-yaw) (q - p)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - position
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


class SceneData:
    """The people around each window of a dataset, from its scene source (the dataset contract's
    ``scenes()``: poses and pedestrians per trajectory), in the robot frame."""

    def __init__(self, scenes: Any):
        self.scenes = scenes

    def people_around(self, traj: str, t: int, future: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(now (P, 2), future (n, P, 2), radius (P,)) in the robot frame at t; None without data.

        ``future`` holds the local frame indices of the future steps (t + stride * k).
        """
        peds = self.scenes.pedestrians(traj)
        if peds is None:
            return None
        position, yaw = self.scenes.poses(traj)
        T = len(peds.positions)
        if T != len(position):
            raise UserError(f"{self.scenes.where(traj)}: {T} time steps but the trajectory's poses have {len(position)}")
        steps = np.concatenate([[t], np.asarray(future, dtype=np.int64)])
        pts = robot_frame(peds.positions[steps], position[t], float(yaw[t]))  # NaN stays NaN
        return pts[0].astype(np.float32), pts[1:].astype(np.float32), peds.radius.astype(np.float32)


def _pad_people(items: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None], n: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    P = max([len(it[2]) for it in items if it is not None] + [0])
    N = len(items)
    now = np.full((N, P, 2), np.nan, np.float32)
    fut = np.full((N, n, P, 2), np.nan, np.float32)
    rad = np.full((N, P), np.nan, np.float32)
    has = np.zeros(N, dtype=bool)
    for i, it in enumerate(items):
        if it is None:
            continue
        p = len(it[2])
        now[i, :p], fut[i, :, :p], rad[i, :p] = it
        has[i] = True
    return now, fut, rad, has


# ----------------------------------------------------------------------------- metrics

def metric_plugins(data: Predictions, metrics: Sequence[str] | None = None,
                   metric_params: Mapping[str, Mapping[str, Any]] | None = None) -> tuple[list[str], list[Any]]:
    """The metric names and plugins ``data`` was evaluated with (``data.info``), unless given."""
    names = list(metrics if metrics is not None else data.info.get("metrics", DEFAULT_METRICS))
    params = metric_params if metric_params is not None else data.info.get("metric_params", {})
    return names, build_metrics(names, params)


def compute_metrics(data: Predictions, metrics: Sequence[str] | None = None,
                    metric_params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The metrics.json dict of ``data``: rows per scenario and ``all``, plus ``_conventions``.

    Metric names and parameters default to those recorded in ``data.info`` (so a predictions file
    reproduces its evaluation), then to all four metrics with their card defaults.
    """
    names, plugins = metric_plugins(data, metrics, metric_params)
    results = {m.name: m.compute(data) for m in plugins}
    out: dict[str, Any] = aggregate(results, data.scenario)
    out["_conventions"] = conventions(plugins)
    info = {k: v for k, v in data.info.items() if k not in ("metrics", "metric_params")}
    out["_info"] = {**info, "metrics": names, "metric_params": {m.name: m.params() for m in plugins if m.params()}}
    return out


def metrics_from_predictions(path: str | Path, metrics: Sequence[str] | None = None,
                             metric_params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Recompute metrics.json from a predictions .npz alone."""
    return compute_metrics(load_predictions(path), metrics, metric_params)


def write_metrics(metrics: Mapping[str, Any], path: str | Path) -> Path:
    return atomic_write_json(path, metrics)


# ----------------------------------------------------------------------------- evaluation

def split_samples(dataset: Any, split: str, load_frames: str = "past") -> Any:
    """``dataset.split(split)`` decoding only the frames needed (when the plugin supports it)."""
    has = getattr(dataset, "has_split", None)
    if callable(has) and not has(split):
        valid = getattr(dataset, "splits", lambda: [])()
        raise UserError(f"dataset {getattr(dataset, 'root', dataset)}: no split '{split}'; "
                        f"valid: {', '.join(valid) or '(none)'}")
    try:
        return dataset.split(split, load_frames=load_frames)
    except TypeError:  # a plugin with the minimal contract: split(name) only
        return dataset.split(split)


def metres_per_unit(samples: Any, dataset: Any, cfg: Mapping[str, Any]) -> float:
    """The factor turning the split's waypoints into metres (1 unless the data is normalised)."""
    scale = getattr(samples, "scale", None)
    if scale is not None:  # WindowDataset knows the factor it applied
        return 1.0 / float(scale)
    data_cfg = cfg.get("data", {}) if isinstance(cfg, Mapping) else {}
    if not data_cfg.get("normalize"):
        return 1.0
    info = getattr(dataset, "info", None)
    spacing = getattr(info, "metric_waypoint_spacing", None) or data_cfg.get("metric_waypoint_spacing")
    if not spacing:
        raise UserError("data.normalize is true but the dataset records no metric_waypoint_spacing; "
                        "set data.metric_waypoint_spacing (metres per frame) to evaluate in metres")
    return float(spacing) * int(data_cfg.get("stride", getattr(info, "stride", 1)) or 1)


def predict_split(net: Any, samples: Any, batch_size: int = 64, device: str = "cpu",
                  num_workers: int = 0, indices: Sequence[int] | None = None
                  ) -> Iterable[tuple[dict[str, Any], np.ndarray]]:
    """Yield (collated batch, predictions (B, n, 2) in the split's units), goal-directed: every
    policy gets the same observation (frames, goal position, goal image, past waypoints)."""
    import torch
    from torch.utils.data import DataLoader, Subset

    from n2n.data.datamodule import collate_samples
    from n2n.models.navnet import Observation

    ds = Subset(samples, list(indices)) if indices is not None else samples
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_samples)
    for batch in loader:
        obs = Observation.from_batch(batch, device)
        with torch.inference_mode():
            pred = net.predict(obs)
        yield batch, pred.float().cpu().numpy()


def collect_predictions(net: Any, dataset: Any, cfg: Mapping[str, Any], split: str = "test",
                        batch_size: int = 64, device: str = "cpu", num_workers: int = 0,
                        indices: Sequence[int] | None = None, bar: Bar = NO_BAR) -> Predictions:
    """Run a policy's network over a split (or some of its samples) and gather a ``Predictions``;
    ``bar`` counts the samples."""
    import torch

    device = resolve_device(device)
    samples = split_samples(dataset, split)
    unit = metres_per_unit(samples, dataset, cfg)
    scene = SceneData(dataset.scenes())
    first = next(iter(net.parameters()), None)
    old_device = first.device if first is not None else torch.device("cpu")
    was_training = net.training
    net.to(device).eval()
    if len(samples):
        from n2n.models.navnet import require_fields

        require_fields(net, samples[0], str(getattr(dataset, "kind", type(dataset).__name__)),
                       str((cfg.get("policy") or {}).get("name", type(net).__name__)))
    cols: dict[str, list] = {k: [] for k in ("pred", "gt", "past", "goal", "scenario", "traj", "frame", "people")}
    bar.set_total(len(samples) if indices is None else len(indices))
    try:
        for batch, pred in predict_split(net, samples, batch_size, device, num_workers, indices):
            bar.advance(len(pred))
            cols["pred"].append(pred * unit)
            cols["gt"].append(batch["future_waypoints"].numpy() * unit)
            cols["past"].append(batch["past_waypoints"].numpy() * unit)
            cols["goal"].append(batch["goal"].numpy() * unit)
            cols["scenario"] += list(batch["scenario"])
            cols["traj"] += list(batch["traj"])
            frames = batch["frame"].numpy() if hasattr(batch["frame"], "numpy") else np.asarray(batch["frame"])
            cols["frame"].append(frames)
            steps = (batch["future_frame_ids"] - batch["past_frame_ids"][:, -1:]).numpy()
            for traj, t, st in zip(batch["traj"], frames, steps):
                cols["people"].append(scene.people_around(traj, int(t), int(t) + st))
    finally:
        net.to(old_device).train(was_training)
    if not cols["pred"]:
        raise UserError(f"split '{split}' of {dataset.root} has no samples to evaluate")
    n = cols["pred"][0].shape[1]
    now, fut, rad, has = _pad_people(cols["people"], n)
    return Predictions(pred=np.concatenate(cols["pred"]).astype(np.float32),
                       gt=np.concatenate(cols["gt"]).astype(np.float32),
                       scenario=np.asarray(cols["scenario"], dtype=str), traj=np.asarray(cols["traj"], dtype=str),
                       frame=np.concatenate(cols["frame"]).astype(np.int64),
                       past=np.concatenate(cols["past"]).astype(np.float32),
                       goal=np.concatenate(cols["goal"]).astype(np.float32),
                       ped_now=now, ped_future=fut, ped_radius=rad, has_peds=has,
                       info={"split": split, "dataset": str(dataset.root), "metres_per_unit": unit})


def evaluate(net: Any, cfg: Mapping[str, Any], dataset: Any, split: str = "test",
             metrics: Sequence[str] = DEFAULT_METRICS, batch_size: int = 64, device: str = "cpu",
             save_predictions: str | Path | None = None, *,
             metric_params: Mapping[str, Mapping[str, Any]] | None = None,
             metrics_path: str | Path | None = None, num_workers: int = 0,
             info: Mapping[str, Any] | None = None, bar: Bar = NO_BAR) -> dict[str, Any]:
    """Evaluate a policy's ``net`` (a NavigationNet) on ``dataset.split(split)``; returns the metrics.json dict.

    ``metric_params``: per-metric overrides, e.g. ``{"aoe": {"min_gt_norm": 0.38}, "collision":
    {"radius": 0.4}}``. ``metrics_path`` writes metrics.json there (atomically);
    ``save_predictions`` writes the predictions .npz; ``info`` adds entries to the ``_info`` record
    (e.g. the checkpoint); ``bar`` counts the samples. The network is returned to its device and
    mode afterwards.
    """
    names = list(metrics)
    build_metrics(names, metric_params)  # bad names or params fail before the model runs
    data = collect_predictions(net, dataset, cfg, split, batch_size, device, num_workers, bar=bar)
    data.info.update(dict(info or {}))
    data.info.update({"metrics": names, "metric_params": {k: dict(v) for k, v in (metric_params or {}).items()}})
    result = compute_metrics(data)
    if save_predictions is not None:
        save_predictions_npz(data, save_predictions)
    if metrics_path is not None:
        write_metrics(result, metrics_path)
    return result


# ----------------------------------------------------------------------------- printing

def format_metrics_table(metrics: Mapping[str, Any], columns: Sequence[str] | None = None) -> str:
    """A plain-text table: one row per scenario (``all`` last), the metric columns (by default every
    registered metric the rows hold, in table order) and n."""
    rows = scenario_order([k for k in metrics if not k.startswith("_")])
    if columns is None:
        columns = metric_names(k for r in rows for k in metrics[r])
    cols = [c for c in columns if any(c in metrics[r] for r in rows)]
    header = ["scenario", *cols, "n"]
    body = []
    for r in rows:
        row = metrics[r]
        body.append([r, *("-" if row.get(c) is None else f"{row[c]:.3f}" for c in cols), str(row.get("n", ""))])
    widths = [max(len(x) for x in col) for col in zip(header, *body)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    out = [line(header), line(["-" * w for w in widths]), *map(line, body)]
    conv = metrics.get("_conventions", {})
    if conv:
        out.append("")
        out += [f"{k}: {v}" for k, v in conv.items() if k in cols]
    total = metrics.get("all", {})
    for name in cols:
        if f"{name}_n" in total:
            out.append(f"{name}: counted on {total[f'{name}_n']} of {total.get('n')} samples (the others excluded)")
    if total.get("collision_no_ped_data"):
        out.append(f"collision: {total['collision_no_ped_data']} of {total.get('n')} samples have no pedestrian data "
                   f"(no pedestrians.npz) and count as no collision")
    return "\n".join(out)


# ----------------------------------------------------------------------------- runs

@dataclass
class LoadedRun:
    """A policy's deployable network with its config and the dataset plugin to evaluate it on."""

    label: str
    path: Path
    net: Any
    cfg: dict[str, Any]
    artifact: Any
    dataset: Any


def run_label(path: str | Path) -> str:
    """A short name for a run folder, stage folder or checkpoint: run.json's name, else the folder."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    for cand in (folder, folder.parent):
        record = cand / "run.json"
        if record.is_file():
            try:
                rec = json.loads(record.read_text())
                return str(rec.get("name") or rec.get("variant") or cand.name)
            except ValueError:
                break
    return folder.name or str(path)


def dataset_for_run(cfg: Mapping[str, Any], data_dir: str | Path | None = None) -> Any:
    """The run's own dataset plugin (rebuilt from ``cfg["data"]``), or the ``gnm`` plugin on
    ``data_dir`` keeping the run's context, stride, normalisation and frame size."""
    from n2n import registry

    data_cfg = dict(cfg.get("data") or {})
    if data_dir is None:
        if "name" not in data_cfg:
            raise UserError("the checkpoint's config has no data.name; pass --data DIR")
        return registry.build_slot("dataset", data_cfg)
    root = Path(data_dir).expanduser()
    if not root.is_dir():
        raise UserError(f"--data {data_dir}: no such folder (give a dataset folder in the GNM layout)")
    keep = {k: data_cfg[k] for k in ("context", "stride", "normalize", "image_size", "metric_waypoint_spacing")
            if data_cfg.get(k) is not None}
    return registry.build("dataset", "gnm", root=str(root), **keep)


def load_run(path: str | Path, data_dir: str | Path | None = None, label: str | None = None) -> LoadedRun:
    """Load a run folder, stage folder or checkpoint (``load_policy``) and its dataset plugin."""
    from n2n.policies import load_policy

    loaded = load_policy(path)
    return LoadedRun(label or run_label(path), Path(path), loaded.net, loaded.cfg, loaded.artifact,
                     dataset_for_run(loaded.cfg, data_dir))
