"""Run an experiment's stages in order, reusing finished stages and resuming interrupted ones.

Store layout under ``--out DIR``::

    DIR/stages/<stage>-<hash>/   config.yaml, stage.json, model.pt, metrics.json, checkpoints/, logs/
    DIR/runs/<run>/run.json      the run's stage folders, status and error

A stage folder is finished when its ``stage.json`` says ``done``; that file is written last,
atomically, after the artifact and metrics.
"""
from __future__ import annotations

import fcntl
import os
import re
import shutil
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import yaml

from n2n import __version__
from n2n.errors import UserError
from n2n.io import atomic_write_json, atomic_write_text
from n2n.runner.checkpoints import ARTIFACT, save_artifact
from n2n.runner.plan import StagePlan, plan_stages

STAGE_RECORD = "stage.json"


class StageFailed(RuntimeError):
    """A stage stopped with an error; its folder is marked failed and the run records it."""


def global_rank() -> int:
    """This process's rank when Lightning (or SLURM via Lightning) started several."""
    for var in ("RANK", "LOCAL_RANK"):
        if var in os.environ:
            return int(os.environ[var])
    if int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1:  # srun starts every task; Lightning reads these
        return int(os.environ.get("SLURM_PROCID", "0") or 0)
    return 0


def read_json(path: Path) -> dict[str, Any] | None:
    import json

    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return None


def stage_status(folder: Path) -> str:
    """new | running | partial (has a checkpoint) | failed | done."""
    record = read_json(folder / STAGE_RECORD)
    if record and record.get("status") == "done":
        return "done"
    if record and record.get("status") == "failed":
        return "failed"
    if (folder / "checkpoints" / "last.ckpt").is_file():
        return "partial"
    return "running" if record else "new"


@contextmanager
def stage_lock(folder: Path, say) -> Iterator[None]:
    """One process trains a stage; concurrent runs needing it wait, then reuse it."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(folder.parent / f".{folder.name}.lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"waiting for {folder.name}: another run is training it")
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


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

    def say(self, message: str) -> None:
        if not self.quiet and global_rank() == 0:
            print(message, flush=True)


def _resume_point(last: Path) -> tuple[int, int]:
    import torch

    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    return int(ckpt.get("epoch", 0)), int(ckpt.get("global_step", 0))


def _train(plan: StagePlan, cfg: dict[str, Any], folder: Path, upstream: Path | None, opts: RunOptions,
           dataset: Any) -> dict[str, Any]:
    import lightning.pytorch as pl

    from n2n.runner.loggers import LogContext, create_loggers, finish_loggers
    from n2n.runner.stages import build_module, datamodule_for, trained_state
    from n2n.runner.trainer import make_trainer

    pl.seed_everything(cfg["seed"], workers=True, verbose=False)
    module = build_module(plan.stage, cfg, upstream)
    dm = datamodule_for(plan.stage, cfg, module, dataset, upstream)
    ctx = LogContext(save_dir=folder, run_name=opts.run_name, stage=plan.stage, group=opts.group,
                     tags=[t for t in (opts.variant, *opts.tags) if t], config=cfg)
    trainer = make_trainer(cfg, plan.stage, plan.hash, folder, create_loggers(cfg["logger"], ctx))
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
    metrics.update(epochs=trainer.current_epoch, steps=trainer.global_step, seconds=round(time.time() - started, 2))
    if trainer.global_rank == 0:
        save_artifact(folder / ARTIFACT, stage=plan.stage, stage_hash=plan.hash, config=cfg,
                      state_dict=trained_state(plan.stage, module), extra={"data_info": data_info(dataset)})
    trainer.strategy.barrier("n2n-artifact")  # other ranks move on only once the artifact exists
    return metrics


def execute_stage(plan: StagePlan, cfg: dict[str, Any], folder: Path, upstream: Path | None,
                  opts: RunOptions, dataset: Any) -> None:
    rank0 = global_rank() == 0
    if stage_status(folder) == "done" and not (opts.force and plan.folder_name not in opts.forced):
        opts.say(f"reusing {plan.folder_name} (finished)")
        return
    if not rank0:  # DDP children follow rank 0 through training; rank 0 alone writes records
        if plan.stage != "eval":
            _train(plan, cfg, folder, upstream, opts, dataset)
        return
    with stage_lock(folder, opts.say):
        forcing = opts.force and plan.folder_name not in opts.forced
        if stage_status(folder) == "done" and not forcing:
            opts.say(f"reusing {plan.folder_name} (finished by another run)")
            return
        if forcing and folder.exists():
            shutil.rmtree(folder)
        opts.forced.add(plan.folder_name)
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
        base = {"stage": plan.stage, "hash": plan.hash, "upstream": upstream.name if upstream else None,
                "n2n_version": __version__, "spec": plan.spec}
        atomic_write_json(folder / STAGE_RECORD, {**base, "status": "running", "pid": os.getpid(),
                                                  "started": time.time()})
        opts.say(f"{'evaluating' if plan.stage == 'eval' else 'training'} {plan.folder_name}")
        try:
            if plan.stage == "eval":
                from n2n.runner.stages import evaluate_stage

                metrics = evaluate_stage(cfg, dataset, upstream, folder)
            else:
                metrics = _train(plan, cfg, folder, upstream, opts, dataset)
        except KeyboardInterrupt:
            atomic_write_json(folder / STAGE_RECORD, {**base, "status": "interrupted"})
            raise
        except Exception as exc:
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            atomic_write_json(folder / STAGE_RECORD, {**base, "status": "failed", "error": message,
                                                      "traceback": traceback.format_exc()})
            if isinstance(exc, UserError):
                raise
            raise StageFailed(f"{plan.folder_name} failed: {message}") from exc
        atomic_write_json(folder / "metrics.json", metrics)
        atomic_write_json(folder / STAGE_RECORD, {**base, "status": "done", "finished": time.time()})


@dataclass
class RunRecord:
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
    """Run names become folder names under --out: no separators, no '..'."""
    if not re.fullmatch(r"[A-Za-z0-9_.,=\[\]+-]+", name) or name in (".", "..") or ".." in name:
        raise UserError(f"run name '{name}': use letters, digits and _ . , = + - [ ] only (it becomes a folder name)")


def select_stages(plans: list[StagePlan], only: list[str] | None) -> list[StagePlan]:
    """``--stages``: run up to the last named stage; what it needs upstream is reused or trained.

    The experiment's pipeline (and so every hash) stays as configured: ``--stages eval`` on a
    finished pipeline evaluates its own fine-tuned Student, never a new one.
    """
    if not only:
        return plans
    from n2n.errors import did_you_mean
    from n2n.runner.plan import ORDER

    have = [p.stage for p in plans]
    for stage in only:
        if stage not in have:
            raise UserError(f"--stages: '{stage}' is not a stage of this experiment; "
                            f"{did_you_mean(stage, have) if stage not in ORDER else 'its stages: ' + ', '.join(have)}")
    last = max(ORDER.index(s) for s in only)
    return [p for p in plans if ORDER.index(p.stage) <= last]


def run_experiment(cfg: dict[str, Any], opts: RunOptions, dataset: Any | None = None,
                   only: list[str] | None = None) -> RunRecord:
    """Run (or reuse) the stages of one experiment; never raises for a failed stage."""
    from n2n.runner.stages import build_dataset

    dataset = dataset if dataset is not None else build_dataset(cfg)
    plans = select_stages(plan_stages(cfg, data_fingerprint(dataset)), only)
    store = opts.out / "stages"
    run_dir = opts.out / "runs" / opts.run_name
    stages = {p.stage: os.path.relpath(store / p.folder_name, run_dir) for p in plans}
    record = {"name": opts.run_name, "variant": opts.variant, "seed": cfg["seed"], "group": opts.group,
              "stages": stages, "n2n_version": __version__}
    rank0 = global_rank() == 0
    if rank0:
        atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
        atomic_write_json(run_dir / "run.json", {**record, "status": "running"})
    folders = {p.stage: store / p.folder_name for p in plans}
    try:
        for plan in plans:
            upstream = folders[plan.upstream] if plan.upstream else None
            execute_stage(plan, cfg, folders[plan.stage], upstream, opts, dataset)
    except UserError as exc:  # a config or data mistake: the caller reports it (exit 2)
        if rank0:
            atomic_write_json(run_dir / "run.json", {**record, "status": "failed", "error": str(exc)})
        raise
    except StageFailed as exc:
        if rank0:
            atomic_write_json(run_dir / "run.json", {**record, "status": "failed", "error": str(exc)})
        return RunRecord(opts.run_name, "failed", stages, str(exc), run_dir)
    if rank0:
        atomic_write_json(run_dir / "run.json", {**record, "status": "done"})
    return RunRecord(opts.run_name, "done", stages, None, run_dir)
