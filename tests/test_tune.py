"""``n2n tune``: studies on the tiny data, resumed, shared by two processes, pruned, and bad input."""
import csv
import json
import socket
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
import yaml

from fixtures import make_gnm, tiny_overrides
from n2n.cli import main
from n2n.config import load_experiment
from n2n.runner.pipeline import stage_status

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "experiments" / "quickstart.yaml"
LR = {"finetune.lr": {"type": "float", "low": 1.0e-4, "high": 1.0e-2, "log": True}}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_gnm(tmp_path_factory.mktemp("gnm"))


def space_file(tmp_path: Path, space: dict) -> Path:
    path = tmp_path / "space.yaml"
    path.write_text(yaml.safe_dump(space))
    return path


def student_only(data: Path) -> list[str]:
    """The Student from scratch, 2 epochs: a trial in about a second."""
    return [*tiny_overrides(data), "stages=[finetune,eval]"]


def tune_args(data: Path, tmp_path: Path, out: Path, trials: int, *extra: str, space: dict = LR,
              overrides: list[str] | None = None, pruner: str = "none") -> list[str]:
    """Without pruning unless asked: on 2 epochs the median pruner stops most trials."""
    return ["tune", str(QUICK), *(overrides if overrides is not None else student_only(data)),
            "--space", str(space_file(tmp_path, space)), "--trials", str(trials), "--out", str(out),
            "--pruner", pruner, *extra]


def study_of(out: Path, name: str = "quickstart") -> optuna.Study:
    return optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'study.db'}")


def test_a_four_trial_study_shares_stages_writes_its_table_and_best_yaml(data, tmp_path, capsys):
    out = tmp_path / "out"
    # the whole pipeline, tuning the Student's lr: one Teacher and one pretraining for every trial
    args = tune_args(data, tmp_path, out, 4, overrides=tiny_overrides(data))
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| number | state | value | finetune.lr |" in printed
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert list(rows[0])[:4] == ["number", "state", "value", "params_finetune.lr"]
    assert [r["state"] for r in rows] == ["COMPLETE"] * 4 and len({r["params_finetune.lr"] for r in rows}) == 4
    assert all(1e-4 <= float(r["params_finetune.lr"]) <= 1e-2 and float(r["value"]) > 0 for r in rows)
    stages = sorted(p.name.split("-")[0] for p in (out / "stages").iterdir() if p.is_dir())
    assert stages.count("teacher") == 1 and stages.count("pretrain") == 1 and stages.count("finetune") == 4
    assert "| 3 | COMPLETE |" in (out / "trials.md").read_text()
    for png in ("history.png", "importance.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    # each trial is an ordinary run; its objective is the final stage's last validation ADE
    study = study_of(out)
    best = study.best_trial
    run = json.loads((out / "runs" / best.user_attrs["run"] / "run.json").read_text())
    finetune = json.loads((out / "runs" / best.user_attrs["run"] / run["stages"]["finetune"] / "metrics.json").read_text())
    assert run["status"] == "done" and finetune["val/ade"] == pytest.approx(best.value)
    # best.yaml extends the experiment and resolves to the best trial's config hash
    best_yaml = yaml.safe_load((out / "best.yaml").read_text())
    assert best_yaml["finetune"]["lr"] == best.params["finetune.lr"] and "extends" in best_yaml
    assert load_experiment(out / "best.yaml").hash == best.user_attrs["config_hash"]
    assert main(["run", str(out / "best.yaml"), "--out", str(out), "--dry-run"]) == 0
    plan = capsys.readouterr().out
    assert plan.count("reuse (finished)") == 4 and run["stages"]["finetune"].split("/")[-1] in plan


def test_a_failed_trial_is_recorded_with_its_reason_and_the_study_goes_on(data, tmp_path, capsys):
    from n2n.runner.tune import TuneSpec, prepare, storage_url
    from n2n.runner.tune_space import parse_space

    out = tmp_path / "out"
    space = {"pretrain.batch_size": {"type": "categorical", "choices": [16, 500]}}
    overrides = [*tiny_overrides(data), "stages=[pretrain,finetune,eval]"]
    spec = TuneSpec(experiment=str(QUICK), overrides=overrides, space=parse_space(space, "space"),
                    trials=2, out=str(out), storage=storage_url(out, None), study="quickstart")
    out.mkdir()
    study = prepare(spec)
    study.enqueue_trial({"pretrain.batch_size": 500})  # more than the training split: 0 steps
    study.enqueue_trial({"pretrain.batch_size": 16})
    assert main(tune_args(data, tmp_path, out, 2, space=space, overrides=overrides)) == 0
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert [r["state"] for r in rows] == ["FAIL", "COMPLETE"]
    assert "trained 0 steps" in rows[0]["error"] and "\n" not in rows[0]["error"]
    assert "trial 0 failed: " in capsys.readouterr().out


def test_a_killed_study_resumes_and_retries_the_interrupted_trial(data, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(tune_args(data, tmp_path, out, 2)) == 0
    # the kill: a trial left RUNNING in the database by a process that is gone
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    study = study_of(out)
    trial = study.ask()
    lr = trial.suggest_float("finetune.lr", 1e-4, 1e-2, log=True)
    trial.set_user_attr("owner", {"host": socket.gethostname(), "pid": gone.pid})
    capsys.readouterr()
    assert main(tune_args(data, tmp_path, out, 4)) == 0
    assert "trial 2 was interrupted: queued again" in capsys.readouterr().out
    trials = study_of(out).get_trials()
    states = [t.state.name for t in trials]
    assert states == ["COMPLETE", "COMPLETE", "FAIL", "COMPLETE", "COMPLETE"]  # 4 counted, exactly
    assert trials[2].user_attrs["interrupted"].startswith("its process")
    assert trials[3].user_attrs["retry_of"] == 2 and trials[3].params["finetune.lr"] == lr
    assert main(tune_args(data, tmp_path, out, 4)) == 0  # nothing left: no new trial
    assert len(study_of(out).get_trials()) == 5


def test_two_processes_on_one_storage_run_disjoint_trials(data, tmp_path):
    out = tmp_path / "out"
    args = [sys.executable, "-m", "n2n.cli", *tune_args(data, tmp_path, out, 4)]
    procs = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
             for _ in range(2)]
    outputs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e[-2000:] for _, e in outputs]
    trials = study_of(out).get_trials()
    assert [t.state.name for t in trials] == ["COMPLETE"] * 4
    started = [{int(line.split()[1].rstrip(":")) for line in o.splitlines() if line.startswith("trial ") and "(run " in line}
               for o, _ in outputs]
    print("trials started by each process:", started)
    assert not started[0] & started[1] and started[0] | started[1] == {0, 1, 2, 3}
    owners = {t.number: t.user_attrs["owner"]["pid"] for t in trials}
    assert set(owners.values()) <= {p.pid for p in procs}
    assert {n for n, pid in owners.items() if pid == procs[0].pid} == started[0]


def test_a_pruned_trial_is_recorded_and_its_stage_never_reused_as_finished(data, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(tune_args(data, tmp_path, out, 1)) == 0
    study = study_of(out)
    dist = {"finetune.lr": optuna.distributions.FloatDistribution(1e-4, 1e-2, log=True)}
    for _ in range(2):  # two earlier trials that were perfect at every epoch: the median is 0
        study.add_trial(optuna.trial.create_trial(params={"finetune.lr": 1e-3}, distributions=dist, value=0.0,
                                                  intermediate_values={1: 0.0, 2: 0.0}))
    assert main(tune_args(data, tmp_path, out, 4, pruner="median")) == 0
    trial = study_of(out).get_trials()[3]
    assert trial.state.name == "PRUNED" and trial.user_attrs["pruned_epoch"] == 2
    assert set(trial.intermediate_values) == {1, 2}
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert rows[3]["state"] == "PRUNED" and rows[3]["pruned_epoch"] == "2"
    run_dir = out / "runs" / trial.user_attrs["run"]
    run = json.loads((run_dir / "run.json").read_text())
    assert run["status"] == "pruned"
    folder = run_dir / run["stages"]["finetune"]
    record = json.loads((folder / "stage.json").read_text())
    assert record["status"] == "pruned" and record["pruned_epoch"] == 2
    assert stage_status(folder) != "done" and not (run_dir / run["stages"]["eval"]).exists()


@pytest.mark.parametrize("space, extra, message", [
    ({"finetune.lrr": LR["finetune.lr"]}, [], "finetune.lrr: unknown key; did you mean 'finetune.lr'?"),
    ({"finetune.lr": {"type": "float", "low": 0.01, "high": 0.01}}, [], "empty range: low 0.01 must be below high 0.01"),
    ({"model.fusion.name": {"type": "categorical", "choices": ["early", "eraly"]}}, [],
     "'eraly' rejected: ") ,
    (LR, ["--storage", "nosuchdb://host/x"], "--storage: cannot open 'nosuchdb://host/x'"),
    (LR, ["--storage", "sqlite:////no/such/folder/study.db"], "--storage: cannot open"),
    (LR, ["--trials", "0"], "--trials: expected at least 1, got 0"),
    ({"finetune.lr": {"type": "flaot", "low": 0.1, "high": 1}}, [], "type: expected one of float, int, categorical"),
])
def test_bad_input_exits_2_with_one_line_before_any_trial(data, tmp_path, capsys, space, extra, message):
    out = tmp_path / "out"
    args = tune_args(data, tmp_path, out, 2, space=space)
    if "--trials" in extra:
        args[args.index("--trials") + 1] = extra[1]
        extra = []
    assert main([*args, *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("n2n: error: ")
    assert not (out / "runs").exists()
