"""``n2n tune``'s workers: one trial as an n2n run (pruned through a Lightning callback), the
worker loop that takes trials from the study's global budget, and the launchers that start
workers: in this process, ``--parallel`` local processes, or a submitit (SLURM) array.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from n2n.errors import UserError
from n2n.io import atomic_write_json, file_lock, read_json_or_none
from n2n.runner.tune import (TrialFailed, TuneSpec, budget_used, load, lock_path, make_pruner, make_sampler, one_line,
                             prepare, recover_interrupted)
from n2n.runner.tune_space import Param, overrides_for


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


def _local_workers(spec: TuneSpec, slots: list[dict[str, str]]) -> list[dict[str, Any]]:
    """One worker process per slot on this machine, each with its slot's GPU or share of the cores."""
    import subprocess

    folder = Path(spec.out) / "tune"
    folder.mkdir(parents=True, exist_ok=True)
    spec_file = folder / f"{spec.study}.json"
    atomic_write_json(spec_file, asdict(spec))
    procs = []
    for k, env in enumerate(slots):
        log = folder / f"{spec.study}-worker{k}.log"
        print(f"started tune worker {k} (log: {log})", flush=True)
        with open(log, "w") as fh:
            procs.append(subprocess.Popen([sys.executable, "-m", "n2n.runner.tune_worker", "--worker", str(spec_file)],
                                          env={**os.environ, **env}, stdout=fh, stderr=subprocess.STDOUT))
    results = []
    for k, proc in enumerate(procs):
        code = proc.wait()
        results.append({"worker": proc.pid, "code": code})
        if code:
            print(f"tune worker {k} exited with code {code} (see {folder / f'{spec.study}-worker{k}.log'})", flush=True)
    return results


def _submitit_workers(spec: TuneSpec, parallel: int, params: dict[str, Any]) -> list[dict[str, Any]]:
    """A SLURM array of ``parallel`` workers on the shared storage (submitit's local executor without SLURM)."""
    from n2n.runner.launchers import SubmititLauncher

    try:
        ex = SubmititLauncher(**params).executor(Path(spec.out))
    except ModuleNotFoundError:
        raise UserError("launcher submitit: the submitit package is not installed (pip install submitit)") from None
    handles = ex.map_array(run_worker, [spec] * parallel)
    results = []
    for handle in handles:
        try:
            results.append(handle.result())
        except Exception as exc:  # a task killed by SLURM: its trial is retried by the next worker
            results.append({"error": one_line(str(exc).strip().splitlines()[-1] if str(exc).strip() else exc)})
    return results


def run_tune(spec: TuneSpec, launcher: str = "local", parallel: int | None = None,
             launcher_params: dict[str, Any] | None = None) -> Any:
    """Validate, run the workers, and return the study (the caller writes the reports)."""
    from n2n.runner.launchers import local_slots

    prepare(spec)
    if launcher == "submitit":
        _submitit_workers(spec, parallel or min(spec.trials, 4), launcher_params or {})
    else:
        slots = local_slots(parallel)
        if len(slots) > 1:
            _local_workers(spec, slots)
        else:
            run_worker(spec)
    return load(spec)


def main(argv: list[str]) -> int:
    """``python -m n2n.runner.tune_worker --worker SPEC.json``: one worker of a local parallel study."""
    if len(argv) != 2 or argv[0] != "--worker":
        print("usage: python -m n2n.runner.tune_worker --worker SPEC.json", file=sys.stderr)
        return 2
    raw = json.loads(Path(argv[1]).read_text())
    raw["space"] = [Param(**{**p, "choices": tuple(p["choices"])}) for p in raw["space"]]
    print(json.dumps(run_worker(TuneSpec(**raw))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
