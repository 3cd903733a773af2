"""What every writer of a GNM-format dataset shares (the generator, the bag converter): the
per-episode train/test split, and removing the temp folders a killed run left behind (writers
build each trajectory in ``OUT/.tmp-<name>-<pid>`` and rename it into place)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path


def split_names(names: dict[str, list[str]], test_fraction: float) -> tuple[list[str], list[str]]:
    """Split by episode, per scenario: the last round(n * f) episodes of each scenario (at least
    one and at most n - 1 when n >= 2) go to test, so every scenario is in both splits. With a
    single episode per scenario, whole scenarios (the last ones) go to test instead."""
    train, test = [], []
    for sc, ns in names.items():
        n = len(ns)
        k = int(round(n * test_fraction))
        if n >= 2 and test_fraction > 0:
            k = min(max(k, 1), n - 1)
        else:
            k = 0
        train += ns[: n - k]
        test += ns[n - k:]
    total = sum(len(v) for v in names.values())
    if not test and test_fraction > 0 and total >= 2:
        k = max(1, int(round(total * test_fraction)))
        test = train[-k:]
        train = train[:-k]
    return train, test


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def clean_stale(out: Path) -> int:
    """Remove temp folders left by killed runs (their process is gone)."""
    n = 0
    for p in out.glob(".tmp-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except (IndexError, ValueError):
            pid = -1
        if pid == os.getpid() or pid < 0 or not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
            n += 1
    return n
