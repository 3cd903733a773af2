"""Frame stores: frames by global frame id, decoded on access or from the decoded-frame cache.

The cache is one uint8 ``(N, 3, H, W)`` memmap per frames table (poses, frames, loaded size),
built once, atomically and under a lock, under ``cache_dir()/frames``.
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from n2n.ingest import gnm
from n2n.data.paths import cache_subdir
from n2n.io import atomic_file, atomic_write_json, file_lock, read_json_or_none
from n2n.errors import UserError

log = logging.getLogger("n2n.data")

FRAMES_VERSION = 1  # bump when decoding/resizing changes, so old frame caches are not reused


class DecodedFrames:
    """Frames decoded from the JPEGs on every access."""

    def __init__(self, paths: list[Path], size: tuple[int, int] | None):
        self.paths = paths
        self.size = size

    def get(self, ids: np.ndarray) -> np.ndarray:
        return np.stack([gnm.decode_image(self.paths[i], self.size) for i in ids])


class MemmapFrames:
    """Frames from the decoded-frame cache: a uint8 (N, 3, H, W) memmap, opened per process."""

    def __init__(self, path: Path, shape: tuple[int, ...]):
        self.path = Path(path)
        self.shape = tuple(shape)
        self._mm: np.memmap | None = None

    def __getstate__(self) -> dict:  # a memmap would pickle as a full copy: reopen in the worker
        return {**self.__dict__, "_mm": None}

    def get(self, ids: np.ndarray) -> np.ndarray:
        if self._mm is None:
            self._mm = np.memmap(self.path, dtype=np.uint8, mode="r", shape=self.shape)
        return np.asarray(self._mm[ids])


FrameStore = DecodedFrames | MemmapFrames


def decode_workers() -> int:
    return max(1, min(8, os.cpu_count() or 1))


def build_frame_cache(paths: list[Path], size: tuple[int, int], key: str) -> MemmapFrames:
    """The decoded-frame cache of ``paths`` at ``size``: built once (atomically), then reused."""
    folder = cache_subdir("frames")
    data, meta = folder / f"{key}.u8", folder / f"{key}.json"
    shape = (len(paths), 3, int(size[0]), int(size[1]))

    def ready() -> bool:
        info = read_json_or_none(meta)
        return bool(info) and tuple(info.get("shape", ())) == shape and data.is_file() \
            and data.stat().st_size == int(np.prod(shape))

    if not ready():
        with file_lock(folder / f"{key}.lock"):
            if not ready():  # another process may have built it while we waited
                log.info("building decoded-frame cache (%d frames at %dx%d) in %s", len(paths), size[0], size[1], data)
                chunk = 256
                with atomic_file(data) as tmp, open(tmp, "wb") as fh, \
                        ThreadPoolExecutor(decode_workers()) as pool:  # PIL decodes without the GIL
                    for start in range(0, len(paths), chunk):
                        for arr in pool.map(lambda p: gnm.decode_image(p, size), paths[start:start + chunk]):
                            if arr.shape != shape[1:]:
                                raise UserError(f"frame decoded to {arr.shape}, expected {shape[1:]}")
                            fh.write(arr.tobytes())
                atomic_write_json(meta, {"shape": list(shape), "key": key, "version": FRAMES_VERSION,
                                         "first": str(paths[0]) if paths else None})
    return MemmapFrames(data, shape)
