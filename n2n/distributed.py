"""Which process this is when several train together (Lightning's DDP children, torchrun, srun),
and files that one of them computes for all."""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, TypeVar

T = TypeVar("T")

# how long a non-zero rank waits for rank 0's file (N2N_RANK0_WAIT_S): a table over a large
# dataset may take a while, and rank 0 failing ends the run, so a hang is bounded
RANK0_WAIT_S = 6 * 3600.0


def global_rank() -> int:
    """This process's rank when Lightning (or SLURM via Lightning) started several."""
    for var in ("RANK", "LOCAL_RANK"):
        if var in os.environ:
            return int(os.environ[var])
    if int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1:  # srun starts every task; Lightning reads these
        return int(os.environ.get("SLURM_PROCID", "0") or 0)
    return 0


def computed_by_rank_zero(path: Path, compute: Callable[[], T], read: Callable[[Path], T],
                          poll_s: float = 0.2, timeout_s: float | None = None) -> T:
    """``compute()`` on rank 0 only (it writes ``path``, atomically); every other rank waits for
    ``path`` to appear and ``read``s it. A file already there is read by every rank.

    Waiting on the file rather than a collective: rank 0 may take longer than a process group's
    timeout, and the other ranks may reach here before the group exists (torchrun, srun).
    """
    if path.is_file():
        return read(path)
    if global_rank() == 0:
        return compute()
    wait_for_rank_zero(path, Path.is_file, poll_s, timeout_s)
    return read(path)


def wait_for_rank_zero(path: Path, ready: Callable[[Path], bool], poll_s: float = 0.2,
                       timeout_s: float | None = None) -> None:
    """Wait until ``ready(path)`` (rank 0 has written it), at most N2N_RANK0_WAIT_S seconds."""
    limit = timeout_s if timeout_s is not None else float(os.environ.get("N2N_RANK0_WAIT_S", RANK0_WAIT_S))
    deadline = time.monotonic() + limit
    while not ready(path):
        if time.monotonic() > deadline:
            raise TimeoutError(f"rank {global_rank()}: waited {limit:.0f} s for rank 0 to write {path}; "
                               f"see rank 0's error (N2N_RANK0_WAIT_S sets the wait)")
        time.sleep(poll_s)
