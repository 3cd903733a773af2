"""Per-sample tables computed by an upstream stage (the frozen Teacher's ctx for every sample)
and the datasets that attach them, so a downstream stage reads a row instead of running a model."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from n2n.data.datamodule import N2NDataModule
from n2n.io import atomic_write


class WithSampleRows(Dataset):
    """Attach a per-sample table row under ``key`` (row i belongs to split sample i)."""

    def __init__(self, base: Dataset, key: str, table: np.ndarray):
        if len(table) != len(base):
            raise ValueError(f"{key} table has {len(table)} rows for {len(base)} samples")
        self.base, self.key, self.table = base, key, table

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, item: Any) -> dict[str, Any]:
        sample = self.base[item]
        sample[self.key] = torch.from_numpy(np.asarray(self.table[int(sample["index"])], dtype=np.float32))
        return sample

    def __getattr__(self, name: str) -> Any:
        if name in ("base", "key", "table"):
            raise AttributeError(name)
        return getattr(self.base, name)


class TableDataModule(N2NDataModule):
    """A datamodule whose splits carry a precomputed per-sample table under ``key``."""

    def __init__(self, dataset: Any, key: str, tables: Mapping[str, np.ndarray], **kwargs: Any):
        super().__init__(dataset, **kwargs)
        self.key, self.tables = key, dict(tables)

    def split_dataset(self, name: str) -> Dataset:
        if name not in self._splits:
            self._splits[name] = WithSampleRows(self.dataset.split(name, load_frames=self.load_frames), self.key,
                                                self.tables[name])
        return self._splits[name]


@torch.no_grad()
def sample_table(path: Path, encode: Callable[[dict[str, Any]], Tensor], datamodule: N2NDataModule,
                 split: str) -> np.ndarray:
    """``encode(batch)`` for every sample of ``split``, computed once and kept at ``path``
    (memory-mapped on later reads), row i = split sample i. Under DDP rank 0 alone computes it;
    the other ranks wait for the file and read it."""
    from n2n.distributed import computed_by_rank_zero

    return computed_by_rank_zero(path, lambda: _compute_table(path, encode, datamodule, split),
                                 lambda p: np.load(p, mmap_mode="r"))


def _compute_table(path: Path, encode: Callable[[dict[str, Any]], Tensor], datamodule: N2NDataModule,
                   split: str) -> np.ndarray:
    loader = datamodule.loader(split)
    table: np.ndarray | None = None
    for batch in loader:
        rows = encode(batch).float().cpu().numpy()
        if table is None:
            table = np.zeros((len(loader.dataset), rows.shape[1]), dtype=np.float32)
        table[batch["index"].numpy()] = rows
    if table is None:
        raise ValueError(f"split '{split}' has no samples")
    atomic_write(path, lambda fh: np.save(fh, table))
    return table
