"""``n2n tune``: studies on the tiny data, resumed, shared by two processes, pruned, and bad input."""
import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
import yaml

from fixtures import make_gnm, tiny_overrides
from n2n.cli import main
from n2n.policies.loading import load_experiment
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
    from n2n.runner.tune.study import TuneSpec, prepare, storage_url
    from n2n.runner.tune.space import parse_space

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


@pytest.mark.slow  # kills a worker process mid-trial and resumes the study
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


@pytest.mark.slow  # two interpreters importing torch at once: 35-60 s on 2 shared cores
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


def trial_owners(out: Path, study: optuna.Study | None = None) -> dict[int, int]:
    return {t.number: t.user_attrs["owner"]["pid"] for t in (study or study_of(out)).get_trials()}


@pytest.mark.slow
def test_local_parallel_workers_share_a_journal_file(data, tmp_path, capsys):
    out = tmp_path / "out"
    journal = out / "journal.log"
    assert main(tune_args(data, tmp_path, out, 3, "--parallel", "2", "--storage", str(journal))) == 0
    logs = sorted((out / "tune").glob("quickstart-worker*.log"))
    assert len(logs) == 2
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    study = optuna.load_study(study_name="quickstart", storage=JournalStorage(JournalFileBackend(str(journal))))
    assert [t.state.name for t in study.get_trials()] == ["COMPLETE"] * 3
    # each worker's log ends with the trials it ran: "tune worker K done: {...}"
    ran = [json.loads(log.read_text().strip().splitlines()[-1].split(" done: ", 1)[1])["trials"] for log in logs]
    assert sorted(n for r in ran for n in r) == [0, 1, 2]
    assert not (out / "study.db").exists() and len(list(csv.DictReader((out / "trials.csv").open()))) == 3


@pytest.mark.slow
def test_submitit_local_executor_runs_the_workers(data, tmp_path):
    out = tmp_path / "out"
    assert main(tune_args(data, tmp_path, out, 2, "--launcher", "submitit", "--parallel", "2",
                          "--launcher-param", "cluster=local", "--launcher-param", "timeout_min=10")) == 0
    assert (out / "submitit").is_dir()
    assert [t.state.name for t in study_of(out).get_trials()] == ["COMPLETE"] * 2
    assert os.getpid() not in trial_owners(out).values()  # the trials ran in the array tasks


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


def test_no_trial_is_pruned_before_its_stage_min_steps(data, tmp_path):
    # the same set-up as above, with a floor past the whole stage: the trial it pruned completes
    out = tmp_path / "out"
    floor = [*student_only(data), "finetune.min_steps=100000"]
    assert main(tune_args(data, tmp_path, out, 1, overrides=floor)) == 0
    study = study_of(out)
    dist = {"finetune.lr": optuna.distributions.FloatDistribution(1e-4, 1e-2, log=True)}
    for _ in range(2):
        study.add_trial(optuna.trial.create_trial(params={"finetune.lr": 1e-3}, distributions=dist, value=0.0,
                                                  intermediate_values={1: 0.0, 2: 0.0}))
    assert main(tune_args(data, tmp_path, out, 4, pruner="median", overrides=floor)) == 0
    assert study_of(out).get_trials()[3].state.name == "COMPLETE"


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


def test_a_sweep_tunes_each_variant_with_the_same_budget_then_runs_its_seeds(data, tmp_path, capsys):
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "tuned", "base": str(QUICK), "seeds": [0, 1], "overrides": student_only(data),
        "tune": {"trials": 2, "pruner": "none"},
        "variants": {"student": {"experiment": str(QUICK), "tune": {"space": LR}},
                     "plain": {"experiment": str(QUICK), "tune": False}}}))
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--dry-run"]) == 0
    assert "student              2 trials, minimize val/ade: finetune.lr float" in capsys.readouterr().out
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    chosen = json.loads((out / "tuning.json").read_text())
    assert list(chosen) == ["student"] and chosen["student"]["complete"] == 2
    lr = chosen["student"]["params"]["finetune.lr"]
    assert "Budget: 2 trials per variant (the same for every variant)" in (out / "tuning.md").read_text()
    assert (out / "tuning" / "student" / "trials.csv").is_file() and (out / "tuning" / "student" / "best.yaml").is_file()
    for seed in (0, 1):
        assert yaml.safe_load((out / "runs" / f"student-s{seed}" / "config.yaml").read_text())["finetune"]["lr"] == lr
        assert yaml.safe_load((out / "runs" / f"plain-s{seed}" / "config.yaml").read_text())["finetune"]["lr"] == 1e-3
    # seed 0 is the best trial's configuration: its stages are the trial's, reused
    best = json.loads((out / "runs" / f"tuned-student-t{chosen['student']['best_trial']:03d}" / "run.json").read_text())
    s0 = json.loads((out / "runs" / "student-s0" / "run.json").read_text())
    assert s0["stages"] == best["stages"]
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {r["run"] for r in rows} == {"student-s0", "student-s1", "plain-s0", "plain-s1"}
    assert main(["compare", str(out), "--out", str(out / "report"), "--no-report"]) == 0
    results = (out / "report" / "results.md").read_text()
    assert "## Tuning (out)" in results and f"finetune.lr={lr:.4g}" in results
    assert best["trial"] == chosen["student"]["best_trial"] and "trial" not in s0
    # the table's rows are the seed runs: the trials (variant tuned-student) are left out, and it says so
    assert "tuned-student" not in results.split("## Tuning")[0]
    assert "2 tuning trial runs" in capsys.readouterr().out + results


def test_a_bad_tune_section_in_a_sweep_exits_2(data, tmp_path, capsys):
    sweep = tmp_path / "sweep.yaml"
    for tune, message in (({"trials": 2, "spcae": LR}, "tune.spcae: unknown tune key; did you mean 'space'?"),
                          ({"trials": 0, "space": LR}, "tune.trials: expected an int of at least 1, got 0"),
                          ({"trials": 2, "space": {"finetune.lrr": LR["finetune.lr"]}}, "finetune.lrr: unknown key")):
        sweep.write_text(yaml.safe_dump({"base": str(QUICK), "overrides": student_only(data), "tune": tune}))
        assert main(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--dry-run"]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


def test_ctrl_c_marks_the_trial_interrupted_and_the_next_tune_retries_it(data, tmp_path, monkeypatch, capsys):
    import n2n.runner.pipeline as pipeline

    out = tmp_path / "out"
    real = pipeline.run_experiment

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_experiment", interrupted)
    assert main(tune_args(data, tmp_path, out, 2)) == 130
    first = study_of(out).get_trials()
    assert [t.state.name for t in first] == ["FAIL"] and "Ctrl-C" in first[0].user_attrs["interrupted"]
    monkeypatch.setattr(pipeline, "run_experiment", real)
    assert main(tune_args(data, tmp_path, out, 2)) == 0
    trials = study_of(out).get_trials()
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE", "COMPLETE"]
    assert trials[1].user_attrs["retry_of"] == 0 and trials[1].params == first[0].params


def test_resuming_with_another_space_or_an_unlogged_metric_exits_2(data, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(tune_args(data, tmp_path, out, 1)) == 0
    other = {"finetune.lr": {"type": "float", "low": 1.0e-3, "high": 1.0e-2}}
    capsys.readouterr()
    assert main(tune_args(data, tmp_path, out, 2, space=other)) == 2
    assert "was started with a different space" in capsys.readouterr().err
    assert main(tune_args(data, tmp_path, out, 2, "--metric", "val/adee", "--study", "m")) == 2
    err = capsys.readouterr().err
    assert "--metric: 'val/adee' is not among the metrics of the final stage (finetune): " in err and "val/ade" in err
    assert [t.state.name for t in study_of(out, "m").get_trials()] == ["FAIL"]  # stopped after one trial
