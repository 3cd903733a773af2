"""Stage artifacts: a checkpoint file alone is enough to evaluate, export or deploy a model.

This module sits below models, training and the runner: every layer may read and write artifacts.

``model.pt`` holds ``{"n2n_version", "stage", "stage_hash", "config", "state_dict"}``, all plain
data, so it loads with ``torch.load(weights_only=True)``. Every public loader accepts a checkpoint
file (``model.pt`` or a Lightning ``last.ckpt`` n2n wrote), a stage folder, or a run folder.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from n2n import __version__
from n2n.errors import UserError
from n2n.io import atomic_torch_save

ARTIFACT = "model.pt"
STAGE_RECORD = "stage.json"  # a stage folder's record: status, and the checksums of what it holds


@dataclass
class Artifact:
    stage: str
    stage_hash: str
    config: dict[str, Any]
    state_dict: dict[str, torch.Tensor]
    n2n_version: str
    path: Path
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. data_info: fps, spacing, camera

    @property
    def folder(self) -> Path:
        """The stage folder the artifact was read from."""
        return self.path.parent

    @property
    def data_info(self) -> dict[str, Any]:
        return dict(self.extra.get("data_info") or {})


def save_artifact(path: str | Path, *, stage: str, stage_hash: str, config: dict[str, Any],
                  state_dict: dict[str, torch.Tensor], extra: dict[str, Any] | None = None) -> Path:
    payload = {"n2n_version": __version__, "stage": stage, "stage_hash": stage_hash, "config": config,
               "state_dict": {k: v.detach().cpu() for k, v in state_dict.items()}, **(extra or {})}
    return atomic_torch_save(payload, path)


def safe_torch_load(path: str | Path) -> Any:
    """Never unpickle arbitrary objects: tensors and plain containers only."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"checkpoint '{path}' not found") from None
    except Exception as exc:
        # torch words every weights_only refusal alike; only an unsupported global is a foreign object
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        why = (f"it holds objects other than tensors and plain data ({found.group(1)}), which n2n never unpickles"
               if found else "the file is truncated or corrupt, or not a torch checkpoint")
        raise UserError(f"{path}: not a loadable checkpoint: {why}") from None


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """A plain state_dict from .safetensors, or a torch file holding one (optionally under 'state_dict')."""
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    data = safe_torch_load(path)
    if isinstance(data, dict) and isinstance(data.get("state_dict"), dict):
        data = data["state_dict"]
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a state_dict")
    return data


def resolve_artifact(path: str | Path, stage: str | None = None) -> Path:
    """A checkpoint file, a stage folder, or a run folder (run.json) -> the file to load.

    In a run folder, ``stage`` picks the stage (default: the run's deployable one, recorded in
    run.json as ``final``)."""
    path = Path(path)
    if path.is_file():
        return path
    if (path / ARTIFACT).is_file():
        return path / ARTIFACT
    record = path / "run.json"
    if record.is_file():
        from n2n.io import read_json_file

        rec = read_json_file(record, dict, "a run record with 'stages'")
        stages = rec.get("stages", {})
        stage = stage or rec.get("final") or "finetune"
        folder = stages.get(stage)
        if folder and (path / folder / ARTIFACT).is_file():  # stored relative to the run folder
            return path / folder / ARTIFACT
        raise UserError(f"{path}: the run has no finished '{stage}' stage; finished: "
                        f"{', '.join(s for s, f in stages.items() if (path / f / ARTIFACT).is_file()) or 'none'}")
    if not path.exists():
        raise UserError(f"'{path}' does not exist; give a run folder, a stage folder or a model.pt file")
    raise UserError(f"'{path}' is neither a checkpoint file, a stage folder (with {ARTIFACT}) nor a run folder (with run.json)")


def load_artifact(path: str | Path, stage: str | None = None) -> Artifact:
    """An n2n ``model.pt``, or a Lightning checkpoint n2n wrote (``checkpoints/last.ckpt``)."""
    file = resolve_artifact(path, stage)
    data = safe_torch_load(file)
    if isinstance(data, dict) and isinstance(data.get("n2n"), dict) and "state_dict" in data:
        return _from_lightning(file, data)
    if not isinstance(data, dict) or "state_dict" not in data or "config" not in data:
        raise UserError(f"{file}: not an n2n checkpoint (neither a model.pt nor a Lightning checkpoint n2n wrote)")
    core = ("stage", "stage_hash", "config", "state_dict", "n2n_version")
    return Artifact(stage=data.get("stage", "?"), stage_hash=data.get("stage_hash", "?"), config=data["config"],
                    state_dict=data["state_dict"], n2n_version=data.get("n2n_version", "?"), path=file,
                    extra={k: v for k, v in data.items() if k not in core})


def _from_lightning(file: Path, data: dict[str, Any]) -> Artifact:
    """A mid-training Lightning checkpoint: the LightningModule's state under the attribute that
    holds the stage's network (recorded by the runner as ``n2n.holds``), prefix stripped."""
    meta = data["n2n"]
    holds = meta.get("holds")
    state = data["state_dict"]
    if holds:
        prefix = f"{holds}."
        state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not state or "config" not in meta:
        raise UserError(f"{file}: a Lightning checkpoint without n2n's stage record; give a model.pt or a "
                        f"checkpoint written by `n2n run`")
    return Artifact(stage=meta.get("stage", "?"), stage_hash=meta.get("stage_hash", "?"), config=meta["config"],
                    state_dict=state, n2n_version=meta.get("version", "?"), path=file,
                    extra={"data_info": meta.get("data_info") or {}, "epoch": data.get("epoch"),
                           "global_step": data.get("global_step")})
