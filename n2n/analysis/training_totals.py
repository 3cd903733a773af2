"""A run's training, summed over its stages, read from each stage's metrics.json: what
results.csv (n2n.runner.sweep) and `n2n compare` carry beside the metrics. Reading only: the
records are written by the runner (n2n.runner.convergence.training_record).

A run's convergence follows from its training stages' (docs/runner.md, "Budgets and convergence"):
one diverged stage makes it ``diverged``; else one stage not converged makes it not converged;
else one stage without a training record makes it ``unknown``; only all converged is converged.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

from n2n.compat import ends_unscored
from n2n.config.schema import EVAL_STAGE
from n2n.io import read_json_or_none

#: a run's training, summed over its stages: the columns results.csv and the reports carry
TRAINING_COLUMNS = ("steps", "samples", "train_seconds", "train_gflop", "converged")

CONVERGED, NOT_CONVERGED, DIVERGED, UNKNOWN = "converged", "not converged", "diverged", "unknown"
#: worst first: the run takes the first of these that one of its stages has
PRECEDENCE = (DIVERGED, NOT_CONVERGED, UNKNOWN, CONVERGED)
#: results.csv's ``converged`` column for each outcome (true and false as CSV readers spell booleans)
FLAGS = {CONVERGED: "true", NOT_CONVERGED: "false", DIVERGED: "diverged", UNKNOWN: "unknown"}


def stage_outcome(training: Mapping[str, Any] | None) -> str:
    """One training stage's outcome from its record (None: it has none)."""
    if not isinstance(training, Mapping):
        return UNKNOWN
    if training.get("stopped") == "diverged" or ends_unscored(training):
        return DIVERGED
    return CONVERGED if training.get("converged") is True else NOT_CONVERGED


def run_outcome(stages: Iterable[str]) -> str:
    """A run's outcome from its training stages' (PRECEDENCE); a run with no stage is unknown."""
    seen = set(stages)
    return next((o for o in PRECEDENCE if o in seen), UNKNOWN)


def converged_flag(training: Mapping[str, Any]) -> str:
    """results.csv's ``converged`` for a run's training (``run_training``'s dict)."""
    if training.get("diverged"):
        return FLAGS[DIVERGED]
    return {True: FLAGS[CONVERGED], False: FLAGS[NOT_CONVERGED], None: FLAGS[UNKNOWN]}[training.get("converged")]


def run_training(run_dir: Path, record: dict[str, Any]) -> dict[str, Any]:
    """A run's training, summed over its training stages: steps, samples, seconds, GFLOP;
    ``converged`` (True, False, or None where unknown) and ``diverged``, by ``run_outcome``.
    All None when no stage recorded its training (nothing to sum: a store older than the records)."""
    totals: dict[str, Any] = {"steps": 0, "samples": 0, "train_seconds": 0.0, "train_gflop": 0.0}
    outcomes, seen = [], False
    for stage, folder in (record.get("stages") or {}).items():
        if stage == EVAL_STAGE:
            continue
        metrics = read_json_or_none(run_dir / folder / "metrics.json") or {}
        training = metrics.get("training")
        outcomes.append(stage_outcome(training))
        if not isinstance(training, dict):
            continue
        seen = True
        totals["steps"] += int(training.get("steps") or 0)
        totals["samples"] += int(training.get("samples") or 0)
        totals["train_seconds"] += float(training.get("seconds") or 0.0)
        totals["train_gflop"] += float(training.get("train_gflop") or 0.0)
    if not seen:
        return {**{k: None for k in TRAINING_COLUMNS}, "diverged": False}
    totals["train_seconds"] = round(totals["train_seconds"], 2)
    totals["train_gflop"] = round(totals["train_gflop"], 3)
    outcome = run_outcome(outcomes)
    return {**totals, "converged": {CONVERGED: True, UNKNOWN: None}.get(outcome, False),
            "diverged": outcome == DIVERGED}
