"""A metric registered by another package through the ``n2n.plugins`` entry point appears in
results.csv, Table 1, its bar figure, the report, the dashboards' table, the eval scalars and the
paired differences, with no edit to n2n; and its direction (higher is better) picks the best."""
import csv
import importlib
import sys
import textwrap
from pathlib import Path

import pytest

from fixtures import install_entry_point
from n2n import registry

PLUGIN = textwrap.dedent('''
    import numpy as np

    from n2n.analysis.metrics import Metric, MetricResult
    from n2n.registry import register


    @register("metric", "goal_cosine", card={"description": "Cosine of the final predicted and true waypoints.",
                                             "params": {}})
    class GoalCosine(Metric):
        name, unit, symbol, label, title = "goal_cosine", "cosine", "cos", "GoalCos", "Goal cosine (cos)"
        direction, minimum = "higher", -1.0

        def compute(self, data):
            p, g = np.asarray(data.pred[:, -1], float), np.asarray(data.gt[:, -1], float)
            norm = np.maximum(np.linalg.norm(p, axis=-1) * np.linalg.norm(g, axis=-1), 1e-9)
            return MetricResult((p * g).sum(-1) / norm, {})

        def convention(self):
            return "cosine similarity of the final predicted and true waypoint vectors"
''')


@pytest.fixture
def goal_cosine(tmp_path, monkeypatch):
    """The package ``n2n_goalcos`` installed as a distribution with an ``n2n.plugins`` entry point
    (a dist-info folder on sys.path, as pip leaves one), found by the registry's discovery."""
    site = tmp_path / "site"
    install_entry_point(site, "n2n_goalcos", PLUGIN, "goalcos")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    assert "goal_cosine" not in registry._ENTRIES["metric"]
    registry.rediscover()
    assert "goal_cosine" in registry.names("metric")
    yield "goal_cosine"
    registry._ENTRIES["metric"].pop("goal_cosine", None)
    sys.modules.pop("n2n_goalcos", None)


def with_goal_cosine(store: Path, metrics: list[str]) -> Path:
    """``make_store`` (tests/test_verify.py: the runner's layout, no training) with predictions
    evaluated with ``metrics``."""
    import test_verify

    original = test_verify.fake_predictions

    def evaluated(seed, *args, **kwargs):
        data = original(seed, *args, **kwargs)
        data.info["metrics"] = metrics
        return data

    test_verify.fake_predictions = evaluated
    try:
        return test_verify.make_store(store)
    finally:
        test_verify.fake_predictions = original


def test_an_entry_point_metric_reaches_every_output(goal_cosine, tmp_path):
    from n2n.analysis.compare import compare
    from n2n.analysis.dashboards import _cells
    from n2n.analysis.metrics import DEFAULT_METRICS
    from n2n.runner.loggers import eval_scalars

    store = with_goal_cosine(tmp_path / "store", [*DEFAULT_METRICS, goal_cosine])
    header = next(csv.reader(open(store / "results.csv")))
    assert header[:8] == ["variant", "seed", "scenario", "aoe", "ade", "fde", "collision", "goal_cosine"]
    res = compare([store], tmp_path / "cmp", report=True, reference="a", attention_samples=0, topdown_samples=0)
    assert res.table.metrics == ("aoe", "ade", "fde", "collision", "goal_cosine")
    assert res.collected.verification.ok and res.collected.verification.checked > 0

    md = (tmp_path / "cmp" / "results.md").read_text()
    table1 = md.split("## Table 1 layout (AOE rad, ADE m, FDE m, GoalCos cos)", 1)[1]
    assert "| crowd ↓AOE | crowd ↓ADE | crowd ↓FDE | crowd ↑GoalCos |" in table1.splitlines()[2]
    paired = md.split("## Paired differences against a", 1)[1]
    assert "crowd ΔGoalCos" in paired and "| b |" in paired
    assert "GOAL_COSINE: cosine similarity of the final predicted and true waypoint vectors." in md
    assert "lower is better, except GoalCos (higher is better)." in md

    out = list(csv.DictReader(open(tmp_path / "cmp" / "results.csv")))
    assert {"goal_cosine_mean", "goal_cosine_ci95_low"} <= set(out[0])
    assert all(r["goal_cosine_mean"] for r in out)
    paired_rows = [r for r in csv.DictReader(open(tmp_path / "cmp" / "paired.csv")) if r["metric"] == goal_cosine]
    assert {r["scenario"] for r in paired_rows} == {"crowd", "frontal_approach", "all"}

    assert (tmp_path / "cmp" / "goal_cosine.png").is_file() and "goal_cosine.png" in res.files
    html = (tmp_path / "cmp" / "report.html").read_text()
    assert "<h3>↑Goal cosine (cos)</h3>" in html and "<h3>ΔGoal cosine (cos)</h3>" in html
    assert "<h2>Goal cosine (cos) per scenario</h2>" in html
    # the dashboards (n2n compare --wandb) log table_csv: the column is there, as numbers
    from n2n.analysis.compare import table_csv

    rows = list(csv.reader(table_csv(res.table).splitlines()))
    col = rows[0].index("goal_cosine_mean")
    assert all(isinstance(_cells(r)[col], float) for r in rows[1:])
    # an eval stage's dashboards log every metric of its metrics.json
    import json

    metrics = json.loads(next((store / "stages").glob("eval-a-s0/metrics.json")).read_text())
    assert "eval/all/goal_cosine" in eval_scalars(metrics)


def test_higher_is_better_marks_the_highest_mean_best(goal_cosine):
    from n2n.analysis.table import ResultRow, build_table

    rows = [ResultRow(v, str(s), "all", {goal_cosine: x + 0.001 * s, "ade": 1.0 - x + 0.001 * s}, 10, "")
            for v, x in (("low", 0.2), ("high", 0.9)) for s in range(3)]
    table = build_table(rows)
    assert table.metrics == ("ade", goal_cosine)
    assert table.separation[("all", goal_cosine)].lowest == "high"   # the best of the column
    assert table.separation[("all", "ade")].lowest == "high"
    from n2n.analysis.compare import markdown_table, separation_markdown

    assert separation_markdown(table, [goal_cosine, "ade"]) == [
        "- all GoalCos: highest high, not separated from low (no interval: one seed or no predictions)",
        "- all ADE: lowest high, not separated from low (no interval: one seed or no predictions)"]
    assert markdown_table(table).splitlines()[0] == "| Method | all ↓ADE | all ↑GoalCos |"


def test_a_plugin_metric_value_edited_in_results_csv_is_caught(goal_cosine, tmp_path):
    from n2n.analysis.compare import collect
    from n2n.analysis.metrics import DEFAULT_METRICS

    store = with_goal_cosine(tmp_path / "store", [*DEFAULT_METRICS, goal_cosine])
    import test_verify

    test_verify.edit_csv(store / "results.csv", "a-s0", "all", goal_cosine, "0.5")
    found = collect([store]).verification.mismatches
    assert [(m.metric, m.scenario, m.said) for m in found] == [(goal_cosine, "all", 0.5)]


@pytest.mark.slow
def test_a_tiny_sweep_then_compare_shows_the_plugin_metric(goal_cosine, tmp_path, capsys):
    """The whole path: `n2n sweep` evaluates the configured plugin metric, `n2n compare` shows it."""
    import yaml
    from fixtures import make_gnm, tiny_overrides
    from n2n.cli import main

    data = make_gnm(tmp_path / "gnm")
    quick = Path(__file__).resolve().parent.parent / "experiments" / "quickstart.yaml"
    sweep = {"name": "t", "base": str(quick), "seeds": [0], "variants": {"a": [], "b": ["finetune.lr=0.002"]},
             "overrides": [*tiny_overrides(data), "stages=[finetune,eval]",
                           f"eval.metrics=[ade,fde,aoe,collision,{goal_cosine}]"]}
    (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(sweep))
    assert main(["sweep", str(tmp_path / "sweep.yaml"), "--out", str(tmp_path / "out")]) == 0
    header = (tmp_path / "out" / "results.csv").read_text().splitlines()[0]
    assert header.startswith("variant,seed,scenario,aoe,ade,fde,collision,goal_cosine,n,run")
    assert main(["compare", str(tmp_path / "out"), "--out", str(tmp_path / "cmp"), "--no-report",
                 "--reference", "a"]) == 0
    md = (tmp_path / "cmp" / "results.md").read_text()
    assert "↑GoalCos" in md and "ΔGoalCos" in md


def test_a_training_curve_of_a_metric_in_metres_is_labelled_in_the_stage_unit(goal_cosine):
    from n2n.analysis.plots import curve_ylabel

    assert curve_ylabel("val/ade", "waypoint spacings") == "val ADE (waypoint spacings)"
    assert curve_ylabel("val/fde") == "val FDE (m)"
    assert curve_ylabel("val/goal_cosine") == "val/goal_cosine"   # not a distance
    assert curve_ylabel("train/loss") == "train loss (a.u.)"


def test_an_entry_point_plugin_breaking_its_contract_stops_discovery_in_one_line(tmp_path, monkeypatch):
    site = tmp_path / "site"
    install_entry_point(site, "n2n_badmetric", PLUGIN.replace('direction, minimum = "higher"', 'direction, minimum = "up"'),
                        "bad")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    from n2n.errors import UserError

    try:
        with pytest.raises(UserError) as err:
            registry.rediscover()
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith("plugin entry point 'bad' (n2n_badmetric) failed to import: ")
        assert "metric 'goal_cosine' (n2n_badmetric.GoalCosine) does not satisfy the metric contract" in msg
        assert "'direction' one of lower, higher (it has 'up')" in msg
        assert "goal_cosine" not in registry._ENTRIES["metric"]
    finally:
        sys.modules.pop("n2n_badmetric", None)
        monkeypatch.undo()
        importlib.invalidate_caches()
        registry.rediscover()   # the registry as it was, for the tests after this one
