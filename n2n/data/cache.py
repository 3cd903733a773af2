"""The frozen-feature cache: features of a frozen encoder over every frame of a split, computed once.

``frozen_features(encoder, plugin, split, modality)`` returns a ``FeatureTable`` (rows = global
frame ids of the split). Tables live in ``cache_dir()/features/<key>.npy`` (float16 or float32)
with a ``<key>.json`` sidecar, written atomically, so later calls and other processes reuse them.
The key covers the split's content (frames; narrations for text), the loaded image size, the
encoder's ``cache_identity()`` (class, config, weights digest) and the storage dtype. Random-init
weights have no digest worth the name, so their parameters are hashed instead (as they are for an
identity whose ``weights`` is None: a network's own frozen encoder, CityWalker's).

The sidecar records the table's size and SHA-256 (``n2n.hashing.file_record``, as the runner's
derived tables are recorded): every reuse checks the file against it and rebuilds a damaged one,
with one line saying why. Under DDP rank 0 alone computes a table; the other ranks wait until
its file matches its sidecar.
"""
from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn

from n2n.data.paths import cache_subdir
from n2n.device import resolve_device
from n2n.distributed import global_rank, wait_for_rank_zero
from n2n.hashing import content_hash, file_record, file_record_problem
from n2n.io import atomic_file, atomic_write_json, file_lock, read_json_or_none

log = logging.getLogger("n2n.data")

FEATURES_VERSION = 1
MODALITIES = ("vision", "text")
FP16_MAX = float(np.finfo(np.float16).max)


class FeatureTable:
    """Cached features, ``(num_frames, D)``; ``table[ids]`` is a float32 tensor of those rows."""

    def __init__(self, path: Path, key: str, split: str, modality: str, meta: dict[str, Any]):
        self.path = Path(path)
        self.key, self.split, self.modality, self.meta = key, split, modality, meta
        self._array: np.ndarray | None = None

    def __getstate__(self) -> dict:  # reopen the memmap in each DataLoader worker
        return {**self.__dict__, "_array": None}

    @property
    def array(self) -> np.ndarray:
        if self._array is None:
            self._array = np.load(self.path, mmap_mode="r")
        return self._array

    def __len__(self) -> int:
        return int(self.meta["shape"][0])

    @property
    def dim(self) -> int:
        return int(self.meta["shape"][1])

    def __getitem__(self, ids: Any) -> torch.Tensor:
        if isinstance(ids, torch.Tensor):
            ids = ids.numpy()
        return torch.from_numpy(np.asarray(self.array[ids], dtype=np.float32))

    def __repr__(self) -> str:
        return f"FeatureTable({self.modality}, split={self.split!r}, shape={tuple(self.meta['shape'])}, key={self.key})"


def _is_frozen(encoder: nn.Module) -> bool:
    return bool(getattr(encoder, "frozen", False)) and not any(p.requires_grad for p in encoder.parameters())


def _param_digest(encoder: nn.Module) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def encoder_identity(encoder: nn.Module) -> dict[str, Any]:
    """``cache_identity()``, plus a digest of the parameters when the weights are a random init
    or the identity names none (``weights: None``)."""
    ident = dict(encoder.cache_identity())
    if ident.get("weights") is None or str(ident["weights"]).startswith("random"):
        ident["params_digest"] = _param_digest(encoder)
    return ident


def feature_key(encoder: nn.Module, dataset_plugin: Any, split: str, modality: str, dtype: str) -> dict[str, Any]:
    """What the features depend on; its hash names the cache file."""
    ds = dataset_plugin.split(split, load_frames="none")
    fp = getattr(dataset_plugin, "texts_fingerprint" if modality == "text" else "frames_fingerprint", None)
    content = fp(split) if callable(fp) else dataset_plugin.fingerprint()
    return {"version": FEATURES_VERSION, "dataset": content, "split": split, "modality": modality,
            "image_size": list(ds.image_size) if modality == "vision" else None,
            "encoder": encoder_identity(encoder), "dtype": dtype, "rows": ds.num_frames}


def _device(encoder: nn.Module) -> torch.device:
    for t in list(encoder.parameters()) + list(encoder.buffers()):
        return t.device
    return torch.device("cpu")


def _encode_batches(encoder: nn.Module, ds: Any, modality: str, batch_size: int, device: torch.device):
    """Yield (row slice, float32 features) over every frame of the split."""
    n = ds.num_frames
    if modality == "vision":
        for start in range(0, n, batch_size):
            ids = np.arange(start, min(n, start + batch_size))
            x = ds.frames(ids).to(device, non_blocking=True).unsqueeze(1)  # (B, 1, 3, H, W)
            yield slice(start, start + len(ids)), encoder(x).reshape(len(ids), -1).float().cpu().numpy()
    else:
        texts = ds.frame_texts()
        unique = list(dict.fromkeys(texts))  # narrations repeat (and many frames have none): encode once
        row_of = {t: i for i, t in enumerate(unique)}
        feats = np.concatenate([encoder(unique[s:s + batch_size]).float().cpu().numpy()
                                for s in range(0, len(unique), batch_size)])
        rows = np.array([row_of[t] for t in texts], dtype=np.int64)
        for start in range(0, n, 4096):
            yield slice(start, min(n, start + 4096)), feats[rows[start:start + 4096]]


def frozen_features(encoder: nn.Module, dataset_plugin: Any, split: str, modality: str | None = None,
                    batch_size: int = 64, dtype: str = "float16",
                    device: str | torch.device | None = None) -> FeatureTable:
    """Features of a frozen ``encoder`` over every frame of ``split``, from the cache or computed.

    Vision encoders see each frame as ``(B, 1, 3, H, W)``; text encoders each frame's narration
    (None where there is none). ``device`` (default: CUDA when available, else the encoder's)
    is where a computation runs; the encoder is moved back afterwards (a DataModule's setup runs
    before Lightning moves the model). Raises ValueError for an encoder that is not frozen.
    """
    modality = modality or getattr(encoder, "modality", None)
    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be float16 or float32, got {dtype!r}")
    if not _is_frozen(encoder):
        raise ValueError(f"{type(encoder).__name__} is not frozen (frozen=False or parameters that require grad); "
                         f"caching its features would go stale as it trains")
    ident = feature_key(encoder, dataset_plugin, split, modality, dtype)
    key = content_hash(ident, 24)
    folder = cache_subdir("features")
    npy, sidecar = folder / f"{key}.npy", folder / f"{key}.json"
    if global_rank() != 0:   # rank 0 computes; the others read its table once it checks out
        wait_for_rank_zero(sidecar, lambda _: _load(npy, sidecar, key, split, modality, quiet=True) is not None)
        return _load(npy, sidecar, key, split, modality)  # type: ignore[return-value]
    table = _load(npy, sidecar, key, split, modality, quiet=True)
    if table is None:
        with file_lock(folder / f"{key}.lock"):
            table = _load(npy, sidecar, key, split, modality)  # built by another process meanwhile?
            if table is None:
                table = _compute(encoder, dataset_plugin, split, modality, batch_size, dtype, ident, key, npy,
                                 sidecar, device)
    return table


def _load(npy: Path, sidecar: Path, key: str, split: str, modality: str, quiet: bool = False) -> FeatureTable | None:
    """The table when its file matches its sidecar (key, checksum, shape), else None; unless
    ``quiet``, one line says why a table on disk is not reused."""
    meta = read_json_or_none(sidecar)
    if not meta or meta.get("key") != key or not npy.is_file():
        return None
    problem = file_record_problem(npy, meta.get("file"))
    if problem is None:
        try:
            arr = np.load(npy, mmap_mode="r")
            if list(arr.shape) != list(meta.get("shape", [])):
                problem = f"shape {list(arr.shape)}, recorded {meta.get('shape')}"
        except (OSError, ValueError) as exc:
            problem = f"not a numpy table ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
    if problem:
        if not quiet:
            log.warning("rebuilding feature table %s: %s", npy, problem)
        return None
    return FeatureTable(npy, key, split, modality, meta)


def _compute(encoder: nn.Module, plugin: Any, split: str, modality: str, batch_size: int, dtype: str,
             ident: dict[str, Any], key: str, npy: Path, sidecar: Path,
             device: str | torch.device | None) -> FeatureTable:
    ds = plugin.split(split, load_frames="none")
    home = _device(encoder)
    if device is None:
        device = resolve_device("auto")
    device = torch.device(device)
    log.info("computing %s features of split '%s' (%d frames) with %s", modality, split, ds.num_frames,
             type(encoder).__name__)
    was_training = encoder.training
    encoder.eval().to(device)
    try:
        with torch.inference_mode(), atomic_file(npy, suffix=".npy") as tmp:
            out: np.ndarray | None = None
            for rows, feats in _encode_batches(encoder, ds, modality, batch_size, device):
                if out is None:
                    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(dtype),
                                                    shape=(ds.num_frames, feats.shape[1]))
                if dtype == "float16" and np.abs(feats).max(initial=0.0) > FP16_MAX:
                    raise OverflowError(f"{type(encoder).__name__} features exceed the float16 range; "
                                        f"use dtype='float32'")
                out[rows] = feats
            if out is None:
                raise ValueError(f"split '{split}' has no frames")
            out.flush()
            shape = list(out.shape)
            del out  # close the memmap before the file is moved into place
    finally:
        encoder.to(home).train(was_training)
    meta = {"key": key, "shape": shape, "dtype": dtype, "identity": ident, "split": split, "modality": modality,
            "file": file_record(npy)}
    atomic_write_json(sidecar, meta)  # written last: a sidecar means the table is complete
    return FeatureTable(npy, key, split, modality, meta)


def feature_provider(encoder: nn.Module, dataset_plugin: Any, modality: str | None = None,
                     batch_size: int = 64, dtype: str = "float16",
                     device: str | torch.device | None = None) -> Callable[[str], FeatureTable]:
    """``split -> FeatureTable``, for ``N2NDataModule(features={...})``."""
    def provide(split: str) -> FeatureTable:
        return frozen_features(encoder, dataset_plugin, split, modality, batch_size, dtype, device)

    return provide


__all__: Sequence[str] = ("FeatureTable", "frozen_features", "feature_provider", "feature_key", "encoder_identity")
