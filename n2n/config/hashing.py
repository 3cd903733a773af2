"""Stable content hashes of resolved configs: independent of key order and file location."""
from __future__ import annotations

import hashlib
import json
from typing import Any

NON_SEMANTIC = ("name", "description", "logger")


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def config_hash(cfg: Any, exclude: tuple[str, ...] = NON_SEMANTIC, length: int = 8) -> str:
    if isinstance(cfg, dict):
        cfg = {k: v for k, v in cfg.items() if k not in exclude}
    return hashlib.sha256(canonical_json(cfg).encode()).hexdigest()[:length]
