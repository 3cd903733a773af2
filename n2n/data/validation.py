"""Validation carved from training trajectories, for datasets whose folder has no ``val`` split.

Validation must never be the test split: curves drawn on test, and any checkpoint or early stop
chosen on them, would leak the test set into training. When a dataset folder lists no ``val``
split, whole recordings are moved from ``train`` to ``val``: per scenario, a seeded choice of
``round(n * fraction)`` of its ``n`` recordings (at least one where a scenario has two or more),
so every scenario is validated; scenarios with a single recording stay in training, and when that
leaves nothing, the fraction is taken from all training recordings together.

A recording is the trajectories cut from one source (n2n.ingest.recordings: convert-bags' bag, or
a folder's ``recordings.json``), kept on one side so validation never scores a piece of something
trained on; a trajectory no recording names is its own, so folders without any carve as before.
A recording counts under the scenario of its first trajectory.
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

    recordings: int = 0  # how many recordings the val trajectories come from (0: each its own)

    def describe(self) -> str:
        whole = f"whole recordings ({self.recordings} in val)" if self.recordings else "whole trajectories"
        return (f"validation carved from train: {len(self.val)} of {len(self.train) + len(self.val)} trajectories "
                f"(fraction {self.fraction:g}, seed {self.seed}, {whole}, per scenario)")


def _pick(names: Sequence[str], k: int, seed: int, key: str) -> set[str]:
    # a per-scenario stream: adding a scenario never changes the choice in another one
    rng = np.random.default_rng([int(seed), zlib.crc32(key.encode())])
    return {names[i] for i in rng.choice(len(names), size=k, replace=False)}


def carve_validation(train: Sequence[str], scenarios: Mapping[str, str], fraction: float, seed: int,
                     where: str = "dataset", recordings: Mapping[str, str] | None = None) -> Carve:
    """Split ``train`` (trajectory names, file order kept) into train and val, whole recordings
    (``recordings``: traj -> recording; a trajectory it does not name is its own) at a time."""
    if not 0 < fraction < 1:
        raise UserError(f"{where}: val_fraction must be in (0, 1) to carve validation from train, got {fraction!r}")
    recordings = recordings or {}
    members: dict[str, list[str]] = {}  # recording -> its trajectories; a lone trajectory keys itself
    for name in train:
        members.setdefault(recordings.get(name, name), []).append(name)
    by_scenario: dict[str, list[str]] = {}
    for key, names in members.items():
        by_scenario.setdefault(scenarios.get(names[0], "unlabeled"), []).append(key)
    chosen: set[str] = set()
    for scenario, keys in by_scenario.items():
        if len(keys) >= 2:
            k = min(max(1, int(round(len(keys) * fraction))), len(keys) - 1)
            chosen |= _pick(keys, k, seed, scenario)
    if not chosen:
        if len(members) < 2:
            many = f" from {len(members)} recording" if len(members) < len(train) else ""
            raise TooFewToCarve(f"{where}: {len(train)} training trajector{'y' if len(train) == 1 else 'ies'}{many}: "
                                f"too few to carve a validation split (need 2 recordings); add "
                                f"data_splits/val/traj_names.txt or more data")
        k = min(max(1, int(round(len(members) * fraction))), len(members) - 1)
        chosen = _pick(list(members), k, seed, "*")
    val = {n for key in chosen for n in members[key]}
    grouped = len(members) < len(train)
    return Carve(tuple(n for n in train if n not in val), tuple(n for n in train if n in val), float(fraction),
                 int(seed), len(chosen) if grouped else 0)
