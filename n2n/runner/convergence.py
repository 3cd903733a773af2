"""What a training stage did and whether it converged: samples and steps, the validation curve,
forward FLOPs, the best validation and why training stopped.

The rule (docs/runner.md, "Budgets and convergence"): a stage has converged when early stopping
ended it (``patience`` validations without improving ``monitor`` by more than ``min_delta``), or
when it reached its budget with a flat curve: the best value of its last ``patience`` validations
improves on the best before them by less than ``CONVERGED_TOL`` (relative). A stage stopped at the
budget while still improving is *not converged*, and every table that shows it says so.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from n2n.config.schema import EVAL_STAGE
from n2n.io import read_json_or_none

if TYPE_CHECKING:
    from n2n.runner.recorder import StageRecorder

CONVERGED_TOL = 0.01
#: a run's training, summed over its stages: the columns results.csv and the reports carry
TRAINING_COLUMNS = ("steps", "samples", "train_seconds", "train_gflop", "converged")
DEFAULT_PATIENCE_FOR_RULE = 5   # the window of the rule when a stage trains without early stopping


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

