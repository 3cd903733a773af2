"""The Lightning callback that records a training stage: samples seen, the validation curve and
the first step's forward FLOPs (n2n.runner.convergence turns them into the stage's record)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from lightning.pytorch.callbacks import Callback


@dataclass
class ValidationPoint:
    epoch: int      # 1-based: the epoch that had just finished
    step: int       # optimiser steps so far
    samples: int    # training samples seen so far
    value: float | None  # None: not logged, or not finite (the stage then stopped as diverged)
    metrics: dict[str, float] = field(default_factory=dict)


def _batch_size(batch: Any) -> int:
    if isinstance(batch, dict):
        for key in ("traj", "index"):
            if key in batch:
                return len(batch[key])
        for value in batch.values():
            if hasattr(value, "shape") and len(value.shape):
                return int(value.shape[0])
    return 0


class StageRecorder(Callback):
    """Counts samples (all ranks), keeps the validation curve and the first step's forward FLOPs.

    FLOPs are counted by ``torch.utils.flop_counter.FlopCounterMode`` around the first training
    batch's forward (until ``on_before_backward``): per sample, they estimate training compute as
    ``3 x forward x samples`` (forward + backward). Frozen features served from a cache cost none.
    """

    def __init__(self, monitor: str):
        self.monitor = monitor
        self.samples = 0
        self.curve: list[ValidationPoint] = []
        self.forward_flops_per_sample: float | None = None
        self._counter: Any = None
        self._local = self._batch = 0

    # --- state across a resume (Lightning saves callback state in every checkpoint)
    def state_dict(self) -> dict[str, Any]:
        return {"samples": self.samples, "curve": [asdict(p) for p in self.curve],
                "forward_flops_per_sample": self.forward_flops_per_sample}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.samples = int(state.get("samples", 0))
        self.curve = [ValidationPoint(**p) for p in state.get("curve", [])]
        self.forward_flops_per_sample = state.get("forward_flops_per_sample")

    # --- hooks
    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._local = _batch_size(batch)
        self._batch = self._local * max(1, trainer.world_size)
        if self.forward_flops_per_sample is None and self._counter is None:
            from torch.utils.flop_counter import FlopCounterMode

            self._counter = FlopCounterMode(display=False)
            self._counter.__enter__()

    def on_before_backward(self, trainer, pl_module, loss) -> None:
        self._stop_counting()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._stop_counting()  # a step without backward (none today) still closes the counter
        self.samples += self._batch

    def _stop_counting(self) -> None:
        if self._counter is not None:
            counter, self._counter = self._counter, None
            counter.__exit__(None, None, None)
            self.forward_flops_per_sample = float(counter.get_total_flops()) / max(1, self._local)

    def on_exception(self, trainer, pl_module, exception) -> None:
        self._stop_counting()

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}
        value = metrics.get(self.monitor)
        self.curve.append(ValidationPoint(trainer.current_epoch + 1, int(trainer.global_step), self.samples,
                                          None if value is None or not math.isfinite(value) else value, metrics))
