"""docs/baselines.md's per-policy tables are the registry's: every built-in baseline has its row
(counts at the published defaults, loss options), and a policy without one fails the check."""
from __future__ import annotations

from pathlib import Path

import pytest

from n2n.policies.published import TABLES, baselines, main, regenerate, table

DOC = Path(__file__).resolve().parents[1] / "docs" / "baselines.md"


def test_the_docs_tables_are_the_registrys():
    text, changed = regenerate(DOC.read_text(), baselines())
    assert changed == [] and text == DOC.read_text()
    assert main([str(DOC), "--check"]) == 0


def test_every_built_in_baseline_has_a_row_in_each_table():
    text = DOC.read_text()
    for policy in baselines():
        for name in TABLES:
            assert f"\n| {policy.name} | " in table(name, [policy]) and f"\n| {policy.name} | " in text


def test_a_missing_row_fails_the_check_and_regenerating_restores_it(tmp_path, capsys):
    text = DOC.read_text()
    gnm_row = next(line for line in table("published-counts", baselines()).splitlines() if line.startswith("| gnm |"))
    doc = tmp_path / "baselines.md"
    doc.write_text(text.replace(gnm_row + "\n", ""))
    assert main([str(doc), "--check"]) == 1
    assert "table published-counts differs from the registry" in capsys.readouterr().err
    assert main([str(doc)]) == 0 and doc.read_text() == text


def test_a_stale_value_fails_the_check(tmp_path):
    doc = tmp_path / "baselines.md"
    doc.write_text(DOC.read_text().replace("| gnm | 8,663,797 |", "| gnm | 8,663,798 |", 1))
    assert main([str(doc), "--check"]) == 1


def test_a_doc_without_a_tables_markers_is_refused():
    with pytest.raises(ValueError, match="registry:loss-options"):
        regenerate("<!-- registry:published-counts -->\nx\n<!-- /registry:published-counts -->\n", baselines())
