"""Validation carved from training trajectories, for datasets whose folder has no ``val`` split.

Validation must never be the test split: curves drawn on test, and any checkpoint or early stop
chosen on them, would leak the test set into training. When a dataset folder lists no ``val``
split, whole trajectories are moved from ``train`` to ``val``: per scenario, a seeded choice of
``round(n * fraction)`` of its ``n`` trajectories (at least one where a scenario has two or more),
so every scenario is validated; scenarios with a single trajectory stay in training, and when that
leaves nothing, the fraction is taken from all training trajectories together.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from n2n.errors import UserError

VAL = "val"
DEFAULT_FRACTION = 0.15


class TooFewToCarve(UserError):
    """The training split has a single trajectory: there is nothing to carve validation from."""


@dataclass(frozen=True)
class Carve:
    """Which training trajectories became validation, and how (recorded in every run)."""

    train: tuple[str, ...]
    val: tuple[str, ...]
    fraction: float
    seed: int

    def describe(self) -> str:
        return (f"validation carved from train: {len(self.val)} of {len(self.train) + len(self.val)} trajectories "
                f"(fraction {self.fraction:g}, seed {self.seed}, whole trajectories, per scenario)")


def _pick(names: Sequence[str], k: int, seed: int, key: str) -> set[str]:
    # a per-scenario stream: adding a scenario never changes the choice in another one
    rng = np.random.default_rng([int(seed), zlib.crc32(key.encode())])
    return {names[i] for i in rng.choice(len(names), size=k, replace=False)}


def carve_validation(train: Sequence[str], scenarios: Mapping[str, str], fraction: float, seed: int,
                     where: str = "dataset") -> Carve:
    """Split ``train`` (trajectory names, file order kept) into train and val."""
    if not 0 < fraction < 1:
        raise UserError(f"{where}: val_fraction must be in (0, 1) to carve validation from train, got {fraction!r}")
    by_scenario: dict[str, list[str]] = {}
    for name in train:
        by_scenario.setdefault(scenarios.get(name, "unlabeled"), []).append(name)
    val: set[str] = set()
    for scenario, names in by_scenario.items():
        if len(names) >= 2:
            k = min(max(1, int(round(len(names) * fraction))), len(names) - 1)
            val |= _pick(names, k, seed, scenario)
    if not val:
        if len(train) < 2:
            raise TooFewToCarve(f"{where}: {len(train)} training trajector{'y' if len(train) == 1 else 'ies'}: too few "
                                f"to carve a validation split (need 2); add data_splits/val/traj_names.txt or more data")
        k = min(max(1, int(round(len(train) * fraction))), len(train) - 1)
        val = _pick(list(train), k, seed, "*")
    return Carve(tuple(n for n in train if n not in val), tuple(n for n in train if n in val), float(fraction), int(seed))
