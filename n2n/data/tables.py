"""Per-sample tables computed by an upstream stage (the frozen Teacher's ctx for every sample)
and the datasets that attach them, so a downstream stage reads a row instead of running a model."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from n2n.data.datamodule import N2NDataModule, WithRows
from n2n.io import atomic_write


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
    """A datamodule whose splits carry a precomputed per-sample table under ``key``."""

    def __init__(self, dataset: Any, key: str, tables: Mapping[str, np.ndarray], **kwargs: Any):
        super().__init__(dataset, **kwargs)
        self.key, self.tables = key, dict(tables)

    def split_dataset(self, name: str) -> Dataset:
        if name not in self._splits:
            self._splits[name] = WithSampleRows(self.dataset.split(name, load_frames=self.load_frames), self.key,
                                                self.tables[name])
        return self._splits[name]


def table_record(path: Path) -> Path:
    """The checksum record written beside a table (``teacher_ctx_train.npy.json``)."""
    return path.with_name(path.name + ".json")


def table_problem(path: Path) -> str | None:
    """Why the table at ``path`` cannot be trusted (no record, size, checksum, not a float
    table), or None when it matches the record its writer left."""
    from n2n.hashing import file_digest
    from n2n.io import read_json_or_none

    record = read_json_or_none(table_record(path))
    if not isinstance(record, dict):
        return f"no checksum record {table_record(path).name}"
    size = path.stat().st_size
    if size != record.get("size"):
        return f"{size} bytes, recorded {record.get('size')}"
    if file_digest(path, 64) != record.get("sha256"):
        return "checksum differs from its record"
    try:
        table = np.load(path, mmap_mode="r")
    except (ValueError, OSError) as exc:
        return f"not a numpy table ({str(exc).splitlines()[0]})"
    if table.ndim != 2 or table.dtype != np.float32:
        return f"holds a {table.dtype} array of shape {table.shape}, not float32 rows"
    return None


def damaged_tables(folder: Path) -> list[str]:
    """Every table in a stage folder that its record does not vouch for (for ``n2n runs verify``)."""
    bad = []
    for path in sorted(folder.glob("*.npy")):
        problem = table_problem(path)
        if problem:
            bad.append(f"{path.name}: {problem}")
    return bad


def _write_table(path: Path, table: np.ndarray) -> None:
    """The table, then its record (size and SHA-256 of the bytes on disk): a crash between the
    two leaves a table without a record, which the next reader rebuilds."""
    from n2n.hashing import file_digest
    from n2n.io import atomic_write_json

    atomic_write(path, lambda fh: np.save(fh, table))
    atomic_write_json(table_record(path), {"size": path.stat().st_size, "sha256": file_digest(path, 64),
                                           "shape": list(table.shape), "dtype": str(table.dtype)})


@torch.no_grad()
def sample_table(path: Path, encode: Callable[[dict[str, Any]], Tensor], datamodule: N2NDataModule,
                 split: str, say: Callable[[str], None] = print) -> np.ndarray:
    """``encode(batch)`` for every sample of ``split``, computed once and kept at ``path``
    (memory-mapped on later reads, after its checksum is checked), row i = split sample i.
    A table its record does not vouch for is rebuilt, with one line saying why. Under DDP rank 0
    alone checks and computes it; the other ranks wait until the table on disk matches its record."""
    from n2n.distributed import global_rank
    from n2n.io import file_lock

    if global_rank() != 0:
        return _wait_for_table(path)
    with file_lock(path.with_name(f".{path.name}.lock")):  # runs sharing the table build it once
        if path.is_file():
            problem = table_problem(path)
            if problem is None:
                return np.load(path, mmap_mode="r")
            say(f"rebuilding {path}: {problem}")
        table = _compute_table(encode, datamodule, split)
        _write_table(path, table)
    return table


def _wait_for_table(path: Path) -> np.ndarray:
    """A non-zero rank: wait for rank 0's table to match its record, then read it."""
    from n2n.distributed import wait_for_rank_zero

    wait_for_rank_zero(path, lambda p: p.is_file() and table_problem(p) is None)
    return np.load(path, mmap_mode="r")


def _compute_table(encode: Callable[[dict[str, Any]], Tensor], datamodule: N2NDataModule, split: str) -> np.ndarray:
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
