"""The LightningDataModule over a ``dataset`` plugin: loaders, collate, cached-feature attachment."""
from __future__ import annotations

import os
from typing import Any, Callable, Iterator, Mapping, Union

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from n2n.data.cache import FeatureTable
from n2n.data.dataset import LOAD_FRAMES

# feature-table name -> (sample field, which frame ids index it)
FEATURE_FIELDS: dict[str, tuple[str, str]] = {
    "vision": ("future_feats", "future"),     # (n, D): the Teacher's frozen encoder on I_{t+1..t+n}
    "past_vision": ("past_feats", "past"),    # (n+1, D): a frozen encoder on I_{t-n..t}
    "text": ("text_feats", "current"),        # (D,): the narration of (traj, t)
}
FeatureSource = Union[FeatureTable, Callable[[str], FeatureTable]]


def collate_samples(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors, turn ints into int64 tensors, keep strings (and None texts) as lists. A batch
    a dataset's ``__getitems__`` already collated (a dict) passes through."""
    if isinstance(batch, Mapping):
        return dict(batch)
    out: dict[str, Any] = {}
    for key in batch[0]:
        values = [sample[key] for sample in batch]
        first = values[0]
        if isinstance(first, torch.Tensor):
            # numpy's single-threaded copy: torch.stack's OpenMP threads stall on a busy CPU
            out[key] = torch.from_numpy(np.stack([v.numpy() for v in values])) if first.device.type == "cpu" \
                and not first.requires_grad else torch.stack(values)
        elif isinstance(first, int) and not isinstance(first, bool):
            out[key] = torch.tensor(values, dtype=torch.int64)
        else:
            out[key] = values
    return out


class EpochSampler(Sampler):
    """Yields ``(index, epoch)``: a seeded shuffle per epoch, and the epoch for per-epoch random goals.

    Lightning calls ``set_epoch`` before each epoch (also through its distributed wrapper).
    """

    def __init__(self, size: int, shuffle: bool = True, seed: int = 0, per_epoch: bool = True):
        self.size, self.shuffle, self.seed, self.epoch = size, shuffle, seed, 0
        self.per_epoch = per_epoch  # False for evaluation: the same goals every time

    def set_epoch(self, epoch: int) -> None:
        if self.per_epoch:
            self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.size

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.shuffle:
            gen = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.size, generator=gen).tolist()
        else:
            order = range(self.size)
        return iter([(i, self.epoch) for i in order])


class WithRows(Dataset):
    """A split's samples with rows attached by ``_attach``, one sample at a time or a whole batch
    at once where the base fetches batches (``__getitems__``); everything else is the base's."""

    base: Any
    _OWN: tuple[str, ...] = ("base",)   # set in __init__: never looked up on the base

    def _attach(self, sample: dict[str, Any]) -> dict[str, Any]:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: Any) -> dict[str, Any]:
        return self._attach(self.base[key])

    def __getitems__(self, keys: list[Any]) -> Any:
        if not hasattr(self.base, "__getitems__"):
            return [self[key] for key in keys]
        return self._attach(self.base.__getitems__(keys))

    def __getattr__(self, name: str) -> Any:  # split-level views (num_frames, frames, ...) of the base
        if name in self._OWN:
            raise AttributeError(name)
        return getattr(self.base, name)


class WithFeatures(WithRows):
    """A split's samples with rows of cached feature tables attached."""

    _OWN = ("base", "tables")

    def __init__(self, base: Any, tables: Mapping[str, FeatureTable]):
        for name, table in tables.items():
            if name not in FEATURE_FIELDS:
                raise ValueError(f"unknown feature table '{name}'; valid: {', '.join(FEATURE_FIELDS)}")
            if len(table) != base.num_frames:
                raise ValueError(f"feature table '{name}' has {len(table)} rows but split '{base.split}' has "
                                 f"{base.num_frames} frames (a table of another split or dataset?)")
            if getattr(table, "split", base.split) != base.split:
                raise ValueError(f"feature table '{name}' is for split '{table.split}', not '{base.split}'")
        self.base, self.tables = base, dict(tables)

    def _attach(self, sample: dict[str, Any]) -> dict[str, Any]:
        """The tables' rows for one sample or one collated batch (ids index either alike)."""
        for name, table in self.tables.items():
            field, which = FEATURE_FIELDS[name]
            ids = {"future": sample["future_frame_ids"], "past": sample["past_frame_ids"]}.get(which)
            sample[field] = table[ids if ids is not None else sample["past_frame_ids"][..., -1]]
        return sample


def default_num_workers() -> int:
    """0 on CPU (worker start-up costs more than it saves on small data), else up to 8."""
    return min(8, os.cpu_count() or 1) if torch.cuda.is_available() else 0


class N2NDataModule(pl.LightningDataModule):
    """Train / val / test loaders over a ``dataset`` plugin (an object, or ``{"name": ..., params}``).

    ``val`` is the plugin's ``val`` split (the folder's own, or carved from ``train``:
    n2n.data.validation); never ``test``. ``features`` maps a table
    name (``vision`` -> ``future_feats``, ``past_vision`` -> ``past_feats``, ``text`` ->
    ``text_feats``) to a ``FeatureTable`` of the one split it is used on, or to a callable
    ``split -> FeatureTable`` such as ``n2n.data.cache.feature_provider(...)``.
    """

    def __init__(self, dataset: Any, batch_size: int = 32, num_workers: int | None = None,
                 features: Mapping[str, FeatureSource] | None = None, load_frames: str = "both",
                 seed: int = 0, eval_batch_size: int | None = None, drop_last: bool = False,
                 pin_memory: bool | None = None):
        super().__init__()
        if isinstance(dataset, Mapping):
            from n2n import registry

            dataset = registry.build_slot("dataset", dataset)
        if load_frames not in LOAD_FRAMES:
            raise ValueError(f"load_frames must be one of {LOAD_FRAMES}, got {load_frames!r}")
        self.dataset = dataset
        self.batch_size, self.eval_batch_size = batch_size, eval_batch_size or batch_size
        self.num_workers = default_num_workers() if num_workers is None else num_workers
        self.features = dict(features or {})
        for name in self.features:
            if name not in FEATURE_FIELDS:
                raise ValueError(f"unknown feature table '{name}'; valid: {', '.join(FEATURE_FIELDS)}")
        self.load_frames, self.seed, self.drop_last = load_frames, seed, drop_last
        self.pin_memory = torch.cuda.is_available() if pin_memory is None else pin_memory
        self._splits: dict[str, Dataset] = {}

    @property
    def val_split(self) -> str:
        """``val``; a dataset without one is refused: validating on ``test`` would leak it."""
        has = getattr(self.dataset, "has_split", None)
        if callable(has) and not has("val"):
            from n2n.errors import UserError

            raise UserError(f"dataset {getattr(self.dataset, 'kind', type(self.dataset).__name__)}: no validation "
                            f"split (no data_splits/val and data.val_fraction is 0); set data.val_fraction > 0 to "
                            f"carve one from train (n2n never validates on test)")
        return "val"

    def split_dataset(self, name: str) -> Dataset:
        """The samples of ``name``, with the feature tables attached (built once)."""
        if name not in self._splits:
            base = self.dataset.split(name, load_frames=self.load_frames)
            tables = {k: (src if isinstance(src, FeatureTable) else src(name)) for k, src in self.features.items()}
            self._splits[name] = WithFeatures(base, tables) if tables else base
        return self._splits[name]

    def prepare_data(self) -> None:
        # generation and the scan / frame caches run here once (rank 0), not in every process
        for name in ("train", self.val_split):
            if getattr(self.dataset, "has_split", lambda _: True)(name):
                self.dataset.split(name, load_frames="none")

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", self.val_split), "validate": (self.val_split,), "test": ("test",),
                  "predict": ("test",)}.get(stage or "", ("train", self.val_split, "test"))
        for name in wanted:
            self.split_dataset(name)

    def _loader(self, name: str, train: bool) -> DataLoader:
        ds = self.split_dataset(name)
        workers = self.num_workers
        return DataLoader(ds, batch_size=self.batch_size if train else self.eval_batch_size,
                          sampler=EpochSampler(len(ds), shuffle=train, seed=self.seed, per_epoch=train),
                          num_workers=workers, collate_fn=collate_samples, pin_memory=self.pin_memory,
                          drop_last=self.drop_last and train, persistent_workers=workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_split, train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", train=False)

    def loader(self, split: str, train: bool = False) -> DataLoader:
        """A loader over any split (evaluation on ``eval.split``)."""
        return self._loader(split, train)
