"""Per-sample tables a stage derives from an upstream stage's artifact (Narrate2Nav's pretraining:
the frozen Teacher's ctx for every sample), kept by the runner in the upstream stage's folder,
so every downstream stage sharing that artifact computes them once.

Each ``<name>_<split>.npy`` is recorded in the folder's stage.json under ``tables`` (size,
SHA-256, shape, dtype), as the stage's own artifacts are under ``artifacts``: every use checks the
file against its record and rebuilds it, with one line saying why, when it is missing or damaged;
`n2n runs verify` checks it too. Under DDP rank 0 alone computes and records a table; the other
ranks wait until the file matches its record.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from n2n.artifacts import STAGE_RECORD, Artifact
from n2n.data.tables import table_problem
from n2n.distributed import global_rank, wait_for_rank_zero
from n2n.io import atomic_write, atomic_write_json, file_lock, read_json_or_none
from n2n.policies.base import DerivedTable, TableKeeper

TABLES = "tables"  # the stage.json key of a stage's derived tables


def table_path(folder: Path, name: str, split: str) -> Path:
    return folder / f"{name}_{split}.npy"


def recorded(folder: Path, file: str) -> dict[str, Any] | None:
    """The record stage.json keeps of a derived table (None: never recorded)."""
    return ((read_json_or_none(folder / STAGE_RECORD) or {}).get(TABLES) or {}).get(file)


def table_keeper(upstream: Mapping[str, Artifact], say: Callable[[str], None] = print) -> TableKeeper:
    """How a stage keeps the tables its policy derives (``Upstream.table``): each split read from
    (or written to) its upstream stage's folder."""
    return lambda table, split: ensure_table(upstream[table.upstream].folder, table, split, say)


def ensure_table(folder: Path, table: DerivedTable, split: str, say: Callable[[str], None] = print) -> np.ndarray:
    """The table for ``split``: memory-mapped when the file matches its record, else computed
    (rank 0), written atomically and recorded in stage.json."""
    path = table_path(folder, table.name, split)
    if global_rank() != 0:
        wait_for_rank_zero(path, lambda p: p.is_file() and table_problem(p, recorded(folder, p.name)) is None)
        return np.load(path, mmap_mode="r")
    # one lock per folder: runs sharing the upstream stage build a table once, and stage.json's
    # read-modify-write never races another table's
    with file_lock(folder.parent / f".{folder.name}.tables.lock"):
        if path.is_file():
            problem = table_problem(path, recorded(folder, path.name))
            if problem is None:
                return np.load(path, mmap_mode="r")
            say(f"rebuilding {path}: {problem}")
        rows = np.ascontiguousarray(table.compute(split), dtype=np.float32)
        atomic_write(path, lambda fh: np.save(fh, rows))
        record_table(folder, path, rows)
    return rows


def record_table(folder: Path, path: Path, rows: np.ndarray) -> None:
    """The table's size and SHA-256 (of the bytes on disk) into stage.json, after the table: a
    crash between the two leaves a table without a record, which the next use rebuilds."""
    from n2n.hashing import file_record

    record = read_json_or_none(folder / STAGE_RECORD) or {}
    record.setdefault(TABLES, {})[path.name] = {**file_record(path), "shape": list(rows.shape), "dtype": str(rows.dtype)}
    atomic_write_json(folder / STAGE_RECORD, record)


def damaged_tables(folder: Path, record: Mapping[str, Any]) -> list[str]:
    """Every table a stage record lists that no longer matches it (for ``n2n runs verify``)."""
    bad = []
    for name, want in (record.get(TABLES) or {}).items():
        path = folder / name
        problem = table_problem(path, want) if path.is_file() else "missing"
        if problem:
            bad.append(f"{name}: {problem}")
    return bad
