"""Stable content hashes of resolved configs: independent of key order and file location."""
from __future__ import annotations

from typing import Any

from n2n.hashing import content_hash

NON_SEMANTIC = ("name", "description", "logger")


def config_hash(cfg: Any, exclude: tuple[str, ...] = NON_SEMANTIC, length: int = 8) -> str:
    if isinstance(cfg, dict):
        cfg = {k: v for k, v in cfg.items() if k not in exclude}
    return content_hash(cfg, length)
