"""`n2n compare`: mean +- std over seeds, the best of each column, the files and the HTML report."""
import csv
import json
import re

import numpy as np
import pytest

from n2n.analysis.compare import (build_table, collect, compare, markdown_table, read_results_csv,
                                  results_csv_rows, terminal_tables)
from n2n.analysis.evaluate import evaluate
from n2n.cli import main
from n2n.errors import UserError
from n2n.models.build import build_student

try:
    from test_evaluate import dataset_of, make_dataset, save_run, tiny_cfg
except ImportError:
    from tests.test_evaluate import dataset_of, make_dataset, save_run, tiny_cfg

# variant -> scenario -> metric -> per-seed values
RESULTS = {
    "n2n": {"crowd": {"aoe": [0.1, 0.2, 0.3], "ade": [0.2, 0.2, 0.2], "fde": [0.5, 0.6, 0.7]},
            "all": {"aoe": [0.2, 0.2, 0.2], "ade": [0.3, 0.4, 0.5], "fde": [0.6, 0.6, 0.6]}},
    "no_text": {"crowd": {"aoe": [0.3, 0.3, 0.3], "ade": [0.1, 0.1, 0.1], "fde": [0.9, 0.9, 0.9]},
                "all": {"aoe": [0.1, 0.1, 0.1], "ade": [0.6, 0.6, 0.6], "fde": [0.4, 0.5, 0.6]}},
}


def write_results(folder):
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["variant", "seed", "scenario", "aoe", "ade", "fde", "collision", "n"])
        for variant, scens in RESULTS.items():
            for scen, m in scens.items():
                for seed in range(3):
                    w.writerow([variant, seed, scen, m["aoe"][seed], m["ade"][seed], m["fde"][seed], 0.1 * seed,
                                10 if scen == "crowd" else 30])
    return folder


def test_mean_std_and_best(tmp_path):
    table = build_table(read_results_csv(write_results(tmp_path) / "results.csv"))
    assert table.variants == ["n2n", "no_text"] and table.scenarios == ["crowd", "all"]
    cell = table.cell("n2n", "crowd", "aoe")
    assert cell.mean == pytest.approx(0.2) and cell.std == pytest.approx(0.1) and cell.seeds == 3 and cell.n == 30
    assert table.cell("no_text", "all", "fde").std == pytest.approx(0.1)
    # seed means alone support no interval (they omit the test set's variance) and so no best
    assert table.best == set() and cell.interval is None
    assert table.separation[("crowd", "aoe")].lowest == "n2n" and not table.separation[("crowd", "aoe")].separated
    md = markdown_table(table).splitlines()
    assert md[0].startswith("| Method | crowd ↓AOE | crowd ↓ADE")  # one name per scenario: its id
    n2n_row = next(line for line in md if line.startswith("| n2n "))
    cells = [c.strip() for c in n2n_row.strip("|").split("|")]
    assert cells[1] == "0.200 ± 0.100" and cells[2] == "0.200 ± 0.000" and cells[5] == "0.400 ± 0.100"
    term = terminal_tables(table, ["aoe"])
    assert re.search(r"n2n\s+0\.200 ± 0\.100 ", term) and "•" not in term


def _units(names, means, counts=None):
    from n2n.analysis.table import UnitValues

    return UnitValues(np.asarray(names), np.asarray(means, dtype=float),
                      np.asarray(counts if counts is not None else [10] * len(names)))


def test_best_only_where_separated_from_every_other_variant():
    """Three trajectories, two seeds. a is lowest everywhere; b trails it by 0.2 on every
    trajectory and seed up to a little noise (separated), c by 0.01 with noise of 0.05 (not)."""
    from n2n.analysis.table import ResultRow

    base = np.array([0.3, 0.5, 0.9])
    jitter = {"0": np.array([1.0, -1.0, 0.4]), "1": np.array([-0.8, 1.2, -0.6])}
    offsets = {"a": 0.0, "b": 0.2, "c": 0.01}
    noise = {"a": 0.0, "b": 0.001, "c": 0.05}
    rows, units = [], {}
    for v, off in offsets.items():
        for seed in ("0", "1"):
            z = base + off + noise[v] * jitter[seed]
            units[(v, seed, "all", "ade")] = _units(["t0", "t1", "t2"], z)
            rows.append(ResultRow(v, seed, "all", {"ade": float(z.mean())}, 30, ""))
    table = build_table(rows, ("ade",), units=units)
    sep = table.separation[("all", "ade")]
    assert sep.lowest == "a" and not sep.separated and sep.runner_up == "c" and table.best == set()
    assert sep.pair.interval.excludes(0.0) is False
    only_ab = build_table([r for r in rows if r.variant != "c"], ("ade",), units=units)
    assert only_ab.best == {("a", "all", "ade")} and only_ab.separation[("all", "ade")].separated
    # the cells' intervals come from the trajectories: a's two seeds agree exactly, yet its
    # interval is wide, since three trajectories are a small test set
    a = only_ab.cell("a", "all", "ade")
    assert a.std == pytest.approx(0.0) and a.ci_high - a.ci_low > 0.5


def test_paired_differences_against_a_reference_by_hand(tmp_path):
    """Hand-made table: per seed, b - a = (0.1, 0.3, 0.2) -> mean 0.2, std 0.1, 95% CI
    0.2 +- 4.302653 * 0.1 / sqrt(3) = [-0.0484, 0.4484] (includes zero); c - a = (-0.10, -0.12,
    -0.11) -> mean -0.11, std 0.01, CI [-0.1348, -0.0852] (excludes zero). Seeds are matched by
    name: c's extra seed 9 has no partner and is left out."""
    from n2n.analysis.table import ResultRow

    a = {"0": 1.0, "1": 2.0, "2": 3.0}
    b = {"0": 1.1, "1": 2.3, "2": 3.2}
    c = {"0": 0.9, "1": 1.88, "2": 2.89, "9": 100.0}
    rows = [ResultRow(v, seed, "all", {"ade": x}, 10, "") for v, vals in (("b", b), ("a", a), ("c", c))
            for seed, x in vals.items()]
    table = build_table(rows, ("ade",), reference="a")
    pb, pc = table.pair("b", "all", "ade"), table.pair("c", "all", "ade")
    assert pb.seeds == ["0", "1", "2"] and pc.seeds == ["0", "1", "2"]
    assert pb.mean == pytest.approx(0.2) and pb.std == pytest.approx(0.1)
    assert pc.mean == pytest.approx(-0.11) and pc.std == pytest.approx(0.01)
    # without per-trajectory values no interval: a t-interval over three seeds would claim
    # [-0.135, -0.085] for c while ignoring the shared test set's variance
    assert pb.interval is None and pb.excludes_zero is None and pb.seeds_needed is None
    assert ("a", "all", "ade") not in table.paired
    assert pc.text() == "-0.110 (3 seeds, no interval)"
    # the same figures in every report
    folder = tmp_path / "sweep"
    folder.mkdir()
    with open(folder / "results.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["variant", "seed", "scenario", "aoe", "ade", "fde", "collision", "n"])
        for r in rows:
            w.writerow([r.variant, r.seed, r.scenario, 0.1, r.metrics["ade"], 0.2, 0.0, 10])
    res = compare([folder], tmp_path / "out", reference="a", report=True)
    md = (tmp_path / "out" / "results.md").read_text()
    assert "Paired differences against a" in md and "-0.110 (3 seeds, no interval)" in md
    assert "Two seeds" not in md  # three and four seeds: no two-seed caveat
    paired_rows = list(csv.DictReader(open(tmp_path / "out" / "paired.csv")))
    row = next(r for r in paired_rows if r["variant"] == "c" and r["metric"] == "ade")
    assert float(row["diff_mean"]) == pytest.approx(-0.11) and row["excludes_zero"] == "" and row["seeds"] == "3"
    assert row["ci95_low"] == "" and row["seeds_to_resolve"] == ""
    html = (tmp_path / "out" / "report.html").read_text()
    assert "-0.110 (3 seeds, no interval)" in html and "Paired differences against a" in html
    agg = next(r for r in csv.DictReader(open(tmp_path / "out" / "results.csv"))
               if r["variant"] == "b" and r["scenario"] == "all")
    assert agg["ade_ci95_low"] == "" and res.table.cell("b", "all", "ade").ci_low is None
    with pytest.raises(UserError, match="--reference nope: no such variant"):
        compare([folder], tmp_path / "out2", reference="nope")
    assert main(["compare", str(folder), "--out", str(tmp_path / "out3"), "--no-report", "--reference", "zzz"]) == 2


def test_single_seed_shows_the_mean_only(tmp_path):
    rows = read_results_csv(write_results(tmp_path) / "results.csv")
    table = build_table([r for r in rows if r.seed == "0"])
    assert table.cell("n2n", "crowd", "aoe").text() == "0.100"


def _run_folder(root, name, variant, seed, metrics, logs=True, random_frozen=None):
    run = root / name
    (run / "eval").mkdir(parents=True)
    rec = {"name": name, "variant": variant, "seed": seed, "stages": {"finetune": "finetune", "eval": "eval"}}
    if random_frozen is not None:
        rec["random_frozen"] = random_frozen
    (run / "run.json").write_text(json.dumps(rec))
    (run / "eval" / "metrics.json").write_text(json.dumps(metrics))
    (run / "finetune").mkdir()  # a finished stage's training record (without one the run's convergence is unknown)
    (run / "finetune" / "metrics.json").write_text(json.dumps({"training": {
        "steps": 6, "samples": 96, "seconds": 1.0, "train_gflop": 0.1, "stopped": "plateau", "converged": True,
        "curve": [{"epoch": 1, "step": 2, "samples": 32, "value": 0.5}, {"epoch": 2, "step": 4, "samples": 64,
                                                                         "value": 0.25}]}}))
    if logs:
        d = run / "finetune" / "logs" / "version_0"
        d.mkdir(parents=True)
        with open(d / "metrics.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["epoch", "step", "train/loss", "val/loss", "val/ade"])
            for e in range(3):
                w.writerow([e, e * 2, 1.0 / (e + 1), "", ""])
                w.writerow([e, e * 2 + 1, 0.9 / (e + 1), 1.1 / (e + 1), 0.5 / (e + 1)])
    return run


def _metrics(ade):
    return {"all": {"ade": ade, "fde": 2 * ade, "aoe": 0.1, "collision": 0.0, "n": 20},
            "crowd": {"ade": ade, "fde": 2 * ade, "aoe": 0.2, "collision": 0.0, "n": 5},
            "_conventions": {"aoe": "radians, mean over waypoints, min_gt_norm=0", "units": "metres"}}


def test_run_folders_files_and_report(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    for seed, ade in enumerate((0.3, 0.5)):
        _run_folder(sweep, f"n2n_s{seed}", "n2n", seed, _metrics(ade))
    _run_folder(sweep, "gnm_s0", "gnm", 0, _metrics(0.9), logs=False)
    out = tmp_path / "report"
    assert main(["compare", str(sweep), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    # the terminal: the headline table (scenario 'all', mean ± std), its marks, where the files are
    # no predictions: no interval, so no best; the lowest is named as not separated; the rows are
    # unverified (no predictions.npz), marked ?, one line each
    assert re.search(r"n2n \?\s+0\.100 ± 0\.000 \s+0\.400 ± 0\.141 ", printed), printed
    assert "? " + str(sweep / "n2n_s1" / "eval" / "metrics.json") + ": n2n seed 1: run n2n_s1 has no predictions.npz" \
        in printed
    assert "•: the lowest mean of its column, separated from every other variant" in printed
    assert "ADE: lowest n2n, not separated from gnm (no interval" in printed and f"wrote to {out}: results.md" in printed
    assert "crowd" not in printed and "[0.300, 0.500]" not in printed  # per-scenario tables, intervals: files only
    assert len(printed.splitlines()) <= 21  # the table, its separation line, 3 marks, 3 unverified runs, 3 file lines, 5 notes, a count
    for name in ("results.md", "results.csv", "ade_fde.png", "curves.png", "report.html"):
        assert (out / name).is_file(), name
    md = (out / "results.md").read_text()
    # two seeds and no per-sample predictions: no interval (seeds alone omit the test set's variance)
    assert "| 0.400 ± 0.141 |" in md and "radians" in md and "seeds crossed with test trajectories" in md
    assert "min_gt_norm=0" in md and "bold: the lowest mean of its column, separated" in md
    assert "## Not separated" in md and "- all ADE: lowest n2n, not separated from gnm" in md
    assert "Two seeds (n2n): a seed term with one degree of freedom" in md  # gnm has one seed: no caveat for it
    agg = list(csv.DictReader(open(out / "results.csv")))
    row = next(r for r in agg if r["variant"] == "n2n" and r["scenario"] == "all")
    assert float(row["ade_mean"]) == pytest.approx(0.4) and float(row["ade_std"]) == pytest.approx(np.std([0.3, 0.5], ddof=1))
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 2
    assert not re.search(r'src="(?!data:)', html)  # self-contained
    assert "skipped" in html  # no checkpoints: no attention grid, and it says so


def test_rows_of_runs_with_random_frozen_encoders_are_marked(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    _run_folder(sweep, "paper_s0", "paper", 0, _metrics(0.3), logs=False, random_frozen=["teacher.vision", "teacher.text"])
    _run_folder(sweep, "ok_s0", "ok", 0, _metrics(0.4), logs=False, random_frozen=[])
    out = tmp_path / "report"
    assert main(["compare", str(sweep), "--out", str(out), "--no-report"]) == 0
    printed = capsys.readouterr().out
    assert "paper †" in printed and "ok †" not in printed
    assert "† paper: frozen encoder(s) with random weights" in printed and "teacher.vision, teacher.text" in printed
    md = (out / "results.md").read_text()
    assert "| paper †? |" in md and "| ok ? |" in md  # ?: no predictions.npz to verify them
    agg = {r["variant"]: r for r in csv.DictReader(open(out / "results.csv"))}
    assert agg["paper"]["random_frozen"] == "paper_s0: teacher.vision, teacher.text" and agg["ok"]["random_frozen"] == ""


def test_results_csv_and_runs_are_not_counted_twice(tmp_path):
    sweep = write_results(tmp_path / "sweep")
    _run_folder(sweep, "n2n_s0", "n2n", 0, _metrics(5.0), logs=False)   # already in results.csv
    _run_folder(sweep, "extra_s0", "extra", 0, _metrics(0.1), logs=False)
    got = collect([sweep])
    assert sorted({r.variant for r in got.rows}) == ["extra", "n2n", "no_text"]
    assert all(r.metrics["ade"] != 5.0 for r in got.rows)
    with pytest.raises(UserError, match="replace"):
        compare([sweep], sweep)
    with pytest.raises(UserError, match="no results.csv"):
        collect([tmp_path / "sweep" / "extra_s0" / "eval"])
    assert main(["compare", str(tmp_path / "missing")]) == 2
    rows = results_csv_rows(_metrics(0.2), "n2n", 3)
    assert {r["scenario"] for r in rows} == {"all", "crowd"} and rows[0]["seed"] == "3"


def test_report_with_checkpoints_embeds_trajectories_and_attention(tmp_path):
    data = make_dataset(tmp_path / "data")
    cfg = tiny_cfg(data)
    sweep = tmp_path / "sweep"
    for variant in ("n2n", "baseline"):
        student = build_student(cfg)
        run = save_run(sweep / variant, cfg, student, name=variant, variant=variant)
        save_pred = run / "eval" / "predictions.npz" if variant == "n2n" else None
        evaluate(student, cfg, dataset_of(cfg), metrics_path=run / "eval" / "metrics.json",
                 save_predictions=save_pred)
    res = compare([sweep], tmp_path / "out", attention_samples=1, topdown_samples=2, device="cpu")
    html = res.files["report.html"].read_text()
    assert "Trajectories (top-down)" in html and "Attention maps" in html
    assert html.count("data:image/png;base64,") >= 3
    assert not any("skipped" in n for n in res.notes), res.notes
    # the figures are files too (compare --wandb logs them); the attention grid is wide enough to read
    import struct

    width, height = struct.unpack(">II", res.files["attention.png"].read_bytes()[16:24])
    assert width >= 960 and height > width / 4, (width, height)
    assert res.files["topdown.png"].is_file()


def test_compare_wandb_logs_table1_and_the_report_offline(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    sweep = tmp_path / "sweep"
    for seed, ade in enumerate((0.3, 0.5)):
        _run_folder(sweep, f"n2n_s{seed}", "n2n", seed, _metrics(ade), logs=False)
    out = tmp_path / "report"
    assert main(["compare", str(sweep), "--out", str(out), "--no-report", "--wandb"]) == 0
    assert "logged Table 1, its plots and the report to wandb" in capsys.readouterr().out
    (run,) = (out / "wandb").glob("offline-run-*")
    (table,) = run.glob("files/media/table/table1_*.table.json")
    logged = json.loads(table.read_text())
    assert logged["columns"][:2] == ["variant", "scenario"]
    row = next(r for r in logged["data"] if r[:2] == ["n2n", "all"])
    assert row[logged["columns"].index("ade_mean")] == pytest.approx(0.4)
    (bars,) = run.glob("files/media/images/report/ade_fde_*.png")  # the report's plots as images
    assert bars.read_bytes()[:4] == b"\x89PNG"
    import wandb

    wandb.teardown()  # wandb's service writes the run file out after finish returns (as at exit)
    data = next(run.glob("run-*.wandb")).read_bytes()  # the artifact's record, for `wandb sync`
    assert b"compare-report" in data and b"results.md" in data
