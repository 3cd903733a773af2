"""A run's training, summed over its stages, read from each stage's metrics.json: what
results.csv (n2n.runner.sweep) and `n2n compare` carry beside the metrics. Reading only: the
records are written by the runner (n2n.runner.convergence.training_record)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from n2n.config.schema import EVAL_STAGE
from n2n.io import read_json_or_none

#: a run's training, summed over its stages: the columns results.csv and the reports carry
TRAINING_COLUMNS = ("steps", "samples", "train_seconds", "train_gflop", "converged")


def run_training(run_dir: Path, record: dict[str, Any]) -> dict[str, Any]:
    """A run's training, summed over its training stages: steps, samples, seconds, GFLOP, and
    ``converged`` (true only when every stage converged, by n2n.runner.convergence's rule)."""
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

