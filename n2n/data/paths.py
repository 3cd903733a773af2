"""Where n2n keeps generated data and caches, and how it writes them safely.

Everything lives under ``cache_dir()``: ``$N2N_CACHE`` if set, else ``~/.cache/n2n``::

    datasets/synthetic-<hash>/   generated synthetic datasets
    index/<key>.json             scanned split indexes (usable trajectories, problems)
    frames/<key>.u8 + .json      decoded-frame caches (uint8 (N, 3, H, W))
    features/<key>.npy + .json   frozen-encoder feature caches

Writers go through ``atomic_file`` (temp file + ``os.replace``) so a crash or a concurrent reader
never sees half a file, and ``file_lock`` so two processes don't build the same cache twice.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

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


@contextlib.contextmanager
def atomic_file(path: Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temp path next to ``path``; on success it replaces ``path`` in one step."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{suffix}")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json_atomic(path: Path, obj: Any) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=str))


def read_json(path: Path) -> Any | None:
    """The JSON at ``path``, or None when it is missing or unreadable (a cache miss)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive advisory lock on ``path`` (created if missing), held for the block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
