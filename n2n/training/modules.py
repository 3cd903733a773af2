"""Training loops for each stage; the models themselves are plain nn.Modules (n2n.models)."""
from __future__ import annotations

import math
from typing import Any, Callable

import lightning.pytorch as pl
import torch
from torch import Tensor, nn

from n2n.models.networks import Student, Teacher


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf: the stage stops and is marked failed."""


def displacement_errors(pred: Tensor, gt: Tensor) -> tuple[Tensor, Tensor]:
    """ADE and FDE (batch means) in the units of the waypoints."""
    dist = (pred - gt).norm(dim=-1)
    return dist.mean(), dist[:, -1].mean()


#: the validation loss every stage logs, and what picks its best checkpoint and stops it early
#: unless the module's ``monitor`` or ``<stage>.monitor`` says otherwise
VAL_LOSS = "val/loss"


class StageModule(pl.LightningModule):
    """Shared optimiser/schedule set-up and the NaN guard."""

    stage = ""
    #: the validation metric that picks the best checkpoint and stops early (``<stage>.monitor`` overrides)
    monitor = VAL_LOSS

    def __init__(self, cfg: dict[str, Any]):
        super().__init__()
        self.cfg = cfg
        self.stage_cfg = cfg[self.stage]
        # The resolved config is the hyperparameters: loggers and checkpoints record it.
        self.save_hyperparameters({"config": cfg, "stage": self.stage})

    def configure_model(self) -> None:
        """Convolution nets train channels-last (NHWC) on the CPU: oneDNN's convolutions and
        their backwards ran a quickstart step 1.2-1.4x faster for GNM, ViNT, NoMaD and the
        Student (benchmarks/bench_train.py). Idempotent; the weights' values are unchanged."""
        from lightning.pytorch.accelerators import CPUAccelerator

        if isinstance(self.trainer.accelerator, CPUAccelerator) and \
                any(isinstance(m, torch.nn.Conv2d) for m in self.modules()):
            self.to(memory_format=torch.channels_last)

    def on_train_start(self) -> None:
        # A resumed optimiser's state comes back in the layout it was saved in: fused Adam reads
        # a state tensor as laid out like its parameter, so align them (values unchanged).
        for opt in self.trainer.optimizers:
            for param, state in opt.state.items():
                for key, value in list(state.items()):
                    if torch.is_tensor(value) and value.shape == param.shape and value.stride() != param.stride():
                        state[key] = torch.empty_like(param).copy_(value)

    def check_finite(self, loss: Tensor) -> Tensor:
        if not torch.isfinite(loss):
            raise NonFiniteLossError(f"{self.stage}: loss became {loss.item()} at epoch {self.current_epoch}, "
                                     f"step {self.global_step}; lower the learning rate ({self.stage}.lr) or check the data")
        return loss

    def configure_optimizers(self):
        params = [p for p in self.parameters() if p.requires_grad]
        kind = self.stage_cfg.get("optimizer", "adamw")
        betas = tuple(self.stage_cfg.get("betas") or (0.9, 0.999))
        opt_class = torch.optim.Adam if kind == "adam" else torch.optim.AdamW
        opt = opt_class(params, lr=self.stage_cfg["lr"], weight_decay=self.stage_cfg["weight_decay"], betas=betas,
                        fused=fused_supported(params))
        return self.with_schedule(opt)

    def with_schedule(self, opt: torch.optim.Optimizer) -> Any:
        """``opt`` with the stage's schedule: ``warmup_epochs`` of linear warm-up, then cosine to
        zero at the budget's last step (``scheduler: none``: the optimiser alone)."""
        if self.stage_cfg["scheduler"] == "none":
            return opt
        total, per_epoch = schedule_steps(self.trainer)
        warmup = min(total - 1, int(per_epoch * self.stage_cfg["warmup_epochs"]))

        def lr_lambda(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = (step - warmup) / max(1, total - warmup)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def use_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Take the weights of a saved checkpoint (the best validation's) as the stage's result."""
        self.load_state_dict(checkpoint["state_dict"])
        self.on_load_checkpoint(checkpoint)

    def log_errors(self, prefix: str, pred: Tensor, gt: Tensor, batch_size: int) -> None:
        ade, fde = displacement_errors(pred.detach(), gt)
        self.log(f"{prefix}/ade", ade, batch_size=batch_size, prog_bar=prefix == "val", sync_dist=True)
        self.log(f"{prefix}/fde", fde, batch_size=batch_size, sync_dist=True)


def fused_supported(params: list[Tensor]) -> bool:
    """Adam's fused kernel: one pass over all parameters instead of a loop of small ops per
    tensor (on the CPU, where torch's default is that loop, 6x faster a step for NoMaD's 276
    tensors). It takes floating-point parameters on the CPU or a GPU, all on one device."""
    devices = {p.device for p in params}
    return bool(params) and len(devices) == 1 and next(iter(devices)).type in ("cpu", "cuda") \
        and all(p.is_floating_point() for p in params)


def schedule_steps(trainer: Any) -> tuple[int, int]:
    """The optimiser steps of the stage's whole budget (``max_steps``, or epochs x steps an epoch)
    and of one epoch: a schedule spans the budget, so it ends exactly where the budget does."""
    total = max(1, int(trainer.estimated_stepping_batches))
    if trainer.train_dataloader is None:  # a step budget (max_epochs -1) does not load it by itself
        trainer.fit_loop.setup_data()
    batches = trainer.num_training_batches
    accumulate = max(1, int(trainer.accumulate_grad_batches))
    per_epoch = total if batches in (None, float("inf")) else max(1, math.ceil(int(batches) / accumulate))
    return total, per_epoch


class WaypointModule(StageModule):
    """A stage trained with the waypoint loss on the future waypoints (teacher, finetune)."""

    monitor = "val/ade"

    def predict_waypoints(self, batch: dict[str, Any]) -> Tensor:
        raise NotImplementedError

    def training_step(self, batch: dict[str, Any], _idx: int) -> Tensor:
        pred = self.predict_waypoints(batch)
        loss = self.check_finite(self.loss_fn(pred, batch["future_waypoints"]))
        bs = pred.shape[0]
        self.log("train/loss", loss, batch_size=bs, prog_bar=True, sync_dist=True)
        self.log_errors("train", pred, batch["future_waypoints"], bs)
        return loss

    def validation_step(self, batch: dict[str, Any], _idx: int) -> None:
        pred = self.predict_waypoints(batch)  # eval mode: the Student's goal is never masked
        bs = pred.shape[0]
        self.log(VAL_LOSS, self.loss_fn(pred, batch["future_waypoints"]), batch_size=bs, sync_dist=True)
        self.log_errors("val", pred, batch["future_waypoints"], bs)


class TeacherModule(WaypointModule):
    """Stage 1: reproduce the future waypoints from future frames, waypoints and narration (MSE).
    The policy builds the Teacher and the loss (n2n/policies/narrate2nav.py); ``cfg`` gives the
    stage's optimiser and schedule, and is recorded as the hyperparameters."""

    stage = "teacher"

    def __init__(self, cfg: dict[str, Any], teacher: Teacher, loss_fn: nn.Module):
        super().__init__(cfg)
        self.teacher = teacher
        self.loss_fn = loss_fn

    def predict_waypoints(self, batch: dict[str, Any]) -> Tensor:
        return self.teacher(batch)


class StudentPretrainModule(StageModule):
    """Stage 2a: Barlow Twins between the Student's and the frozen Teacher's projected ctx tokens.

    Both projectors train; the Teacher (given with its trained weights) does not. A batch may
    carry ``teacher_ctx`` (the frozen Teacher's ctx, precomputed once per sample), which then
    replaces the Teacher's forward pass.
    """

    stage = "pretrain"

    def __init__(self, cfg: dict[str, Any], student: Student, teacher: Teacher, proj_student: nn.Module,
                 proj_teacher: nn.Module, loss_fn: nn.Module):
        super().__init__(cfg)
        self.student = student
        # the decoder learns only in fine-tuning; frozen here, so DDP sees no unused trainable parameters
        self.student.decoder.requires_grad_(False)
        self.teacher = teacher
        self.teacher.requires_grad_(False)
        self.teacher.eval()
        self.proj_student, self.proj_teacher = proj_student, proj_teacher
        self.loss_fn = loss_fn
        self._val_embeddings: list[tuple[Tensor, Tensor]] = []  # this validation's, scored at its end

    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher.eval()  # frozen: no dropout, fixed BN statistics
        return self

    def teacher_ctx(self, batch: dict[str, Any]) -> Tensor:
        cached = batch.get("teacher_ctx")
        if cached is not None:
            return cached.float()
        with torch.no_grad():
            return self.teacher.encode(batch).ctx

    def _embeddings(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        return self.proj_student(self.student.encode(batch).ctx), self.proj_teacher(self.teacher_ctx(batch))

    def training_step(self, batch: dict[str, Any], _idx: int) -> Tensor:
        loss = self.check_finite(self.loss_fn(*self._embeddings(batch)))
        self.log("train/loss", loss, batch_size=len(batch["traj"]), prog_bar=True, sync_dist=True)
        return loss

    def validation_step(self, batch: dict[str, Any], _idx: int) -> None:
        self._val_embeddings.append(self._embeddings(batch))

    def on_validation_epoch_end(self) -> None:
        """The validation loss is Barlow Twins over the whole split at once: one cross-correlation
        of every validation embedding (the loss gathers the ranks' rows). A mean of per-batch
        losses moved +-10% between epochs, its off-diagonal terms mostly the noise of a
        64-sample estimate, and early stopping read that noise as a plateau."""
        parts, self._val_embeddings = self._val_embeddings, []
        if sum(len(z) for z, _ in parts) > 1:
            z_student, z_teacher = (torch.cat(side) for side in zip(*parts))
            self.log(VAL_LOSS, self.loss_fn(z_student, z_teacher), batch_size=len(z_student), sync_dist=True)


class StudentFinetuneModule(WaypointModule):
    """Stage 2b: the Student with its decoder, end to end with the waypoint loss."""

    stage = "finetune"

    def __init__(self, cfg: dict[str, Any], student: Student, loss_fn: nn.Module):
        super().__init__(cfg)
        self.student = student  # pretrained, or fresh when no pretrain stage ran
        if self.stage_cfg["freeze_encoder"]:
            self.student.vision.requires_grad_(False)
            self.student.vision.frozen = True
        self.loss_fn = loss_fn

    def predict_waypoints(self, batch: dict[str, Any]) -> Tensor:
        return self.student(batch)

    forward = predict_waypoints


#: a training criterion: (net, batch) -> (loss, its terms to log); an nn.Module or a function
Criterion = Callable[[nn.Module, dict[str, Any]], tuple[Tensor, dict[str, Tensor]]]


class NetModule(StageModule):
    """One training stage of a whole network with the criterion its policy gives (the module
    takes both, as lightning-hydra-template's does), as the baselines train; validation also
    scores goal-directed waypoints (``net.predict``) in data units. A criterion's ``batch_needs``
    names batch keys only it reads (CityWalker's future frames).

    Given an ``ema`` (NoMaD's policy gives one), the stage trains an EMA of the net's weights;
    validation runs on the EMA weights and the stage's artifact is the EMA (what the published code
    evaluates and deploys).
    The EMA is a submodule holding its averages as buffers, so it follows the module to any device
    and resumes from a checkpoint with it.
    """

    monitor = "val/ade"

    def __init__(self, cfg: dict[str, Any], stage: str, net: Any, loss: Criterion, ema: nn.Module | None = None):
        self.stage = stage
        super().__init__(cfg)
        self.net = net
        self.loss_fn = loss  # a criterion module holds no state: the stage's state_dict is the net's
        # a submodule whose averages are buffers: they move with the module, and checkpoints carry them
        self.ema = ema
        if self.ema is not None:
            # every rank averages the same synchronised weights: DDP need not broadcast them each step
            self._ddp_params_and_buffers_to_ignore = [f"ema.{n}" for n, _ in self.ema.named_buffers()]

    def require_fields(self, batch: dict[str, Any]) -> None:
        from n2n.models.navnet import require_fields

        require_fields(self.net, batch, str(self.cfg["data"].get("name")), str(self.cfg["policy"]["name"]),
                       self.loss_fn)

    def training_step(self, batch: dict[str, Any], _idx: int) -> Tensor:
        self.require_fields(batch)
        loss, terms = self.loss_fn(self.net, batch)
        loss = self.check_finite(loss)
        bs = len(batch["traj"])
        self.log("train/loss", loss, batch_size=bs, prog_bar=True, sync_dist=True)
        for name, value in terms.items():
            self.log(f"train/{name}", value, batch_size=bs, sync_dist=True)
        return loss

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self.ema is not None:
            self.ema.step(self.net)

    def validation_step(self, batch: dict[str, Any], _idx: int) -> None:
        from n2n.models.navnet import Observation

        self.require_fields(batch)
        bs = len(batch["traj"])
        with self._averaged():
            loss, _ = self.loss_fn(self.net, batch)
            pred = self.net.predict(Observation.from_batch(batch))
        gt = batch["future_waypoints"][:, : pred.shape[1]]
        self.log(VAL_LOSS, loss, batch_size=bs, sync_dist=True)
        self.log_errors("val", pred, gt, bs)

    def _averaged(self):
        import contextlib

        return self.ema.weights(self.net) if self.ema is not None else contextlib.nullcontext()

    def on_train_end(self) -> None:
        self.apply_ema()

    def use_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().use_checkpoint(checkpoint)
        self.apply_ema()

    def apply_ema(self) -> None:
        """The artifact is the averaged network, as the published code evaluates it."""
        if self.ema is not None:
            with torch.no_grad():
                with self.ema.weights(self.net):
                    averaged = {k: v.clone() for k, v in self.net.state_dict().items()}
            self.net.load_state_dict(averaged)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self.ema is not None:  # a checkpoint with diffusers' EMAModel state (n2n.compat)
            from n2n.compat import ema_from_diffusers

            ema_from_diffusers(checkpoint, self.ema.names, self.ema._key)
