"""Run an experiment's stages in order, reusing finished stages and resuming interrupted ones.

Store layout under ``--out DIR``::

    DIR/stages/<stage>-<hash>/   config.yaml, stage.json, model.pt, metrics.json, checkpoints/, logs/
    DIR/runs/<run>/run.json      the run's stage folders, status and error

A stage folder is finished when its ``stage.json`` says ``done``; that file is written last,
atomically, after the artifact and metrics.
"""
from __future__ import annotations

import os
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import yaml

from n2n import __version__
from n2n.errors import UserError
from n2n.io import atomic_write_json, atomic_write_text, file_lock, read_json_or_none
from n2n.artifacts import ARTIFACT, STAGE_RECORD, save_artifact
from n2n.distributed import global_rank
from n2n.hashing import damaged_artifacts  # the stage record's check; `n2n compare` reads it too
from n2n.runner.plan import StagePlan, plan_stages

if TYPE_CHECKING:
    from n2n.config import Experiment
    from n2n.policies import Policy

ARTIFACT_FILES = (ARTIFACT, "metrics.json", "predictions.npz")  # checksummed in stage.json
ARTIFACT_DIRS = ("aggregate",)  # every file under these too (the dagger stage's aggregate dataset)


class StageFailed(RuntimeError):
    """A stage stopped with an error; its folder is marked failed and the run records it."""


class StagePruned(RuntimeError):
    """A callback stopped the stage on purpose (``n2n tune``'s pruner). Its folder is marked
    ``pruned`` with the epoch, so it is never reused as finished; the run records ``pruned``."""

    def __init__(self, message: str, epoch: int):
        super().__init__(message)
        self.epoch = epoch


def stage_status(folder: Path) -> str:
    """new | running | partial (has a checkpoint) | failed | done."""
    record = read_json_or_none(folder / STAGE_RECORD)
    if record and record.get("status") == "done":
        return "done"
    if record and record.get("status") == "failed":
        return "failed"
    if (folder / "checkpoints" / "last.ckpt").is_file():
        return "partial"
    return "running" if record else "new"


def stage_lock(folder: Path, say) -> Any:
    """One process trains a stage; concurrent runs needing it wait, then reuse it."""
    return file_lock(folder.parent / f".{folder.name}.lock",
                     on_wait=lambda: say(f"waiting for {folder.name}: another run is training it"))


@dataclass
class RunOptions:
    out: Path
    run_name: str
    variant: str | None = None
    group: str | None = None
    tags: list[str] = field(default_factory=list)
    force: bool = False
    forced: set[str] = field(default_factory=set)  # stages already retrained in this invocation
    quiet: bool = False
    random_frozen: set[str] = field(default_factory=set)  # frozen encoders found with random weights
    stage_random_frozen: dict[str, list[str]] = field(default_factory=dict)  # per stage folder, for its record
    callbacks: dict[str, list] = field(default_factory=dict)  # stage -> extra Lightning callbacks
    trial: int | None = None  # the tuning trial this run is (n2n tune): a sweep's tables leave it out

    def say(self, message: str) -> None:
        if not self.quiet and global_rank() == 0:
            print(message, flush=True)


def _resume_point(last: Path) -> tuple[int, int]:
    import torch

    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    return int(ckpt.get("epoch", 0)), int(ckpt.get("global_step", 0))


def stage_inputs(policy: Policy, stage: str, cfg: dict[str, Any], dataset: Any, upstream: Sequence[str],
                 folders: Mapping[str, Path], say: Callable[[str], None] = print) -> tuple[Any, Any]:
    """(LightningModule, LightningDataModule) of a stage as the runner trains it: the upstream
    stages' artifacts loaded, the module built and prepared from the data, then its data, which
    keeps each table it derives from upstream (``upstream.table``) in that stage's folder."""
    from n2n.artifacts import load_artifact
    from n2n.policies.base import Upstream
    from n2n.runner.tables import table_keeper

    artifacts = {u: load_artifact(folders[u] / ARTIFACT) for u in upstream}
    inputs = Upstream(artifacts, keep=table_keeper(artifacts, say))
    module = policy.module(stage, cfg, inputs)
    policy.prepare(stage, cfg, module, dataset)
    return module, policy.datamodule(stage, cfg, module, dataset, inputs)


def _train(plan: StagePlan, cfg: dict[str, Any], folder: Path, folders: dict[str, Path], opts: RunOptions,
           dataset: Any, policy: Policy) -> dict[str, Any]:
    import lightning.pytorch as pl

    from n2n.runner.loggers import create_loggers, finish_loggers
    from n2n.runner.trainer import make_trainer
    from n2n.training.modules import VAL_LOSS

    spec = policy.stage(plan.stage)
    pl.seed_everything(cfg["seed"], workers=True, verbose=False)
    if spec.trainer == "dagger":   # rounds of rollouts, labels and training (n2n.runner.dagger)
        from n2n.runner.dagger import train_dagger

        return train_dagger(plan, cfg, folder, folders, opts, dataset, policy, data_info(dataset))
    module, dm = stage_inputs(policy, plan.stage, cfg, dataset, plan.upstream, folders)
    opts.stage_random_frozen[plan.folder_name] = report_random_frozen(policy, module, opts)
    ctx = log_context(plan, cfg, folder, opts)
    monitor = cfg[plan.stage].get("monitor") or getattr(module, "monitor", VAL_LOSS)
    trainer = make_trainer(cfg, plan.stage, plan.hash, folder, create_loggers(cfg["logger"], ctx),
                           stamp={"holds": spec.holds, "data_info": data_info(dataset)}, monitor=monitor,
                           extra_callbacks=opts.callbacks.get(plan.stage, ()))
    last = folder / "checkpoints" / "last.ckpt"
    ckpt_path = None
    if last.is_file():
        epoch, step = _resume_point(last)
        opts.say(f"resuming {plan.folder_name} from {last.relative_to(folder)} (epoch {epoch + 1}, step {step})")
        ckpt_path = str(last)
    started = time.time()
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path, weights_only=True)
    finally:
        finish_loggers()
    if trainer.interrupted:
        raise KeyboardInterrupt
    if trainer.global_step == 0:
        raise StageFailed(f"{plan.folder_name} trained 0 steps: the training split has fewer samples than one "
                          f"batch per device ({plan.stage}.batch_size={cfg[plan.stage]['batch_size']}); lower it")
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}
    training = finish_training(trainer, module, cfg[plan.stage], time.time() - started)
    if training["stopped"] == "diverged":
        opts.say(f"warning: {plan.folder_name} diverged: {monitor} was not finite at step {trainer.global_step}; "
                 f"it stopped there, not converged (its artifact is the best finite validation's)")
    metrics.update(training.pop("best_metrics"))  # the artifact's validation, not the last epoch's
    metrics.update(epochs=trainer.current_epoch, steps=trainer.global_step, seconds=training["seconds"],
                   training=training, validation=validation_source(dataset))
    if trainer.global_rank == 0:
        save_artifact(folder / ARTIFACT, stage=plan.stage, stage_hash=plan.hash, config=cfg,
                      state_dict=getattr(module, spec.holds).state_dict(), extra={"data_info": data_info(dataset)})
    trainer.strategy.barrier("n2n-artifact")  # other ranks move on only once the artifact exists
    return metrics


def finish_training(trainer: Any, module: Any, stage_cfg: dict[str, Any], seconds: float) -> dict[str, Any]:
    """Load the best validation checkpoint into ``module`` (it becomes the artifact) and return
    the stage's training record (n2n.runner.convergence)."""
    import torch
    from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint

    from n2n.runner.convergence import training_record
    from n2n.runner.recorder import StageRecorder
    from n2n.runner.trainer import StopOnDivergence

    recorder = next(c for c in trainer.callbacks if isinstance(c, StageRecorder))
    best = next((c.best_model_path for c in trainer.callbacks if isinstance(c, ModelCheckpoint)), "")
    stopper = next((c for c in trainer.callbacks if isinstance(c, EarlyStopping)), None)
    early = stopper is not None and stopper.stopped_epoch > 0
    diverged = any(c.diverged_step is not None for c in trainer.callbacks if isinstance(c, StopOnDivergence))
    if best and Path(best).is_file():
        module.use_checkpoint(torch.load(best, map_location="cpu", weights_only=True))
    return training_record(recorder, trainer, stage_cfg.get("patience"), early, best, seconds, diverged)


def validation_source(dataset: Any) -> dict[str, Any]:
    """Where the stage's validation came from (the folder's val split, or carved from train)."""
    describe = getattr(dataset, "validation_source", None)
    return describe() if callable(describe) else {"source": "plugin", "text": "the dataset plugin's val split"}


def log_context(plan: StagePlan, cfg: dict[str, Any], folder: Path, opts: RunOptions) -> Any:
    from n2n.runner.loggers import LogContext

    return LogContext(save_dir=folder, run_name=opts.run_name, stage=plan.stage, group=opts.group,
                      tags=[t for t in (opts.variant, *opts.tags) if t], config=cfg, variant=opts.variant)


def _evaluate(plan: StagePlan, cfg: dict[str, Any], folders: dict[str, Path], opts: RunOptions,
              dataset: Any, policy: Policy) -> dict[str, Any]:
    from n2n.runner.loggers import log_eval_metrics
    from n2n.runner.eval_stage import evaluate_stage

    folder = folders[plan.stage]
    metrics = evaluate_stage(cfg, dataset, folders[plan.upstream[0]], folder, policy)
    log_eval_metrics(cfg["logger"], log_context(plan, cfg, folder, opts), metrics)
    return metrics


def report_random_frozen(policy: Any, module: Any, opts: RunOptions) -> list[str]:
    """One line when a *frozen* encoder has random weights: its features mean nothing learned."""
    from n2n.models.encoders import random_frozen_encoders

    names = random_frozen_encoders(policy.frozen_encoders(module))
    if names:
        opts.random_frozen.update(names)
        opts.say(f"warning: frozen encoder(s) with random weights: {', '.join(names)} "
                 f"(set pretrained: true or a local weights file for the published ones)")
    return names


def artifact_record(folder: Path) -> dict[str, Any]:
    """Size and SHA-256 of each artifact file, so reuse can tell a damaged one."""
    from n2n.hashing import file_record

    files = [p for p in sorted(folder.glob("*")) if p.is_file() and p.name in ARTIFACT_FILES]
    files += [p for d in ARTIFACT_DIRS for p in sorted((folder / d).rglob("*")) if p.is_file()]
    return {p.relative_to(folder).as_posix(): file_record(p) for p in files}


def _reusable(folder: Path, plan: StagePlan, opts: RunOptions, how: str, explain: bool = True) -> bool:
    """A finished stage is reused unless forced or damaged (then it is retrained, with a line why)."""
    if stage_status(folder) != "done" or (opts.force and plan.folder_name not in opts.forced):
        return False
    record = read_json_or_none(folder / STAGE_RECORD) or {}
    bad = damaged_artifacts(folder, record)
    if bad:
        if explain:
            opts.say(f"retraining {plan.folder_name}: its artifact was damaged after it finished ({'; '.join(bad)})")
        return False
    opts.say(f"reusing {plan.folder_name} ({how})")
    # a reused stage's random frozen encoders still mark the run that reuses it
    opts.random_frozen.update(record.get("random_frozen") or [])
    return True


def execute_stage(plan: StagePlan, cfg: dict[str, Any], folders: dict[str, Path], opts: RunOptions,
                  dataset: Any, policy: Policy) -> None:
    """Reuse, or train (or evaluate) one stage; ``policy``: the run's, looked up once when its
    experiment was loaded."""
    folder = folders[plan.stage]
    rank0 = global_rank() == 0
    if rank0 and _reusable(folder, plan, opts, "finished", explain=False):
        return
    if not rank0:  # DDP children follow rank 0 through training; rank 0 alone writes records
        if plan.trains and stage_status(folder) != "done":
            _train(plan, cfg, folder, folders, opts, dataset, policy)
        return
    with stage_lock(folder, opts.say):
        if _reusable(folder, plan, opts, "finished by another run"):
            return
        if folder.exists() and (stage_status(folder) == "done" or (opts.force and plan.folder_name not in opts.forced)):
            shutil.rmtree(folder)  # forced, or damaged: start clean
        opts.forced.add(plan.folder_name)
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
        base = {"stage": plan.stage, "hash": plan.hash, "upstream": [folders[u].name for u in plan.upstream],
                "n2n_version": __version__, "spec": plan.spec}
        started = time.time()
        atomic_write_json(folder / STAGE_RECORD, {**base, "status": "running", "pid": os.getpid(),
                                                  "started": started})
        opts.say(f"{'training' if plan.trains else 'evaluating'} {plan.folder_name}")
        try:
            metrics = _train(plan, cfg, folder, folders, opts, dataset, policy) if plan.trains else \
                _evaluate(plan, cfg, folders, opts, dataset, policy)
        except KeyboardInterrupt:
            atomic_write_json(folder / STAGE_RECORD, {**base, "status": "interrupted"})
            raise
        except StagePruned as exc:
            atomic_write_json(folder / STAGE_RECORD, {**base, "status": "pruned", "pruned_epoch": exc.epoch,
                                                      "error": str(exc)})
            raise
        except Exception as exc:
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            atomic_write_json(folder / STAGE_RECORD, {**base, "status": "failed", "error": message,
                                                      "traceback": traceback.format_exc()})
            if isinstance(exc, UserError):
                raise
            raise StageFailed(f"{plan.folder_name} failed: {message}") from exc
        atomic_write_json(folder / "metrics.json", metrics)
        finished = time.time()
        atomic_write_json(folder / STAGE_RECORD, {**base, "status": "done", "started": started, "finished": finished,
                                                  "seconds": round(finished - started, 2),
                                                  "random_frozen": opts.stage_random_frozen.get(plan.folder_name, []),
                                                  "artifacts": artifact_record(folder)})


@dataclass
class RunOutcome:
    """How one ``run_experiment`` ended (its run.json holds the rest); analysis reads a finished
    run's folder as n2n.analysis.compare.RunRecord."""

    name: str
    status: str
    stages: dict[str, str]
    error: str | None = None
    folder: Path | None = None


def data_info(dataset: Any) -> dict[str, Any]:
    """What deployment needs from the data, kept in the artifact so the file alone suffices."""
    info = dataset.info
    meta = info.meta or {}
    return {"fps": info.fps, "sample_fps": info.sample_fps, "stride": info.stride,
            "metric_waypoint_spacing": info.metric_waypoint_spacing, "camera": meta.get("camera"),
            "image_size": meta.get("image_size")}


def data_fingerprint(dataset: Any) -> str:
    return dataset.fingerprint()


def check_run_name(name: str) -> None:
    """Run names become folder names under --out: the one name rule (n2n.config.names)."""
    from n2n.config.names import check_name

    check_name(name, "run name")


def select_stages(plans: list[StagePlan], only: list[str] | None) -> list[StagePlan]:
    """``--stages``: run up to the last named stage; what it needs upstream is reused or trained.

    The experiment's pipeline (and so every hash) stays as configured: ``--stages eval`` on a
    finished pipeline evaluates its own final network, never a new one.
    """
    if not only:
        return plans
    from n2n.errors import did_you_mean

    have = [p.stage for p in plans]
    for stage in only:
        if stage not in have:
            raise UserError(f"--stages: '{stage}' is not a stage of this experiment; {did_you_mean(stage, have)}")
    last = max(have.index(s) for s in only)
    return plans[:last + 1]


def run_experiment(exp: Experiment, opts: RunOptions, dataset: Any | None = None,
                   only: list[str] | None = None) -> RunOutcome:
    """Run (or reuse) the stages of one experiment; never raises for a failed stage. Its policy
    is the one its loading looked up (``exp.policy``), handed down to every stage."""
    from n2n.runner.eval_stage import build_dataset

    cfg, policy = exp.cfg, exp.policy
    dataset = dataset if dataset is not None else build_dataset(cfg)
    plans = select_stages(plan_stages(cfg, data_fingerprint(dataset), policy), only)
    store = opts.out / "stages"
    run_dir = opts.out / "runs" / opts.run_name
    stages = {p.stage: os.path.relpath(store / p.folder_name, run_dir) for p in plans}
    record = {"name": opts.run_name, "variant": opts.variant, "seed": cfg["seed"], "group": opts.group,
              "policy": cfg["policy"]["name"], "final": policy.deployed_stage(cfg["stages"]),
              "stages": stages, "n2n_version": __version__,
              **({"trial": opts.trial} if opts.trial is not None else {})}
    rank0 = global_rank() == 0
    if rank0:
        atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
        atomic_write_json(run_dir / "run.json", {**record, "status": "running"})
    folders = {p.stage: store / p.folder_name for p in plans}

    def finish(status: str, error: str | None = None) -> None:
        if rank0:
            extra = {"error": error} if error else {}
            atomic_write_json(run_dir / "run.json", {**record, "status": status, **extra,
                                                     "random_frozen": sorted(opts.random_frozen)})

    try:
        for plan in plans:
            execute_stage(plan, cfg, folders, opts, dataset, policy)
    except UserError as exc:  # a config or data mistake: the caller reports it (exit 2)
        finish("failed", str(exc))
        raise
    except StageFailed as exc:
        finish("failed", str(exc))
        return RunOutcome(opts.run_name, "failed", stages, str(exc), run_dir)
    except StagePruned as exc:
        finish("pruned", str(exc))
        return RunOutcome(opts.run_name, "pruned", stages, str(exc), run_dir)
    finish("done")
    return RunOutcome(opts.run_name, "done", stages, None, run_dir)
