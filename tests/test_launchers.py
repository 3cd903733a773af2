"""One launcher contract for `n2n sweep` and `n2n tune` (issue 32): a launcher registered from
outside n2n is offered by both command lines and runs a sweep's runs and a study's workers."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import optuna
import pytest
import yaml

from fixtures import make_gnm, tiny_overrides
from n2n import registry
from n2n.cli import build_parser, main
from n2n.runner.jobs import RunJob, dump, execute_job, load_job
from n2n.runner.tune.space import parse_space
from n2n.runner.tune.study import TuneSpec
from n2n.runner.tune.worker import TuneWorker

ROOT = Path(__file__).resolve().parent.parent
QUICK = ROOT / "experiments" / "quickstart.yaml"
LR = {"finetune.lr": {"type": "float", "low": 1.0e-4, "high": 1.0e-2, "log": True}}


class Recording:
    """A third party's launcher: runs every job in this process and records what it was given."""

    launched: list[tuple[str, list]] = []

    def __init__(self, tag: str = "cli"):
        self.tag = tag

    def launch(self, jobs):
        Recording.launched.append((self.tag, list(jobs)))
        return [execute_job(job) for job in jobs]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_gnm(tmp_path_factory.mktemp("gnm"))


@pytest.fixture
def recording():
    registry.discover()
    registry.register("launcher", "recording", card={"description": "runs its jobs here, recording them",
                                                     "params": {"tag": "a label"}})(Recording)
    Recording.launched = []
    yield Recording
    registry._ENTRIES["launcher"].pop("recording", None)


def parsed_launcher(argv: list[str]) -> str:
    """What the command line makes of ``--launcher`` (argparse exits 2 on a name it refuses)."""
    return build_parser().parse_args(argv).launcher


def student_only(data: Path) -> list[str]:
    return [*tiny_overrides(data), "stages=[finetune,eval]"]


def test_both_command_lines_offer_every_registered_launcher(recording, capsys):
    sweep = ["sweep", "s.yaml", "--launcher"]
    tune = ["tune", "e.yaml", "--space", "s.yaml", "--trials", "1", "--out", "o", "--launcher"]
    for argv in (sweep, tune):
        assert [parsed_launcher([*argv, name]) for name in ("local", "recording", "submitit")] == \
            ["local", "recording", "submitit"]
    registry._ENTRIES["launcher"].pop("recording")
    for argv in (sweep, tune):   # from the registry, not a list: gone once unregistered
        with pytest.raises(SystemExit) as stop:
            parsed_launcher([*argv, "recording"])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count("\n") == 1
        assert "argument --launcher: unknown launcher 'recording'" in err and "valid: local, submitit" in err


def test_a_registered_launcher_runs_a_sweeps_runs_and_a_studys_workers(recording, data, tmp_path, capsys):
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"name": "t", "base": str(QUICK), "overrides": student_only(data),
                                     "variants": {"a": []}, "launcher": {"name": "recording", "tag": "sweep"}}))
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "s")]) == 0
    (tag, jobs), = Recording.launched
    assert tag == "sweep" and [(type(j), j.run_name) for j in jobs] == [(RunJob, "a-s0")]
    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(LR))
    out = tmp_path / "t"
    # no `slots` on this launcher: --parallel workers, each a job; the second finds the budget spent
    assert main(["tune", str(QUICK), *student_only(data), "--space", str(space), "--trials", "2", "--out", str(out),
                 "--pruner", "none", "--launcher", "recording", "--launcher-param", "tag=tune",
                 "--parallel", "2"]) == 0
    tag, jobs = Recording.launched[1]
    assert tag == "tune" and [(type(j), j.index) for j in jobs] == [(TuneWorker, 0), (TuneWorker, 1)]
    study = optuna.load_study(study_name="quickstart", storage=f"sqlite:///{out / 'study.db'}")
    assert [t.state.name for t in study.get_trials()] == ["COMPLETE"] * 2
    printed = capsys.readouterr().out
    assert 'tune worker 0 done: {"worker": ' in printed and '"trials": [0, 1]' in printed
    assert 'tune worker 1 done: ' in printed and '"trials": []' in printed


class Slots:
    def __init__(self, slots: int | None):
        if slots is not None:
            self.slots = slots

    def launch(self, jobs):
        Slots.jobs = list(jobs)
        return [{"run": j.run_name, "status": "done", "error": None} for j in jobs]


@pytest.mark.parametrize("slots, parallel, trials, workers", [
    (3, None, 8, 3),       # a launcher that says how many jobs it runs at once gets that many
    (3, 5, 8, 3),          # ... even with --parallel (local takes --parallel as its `parallel`)
    (None, 5, 8, 5),       # otherwise --parallel workers
    (None, None, 8, 4),    # otherwise min(trials, 4)
    (None, None, 3, 3),
])
def test_a_study_starts_as_many_workers_as_its_launcher_runs_at_once(slots, parallel, trials, workers, monkeypatch,
                                                                     tmp_path):
    import n2n.runner.tune.worker as worker

    monkeypatch.setattr(worker, "prepare", lambda spec: None)
    monkeypatch.setattr(worker, "load", lambda spec: "study")
    monkeypatch.setattr("n2n.runner.launchers.registry.build", lambda kind, name, **p: Slots(**p))
    spec = TuneSpec(experiment=str(QUICK), overrides=[], space=parse_space(LR, "space"), trials=trials,
                    out=str(tmp_path), storage="sqlite:///x", study="s")
    assert worker.run_tune(spec, {"name": "slots", "slots": slots}, parallel) == "study"
    assert [j.run_name for j in Slots.jobs] == [f"s-worker{k}" for k in range(workers)]


def test_a_launcher_without_launch_is_one_line(monkeypatch):
    from n2n.errors import UserError
    from n2n.runner.launchers import build_launcher

    monkeypatch.setattr("n2n.runner.launchers.registry.build", lambda kind, name, **p: object())
    with pytest.raises(UserError, match=r"^launcher odd: object has no launch\(jobs\) method"):
        build_launcher({"name": "odd"})


def test_jobs_travel_to_a_worker_process_as_json_with_their_class(tmp_path):
    spec = TuneSpec(experiment=str(QUICK), overrides=["seed=1"], trials=2, out=str(tmp_path), storage="sqlite:///x",
                    study="s", space=parse_space({"model.fusion.name": {"type": "categorical",
                                                                        "choices": ["early", "grouped"]}}, "space"))
    for job in (TuneWorker(spec, 3), RunJob("r", "v", 0, str(QUICK), ["a=1"], str(tmp_path))):
        assert load_job(dump(job, tmp_path / "job.json")) == job
    assert TuneWorker(spec, 3).log == tmp_path / "tune" / "s-worker3.log"
    (tmp_path / "evil.json").write_text(json.dumps({"type": "os:system", "job": {}}))
    with pytest.raises(ValueError, match="not an n2n job class: os:system"):
        load_job(tmp_path / "evil.json")


def test_an_unknown_launcher_exits_2_in_both_commands(data, tmp_path, capsys):
    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(LR))
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"base": str(QUICK), "overrides": student_only(data)}))
    for argv in (["sweep", str(sweep), "--launcher", "submitt"],
                 ["tune", str(QUICK), "--space", str(space), "--trials", "1", "--out", str(tmp_path / "o"),
                  "--launcher", "submitt"]):
        with pytest.raises(SystemExit) as stop:   # argparse's one line, before anything loads
            main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count("\n") == 1
        assert "--launcher: unknown launcher 'submitt'; did you mean 'submitit'?" in err


def test_tune_parallel_is_the_local_launchers_own_parallel_unless_a_launcher_param_says():
    from n2n.runner.tune.args import launcher_settings

    assert launcher_settings("local", [], 2) == {"name": "local", "parallel": 2}
    assert launcher_settings("local", ["parallel=3"], 2) == {"name": "local", "parallel": 3}
    assert launcher_settings("local", [], None) == {"name": "local", "parallel": None}
    assert "parallel" not in launcher_settings("submitit", ["cluster=local"], 2)   # its array size, not a param
