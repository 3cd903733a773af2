"""Per-sample tables computed from an upstream stage (the frozen Teacher's ctx for every sample)
and the datasets that attach them, so a downstream stage reads a row instead of running a model.
The runner keeps the files and their records (n2n/runner/tables.py)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from n2n.data.datamodule import N2NDataModule, WithRows


class WithSampleRows(WithRows):
    """Attach a per-sample table row under ``key`` (row i belongs to split sample i)."""

    _OWN = ("base", "key", "table")

    def __init__(self, base: Dataset, key: str, table: np.ndarray):
        if len(table) != len(base):
            raise ValueError(f"{key} table has {len(table)} rows for {len(base)} samples")
        self.base, self.key, self.table = base, key, table

    def _attach(self, sample: dict[str, Any]) -> dict[str, Any]:
        """The row (or rows) of one sample or one collated batch, by its ``index``."""
        rows = self.table[np.asarray(sample["index"])]
        sample[self.key] = torch.from_numpy(np.asarray(rows, dtype=np.float32))
        return sample


class TableDataModule(N2NDataModule):
    """A datamodule whose splits carry a precomputed per-sample table under ``key``: the tables by
    split, or ``split -> rows`` (``Upstream.table``), read here for the training and validation
    splits, so a table computed once is computed before Lightning moves the modules."""

    def __init__(self, dataset: Any, key: str, tables: Mapping[str, np.ndarray] | Callable[[str], np.ndarray],
                 **kwargs: Any):
        super().__init__(dataset, **kwargs)
        self.key = key
        self.tables: dict[str, np.ndarray] = dict(tables) if isinstance(tables, Mapping) else \
            {split: tables(split) for split in ("train", self.val_split)}

    def split_dataset(self, name: str) -> Dataset:
        if name not in self._splits:
            self._splits[name] = WithSampleRows(self.dataset.split(name, load_frames=self.load_frames), self.key,
                                                self.tables[name])
        return self._splits[name]


def table_problem(path: Path, record: Mapping[str, Any] | None) -> str | None:
    """Why the table at ``path`` cannot be trusted (no record, size, checksum, not a float
    table), or None when it matches ``record`` (size and SHA-256 its writer kept)."""
    from n2n.hashing import file_record_problem

    if not isinstance(record, Mapping):
        return "no checksum record in stage.json"
    problem = file_record_problem(path, dict(record))
    if problem:
        return problem
    try:
        table = np.load(path, mmap_mode="r")
    except (ValueError, OSError) as exc:
        return f"not a numpy table ({str(exc).splitlines()[0]})"
    if table.ndim != 2 or table.dtype != np.float32:
        return f"holds a {table.dtype} array of shape {table.shape}, not float32 rows"
    return None


@torch.no_grad()
def compute_table(encode: Callable[[dict[str, Any]], Tensor], datamodule: N2NDataModule, split: str) -> np.ndarray:
    """``encode(batch)`` for every sample of ``split``: row i belongs to split sample i."""
    loader = datamodule.loader(split)
    table: np.ndarray | None = None
    for batch in loader:
        rows = encode(batch).float().cpu().numpy()
        if table is None:
            table = np.zeros((len(loader.dataset), rows.shape[1]), dtype=np.float32)
        table[batch["index"].numpy()] = rows
    if table is None:
        raise ValueError(f"split '{split}' has no samples")
    return table
