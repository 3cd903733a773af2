"""Numbers tied to their predictions (n2n.analysis.verify): `n2n compare` and `n2n runs verify`
check results.csv and every run's metrics.json against the run's predictions.npz, whose checksum
the eval stage recorded. The store is built as the runner lays it out, without training."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from n2n.analysis.compare import collect, compare, compare_summary
from n2n.analysis.evaluate import compute_metrics, write_metrics
from n2n.analysis.metrics import DEFAULT_METRICS
from n2n.analysis.predictions import Predictions, load_predictions, save_predictions_npz
from n2n.analysis.verify import REL_TOL, agrees
from n2n.cli import main
from n2n.runner.jobs import RunJob
from n2n.runner.pipeline import artifact_record
from n2n.runner.sweep import Sweep, collect_results, write_results

RUNS = (("a", 0), ("a", 1), ("b", 0), ("b", 1))


def fake_predictions(seed: int, n: int = 12, waypoints: int = 4) -> Predictions:
    rng = np.random.default_rng(seed)
    gt = (rng.normal(size=(n, waypoints, 2)) + [2.0, 0.0]).astype(np.float32)
    pred = (gt + rng.normal(scale=0.3, size=gt.shape)).astype(np.float32)
    return Predictions(pred=pred, gt=gt, scenario=np.array(["crowd", "frontal_approach"] * (n // 2)),
                       traj=np.array([f"t{i % 3}" for i in range(n)]), frame=np.arange(n, dtype=np.int64),
                       past=np.zeros_like(gt), goal=gt[:, -1].copy(),
                       ped_now=rng.normal(size=(n, 1, 2)).astype(np.float32),
                       ped_future=(gt[:, :, None, :] + rng.normal(scale=0.5, size=(n, waypoints, 1, 2))).astype(np.float32),
                       ped_radius=np.full((n, 1), 0.3, np.float32), has_peds=np.ones(n, bool),
                       info={"split": "test", "metrics": list(DEFAULT_METRICS), "metric_params": {}})


def make_store(store: Path) -> Path:
    """Eval stages (predictions.npz, metrics.json, stage.json with their checksums), run records
    and results.csv, written as the runner writes them."""
    jobs = []
    for variant, seed in RUNS:
        name = f"{variant}-s{seed}"
        stage = store / "stages" / f"eval-{name}"
        stage.mkdir(parents=True)
        data = fake_predictions(10 * seed + len(variant) + ord(variant))
        save_predictions_npz(data, stage / "predictions.npz")
        write_metrics(compute_metrics(data), stage / "metrics.json")
        (stage / "stage.json").write_text(json.dumps({"stage": "eval", "status": "done",
                                                      "artifacts": artifact_record(stage)}))
        train = store / "stages" / f"train-{name}"  # a finished stage's training record: the run converged
        train.mkdir(parents=True)
        (train / "metrics.json").write_text(json.dumps({"training": {
            "steps": 6, "samples": 96, "seconds": 1.0, "train_gflop": 0.1, "stopped": "plateau", "converged": True,
            "curve": [{"epoch": 1, "step": 2, "samples": 32, "value": 0.5},
                      {"epoch": 2, "step": 4, "samples": 64, "value": 0.25}]}}))
        run = store / "runs" / name
        run.mkdir(parents=True)
        (run / "run.json").write_text(json.dumps({"name": name, "variant": variant, "seed": seed, "status": "done",
                                                  "stages": {"train": f"../../stages/train-{name}",
                                                             "eval": f"../../stages/eval-{name}"}}))
        jobs.append(RunJob(name, variant, seed, None, [], str(store)))
    write_results(collect_results(Sweep("s", jobs, {"name": "local"}, store / "s.yaml")), store / "results.csv")
    return store


def csv_rows(path: Path) -> list[dict]:
    return list(csv.DictReader(open(path)))


def edit_csv(path: Path, run: str, scenario: str, metric: str, value) -> int:
    """Set one value of results.csv; returns its line number."""
    rows = csv_rows(path)
    i = next(i for i, r in enumerate(rows) if r["run"] == run and r["scenario"] == scenario)
    rows[i][metric] = value
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return i + 2


def true_value(store: Path, run: str, scenario: str, metric: str) -> float:
    return json.loads((store / "stages" / f"eval-{run}" / "metrics.json").read_text())[scenario][metric]


def test_an_untouched_sweep_passes_with_no_mark(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    got = collect([store])
    # results.csv and each run's metrics.json: runs x (2 scenarios and all) x (4 metrics and n), twice
    assert got.verification.ok and got.verification.checked == 2 * 4 * 3 * 5
    res = compare([store], tmp_path / "out", report=False)
    assert res.table.label("a") == "a" and not res.table.recomputed and not res.table.unverified
    md = (tmp_path / "out" / "results.md").read_text()
    assert "≠" not in md and "unverified" not in md
    assert {r["verified"] for r in csv_rows(tmp_path / "out" / "results.csv")} == {"yes"}
    assert main(["runs", "verify", str(store)]) == 0
    assert "120 values in results.csv and metrics.json checked against predictions.npz: 0 differ, 0 run(s) unverified" \
        in capsys.readouterr().out


def test_an_edited_results_csv_is_one_line_and_the_table_shows_the_recomputed_value(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    line = edit_csv(store / "results.csv", "a-s0", "all", "ade", "0.5")
    truth = true_value(store, "a-s0", "all", "ade")
    res = compare([store], tmp_path / "out", report=False)
    [m] = res.collected.verification.mismatches
    expected = (f"{store / 'results.csv'}:{line} run a-s0 metric ade scenario all: results.csv says 0.5, "
                f"predictions.npz gives {truth:.12g}")
    assert m.text() == expected
    # the predictions are the truth: the cell averages the recomputed value, and the row is marked everywhere
    want = np.mean([truth, true_value(store, "a-s1", "all", "ade")])
    assert res.table.cell("a", "all", "ade").mean == pytest.approx(want, rel=1e-12)
    assert res.table.label("a") == "a ≠" and res.table.label("b") == "b"
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| a ≠ |" in md and f"≠ {expected}" in md and "≠: a value in results.csv or metrics.json differed" in md
    table = {(r["variant"], r["scenario"]): r for r in csv_rows(tmp_path / "out" / "results.csv")}
    assert table[("a", "all")]["verified"] == "recomputed" and table[("b", "all")]["verified"] == "yes"
    assert float(table[("a", "all")]["ade_mean"]) == pytest.approx(want, rel=1e-11)
    printed = compare_summary(res)
    assert f"≠ {expected}" in printed and "a ≠" in printed
    assert main(["runs", "verify", str(store)]) == 1
    assert f"mismatch    {expected}" in capsys.readouterr().out


def test_a_deleted_results_csv_row_is_put_back_from_the_predictions(tmp_path):
    store = make_store(tmp_path / "store")
    rows = [r for r in csv_rows(store / "results.csv") if not (r["run"] == "b-s1" and r["scenario"] == "crowd")]
    with open(store / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    got = collect([store])
    [m] = got.verification.mismatches
    assert m.text().endswith("run b-s1 metric n scenario crowd: results.csv has no row, predictions.npz gives 6")
    row = next(r for r in got.rows if (r.variant, r.seed, r.scenario) == ("b", "1", "crowd"))
    assert row.metrics["fde"] == true_value(store, "b-s1", "crowd", "fde") and row.n == 6


def test_the_tolerance_passes_round_off_and_catches_an_edit():
    x = 0.41999999999123456
    assert agrees(x, float(f"{x:.12g}"))          # the 12 significant digits compare's tables keep
    assert agrees(x, x * (1 + 1e-10))              # ten times below the 1e-9 tolerance: round-off
    assert not agrees(x, x * (1 + 1e-8))           # ten times above it: an edit
    assert REL_TOL == 1e-9  # the docs quote it
    assert not agrees(0.420, 0.421) and not agrees(0.42, None) and agrees(None, None)
    assert agrees(0.0, 1e-13) and not agrees(0.0, 1e-9)  # a zero rate against a rounded zero


def test_a_12_digit_results_csv_passes_and_an_edit_in_the_8th_digit_does_not(tmp_path):
    store = make_store(tmp_path / "store")
    truth = true_value(store, "b-s0", "crowd", "fde")
    edit_csv(store / "results.csv", "b-s0", "crowd", "fde", f"{truth:.12g}")
    assert collect([store]).verification.ok
    edit_csv(store / "results.csv", "b-s0", "crowd", "fde", f"{truth * (1 + 1e-8):.12g}")
    [m] = collect([store]).verification.mismatches
    assert (m.run, m.metric, m.scenario) == ("b-s0", "fde", "crowd")


def test_an_edited_predictions_npz_is_caught_by_its_checksum(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    path = store / "stages" / "eval-b-s1" / "predictions.npz"
    original = path.read_bytes()
    data = load_predictions(path)
    data.pred[:] = data.gt  # a "perfect" model, written over the evaluated predictions
    save_predictions_npz(data, path)
    got = collect([store])
    [u] = got.verification.unverified
    assert (u.variant, u.seed) == ("b", "1") and not got.verification.mismatches
    assert f"{path} changed after its evaluation (predictions.npz has " in u.text()
    # not the truth any more: the row stays as written (the evaluated value), not zero
    row = next(r for r in got.rows if (r.variant, r.seed, r.scenario) == ("b", "1", "all"))
    assert row.metrics["ade"] == true_value(store, "b-s1", "all", "ade") > 0
    res = compare([store], tmp_path / "out", report=False)
    assert res.table.label("b") == "b ?" and "| b ? |" in (tmp_path / "out" / "results.md").read_text()
    assert main(["runs", "verify", str(store)]) == 1
    out = capsys.readouterr().out
    assert "damaged  eval-b-s1: predictions.npz has" in out and f"unverified  {u.text()}" in out
    # the same size, one bit flipped: only the recorded SHA-256 sees it
    flipped = bytearray(original)
    flipped[len(flipped) // 2] ^= 0x01
    path.write_bytes(bytes(flipped))
    [u] = collect([store]).verification.unverified
    assert f"{path} changed after its evaluation (predictions.npz checksum differs, against " in u.text()


def test_an_edited_metrics_json_is_caught(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    (store / "results.csv").unlink()  # the table comes from the runs' metrics.json
    path = store / "stages" / "eval-a-s1" / "metrics.json"
    metrics = json.loads(path.read_text())
    truth = metrics["crowd"]["aoe"]
    metrics["crowd"]["aoe"] = 0.1
    path.write_text(json.dumps(metrics))
    got = collect([store])
    [m] = got.verification.mismatches
    assert m.text() == (f"{path} run a-s1 metric aoe scenario crowd: metrics.json says 0.1, "
                        f"predictions.npz gives {truth:.12g}")
    assert next(r for r in got.rows if (r.variant, r.seed, r.scenario) == ("a", "1", "crowd")).metrics["aoe"] == truth
    assert main(["runs", "verify", str(store)]) == 1
    out = capsys.readouterr().out
    assert "damaged  eval-a-s1: metrics.json has" in out and f"mismatch    {m.text()}" in out


def test_a_results_csv_row_with_no_run_is_unverified(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    with open(store / "results.csv", "a", newline="") as fh:
        csv.writer(fh).writerow(["ghost", 0, "all", 0.1, 0.01, 0.02, 0.0, 12, "ghost-s0"])
    res = compare([store], tmp_path / "out", report=False)
    [u] = res.collected.verification.unverified
    assert u.text() == (f"{store / 'results.csv'}: ghost seed 0: no run folder (run.json) to check it against; "
                        "taken as written, unverified")
    assert res.table.cell("ghost", "all", "ade").mean == 0.01  # kept, but marked
    assert res.table.label("ghost") == "ghost ?" and res.table.label("a") == "a"
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| ghost ? |" in md and "?: unverified" in md and f"? {u.text()}" in md
    assert {r["variant"]: r["verified"] for r in csv_rows(tmp_path / "out" / "results.csv")}["ghost"] == "unverified"
    assert main(["runs", "verify", str(store)]) == 1
    assert f"unverified  {u.text()}" in capsys.readouterr().out


def test_runs_verify_counts_a_metrics_json_that_no_longer_parses_as_damage(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    (store / "stages" / "eval-a-s0" / "metrics.json").write_text('{"all": {"ade": 0.3')
    assert main(["runs", "verify", str(store)]) == 1  # damage (1), not a user's mistake (2)
    out = capsys.readouterr().out
    assert "damaged  eval-a-s0: metrics.json has" in out and "unreadable  " in out and "not valid JSON" in out
