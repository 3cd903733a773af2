"""Choosing the torch device, in one place: ``auto`` means a GPU when one is visible."""
from __future__ import annotations

from n2n.errors import UserError


def resolve_device(device: str | None = "auto", what: str = "device") -> str:
    """``auto``/None/"": cuda when available, else cpu; an explicit cuda without a GPU is a
    UserError (``what`` names the option in it, e.g. ``--device``)."""
    import torch

    if device in (None, "", "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    device = str(device)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"{what} {device}: no CUDA device is available here; use cpu")
    return device


def device_for_accelerator(accelerator: str | None) -> str:
    """The device evaluation uses for a run trained with Lightning's ``trainer.accelerator``."""
    return resolve_device("auto") if accelerator in (None, "auto", "gpu", "cuda") else "cpu"
