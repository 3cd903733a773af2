"""Choosing the device: the one place that asks whether CUDA is there."""
from __future__ import annotations

from n2n.errors import UserError


def cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def resolve_device(device: str | None) -> str:
    """``auto`` (or None): CUDA when present, else CPU; ``gpu`` means CUDA; an explicit CUDA
    device without CUDA is a one-line error."""
    if device in (None, "", "auto"):
        return "cuda" if cuda_available() else "cpu"
    device = "cuda" if device == "gpu" else str(device)
    if device.startswith("cuda") and not cuda_available():
        raise UserError(f"device '{device}' asked for, but no CUDA device is available; use --device cpu")
    return device


def device_for_accelerator(accelerator: str | None) -> str:
    """The device evaluation uses for a run trained with Lightning's ``trainer.accelerator``."""
    return resolve_device("auto") if accelerator in (None, "auto", "gpu", "cuda") else "cpu"
