"""What each stage does: build its module and data, train (or evaluate), return its artifact."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from n2n import registry
from n2n.data.datamodule import N2NDataModule
from n2n.runner.checkpoints import ARTIFACT, load_artifact
from n2n.io import atomic_write

TEACHER_CTX = "teacher_ctx_{split}.npy"


def build_dataset(cfg: dict[str, Any]) -> Any:
    params = {k: v for k, v in cfg["data"].items() if k != "name"}
    return registry.build("dataset", cfg["data"]["name"], **params)


class WithSampleRows(Dataset):
    """Attach a per-sample table row (e.g. the frozen Teacher's ctx) under ``key``."""

    def __init__(self, base: Dataset, key: str, table: np.ndarray):
        if len(table) != len(base):
            raise ValueError(f"{key} table has {len(table)} rows for {len(base)} samples")
        self.base, self.key, self.table = base, key, table

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, item: Any) -> dict[str, Any]:
        sample = self.base[item]
        sample[self.key] = torch.from_numpy(np.asarray(self.table[int(sample["index"])], dtype=np.float32))
        return sample

    def __getattr__(self, name: str) -> Any:
        if name in ("base", "key", "table"):
            raise AttributeError(name)
        return getattr(self.base, name)


class PretrainDataModule(N2NDataModule):
    """Past frames only: the frozen Teacher's ctx for each sample is read from a table."""

    def __init__(self, dataset: Any, ctx_tables: dict[str, np.ndarray], **kwargs: Any):
        super().__init__(dataset, load_frames="past", **kwargs)
        self.ctx_tables = ctx_tables

    def split_dataset(self, name: str) -> Dataset:
        if name not in self._splits:
            self._splits[name] = WithSampleRows(self.dataset.split(name, load_frames="past"), "teacher_ctx",
                                                self.ctx_tables[name])
        return self._splits[name]


def teacher_feature_sources(teacher: torch.nn.Module, dataset: Any, enabled: bool) -> tuple[dict[str, Any], str]:
    """Frozen-feature tables for the Teacher's encoders, and which frames still need decoding."""
    from n2n.data.cache import feature_provider

    features: dict[str, Any] = {}
    if enabled and teacher.vision.frozen:
        features["vision"] = feature_provider(teacher.vision, dataset, "vision")
    if enabled and teacher.text is not None and teacher.text.frozen:
        features["text"] = feature_provider(teacher.text, dataset, "text")
    return features, ("none" if "vision" in features else "future")


@torch.no_grad()
def teacher_ctx_table(teacher_folder: Path, cfg: dict[str, Any], dataset: Any, split: str) -> np.ndarray:
    """The frozen Teacher's ctx for every sample of a split, computed once per Teacher and kept
    in its stage folder, so every Student variant sharing the Teacher reuses it."""
    path = teacher_folder / TEACHER_CTX.format(split=split)
    if path.is_file():
        return np.load(path, mmap_mode="r")
    from n2n.models.build import build_teacher

    teacher = build_teacher(cfg)
    teacher.load_state_dict(load_artifact(teacher_folder / ARTIFACT).state_dict)
    teacher.eval()
    features, load_frames = teacher_feature_sources(teacher, dataset, cfg["teacher"]["feature_cache"])
    dm = N2NDataModule(dataset, batch_size=cfg["eval"]["batch_size"], features=features, load_frames=load_frames,
                       num_workers=0)
    loader = dm.loader(split)
    table = np.zeros((len(loader.dataset), cfg["model"]["d_model"]), dtype=np.float32)
    for batch in loader:
        table[batch["index"].numpy()] = teacher.encode(batch).ctx.float().numpy()
    atomic_write(path, lambda fh: np.save(fh, table))
    return table


def datamodule_for(stage: str, cfg: dict[str, Any], module: Any, dataset: Any,
                   upstream: Path | None) -> N2NDataModule:
    stage_cfg = cfg[stage]
    common = {"batch_size": stage_cfg["batch_size"], "seed": cfg["seed"], "eval_batch_size": cfg["eval"]["batch_size"],
              "drop_last": stage == "pretrain"}  # Barlow Twins needs >1 sample per batch
    if stage == "teacher":
        features, load_frames = teacher_feature_sources(module.teacher, dataset, stage_cfg["feature_cache"])
        return N2NDataModule(dataset, features=features, load_frames=load_frames, **common)
    if stage == "pretrain":
        assert upstream is not None
        probe = N2NDataModule(dataset)
        tables = {s: teacher_ctx_table(upstream, cfg, dataset, s) for s in ("train", probe.val_split)}
        return PretrainDataModule(dataset, tables, **common)
    return N2NDataModule(dataset, load_frames="past", **common)


def build_module(stage: str, cfg: dict[str, Any], upstream: Path | None):
    from n2n.training import StudentFinetuneModule, StudentPretrainModule, TeacherModule

    if stage == "teacher":
        return TeacherModule(cfg)
    state = load_artifact(upstream / ARTIFACT).state_dict if upstream is not None else None
    if stage == "pretrain":
        return StudentPretrainModule(cfg, teacher_state=state)
    return StudentFinetuneModule(cfg, student_state=state)


def trained_state(stage: str, module: Any) -> dict[str, torch.Tensor]:
    """What the stage hands downstream: the Teacher, or the Student (projectors stay behind)."""
    return (module.teacher if stage == "teacher" else module.student).state_dict()


def evaluate_stage(cfg: dict[str, Any], dataset: Any, upstream: Path, folder: Path) -> dict[str, Any]:
    from n2n.analysis.evaluate import evaluate
    from n2n.runner.checkpoints import load_student

    student, _, _ = load_student(upstream)
    device = "cuda" if torch.cuda.is_available() and cfg["trainer"].get("accelerator") in ("auto", "gpu", "cuda") else "cpu"
    return evaluate(student, cfg, dataset, split=cfg["eval"]["split"], metrics=tuple(cfg["eval"]["metrics"]),
                    batch_size=cfg["eval"]["batch_size"], device=device,
                    save_predictions=folder / "predictions.npz")

