"""``n2n tune``'s workers: one trial as an n2n run (pruned through a Lightning callback), the
worker loop that takes trials from the study's global budget, and the worker as a job
(``TuneWorker``) that any launcher plugin starts, as it starts a sweep's runs (n2n.runner.launchers):
in this process, ``--parallel`` local processes, or a submitit (SLURM) array.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from n2n.errors import UserError
from n2n.io import file_lock, read_json_or_none
from n2n.runner.tune.study import (TrialFailed, TuneSpec, budget_used, load, lock_path, make_pruner, make_sampler,
                                   one_line, prepare, recover_interrupted)
from n2n.runner.tune.space import Param, overrides_for


# ------------------------------------------------------------------ one trial
def _pruning_callback(trial: Any, metric: str) -> Any:
    from lightning.pytorch.callbacks import Callback

    from n2n.runner.pipeline import StagePruned
    from n2n.runner.trainer import before_floor

    class PruneOnMetric(Callback):
        """Report the metric after each validation (step = epoch, from 1); stop the stage when the
        pruner says so, but not before the stage's ``min_steps``: what early stopping may not end
        yet (NoMaD's first validations are worse than standing still), a pruner may not either."""

        pruned_epoch: int | None = None

        def on_validation_end(self, trainer, pl_module) -> None:
            if trainer.sanity_checking or metric not in trainer.callback_metrics:
                return
            epoch, value = trainer.current_epoch + 1, float(trainer.callback_metrics[metric])
            trial.report(value, step=epoch)
            if not before_floor(trainer) and trial.should_prune():
                self.pruned_epoch = epoch
                raise StagePruned(f"pruned at epoch {epoch}: {metric} {value:.4g}", epoch)

    return PruneOnMetric()


def final_metric(record: Any, final: str, metric: str) -> float:
    metrics = read_json_or_none(Path(record.folder) / record.stages[final] / "metrics.json") or {}
    if metric not in metrics:
        have = ", ".join(k for k in metrics if "/" in k) or "none"
        raise UserError(f"--metric: '{metric}' is not among the metrics of the final stage ({final}): {have}")
    return float(metrics[metric])


def objective(trial: Any, spec: TuneSpec, unlock: Callable[[], None]) -> float:
    import optuna

    from n2n.policies.loading import load_experiment
    from n2n.runner.pipeline import RunOptions, run_experiment

    run_name = f"{spec.study}-t{trial.number:03d}"
    trial.set_user_attr("owner", {"host": socket.gethostname(), "pid": os.getpid()})
    trial.set_user_attr("run", run_name)
    unlock()  # the trial is ours and recorded: other workers may take the next one
    params = {p.key: p.suggest(trial) for p in spec.space}
    shown = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())
    print(f"trial {trial.number}: {shown} (run {run_name})", flush=True)
    started = time.time()
    try:
        exp = load_experiment(spec.experiment, [*spec.overrides, *overrides_for(params)])
        trial.set_user_attr("config_hash", exp.hash)
        final = exp.policy.final_stage
        pruning = _pruning_callback(trial, spec.metric)
        opts = RunOptions(out=Path(spec.out), run_name=run_name, variant=spec.study, group=spec.group or spec.study,
                          tags=[*spec.tags, f"trial{trial.number}"], callbacks={final: [pruning]},
                          trial=trial.number)
        record = run_experiment(exp, opts)
        if record.status == "pruned":
            trial.set_user_attr("pruned_epoch", pruning.pruned_epoch)
            print(f"trial {trial.number} pruned: {record.error}", flush=True)
            raise optuna.TrialPruned(record.error)
        if record.status != "done":
            raise TrialFailed(record.error or "the run failed")
        value = final_metric(record, final, spec.metric)
    except KeyboardInterrupt:
        trial.set_user_attr("interrupted", "stopped by Ctrl-C or SIGTERM")
        raise
    except optuna.TrialPruned:
        raise
    except UserError as exc:
        if str(exc).startswith("--metric"):
            trial.set_user_attr("error", one_line(exc))
            raise  # every trial would fail alike: stop the study
        _fail(trial, exc)
    except Exception as exc:
        _fail(trial, exc)
    print(f"trial {trial.number} done: {spec.metric} {value:.4g} in {time.time() - started:.1f} s", flush=True)
    return value


def _fail(trial: Any, exc: BaseException) -> None:
    reason = one_line(exc)
    trial.set_user_attr("error", reason)
    print(f"trial {trial.number} failed: {reason}", flush=True)
    raise TrialFailed(reason) from None


# ------------------------------------------------------------------ workers
def run_worker(spec: TuneSpec) -> dict[str, Any]:
    """Take trials from the study's global budget until it is spent; returns the numbers run."""
    from optuna.trial import TrialState

    study = load(spec)
    tuned_epochs = any(p.key.endswith(".epochs") for p in spec.space)  # then Hyperband learns the maximum
    study.pruner = make_pruner(spec.pruner, None if tuned_epochs else spec.final_epochs)
    lock = lock_path(spec)
    ran: list[int] = []
    while True:
        with contextlib.ExitStack() as held:
            held.enter_context(file_lock(lock))
            for number in recover_interrupted(study):
                print(f"trial {number} was interrupted: queued again with its parameters", flush=True)
            trials = study.get_trials(deepcopy=False)
            waiting = any(t.state == TrialState.WAITING for t in trials)
            if not waiting and budget_used(trials) >= spec.trials:
                break
            # a fresh seed per trial: reproducible alone, and no two workers draw the same values
            study.sampler = make_sampler(spec.sampler, spec.seed + len(trials))

            def take(trial: Any) -> float:
                ran.append(trial.number)
                return objective(trial, spec, held.close)

            study.optimize(take, n_trials=1, catch=(TrialFailed,), gc_after_trial=True)
    return {"worker": os.getpid(), "host": socket.gethostname(), "trials": ran}


@dataclass
class TuneWorker:
    """One worker of a study as a launcher's job (n2n.runner.jobs.Job): it takes trials until the
    study's budget is spent, in this process, a local worker process or a SLURM array task."""

    spec: TuneSpec
    index: int = 0

    @property
    def run_name(self) -> str:
        return f"{self.spec.study}-worker{self.index}"

    @property
    def out(self) -> str:
        return self.spec.out

    @property
    def log(self) -> Path:
        return Path(self.spec.out) / "tune" / f"{self.run_name}.log"

    def load(self) -> Any:
        from n2n.policies.loading import load_experiment

        return load_experiment(self.spec.experiment, self.spec.overrides)

    def execute(self, forced: set[str]) -> dict[str, Any]:
        """A trial's failure is the study's record, not the worker's; a mistake every trial would
        repeat (``--metric``) raises, and stops the study."""
        ran = run_worker(self.spec)
        print(f"tune worker {self.index} done: {json.dumps(ran)}", flush=True)  # its log's last line
        return {"run": self.run_name, "status": "done", "error": None, **ran}

    def to_json(self) -> dict[str, Any]:
        return {"spec": asdict(self.spec), "index": self.index}

    @classmethod
    def from_json(cls, raw: dict[str, Any]) -> TuneWorker:
        spec = dict(raw["spec"])
        spec["space"] = [Param(**{**p, "choices": tuple(p["choices"])}) for p in spec["space"]]
        return cls(TuneSpec(**spec), int(raw["index"]))


def run_tune(spec: TuneSpec, launcher: Mapping[str, Any], workers: int | None = None) -> Any:
    """Validate, run the workers through ``launcher`` (``{name, **params}``, as a sweep's
    ``launcher:`` section), and return the study (the caller writes the reports). As many workers
    as the launcher runs jobs at once where it says (``slots``: local's one per GPU, or its
    ``parallel``), else ``workers`` (``--parallel``), else min(trials, 4)."""
    from n2n.runner.launchers import build_launcher

    prepare(spec)
    built = build_launcher(launcher)
    count = getattr(built, "slots", None) or workers or min(spec.trials, 4)
    results = built.launch([TuneWorker(spec, k) for k in range(count)])
    for k, result in enumerate(results):
        if result.get("status") != "done":  # a task killed by SLURM: its trial is retried by the next worker
            print(f"tune worker {k} {result.get('status')}: {result.get('error')} (see its log)", flush=True)
    return load(spec)
