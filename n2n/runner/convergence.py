"""What a training stage did and whether it converged: samples and steps, the validation curve,
forward FLOPs, the best validation and why training stopped.

The rule (docs/runner.md, "Budgets and convergence"): a stage has converged when early stopping
ended it (``patience`` validations without improving ``monitor`` by more than ``min_delta``), or
when it reached its budget with a flat curve: the best value of its last ``patience`` validations
improves on the best before them by less than ``CONVERGED_TOL`` (relative). A stage stopped at the
budget while still improving is *not converged*, and every table that shows it says so. A stage
whose monitored validation was not finite (NaN or inf) stopped there as *diverged*
(n2n.runner.trainer.StopOnDivergence): its own stop reason, never converged.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from n2n.config.stages import DEFAULT_PATIENCE

if TYPE_CHECKING:
    from n2n.runner.recorder import StageRecorder

CONVERGED_TOL = 0.01
# the window of the rule when a stage trains without early stopping: the stages' default patience
DEFAULT_PATIENCE_FOR_RULE = DEFAULT_PATIENCE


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


def stop_reason(early_stopped: bool, diverged: bool) -> str:
    """Why the stage ended: ``diverged`` wins over a plateau (Lightning's EarlyStopping also stops
    on a non-finite value, which is no plateau)."""
    return "diverged" if diverged else "plateau" if early_stopped else "budget"


def training_record(recorder: StageRecorder, trainer: Any, patience: int | None, early_stopped: bool,
                    best_path: str | None, seconds: float, diverged: bool = False) -> dict[str, Any]:
    """The stage's training record (kept in metrics.json and stage.json)."""
    values = [p.value for p in recorder.curve]
    scored = [p for p in recorder.curve if p.value is not None]
    best = min(scored, key=lambda p: p.value) if scored else None
    stopped = stop_reason(early_stopped, diverged)
    improving = improving_at_end(values, patience or DEFAULT_PATIENCE_FOR_RULE)
    converged = bool(scored) and not diverged and (early_stopped or not improving)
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
