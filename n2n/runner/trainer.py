"""Lightning Trainer construction for a stage: checkpoints, progress, loggers, YAML pass-through."""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import lightning.pytorch as pl
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import Callback, EarlyStopping
from lightning.pytorch.utilities.exceptions import SIGTERMException

from n2n import __version__
from n2n.io import atomic_torch_save
from n2n.training.modules import VAL_LOSS

LAST = "last.ckpt"
BEST = "best.ckpt"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints go to a temp file first and are renamed into place: a kill -9 mid-write leaves
    the previous checkpoint intact and never a truncated one."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        atomic_torch_save(checkpoint, path)


class StampCheckpoint(Callback):
    """Every checkpoint carries its resolved config, stage, stage hash and n2n version."""

    def __init__(self, stage: str, stage_hash: str, config: dict[str, Any], extra: dict[str, Any] | None = None):
        self.meta = {"version": __version__, "stage": stage, "stage_hash": stage_hash, "config": config,
                     **(extra or {})}

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        checkpoint["n2n"] = self.meta


class LastCheckpoint(Callback):
    """``checkpoints/last.ckpt`` after every training epoch, for resuming after a crash or a kill.

    (Lightning's ModelCheckpoint writes ``last`` only alongside a top-k checkpoint; one file is enough.)
    """

    def __init__(self, path: Path):
        self.path = path

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        trainer.save_checkpoint(self.path)


class CheckpointOnSigterm(Callback):
    """SIGTERM (what SLURM sends before it kills a job at its time limit or on preemption):
    save ``last.ckpt`` where training stopped, so a rerun resumes from there.

    Lightning turns SIGTERM into a ``SIGTERMException`` after the current batch (on every DDP
    rank); this saves at that consistent point, before the trainer tears down.
    """

    def __init__(self, path: Path):
        self.path = path

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if isinstance(exception, SIGTERMException) and trainer.state.fn == "fit":
            trainer.save_checkpoint(self.path)


class Trainer(pl.Trainer):
    """Lightning's Trainer, but a SIGTERM ends ``fit`` the way Ctrl+C does for the pipeline:
    ``fit`` returns with ``interrupted`` set (the stage is recorded as interrupted and resumes on
    the next run) instead of exiting the process."""

    def fit(self, *args: Any, **kwargs: Any) -> None:
        try:
            super().fit(*args, **kwargs)
        except SIGTERMException:
            print("  SIGTERM: training stopped and checkpoint saved; a rerun resumes it", file=sys.stderr, flush=True)


class EpochPrinter(Callback):
    """One line per epoch when there is no terminal for a live progress bar (logs, CI, SLURM)."""

    def __init__(self, label: str):
        self.label = label
        self.t0 = time.time()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if trainer.global_rank != 0:
            return
        shown = {k: float(v) for k, v in trainer.callback_metrics.items() if k in ("train/loss", "val/loss", "val/ade")}
        parts = " ".join(f"{k} {v:.4f}" for k, v in shown.items())
        try:
            cap = f"/{trainer.max_epochs}" if trainer.max_epochs and trainer.max_epochs > 0 else \
                f" (step {trainer.global_step}/{trainer.max_steps})"
            print(f"  {self.label} epoch {trainer.current_epoch + 1}{cap} {parts} "
                  f"({time.time() - self.t0:.1f}s)", flush=True)
        except BrokenPipeError:  # `n2n run ... | head`: the reader left; training goes on
            pass


def quiet_lightning() -> None:
    """Keep the console to n2n's own lines: Lightning's info banners and known-benign warnings go."""
    import logging
    import warnings

    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for pattern in (r".*module\(s\) in eval mode.*",  # frozen encoders are in eval mode on purpose
                    r".*isinstance\(treespec, LeafSpec\).*",
                    r".*does not have many workers.*",  # 0 workers is the right choice on small CPUs
                    r".*The number of training batches .* is smaller than the logging interval.*"):
        warnings.filterwarnings("ignore", message=pattern)


class StepBudget(Callback):
    """A step budget. ``max_samples`` becomes the optimiser steps that see that many samples over
    all ranks, set before the optimiser and its schedule are built (the schedule then spans exactly
    this budget). The step that ends the budget mid-epoch asks to stop, which makes Lightning
    validate it: the last steps are never left unscored."""

    def __init__(self, max_samples: int | None, batch_size: int, min_steps: int | None = None):
        self.max_samples, self.batch_size, self.min_steps = max_samples, batch_size, min_steps

    def setup(self, trainer, pl_module, stage: str) -> None:
        if self.max_samples:
            per_step = self.batch_size * max(1, trainer.world_size) * max(1, trainer.accumulate_grad_batches)
            loop = trainer.fit_loop.epoch_loop
            loop.max_steps = max(1, math.ceil(self.max_samples / per_step))
            if self.min_steps:  # the floor, now that the cap is known (a shorter budget still ends the stage)
                loop.min_steps = min(int(self.min_steps), loop.max_steps)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if 0 < trainer.max_steps <= trainer.global_step:
            trainer.should_stop = True


class StopOnDivergence(Callback):
    """A validation whose ``monitor`` is not finite (NaN or inf) ends the stage at once, floor or
    not: weights that score NaN do not recover, and Lightning's EarlyStopping would otherwise
    record that stop as a plateau. ``diverged_step`` (kept across a resume) is where it happened;
    the stage's record says ``stopped: diverged`` and never converged (n2n.runner.convergence)."""

    def __init__(self, monitor: str):
        self.monitor = monitor
        self.diverged_step: int | None = None

    def state_dict(self) -> dict[str, Any]:
        return {"diverged_step": self.diverged_step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.diverged_step = state.get("diverged_step")

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        value = trainer.callback_metrics.get(self.monitor)
        bad = value is not None and not math.isfinite(float(value))
        # every rank stops together (EarlyStopping's reduction), or DDP would wait on the stopped one
        if trainer.strategy.reduce_boolean_decision(bad, all=False):
            self.diverged_step = int(trainer.global_step)
            trainer.fit_loop.epoch_loop.min_steps = None  # Lightning keeps training below min_steps otherwise
            trainer.should_stop = True


def before_floor(trainer: Any) -> bool:
    """The stage has not yet run its ``min_steps``: neither early stopping nor a pruner may end it."""
    return trainer.global_step < (trainer.min_steps or 0)


class FlooredEarlyStopping(EarlyStopping):
    """Lightning's EarlyStopping, watching from the Trainer's ``min_steps`` on: its patience
    counts validations from there, so a metric that first rises (NoMaD's) is not read as a
    plateau; the best checkpoint is still the best of every validation."""

    def _should_skip_check(self, trainer: Any) -> bool:
        return super()._should_skip_check(trainer) or before_floor(trainer)


def budget_callbacks(stage_cfg: dict[str, Any], folder: Path, monitor: str) -> list[Callback]:
    """The stage's best-validation checkpoint, early stopping (with ``patience``), its recorder and
    a sample budget: Lightning's own ModelCheckpoint and EarlyStopping, monitored alike."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    from n2n.runner.recorder import StageRecorder

    callbacks: list[Callback] = [
        StageRecorder(monitor),
        StopOnDivergence(monitor),
        ModelCheckpoint(dirpath=folder / "checkpoints", filename=BEST.removesuffix(".ckpt"), monitor=monitor,
                        mode="min", save_top_k=1, save_last=False, auto_insert_metric_name=False,
                        enable_version_counter=False),
    ]
    if stage_cfg.get("patience"):
        callbacks.append(FlooredEarlyStopping(monitor=monitor, mode="min", patience=int(stage_cfg["patience"]),
                                              min_delta=float(stage_cfg.get("min_delta") or 0.0),
                                              check_on_train_epoch_end=False))
    if stage_cfg.get("max_steps") or stage_cfg.get("max_samples"):
        callbacks.append(StepBudget(stage_cfg.get("max_samples"), int(stage_cfg["batch_size"]), stage_cfg.get("min_steps")))
    return callbacks


def stage_limits(stage_cfg: dict[str, Any]) -> dict[str, int | None]:
    """Lightning's ``max_epochs``/``max_steps`` for the stage's budget: steps (or samples, turned
    into steps at set-up) when given, else epochs. ``min_steps``: Lightning ignores early
    stopping before it (the budget still ends the stage first when it is shorter). A samples
    budget's steps are known only at set-up: its ``max_steps`` here is a placeholder, so the floor
    is left whole and StepBudget lowers it to the real cap there."""
    if stage_cfg.get("max_steps") or stage_cfg.get("max_samples"):
        limits = {"max_epochs": -1, "max_steps": int(stage_cfg.get("max_steps") or 1)}
    else:
        limits = {"max_epochs": int(stage_cfg["epochs"]), "max_steps": -1}
    if stage_cfg.get("min_steps"):
        floor, cap = int(stage_cfg["min_steps"]), limits["max_steps"]
        limits["min_steps"] = floor if cap < 0 or stage_cfg.get("max_samples") else min(floor, cap)
    return limits


def make_trainer(cfg: dict[str, Any], stage: str, stage_hash: str, folder: Path, loggers: list,
                 stamp: dict[str, Any] | None = None, monitor: str = VAL_LOSS,
                 extra_callbacks: Sequence[Callback] = ()) -> Trainer:
    """``stamp``: more of the stage's record for its checkpoints (which module attribute holds the
    network, the data's fps and camera), so a ``last.ckpt`` loads like a ``model.pt``. ``monitor``:
    the validation metric that picks the best checkpoint and stops early. ``extra_callbacks``: the
    caller's own, after n2n's (``n2n tune`` prunes through one)."""
    stage_cfg = cfg[stage]
    limit = stage_cfg.get("limit_batches")
    callbacks: list[Callback] = [
        LastCheckpoint(folder / "checkpoints" / LAST),
        CheckpointOnSigterm(folder / "checkpoints" / LAST),
        StampCheckpoint(stage, stage_hash, cfg, stamp),
        *budget_callbacks(stage_cfg, folder, monitor),
    ]
    interactive = sys.stdout.isatty()
    if interactive:
        from lightning.pytorch.callbacks import RichProgressBar

        callbacks.append(RichProgressBar(leave=False))
    else:
        callbacks.append(EpochPrinter(f"{stage}-{stage_hash}"))
    callbacks.extend(extra_callbacks)
    trainer_args = dict(cfg["trainer"])
    # Batch statistics over the global batch under DDP (the projector's BatchNorm beside Barlow
    # Twins' global cross-correlation). Lightning applies it only with a multi-process strategy,
    # so a single-process run is unchanged; a config may still turn it off.
    # torch's SyncBatchNorm runs on GPUs only: CPU (gloo) processes keep per-process statistics.
    from n2n.device import device_for_accelerator

    trainer_args.setdefault("sync_batchnorm", device_for_accelerator(trainer_args.get("accelerator")) == "cuda")
    quiet_lightning()
    if limit is not None:
        trainer_args.update(limit_train_batches=limit, limit_val_batches=limit)
    return Trainer(
        **stage_limits(stage_cfg),
        default_root_dir=str(folder),
        logger=loggers or False,
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=interactive,
        enable_model_summary=False,
        enable_checkpointing=True,  # the best-validation ModelCheckpoint; LastCheckpoint writes last.ckpt
        num_sanity_val_steps=0,
        check_val_every_n_epoch=stage_cfg["val_every"],
        log_every_n_steps=1,
        **trainer_args,
    )
