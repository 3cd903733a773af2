"""Where pretrained weights come from: a local file first, a hub tag only when a hub is reachable.

No hub retry loop: with ``HF_HUB_OFFLINE=1`` or no route to the hub we fail within seconds and name
the config option that would fix it.
"""
from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from n2n.errors import UserError
from n2n.hashing import file_digest

WEIGHT_SUFFIXES = (".pt", ".pth", ".bin", ".safetensors", ".ckpt", ".npz")
HUB_HOST = ("huggingface.co", 443)


@dataclass(frozen=True)
class WeightSource:
    kind: str  # "random" | "file" | "hub"
    value: str | None = None

    def digest(self) -> str:
        """Identity of the weights, for cache keys: file contents hash, tag, or 'random'."""
        if self.kind == "file":
            return file_digest(Path(self.value))
        return f"{self.kind}:{self.value}"


def hub_reachable(timeout: float = 2.0) -> bool:
    if os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False"):
        return False
    try:
        with socket.create_connection(HUB_HOST, timeout=timeout):
            return True
    except OSError:
        return False


def looks_like_path(spec: str) -> bool:
    """A weights spec that names a file. A hub tag may hold one slash (``timm/vit_large_patch14_dinov2.lvd142m``,
    ``org/model``), so a slash alone does not make a path: an absolute or explicitly relative
    path, a home path, more than one slash, or a weights-file suffix does."""
    return (spec.startswith(("/", "./", "../", "~")) or spec.endswith(WEIGHT_SUFFIXES)
            or spec.count("/") > 1 or (os.sep != "/" and os.sep in spec))


def resolve_weights(pretrained: str | bool | None, option: str = "pretrained") -> WeightSource:
    """Decide where weights come from. ``option`` names the key; builders prefix it with the slot path."""
    if pretrained in (None, False, "", "none", "random"):
        return WeightSource("random")
    if pretrained is True:
        pretrained = "default"
    spec = str(pretrained)
    path = Path(os.path.expanduser(spec))
    if path.is_file():
        return WeightSource("file", str(path.resolve()))
    if looks_like_path(spec):
        raise UserError(f"{option}: weights file '{spec}' does not exist; "
                        f"give an existing local file, or null for random init")
    if not hub_reachable():
        raise UserError(f"{option}: pretrained weights '{spec}' need the model hub, which is unreachable "
                        f"(offline or HF_HUB_OFFLINE=1); set {option} to a local weights file, or null for random init")
    return WeightSource("hub", spec)



def without_pretrained(cfg: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """A copy of an experiment config whose model asks for no published weights (random init),
    and the keys that did: for timing and counting, which do not depend on weight values."""
    changed: list[str] = []

    def strip(node: Any, path: str) -> Any:
        if not isinstance(node, dict):
            return node
        out = {}
        for key, value in node.items():
            if key == "pretrained" and value not in (None, False, "", "none", "random"):
                changed.append(f"{path}.{key}")
                value = None
            out[key] = strip(value, f"{path}.{key}")
        return out

    return {**cfg, "model": strip(cfg.get("model") or {}, "model")}, changed

