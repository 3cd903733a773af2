"""What a training stage did and whether it converged: samples and steps, the validation curve,
forward FLOPs, the best validation and why training stopped.

The rule (docs/runner.md, "Budgets and convergence"): a stage has converged when early stopping
ended it (``patience`` validations without improving ``monitor`` by more than ``min_delta``), or
when it reached its budget with a flat curve: the best value of its last ``patience`` validations
improves on the best before them by less than ``CONVERGED_TOL`` (relative). A stage stopped at the
budget while still improving is *not converged*, and every table that shows it says so.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import Callback

from n2n.config.schema import EVAL_STAGE
from n2n.io import read_json_or_none

CONVERGED_TOL = 0.01
#: a run's training, summed over its stages: the columns results.csv and the reports carry
TRAINING_COLUMNS = ("steps", "samples", "train_seconds", "train_gflop", "converged")
DEFAULT_PATIENCE_FOR_RULE = 5   # the window of the rule when a stage trains without early stopping


@dataclass
class ValidationPoint:
    epoch: int      # 1-based: the epoch that had just finished
    step: int       # optimiser steps so far
    samples: int    # training samples seen so far
    value: float | None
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
                                          None if value is None or math.isnan(value) else value, metrics))


def improving_at_end(values: list[float], window: int, tol: float = CONVERGED_TOL) -> bool:
    """True when the best of the last ``window`` values beats the best before them by more than
    ``tol`` (relative), or when there are no values before the window (nothing to compare)."""
    values = [v for v in values if v is not None]
    if not values:
        return False
    window = max(1, window)
    if len(values) <= window:
        return True
    before, recent = min(values[:-window]), min(values[-window:])
    return recent < before - tol * abs(before)


def training_record(recorder: StageRecorder, trainer: Any, patience: int | None, early_stopped: bool,
                    best_path: str | None, seconds: float) -> dict[str, Any]:
    """The stage's training record (kept in metrics.json and stage.json)."""
    values = [p.value for p in recorder.curve]
    scored = [p for p in recorder.curve if p.value is not None]
    best = min(scored, key=lambda p: p.value) if scored else None
    stopped = "plateau" if early_stopped else "budget"
    improving = improving_at_end(values, patience or DEFAULT_PATIENCE_FOR_RULE)
    converged = bool(scored) and (early_stopped or not improving)
    fwd = recorder.forward_flops_per_sample
    return {
        "steps": int(trainer.global_step), "samples": int(recorder.samples), "epochs": int(trainer.current_epoch),
        "seconds": round(seconds, 2), "monitor": recorder.monitor,
        "best_epoch": best.epoch if best else None, "best_step": best.step if best else None,
        "best_value": best.value if best else None, "best_checkpoint": bool(best_path),
        "stopped": stopped, "converged": converged,
        "forward_gflop_per_sample": None if fwd is None else fwd / 1e9,
        "train_gflop": None if fwd is None else 3 * fwd * recorder.samples / 1e9,
        "curve": [{"epoch": p.epoch, "step": p.step, "samples": p.samples, "value": p.value} for p in recorder.curve],
        "best_metrics": best.metrics if best else {},
    }


def run_training(run_dir: Path, record: dict[str, Any]) -> dict[str, Any]:
    """A run's training, summed over its training stages: steps, samples, seconds, GFLOP, and
    ``converged`` (true only when every stage converged; n2n.runner.convergence)."""
    totals: dict[str, Any] = {"steps": 0, "samples": 0, "train_seconds": 0.0, "train_gflop": 0.0}
    converged, seen = True, False
    for stage, folder in (record.get("stages") or {}).items():
        metrics = read_json_or_none(run_dir / folder / "metrics.json") or {}
        training = metrics.get("training")
        if stage == EVAL_STAGE or not isinstance(training, dict):
            continue
        seen = True
        totals["steps"] += int(training.get("steps") or 0)
        totals["samples"] += int(training.get("samples") or 0)
        totals["train_seconds"] += float(training.get("seconds") or 0.0)
        totals["train_gflop"] += float(training.get("train_gflop") or 0.0)
        converged = converged and bool(training.get("converged"))
    if not seen:
        return {k: None for k in TRAINING_COLUMNS}
    totals["train_seconds"] = round(totals["train_seconds"], 2)
    totals["train_gflop"] = round(totals["train_gflop"], 3)
    return {**totals, "converged": converged}
