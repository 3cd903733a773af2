"""A policy asks for a derived table with one call, ``upstream.table(...)``: kept by the runner's
keeper when there is one, computed in memory otherwise, refused for a stage not upstream."""
from __future__ import annotations

import numpy as np
import pytest

from n2n.policies.base import DerivedTable, Upstream


def rows(split: str) -> np.ndarray:
    return np.full((3, 2), {"train": 1.0, "val": 2.0}[split], dtype=np.float32)


def test_without_a_keeper_the_table_is_computed_in_memory():
    get = Upstream({"teacher": object()}).table(DerivedTable("ctx", "teacher", rows))
    assert get("val")[0, 0] == 2.0 and get("train").shape == (3, 2)


def test_a_keeper_is_asked_for_each_split_with_the_table():
    kept = []

    def keep(table, split):
        kept.append((table.name, table.upstream, split))
        return table.compute(split) + 10

    get = Upstream({"teacher": object()}, keep=keep).table(DerivedTable("ctx", "teacher", rows))
    assert get("train")[0, 0] == 11.0 and kept == [("ctx", "teacher", "train")]


def test_a_table_of_a_stage_not_upstream_is_refused():
    with pytest.raises(KeyError, match="stage teacher is not upstream"):
        Upstream({"pretrain": object()}).table(DerivedTable("ctx", "teacher", rows))
