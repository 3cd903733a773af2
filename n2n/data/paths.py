"""Where n2n keeps generated data and caches, and how it writes them safely.

Everything lives under ``cache_dir()``: ``$N2N_CACHE`` if set, else ``~/.cache/n2n``::

    datasets/synthetic-<hash>/   generated synthetic datasets
    index/<key>.json             scanned split indexes (usable trajectories, problems)
    frames/<key>.u8 + .json      decoded-frame caches (uint8 (N, 3, H, W))
    features/<key>.npy + .json   frozen-encoder feature caches

Writers go through n2n.io's atomic writes, so a crash or a concurrent reader never sees half a
file, and its ``file_lock``, so two processes don't build the same cache twice.
"""
from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "N2N_CACHE"


def cache_dir() -> Path:
    """The root of n2n's caches: ``$N2N_CACHE``, else ``~/.cache/n2n``."""
    env = os.environ.get(CACHE_ENV, "").strip()
    return Path(os.path.expanduser(env)) if env else Path.home() / ".cache" / "n2n"


def cache_subdir(name: str) -> Path:
    """``cache_dir()/name``, created if missing."""
    path = cache_dir() / name
    path.mkdir(parents=True, exist_ok=True)
    return path

