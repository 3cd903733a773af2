import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from fixtures import make_gnm, tiny_overrides
from n2n.cli import main
from n2n.policies.loading import load_experiment
from n2n.errors import UserError
from n2n.runner.plan import plan_stages

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "experiments" / "quickstart.yaml"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_gnm(tmp_path_factory.mktemp("gnm"))


def stage_records(out: Path) -> dict[str, dict]:
    return {p.name: json.loads((p / "stage.json").read_text()) for p in sorted((out / "stages").iterdir()) if p.is_dir()}


def test_run_end_to_end_then_reuse(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "--out", str(tmp_path)]
    assert main(args) == 0
    records = stage_records(tmp_path)
    assert sorted(r["stage"] for r in records.values()) == ["eval", "finetune", "pretrain", "teacher"]
    assert all(r["status"] == "done" for r in records.values())
    run = json.loads((tmp_path / "runs" / "quickstart-s0" / "run.json").read_text())
    assert run["status"] == "done"
    # the artifact alone is enough: config, stage hash and version, loadable with weights_only
    finetune = tmp_path / "stages" / next(n for n in records if n.startswith("finetune"))
    art = torch.load(finetune / "model.pt", weights_only=True)
    assert art["stage"] == "finetune" and art["stage_hash"] in finetune.name and art["n2n_version"]
    assert art["config"]["model"]["fusion"]["name"] == "early"
    assert art["data_info"]["metric_waypoint_spacing"] == 0.5 and art["data_info"]["fps"] == 2.0
    ckpt = torch.load(finetune / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["n2n"]["stage_hash"] == art["stage_hash"] and ckpt["n2n"]["config"] == art["config"]
    metrics = json.loads((tmp_path / "stages" / next(n for n in records if n.startswith("eval")) / "metrics.json").read_text())
    assert metrics["all"]["n"] > 0 and metrics["all"]["ade"] > 0
    capsys.readouterr()
    mtimes = {p: (tmp_path / "stages" / p / "stage.json").stat().st_mtime for p in records}
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.count("reusing") == 4 and "training" not in out
    # a run that reuses every stage still says its frozen encoder has random weights (from the stage records)
    again = json.loads((tmp_path / "runs" / "quickstart-s0" / "run.json").read_text())
    assert run["random_frozen"] == again["random_frozen"] == ["model.vision"]
    assert main([*args, "--name", "reuser"]) == 0
    assert json.loads((tmp_path / "runs" / "reuser" / "run.json").read_text())["random_frozen"] == ["model.vision"]
    capsys.readouterr()
    assert main([*args, "--stages", "eval"]) == 0  # evaluates this pipeline's own Student: nothing new
    out = capsys.readouterr().out
    assert out.count("reusing") == 4 and "training" not in out
    assert mtimes == {p: (tmp_path / "stages" / p / "stage.json").stat().st_mtime for p in records}


def test_stage_hashes_follow_their_dependencies(data):
    base = load_experiment(QUICK, tiny_overrides(data)).cfg
    plans = {p.stage: p.hash for p in plan_stages(base, "fp")}
    student_only = {p.stage: p.hash for p in plan_stages(load_experiment(QUICK, [*tiny_overrides(data), "finetune.lr=0.01"]).cfg, "fp")}
    assert student_only["teacher"] == plans["teacher"] and student_only["pretrain"] == plans["pretrain"]
    assert student_only["finetune"] != plans["finetune"] and student_only["eval"] != plans["eval"]
    no_text = {p.stage: p.hash for p in plan_stages(load_experiment(QUICK, [*tiny_overrides(data), "model.text=null"]).cfg, "fp")}
    assert no_text["teacher"] != plans["teacher"] and no_text["finetune"] != plans["finetune"]
    devices = {p.stage: p.hash for p in plan_stages(load_experiment(QUICK, [*tiny_overrides(data), "trainer.devices=2"]).cfg, "fp")}
    assert devices == plans  # where it runs is not what it computes
    assert {p.stage: p.hash for p in plan_stages(base, "other-data")}["teacher"] != plans["teacher"]


def test_a_revised_stage_gets_a_new_hash_and_so_do_its_downstream(data, monkeypatch):
    import dataclasses

    from n2n.policies import policy_for

    cfg = load_experiment(QUICK, tiny_overrides(data)).cfg
    policy = policy_for(cfg)
    plans = {p.stage: p.hash for p in plan_stages(cfg, "fp", policy)}
    revised = tuple(dataclasses.replace(s, revision=s.revision + 1) if s.name == "pretrain" else s
                    for s in policy.stages)
    monkeypatch.setattr(type(policy), "stages", revised)
    again = {p.stage: p.hash for p in plan_stages(cfg, "fp", policy)}
    assert again["teacher"] == plans["teacher"]  # a stage not revised keeps its stored work
    assert all(again[s] != plans[s] for s in ("pretrain", "finetune", "eval"))


def write_sweep(tmp_path: Path, data: Path, variants: dict, seeds=(0,), launcher=None) -> Path:
    sweep = {"name": "t", "base": str(QUICK), "seeds": list(seeds), "overrides": tiny_overrides(data),
             "variants": variants}
    if launcher:
        sweep["launcher"] = launcher
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    return path


def test_sweep_shares_the_teacher_and_writes_results(data, tmp_path, capsys):
    sweep = write_sweep(tmp_path, data, {"full": [], "frozen": ["finetune.freeze_encoder=true"],
                                         "scratch": ["stages=[finetune,eval]"]})
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--dry-run"]) == 0
    plan = capsys.readouterr().out
    assert "3 runs" in plan and "8 distinct stages (10 stage uses)" in plan and "will train or evaluate: 8" in plan
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    teachers = [p for p in (out / "stages").iterdir() if p.name.startswith("teacher-")]
    assert len(teachers) == 1
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0].startswith("variant,seed,scenario,aoe,ade,fde")
    assert {r.split(",")[0] for r in rows[1:]} == {"full", "frozen", "scratch"}
    assert any(",all," in r for r in rows[1:])
    capsys.readouterr()
    assert main(["sweep", str(sweep), "--out", str(out), "--dry-run"]) == 0
    assert "will train or evaluate: 0" in capsys.readouterr().out


def test_failure_is_isolated_and_retried(data, tmp_path, capsys):
    from n2n.registry import register

    @register("loss", "test_nan_loss", card={"description": "always NaN", "params": {}})
    class NanLoss(torch.nn.Module):
        def forward(self, pred, target):
            return (pred - target).pow(2).mean() * float("nan")

    sweep = write_sweep(tmp_path, data, {"ok": ["stages=[finetune,eval]"],
                                         "bad": ["stages=[finetune,eval]", "loss.name=test_nan_loss"]})
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "bad-s0 failed" in err and "loss became nan" in err
    assert json.loads((out / "runs" / "ok-s0" / "run.json").read_text())["status"] == "done"
    bad = json.loads((out / "runs" / "bad-s0" / "run.json").read_text())
    assert bad["status"] == "failed" and "nan" in bad["error"]
    failed = [r for r in stage_records(out).values() if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["stage"] == "finetune"
    assert main(["sweep", str(sweep), "--out", str(out), "--dry-run"]) == 0
    assert "1 retry after failure" in capsys.readouterr().out


def train_rows(csv_path: Path) -> list[tuple[int, int]]:
    """(epoch, step) of every training row a stage's CSV logger wrote."""
    import csv

    with open(csv_path) as fh:
        return [(int(r["epoch"]), int(r["step"])) for r in csv.DictReader(fh) if r.get("train/loss")]


def test_resume_after_kill(data, tmp_path, capsys):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    epochs = 40  # the kill comes after the first: the second attempt trains the rest
    args = ["run", str(QUICK), *tiny_overrides(data), f"teacher.epochs={epochs}",
            "teacher.patience=null", "--out", str(tmp_path), "--stages", "teacher"]
    proc = subprocess.Popen([sys.executable, "-m", "n2n.cli", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    last = None
    while time.time() < deadline and last is None and proc.poll() is None:
        found = list((tmp_path / "stages").glob("teacher-*/checkpoints/last.ckpt"))
        last = found[0] if found else None
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # as soon as the first checkpoint exists: mid-training
    proc.wait()
    assert last is not None, "no checkpoint appeared"
    folder = last.parent.parent
    assert json.loads((folder / "stage.json").read_text())["status"] == "running"  # not marked finished
    ckpt = torch.load(last, weights_only=True)  # the checkpoint on disk is whole
    capsys.readouterr()
    assert main(args) == 0  # the second attempt in this process: its imports are paid already
    assert f"resuming {folder.name} from checkpoints/last.ckpt (epoch" in capsys.readouterr().out
    assert json.loads((folder / "stage.json").read_text())["status"] == "done"
    # it went on from the checkpoint: the second attempt's curves start at its step and next epoch
    before, after = (train_rows(folder / "logs" / f"attempt{k}" / "metrics.csv") for k in (0, 1))
    assert ckpt["global_step"] > 0 and after[0] == (ckpt["epoch"] + 1, ckpt["global_step"])
    # and it ends where an uninterrupted run ends: every epoch trained once
    per_epoch = sum(1 for epoch, _ in before if epoch == 0)
    done = json.loads((folder / "metrics.json").read_text())
    assert done["steps"] == epochs * per_epoch and after[-1] == (epochs - 1, epochs * per_epoch - 1)


@pytest.mark.slow   # a process-level test (subprocesses, a signal): CI's slow run has it
def test_concurrent_runs_on_one_store_wait_then_reuse(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "teacher.epochs=40", "teacher.patience=null", "--stages", "teacher",
            "--out", str(tmp_path)]
    # warm this process up (imports, Lightning) elsewhere first: then run b reaches the stage at once
    assert main([*args[:-2], "teacher.epochs=1", "--out", str(tmp_path / "warm")]) == 0
    capsys.readouterr()
    first = subprocess.Popen([sys.executable, "-m", "n2n.cli", *args, "--name", "a"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and first.poll() is None and not list((tmp_path / "stages").glob("teacher-*/stage.json")):
        time.sleep(0.05)
    assert first.poll() is None, first.communicate()[1][-2000:]  # run a holds the stage now
    assert main([*args, "--name", "b"]) == 0
    out_b = capsys.readouterr().out
    out_a, err_a = first.communicate(timeout=300)
    assert first.returncode == 0, err_a[-2000:]
    (folder,) = (tmp_path / "stages").glob("teacher-*")
    assert f"training {folder.name}" in out_a
    assert f"waiting for {folder.name}" in out_b and f"reusing {folder.name} (finished by another run)" in out_b
    assert f"training {folder.name}" not in out_b  # b trained nothing itself
    assert json.loads((tmp_path / "runs" / "b" / "run.json").read_text())["status"] == "done"
    assert json.loads((folder / "stage.json").read_text())["status"] == "done"


@pytest.mark.slow   # a process-level test (subprocesses, a signal): CI's slow run has it
def test_sigterm_marks_interrupted_saves_a_checkpoint_and_resumes(data, tmp_path, capsys):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    args = ["run", str(QUICK), *tiny_overrides(data), "teacher.epochs=40",
            "teacher.patience=null", "--out", str(tmp_path), "--stages", "teacher"]
    proc = subprocess.Popen([sys.executable, "-m", "n2n.cli", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    first = None
    while time.time() < deadline and first is None and proc.poll() is None:
        found = list((tmp_path / "stages").glob("teacher-*/checkpoints/last.ckpt"))
        first = found[0] if found else None
        time.sleep(0.05)
    assert first is not None, "no checkpoint appeared"
    step_before = torch.load(first, weights_only=True)["global_step"]
    proc.send_signal(signal.SIGTERM)  # as SLURM does before a kill: mid-training
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]  # stopped as Ctrl+C stops it, not crashed
    assert "SIGTERM" in err and "Traceback" not in err, err[-2000:]
    folder = first.parent.parent
    assert json.loads((folder / "stage.json").read_text())["status"] == "interrupted"
    saved = torch.load(first, weights_only=True)
    assert saved["global_step"] >= step_before and "n2n" in saved  # the checkpoint written at the signal
    capsys.readouterr()
    assert main(args) == 0  # resumed in this process: its imports are paid already
    assert f"resuming {folder.name} from checkpoints/last.ckpt (epoch" in capsys.readouterr().out
    assert json.loads((folder / "stage.json").read_text())["status"] == "done"
    # the interrupted epoch is finished, then validated, by the resumed attempt: every epoch has
    # exactly one validation row across the attempts' CSVs
    import csv

    validated = []
    for path in sorted((folder / "logs").glob("attempt*/metrics.csv")):
        with open(path) as fh:
            validated += [int(r["epoch"]) for r in csv.DictReader(fh) if r.get("val/loss")]
    assert sorted(validated) == list(range(40)), validated


@pytest.mark.slow  # submitit's local executor starts a job process per run
def test_submitit_local_executor(data, tmp_path):
    sweep = write_sweep(tmp_path, data, {"scratch": ["stages=[finetune,eval]", "finetune.epochs=1"]},
                        launcher={"name": "submitit", "cluster": "local", "timeout_min": 10})
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0  # the sweep here, its job in submitit's process
    assert (out / "submitit").is_dir()
    assert json.loads((out / "runs" / "scratch-s0" / "run.json").read_text())["status"] == "done"


def test_wandb_offline_without_a_key(data, tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    monkeypatch.setenv("HOME", str(tmp_path))
    args = ["run", str(QUICK), *tiny_overrides(data), "finetune.epochs=1", "logger.wandb={}",
            "stages=[finetune,eval]", "--out", str(tmp_path / "o")]
    assert main(args) == 0
    runs = list((tmp_path / "o" / "stages").glob("finetune-*/wandb/offline-run-*"))
    assert runs, "no offline wandb run folder"
    # one experiment run on the dashboard: its stages are wandb runs in its group, a job type each
    import wandb
    from test_dashboards import logged_values, wandb_records

    wandb.teardown()  # wandb's service writes the run files out after finish returns
    found = {}
    for path in (tmp_path / "o" / "stages").glob("*/wandb/offline-run-*/run-*.wandb"):
        records = list(wandb_records(path))
        (run,) = [r.run for r in records if r.HasField("run")]
        found[run.job_type] = (run.run_group, logged_values(records))
    assert sorted(found) == ["eval", "finetune"] and {g for g, _ in found.values()} == {"quickstart-s0"}
    assert found["eval"][1]["eval/metrics"]["_type"] == "table-file"
    assert found["eval"][1]["eval/topdown"]["_type"] == "image-file"


def test_bad_sweep_files_exit_2(data, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"base": str(QUICK), "variants": {"a": ["model.fusion.name=eraly"]}}))
    assert main(["sweep", str(bad), "--dry-run"]) == 2
    assert "did you mean 'early'" in capsys.readouterr().err
    bad.write_text(yaml.safe_dump({"base": str(QUICK), "seedz": [0]}))
    assert main(["sweep", str(bad), "--dry-run"]) == 2
    assert "did you mean 'seeds'" in capsys.readouterr().err
    bad.write_text(yaml.safe_dump({"base": "missing.yaml"}))
    assert main(["sweep", str(bad)]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.parametrize("name, problem", [
    ("v" * 300, "300 characters, more than 100"), ("-x", "starts with '-'"), (".hidden", "starts with '.'"),
    ("con", "'con' is a Windows device name"), ("LPT1.txt", "'LPT1' is a Windows device name"),
    ("a/b", "holds '/'"), ("a b", "holds ' '"), ("a..b", "holds '..'"), ("end.", "ends with '.'"),
])
def test_bad_variant_and_run_names_are_refused_at_load_time(data, tmp_path, capsys, name, problem):
    sweep = write_sweep(tmp_path, data, {name: [], "ok": []})
    assert main(["sweep", str(sweep), "--dry-run", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert problem in err and "variant name" in err and "names are 1 to 100 letters" in err
    assert len(err.splitlines()) == 1 and len(err) < 500
    assert main(["run", str(QUICK), *tiny_overrides(data), f"--name={name}", "--dry-run"]) == 2
    assert problem in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_names_the_rule_allows_and_grid_labels_that_keep_it(data, tmp_path):
    from n2n.config.names import check_name
    from n2n.runner.sweep import load_sweep

    for name in ("full", "fusion=grouped,lr=0.1", "a[b]-s0", "console", "com10", "x" * 100, "v1.2"):
        check_name(name)
    sweep = yaml.safe_load(write_sweep(tmp_path, data, {"base": []}).read_text())
    sweep.update(variants=None, grid={"model.projector": [[32, 32]]})
    (tmp_path / "grid.yaml").write_text(yaml.safe_dump(sweep))
    assert [j.run_name for j in load_sweep(tmp_path / "grid.yaml").jobs] == ["projector=[32,32]-s0"]
    sweep["grid"] = {"model.projector": [[32] * 40]}  # a label past the length limit: refused before any run
    (tmp_path / "grid.yaml").write_text(yaml.safe_dump(sweep))
    with pytest.raises(UserError, match="run name of variant 'projector=.*more than 100"):
        load_sweep(tmp_path / "grid.yaml")


def test_a_run_failing_outside_its_stages_is_recorded_and_the_sweep_goes_on(data, tmp_path, monkeypatch, capsys):
    import n2n.runner.pipeline as pipeline

    real = pipeline.atomic_write_text

    def write(path, text):  # the OS refusing one run's folder, as "File name too long" did
        if "bad-s0" in str(path):
            raise OSError(36, "File name too long", str(path))
        return real(path, text)

    monkeypatch.setattr(pipeline, "atomic_write_text", write)
    sweep = write_sweep(tmp_path, data, {"bad": ["stages=[finetune,eval]"], "ok": ["stages=[finetune,eval]"]})
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "n2n: run bad-s0 failed: OSError: [Errno 36] File name too long" in captured.err
    assert json.loads((out / "runs" / "ok-s0" / "run.json").read_text())["status"] == "done"
    assert "ok,0,all" in (out / "results.csv").read_text()


def test_a_stage_that_trains_zero_steps_fails(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "pretrain.batch_size=500", "--stages", "pretrain",
            "--out", str(tmp_path)]
    assert main(args) == 1
    assert "trained 0 steps" in capsys.readouterr().err


def test_dry_run_prints_the_plan_and_trains_nothing(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "--out", str(tmp_path)]
    assert main([*args, "--dry-run"]) == 0
    out = capsys.readouterr().out
    plans = plan_stages(load_experiment(QUICK, tiny_overrides(data)).cfg, _fingerprint(data))
    for p in plans:
        assert p.folder_name in out
    assert out.count(" train") == 3 and "evaluate <- finetune" in out
    assert not (tmp_path / "stages").exists() and not (tmp_path / "runs").exists()
    assert main(["run", str(QUICK), *tiny_overrides(data), "stages=[finetune,eval]", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert main(["run", str(QUICK), *tiny_overrides(data), "stages=[finetune,eval]", "--out", str(tmp_path),
                 "--dry-run"]) == 0
    assert capsys.readouterr().out.count("reuse (finished)") == 2


def test_dry_run_on_data_not_yet_generated_generates_nothing(tmp_path, monkeypatch, capsys):
    import n2n.sim.synth as synth

    monkeypatch.setattr(synth, "synthesize", lambda *a, **k: pytest.fail("a dry run generated the dataset"))
    target = tmp_path / "synthetic"
    data = ["data.name=synthetic", f"data.root={target}", "data.episodes_per_scenario=50"]
    assert main(["run", str(QUICK), *data, "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"data: dataset synthetic is not generated yet ({target}); a run generates it first" in out
    assert out.count(" train") == 3 and "provisional" in out
    sweep = write_sweep(tmp_path, tmp_path, {"a": [], "b": ["finetune.lr=0.01"]})
    raw = yaml.safe_load(sweep.read_text())
    raw["overrides"] = data
    sweep.write_text(yaml.safe_dump(raw))
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("not generated yet") == 1 and "2 runs, 6 distinct stages (8 stage uses)" in out
    assert not target.exists() and not (tmp_path / "out").exists()
    other = main(["run", str(QUICK), *data[:2], "data.episodes_per_scenario=51", "--dry-run", "--out", str(tmp_path)])
    assert other == 0 and capsys.readouterr().out.split("\n")[2:] != out.split("\n")[2:]   # params move the hashes


def _fingerprint(root: Path) -> str:
    from n2n.runner.eval_stage import build_dataset

    return build_dataset(load_experiment(QUICK, tiny_overrides(root)).cfg).fingerprint()


def test_a_damaged_artifact_is_found_by_verify_and_retrained(data, tmp_path, capsys):
    args = ["run", str(QUICK), *tiny_overrides(data), "stages=[finetune,eval]", "--out", str(tmp_path)]
    assert main(args) == 0
    capsys.readouterr()
    assert main(["runs", "verify", str(tmp_path)]) == 0
    # the eval stage recorded its predictions' checksum; metrics.json is what they give
    assert re.search(r"\n[1-9]\d* values in results.csv and metrics.json checked against predictions.npz: 0 differ, "
                     r"0 run\(s\) unverified", capsys.readouterr().out)
    finetune = next((tmp_path / "stages").glob("finetune-*"))
    record = json.loads((finetune / "stage.json").read_text())
    assert record["artifacts"]["model.pt"]["size"] == (finetune / "model.pt").stat().st_size
    blob = (finetune / "model.pt").read_bytes()
    (finetune / "model.pt").write_bytes(blob[: len(blob) // 2])  # a truncated copy on a shared file system
    capsys.readouterr()
    assert main(["runs", "verify", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert f"damaged  {finetune.name}: model.pt has {len(blob) // 2} bytes" in out
    assert main(["eval", str(finetune), "--out", str(tmp_path / "eval")]) == 2  # a corrupt checkpoint: one short line
    err = capsys.readouterr().err
    assert "not a loadable checkpoint: the file is truncated or corrupt" in err and "Traceback" not in err
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"retraining {finetune.name}: its artifact was damaged after it finished (model.pt has" in out
    assert main(["runs", "verify", str(tmp_path)]) == 0
    assert main(["runs", "verify", str(tmp_path / "nowhere")]) == 2


@pytest.mark.parametrize("name", ["model.pt", "metrics.json", "predictions.npz"])
def test_a_same_size_flipped_byte_is_caught_by_the_checksum(data, tmp_path, capsys, name):
    """The size check cannot see this damage: only comparing the recorded SHA-256 does."""
    args = ["run", str(QUICK), *tiny_overrides(data), "stages=[finetune,eval]", "--out", str(tmp_path)]
    assert main(args) == 0
    folder = next((tmp_path / "stages").glob(("eval-*" if name == "predictions.npz" else "finetune-*")))
    blob = bytearray((folder / name).read_bytes())
    blob[len(blob) // 2] ^= 0x01
    (folder / name).write_bytes(bytes(blob))
    capsys.readouterr()
    assert main(["runs", "verify", str(tmp_path)]) == 1
    assert f"damaged  {folder.name}: {name} checksum differs" in capsys.readouterr().out
    assert main(args) == 0
    assert f"retraining {folder.name}: its artifact was damaged after it finished ({name} checksum differs)" \
        in capsys.readouterr().out
    assert main(["runs", "verify", str(tmp_path)]) == 0


def test_lightning_checkpoints_load_like_model_files(data, tmp_path, capsys):
    from n2n.policies import load_policy

    assert main(["run", str(QUICK), *tiny_overrides(data), "stages=[finetune,eval]", "--out", str(tmp_path)]) == 0
    finetune = next((tmp_path / "stages").glob("finetune-*"))
    from_ckpt = load_policy(finetune / "checkpoints" / "last.ckpt")
    from_pt = load_policy(finetune / "model.pt")
    assert from_ckpt.artifact.stage == "finetune" and from_ckpt.artifact.data_info == from_pt.artifact.data_info
    for k, v in from_pt.net.state_dict().items():
        torch.testing.assert_close(from_ckpt.net.state_dict()[k], v)  # the last epoch's weights are the artifact's
    capsys.readouterr()
    assert main(["eval", str(finetune / "checkpoints" / "last.ckpt"), "--out", str(tmp_path / "eval")]) == 0
    assert "ade" in capsys.readouterr().out and (tmp_path / "eval" / "metrics.json").is_file()


@pytest.mark.slow   # a process-level test (subprocesses, a signal): CI's slow run has it
def test_parallel_cpu_workers_share_stages_and_split_the_cores(data, tmp_path, monkeypatch, capsys):
    """launcher.parallel on CPU: one persistent worker per slot, each with cores/parallel threads,
    serving runs in turn (imports paid once a slot); one lock per stage; progress on the console."""
    from n2n.runner.launchers import LocalLauncher
    from n2n.runner.sweep import load_sweep

    monkeypatch.setattr("n2n.runner.launchers.visible_gpus", lambda: [])
    # two cores for the real workers: one thread each (two each spin-wait beside the test's own
    # process on a 2-core machine); the split of four cores is checked below
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    variants = {name: ["stages=[finetune,eval]", f"finetune.lr={lr}"]
                for name, lr in (("a", 0.001), ("b", 0.002), ("c", 0.003))}
    sweep = write_sweep(tmp_path, data, variants, launcher={"name": "local", "parallel": 2})
    out = tmp_path / "out"
    results = LocalLauncher(parallel=2).launch(load_sweep(sweep, out=out).jobs)
    assert [r["run"] for r in results] == ["a-s0", "b-s0", "c-s0"] and {r["status"] for r in results} == {"done"}
    assert len({r["worker"] for r in results}) == 2   # three runs, two worker processes
    console = capsys.readouterr().out
    assert "started c-s0 (log: " in console and "[3/3] " in console
    logs = sorted((out / "runs").glob("*.log"))
    assert [p.name for p in logs] == ["a-s0.log", "b-s0.log", "c-s0.log"]  # each run's output in its own file
    for log in logs:
        assert "training finetune-" in log.read_text() and '"status"' not in log.read_text()
    for name in ("a-s0", "b-s0", "c-s0"):
        assert json.loads((out / "runs" / name / "run.json").read_text())["status"] == "done"
    assert len(list((out / "stages").glob("finetune-*"))) == 3
    from n2n.runner.launchers import LocalLauncher
    from n2n.runner.jobs import RunJob

    seen = []
    monkeypatch.setattr("os.cpu_count", lambda: 4)
    monkeypatch.setattr(LocalLauncher, "_parallel", lambda self, jobs, slots: seen.append(slots) or [])
    LocalLauncher(parallel=2).launch([RunJob("x", "x", 0, None, [], str(out))])
    assert seen == [[{"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}] * 2]


def test_a_crashed_worker_fails_its_run_and_a_fresh_one_serves_the_next(tmp_path, monkeypatch, capsys):
    from n2n.runner.jobs import RunJob
    from n2n.runner.launchers import LocalLauncher

    fake = tmp_path / "python"   # a worker that takes its first job and dies
    fake.write_text("#!/bin/sh\nread line\necho started >> \"$0.count\"\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setattr("n2n.runner.launchers.sys.executable", str(fake))
    monkeypatch.setattr("n2n.runner.launchers.visible_gpus", lambda: [])
    jobs = [RunJob(f"r{i}", "r", 0, None, [], str(tmp_path / "out")) for i in range(3)]
    results = LocalLauncher(parallel=2).launch(jobs)
    assert [r["status"] for r in results] == ["failed"] * 3
    assert all(r["error"].startswith("worker exited with code 3 (see ") for r in results)
    assert (tmp_path / "python.count").read_text().count("started") == 3   # a new worker per crash
    assert "[3/3] " in capsys.readouterr().out


def fake_gpu_worker(tmp_path: Path) -> Path:
    """A stand-in for ``python -m n2n.runner.jobs --serve`` that records the GPU and threads it was
    given, holds each run a moment (so every slot takes one) and reports it done."""
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\nwhile read line; do\n  echo \"$CUDA_VISIBLE_DEVICES $$ $OMP_NUM_THREADS\" >> \"$0.seen\"\n"
                    "  sleep 0.5\n  echo '{\"run\": \"r\", \"status\": \"done\"}'\ndone\n")
    fake.chmod(0o755)
    return fake


@pytest.mark.parametrize("visible, parallel, devices", [
    ("0,1,2,3", None, ["0", "1", "2", "3"]),       # one worker per visible GPU
    ("0,1,2,3", 2, ["0", "1"]),                    # parallel caps them
    ("3,5,7", 8, ["3", "5", "7"]),                 # and cannot exceed them; the ids are the visible ones
    ("GPU-a1,GPU-b2", None, ["GPU-a1", "GPU-b2"]),  # UUIDs, as nvidia-smi -L lists them
])
def test_local_launcher_gives_each_worker_its_own_gpu(visible, parallel, devices, tmp_path, monkeypatch, capsys):
    from n2n.runner.jobs import RunJob
    from n2n.runner.launchers import LocalLauncher

    fake = fake_gpu_worker(tmp_path)
    monkeypatch.setattr("n2n.runner.launchers.sys.executable", str(fake))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", visible)
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    jobs = [RunJob(f"r{i}", "r", 0, None, [], str(tmp_path / "out")) for i in range(len(devices))]
    results = LocalLauncher(parallel=parallel).launch(jobs)
    assert [r["status"] for r in results] == ["done"] * len(devices)
    seen = [line.split() for line in (tmp_path / "python.seen").read_text().splitlines()]
    assert sorted(gpu for gpu, _, _ in seen) == sorted(devices)        # k workers, k distinct GPUs
    assert len({pid for _, pid, _ in seen}) == len(devices)             # each its own process
    assert {threads for _, _, threads in seen} == {str(16 // len(devices))}  # the cores shared out


def test_visible_gpus_reads_cuda_visible_devices_as_cuda_does(monkeypatch):
    from n2n.runner.launchers import LocalLauncher, visible_gpus

    for env, want in (("0,1", ["0", "1"]), ("", []), ("-1", []), ("2,-1,3", ["2"]), (" 4 , 6 ", ["4", "6"])):
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", env)
        assert visible_gpus() == want, env
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    monkeypatch.setattr("torch.cuda.device_count", lambda: 3)
    assert visible_gpus() == ["0", "1", "2"]
    # one GPU, or parallel 1: the runs go in this process, one after another, no workers
    ran = []
    monkeypatch.setattr("n2n.runner.launchers.execute_job", lambda job, forced: ran.append(job) or {"status": "done"})
    monkeypatch.setattr(LocalLauncher, "_parallel", lambda *a: pytest.fail("no workers for one slot"))
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "5")
    assert LocalLauncher().launch(["a", "b"]) == [{"status": "done"}] * 2
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    assert LocalLauncher(parallel=1).launch(["c"]) == [{"status": "done"}] and ran == ["a", "b", "c"]


def test_local_gpu_workers_refuse_runs_asking_for_several_devices(tmp_path, monkeypatch, capsys):
    """Each GPU worker sees one GPU (and Lightning's DDP launcher cannot re-run a worker): a sweep
    whose runs ask for trainer.devices=8 stops before starting any, in one line saying what to do."""
    from n2n.runner.jobs import RunJob
    from n2n.runner.launchers import LocalLauncher, requested_devices

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")
    monkeypatch.setattr(LocalLauncher, "_parallel", lambda *a: pytest.fail("no worker may start"))
    jobs = [RunJob("one", "one", 0, str(QUICK), [], str(tmp_path)),
            RunJob("ddp", "ddp", 0, str(QUICK), ["trainer.devices=8", "trainer.strategy=ddp"], str(tmp_path))]
    from n2n.errors import UserError

    with pytest.raises(UserError, match=r"launcher local: ddp \(8\) ask\(s\) for several trainer.devices, but each "
                                         r"local worker gets one of the 2 visible GPUs; add trainer.devices=1"):
        LocalLauncher().launch(jobs)
    assert [requested_devices({"devices": d}) for d in (1, 4, "auto", -1, [0, 1], "0,1", "2", None)] == \
        [1, 4, 1, 1, 2, 2, 2, 1]
