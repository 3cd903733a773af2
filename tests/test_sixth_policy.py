"""A sixth baseline is three files: the module docs/plugins.md shows, registered here from a
temporary file with a temporary card, is found by the bench, the published-count and docs-row
checks and `n2n run` -> `n2n eval`, none of which names it."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from fixtures import baseline_names, make_gnm, policy_card, policy_overrides, published_counts, published_row
from n2n import registry
from n2n.cli import main

DOCS = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"
MARKER = "<!-- sixth-policy-module -->\n```python\n"
CARD = 'description: "GoalLine: one conv layer on the newest frame and the goal, a linear head."\nparams: {}\n'


def module_source() -> str:
    """The policy module exactly as docs/plugins.md writes it."""
    return DOCS.read_text().split(MARKER, 1)[1].split("```", 1)[0]


@pytest.fixture(scope="module")
def goalline(tmp_path_factory):
    """The docs' module imported from a temporary file, its card from a temporary one."""
    root = tmp_path_factory.mktemp("goalline")
    (root / "goalline.py").write_text(module_source())
    (root / "goalline.yaml").write_text(CARD)
    registry.discover()
    spec = importlib.util.spec_from_file_location("n2n_test_goalline", root / "goalline.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)   # @register_policy registers it
    registry.register("policy", "goalline", card=root / "goalline.yaml")(module.GoalLinePolicy)
    yield module
    registry._ENTRIES["policy"].pop("goalline", None)
    registry._ENTRIES["criterion"].pop("goalline", None)
    sys.modules.pop(spec.name, None)


def test_it_is_a_baseline_with_its_card(goalline):
    assert "goalline" in baseline_names()
    assert registry.entry("policy", "goalline").card.description.startswith("GoalLine: one conv layer")


def test_the_bench_times_it_by_default_and_by_name(goalline):
    from n2n.deploy.bench_policies import parse_policies, run_policies

    assert "goalline" in parse_policies(None)
    out = run_policies("goalline", image_size=["32", "32"], steps=2, threads=1)
    rep = out["policies"]["goalline"]
    assert rep["note"] == "published defaults" and rep["image_size"] == [32, 32] and rep["frames"] == 1
    assert rep["params"] == goalline.GoalLinePolicy.published.ours and rep["step_ms"]["median"] > 0


def test_its_published_count_is_checked_as_every_baselines(goalline):
    published = goalline.GoalLinePolicy.published
    total, trainable, with_unused = published_counts("goalline")
    assert total == published.ours and round(with_unused / 1e6, 2) == published.params_m
    assert published_row("goalline") == f"| goalline | {total:,} | {trainable:,} | {with_unused:,} | 0.02M |"


def test_it_runs_and_evaluates_through_the_cli(goalline, tmp_path):
    data = make_gnm(tmp_path / "gnm")
    out = tmp_path / "out"
    assert main(["run", str(policy_card("goalline")), *policy_overrides("goalline", data), "train.epochs=1",
                 "--out", str(out)]) == 0
    run = out / "runs" / "cpu-s0"
    record = json.loads((run / "run.json").read_text())
    assert record["policy"] == "goalline" and record["status"] == "done" and record["final"] == "train"
    assert main(["eval", str(run), "--out", str(tmp_path / "eval")]) == 0
